"""Data integrity of `silkjax fit` (issue 18): nothing silently wrong, nothing mixed, nothing
left behind. Every test injects one fault into a copy of the shared 64x64 synthetic capture and
checks the clear error (or the correct result); the kill test interrupts one run at random
moments of every stage and resumes it with the same call.

Runs reuse the compiled programs of the suite's `synthetic_fit` (same tile shape), so the file
costs about one fit plus re-scans.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import random
import shutil

import numpy as np
import pytest
from conftest import Kill, kill_at

from silkjax.io.images import read_image, write_exr, write_image
from silkjax.pipeline import FitSettings, PipelineError, fit_capture
from silkjax.pipeline.state import PARTIAL, InputChanged
from silkjax.pipeline.tiles import BOUNDS, OUT_OF_BOUNDS, clip_to_bounds, in_bounds
from silkjax_cli.main import main

SIZE = 64
SETTINGS = FitSettings(tile_rows=16)  # the suite's synthetic_fit: 4 tiles
MAPS = ("diffuse.exr", "alpha.exr", "beta.exr", "mu.exr", "n.exr", "normals.exr", "valid.exr")


def rows(d):
    with open(d / "frames.csv", newline="") as f:
        return list(csv.reader(f))


def write_rows(d, r):
    with open(d / "frames.csv", "w", newline="") as f:
        csv.writer(f).writerows(r)


def frame(d, kind, shot="open", k=0):
    r = [x for x in rows(d)[1:] if x[1] == kind and x[2] == shot][k]
    return r[0]


def rewrite(path, img, bits=16):
    st = os.stat(path)
    os.unlink(path)
    write_image(path, np.clip(img, 0, 1), bits=bits)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # same mtime: content is what counts


def fails(d, out, *needles, accept=(), exists=False):
    with pytest.raises(PipelineError) as e:
        fit_capture(d, out, SETTINGS, accept=accept)
    msg = str(e.value)
    for n in needles:
        assert n in msg, msg
    assert "\n" not in msg and "saturated" not in msg, msg
    assert out.exists() == exists, msg  # nothing left that looks like a run
    return msg


def passes_scan(d, out, accept):
    """The run gets past the scan's checks when they are accepted (killed right after)."""
    with pytest.raises(Kill):
        fit_capture(d, out, SETTINGS, accept=accept, checkpoint=kill_at("calibrate"))


# ---------------------------------------------------------------------------------------------
# 1 + must-show: kills at random moments of every stage resume bit-identical; edits are named


def _debris(out, rng):
    """What a SIGKILL leaves that an exception unwinds: a truncated map, a half-saved tile."""
    junk = [out / f"mu.tmp{rng.randrange(1000, 99999)}.exr", out / PARTIAL / "run.json.tmp"]
    if (out / PARTIAL / "tiles").is_dir():
        junk.append(out / PARTIAL / "tiles" / "tile_00003.npz.tmp.npz")
    for j in junk:
        j.write_bytes(b"\0" * 1000)
    return junk


def test_kills_at_random_moments_resume_bit_identical(
    ds, synthetic_fit, tmp_path, no_figure_drawing
):
    ref = synthetic_fit[0]
    rng = random.Random(18)
    frames = [r[0] for r in rows(ds)[1:]]
    # one random moment in each stage, in run order (a kill in a later stage needs the earlier
    # ones finished), plus one kill before any stage
    points = [
        "state",
        f"scan:{rng.choice(frames)}",
        "calibrate",
        rng.choice(["lights", "register"]),
        f"fit:{rng.randrange(4)}",
        f"maps:{rng.randrange(4)}",
        rng.choice(["report:previews", "report:figures"]),
        "summary",
    ]
    out = tmp_path / "out"
    seen = []
    for k, point in enumerate(points):
        with pytest.raises(Kill):
            fit_capture(ds, out, SETTINGS, checkpoint=kill_at(point))
        seen.append(point)
        _debris(out, rng)
        # an input edited between the kill and the resume is named, and nothing is fitted
        if (out / PARTIAL / "run.json").is_file():
            state = json.loads((out / PARTIAL / "run.json").read_text())
            target = (
                ds / frames[k % len(frames)]
                if state.get("frames")
                else ds / ("chart_reference.csv" if k % 2 else "ball_mask.png")
            )
            original = target.read_bytes()
            if target.suffix == ".tif":
                img = read_image(target)
                img[3, 5] = 0.5 * img[3, 5] + 0.01
                rewrite(target, img)
            elif target.suffix == ".png":
                img = read_image(target, colorspace="linear")
                img[0, 0] = 1 - img[0, 0]
                rewrite(target, img, bits=8)
            else:
                target.write_text(target.read_text().replace("0.", "0.0", 1))
            with pytest.raises(InputChanged, match=f"{target.name} changed since the interrupted"):
                fit_capture(ds, out, SETTINGS)
            target.write_bytes(original)
    lines: list[str] = []
    fit_capture(ds, out, SETTINGS, echo=lines.append)  # the same call, once more
    assert any("resuming" in x for x in lines), lines
    assert not (out / PARTIAL).exists()
    leftovers = [n for n in os.listdir(out) if ".tmp" in n]
    assert leftovers == [], leftovers
    for name in MAPS:
        np.testing.assert_array_equal(read_image(out / name), read_image(ref / name), err_msg=name)
    assert seen == points


def test_touched_frame_resumes_and_other_options_are_named(ds, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("calibrate"))
    os.utime(ds / frame(ds, "sample"))  # a new mtime, the same pixels: not a change
    with pytest.raises(PipelineError, match=r"other options \(max_steps was 50, now 20\)"):
        fit_capture(ds, out, FitSettings(tile_rows=16, max_steps=20))
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("lights"))


def test_frame_hash_kinds_old_states_resume_and_unknown_ones_are_refused(ds, tmp_path):
    """A run's state names how its frames were hashed (issue 14 item 3): XXH3-128 of the file
    bytes now; a state written before that field existed (SHA-256 of the decoded pixels) is
    checked its own way, so it resumes and still sees an edited frame; a kind this silkjax
    does not know is refused in one line, leaving the folder as it was."""
    import hashlib

    import xxhash

    from silkjax.io.capture import read_capture
    from silkjax.pipeline.scan import FRAME_HASH

    out = tmp_path / "out"
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("calibrate"))
    sp = out / PARTIAL / "run.json"
    state = json.loads(sp.read_text())
    assert state["frame_hash"] == FRAME_HASH
    cap = read_capture(ds)
    assert set(state["frames"]) == {f.file for f in cap.frames}
    for name, h in state["frames"].items():
        assert h == xxhash.xxh3_128((ds / name).read_bytes()).hexdigest(), name
    # the state of a run started before the field: the decoded pixels' SHA-256, no frame_hash
    legacy = {
        f.file: hashlib.sha256(
            read_image(f.path, channels=cap.channels[f.path]).tobytes()
        ).hexdigest()[:32]
        for f in cap.frames
    }
    old = {k: v for k, v in state.items() if k != "frame_hash"} | {"frames": legacy}
    sp.write_text(json.dumps(old))
    with pytest.raises(Kill):  # its frames check out: the run gets past the scan
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("lights"))
    assert json.loads(sp.read_text())["frames"] == legacy
    target = ds / frame(ds, "sample", k=2)
    original = target.read_bytes()
    img = read_image(target)
    img[3, 5] = 0.5 * img[3, 5] + 0.01
    rewrite(target, img)
    with pytest.raises(InputChanged, match=f"{target.name} changed since the interrupted"):
        fit_capture(ds, out, SETTINGS)
    target.write_bytes(original)
    sp.write_text(json.dumps(old | {"frame_hash": "blake3:future"}))
    before = sorted(os.listdir(out))
    with pytest.raises(InputChanged, match=r"hashed its frames as 'blake3:future'.*--force") as e:
        fit_capture(ds, out, SETTINGS)
    assert "\n" not in str(e.value)
    assert sorted(os.listdir(out)) == before and json.loads(sp.read_text())["frames"] == legacy


# ---------------------------------------------------------------------------------------------
# 2: implausible data stop before fitting, naming the frame and the evidence


def test_black_sample_frame(ds, tmp_path):
    f = frame(ds, "sample", k=3)
    rewrite(ds / f, np.zeros((SIZE, SIZE, 3)))
    msg = fails(ds, tmp_path / "o", f, "has no signal", "--accept no-signal")
    assert "mean level 0.0000" in msg
    passes_scan(ds, tmp_path / "o2", ["no-signal"])


def test_all_ps_frames_black(ds, tmp_path):
    for r in rows(ds)[1:]:
        if r[1] == "ps":
            rewrite(ds / r[0], np.zeros((SIZE, SIZE, 3)))
    fails(ds, tmp_path / "o", frame(ds, "ps"), "this ps frame has no signal")


def test_negative_float_frame(ds, tmp_path):
    r = rows(ds)
    i = next(k for k, x in enumerate(r) if x[1] == "sample")
    img = read_image(ds / r[i][0])
    img[10:12, 20:30] = -0.5
    r[i][0] = r[i][0].replace(".tif", ".exr")
    write_exr(ds / r[i][0], img, ["R", "G", "B"])
    write_rows(ds, r)
    # (the float frame is also another encoding: accepted here, to reach the pixel check)
    fails(ds, tmp_path / "o", r[i][0], "negative levels", "-0.5", accept=["encoding"])
    passes_scan(ds, tmp_path / "o2", ["encoding", "negative"])


def test_white_reference_at_a_tenth_of_its_level(ds, tmp_path):
    dark = read_image(ds / frame(ds, "dark")).mean(axis=(0, 1))
    for shot in ("open", "comb"):
        w = ds / frame(ds, "white", shot)
        img = read_image(w)
        rewrite(w, dark + 0.1 * (img - dark))
    fails(ds, tmp_path / "o", "white reference", "darker than", "--accept white-level")


def test_white_darker_than_the_chart_says(ds, tmp_path):
    """Only 60 % of its level: the sample views still look plausible, the chart does not."""
    for shot in ("open", "comb"):
        w = ds / frame(ds, "white", shot)
        dark = read_image(ds / frame(ds, "dark", shot)).mean(axis=(0, 1))
        img = read_image(w)
        rewrite(w, dark + 0.4 * (img - dark))
    fails(ds, tmp_path / "o", "white reference", "darker than its expected level", "chart")


def test_eight_bit_frame_among_sixteen_bit(ds, tmp_path):
    f = frame(ds, "sample", "comb", 2)
    rewrite(ds / f, read_image(ds / f), bits=8)
    fails(ds, tmp_path / "o", f, "pixel format uint8", "sRGB", "the other frames are uint16")


@pytest.mark.parametrize("factor", [1e-3, 8.0])
def test_wrong_exposure_of_one_frame(ds, tmp_path, factor):
    r = rows(ds)
    i = [k for k, x in enumerate(r) if x[1] == "sample" and x[2] == "open"][5]
    t = float(r[i][7]) * factor
    r[i][7] = f"{t:g}"
    # a dark at the stated exposure, so the manifest stays complete
    d = next(x for x in r if x[1] == "dark" and x[2] == "open")
    r.append([d[0].replace("dark_open_0", "dark_open_x"), "dark", "open", "", "", "", "", f"{t:g}"])
    shutil.copy(ds / d[0], ds / r[-1][0])
    write_rows(ds, r)
    fails(ds, tmp_path / "o", r[i][0], "exposure_s is likely wrong", "--accept exposure")


def test_chart_corners_on_the_wrong_area(ds, tmp_path):
    text = (ds / "capture.toml").read_text()
    start = text.index("corners = ")
    end = text.index("\n", start)
    # the grid turned by 180 degrees: every patch paired with another's reference (ΔE00 ~27)
    wrong = "corners = [[57.1, 53.9], [5.9, 53.9], [5.9, 9.1], [57.1, 9.1]]"
    (ds / "capture.toml").write_text(text[:start] + wrong + text[end:])
    fails(ds, tmp_path / "o", "capture.toml: [chart]", "leave-one-out", "--accept chart")


def test_clean_fit_has_no_pixel_outside_the_bounds(synthetic_fit):
    out, summary, _ = synthetic_fit
    v = read_image(out / "valid.exr", channels=["valid", "result"])
    valid = v[..., 0] > 0.5
    assert valid.mean() > 0.98
    for name, key in (("beta.exr", "beta"), ("mu.exr", "mu"), ("diffuse_bands.exr", "diffuse")):
        a = read_image(out / name)  # every pixel, the failed ones too (clipped)
        lo, hi = BOUNDS[key]
        assert np.all((a >= lo) & (a <= hi)), (name, a.min(), a.max())
    assert "out_of_bounds" in summary["results"]


def test_failed_parameters_are_clipped_to_the_bounds():
    beta = np.array([0.5, 1.7e19, -3.0, np.nan, np.inf], np.float32)
    c = clip_to_bounds(beta, "beta")
    assert c.dtype == np.float32 and c.tolist() == [0.5, 1e3, 0.0, 0.0, 1e3]
    d = np.array([[0.3, 2.0], [-1.0, 0.7]], np.float64)
    assert clip_to_bounds(d, "diffuse").tolist() == [[0.3, 1.5], [-0.02, 0.7]]


def test_out_of_bounds_parameters_are_not_valid():
    d = np.full((4, 6), 0.3, np.float32)
    beta = np.array([1.0, 5e18, 2.0, 0.5], np.float32)
    mu = np.array([0.2, 0.2, 40.0, 40.0], np.float32)
    result = np.array([0, 0, 0, 3], np.int8)  # the last saw no highlight: mu undetermined
    ok = in_bounds(d, beta, mu, np.full(4, 1.55), result)
    assert ok.tolist() == [True, False, False, True]
    assert OUT_OF_BOUNDS == 4


# ---------------------------------------------------------------------------------------------
# 3: an early kill or an error resumes with the same command, or leaves nothing


def test_error_in_a_stage_leaves_nothing_or_a_resumable_folder(ds, tmp_path):
    out = tmp_path / "o"
    with pytest.raises(RuntimeError):  # an error before any tile: what the run made is removed
        fit_capture(ds, out, SETTINGS, checkpoint=_raise_at("lights"))
    assert not out.exists()
    out.mkdir()  # a folder the user made stays, empty
    with pytest.raises(RuntimeError):
        fit_capture(ds, out, SETTINGS, checkpoint=_raise_at("calibrate"))
    assert os.listdir(out) == []
    with pytest.raises(RuntimeError):  # after tiles: resumable
        fit_capture(ds, out, SETTINGS, checkpoint=_raise_at("fit:1"))
    assert sorted(os.listdir(out / PARTIAL / "tiles")) == ["tile_00000.npz", "tile_00001.npz"]
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("fit:2"))  # resumed: no --force asked


def _raise_at(name):
    def hook(point):
        if point == name:
            raise RuntimeError(f"injected at {point}")

    return hook


# ---------------------------------------------------------------------------------------------
# 4: checks that need no pixels run before the output folder exists


def _toml(ds, old, new):
    p = ds / "capture.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new, 1))


def test_bad_reference_contents(ds, tmp_path):
    p = ds / "chart_reference.csv"
    lines = p.read_text().splitlines()
    cells = lines[5].split(",")
    cells[2] = "-0.5"
    lines[5] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")
    fails(ds, tmp_path / "o", "chart_reference.csv", "reflectance")


def test_unknown_patch_name(ds, tmp_path):
    _toml(ds, '"dark skin"', '"dark skinn"')
    fails(ds, tmp_path / "o", "chart_reference.csv", "no reference spectrum", "dark skinn")


def test_degenerate_corners(ds, tmp_path):
    text = (ds / "capture.toml").read_text()
    start = text.index("corners = ")
    end = text.index("\n", start)
    bad = "corners = [[5.9, 9.1], [5.9, 9.1], [57.1, 53.9], [5.9, 53.9]]"
    (ds / "capture.toml").write_text(text[:start] + bad + text[end:])
    fails(ds, tmp_path / "o", "[chart] corners", "coincide")


def test_empty_ball_mask(ds, tmp_path):
    rewrite(ds / "ball_mask.png", np.zeros((SIZE, SIZE, 3)), bits=8)
    fails(ds, tmp_path / "o", "ball_mask.png", "marks 0 pixels")


@pytest.mark.parametrize("t", ["1e39", "1e-46"])
def test_absurd_exposure(ds, tmp_path, capsys, t):
    r = rows(ds)
    for x in r[1:]:
        if x[2] == "open":
            x[7] = t
    write_rows(ds, r)
    out = tmp_path / "o"
    assert main(["fit", str(ds), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "not a plausible exposure" in err and "saturated" not in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


# ---------------------------------------------------------------------------------------------
# 5: the right diagnosis


def test_black_white_frame(ds, tmp_path):
    w = frame(ds, "white")
    rewrite(ds / w, np.zeros((SIZE, SIZE, 3)))
    fails(ds, tmp_path / "o", w, "the white reference has no signal: it is black")


def test_white_equal_to_dark(ds, tmp_path):
    w = frame(ds, "white")
    shutil.copy(ds / frame(ds, "dark"), ds / w)
    fails(ds, tmp_path / "o", w, "the white reference has no signal")


def test_dark_brighter_than_signal(ds, tmp_path):
    for k in range(2):
        rewrite(ds / frame(ds, "dark", k=k), np.full((SIZE, SIZE, 3), 0.9))
    fails(ds, tmp_path / "o", frame(ds, "white"), "is brighter than the frame itself", "swapped")


def test_black_chart(ds, tmp_path):
    c = frame(ds, "chart", "comb")
    rewrite(ds / c, read_image(ds / frame(ds, "dark", "comb")))
    fails(ds, tmp_path / "o", c, "this chart frame has no signal")


# ---------------------------------------------------------------------------------------------
# 6: one line instead of a traceback: a full disk


def test_disk_full_names_the_folder_and_the_space(ds, tmp_path, monkeypatch, capsys):
    real = np.savez
    calls = []

    def full(f, **arrays):
        calls.append(1)
        if len(calls) >= 3:  # two tiles fit, the third fills the disk half-way
            f.write(b"\0" * 4096)
            raise OSError(errno.ENOSPC, "No space left on device")
        real(f, **arrays)

    monkeypatch.setattr(np, "savez", full)
    out = tmp_path / "o"
    assert main(["fit", str(ds), "--out", str(out), "--quiet", "--tile-rows", "16"]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert f"{out}: no space left on the device" in err and "MB there" in err, err
    assert "the fitted tiles are kept" in err
    tiles = os.listdir(out / PARTIAL / "tiles")
    assert sorted(tiles) == ["tile_00000.npz", "tile_00001.npz"], tiles  # no .tmp.npz left


# ---------------------------------------------------------------------------------------------
# 7: --force removes what an earlier run wrote, and only that


def test_force_removes_an_earlier_runs_outputs(ds, synthetic_fit, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(synthetic_fit[0], out)
    shutil.copy(out / "mu.exr", out / "spectra.exr")  # as an earlier --full-spectra run left
    (out / "alpha.tmp4242.exr").write_bytes(b"\0" * 100)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(PipelineError, match="holds a finished fit"):
        fit_capture(ds, out, SETTINGS)
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, force=True, checkpoint=kill_at("state"))
    assert sorted(os.listdir(out)) == [PARTIAL, "notes.txt"]
    # a folder that holds no fit: --force writes into it but removes nothing of its own
    other = tmp_path / "other"
    (other / "previews").mkdir(parents=True)
    (other / "previews" / "mine.png").write_bytes(b"png")
    (other / "report.html").write_text("my report")
    with pytest.raises(RuntimeError):
        fit_capture(ds, other, SETTINGS, force=True, checkpoint=_raise_at("calibrate"))
    assert sorted(os.listdir(other)) == ["previews", "report.html"]
    assert (other / "previews" / "mine.png").is_file()


def test_ball_frames_of_swapped_lights(ds, tmp_path):
    """Two ball shots listed under each other's light angles: each light found on the ball is far
    further from its frames.csv angles than the ball's size allows; accepted, the run goes on."""
    r = rows(ds)
    ball = [k for k, x in enumerate(r) if x[1] == "ball" and x[2] == "open"]

    def direction(x):
        t, p = np.radians(float(x[3])), np.radians(float(x[4]))
        return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])

    a = ball[0]
    b = min(ball[1:], key=lambda k: direction(r[k]) @ direction(r[a]))  # the most different
    r[a][0], r[b][0] = r[b][0], r[a][0]
    write_rows(ds, r)
    msg = fails(
        ds, tmp_path / "o", "from frames.csv's angles", "locates it to about", "--accept lights"
    )
    assert r[a][0] in msg or r[b][0] in msg, msg
    with pytest.raises(Kill):
        fit_capture(ds, tmp_path / "a", SETTINGS, accept=["lights"], checkpoint=kill_at("lights"))


def test_space_estimate_counts_the_model_family_maps(synthetic_capture):
    """The disk-space estimate of the 'no space left' message grows by the model maps' channels."""
    from silkjax.io.capture import read_capture
    from silkjax.pipeline.reflection import map_files
    from silkjax.pipeline.run import _space_needed

    cap = read_capture(synthetic_capture)
    paper = _space_needed(cap, FitSettings())
    auto = _space_needed(cap, FitSettings(model="auto"))
    channels = sum(len(c) for c, _ in map_files(cap, FitSettings(model="auto")).values())
    assert channels > 10
    assert auto - paper == 2 * 4 * channels * SIZE * SIZE


def test_lights_found_in_the_scan_equal_the_lights_stages_own_read(ds):
    """The scan finds the light on each open ball frame in its one read (issue 14 item 3); the
    lights stage takes them and gives exactly what it computes from its own read of the ball
    frames, and falls back to that read when the scan found none (a rectified reader, a ball
    box that differs)."""
    from silkjax.io.capture import read_capture
    from silkjax.pipeline.checks import preflight
    from silkjax.pipeline.frames import FrameReader
    from silkjax.pipeline.lights import ball_box, calibrate_lights
    from silkjax.pipeline.progress import StageProgress
    from silkjax.pipeline.scan import scan

    cap = read_capture(ds)
    pre = preflight(cap)
    reader = FrameReader(cap)
    scan(cap, reader, StageProgress(None), ball_mask=pre.ball_mask)
    balls = cap.of("ball", "open")
    assert balls and set(reader.ball_lights) == {f.path for f in balls}
    box = ball_box(pre.ball_mask)
    assert all(b == box for b, _ in reader.ball_lights.values())
    fresh = calibrate_lights(cap, FrameReader(cap), mask=pre.ball_mask)
    # the stage must use the scan's directions: poisoned ones show up in its result
    poisoned = FrameReader(cap)
    poisoned.ball_lights = {p: (b, -L) for p, (b, L) in reader.ball_lights.items()}
    got = calibrate_lights(cap, poisoned, mask=pre.ball_mask, accept=["lights"])
    assert np.array_equal(got.lights, -fresh.lights)
    used = calibrate_lights(cap, reader, mask=pre.ball_mask)
    assert np.array_equal(used.lights, fresh.lights) and used.deviation_deg == fresh.deviation_deg
    # found in another box (another mask): read again
    reader.ball_lights = {p: ((0, 1, 0, 1), -L) for p, (_, L) in reader.ball_lights.items()}
    again = calibrate_lights(cap, reader, mask=pre.ball_mask)
    assert np.array_equal(again.lights, fresh.lights)


def test_chart_read_in_patch_bands_equals_the_whole_chart(ds):
    """The calibrate stage reads and corrects only the rows of the patches' central parts
    (issue 14 item 3): its patch responses equal `extract_patches` on the corrected rows of the
    whole chart, bit for bit."""
    import math

    from silkjax import chart
    from silkjax.io.capture import read_capture
    from silkjax.pipeline.calibrate import calibrate_chart
    from silkjax.pipeline.checks import preflight
    from silkjax.pipeline.frames import FrameReader

    cap = read_capture(ds)
    spec = cap.chart
    corners = np.asarray(spec.corners, float)
    y0 = max(0, int(math.floor(corners[:, 1].min())) - 1)
    y1 = min(cap.height, int(math.ceil(corners[:, 1].max())) + 2)
    reader = FrameReader(cap)
    imgs = []
    for shot in cap.shots:
        f = cap.of("chart", shot)[0]
        v, ok = reader.corrected(f, y0, y1, reader.white_level(shot, y0, y1))
        imgs.append(np.where(ok, v / max(math.cos(math.radians(f.theta_l)), 1e-6), np.nan))
    img = np.nan_to_num(np.concatenate(imgs, axis=2), nan=-1.0)
    whole = chart.extract_patches(img, corners - [0.0, y0], spec.rows, spec.cols)
    got = calibrate_chart(cap, FrameReader(cap), reference=preflight(cap).reference)
    assert np.array_equal(got.chart.responses, whole.means)
    assert np.array_equal(np.asarray(got.calibration.noise_std), whole.noise_std.astype(np.float32))
