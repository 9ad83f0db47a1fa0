"""Marker-based camera poses of perspective frames (silkjax.io.registration)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("cv2")

from silkjax.io.capture import Frame  # noqa: E402
from silkjax.io.errors import DataError  # noqa: E402
from silkjax.io.registration import register_frame  # noqa: E402
from silkjax.rectify import arm_pose, rotation_angle_deg  # noqa: E402


@pytest.fixture(scope="module")
def rig_frames():
    """Three frames (nadir, 45°, 60°) of the sample in its marker frame through the simulated
    rig at a 720x480 frame (markers 6 mm ≈ 40 px), each with a small arm pose error."""
    import cv2

    from silkjax.io.perspective_sim import Rig, _Renderer
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene

    o = SimulationOptions(
        128, 128, views=4, ps_lights=3, projection="perspective", rig={"oversample": 2.0}
    )
    rig = Rig(o)
    ren = _Renderer(SyntheticScene(o), rig)
    rng = np.random.default_rng(7)
    frames = []
    for k, (tv, pv) in enumerate(((0.0, 0.0), (45.0, 30.0), (60.0, -100.0))):
        R0, t0 = (
            np.asarray(x, np.float64) for x in arm_pose(math.radians(tv), math.radians(pv), 150.0)
        )
        dR = cv2.Rodrigues(rng.normal(0, math.radians(0.3), 3))[0]
        C = -R0.T @ t0 + rng.normal(0, 0.5, 3)
        R = dR @ R0
        t = -R @ C
        lamp = 110 * np.array([0.5, 0.0, math.sqrt(0.75)])
        img = ren.expose(ren.reflectance("sample", "open", lamp, R, t), "open", f"v{k}")
        fr = Frame(2 + k, f"images/view_{k}.tif", "", "sample", "open", 30, 0, tv, pv, 0.02)
        frames.append((img, fr, R, t))
    return rig, frames


def test_pose_from_markers(rig_frames):
    rig, frames = rig_frames
    for img, fr, R, t in frames:
        p = register_frame(img, fr, rig.camera, rig.layout, distance_mm=150.0)
        assert p.source == "markers" and len(p.ids) == 12
        assert np.median(p.reprojection_px) <= 0.2, (fr.theta_v, np.median(p.reprojection_px))
        # the markers measure the arm's pose error: the pose is the true one within 0.1 deg
        assert rotation_angle_deg(p.rotation, R) < 0.1
        assert np.linalg.norm(p.centre - (-R.T @ t)) < 0.3
        assert p.arm_rotation_deg > 0.05 or p.arm_centre_mm > 0.2


def test_occluded_markers_and_wrong_arm_angle_stop_with_the_frame_named(rig_frames):
    rig, frames = rig_frames
    img, fr, _, _ = frames[1]
    # a wrong arm angle in frames.csv: 8 degrees off
    bad = Frame(fr.line, fr.file, "", "sample", "open", 30, 0, fr.theta_v + 8, fr.phi_v, 0.02)
    with pytest.raises(
        DataError, match=r"images/view_1\.tif:3: the camera pose from 12 markers"
    ) as e:
        register_frame(img, bad, rig.camera, rig.layout, distance_mm=150.0)
    assert "tolerance 2 deg" in str(e.value) and "\n" not in str(e.value)
    # a hand over the holder: everything but a band through the middle is covered
    covered = img.copy()
    h = covered.shape[0]
    covered[: h // 2 - 20] = 0.1
    covered[h // 2 + 20 :] = 0.1
    covered[:, : covered.shape[1] // 2 - 120] = 0.1
    with pytest.raises(DataError, match=r"view_1\.tif:3: found [0-2] of 12 holder markers") as e:
        register_frame(covered, fr, rig.camera, rig.layout, distance_mm=150.0)
    assert "occluded" in str(e.value)
    # a [markers] dictionary that is not the printed one
    from silkjax.io.perspective import marker_layout

    other = marker_layout(rig.window_mm, 6.0, dictionary="DICT_6X6_50")
    with pytest.raises(DataError, match="found 0 of 12 holder markers"):
        register_frame(img, fr, rig.camera, other, distance_mm=150.0)
