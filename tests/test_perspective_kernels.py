"""silkjax.rectify: the pinhole + Brown–Conrady camera, arm poses, area-sampled rectification
and per-pixel light/view directions."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import rectify as rc
from silkjax.geometry import direction

cv2 = pytest.importorskip("cv2")

DIST = (-0.12, 0.05, 0.001, -0.0007, 0.01)


def _camera(size=(320, 240), dist=DIST, dtype=jnp.float32):
    return rc.PinholeCamera.from_lens(
        50.0, (24.0, 18.0), size, dist, principal_offset_px=(2.0, -1.5), dtype=dtype
    )


def test_project_matches_opencv():
    cam = _camera()
    R, t = rc.arm_pose(math.radians(50), math.radians(-30), 250.0)
    X = np.random.default_rng(0).uniform(-20, 20, (64, 3))
    X[:, 2] = np.random.default_rng(1).uniform(-2, 2, 64)
    uv, z = rc.project(jnp.asarray(X, jnp.float32), cam, R, t)
    ref, _ = cv2.projectPoints(
        X,
        cv2.Rodrigues(np.asarray(R, np.float64))[0],
        np.asarray(t, np.float64),
        np.asarray(cam.matrix, np.float64),
        np.asarray(cam.distortion, np.float64),
    )
    np.testing.assert_allclose(np.asarray(uv), ref[:, 0], atol=2e-3)  # float32 pixels
    assert np.all(np.asarray(z) > 0)


def test_undistort_inverts_distort_and_rays_hit_points():
    xy = np.random.default_rng(0).uniform(-0.3, 0.3, (100, 2))
    back = rc.undistort(rc.distort(jnp.asarray(xy), jnp.asarray(DIST)), jnp.asarray(DIST))
    np.testing.assert_allclose(np.asarray(back), xy, atol=1e-6)
    cam = _camera()
    R, t = rc.arm_pose(0.4, 1.0, 300.0)
    X = jnp.asarray([[3.0, -4.0, 0.0], [-10.0, 8.0, 0.0]])
    uv, _ = rc.project(X, cam, R, t)
    ray = np.asarray(rc.pixel_rays(uv, cam))
    Xc = np.asarray(X) @ np.asarray(R).T + np.asarray(t)
    np.testing.assert_allclose(ray[:, :2], Xc[:, :2] / Xc[:, 2:], atol=1e-5)


def test_arm_pose_convention():
    th, ph, d = math.radians(35), math.radians(120), 400.0
    R, t = rc.arm_pose(th, ph, d)
    R = np.asarray(R)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert abs(np.linalg.det(R) - 1) < 1e-6
    C = np.asarray(rc.camera_centre(R, t))
    np.testing.assert_allclose(C, d * np.asarray(direction(th, ph)), atol=1e-3)
    # the optical axis points at the sample origin
    np.testing.assert_allclose(R[2], -C / d, atol=1e-6)
    # at the nadir the camera sees the rectified image: +x right, +y up
    cam = _camera(dist=(0, 0, 0, 0, 0))
    R0, t0 = rc.arm_pose(0.0, 0.0, 300.0)
    uv, _ = rc.project(jnp.asarray([[0.0, 0, 0], [5.0, 0, 0], [0, 5.0, 0]]), cam, R0, t0)
    uv = np.asarray(uv)
    assert uv[1, 0] > uv[0, 0] and abs(uv[1, 1] - uv[0, 1]) < 1e-4
    assert uv[2, 1] < uv[0, 1] and abs(uv[2, 0] - uv[0, 0]) < 1e-4


def _texture(x, y):
    """A smooth test pattern on the sample plane (mm), periods ≥ 14 mm: far above the camera
    pixel (0.33 mm at the nadir), so the camera's own blur stays below the tolerance."""
    return 0.5 + 0.3 * np.sin(0.4 * x + 0.2 * y) * np.cos(0.3 * y) + 0.01 * x


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_rectify_recovers_plane_texture_at_obliquity(dtype):
    import contextlib

    import jax

    with jax.enable_x64(True) if dtype == jnp.float64 else contextlib.nullcontext():
        _rectify_texture(dtype)


def _rectify_texture(dtype):
    from silkjax.io.perspective import plane_points

    cam = _camera(dtype=dtype)
    s, H, W = 0.5, 48, 64  # cells of 0.5 mm, seen over 1.5 camera pixels at the nadir
    grid = rc.sample_grid(H, W, s, dtype=dtype)
    # float64 runs the oblique case only (the dtype path is the same; keeps the suite short)
    for theta in (0.0, 60.0) if dtype == jnp.float32 else (60.0,):
        R, t = rc.arm_pose(math.radians(theta), math.radians(20.0), 220.0)
        R, t = jnp.asarray(R, dtype), jnp.asarray(t, dtype)
        xy, hit = plane_points(cam, np.asarray(R), np.asarray(t), supersample=3)
        frame = np.where(hit, _texture(xy[..., 0], xy[..., 1]), 0.0).mean(-1)[..., None]
        fp = float(np.max(rc.footprint(grid, s, cam, R, t)))
        n = rc.supersampling(fp)
        out, cov = rc.rectify(jnp.asarray(frame, dtype), grid, s, cam, R, t, supersample=n)
        assert out.dtype == dtype and out.shape == (H, W, 1)
        # the cell's area average of the texture (fine quadrature)
        o = (np.arange(8) + 0.5) / 8 - 0.5
        g = np.asarray(grid, np.float64)
        ref = np.mean(
            [_texture(g[..., 0] + a * s, g[..., 1] + b * s) for a in o for b in o], axis=0
        )
        ok = np.asarray(cov) == 1
        assert ok.mean() > 0.95
        err = np.abs(np.asarray(out)[..., 0] - ref)[ok]
        assert err.max() < 0.01, (theta, err.max())
    # a grid larger than the field of view: uncovered cells have coverage 0 and value 0
    big = rc.sample_grid(H, W, 2.0, dtype=dtype)
    out, cov = rc.rectify(jnp.asarray(frame, dtype), big, 2.0, cam, R, t, supersample=2)
    cov = np.asarray(cov)
    assert cov.min() == 0 and cov.max() == 1
    assert np.all(np.asarray(out)[cov == 0] == 0) and np.all(np.isfinite(np.asarray(out)))


def test_footprint_grows_with_obliquity():
    cam = _camera(dist=(0, 0, 0, 0, 0))
    grid = rc.sample_grid(8, 8, 0.2)
    f = []
    for th in (0.0, 60.0):
        R, t = rc.arm_pose(math.radians(th), 0.0, 300.0)
        # along the tilt (x) the cell shrinks by cos θ; across it keeps its size
        f.append(float(np.median(rc.footprint(grid, 0.2, cam, R, t))))
    assert f[1] == pytest.approx(f[0], rel=0.02)  # the longer edge is the unforeshortened one
    assert rc.supersampling(0.3) == 2 and rc.supersampling(5.2) == 6 and rc.supersampling(99) == 8


def test_point_light_and_view_directions():
    lamp = np.array([0.0, -100.0, 100.0])
    pts = jnp.asarray([[0.0, 0.0, 0.0], [0.0, -50.0, 0.0], [30.0, 10.0, 0.0]])
    L, E = rc.point_light(pts, lamp)
    L, E = np.asarray(L), np.asarray(E)
    np.testing.assert_allclose(np.linalg.norm(L, axis=1), 1, atol=1e-6)
    np.testing.assert_allclose(L[0], lamp / np.linalg.norm(lamp), atol=1e-6)
    r2 = np.sum((lamp - np.asarray(pts)) ** 2, axis=1)
    np.testing.assert_allclose(E, np.sum(lamp**2) / r2, rtol=1e-5)  # 1/r², 1 at the origin
    _, Ep = rc.point_light(pts, lamp, profile_exponent=4.0)
    assert float(Ep[0]) == pytest.approx(1.0) and np.all(np.asarray(Ep)[1:] < E[1:])
    V = np.asarray(rc.view_directions(pts, jnp.asarray([0.0, 0.0, 200.0])))
    np.testing.assert_allclose(V[0], [0, 0, 1], atol=1e-6)
    assert V[2, 0] < 0 and V[2, 1] < 0  # towards the camera above the origin


def test_rectify_bad_shapes():
    cam = _camera()
    R, t = rc.arm_pose(0.0, 0.0, 300.0)
    with pytest.raises(ValueError, match=r"rectify: `image` must have shape \(Hc, Wc, C\)"):
        rc.rectify(jnp.zeros((10, 10)), rc.sample_grid(4, 4, 1.0), 1.0, cam, R, t)
    with pytest.raises(ValueError, match=r"`grid` must have shape \(H, W, 3\)"):
        rc.rectify(jnp.zeros((10, 10, 3)), jnp.zeros((4, 4, 2)), 1.0, cam, R, t)


def _cells_frame(cam, R, t, values, s, supersample=8, points=None):
    """A camera frame of a sample whose grid cells (spacing `s` mm) each have one value
    (`values` ``(H, W)``), every camera pixel the exact mean over its square (`supersample`²
    sub-pixels), holder 0 around. `points`: plane_points(cam, R, t, supersample) when the
    caller has it already (it is most of the cost)."""
    from silkjax.io.perspective import plane_points

    H, W = values.shape
    if points is None:
        points = plane_points(cam, np.asarray(R), np.asarray(t), supersample=supersample)
    xy, hit = points
    col = np.floor(xy[..., 0] / s + W / 2).astype(int)
    row = np.floor(-xy[..., 1] / s + H / 2).astype(int)
    inside = hit & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    v = np.where(inside, values[np.clip(row, 0, H - 1), np.clip(col, 0, W - 1)], 0.0)
    return v.mean(-1)[..., None]


def test_area_kernel_reproduces_sub_pixel_cells_without_shift():
    """Cells of exactly 2 × 2 camera pixels at the nadir, pixel edges on cell edges: the area
    kernel gives every cell its own value (nothing of its neighbours, no half-pixel shift);
    the bilinear kernel mixes a fifth of the neighbours in."""
    D, f = 200.0, 1000.0  # camera pixel = D / f = 0.2 mm on the sample
    cam = rc.PinholeCamera(
        jnp.asarray([[f, 0, 63.5], [0, f, 47.5], [0, 0, 1]], jnp.float32),
        jnp.zeros(5, jnp.float32),
        128,
        96,
    )
    R, t = rc.arm_pose(0.0, 0.0, D)
    s, H, W = 2 * D / f, 40, 56
    rng = np.random.default_rng(3)
    values = rng.uniform(0.1, 1.0, (H, W))
    frame = _cells_frame(cam, R, t, values, s)
    grid = rc.sample_grid(H, W, s)
    n = rc.supersampling(float(np.max(rc.footprint(grid, s, cam, R, t))))
    area, cov = rc.rectify(jnp.asarray(frame, jnp.float32), grid, s, cam, R, t, supersample=n)
    assert np.all(np.asarray(cov) == 1)
    np.testing.assert_allclose(np.asarray(area)[..., 0], values, atol=1e-5)
    lin, _ = rc.rectify(
        jnp.asarray(frame, jnp.float32), grid, s, cam, R, t, supersample=n, kernel="bilinear"
    )
    assert np.median(np.abs(np.asarray(lin)[..., 0] - values)) > 0.03
    with pytest.raises(ValueError, match="`kernel` must be one of"):
        rc.rectify(jnp.asarray(frame), grid, s, cam, R, t, kernel="lanczos")


@pytest.mark.parametrize("theta", [0.0, 60.0])
def test_area_kernel_on_oblique_cells_only_blurs_by_the_camera_pixels(theta):
    """Random cells seen obliquely through a distorting lens: the area kernel's error is the
    camera pixels' own blur (the cells' mean over each cell footprint through the pixel box,
    its median error below nine tenths of the bilinear kernel's; a linear ramp is reproduced at
    the cell centres with no bias (no shift of the sampling positions)."""
    from silkjax.io.perspective import plane_points

    cam = _camera()
    s, H, W = 0.5, 32, 40  # 1.5 camera pixels per cell at the nadir
    R, t = rc.arm_pose(math.radians(theta), math.radians(20.0), 220.0)
    R, t = jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)
    grid = rc.sample_grid(H, W, s)
    n = rc.supersampling(float(np.max(rc.footprint(grid, s, cam, R, t))))
    g = np.asarray(grid, np.float64)
    # a steep ramp: half a camera pixel (≥ 0.17 mm) of shift would move it by ≥ 0.02
    xy, hit = plane_points(cam, np.asarray(R), np.asarray(t), supersample=8)
    ramp = lambda x, y: 0.5 + 0.12 * x - 0.07 * y
    frame = np.where(hit, ramp(xy[..., 0], xy[..., 1]), 0.0).mean(-1)[..., None]
    out, cov = rc.rectify(jnp.asarray(frame, jnp.float32), grid, s, cam, R, t, supersample=n)
    ok = np.asarray(cov) == 1
    assert ok.mean() > 0.95
    err = (np.asarray(out)[..., 0] - ramp(g[..., 0], g[..., 1]))[ok]
    # no bias (a shift moves every cell the same way), and the slope-limited pixels keep the
    # ramp linear (a pure box reconstruction's staircase is off by up to 0.01 here)
    assert abs(err.mean()) < 1e-4, err.mean()
    assert np.abs(err).max() < 1e-3, np.abs(err).max()
    # sub-pixel cells
    rng = np.random.default_rng(5)
    values = rng.uniform(0.1, 1.0, (H, W))
    frame = _cells_frame(cam, R, t, values, s, points=(xy, hit))  # the same camera rays
    a, _ = rc.rectify(jnp.asarray(frame, jnp.float32), grid, s, cam, R, t, supersample=n)
    b, _ = rc.rectify(
        jnp.asarray(frame, jnp.float32), grid, s, cam, R, t, supersample=n, kernel="bilinear"
    )
    ea = np.abs(np.asarray(a)[..., 0] - values)[ok]
    eb = np.abs(np.asarray(b)[..., 0] - values)[ok]
    assert np.median(ea) < 0.9 * np.median(eb)
