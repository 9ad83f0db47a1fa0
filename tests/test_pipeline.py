"""`silkjax fit` end to end on a small synthetic capture: recovery of the ground truth, the
outputs, resuming a killed run, and bad datasets (each a clear error, no complete-looking output)."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil

import numpy as np
import pytest

from silkjax.io.images import read_image, write_exr, write_image
from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture
from silkjax.pipeline import FitSettings, PipelineError, fit_capture
from silkjax.pipeline.recovery import THRESHOLDS, recovery
from silkjax_cli.main import main

SIZE = 64
TILE_ROWS = 16  # 4 tiles: resuming is exercised
SETTINGS = FitSettings(tile_rows=TILE_ROWS)


def silk(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def dataset(synthetic_capture):
    return synthetic_capture


@pytest.fixture(scope="module")
def fitted(synthetic_fit):
    return synthetic_fit


def test_recovers_the_ground_truth(dataset, fitted):
    out, summary, _ = fitted
    r = recovery(str(dataset), str(out))
    # the targets: dE00 <= 1.5 (D65), normals <= 2 deg, beta and mu <= 5 % (median, on
    # pixels whose highlight was observed)
    for k, limit in THRESHOLDS.items():
        assert r[k] <= limit, (k, r[k])
    assert r["valid_fraction"] > 0.98
    assert r["highlight_observed_fraction"] > 0.5
    assert summary["valid_pixels"] == round(r["valid_fraction"] * SIZE * SIZE)


def test_outputs_are_complete_and_finite(fitted):
    out, summary, lines = fitted
    maps = json.loads((out / "maps.json").read_text())
    assert maps["schema"] == "silkjax.maps/1"
    for name, spec in maps["maps"].items():
        img = read_image(out / name, channels=spec["channels"])
        assert img.shape == (SIZE, SIZE, len(spec["channels"])), name
        assert np.all(np.isfinite(img)), name
    n = read_image(out / "normals.exr", channels=["N.x", "N.y", "N.z"])
    np.testing.assert_allclose(np.linalg.norm(n, axis=2), 1.0, atol=1e-4)
    assert json.loads((out / "calibration.json").read_text())["schema"] == "silkjax.calibration/1"
    report = (out / "report.html").read_text()

    shown = set(re.findall(r"previews/([A-Za-z0-9_]+\.png)", report))
    for img in ("render.png", "fit_curves.png", "chart_spectra.png", "needle_map.png"):
        assert img in shown, img
    for img in shown:  # every figure the report shows was written
        assert (out / "previews" / img).is_file(), img
    assert not (out / ".partial").exists()
    doc = json.loads((out / "summary.json").read_text())
    assert doc["pixels"] == SIZE * SIZE and set(doc["timings_s"]) >= {"scan", "fit", "calibrate"}
    assert any("lights from the mirrored ball" in x for x in lines)
    # the dataset was only read
    assert doc["lights"]["source"] == "mirrored ball"


def test_maps_are_compressed_by_the_per_map_rule(fitted, tmp_path):
    """Each map's OpenEXR compression is `maps.map_compression`'s (none for the noisy fitted
    floats, zip where it saves >= 10 %), and its values are those a zip file of the same
    pixels holds, bit for bit (issue 14 item 3)."""
    import OpenImageIO as oiio

    from silkjax.pipeline.maps import map_compression

    out = fitted[0]
    maps = json.loads((out / "maps.json").read_text())["maps"]
    seen = set()
    for name, spec in maps.items():
        inp = oiio.ImageInput.open(str(out / name))
        stored = inp.spec().get_string_attribute("compression")
        inp.close()
        want = map_compression(name, fit_n=False)
        assert stored == want.split(":")[0], (name, stored, want)
        seen.add(stored)
        img = read_image(out / name, channels=spec["channels"])
        write_exr(tmp_path / name, img, spec["channels"], compression="zip")
        back = read_image(tmp_path / name, channels=spec["channels"])
        assert back.tobytes() == img.tobytes(), name
    assert seen == {"none", "zip"}
    assert map_compression("n.exr", fit_n=True) == "none"
    assert map_compression("n.exr", fit_n=False) == "zip"


def test_killed_run_resumes_from_finished_tiles(
    dataset, fitted, tmp_path, monkeypatch, no_figure_drawing
):
    import silkjax.pipeline.state as pl

    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        fit_capture(dataset, out, SETTINGS, stop_after_tiles=2)
    tiles = sorted(os.listdir(out / ".partial" / "tiles"))
    assert tiles == ["tile_00000.npz", "tile_00001.npz"]
    assert not (out / "summary.json").exists() and not (out / "mu.exr").exists()
    # other options make another run: refused without --force
    with pytest.raises(
        PipelineError, match="unfinished fit of another dataset or with other options"
    ):
        fit_capture(dataset, out, FitSettings(tile_rows=TILE_ROWS, max_steps=20))
    saved: list[str] = []
    real_save = pl.save_npz

    def spy(path, **arrays):
        saved.append(os.path.basename(path))
        real_save(path, **arrays)

    monkeypatch.setattr(pl, "save_npz", spy)
    lines: list[str] = []
    fit_capture(dataset, out, SETTINGS, echo=lines.append)
    assert any("resuming: 2 of 4 tiles" in x for x in lines)
    assert saved == ["tile_00002.npz", "tile_00003.npz"]  # finished tiles are not refitted
    ref = fitted[0]
    for name in ("mu.exr", "beta.exr", "normals.exr", "diffuse.exr", "valid.exr"):
        np.testing.assert_array_equal(read_image(out / name), read_image(ref / name), err_msg=name)


def test_refuses_finished_output_and_output_inside_dataset(dataset, fitted, capsys):
    out = fitted[0]
    assert silk("fit", dataset, "--out", out, "--quiet") == 1
    assert "holds a finished fit; pass --force" in capsys.readouterr().err
    assert silk("fit", dataset, "--out", dataset / "results", "--quiet") == 1
    assert "inside the dataset" in capsys.readouterr().err
    assert not (dataset / "results").exists()


@pytest.fixture(scope="module")
def cli_fit(dataset, tmp_path_factory):
    """`silkjax fit --full-spectra` of the dataset, as the command line runs it: (folder, exit
    status, printed text). Shared: the summary test and the library's test compare against it."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("cli") / "cli"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = silk(
            "fit", dataset, "--out", out, "--quiet", "--tile-rows", TILE_ROWS, "--full-spectra"
        )
    return out, rc, buf.getvalue()


def test_cli_fit_prints_summary(cli_fit):
    out, rc, text = cli_fit
    assert rc == 0
    assert "valid" in text and "median mu" in text and "report.html" in text
    s = read_image(out / "spectra.exr")
    assert s.shape == (SIZE, SIZE, 61)


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    d = tmp_path_factory.mktemp("shifted") / "ds"
    write_synthetic_capture(d, SimulationOptions(SIZE, SIZE, views=32, comb_shift=(0.6, -0.4)))
    return d


def test_comb_shift_is_measured_and_aligned(shifted, fitted, tmp_path, no_figure_drawing):
    out = tmp_path / "aligned"
    lines: list[str] = []
    s = fit_capture(shifted, out, FitSettings(tile_rows=TILE_ROWS, align=True), echo=lines.append)
    np.testing.assert_allclose(s["registration"]["median_shift_px"], [0.6, -0.4], atol=0.1)
    assert any("comb shot offset from open: dy=+0.6" in x and "aligned" in x for x in lines)
    # the default, align="auto", aligns this 0.6 px offset (above 0.25 px) and nothing else
    out3 = tmp_path / "auto"
    auto = fit_capture(shifted, out3, FitSettings(tile_rows=TILE_ROWS), echo=lambda m: None)
    assert auto["registration"]["aligned"] and not fitted[1]["registration"]["aligned"]
    for name in ("beta.exr", "diffuse.exr"):
        np.testing.assert_array_equal(read_image(out3 / name), read_image(out / name))
    aligned = recovery(str(shifted), str(out))
    # the misregistration costs colour accuracy at thread edges; --align gives it back
    out2 = tmp_path / "not_aligned"
    lines2: list[str] = []
    fit_capture(shifted, out2, FitSettings(tile_rows=TILE_ROWS, align=False), echo=lines2.append)
    assert any("pass --align on to correct it" in x for x in lines2)
    raw = recovery(str(shifted), str(out2))
    assert aligned["delta_e00_mean"] < 0.7 * raw["delta_e00_mean"], (aligned, raw)
    assert aligned["mu_rel_err_median"] < raw["mu_rel_err_median"]
    # (the simulation's thread edges are sharp, unblurred by a lens: resampling them twice keeps
    # the aligned result above the unshifted capture's ~1.5)


# ---------------------------------------------------------------------------------------------
# bad datasets: a clear error naming the problem, exit status 1, no output that looks complete


def _copy(dataset, tmp_path):
    d = tmp_path / "bad"
    shutil.copytree(dataset, d)
    return d


def _rows(d):
    with open(d / "frames.csv", newline="") as f:
        return list(csv.reader(f))


def _write_rows(d, rows):
    with open(d / "frames.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)


def _first_sample(rows):
    return next(i for i, r in enumerate(rows) if r[1] == "sample")


def _fails(d, tmp_path, capsys, *needles, options=()):
    out = tmp_path / "out"
    assert silk("fit", d, "--out", out, "--quiet", *options) == 1
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not (out / "summary.json").exists() and not (out / "mu.exr").exists()
    return err


def test_missing_image(dataset, tmp_path, capsys):
    d = _copy(dataset, tmp_path)
    rows = _rows(d)
    i = _first_sample(rows)
    os.unlink(d / rows[i][0])
    _fails(d, tmp_path, capsys, "frames.csv:", f"file '{rows[i][0]}' not found")


def test_wrong_image_size(dataset, tmp_path, capsys):
    d = _copy(dataset, tmp_path)
    rows = _rows(d)
    i = _first_sample(rows)
    os.unlink(d / rows[i][0])
    write_image(d / rows[i][0], np.zeros((SIZE, SIZE + 8, 3)), bits=16)
    _fails(d, tmp_path, capsys, f"frames.csv:{i + 1}", f"is {SIZE + 8}x{SIZE}", "same size")


def test_path_escaping_the_folder(dataset, tmp_path, capsys):
    d = _copy(dataset, tmp_path)
    rows = _rows(d)
    i = _first_sample(rows)
    shutil.copy(d / rows[i][0], tmp_path / "outside.tif")
    rows[i][0] = "../outside.tif"
    _write_rows(d, rows)
    _fails(d, tmp_path, capsys, f"frames.csv:{i + 1}", "leads outside the dataset folder")


def test_nan_pixels(dataset, tmp_path, capsys):
    d = _copy(dataset, tmp_path)
    rows = _rows(d)
    i = _first_sample(rows) + 4
    img = read_image(d / rows[i][0])
    img[10, 20, 1] = np.nan
    rows[i][0] = rows[i][0].replace(".tif", ".exr")
    write_exr(d / rows[i][0], img, ["R", "G", "B"])
    _write_rows(d, rows)
    # (an EXR among 16-bit TIFFs is another encoding: accepted, to reach the pixels)
    _fails(
        d,
        tmp_path,
        capsys,
        rows[i][0],
        f"line {i + 1}",
        "non-finite",
        "row 10, column 20",
        options=("--accept", "encoding"),
    )


def test_all_saturated_frame(dataset, tmp_path, capsys):
    d = _copy(dataset, tmp_path)
    rows = _rows(d)
    i = _first_sample(rows) + 2
    os.unlink(d / rows[i][0])
    write_image(d / rows[i][0], np.ones((SIZE, SIZE, 3)), bits=16)
    _fails(d, tmp_path, capsys, rows[i][0], "saturated", "shorter exposure")


def test_no_chart(dataset, tmp_path, capsys):
    d = _copy(dataset, tmp_path)
    text = (d / "capture.toml").read_text()
    start = text.index("[chart]")
    end = text.index("[ball]")
    (d / "capture.toml").write_text(text[:start] + text[end:])
    _fails(d, tmp_path, capsys, "capture.toml", "no [chart] table", "colour chart")


def test_cli_simulate_writes_a_readable_dataset(tmp_path, capsys):
    from silkjax.io.capture import read_capture

    out = tmp_path / "sim"
    assert (
        silk(
            "simulate",
            out,
            "--size",
            "48x40",
            "--views",
            "4",
            "--ps-lights",
            "4",
            "--weave",
            "twill",
        )
        == 0
    )
    cap = read_capture(out)
    assert (cap.width, cap.height) == (48, 40) and len(cap.sample_geometries()) == 4
    assert (out / "truth" / "truth.exr").is_file()
    assert silk("simulate", out, "--size", "32") == 1
    assert "never overwritten" in capsys.readouterr().err
    rgb = tmp_path / "rgb"
    assert (
        silk("simulate", rgb, "--size", "32", "--views", "4", "--ps-lights", "4", "--bands", "3")
        == 0
    )
    cap = read_capture(rgb)
    assert cap.bands == ("open.R", "open.G", "open.B") and not cap.of("sample", "comb")


def test_cli_demo_prints_recovery(tmp_path, capsys, no_figure_drawing):
    out = tmp_path / "demo"
    assert silk("demo", out, "--size", "64", "--views", "32") == 0
    text = capsys.readouterr().out
    assert "recovery against the ground truth" in text and "NOT met" not in text
    r = json.loads((out / "recovery.json").read_text())
    assert all(r["passed"].values())
    assert (out / "fit" / "report.html").is_file() and (out / "dataset" / "capture.toml").is_file()


def test_a_few_saturated_white_pixels_are_masked_not_fatal(dataset, tmp_path, capsys):
    from silkjax.io.capture import read_capture
    from silkjax.pipeline.frames import FrameReader

    d = _copy(dataset, tmp_path)
    rows = _rows(d)
    i = next(k for k, r in enumerate(rows) if r[1] == "white" and r[2] == "open")
    img = read_image(d / rows[i][0])
    img[5, 7] = 1.0  # a hot pixel
    os.unlink(d / rows[i][0])
    write_image(d / rows[i][0], img, bits=16)
    cap = read_capture(d)
    reader = FrameReader(cap)
    level = reader.white_level("open", 0, SIZE)
    assert np.all(level[5, 7] == 0) and np.all(level[5, 8] > 0)
    v, ok = reader.corrected(cap.of("sample", "open")[0], 0, SIZE, level)
    assert not ok[5, 7].any() and ok[5, 8].all() and np.all(np.isfinite(v))
    # many saturated white pixels are a bad white frame
    img[:20] = 1.0
    os.unlink(d / rows[i][0])
    write_image(d / rows[i][0], img, bits=16)
    _fails(d, tmp_path, capsys, rows[i][0], "white reference is saturated", "shorter exposure")


def test_fit_capture_from_python_reports_through_callbacks(synthetic_fit_run, cli_fit):
    """The library entry point, without the command line (the suite's `synthetic_fit`, its
    callbacks recorded): no printing of its own, progress through the callback, the same maps
    as the command's run (`silkjax fit`, :func:`cli_fit`)."""
    from silkjax.pipeline import PARTIAL

    run = synthetic_fit_run
    calls, lines, summary, out = run.calls, run.lines, run.summary, run.out
    assert run.printed == ""  # the library never prints
    stages = [c[0] for c in calls]
    for s in ("scan", "calibrate", "fit", "write maps", "report"):
        assert s in stages, stages
        last = [c for c in calls if c[0] == s][-1]
        assert last[1] == last[2], last  # every stage reports its end
    assert any(c[0] == "fit" and c[3] == "px" and c[2] == SIZE * SIZE for c in calls)
    assert any("spectral calibration" in x for x in lines)
    assert summary["pixels"] == SIZE * SIZE and (out / "summary.json").is_file()
    assert not (out / PARTIAL).exists()
    for name in ("mu.exr", "beta.exr", "valid.exr"):
        np.testing.assert_array_equal(read_image(out / name), read_image(cli_fit[0] / name))


def test_tiles_are_sized_by_memory_and_the_stage_reports_its_speed(fitted):
    from silkjax.pipeline.tiles import TILE_MEMORY, tile_rows_for

    # 32 views x 6 bands: ~9 kB a pixel in the fit, so 512 MiB holds ~58k pixels
    assert tile_rows_for(2048, 2048, 32, 6) == (TILE_MEMORY // (32 * 6 * 48)) // 2048
    assert tile_rows_for(64, 64, 32, 6) == 64  # a small capture is one tile
    assert tile_rows_for(16384, 16384, 200, 6) == 1  # at least a row
    assert tile_rows_for(512, 512, 32, 6, budget=2**20) == 4096 // 512  # at least 4096 px
    fs = fitted[1]["fit_stage"]
    assert fs["tiles_fitted"] == 4 and fs["tile_pixels"] == 16 * SIZE
    assert fs["kernel_px_per_s"] > 0 and fs["stage_over_kernel"] > 0


def test_recovery_reports_the_fibre_direction_modulo_180_degrees(
    synthetic_capture, synthetic_fit, tmp_path
):
    """With truth/sheen.exr and fibre.exr, recovery gives the fibre direction's median error,
    directions modulo 180 deg, pixels of another model (-1) left out."""
    import shutil

    from silkjax.io.images import write_exr
    from silkjax.io.synthetic import SHEEN_CHANNELS
    from silkjax.pipeline.recovery import FIBRE_THRESHOLD_DEG, recovery_table

    out, _, _ = synthetic_fit
    ds, fit = tmp_path / "ds", tmp_path / "fit"
    shutil.copytree(synthetic_capture, ds)
    shutil.copytree(out, fit)
    H = W = 64
    rng = np.random.default_rng(3)
    true = rng.uniform(0, np.pi, (H, W))
    sheen = np.zeros((H, W, len(SHEEN_CHANNELS)), np.float32)
    sheen[..., 3] = true
    write_exr(ds / "truth" / "sheen.exr", sheen, SHEEN_CHANNELS)
    # 1.5 deg off either way; added to pi on one half: the same direction, the other way round
    err = np.radians(np.where(np.arange(W) % 2 == 0, 1.5, -1.5))[None, :].repeat(H, 0)
    fitted = np.mod(true + err + np.pi * (np.arange(H)[:, None] % 2), np.pi)
    fitted[:, :24] = -1.0  # another model chosen there: left out (else ~45 deg errors)
    write_exr(fit / "fibre.exr", fitted[..., None].astype(np.float32), ["fibre_angle"])
    r = recovery(str(ds), str(fit))
    assert r["fibre_error_median_deg"] == pytest.approx(1.5, abs=0.01)
    assert 0 < r["fibre_pixels"] <= H * (W - 24)
    assert r["passed"]["fibre_error_median_deg"] == (1.5 <= FIBRE_THRESHOLD_DEG)
    assert "fibre angle: median error" in recovery_table(r)


@pytest.mark.parametrize("align", [False, True])
def test_tile_program_matches_the_frame_by_frame_correction(shifted, align, monkeypatch):
    """The fit stage's one compiled correction per tile (tiles.load_tile) gives what correcting
    frame by frame does (load_tile_frames): the same values (the translated comb shots to float
    rounding), masks and padding, every tile including the short last one; with the comb
    translation's halo each frame is still opened once (overlapping rows kept, not re-decoded);
    the raw rows' buffers, reused from tile to tile, leave nothing of one tile in the next."""
    from silkjax.io import images
    from silkjax.io.capture import read_capture
    from silkjax.pipeline.frames import FrameReader
    from silkjax.pipeline.tiles import FitContext, _tile_program, load_tile, load_tile_frames

    cap = read_capture(shifted)
    L, V = cap.sample_directions()
    rows = 24  # 64 rows: tiles of 24, 24 and 16 (padded)
    ctx = FitContext(
        tile_pixels=rows * SIZE, shift=np.array([0.6, -0.4], np.float32) if align else None,
        geometries=cap.sample_geometries(), L=L, V=V, lights=None, calibration=None,
        illuminant=None, cmfs=None, sample_pixels=[], settings=SETTINGS,
    )  # fmt: skip
    opened = []
    real_init = images.RowReader.__init__
    monkeypatch.setattr(
        images.RowReader, "__init__", lambda s, p, **k: opened.append(p) or real_init(s, p, **k)
    )
    fast, slow = FrameReader(cap), FrameReader(cap)
    compiled = _tile_program()._cache_size()
    for y0 in range(0, SIZE, rows):
        y1 = min(SIZE, y0 + rows)
        n = len(opened)
        a = load_tile(cap, fast, ctx, y0, y1, SETTINGS)
        if y0 > 0:  # every frame was opened by the first tile and is read on, never reopened
            assert len(opened) == n, opened[n:]
        b = load_tile_frames(cap, slow, ctx, y0, y1, SETTINGS)
        P = (y1 - y0) * SIZE
        for k in ("y", "w", "Y", "Wt"):
            u, v = getattr(a, k), getattr(b, k)
            assert u.shape == v.shape and u.dtype == v.dtype == np.float32, k
            assert not np.any(u[P:]), k  # padding is zero
            if align and k == "y":
                np.testing.assert_allclose(u, v, rtol=2e-6, atol=1e-7, err_msg=k)
            else:
                np.testing.assert_array_equal(u, v, err_msg=k)
        assert a.w[:P].mean() > 0.9 and a.Y[:P].max() > 0.05  # real observations, not zeros
        raw = ctx.scratch["raw"]  # the raw-row buffers kept for the next tile: no output in them
        assert not any(np.may_share_memory(getattr(a, k), r) for k in ("y", "w", "Y", "Wt") for r in raw)  # fmt: skip
        if y0 == 0:
            first = a
    # the first tile again, into the buffers the last one filled: the same bits
    again = load_tile(cap, FrameReader(cap), ctx, 0, rows, SETTINGS)
    for k in ("y", "w", "Y", "Wt"):
        np.testing.assert_array_equal(getattr(again, k), getattr(first, k), err_msg=k)
    fast.close(), slow.close()
    assert _tile_program()._cache_size() == compiled + 1  # one compile for every tile


def test_solver_setting_and_its_errors(dataset, fitted, tmp_path, capsys, monkeypatch):
    """`--solver` / FitSettings.solver: unknown values and a native kernel that cannot run
    stop before anything is written, naming --solver; the default "auto" takes the native
    kernel where it covers the fit and batched otherwise, saying why, records the kernel that
    ran, and keeps a resumed run's kernel; a tile fitted with solver="batched" agrees with the
    default fit."""
    import dataclasses

    from silkjax.pipeline.settings import check_solver, resolve_solver

    assert FitSettings().solver == "auto"
    with pytest.raises(
        PipelineError, match=r"--solver simd: expected one of auto, batched, native"
    ):
        fit_capture(dataset, tmp_path / "o1", dataclasses.replace(SETTINGS, solver="simd"))
    assert not (tmp_path / "o1").exists()
    err = _fails(dataset, tmp_path, capsys, "--solver native", "--model auto", "--solver batched",
                 options=("--solver", "native", "--model", "auto"))  # fmt: skip
    assert "Traceback" not in err
    for s, kernel, why in (
        (dataclasses.replace(SETTINGS, model="auto"), "batched", "--model auto"),
        (dataclasses.replace(SETTINGS, specular="per_band"), "batched", "per_band"),
        (dataclasses.replace(SETTINGS, solver="batched"), "batched", ""),
    ):
        r, w = resolve_solver(s, False)
        assert r.solver == kernel and why in w, (s, r.solver, w)
    # a resumed run keeps the kernel it was started with
    assert resolve_solver(SETTINGS, False, resumed="batched")[0].solver == "batched"
    native = pytest.importorskip("silkjax.native", reason="this checkout has no silkjax.native")

    def unavailable():
        raise native.NativeUnavailableError("no C++ compiler found (install g++)")

    monkeypatch.setattr(native, "require", unavailable)
    err = _fails(dataset, tmp_path, capsys, "--solver native: the native kernel is not available",
                 "no C++ compiler found", "--solver batched", options=("--solver", "native"))  # fmt: skip
    r, w = resolve_solver(SETTINGS, False)  # auto falls back, saying why
    assert r.solver == "batched" and "no C++ compiler found" in w
    with pytest.raises(PipelineError, match=r"--solver native: .*per-band"):
        check_solver(dataclasses.replace(SETTINGS, solver="native", specular="per_band"), False)
    monkeypatch.undo()
    if not native.available():
        pytest.skip("the native kernel cannot be built here")
    import jax

    # with an accelerator as JAX's default device, auto leaves the fit to the JAX kernel there;
    # an explicit --solver native still runs on the host CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    r, w = resolve_solver(SETTINGS, False)
    assert r.solver == "batched" and "gpu" in w, w
    check_solver(dataclasses.replace(SETTINGS, solver="native"), False)
    monkeypatch.undo()
    ref, summary, lines = fitted
    # the default fit ran the native kernel, said so, and recorded it (not "auto")
    assert summary["solver"]["kernel"] == "native" and summary["settings"]["solver"] == "native"
    assert any(x.startswith("fit kernel: native (auto") for x in lines), lines
    # the default --ps-method suv has no native kernel: the normals ran in JAX, said so
    assert summary["normals_kernel"] == {
        "method": "suv",
        "kernel": "jax",
        "why": "--ps-method suv runs in JAX",
    }, summary.get("normals_kernel")
    assert "photometric-stereo kernel: jax (--ps-method suv runs in JAX)" in lines, lines
    out = tmp_path / "batched"

    class Stop(Exception):
        pass

    def stop(name):
        if name == "fit:0":
            shutil.copy(out / ".partial" / "tiles" / "tile_00000.npz", tmp_path / "t0.npz")
            raise Stop

    with pytest.raises(Stop):
        fit_capture(dataset, out, dataclasses.replace(SETTINGS, solver="batched"), checkpoint=stop)
    # resuming with the default keeps the run's batched kernel instead of refusing the options
    said: list[str] = []

    def at_state(name):
        if name == "state":
            raise Stop

    with pytest.raises(Stop):
        fit_capture(dataset, out, SETTINGS, checkpoint=at_state, echo=said.append)
    assert "fit kernel: batched (auto: resuming a run fitted with batched)" in said, said
    # a first use on this machine says so before the native kernel's one-time build
    monkeypatch.setattr(native, "needs_build", lambda: True)
    said.clear()
    with pytest.raises(Stop):
        fit_capture(dataset, tmp_path / "fresh", SETTINGS, checkpoint=at_state, echo=said.append)
    assert said[0].startswith("building the native fit kernel"), said
    said.clear()  # an explicit --solver native says so too
    check_solver(dataclasses.replace(SETTINGS, solver="native"), False, echo=said.append)
    assert len(said) == 1 and said[0].startswith("building the native fit kernel"), said
    monkeypatch.undo()
    t = np.load(tmp_path / "t0.npz")
    beta = read_image(ref / "beta.exr")[:TILE_ROWS].reshape(-1)
    mu = read_image(ref / "mu.exr")[:TILE_ROWS].reshape(-1)
    ref_valid = read_image(ref / "valid.exr", channels=["valid"])[:TILE_ROWS, :, 0] > 0.5
    ok = t["valid"].astype(bool) & ref_valid.reshape(-1)
    assert ok.mean() > 0.9
    # the same algorithm: the same fits up to the stopping rule's tolerance
    assert np.median(np.abs(t["beta"][ok] - beta[ok]) / beta[ok]) < 0.01
    assert np.median(np.abs(t["mu"][ok] - mu[ok]) / mu[ok]) < 0.01
