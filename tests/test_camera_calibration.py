"""Camera calibration from simulated ChArUco shots (silkjax.io.camera_calibration) and the
`silkjax calibrate-camera` command."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from silkjax.io import camera_calibration as cc  # noqa: E402
from silkjax.io import perspective as pp  # noqa: E402
from silkjax.io.errors import DataError  # noqa: E402
from silkjax.rectify import PinholeCamera  # noqa: E402

BOARD = "9x6,square=20,marker=15"
TRUE_DIST = np.array([-0.18, 0.09, 0.0008, -0.0005, 0.0])


@pytest.fixture(scope="module")
def shots():
    """14 noisy 8-bit shots of the board through a wide-angle lens with visible barrel
    distortion (about 10 px at the frame's corners)."""
    spec = cc.parse_board(BOARD)
    cam = PinholeCamera.from_lens(
        8.0, (7.2, 5.4), (480, 360), TRUE_DIST, principal_offset_px=(3.0, -2.0)
    )
    rays = pp.subpixel_rays(cam, 3)
    poses = pp.calibration_poses(spec, cam, 14, seed=3, fill=0.55)
    ims = [
        (
            f"shot_{i:02d}.png",
            cc.to_gray8(pp.render_board_shot(spec, cam, R, t, noise=0.003, seed=i, rays=rays)),
        )
        for i, (R, t) in enumerate(poses)
    ]
    return spec, cam, poses, ims


def _homography_residual(spec, K, dist, true_cam, poses) -> float:
    """Largest distance (px) of the true corner images, undistorted with (K, dist), from the
    best homography of the board: 0 for a perfect distortion model, whatever K's error."""
    C = np.asarray(cc.charuco_board(spec).getChessboardCorners(), np.float64)
    Kt = np.asarray(true_cam.matrix, np.float64)
    worst = 0.0
    for R, t in poses:
        q, _ = cv2.projectPoints(C, cv2.Rodrigues(R)[0], t, Kt, TRUE_DIST)
        u = cv2.undistortPoints(q, K, dist, P=K, criteria=(3, 100, 1e-12)).reshape(-1, 2)
        H, _ = cv2.findHomography(C[:, :2], u, 0)
        h = cv2.perspectiveTransform(C[None, :, :2], H)[0]
        worst = max(worst, float(np.linalg.norm(h - u, axis=1).max()))
    return worst


def test_calibration_recovers_focal_length_and_distortion(shots):
    spec, cam, poses, ims = shots
    cal = cc.calibrate(ims, spec)
    K = np.asarray(cam.matrix, np.float64)
    assert len(cal.per_image_rms_px) == len(ims)
    assert cal.rms_px < 0.3, cal.rms_px
    # focal length within 0.5 %
    assert abs(cal.matrix[0, 0] / K[0, 0] - 1) < 0.005, cal.matrix
    assert abs(cal.matrix[1, 1] / K[1, 1] - 1) < 0.005, cal.matrix
    # undistorted with the estimate, the board's corners lie on a pinhole image within 0.2 px;
    # left distorted they miss it by more than three times that
    assert _homography_residual(spec, cal.matrix, cal.distortion, cam, poses) < 0.2
    assert _homography_residual(spec, cal.matrix, np.zeros(5), cam, poses) > 0.6


def test_too_few_views_and_bad_rms_are_refused(shots):
    spec, _, _, ims = shots
    with pytest.raises(DataError, match="need at least 6 views"):
        cc.calibrate(ims[:4], spec)
    blank = [(f"blank_{i}.png", np.full((360, 480), 128, np.uint8)) for i in range(8)]
    with pytest.raises(DataError, match=r"0 of 8 images show the board.*0 board corners"):
        cc.calibrate(blank, spec)
    with pytest.raises(DataError, match="above the limit 0.01 px"):
        cc.calibrate(ims, spec, max_rms=0.01)


@pytest.mark.parametrize(
    "text, msg",
    [
        ("9x6", "square= is missing"),
        ("9by6,square=20,marker=15", "is not COLSxROWS"),
        ("9x6,square=20,marker=25", "need 0 < marker < square"),
        ("9x6,square=20,marker=15,dict=NOPE", "unknown ArUco dictionary"),
        ("9x6,square=20,marker=15,colour=red", "unknown key 'colour'"),
    ],
)
def test_board_spec_errors(text, msg):
    with pytest.raises(ValueError, match=msg):
        cc.parse_board(text)


def test_camera_json_round_trip_and_errors(tmp_path, shots):
    spec, cam, _, ims = shots
    cal = cc.calibrate(ims[:8], spec)
    p = tmp_path / "camera.json"
    cc.write_camera(p, cal)
    with pytest.raises(FileExistsError):
        cc.write_camera(p, cal)
    back = cc.read_camera(p)
    np.testing.assert_allclose(np.asarray(back.matrix), cal.matrix, rtol=1e-6)
    assert (back.width, back.height) == (480, 360)
    doc = json.loads(p.read_text())
    assert doc["schema"] == "silkjax.camera/1" and doc["views"] == 8
    cases = {
        "missing.json": (None, "not found"),
        "garbage.json": ("{not json", "not valid JSON"),
        "schema.json": (json.dumps({**doc, "schema": "x/1"}), "schema = 'x/1'"),
        "k.json": (json.dumps({**doc, "camera_matrix": [[1, 2], [3, 4]]}), "camera_matrix"),
        "d.json": (json.dumps({**doc, "distortion": [0.1, float("nan")]}), "distortion"),
        "nosize.json": (
            json.dumps({k: v for k, v in doc.items() if k != "image_size"}),
            "'image_size' missing",
        ),
    }
    for name, (text, msg) in cases.items():
        q = tmp_path / name
        if text is not None:
            q.write_text(text)
        with pytest.raises(DataError, match=msg) as e:
            cc.read_camera(q)
        assert name in str(e.value) and "\n" not in str(e.value)


def test_cli_calibrate_camera(tmp_path, shots, capsys):
    from silkjax_cli.main import main

    spec, cam, _, ims = shots
    paths = []
    for name, im in ims[:9]:
        p = tmp_path / name
        cv2.imwrite(str(p), im)
        paths.append(str(p))
    out = tmp_path / "camera.json"
    assert main(["calibrate-camera", *paths, "--board", BOARD, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "RMS reprojection error" in text and "shot_00.png" in text
    assert cc.read_camera(out).width == 480
    # refuses: existing output, too few views, bad board spec, unreadable image; nothing written
    assert main(["calibrate-camera", *paths, "--board", BOARD, "--out", str(out)]) == 1
    assert "exists" in capsys.readouterr().err
    out2 = tmp_path / "camera2.json"
    assert main(["calibrate-camera", *paths[:3], "--board", BOARD, "--out", str(out2)]) == 1
    err = capsys.readouterr().err
    assert "need at least 6 views" in err and len(err.strip().splitlines()) == 1
    assert main(["calibrate-camera", *paths, "--board", "9x6", "--out", str(out2)]) == 1
    assert "square= is missing" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_text("not an image")
    assert main(["calibrate-camera", str(bad), *paths, "--board", BOARD, "--out", str(out2)]) == 1
    assert "bad.png" in capsys.readouterr().err
    assert not os.path.exists(out2)


def test_cli_defaults_match_library():
    from silkjax_cli import cmd_camera

    assert cmd_camera.DEFAULT_MAX_RMS == cc.DEFAULT_MAX_RMS
    assert cmd_camera.DEFAULT_MIN_VIEWS == cc.DEFAULT_MIN_VIEWS
