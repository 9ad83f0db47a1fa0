"""Fault injection on the input side: readers and the commands that take users' files.

Each test feeds one kind of damaged, mislabelled or implausible input and asserts a one-line
error naming the file (and line or field), nothing written, or the right value where the input
is legitimate but was misread before.
"""

import csv
import json
import math
import shutil

import numpy as np
import pytest

from silkjax.colorimetry import WAVELENGTHS
from silkjax.io.errors import DataError
from silkjax.io.images import read_image, write_exr, write_image
from silkjax_cli.main import main


def silk(*args) -> int:
    return main([str(a) for a in args])


# --- a tiny capture, copied per test and damaged -------------------------------------------


@pytest.fixture(scope="module")
def tiny_capture(tmp_path_factory):
    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    d = tmp_path_factory.mktemp("fault_inputs") / "satin"
    write_synthetic_capture(d, SimulationOptions(16, 16, views=4))
    return d


@pytest.fixture()
def capture(tiny_capture, tmp_path):
    d = tmp_path / "cap"
    shutil.copytree(tiny_capture, d)
    return d


def _rows(cap):
    with open(cap / "frames.csv", newline="") as f:
        return list(csv.reader(f))


def _write_rows(cap, rows):
    with open(cap / "frames.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)


def test_tiny_capture_reads(capture):
    from silkjax.io.capture import read_capture

    assert len(read_capture(capture).sample_geometries()) == 4


def test_frames_angles_in_radians_refused(capture):
    """theta 0.5236 is a legal number of degrees, but a capture whose every light and view lies
    within 1.6 degrees of the normal is one written in radians: read as degrees, every view
    would be near-normal and the fit silently wrong."""
    from silkjax.io.capture import read_capture

    rows = _rows(capture)
    head = rows[0]
    for r in rows[1:]:
        for c in ("theta_l", "phi_l", "theta_v", "phi_v"):
            i = head.index(c)
            if r[i]:
                r[i] = f"{math.radians(float(r[i])):.4f}"
    _write_rows(capture, rows)
    with pytest.raises(DataError, match=r"frames\.csv:\d+: .*look like radians.*degrees"):
        read_capture(capture)


def test_frames_duplicate_column_refused(capture):
    """Two 'theta_l' columns: csv.reader's first would be used and the second silently
    ignored."""
    from silkjax.io.capture import read_capture

    rows = _rows(capture)
    i = rows[0].index("theta_l")
    rows = [r + [r[i] if k else "theta_l"] for k, r in enumerate(rows)]
    for r in rows[1:]:
        if r[-1]:
            r[-1] = str(90 - float(r[-1]))  # the other column says something else
    _write_rows(capture, rows)
    with pytest.raises(DataError, match=r"frames\.csv:1: column\(s\) \['theta_l'\] appear twice"):
        read_capture(capture)


def test_frames_semicolon_header_named(capture):
    from silkjax.io.capture import read_capture

    text = (capture / "frames.csv").read_text().replace(",", ";")
    (capture / "frames.csv").write_text(text)
    with pytest.raises(DataError, match="separated by semicolons"):
        read_capture(capture)


def _swap_in_exr(capture, names):
    """Replace the open-shot white frame by an EXR with channels `names` (its pixels)."""
    rows = _rows(capture)
    i = rows[0].index("file")
    (row,) = [r for r in rows if r[i] == "images/white_open.tif"]
    px = read_image(capture / row[i])
    write_exr(capture / "images" / "white_open.exr", px, names)
    row[i] = "images/white_open.exr"
    _write_rows(capture, rows)
    return capture / "images" / "white_open.exr"


def test_frame_with_non_rgb_channels_refused(capture):
    """An XYZ EXR (or any three channels not named R, G, B) was read as camera RGB in whatever
    order its header listed them."""
    from silkjax.io.capture import read_capture

    _swap_in_exr(capture, ["X", "Y", "Z"])
    with pytest.raises(DataError, match=r"frames\.csv:\d+: 'images/white_open\.exr'.*'X'"):
        read_capture(capture)


def test_frame_with_one_rgb_layer_reads_it(capture):
    from silkjax.io.capture import read_capture

    p = _swap_in_exr(capture, ["open.R", "open.G", "open.B"])
    cap = read_capture(capture)
    assert cap.channels[str(p)] == ("open.R", "open.G", "open.B")


def test_rgb_channels_rules():
    from silkjax.io.images import rgb_channels

    assert rgb_channels("f", ("A", "B", "G", "R")) == ("R", "G", "B")
    assert rgb_channels("f", ("x.B", "x.G", "x.R")) == ("x.R", "x.G", "x.B")
    for bad in (("X", "Y", "Z"), ("a.R", "a.G", "a.B", "b.R", "b.G", "b.B"), ("Y", "A")):
        with pytest.raises(DataError, match="^f: channels"):
            rgb_channels("f", bad)


# --- silkjax spectra: the dark/white/exposure correction ------------------------------------


def _identity_calibration(p, n_bands=3):
    """A calibration whose every wavelength is the open.R response: the written spectra show
    the corrected reflectance factor itself."""
    bands = ["open.R", "open.G", "open.B", "comb.R", "comb.G", "comb.B"][:n_bands]
    doc = {
        "schema": "silkjax.calibration/1",
        "bands": bands,
        "degree": 1,
        "wavelengths_nm": WAVELENGTHS.tolist(),
        "mean": [0.0] * 61,
        "basis": [[1.0]] * 61,
        "weights": [[1.0]] + [[0.0]] * n_bands,
        "noise_std": [0.0] * n_bands,
        "ridge": 0.0,
        "ridge_grid": [0.0],
        "loo": {"rmse": 0.0, "gfc": 1.0, "delta_e00": 0.0, "rmse_noisy": 0.0, "table": [[0.0]]},
    }
    p.write_text(json.dumps(doc))
    return p


@pytest.fixture()
def identity_calibration(tmp_path):
    return _identity_calibration(tmp_path / "identity.json")


def _srgb_decode(v):
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def test_spectra_8bit_dark_and_white_decoded_like_the_image(tmp_path, identity_calibration):
    """8-bit frames: the image was sRGB-decoded (colorspace auto) but the dark and white were
    read as linear, so (raw − dark) / (white − dark) mixed two encodings."""
    codes = {"dark": 12, "white": 230, "open": 150}
    for name, code in codes.items():
        write_image(tmp_path / f"{name}.png", np.full((4, 4, 3), code / 255.0), bits=8)
    out = tmp_path / "s.exr"
    args = ("spectra", "--calibration", identity_calibration, "--open", tmp_path / "open.png")
    rc = silk(*args, "--dark", tmp_path / "dark.png", "--white", tmp_path / "white.png",
              "--exposure", "0.01", "--out", out)  # fmt: skip
    assert rc == 0
    lin = {k: float(_srgb_decode(v / 255.0)) for k, v in codes.items()}
    want = (lin["open"] - lin["dark"]) / (lin["white"] - lin["dark"])
    got = read_image(out, channels=["S400"])
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_spectra_saturated_white_refused(tmp_path, identity_calibration, capsys):
    """A clipped white frame under-states the white level: the sample read too bright, with
    no word. Refused, nothing written."""
    dark = np.full((8, 8, 3), 0.01)
    white = np.full((8, 8, 3), 0.7)
    white[2:6, 2:6, 1] = 1.0  # a clipped green highlight
    for name, a in (("dark", dark), ("white", white), ("open", np.full((8, 8, 3), 0.3))):
        write_image(tmp_path / f"{name}.tif", a, bits=16)
    out = tmp_path / "s.exr"
    rc = silk("spectra", "--calibration", identity_calibration, "--open", tmp_path / "open.tif",
              "--dark", tmp_path / "dark.tif", "--white", tmp_path / "white.tif",
              "--exposure", "0.01", "--out", out)  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1
    assert "white.tif: 16 pixel(s), the first at (row, col) (2, 2) are saturated" in err
    assert not out.exists()


def test_spectra_few_bad_white_pixels_warned_and_zero(tmp_path, identity_calibration, capsys):
    """Under 0.1 % of the white frame no brighter than the dark: accepted, but said, and those
    pixels are 0 (never inf or NaN) in the spectra."""
    dark = np.full((40, 40, 3), 0.01)
    white = np.full((40, 40, 3), 0.7)
    white[5, 7] = 0.01  # one dead pixel
    for name, a in (("dark", dark), ("white", white), ("open", np.full((40, 40, 3), 0.3))):
        write_image(tmp_path / f"{name}.tif", a, bits=16)
    out = tmp_path / "s.exr"
    rc = silk("spectra", "--calibration", identity_calibration, "--open", tmp_path / "open.tif",
              "--dark", tmp_path / "dark.tif", "--white", tmp_path / "white.tif",
              "--exposure", "0.01", "--out", out)  # fmt: skip
    assert rc == 0
    assert (
        "1 pixel(s), the first at (row, col) (5, 7) give no white level" in capsys.readouterr().err
    )
    s = read_image(out, channels=["S400"])[..., 0]
    assert np.isfinite(s).all() and s[5, 7] == 0 and s[0, 0] > 0.3


# --- spectra, calibration and camera files edited by hand -------------------------------------


@pytest.mark.parametrize("line", ["NUMBER_OF_FIELDS", "NUMBER_OF_FIELDS 3 4", "NUMBER_OF_SETS 2.5"])
def test_cgats_count_without_a_number(tmp_path, line):
    """'NUMBER_OF_FIELDS' with its value lost was an IndexError traceback."""
    from silkjax.io.spectra import read_cgats

    p = tmp_path / "chart.txt"
    p.write_text(f"CGATS.17\n{line}\nBEGIN_DATA_FORMAT\nSAMPLE_NAME SPECTRAL_NM400\n")
    with pytest.raises(DataError, match=r"chart\.txt:2: NUMBER_OF_\w+: expected one whole number"):
        read_cgats(p)


@pytest.mark.parametrize(
    "edit, msg",
    [
        ({"bands": ["open.R", "open.R", "open.B"]}, r"\['open.R'\] given twice"),
        ({"bands": ["Open.R", "open.G", "open.B"]}, r"unknown \['Open.R'\]"),
        ({"degree": True}, "'degree' = True"),
        ({"ridge": -1.0}, "'ridge' = -1.0, must be a finite number >= 0"),
        ({"basis": [[]] * 61, "weights": [[]] * 4}, r"'basis' has no basis vectors"),
        (
            {
                "loo": {
                    "rmse": float("nan"),
                    "gfc": 1,
                    "delta_e00": 0,
                    "rmse_noisy": 0,
                    "table": [[0.0]],
                }
            },
            "'loo.rmse' = nan",
        ),  # fmt: skip
    ],
)
def test_calibration_json_edited_by_hand(identity_calibration, edit, msg):
    """A hand-edited calibration: a band twice (or misspelt) was accepted and met only later
    as a band mismatch or not at all; NaN leave-one-out figures were reported as nan."""
    from silkjax.io.calibration import load_calibration

    doc = json.loads(identity_calibration.read_text())
    identity_calibration.write_text(json.dumps({**doc, **edit}))  # json writes NaN as NaN
    with pytest.raises(DataError, match=r"identity\.json: .*" + msg):
        load_calibration(identity_calibration)


CAMERA = {
    "schema": "silkjax.camera/1",
    "image_size": [640, 480],
    "camera_matrix": [[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]],
    "distortion": [0.0, 0.0, 0.0, 0.0, 0.0],
}


def test_camera_json_with_bom_reads(tmp_path):
    """A camera.json saved by Notepad (a UTF-8 byte-order mark) was 'not valid JSON'."""
    from silkjax.io.camera_calibration import read_camera

    p = tmp_path / "camera.json"
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps(CAMERA).encode())
    assert (read_camera(p).width, read_camera(p).height) == (640, 480)


@pytest.mark.parametrize(
    "edit, msg",
    [
        (
            {"camera_matrix": [[800.0, 0, 1280.0], [0, 800.0, 960.0], [0, 0, 1]]},
            r"camera_matrix: principal point \(1280, 960\) px lies outside the 640x480",
        ),  # fmt: skip
        ({"image_size": [640.5, 480]}, "image_size must be"),
        ({"image_size": [640, 480, 3]}, "image_size must be"),
    ],
)
def test_camera_json_implausible(tmp_path, edit, msg):
    """A camera matrix of another resolution (principal point outside the image) was used
    as is; a fractional image_size was truncated."""
    from silkjax.io.camera_calibration import read_camera

    p = tmp_path / "camera.json"
    p.write_text(json.dumps({**CAMERA, **edit}))
    with pytest.raises(DataError, match=r"camera\.json: " + msg):
        read_camera(p)


@pytest.mark.parametrize(
    "corners, why",
    [
        ([[10, 10], [90, 10], [10, 90], [90, 90]], "two are swapped"),
        ([[10, 10], [10, 10], [90, 90], [10, 90]], "on one line"),
        ([[10, 10], [50, 50], [90, 90], [10, 90]], "on one line"),
    ],
)
def test_chart_corners_not_a_quadrilateral(corners, why):
    """Crossed or degenerate corners gave a folded homography (patches sampled elsewhere) or
    numpy's bare 'Singular matrix'."""
    from silkjax.chart import extract_patches

    with pytest.raises(ValueError, match=r"extract_patches: corners .*" + why):
        extract_patches(np.random.default_rng(0).random((100, 100, 3)), corners, 4, 6)


# --- image files: alpha, file names ----------------------------------------------------------


def test_rgba_colour_is_read_as_stored_not_multiplied_by_alpha(tmp_path):
    """OpenImageIO multiplied an RGBA PNG's (or unassociated-alpha TIFF's) colour by its alpha
    in read_image, but not in a RowReader of R, G, B: one frame, two values."""
    import cv2

    from silkjax.io.images import RowReader

    bgra = np.zeros((4, 6, 4), np.uint16)
    bgra[..., :3] = (30000, 20000, 10000)
    bgra[..., 3] = 32768  # half transparent
    p = tmp_path / "rgba16.png"
    assert cv2.imwrite(str(p), bgra)
    want = np.array([10000, 20000, 30000]) / 65535.0
    np.testing.assert_allclose(read_image(p, channels=["R", "G", "B"])[1, 2], want, rtol=1e-6)
    rr = RowReader(p, channels=["R", "G", "B"])
    np.testing.assert_allclose(rr.read(0, 4)[1, 2], want, rtol=1e-6)
    rr.close()


def test_non_utf8_file_name(tmp_path):
    """A file name that is not UTF-8 (Python holds it with surrogate escapes) was a TypeError
    traceback from OpenImageIO's bindings and a bare codec error from rawpy's."""
    import os

    from silkjax.io.raw import read_raw, write_dng

    name = os.fsdecode(b"caf\xe9.tif")
    p = os.path.join(str(tmp_path), name)
    with pytest.raises(DataError, match=r"caf\\xe9\.tif: the file name is not UTF-8"):
        write_image(p, np.zeros((4, 4, 3)), bits=16)
    assert os.listdir(tmp_path) == []
    write_image(tmp_path / "ok.tif", np.zeros((4, 4, 3)), bits=16)
    os.rename(tmp_path / "ok.tif", p)
    with pytest.raises(DataError, match=r"caf\\xe9\.tif: the file name is not UTF-8"):
        read_image(p)
    dng = os.path.join(str(tmp_path), os.fsdecode(b"r\xe9.dng"))
    write_dng(dng, np.full((24, 24), 3000))
    assert read_raw(dng).rgb.shape == (24, 24, 3)  # rawpy given the bytes


def test_npy_rows_of_objects_or_a_scalar(tmp_path):
    """An object array was a bare 'cannot create an OBJECT array from memory buffer' at the
    first read, a 0-d one an IndexError."""
    from silkjax.io.arrays import NpyRows

    np.save(tmp_path / "o.npy", np.array([[1, "a"]], dtype=object), allow_pickle=True)
    np.save(tmp_path / "s.npy", np.float32(3))
    with pytest.raises(DataError, match=r"o\.npy: holds Python objects"):
        NpyRows(tmp_path / "o.npy")
    with pytest.raises(DataError, match=r"s\.npy: holds a single value"):
        NpyRows(tmp_path / "s.npy")


@pytest.mark.parametrize(
    "extra, msg",
    [
        (("--comb", "{d}/open.tif"), "open.tif: given as --open and as --comb"),
        (("--comb", "{d}/comb.tif", "--white", "{d}/open.tif"), "given as --open and as --white"),
        (("--comb", "{d}/comb.tif", "--dark", "{d}/comb.tif"), "given as --comb and as --dark"),
    ],
)
def test_spectra_one_file_in_two_roles(tmp_path, extra, msg, capsys):
    """The open image given again as --comb (or as the white) gave plausible, wrong spectra."""
    for name in ("open", "comb", "dark", "white"):
        write_image(tmp_path / f"{name}.tif", np.full((4, 4, 3), 0.3), bits=16)
    cal = _identity_calibration(tmp_path / "cal.json", 6)
    args = [a.format(d=tmp_path) for a in extra]
    if "--white" not in args:
        args += ["--white", str(tmp_path / "white.tif")]
    if "--dark" not in args:
        args += ["--dark", str(tmp_path / "dark.tif")]
    rc = silk("spectra", "--calibration", cal, "--open", tmp_path / "open.tif",
              "--exposure", "0.01", *args,
              "--out", tmp_path / "s.exr")  # fmt: skip
    assert rc == 1
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "s.exr").exists()


def test_calibrate_camera_counts_an_image_named_twice_once(tmp_path, capsys):
    """An image given twice (its folder and itself) counted as two views: 5 poses passed the
    6-view minimum and wrote a camera.json."""
    import cv2

    from silkjax.io import camera_calibration as cc
    from silkjax.io import perspective as pp
    from silkjax.rectify import PinholeCamera

    board = "9x6,square=20,marker=15"
    spec = cc.parse_board(board)
    cam = PinholeCamera.from_lens(8.0, (7.2, 5.4), (480, 360), np.zeros(5))
    rays = pp.subpixel_rays(cam, 1)
    d = tmp_path / "shots"
    d.mkdir()
    for i, (R, t) in enumerate(pp.calibration_poses(spec, cam, 5, seed=3, fill=0.55)):
        im = cc.to_gray8(pp.render_board_shot(spec, cam, R, t, noise=0.003, seed=i, rays=rays))
        cv2.imwrite(str(d / f"shot_{i}.png"), im)
    out = tmp_path / "camera.json"
    rc = main(["calibrate-camera", str(d), str(d / "shot_0.png"), "--board", board,
               "--out", str(out)])  # fmt: skip
    cap = capsys.readouterr()
    assert rc == 1 and "5 of 5 images show the board" in cap.err
    assert "1 image(s) given twice: each used once" in cap.out
    assert not out.exists()


def test_planar_tiff_read_by_bands(tmp_path):
    """A compressed TIFF with its channels in separate planes (Photoshop's "per channel"
    order) passed read_capture's header checks, then failed at the first band of rows:
    libtiff cannot read part of one ("does not support random access")."""
    import tifffile

    from silkjax.io.images import RowReader

    a = np.random.default_rng(0).integers(0, 65536, (3, 37, 23), dtype=np.uint16)
    p = tmp_path / "planar.tif"
    tifffile.imwrite(p, a, photometric="rgb", planarconfig="separate", compression="zlib",
                     predictor=2, rowsperstrip=7)  # fmt: skip
    want = np.moveaxis(a, 0, -1) / np.float32(65535.0)
    np.testing.assert_allclose(read_image(p, rows=(10, 20)), want[10:20], atol=1e-7)
    r = RowReader(p, channels=["G", "B"])
    got = np.concatenate([r.read(y, min(y + 5, 37)) for y in range(0, 37, 5)])
    r.close()
    np.testing.assert_allclose(got, want[..., 1:], atol=1e-7)


def test_frames_csv_field_over_csv_limit(capture):
    """csv.Error (here a field over csv's 131 072-character limit) is not a ValueError: it
    escaped read_capture as a traceback."""
    from silkjax.io.capture import read_capture

    with open(capture / "frames.csv", "a") as f:
        f.write("x" * 200_000 + ",sample,open,1,2,3,4,0.02\n")
    with pytest.raises(DataError, match=r"frames\.csv:\d+: not a valid CSV \(field larger"):
        read_capture(capture)


def test_spectra_csv_from_a_decimal_comma_locale(tmp_path):
    """A spreadsheet's export in a decimal-comma locale: semicolons between fields, or quoted
    decimal commas; both named as such (were 'first column must be …' with the whole line
    as one name, and a bare 'not a number')."""
    from silkjax.io.spectra import read_responses_csv, read_spectra_csv

    p = tmp_path / "semi.csv"
    p.write_text("wavelength_nm;A;B\n400;0,5;0,25\n")
    with pytest.raises(DataError, match=r"semi\.csv:1: fields are separated by semicolons"):
        read_spectra_csv(p)
    q = tmp_path / "quoted.csv"
    q.write_text('patch,open.R,open.G,open.B\nA,"0,5",0.2,0.1\n')
    with pytest.raises(
        DataError, match=r"quoted\.csv:2: .*'0,5' is not a number \(a decimal comma"
    ):
        read_responses_csv(q)


def test_utf16_text_named(tmp_path):
    from silkjax.io.spectra import read_spectra_csv

    p = tmp_path / "u16.csv"
    p.write_bytes("wavelength_nm,A\n400,0.5\n".encode("utf-16"))
    with pytest.raises(DataError, match=r"u16\.csv:1: spectra CSV is UTF-16 text"):
        read_spectra_csv(p)


def test_chart_patch_named_twice(capture):
    """A [chart] patches list naming one patch twice (a typo for another) paired two chart
    patches with one reference spectrum, silently."""
    from silkjax.io.capture import read_capture

    p = capture / "capture.toml"
    text = p.read_text()
    assert '"neutral 6.5 (.44 D)"' in text
    p.write_text(text.replace('"neutral 6.5 (.44 D)"', '"neutral 8 (.23 D)"'))
    with pytest.raises(
        DataError, match=r"\[chart\] patches: \['neutral 8 \(.23 D\)'\] named twice"
    ):
        read_capture(capture)


@pytest.mark.parametrize("key, value", [("camera_distance_mm", 0.15), ("lamp_distance_mm", 11.0)])
def test_rig_distance_inside_the_sample_window(tmp_path, key, value):
    """A camera or lamp distance in metres or centimetres (0.15 for 150 mm) was accepted:
    a camera inside the sample window, every view direction wrong."""
    from silkjax.io.rig import read_rig

    (tmp_path / "camera.json").write_text(json.dumps(CAMERA))
    geo = {"projection": "perspective", "grid": [64, 64], "mm_per_px": 0.6,
           "camera_distance_mm": 150.0, "lamp_distance_mm": 110.0}  # fmt: skip
    doc = {"geometry": {**geo, key: value}, "camera": {"calibration": "camera.json"}}
    src = str(tmp_path / "capture.toml")
    with pytest.raises(DataError, match=rf"capture\.toml: \[geometry\] {key} = {value:g}: closer"):
        read_rig(doc, str(tmp_path), src, (640, 480))
    doc["geometry"][key] = geo[key]
    assert read_rig(doc, str(tmp_path), src, (640, 480)).camera_distance_mm == 150.0


def test_is_perspective_reads_a_manifest_with_a_bom(tmp_path):
    """is_perspective parsed capture.toml's bytes: a byte-order mark (which read_capture
    drops) made a perspective capture read as rectified."""
    from silkjax.io.rig import is_perspective

    (tmp_path / "capture.toml").write_bytes(
        b'\xef\xbb\xbfschema = "silkjax.capture/1"\n[geometry]\nprojection = "perspective"\n'
    )
    assert is_perspective(tmp_path)
    assert not is_perspective(tmp_path / "nowhere")


def test_frames_csv_file_with_a_nul(capture):
    """A NUL in a file name (a damaged frames.csv) was os.path's bare 'embedded null byte'."""
    from silkjax.io.capture import read_capture

    text = (capture / "frames.csv").read_text()
    (capture / "frames.csv").write_text(text.replace("images/white_open.tif", "images/wh\0ite.tif"))
    with pytest.raises(DataError, match=r"frames\.csv:\d+: column 'file': .* holds a NUL"):
        read_capture(capture)


def test_spectra_responses_and_images_together_refused(tmp_path, identity_calibration, capsys):
    """--responses with --open: the images were ignored without a word."""
    resp = tmp_path / "r.csv"
    resp.write_text("patch,open.R,open.G,open.B\nA,0.5,0.4,0.3\n")
    write_image(tmp_path / "open.tif", np.full((4, 4, 3), 0.3), bits=16)
    out = tmp_path / "s.csv"
    rc = silk("spectra", "--calibration", identity_calibration, "--responses", resp,
              "--open", tmp_path / "open.tif", "--out", out)  # fmt: skip
    assert rc == 1 and "--open: apply to images, not to --responses" in capsys.readouterr().err
    assert not out.exists()


def test_chart_patch_with_a_nan_pixel(tmp_path):
    """One NaN pixel in a patch (a dead pixel of a float image) made the patch's median, and
    so its mean and spread, NaN: the calibration then failed far from the cause."""
    from silkjax.chart import extract_patches, patch_pixels

    img = np.full((40, 60, 3), 0.5)
    corners = [[0, 0], [59, 0], [59, 39], [0, 39]]
    ys, xs = patch_pixels(corners, 4, 6, img.shape[:2])[7]
    img[ys[3], xs[3]] = np.nan
    s = extract_patches(img, corners, 4, 6)
    assert np.all(np.isfinite(s.means)) and np.allclose(s.means, 0.5)
    assert s.rejected[7] == 1 and s.rejected.sum() == 1
    img[ys, xs] = np.inf
    with pytest.raises(ValueError, match=r"patch 7 \(row 1, column 1\) has 0 finite pixels"):
        extract_patches(img, corners, 4, 6)


def test_patch_names_differing_in_case_or_spacing_named(tmp_path):
    from silkjax.io.spectra import match_patches, read_responses_csv, read_spectra_csv

    r = tmp_path / "r.csv"
    r.write_text("patch,open.R,open.G,open.B\nDark  Skin,0.5,0.4,0.3\nwhite,0.9,0.9,0.9\n")
    s = tmp_path / "s.csv"
    s.write_text("wavelength_nm,dark skin,white\n" + "".join(f"{w},0.3,0.9\n" for w in WAVELENGTHS))
    with pytest.raises(DataError, match="differ only in case or spacing, e.g. 'Dark  Skin' and"):
        match_patches(read_responses_csv(r), read_spectra_csv(s))


def test_spectra_csv_transposed_named(tmp_path):
    from silkjax.io.spectra import read_spectra_csv

    p = tmp_path / "t.csv"
    p.write_text(
        "name," + ",".join(f"{w:g}" for w in WAVELENGTHS) + "\nA," + ",".join(["0.5"] * 61)
    )
    with pytest.raises(
        DataError, match=r"t\.csv:1: .*the header holds wavelengths, one sample per"
    ):
        read_spectra_csv(p)


def test_write_capture_round_trips_any_text(capture):
    """A manifest string with a newline (a plan's multi-line TOML description) or a DEL was
    written raw into capture.toml: the finished capture's manifest could not be read."""
    import tomllib

    from silkjax.io.capture import read_capture, write_capture

    text = 'satin, lot 7\nwarp: silk "A"\tweft: C:\\dyes\x7f é'
    doc = tomllib.loads((capture / "capture.toml").read_text())
    del doc["schema"]
    doc["sample"]["description"] = text
    with open(capture / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    (capture / "capture.toml").unlink()
    (capture / "frames.csv").unlink()
    write_capture(capture, doc, rows, comment="written\nagain")
    assert read_capture(capture).manifest["sample"]["description"] == text


def test_frames_csv_windows_paths_named(capture):
    from silkjax.io.capture import read_capture

    text = (capture / "frames.csv").read_text()
    (capture / "frames.csv").write_text(text.replace("images/", "images\\"))
    with pytest.raises(DataError, match=r"frames\.csv:2: .*not found .*write paths with '/'"):
        read_capture(capture)
