"""Perspective cameras on the goniometer arm: projection, rectification to the sample plane,
per-pixel light and view directions and irradiance (DESIGN.md §2 conventions).

The sample lies in ``z = 0`` of the *sample frame* (millimetres), its normal ``+z``, ``x`` to the
right of the rectified image and ``y`` up. The *rectified grid* is the fixed grid of sample-plane
points the fit works on: pixel ``(row, col)`` of an ``(H, W)`` grid at `mm_per_px` is the point
``x = (col − (W−1)/2)·s``, ``y = −(row − (H−1)/2)·s``, ``z = 0``.

Cameras follow OpenCV's conventions: camera axes ``x`` right, ``y`` down, ``z`` forward; the pose
``(R, t)`` maps sample-frame points to camera coordinates ``X_c = R X + t``; pixel coordinates
have the centre of the top-left pixel at ``(0, 0)``; lens distortion is Brown–Conrady with
OpenCV's five coefficients ``(k1, k2, p1, p2, k3)``.

Everything here is pure JAX (no I/O); :mod:`silkjax.io.camera_calibration` estimates the
intrinsics with OpenCV and :mod:`silkjax.io.perspective` renders simulated camera frames.

References: D. C. Brown, "Decentering distortion of lenses", Photogrammetric Engineering 32
(1966); Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22 (2000);
P. S. Heckbert, "Fundamentals of texture mapping and image warping" (1989) for the
footprint-based area sampling.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "PinholeCamera",
    "distort",
    "undistort",
    "project",
    "pixel_rays",
    "arm_pose",
    "camera_centre",
    "sample_grid",
    "footprint",
    "supersampling",
    "rectify",
    "KERNELS",
    "view_directions",
    "point_light",
]


class PinholeCamera(eqx.Module):
    """Intrinsics of a calibrated camera.

    - `matrix` ``(3, 3)``: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    - `distortion` ``(5,)``: Brown–Conrady ``(k1, k2, p1, p2, k3)`` (OpenCV order).
    - `width`, `height`: image size in pixels (static).
    """

    matrix: Array
    distortion: Array
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    @staticmethod
    def from_lens(
        focal_mm: float,
        sensor_mm: tuple[float, float],
        size: tuple[int, int],
        distortion=(0.0, 0.0, 0.0, 0.0, 0.0),
        *,
        principal_offset_px: tuple[float, float] = (0.0, 0.0),
        dtype=jnp.float32,
    ) -> PinholeCamera:
        """A camera from a lens focal length and a sensor size (mm, width × height) imaged onto
        `size` ``(width, height)`` pixels; the principal point sits at the image centre plus
        `principal_offset_px` ``(dx, dy)``."""
        w, h = size
        fx = focal_mm * w / sensor_mm[0]
        fy = focal_mm * h / sensor_mm[1]
        cx = (w - 1) / 2 + principal_offset_px[0]
        cy = (h - 1) / 2 + principal_offset_px[1]
        K = jnp.asarray([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype)
        return PinholeCamera(K, jnp.asarray(distortion, dtype), int(w), int(h))


def distort(xy: ArrayLike, distortion: ArrayLike) -> Array:
    """Brown–Conrady distortion of normalised image coordinates ``(..., 2)`` (``x/z, y/z``):
    ``x' = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²)``, and likewise for y."""
    xy = jnp.asarray(xy)
    k1, k2, p1, p2, k3 = (jnp.asarray(distortion, xy.dtype)[i] for i in range(5))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def undistort(xy_distorted: ArrayLike, distortion: ArrayLike, *, iterations: int = 30) -> Array:
    """The inverse of :func:`distort` by fixed-point iteration (converges for the moderate
    distortion of photographic lenses; 30 iterations reach ~1e-7 in normalised units)."""
    return _undistort(jnp.asarray(xy_distorted), jnp.asarray(distortion), iterations)


@eqx.filter_jit
def _undistort(xd: Array, distortion: Array, iterations: int) -> Array:
    k1, k2, p1, p2, k3 = (jnp.asarray(distortion, xd.dtype)[i] for i in range(5))

    def step(_, xy):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return jnp.stack([(xd[..., 0] - dx) / radial, (xd[..., 1] - dy) / radial], axis=-1)

    return jax.lax.fori_loop(0, iterations, step, xd)


def project(
    points: ArrayLike, camera: PinholeCamera, rotation: ArrayLike, translation: ArrayLike
) -> tuple[Array, Array]:
    """Pixel positions of sample-frame points.

    **Arguments:** `points` ``(..., 3)`` mm; `camera`; `rotation` ``(3, 3)`` and `translation`
    ``(3,)`` mm, the pose mapping sample-frame points to camera coordinates.

    **Returns:** ``(pixels (..., 2) as (x, y), depth (...,) mm)``; depth ≤ 0 means behind the
    camera (its pixel position is meaningless).
    """
    X = jnp.asarray(points)
    R = jnp.asarray(rotation, X.dtype)
    t = jnp.asarray(translation, X.dtype)
    Xc = X @ R.T + t
    z = Xc[..., 2]
    zs = jnp.where(z > 1e-9, z, 1.0)
    xy = distort(Xc[..., :2] / zs[..., None], camera.distortion)
    K = jnp.asarray(camera.matrix, X.dtype)
    u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    return jnp.stack([u, v], axis=-1), z


@eqx.filter_jit
def pixel_rays(pixels: ArrayLike, camera: PinholeCamera) -> Array:
    """Undistorted ray directions ``(..., 3)`` in camera coordinates (``z = 1``) of pixel
    positions ``(..., 2)``."""
    p = jnp.asarray(pixels)
    K = jnp.asarray(camera.matrix, p.dtype)
    y = (p[..., 1] - K[1, 2]) / K[1, 1]
    x = (p[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    xy = undistort(jnp.stack([x, y], axis=-1), camera.distortion)
    return jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)


def arm_pose(theta: ArrayLike, phi: ArrayLike, distance: ArrayLike) -> tuple[Array, Array]:
    """The pose of a camera on the goniometer arm, looking at the sample origin from the
    direction ``(θ, φ)`` (radians, :func:`silkjax.geometry.direction`) at `distance` mm.

    The camera is the nadir camera (image x = sample +x, image down = sample −y) turned by
    ``R_z(φ) R_y(θ)``: at ``θ = 0, φ = 0`` its image is the rectified image.

    **Returns:** ``(R (3, 3), t (3,))`` with ``X_c = R X + t``.
    """
    th = jnp.asarray(theta)
    if not jnp.issubdtype(th.dtype, jnp.floating):
        th = th.astype(jnp.float32)
    ph = jnp.asarray(phi, th.dtype)
    d = jnp.asarray(distance, th.dtype)
    ct, st, cp, sp = jnp.cos(th), jnp.sin(th), jnp.cos(ph), jnp.sin(ph)
    z, o = jnp.zeros_like(th), jnp.ones_like(th)
    Rz = jnp.stack([jnp.stack([cp, -sp, z]), jnp.stack([sp, cp, z]), jnp.stack([z, z, o])])
    Ry = jnp.stack([jnp.stack([ct, z, st]), jnp.stack([z, o, z]), jnp.stack([-st, z, ct])])
    c2w = Rz @ Ry @ jnp.diag(jnp.asarray([1.0, -1.0, -1.0], th.dtype))
    centre = d * jnp.stack([st * cp, st * sp, ct])
    R = c2w.T
    return R, -R @ centre


def camera_centre(rotation: ArrayLike, translation: ArrayLike) -> Array:
    """The camera's centre ``−Rᵀ t`` ``(3,)`` in the sample frame (mm)."""
    R = jnp.asarray(rotation)
    return -R.T @ jnp.asarray(translation, R.dtype)


def sample_grid(height: int, width: int, mm_per_px: float, *, dtype=jnp.float32) -> Array:
    """Sample-plane positions ``(H, W, 3)`` mm of the rectified grid's pixel centres (see the
    module docstring; the grid is centred on the sample origin)."""
    s = jnp.asarray(mm_per_px, dtype)
    x = (jnp.arange(width, dtype=dtype) - (width - 1) / 2) * s
    y = -(jnp.arange(height, dtype=dtype) - (height - 1) / 2) * s
    X, Y = jnp.meshgrid(x, y)
    return jnp.stack([X, Y, jnp.zeros_like(X)], axis=-1)


def footprint(
    grid: ArrayLike,
    mm_per_px: ArrayLike,
    camera: PinholeCamera,
    rotation: ArrayLike,
    translation: ArrayLike,
) -> Array:
    """Size in camera pixels of each grid cell's image: the longer of the projected cell's two
    edge vectors ``(H, W)`` (≥ 1 means the camera sees the cell over more than one pixel and a
    single sample would alias)."""
    G = jnp.asarray(grid)
    h = 0.5 * jnp.asarray(mm_per_px, G.dtype)
    ex = jnp.asarray([1.0, 0.0, 0.0], G.dtype) * h
    ey = jnp.asarray([0.0, 1.0, 0.0], G.dtype) * h
    p = lambda X: project(X, camera, rotation, translation)[0]
    dx = jnp.linalg.norm(p(G + ex) - p(G - ex), axis=-1)
    dy = jnp.linalg.norm(p(G + ey) - p(G - ey), axis=-1)
    return jnp.maximum(dx, dy)


def supersampling(max_footprint: float, *, limit: int = 8) -> int:
    """Samples per cell axis for :func:`rectify` so that samples are at most one camera pixel
    apart inside the largest cell footprint (at least 2: a cell is then always averaged over
    its area, not read at one point)."""
    if not math.isfinite(max_footprint):
        return limit
    return int(min(limit, max(2, math.ceil(max_footprint))))


KERNELS = ("area", "bilinear")
"""How :func:`rectify` reads the camera frame: ``"area"`` (the default) integrates the frame
exactly over each sub-cell's share of the cell's footprint, each camera pixel taken as its own
mean over its square (with a slope-limited linear part, so that linear shading stays linear);
``"bilinear"`` reads it bilinearly at the sub-cell centres (a tent filter one pixel wide on top
of the pixels' own box: it blurs the cell into its neighbours)."""


def _minmod(a: Array, b: Array) -> Array:
    return jnp.where(a * b > 0, jnp.sign(a) * jnp.minimum(jnp.abs(a), jnp.abs(b)), 0.0)


def _slopes(image: Array) -> tuple[Array, Array]:
    """Per-pixel slopes along x (columns) and y (rows) of `image` ``(Hc, Wc, C)``: the
    smaller of the one-sided differences, 0 where they disagree in sign (minmod; 0 at the
    frame's edge)."""
    du = jnp.diff(image, axis=1)
    dv = jnp.diff(image, axis=0)
    zu = jnp.zeros_like(image[:, :1])
    zv = jnp.zeros_like(image[:1])
    su = _minmod(jnp.concatenate([zu, du], axis=1), jnp.concatenate([du, zu], axis=1))
    sv = _minmod(jnp.concatenate([zv, dv], axis=0), jnp.concatenate([dv, zv], axis=0))
    return su, sv


def _area(image: Array, slopes: tuple[Array, Array], uv: Array, half: Array) -> Array:
    """The mean of `image` ``(Hc, Wc, C)`` over the rectangles centred at `uv` ``(..., 2)``
    with half-sides `half` ``(..., 2)`` (each clipped to one pixel: a rectangle then covers at
    most 3 × 3 pixels; outside the frame the edge pixels repeat).

    Inside its square (pixel ``(r, c)`` covers ``[c − ½, c + ½] × [r − ½, r + ½]``) the frame
    is taken as linear with the pixel's value as its mean and the limited `slopes`
    (:func:`_slopes`): a constant where the frame steps (a cell's edge), the ramp where it is
    smooth, so that the mean over any rectangle reproduces both piecewise-constant cells and
    linear shading."""
    Hc, Wc = image.shape[0], image.shape[1]
    su, sv = slopes
    h = jnp.clip(half, 1e-6, 1.0)
    lo, hi = uv - h, uv + h
    first = jnp.floor(lo + 0.5)  # the pixel holding the rectangle's lower edge

    def overlap(axis: int) -> tuple[list[Array], list[Array]]:
        w, m = [], []
        for a in range(3):
            c = first[..., axis] + a
            a0 = jnp.maximum(lo[..., axis], c - 0.5)
            a1 = jnp.minimum(hi[..., axis], c + 0.5)
            w.append(jnp.clip(a1 - a0, 0.0, None))
            m.append(0.5 * (a0 + a1) - c)  # the overlap's centre, from the pixel's centre
        return w, m

    (wu, mu), (wv, mv) = overlap(0), overlap(1)
    cols = [jnp.clip(first[..., 0].astype(jnp.int32) + a, 0, Wc - 1) for a in range(3)]
    rows = [jnp.clip(first[..., 1].astype(jnp.int32) + b, 0, Hc - 1) for b in range(3)]
    total = 0.0
    for b in range(3):
        for a in range(3):
            r, c = rows[b], cols[a]
            v = image[r, c] + su[r, c] * mu[a][..., None] + sv[r, c] * mv[b][..., None]
            total = total + v * (wu[a] * wv[b])[..., None]
    norm = (wu[0] + wu[1] + wu[2]) * (wv[0] + wv[1] + wv[2])
    return total / norm[..., None]


def _bilinear(image: Array, uv: Array) -> tuple[Array, Array]:
    """Bilinear samples of `image` ``(Hc, Wc, C)`` at pixel positions ``(..., 2)``, and whether
    each position lies inside the image (within half a pixel of the outer pixel centres)."""
    Hc, Wc = image.shape[0], image.shape[1]
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= -0.5) & (u <= Wc - 0.5) & (v >= -0.5) & (v <= Hc - 0.5)
    u = jnp.clip(u, 0.0, Wc - 1.0)
    v = jnp.clip(v, 0.0, Hc - 1.0)
    x0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, max(Wc - 2, 0))
    y0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, max(Hc - 2, 0))
    fx = (u - x0)[..., None]
    fy = (v - y0)[..., None]
    x1 = jnp.minimum(x0 + 1, Wc - 1)
    y1 = jnp.minimum(y0 + 1, Hc - 1)
    a = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    b = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return a * (1 - fy) + b * fy, inside


@eqx.filter_jit
def rectify(
    image: ArrayLike,
    grid: ArrayLike,
    mm_per_px: ArrayLike,
    camera: PinholeCamera,
    rotation: ArrayLike,
    translation: ArrayLike,
    *,
    supersample: int = 2,
    kernel: str = "area",
) -> tuple[Array, Array]:
    """Resample a camera frame onto the rectified grid with area (box) anti-aliasing.

    Each grid cell is split into ``supersample × supersample`` sub-cells *on the sample plane*;
    each sub-cell's centre is projected through the camera and the frame is read there, and the
    cell takes the mean of the sub-cells that land inside the frame. With ``kernel="area"`` (the
    default) a sub-cell reads the exact mean of the frame (each camera pixel constant over its
    square) over its footprint: the rectangle of the sub-cell's projected area, centred on its
    image, sized from the cell's local projection (perspective and distortion). The cell's
    value is then the area average of what the camera recorded over the cell's footprint, with
    no blur beyond the camera pixels' own: a camera pixel straddling the cell's edge counts
    with the fraction of it inside. ``kernel="bilinear"`` reads the frame bilinearly at the
    sub-cell centres (the earlier behaviour; its one-pixel tent filter smears a narrow
    highlight into the neighbouring cells). Choosing `supersample` from the largest
    :func:`footprint` (:func:`supersampling`) keeps the sub-cells ≤ 1 camera pixel apart.

    **Arguments:** `image` ``(Hc, Wc, C)`` camera frame; `grid` ``(H, W, 3)`` sample-plane
    points (:func:`sample_grid`); `mm_per_px` the grid spacing; `camera`, `rotation`,
    `translation` the calibrated camera and its pose; `supersample` (keyword, static); `kernel`
    (keyword, static) one of :data:`KERNELS`.

    **Returns:** ``(rectified (H, W, C), coverage (H, W))``, coverage the fraction of the
    cell's samples inside the frame and in front of the camera (0 = not seen: the value is 0).
    """
    img = jnp.asarray(image)
    if img.ndim != 3:
        raise ValueError(f"rectify: `image` must have shape (Hc, Wc, C), got {img.shape}")
    G = jnp.asarray(grid, img.dtype)
    if G.ndim != 3 or G.shape[-1] != 3:
        raise ValueError(f"rectify: `grid` must have shape (H, W, 3), got {G.shape}")
    n = int(supersample)
    if n < 1:
        raise ValueError(f"rectify: `supersample` must be >= 1, got {n}")
    if kernel not in KERNELS:
        raise ValueError(f"rectify: `kernel` must be one of {KERNELS}, got {kernel!r}")
    s = jnp.asarray(mm_per_px, img.dtype)
    offs = (jnp.arange(n, dtype=img.dtype) + 0.5) / n - 0.5
    half = None
    if kernel == "area":
        # the cell's projected edge vectors (camera pixels); a sub-cell's footprint is 1/n of
        # them: their bounding rectangle, scaled to the sub-cell's projected area
        p = lambda X: project(X, camera, rotation, translation)[0]
        ex = jnp.asarray([0.5, 0.0, 0.0], img.dtype) * s
        ey = jnp.asarray([0.0, 0.5, 0.0], img.dtype) * s
        a = p(G + ex) - p(G - ex)
        b = p(G + ey) - p(G - ey)
        box = jnp.abs(a) + jnp.abs(b)
        area = jnp.abs(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])
        scale = jnp.sqrt(area / jnp.maximum(box[..., 0] * box[..., 1], 1e-30))
        half = box * (scale / (2 * n))[..., None]
        slopes = _slopes(img)

    def body(k, acc):
        total, count = acc
        ox = offs[k % n] * s
        oy = offs[k // n] * s
        X = G + jnp.stack([ox, oy, jnp.zeros_like(ox)])
        uv, depth = project(X, camera, rotation, translation)
        val, inside = _bilinear(img, uv)
        if half is not None:
            val = _area(img, slopes, uv, half)
        ok = inside & (depth > 0)
        return total + jnp.where(ok[..., None], val, 0.0), count + ok.astype(img.dtype)

    zeros = (jnp.zeros(G.shape[:2] + img.shape[-1:], img.dtype), jnp.zeros(G.shape[:2], img.dtype))
    total, count = jax.lax.fori_loop(0, n * n, body, zeros)
    out = total / jnp.maximum(count, 1.0)[..., None]
    return out, count / (n * n)


def view_directions(points: ArrayLike, centre: ArrayLike) -> Array:
    """Unit directions ``(..., 3)`` from sample-plane `points` ``(..., 3)`` to the camera
    `centre` ``(3,)`` (mm; :func:`camera_centre`)."""
    d = jnp.asarray(centre) - jnp.asarray(points)
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def point_light(
    points: ArrayLike,
    position: ArrayLike,
    *,
    profile_exponent: ArrayLike = 0.0,
    axis: ArrayLike | None = None,
) -> tuple[Array, Array]:
    """Directions and relative irradiance of a point lamp at `position` ``(3,)`` mm.

    The lamp's radiant intensity falls off as ``cos^m ψ`` (``m`` = `profile_exponent`, 0 =
    isotropic) with ``ψ`` the angle from its `axis` (default: aimed at the sample origin). The
    irradiance *normal to the ray* is ``I(ψ) / r²``, given relative to the value at the sample
    origin (``cos^m 0 · 1/|position|²``): 1 at the centre, falling off as the lamp gets nearer
    (the cosine of incidence on the surface is the reflection model's, not included here).

    **Arguments:** `points` ``(..., 3)`` mm on the sample plane; `position` ``(3,)`` mm.

    **Returns:** ``(directions (..., 3) unit vectors to the lamp, irradiance (...,))``.
    """
    X = jnp.asarray(points)
    p = jnp.asarray(position, X.dtype)
    d = p - X
    r = jnp.linalg.norm(d, axis=-1)
    L = d / r[..., None]
    a = -p / jnp.linalg.norm(p) if axis is None else jnp.asarray(axis, X.dtype)
    a = a / jnp.linalg.norm(a)
    cos_psi = jnp.clip(jnp.sum(-L * a, axis=-1), 0.0, 1.0)
    m = jnp.asarray(profile_exponent, X.dtype)
    E = cos_psi**m * jnp.sum(p * p) / (r * r)
    return L, E


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees of the rotation ``a bᵀ`` between two rotation matrices (numpy)."""
    c = (np.trace(np.asarray(a) @ np.asarray(b).T) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, float(c)))))
