"""RAW input through rawpy/LibRaw (silkjax.io.raw) on synthetic DNGs written by write_dng."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rawpy")

from silkjax.io.errors import DataError  # noqa: E402
from silkjax.io.raw import read_raw, write_dng  # noqa: E402

BLACK, WHITE = 512, 16383


def _bayer(levels: tuple[float, float, float], H=32, W=48) -> np.ndarray:
    """RGGB raw counts of a flat patch whose R, G, B photosites see `levels` (fractions of
    the range between black and white)."""
    r, g, b = levels
    cfa = np.empty((H, W))
    cfa[0::2, 0::2] = r
    cfa[0::2, 1::2] = g
    cfa[1::2, 0::2] = g
    cfa[1::2, 1::2] = b
    return BLACK + cfa * (WHITE - BLACK)


@pytest.mark.parametrize("demosaic", ["linear", "half"])
def test_raw_is_linear_black_subtracted_and_not_white_balanced(tmp_path, demosaic):
    colour = np.array([0.5, 1.0, 0.3])  # unequal channels: a white balance would change them
    out = []
    scales = [0.0, 0.1, 0.25, 0.5, 0.8]
    for k, s in enumerate(scales):
        p = tmp_path / f"f{k}.dng"
        write_dng(p, _bayer(tuple(s * colour)), black_level=BLACK, white_level=WHITE)
        r = read_raw(p, demosaic=demosaic)
        assert r.demosaic == demosaic and r.pattern == "RGGB"
        assert r.black_level == (BLACK,) * 4 and r.white_level == WHITE
        h, w = r.rgb.shape[:2]
        assert (h, w) == ((32, 48) if demosaic == "linear" else (16, 24))
        out.append(r.rgb[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4].reshape(-1, 3).mean(0))
    out = np.asarray(out)
    # 0 at the black level, and exactly proportional to the light (16-bit steps: 2e-5)
    np.testing.assert_allclose(out, np.outer(scales, colour), atol=1e-4)


def test_half_demosaic_averages_the_two_greens(tmp_path):
    """``demosaic="half"``: one pixel per 2x2 cell, R and B as measured, G the mean of the
    cell's two green photosites (docs/capture-format.md)."""
    cfa = _bayer((0.1, 0.2, 0.3))
    cfa[1::2, 0::2] = BLACK + 0.6 * (WHITE - BLACK)  # the second green sees 0.6
    write_dng(tmp_path / "g.dng", cfa)
    rgb = read_raw(tmp_path / "g.dng", demosaic="half").rgb
    np.testing.assert_allclose(rgb.reshape(-1, 3).mean(0), [0.1, 0.4, 0.3], atol=1e-4)


def test_raw_metadata_and_its_absence(tmp_path):
    p = tmp_path / "m.dng"
    write_dng(p, _bayer((0.2, 0.2, 0.2)), exposure_s=0.02, iso=200)
    r = read_raw(p)
    assert r.exposure_s == pytest.approx(0.02, rel=1e-6) and r.iso == 200
    q = tmp_path / "n.dng"
    write_dng(q, _bayer((0.2, 0.2, 0.2)))
    r = read_raw(q)
    assert r.exposure_s is None and r.iso is None
    with pytest.raises(FileExistsError):
        write_dng(q, _bayer((0.2, 0.2, 0.2)))


def test_raw_bad_input(tmp_path):
    with pytest.raises(DataError, match="RAW file not found"):
        read_raw(tmp_path / "missing.nef")
    bad = tmp_path / "bad.cr2"
    bad.write_bytes(b"this is not a raw file" * 10)
    with pytest.raises(DataError, match=r"bad\.cr2: not a RAW file LibRaw can read") as e:
        read_raw(bad)
    assert "\n" not in str(e.value)
    p = tmp_path / "ok.dng"
    write_dng(p, _bayer((0.2, 0.2, 0.2)))
    with pytest.raises(DataError, match="demosaic = 'ahd'"):
        read_raw(p, demosaic="ahd")
    with pytest.raises(ValueError, match="even height and width"):
        write_dng(tmp_path / "odd.dng", np.zeros((3, 4)))


def test_linear_dng_is_read_as_stored(tmp_path):
    """A linear (already demosaiced) DNG: (counts − black) / (white − black), no demosaic."""
    from silkjax.io.images import RowReader, image_info, read_image

    rng = np.random.default_rng(0)
    v = rng.uniform(0, 1, (24, 30, 3))
    p = tmp_path / "lin.dng"
    write_dng(p, 1024 + v * (65535 - 1024), black_level=1024, white_level=65535, iso=100)
    r = read_raw(p)
    assert r.pattern == "" and r.rgb.shape == (24, 30, 3) and r.iso == 100
    # 0.5 count in the file plus LibRaw's rounding to 16 bits
    np.testing.assert_allclose(r.rgb, v, atol=2.5e-5)
    # the image readers route RAW files by extension, in any case and channel order
    q = tmp_path / "LIN.DNG"
    q.write_bytes(p.read_bytes())
    info = image_info(q)
    assert (info.width, info.height, info.channels, info.format) == (30, 24, ("R", "G", "B"), "raw")
    np.testing.assert_array_equal(read_image(q), r.rgb)
    np.testing.assert_array_equal(
        read_image(q, rows=(5, 9), channels=["B", "R"]), r.rgb[5:9, :, [2, 0]]
    )
    rr = RowReader(q, channels=("R", "G", "B"))
    try:
        assert (rr.width, rr.height) == (30, 24)
        got = np.concatenate([rr.read(0, 10), rr.read(10, 24)])
    finally:
        rr.close()
    np.testing.assert_array_equal(got, r.rgb)
    with pytest.raises(DataError, match=r"LIN\.DNG: rows \(20, 30\) outside"):
        read_image(q, rows=(20, 30))
    with pytest.raises(DataError, match=r"channels \['N.x'\] not in the image"):
        RowReader(q, channels=("N.x",))


def test_image_readers_name_an_unreadable_raw(tmp_path):
    from silkjax.io.images import RowReader, image_info, read_image

    bad = tmp_path / "frame.nef"
    bad.write_bytes(b"\0" * 4096)
    for f in (image_info, read_image, RowReader):
        with pytest.raises(DataError, match=r"frame\.nef: not a RAW file LibRaw can read") as e:
            f(bad)
        assert "\n" not in str(e.value)
    with pytest.raises(DataError, match=r"missing\.arw: RAW file not found"):
        image_info(tmp_path / "missing.arw")


# --- RAW frames in a capture ------------------------------------------------------------

RAW_BLACK, RAW_WHITE = 1024, 65535


def _to_raw_capture(src, dst, *, mosaic: bool = False, exposure_in_csv: bool = True) -> None:
    """Copy capture `src` to `dst` with every frame a DNG, counts = black + value ×
    (white − black) and the exposure time in its metadata (in frames.csv too only if
    `exposure_in_csv`): a linear DNG of the frame, or with `mosaic` a Bayer (RGGB) DNG twice its
    size, each pixel one 2x2 cell whose R, G, G, B photosites see its R, G, G, B values (so that
    ``[raw] demosaic = "half"`` gives the frame back)."""
    import csv
    import shutil

    from silkjax.io.images import read_image

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("images", "frames.csv", "truth"))
    (dst / "images").mkdir()
    with open(src / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        v = read_image(src / r["file"], colorspace="linear")[..., :3]
        if mosaic:
            H, W = v.shape[:2]
            cfa = np.empty((2 * H, 2 * W))
            cfa[0::2, 0::2], cfa[0::2, 1::2] = v[..., 0], v[..., 1]
            cfa[1::2, 0::2], cfa[1::2, 1::2] = v[..., 1], v[..., 2]
            v = cfa
        r["file"] = r["file"].rsplit(".", 1)[0] + ".dng"
        write_dng(
            dst / r["file"],
            RAW_BLACK + v * (RAW_WHITE - RAW_BLACK),
            black_level=RAW_BLACK,
            white_level=RAW_WHITE,
            exposure_s=float(r["exposure_s"]),
            **({} if mosaic else {"iso": 100}),
        )
        if not exposure_in_csv:
            r["exposure_s"] = ""
    with open(dst / "frames.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


@pytest.fixture(scope="module")
def dng_capture(synthetic_capture, tmp_path_factory):
    d = tmp_path_factory.mktemp("dng") / "satin_dng"
    _to_raw_capture(synthetic_capture, d, exposure_in_csv=False)
    return d


def test_capture_exposure_and_iso_from_raw_metadata(synthetic_capture, dng_capture):
    from silkjax.io.capture import read_capture

    ref = read_capture(synthetic_capture)
    cap = read_capture(dng_capture)
    assert (cap.width, cap.height) == (ref.width, ref.height)
    assert set(cap.formats.values()) == {"raw"}
    # frames.csv leaves exposure_s empty: every frame's comes from its metadata
    assert [f.exposure_s for f in cap.frames] == [f.exposure_s for f in ref.frames]
    assert {f.iso for f in cap.frames} == {100.0}
    assert len(cap.dark_for(cap.of("sample")[0])) == len(ref.dark_for(ref.of("sample")[0]))


def _edit_frames(src, dst, edit) -> None:
    import shutil

    shutil.copytree(src, dst, symlinks=True)
    text = (dst / "frames.csv").read_text()
    (dst / "frames.csv").write_text(edit(text))


def test_capture_raw_bad_input(dng_capture, tmp_path):
    from silkjax.io.capture import read_capture

    # a RAW frame without exposure in its metadata and an empty exposure_s column
    d = tmp_path / "noexp"
    _edit_frames(dng_capture, d, lambda t: t)
    first = (d / "frames.csv").read_text().splitlines()[1].split(",")[0]
    (d / first).unlink()
    write_dng(d / first, np.full((64, 64, 3), 2000.0), black_level=RAW_BLACK, white_level=RAW_WHITE)
    with pytest.raises(
        DataError,
        match=rf"frames\.csv:2: column 'exposure_s' is empty and the RAW file '{first}' has no "
        "exposure time in its metadata",
    ):
        read_capture(d)
    # an empty exposure_s for a file that is not RAW
    d = tmp_path / "tif"
    _edit_frames(dng_capture, d, lambda t: t.replace(first, first[:-4] + ".tif", 1))
    (d / first).rename(d / (first[:-4] + ".tif"))
    with pytest.raises(
        DataError, match=r"frames\.csv:2: column 'exposure_s' is empty and .* is not a RAW file"
    ):
        read_capture(d)
    # an unreadable RAW frame is named
    d = tmp_path / "bad"
    _edit_frames(dng_capture, d, lambda t: t)
    (d / first).write_bytes(b"not a raw" * 100)
    with pytest.raises(DataError, match=r"dark_open_0\.dng: not a RAW file LibRaw can read"):
        read_capture(d)
    # frames at different ISO speeds (the column overrides the metadata)
    d = tmp_path / "iso"
    lines = (dng_capture / "frames.csv").read_text().splitlines()
    lines = [lines[0] + ",iso"] + [x + "," for x in lines[1:]]
    lines[3] = lines[3] + "400"
    _edit_frames(dng_capture, d, lambda t: "\n".join(lines) + "\n")
    with pytest.raises(
        DataError,
        match=r"frames\.csv:4: .* is at ISO 400, but .* at ISO 100: all frames must share one ISO",
    ):
        read_capture(d)
    lines[3] = lines[3][:-3] + "-5"
    (d / "frames.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"frames\.csv:4: column 'iso' = -5: must be a positive"):
        read_capture(d)


def _assert_maps_match(out, ref) -> None:
    """The fit in `out` gives the reference fit's maps: the DNGs re-quantise each frame
    (≤ 2.5e-5 of full scale, ~1.5 16-bit steps), so the maps move by ~1e-4 relative (median), a
    few 1e-3 at the worst pixels."""
    from silkjax.io.images import read_image

    valid = read_image(out / "valid.exr", channels=("valid",))[..., 0] > 0.5
    valid_ref = read_image(ref / "valid.exr", channels=("valid",))[..., 0] > 0.5
    assert (valid == valid_ref).mean() > 0.99
    both = valid & valid_ref
    for name in ("beta.exr", "mu.exr", "diffuse_bands.exr"):
        a, b = read_image(out / name)[both], read_image(ref / name)[both]
        rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-3)
        assert np.median(rel) < 1e-3 and np.percentile(rel, 99) < 1e-2, name
    n, m = read_image(out / "normals.exr")[both], read_image(ref / "normals.exr")[both]
    ang = np.degrees(np.arccos(np.clip((n * m).sum(-1), -1, 1)))
    assert np.percentile(ang, 99) < 0.2


def test_fit_on_raw_frames_matches_the_tiff_capture(
    dng_capture, synthetic_fit, tmp_path, no_figure_drawing
):
    """`silkjax fit` on the capture's frames as linear DNGs (exposure from the metadata only)
    gives the maps of the 16-bit TIFF capture, within what the re-quantisation moves them."""
    from conftest import SYNTHETIC_TILE_ROWS

    from silkjax.pipeline import FitSettings, fit_capture

    ref, _, _ = synthetic_fit
    out = tmp_path / "fit"
    fit_capture(dng_capture, out, FitSettings(tile_rows=SYNTHETIC_TILE_ROWS), echo=lambda s: None)
    _assert_maps_match(out, ref)


# --- Bayer-mosaic RAW frames and the capture's [raw] demosaic ----------------------------


def _to_bayer_capture(src, dst, *, demosaic: str | None) -> None:
    """:func:`_to_raw_capture` with Bayer frames; `demosaic` the capture's ``[raw] demosaic``
    (None leaves ``[raw]`` out)."""
    _to_raw_capture(src, dst, mosaic=True)
    if demosaic is not None:
        with open(dst / "capture.toml", "a") as f:
            f.write(f'\n[raw]\ndemosaic = "{demosaic}"\n')


@pytest.fixture(scope="module")
def bayer_capture(synthetic_capture, tmp_path_factory):
    d = tmp_path_factory.mktemp("bayer") / "satin_bayer"
    _to_bayer_capture(synthetic_capture, d, demosaic="half")
    return d


def test_capture_demosaic_key_is_honoured(synthetic_capture, bayer_capture, tmp_path):
    """``[raw] demosaic = "half"``: the Bayer frames are read one pixel per 2x2 cell (the
    original frame, within LibRaw's 16-bit rounding); without the key the bilinear default
    reads them full size, where the capture's ball mask no longer fits."""
    import shutil

    from silkjax.io.capture import read_capture
    from silkjax.io.images import read_image

    ref, cap = read_capture(synthetic_capture), read_capture(bayer_capture)
    assert cap.demosaic == "half" and ref.demosaic == "linear"
    assert (cap.width, cap.height) == (ref.width, ref.height) and set(cap.formats.values()) == {
        "raw"
    }
    f, g = cap.of("sample")[5], ref.of("sample")[5]
    np.testing.assert_allclose(cap.read_rows(f, 8, 24), ref.read_rows(g, 8, 24), atol=5e-5)
    np.testing.assert_array_equal(
        read_image(f.path, demosaic="half", channels=("R", "G", "B"))[8:24], cap.read_rows(f, 8, 24)
    )
    d = tmp_path / "linear"
    shutil.copytree(bayer_capture, d)
    toml = (d / "capture.toml").read_text()
    (d / "capture.toml").write_text(toml.replace('demosaic = "half"', 'demosaic = "linear"'))
    with pytest.raises(DataError, match=r"ball_mask\.png: mask is 64x64, the frames are 128x128"):
        read_capture(d)


@pytest.mark.parametrize(
    "text, msg",
    [
        (
            '[raw]\ndemosaic = "ahd"\n',
            r"\[raw\] demosaic = 'ahd': expected one of 'linear', 'half'",
        ),
        ("[raw]\ndemosaic = 2\n", r"\[raw\] demosaic = 2: expected str"),
        ('[raw]\nalgorithm = "half"\n', r"\[raw\] algorithm: unknown key; \[raw\] takes demosaic"),
        ("raw = 1\n", r"\[raw\] must be a table"),
    ],
)
def test_capture_demosaic_bad_input(bayer_capture, tmp_path, capsys, text, msg):
    """A bad ``[raw]`` table: one line naming capture.toml and the key, exit 1, nothing
    written."""
    import re
    import shutil

    from silkjax_cli.main import main

    d = tmp_path / "ds"
    shutil.copytree(bayer_capture, d)
    toml = (d / "capture.toml").read_text()
    toml = toml[: toml.index("[raw]")]
    if text.startswith("raw ="):  # a top-level key must come before the first table
        toml = text + toml
    else:
        toml += text
    (d / "capture.toml").write_text(toml)
    out = tmp_path / "fit"
    assert main(["fit", str(d), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "capture.toml" in err and re.search(msg, err), err
    assert not out.exists()


def test_capture_demosaic_on_frames_that_are_not_raw(synthetic_capture, tmp_path):
    import shutil

    from silkjax.io.capture import read_capture

    d = tmp_path / "tif"
    shutil.copytree(synthetic_capture, d, ignore=shutil.ignore_patterns("truth"))
    with open(d / "capture.toml", "a") as f:
        f.write('\n[raw]\ndemosaic = "half"\n')
    with pytest.raises(DataError, match=r"capture\.toml: \[raw\] demosaic is given, but no frame"):
        read_capture(d)


def test_fit_on_bayer_raw_frames_matches_the_tiff_capture(
    bayer_capture, synthetic_fit, tmp_path, no_figure_drawing
):
    """`silkjax fit` on the capture's frames as Bayer-mosaic DNGs read with ``[raw] demosaic =
    "half"`` gives the maps of the 16-bit TIFF capture, within what the re-quantisation moves
    them (measured: beta, mu, diffuse 0.7-1.4e-4 relative at the median, <= 1.7e-3 at the
    99th percentile; normals 0.03 deg at the 99th percentile)."""
    from conftest import SYNTHETIC_TILE_ROWS

    from silkjax.pipeline import FitSettings, fit_capture

    ref, _, _ = synthetic_fit
    out = tmp_path / "fit"
    fit_capture(bayer_capture, out, FitSettings(tile_rows=SYNTHETIC_TILE_ROWS), echo=lambda s: None)
    _assert_maps_match(out, ref)
