"""Bad input to `calibrate`, `spectra` and `normals` (issues 16 and 18): each fault gives one line
naming the file or option, exit status 1 (2 for option values), nothing written — or, where the
input is legitimate, the correct result."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from silkjax.io import DataError
from silkjax.io.spectra import read_responses_csv, read_spectra, write_spectra_csv
from silkjax_cli.cmd_example import example_calibrate, example_normals, example_spectra
from silkjax_cli.main import build_parser, main

BANDS = "open.R,open.G,open.B,comb.R,comb.G,comb.B"


def silk(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def chart(tmp_path_factory):
    d = tmp_path_factory.mktemp("chart")
    example_calibrate(str(d))
    return d


@pytest.fixture(scope="module")
def percent_calibration(chart, tmp_path_factory):
    """`silkjax calibrate` on the example chart with its reference written in percent."""
    d = tmp_path_factory.mktemp("cal")
    ref = read_spectra(chart / "chart_spectra.csv")
    write_spectra_csv(d / "percent.csv", ref.names, ref.values * 100)
    out = d / "cal.json"
    rc = silk(
        "calibrate",
        "--responses",
        chart / "chart_rgb6.csv",
        "--reference",
        d / "percent.csv",
        "--n-basis",
        6,
        "--ridge",
        1e-3,
        "--degree",
        1,
        "--out",
        out,
    )
    assert rc == 0
    assert read_spectra(d / "percent.csv").scale == 0.01
    return out


def _calibrate(capsys, chart, responses, reference=None, *extra):
    out = responses.parent / "out.json"
    rc = silk(
        "calibrate",
        "--responses",
        responses,
        "--reference",
        reference or chart / "chart_spectra.csv",
        *extra,
        "--out",
        out,
    )
    err = capsys.readouterr().err
    assert not out.exists()
    return rc, err


def _edit_responses(chart, tmp_path, edit):
    r = read_responses_csv(chart / "chart_rgb6.csv")
    v = r.values.copy()
    edit(v)
    from silkjax.io.spectra import write_responses_csv

    write_responses_csv(tmp_path / "r.csv", r.names, v, r.bands)
    return tmp_path / "r.csv"


# --- calibrate --------------------------------------------------------------------------------


def test_calibrate_refuses_an_overflowing_response(chart, tmp_path, capsys):
    def edit(v):
        v[3, 2] = 1e30

    rc, err = _calibrate(capsys, chart, _edit_responses(chart, tmp_path, edit))
    assert rc == 1
    assert "r.csv: patch" in err and "'open.B' = 1e+30" in err and "reflectance factors" in err


def test_calibrate_refuses_all_zero_responses(chart, tmp_path, capsys):
    rc, err = _calibrate(
        capsys, chart, _edit_responses(chart, tmp_path, lambda v: v.__setitem__(Ellipsis, 0.0))
    )
    assert rc == 1 and "column 'open.R' has the same value (0) for every patch" in err


def test_calibrate_refuses_raw_counts(chart, tmp_path, capsys):
    rc, err = _calibrate(capsys, chart, _edit_responses(chart, tmp_path, lambda v: v.__imul__(255)))
    assert rc == 1 and "white-normalised reflectance factors" in err


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--ridge", "-1", "expected a finite number >= 0, got '-1'"),
        ("--noise-std", "-1", "finite numbers >= 0, got '-1'"),
        ("--noise-std", "nan", "finite numbers >= 0, got 'nan'"),
        ("--n-basis", "0", "expected a whole number >= 1"),
    ],
)
def test_calibrate_option_values(chart, tmp_path, capsys, option, value, message):
    with pytest.raises(SystemExit) as e:
        silk(
            "calibrate",
            "--responses",
            chart / "chart_rgb6.csv",
            "--reference",
            chart / "chart_spectra.csv",
            option,
            value,
            "--out",
            tmp_path / "c.json",
        )
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and message in err
    assert not (tmp_path / "c.json").exists()


def test_calibrate_unknown_band_name(chart, tmp_path, capsys):
    text = (chart / "chart_rgb6.csv").read_text().replace("open.G", "open.X", 1)
    (tmp_path / "r.csv").write_text(text)
    rc, err = _calibrate(
        capsys, chart, tmp_path / "r.csv", None, "--bands", BANDS.replace("open.G", "open.X")
    )
    assert rc == 1 and "r.csv:1: unknown band column(s) ['open.X']" in err


def test_reference_in_percent_is_read_as_percent_and_said(percent_calibration, chart, capsys):
    import json

    doc = json.loads(percent_calibration.read_text())
    assert np.all(np.isfinite(doc["weights"]))
    # the percent table gives the same calibration as fractions would: its mean is a reflectance
    ref = read_spectra(chart / "chart_spectra.csv")
    np.testing.assert_allclose(doc["mean"], ref.values.mean(axis=0), atol=1e-6)


def test_reference_out_of_range(chart, tmp_path, capsys):
    ref = read_spectra(chart / "chart_spectra.csv")
    v = ref.values.copy()
    v[5, 10] = 1.8  # neither a fraction nor percent
    write_spectra_csv(tmp_path / "s.csv", ref.names, v)
    rc, err = _calibrate(capsys, chart, chart / "chart_rgb6.csv", tmp_path / "s.csv")
    assert rc == 1 and f"s.csv: sample {ref.names[5]!r} at 450 nm = 1.8" in err
    v = ref.values * 100
    v[0, 0] = 400.0  # percent, but 400 %
    write_spectra_csv(tmp_path / "p.csv", ref.names, v)
    rc, err = _calibrate(capsys, chart, chart / "chart_rgb6.csv", tmp_path / "p.csv")
    assert rc == 1 and "= 400 (read as percent" in err


def test_no_nan_calibration_is_written(tmp_path, percent_calibration):
    from silkjax.io.calibration import load_calibration, save_calibration

    cal = load_calibration(percent_calibration)
    import equinox as eqx

    bad = eqx.tree_at(lambda c: c.weights, cal, cal.weights * np.nan)
    with pytest.raises(ValueError, match=r"c\.json: the calibration's 'weights' holds non-finite"):
        save_calibration(tmp_path / "c.json", bad)
    assert not (tmp_path / "c.json").exists()


# --- text encodings -----------------------------------------------------------------------------


def test_bom_is_accepted_everywhere(chart, tmp_path):
    for name in ("chart_rgb6.csv", "chart_spectra.csv"):
        (tmp_path / name).write_bytes(b"\xef\xbb\xbf" + (chart / name).read_bytes())
    r = read_responses_csv(tmp_path / "chart_rgb6.csv", BANDS.split(","))
    s = read_spectra(tmp_path / "chart_spectra.csv")
    assert r.names == read_responses_csv(chart / "chart_rgb6.csv").names
    np.testing.assert_array_equal(s.values, read_spectra(chart / "chart_spectra.csv").values)
    cgats = "\ufeffCGATS.17\nBEGIN_DATA_FORMAT\nSAMPLE_NAME " + " ".join(
        f"SPECTRAL_NM{w}" for w in range(400, 701, 10)
    )
    cgats += "\nEND_DATA_FORMAT\nBEGIN_DATA\nA " + " ".join(["50"] * 31) + "\nEND_DATA\n"
    (tmp_path / "c.txt").write_text(cgats, encoding="utf-8")
    np.testing.assert_allclose(read_spectra(tmp_path / "c.txt").values, 0.5)


def test_non_utf8_text_names_file_line_and_column(chart, tmp_path):
    lines = (chart / "chart_spectra.csv").read_bytes().split(b"\n")
    lines[3] = lines[3][:4] + b"\xe9" + lines[3][4:]  # a Latin-1 'é' on line 4
    (tmp_path / "s.csv").write_bytes(b"\n".join(lines))
    with pytest.raises(DataError, match=r"s\.csv:4: spectra CSV is not UTF-8 text \(byte 0xe9 at "):
        read_spectra(tmp_path / "s.csv")
    (tmp_path / "l.txt").write_bytes(b"0 0 1\n0.6 0 0.8 \xff\n")
    from silkjax.io.ps import read_lights

    with pytest.raises(DataError, match=r"l\.txt:2: light directions is not UTF-8"):
        read_lights(tmp_path / "l.txt")


# --- spectra ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    d = tmp_path_factory.mktemp("images")
    example_spectra(str(d))
    return d


def test_spectra_raw_frames_are_corrected_like_the_corrected_images(
    percent_calibration, images, tmp_path
):
    from silkjax.io.images import read_image

    cal = percent_calibration
    a, b = tmp_path / "a.exr", tmp_path / "b.exr"
    assert silk("spectra", "--calibration", cal, "--open", images / "open.exr", "--comb",
                images / "comb.exr", "--out", a) == 0  # fmt: skip
    raw = images / "raw"
    assert silk("spectra", "--calibration", cal, "--open", raw / "open.tif", "--comb",
                raw / "comb.tif", "--dark", raw / "dark.tif", "--white",
                f"{raw / 'white_open.tif'},{raw / 'white_comb.tif'}", "--exposure", "0.02,0.05",
                "--out", b) == 0  # fmt: skip
    # 16-bit quantisation of the raw frames: 1/65535 of full scale
    np.testing.assert_allclose(read_image(b), read_image(a), atol=2e-3)


def test_spectra_refuses_uncorrected_input(percent_calibration, images, tmp_path, capsys):
    raw = images / "raw"
    out = tmp_path / "s.exr"
    base = ("spectra", "--calibration", percent_calibration, "--out", out)
    assert silk(*base, "--open", raw / "open.tif", "--comb", raw / "comb.tif") == 1
    assert "open.tif: integer image (raw camera values?): give --dark" in capsys.readouterr().err
    from silkjax.io.images import read_image, write_exr

    counts = read_image(images / "open.exr") * 4000.0  # raw counts stored as float
    write_exr(tmp_path / "counts.exr", counts, ["R", "G", "B"])
    assert silk(*base, "--open", tmp_path / "counts.exr", "--comb", images / "comb.exr") == 1
    assert "counts.exr: values" in capsys.readouterr().err
    assert silk(*base, "--open", raw / "open.tif", "--comb", raw / "comb.tif", "--dark",
                raw / "dark.tif", "--exposure", "0.02") == 1  # fmt: skip
    assert "needs --dark, --white and --exposure; missing --white" in capsys.readouterr().err
    assert silk(*base, "--open", raw / "open.tif", "--comb", raw / "comb.tif", "--dark",
                raw / "dark.tif", "--white", raw / "dark.tif", "--exposure", "0.02") == 1  # fmt: skip
    assert "dark.tif: not brighter than the dark frame" in capsys.readouterr().err
    assert not out.exists()


def test_spectra_refuses_raw_patch_responses(percent_calibration, images, tmp_path, capsys):
    r = read_responses_csv(images / "patches.csv")
    from silkjax.io.spectra import write_responses_csv

    write_responses_csv(tmp_path / "counts.csv", r.names, r.values * 65535, r.bands)
    out = tmp_path / "s.csv"
    rc = silk("spectra", "--calibration", percent_calibration, "--responses",
              tmp_path / "counts.csv", "--out", out)  # fmt: skip
    assert rc == 1 and "counts.csv: patch" in capsys.readouterr().err and not out.exists()


# --- normals ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ps(tmp_path_factory):
    d = tmp_path_factory.mktemp("ps") / "sphere"
    d.mkdir()
    example_normals(str(d))
    return d


def _copy(ps, tmp_path):
    d = tmp_path / "ps"
    shutil.copytree(ps, d)
    return d


def _normals(capsys, d, *extra):
    out = d.parent / "out"
    rc = silk("normals", "--images", d, *extra, "--out", out)
    return rc, capsys.readouterr(), out


def _mean_error_deg(out, ps):
    from silkjax.io.images import read_image

    n = read_image(out / "normals.exr")
    m = read_image(ps / "mask.png")[..., 0] > 0.5
    H, W = m.shape
    yy, xx = np.mgrid[0:H, 0:W]
    r = 0.42 * H
    nx, ny = (xx - (W - 1) / 2) / r, -(yy - (H - 1) / 2) / r
    truth = np.stack([nx, ny, np.sqrt(np.clip(1 - nx**2 - ny**2, 0, 1))], -1)
    cos = np.clip(np.sum(n * truth, -1)[m], -1, 1)
    return float(np.degrees(np.arccos(cos)).mean())


def test_filenames_txt_comment_and_order_keep_images_with_their_lights(ps, tmp_path, capsys):
    d = _copy(ps, tmp_path)
    names = (d / "filenames.txt").read_text().split()
    L = np.loadtxt(d / "light_directions.txt")
    I = np.loadtxt(d / "light_intensities.txt")  # noqa: E741
    order = np.random.default_rng(0).permutation(len(names))
    (d / "filenames.txt").write_text(
        "# DiLiGenT-style listing, one image per light\n" + "".join(names[i] + "\n" for i in order)
    )
    np.savetxt(d / "light_directions.txt", L[order])
    np.savetxt(d / "light_intensities.txt", I[order])
    rc, _, out = _normals(capsys, d)
    assert rc == 0
    assert _mean_error_deg(out, ps) < 1.0
    (d / "filenames.txt").write_text("# listing\n" + "".join(n + "\n" for n in names) + "notes\n")
    rc, cap, out2 = _normals(capsys, d, "--force")
    assert rc == 1
    assert f"filenames.txt:{len(names) + 2}: 'notes' is not an image file name" in cap.err


def test_normals_bad_light_files(ps, tmp_path, capsys):
    d = _copy(ps, tmp_path)
    L = (d / "light_directions.txt").read_text().splitlines()
    (d / "light_directions.txt").write_text("\n".join(L[:2] + ["0.1 abc 0.99"] + L[3:]) + "\n")
    rc, cap, out = _normals(capsys, d)
    assert rc == 1 and "light_directions.txt:3: 'abc' is not a number (expected x y z" in cap.err
    assert not out.exists()
    (d / "light_directions.txt").write_text("\n".join(L[:4] + ["0.6 0 -0.8"] + L[5:]) + "\n")
    rc, cap, out = _normals(capsys, d)
    assert rc == 1 and "light_directions.txt:5: light direction" in cap.err
    assert "below the horizon" in cap.err and not out.exists()
    (d / "light_directions.txt").write_text("ten\n" + "\n".join(L) + "\n")
    rc, cap, out = _normals(capsys, d)
    assert rc == 1 and "light_directions.txt:1: 'ten' is not a number" in cap.err


def test_normals_empty_mask_and_black_images(ps, tmp_path, capsys):
    from silkjax.io.images import write_image

    d = _copy(ps, tmp_path)
    write_image(d / "mask.png", np.zeros((48, 48, 3)), force=True)
    rc, cap, out = _normals(capsys, d)
    assert rc == 1 and "mask.png: mask marks no pixels" in cap.err and not out.exists()
    shutil.copy(ps / "mask.png", d / "mask.png")
    write_image(d / "004.png", np.zeros((48, 48, 3)), bits=16, force=True)
    rc, cap, out = _normals(capsys, d)
    assert rc == 1 and "004.png: image is black (0) everywhere inside the mask" in cap.err
    for f in d.glob("0*.png"):
        write_image(f, np.zeros((48, 48, 3)), bits=16, force=True)
    rc, cap, out = _normals(capsys, d)
    assert rc == 1 and "every image is black (0) inside the mask" in cap.err
    assert not out.exists()


def test_normals_unknown_method_lists_the_librarys(ps, tmp_path, capsys):
    from silkjax import photometric

    rc, cap, out = _normals(capsys, _copy(ps, tmp_path), "--method", "bogus")
    assert rc == 1 and "--method 'bogus': choose one of" in cap.err
    assert all(m in cap.err for m in getattr(photometric, "METHODS", ("lstsq", "robust")))
    assert not out.exists()


# --- the command line itself --------------------------------------------------------------------


def test_unknown_option_is_reported_as_unknown(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        silk("calibrate", "--responses", "r.csv", "--reference", "s.csv", "--otu", tmp_path)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "silkjax calibrate: error: unrecognized arguments: --otu" in err
    assert "required" not in err


def test_every_subcommand_has_a_description():
    import argparse

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    missing = [name for name, sp in sub.choices.items() if not (sp.description or "").strip()]
    assert not missing, f"subcommands without a description in --help: {missing}"


def test_capture_manifest_and_frames_list_with_bom_or_latin1(tmp_path):
    from silkjax.io.capture import read_capture
    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    d = tmp_path / "cap"
    write_synthetic_capture(d, SimulationOptions(16, 16, views=4, ps_lights=3))
    clean = read_capture(d)
    for name in ("frames.csv", "capture.toml"):
        (d / name).write_bytes(b"\xef\xbb\xbf" + (d / name).read_bytes())
    assert [f.file for f in read_capture(d).frames] == [f.file for f in clean.frames]
    lines = (d / "frames.csv").read_bytes().split(b"\n")
    lines[2] = lines[2].replace(b".", b"\xe9.", 1)
    (d / "frames.csv").write_bytes(b"\n".join(lines))
    with pytest.raises(DataError, match=r"frames\.csv:3: frames list is not UTF-8 text"):
        read_capture(d)


# --- RowReader's libdeflate path for 16-bit strip TIFFs (issue 14 item 3) ----------------------


def _write_tiff(path, v: np.ndarray, order: str, predictor: int, rows_per_strip: int) -> None:
    """A zip-compressed uint16 strip TIFF in either byte order, written by tifffile (an
    independent writer: OpenImageIO is the reference decoder)."""
    import tifffile

    C = v.shape[2]
    tifffile.imwrite(
        path,
        v if C == 3 else v[..., 0],
        byteorder="<" if order == "II" else ">",
        compression="zlib",
        predictor=predictor == 2,
        rowsperstrip=rows_per_strip,
        photometric="rgb" if C == 3 else "minisblack",
    )


def _oiio_float(path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    s = inp.spec()
    px = np.asarray(inp.read_image(0, 0, 0, s.nchannels, oiio.FLOAT), np.float32)
    inp.close()
    return px.reshape(s.height, s.width, s.nchannels)


def test_row_reader_decodes_16_bit_strip_tiffs_like_openimageio(tmp_path):
    """The libdeflate path (`_TiffStrips`) gives OpenImageIO's float values bit for bit: both
    byte orders, with and without the horizontal predictor, 1 and 3 channels, every uint16
    value, reads that start and end inside strips, go back, and pick channels."""
    pytest.importorskip("deflate")
    from silkjax.io.images import RowReader, write_image

    rng = np.random.default_rng(3)
    v = rng.integers(0, 65536, (61, 1090, 3)).astype(np.uint16)
    v[:60, :1090].reshape(-1)[:65536] = np.arange(65536, dtype=np.uint16)
    cases = []
    for order in ("II", "MM"):
        for predictor in (1, 2):
            for C in (1, 3):
                p = tmp_path / f"{order}_{predictor}_{C}.tif"
                _write_tiff(p, np.ascontiguousarray(v[..., :C]), order, predictor, 7)
                cases.append(p)
    import tifffile

    p = tmp_path / "big.tif"  # BigTIFF: the structure is tifffile's to read
    tifffile.imwrite(p, v, bigtiff=True, compression="zlib", predictor=True, rowsperstrip=9)
    cases.append(p)
    p = tmp_path / "oiio.tif"  # OpenImageIO's own zip TIFF
    write_image(p, v / 65535.0, bits=16)
    cases.append(p)
    for p in cases:
        ref = _oiio_float(p)
        rr = RowReader(p)
        assert rr._fast is not None and rr.unsigned, p
        got = np.concatenate([rr.read(y, min(61, y + 10)) for y in range(0, 61, 10)])
        assert got.dtype == np.float32 and np.array_equal(got.view(np.uint32), ref.view(np.uint32))
        assert np.array_equal(rr.read(3, 5), ref[3:5])  # backwards, inside one strip
        buf = np.full((9,) + ref.shape[1:], np.nan, np.float32)  # a caller's buffer is filled
        assert rr.read(40, 49, out=buf) is buf and np.array_equal(buf, ref[40:49])
        other = rr.read(49, 51, out=buf)  # a buffer of another shape is not used
        assert other is not buf and np.array_equal(other, ref[49:51])
        if ref.shape[2] == 3:
            g = RowReader(p, channels=["G", "B"]).read(6, 30)
            assert np.array_equal(g, ref[6:30, :, 1:3])
            buf = np.empty((24, ref.shape[1], 2), np.float32)
            g = RowReader(p, channels=["G", "B"]).read(6, 30, out=buf)
            assert g is buf and np.array_equal(buf, ref[6:30, :, 1:3])
            assert np.array_equal(RowReader(p, channels=["B", "R"]).read(0, 9), ref[:9, :, [2, 0]])
        rr.close()


def test_tiff_predictor_undone_the_same_by_imagecodecs_and_numpy():
    """imagecodecs' delta_decode (the fast path's) and NumPy's cumsum give the same samples,
    modulo 2^16, for 1 and 3 samples per pixel and every uint16 value (issue 14 item 3)."""
    from silkjax.io.images import _delta_decode, _undo_predictor

    delta = _delta_decode()
    if delta is None:
        pytest.skip("imagecodecs is not installed: only the NumPy path runs")
    rng = np.random.default_rng(6)
    for spp in (1, 3):
        a = rng.integers(0, 65536, (9, 70000 // spp, spp)).astype(np.uint16)
        a.reshape(-1)[:65536] = np.arange(65536, dtype=np.uint16)
        x, y = a.copy(), a.copy()
        _undo_predictor(x, delta)
        _undo_predictor(y, None)
        assert np.array_equal(x, y) and x.dtype == np.uint16
        ref = (np.cumsum(a.astype(np.int64), axis=1) % 65536).astype(np.uint16)
        assert np.array_equal(y, ref)


def test_row_reader_damaged_strip_and_other_tiffs(tmp_path):
    """A damaged strip is a DataError naming the file; a TIFF the fast path does not handle
    (8-bit, float, tiled) is left to OpenImageIO."""
    pytest.importorskip("deflate")
    import OpenImageIO as oiio

    from silkjax.io.images import RowReader, _TiffStrips, write_exr, write_image

    v = np.random.default_rng(4).integers(0, 65536, (40, 50, 3)).astype(np.uint16)
    p = tmp_path / "a.tif"
    _write_tiff(p, v, "II", 2, 8)
    import tifffile

    with tifffile.TiffFile(p) as tf:
        o = tf.pages[0].dataoffsets[0]
    b = bytearray(p.read_bytes())
    b[o + 30 : o + 60] = bytes(30)  # inside the first strip's deflate stream
    p.write_bytes(bytes(b))
    with pytest.raises(DataError, match=r"a\.tif.*cannot read pixels"):
        RowReader(p).read(0, 8)
    for name, write in (
        ("eight.tif", lambda q: write_image(q, v / 65535.0, bits=8)),
        ("float.tif", lambda q: write_exr(q, v / 65535.0)),
    ):
        q = tmp_path / name
        write(q)
        rr = RowReader(q, colorspace="linear")
        assert rr._fast is None and rr.unsigned == (name == "eight.tif")
        assert np.array_equal(rr.read(0, 40), _oiio_float(q))
    s = oiio.ImageSpec(50, 40, 3, oiio.UINT16)
    s.tile_width = s.tile_height = 16
    q = str(tmp_path / "tiled.tif")
    out = oiio.ImageOutput.create(q)
    out.open(q, s)
    out.write_image(v)
    out.close()
    assert _TiffStrips.probe(q, 50, 40, 3) is None  # tiles: OpenImageIO's (read_image)


def test_row_reader_hashes_the_file_bytes_in_any_read_order(tmp_path):
    """A RowReader's `hasher` ends up fed the whole file once, in file order (the scan's frame
    hash, issue 14 item 3): from the compressed strips of a 16-bit TIFF as they are read (all
    of them, some, backwards, none), and by reading the file for any other format."""
    pytest.importorskip("deflate")
    xxhash = pytest.importorskip("xxhash")
    from silkjax.io.images import RowReader, write_exr

    v = np.random.default_rng(5).integers(0, 65536, (45, 70, 3)).astype(np.uint16)
    tif = tmp_path / "a.tif"
    _write_tiff(tif, v, "II", 2, 8)
    exr = tmp_path / "a.exr"
    write_exr(exr, v / 65535.0)
    for p, reads in (
        (tif, [(0, 10), (10, 45)]),  # forward through every strip
        (tif, [(20, 30)]),  # the strips above and below are the gaps and the tail
        (tif, [(30, 45), (0, 8)]),  # backwards: bytes already hashed are not fed twice
        (tif, []),
        (exr, [(0, 45)]),  # not the fast path: the file is read at finish_hash
    ):
        h = xxhash.xxh3_128()
        rr = RowReader(p, hasher=h)
        assert (rr._fast is not None) == (p == tif)
        for y0, y1 in reads:
            rr.read(y0, y1)
        rr.finish_hash()
        rr.close()
        assert h.hexdigest() == xxhash.xxh3_128(p.read_bytes()).hexdigest(), (p, reads)
    rr = RowReader(tif, hasher=xxhash.xxh3_128())
    rr.close()
    with pytest.raises(ValueError, match="finish_hash after close"):
        rr.finish_hash()


def test_patch_pixels_equal_the_test_over_the_whole_chart():
    """`chart.patch_pixels` tests only each patch's box (issue 14 item 3): it keeps exactly the
    pixels, in the same row-major order, that the per-pixel test over the chart's whole bounding
    box keeps, for perspective charts, odd grids and sampled fractions up to whole cells."""
    from silkjax import chart

    rng = np.random.default_rng(5)
    for _ in range(40):
        H, W = (int(x) for x in rng.integers(30, 200, 2))
        c = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]]) + rng.normal(0, 0.04, (4, 2))
        c = np.clip(c * [W - 1, H - 1], 0, [W - 1, H - 1])
        rows, cols = (int(x) for x in rng.integers(1, 7, 2))
        frac = float(rng.choice([0.3, 0.5, 0.77, 1.0]))
        got = chart.patch_pixels(c, rows, cols, (H, W), fraction=frac)
        Hinv = chart.homography(c, np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))
        x0, y0 = np.maximum(np.floor(c.min(axis=0)).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(c.max(axis=0)).astype(int), [W - 1, H - 1])
        ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
        q = Hinv @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
        cu, cv = q[0] / q[2] * cols, q[1] / q[2] * rows
        col, row = np.floor(cu).astype(int), np.floor(cv).astype(int)
        ok = (np.abs(cu - col - 0.5) <= frac / 2) & (np.abs(cv - row - 0.5) <= frac / 2)
        ok &= (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        k = row * cols + col
        for j, (gy, gx) in enumerate(got):
            sel = ok & (k == j)
            assert np.array_equal(gy, ys.ravel()[sel]) and np.array_equal(gx, xs.ravel()[sel])
        assert sum(len(g[0]) for g in got) == ok.sum() > 0
