"""What a real rig's camera sees: planar targets rendered through a calibrated pinhole camera
with lens distortion (the simulator's camera, :mod:`silkjax.rectify` for the model).

Rendering is inverse: every camera pixel is split into ``s × s`` sub-pixels, each sub-pixel's
ray is undistorted (:func:`silkjax.rectify.pixel_rays`) and intersected with the target plane,
the target is evaluated there, and the sub-pixels are averaged (a box-filtered pixel, so edges
and marker bits are anti-aliased as a real sensor integrates them).

- :func:`board_reflectance` / :func:`render_board_shot`: a ChArUco calibration board (markers
  drawn from OpenCV's dictionary bits, black 0.04 and white 0.9 reflectance).
- :func:`marker_layout` / :func:`marker_reflectance`: the ArUco marker frame printed on the
  sample holder around the sample window (its layout is part of ``capture.toml`` ``[markers]``).
- :func:`plane_points`: the sample-plane point under every sub-pixel of a camera frame, for the
  simulator's sample rendering.
"""

from __future__ import annotations

import math

import numpy as np

from silkjax.io.camera_calibration import BoardSpec, _dictionary, charuco_board

__all__ = [
    "BLACK",
    "WHITE",
    "board_reflectance",
    "render_board_shot",
    "calibration_poses",
    "plane_points",
    "subpixel_rays",
    "MarkerLayout",
    "marker_layout",
    "marker_reflectance",
]

BLACK, WHITE = 0.04, 0.9
"""Reflectance of the printed black and white (matte paper and toner)."""


def _marker_bits(dictionary: str, marker_id: int) -> np.ndarray:
    """The marker's cells with its 1-cell black border, True = white, ``(n+2, n+2)``."""
    import cv2

    d, _ = _dictionary(dictionary)
    n = d.markerSize + 2
    return cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1) > 127


def board_reflectance(spec: BoardSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Reflectance of the ChArUco board at board-frame points (mm, origin at the board's
    top-left corner, x along the columns, y along the rows); white paper margin of half a
    square around the board, grey 0.3 beyond."""
    board = charuco_board(spec)
    sq, ml = spec.square_mm, spec.marker_mm
    cols, rows = spec.squares
    c = np.floor(x / sq).astype(np.int64)
    r = np.floor(y / sq).astype(np.int64)
    inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
    out = np.where(inside & ((r + c) % 2 == 0), BLACK, WHITE)
    obj = np.asarray(board.getObjPoints(), np.float64)
    ids = np.asarray(board.getIds()).ravel()
    bits = np.stack([_marker_bits(spec.dictionary, i) for i in ids])  # (M, n, n)
    n = bits.shape[1]
    # which marker (if any) sits in each square
    which = np.full((rows, cols), -1, np.int64)
    for k, corners in enumerate(obj):
        which[int(corners[0, 1] // sq), int(corners[0, 0] // sq)] = k
    k = np.where(inside, which[np.clip(r, 0, rows - 1), np.clip(c, 0, cols - 1)], -1)
    has = k >= 0
    ks = k[has]
    u = (x[has] - obj[ks, 0, 0]) / ml
    v = (y[has] - obj[ks, 0, 1]) / ml
    m = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
    iu = np.clip((u * n).astype(np.int64), 0, n - 1)
    iv = np.clip((v * n).astype(np.int64), 0, n - 1)
    val = out[has]
    val[m] = np.where(bits[ks[m], iv[m], iu[m]], WHITE, BLACK)
    out[has] = val
    margin = 0.5 * sq
    paper = (x >= -margin) & (x < cols * sq + margin) & (y >= -margin) & (y < rows * sq + margin)
    return np.where(inside | paper, out, 0.3)


def subpixel_rays(camera, supersample: int, rows: slice | None = None) -> np.ndarray:
    """Undistorted rays ``(h, W, s², 3)`` (camera coordinates, z = 1) of every sub-pixel of
    the camera's frame (or of its `rows`); pass them to :func:`plane_points` to render many
    frames of one camera."""
    import jax.numpy as jnp

    from silkjax.rectify import pixel_rays

    s = int(supersample)
    ys = np.arange(camera.height)[rows if rows is not None else slice(None)]
    xs = np.arange(camera.width)
    o = (np.arange(s) + 0.5) / s - 0.5
    oy, ox = np.meshgrid(o, o, indexing="ij")
    px = xs[None, :, None] + ox.ravel()[None, None, :]
    py = ys[:, None, None] + oy.ravel()[None, None, :]
    px, py = np.broadcast_arrays(px, py)
    uv = np.stack([px, py], axis=-1)
    return np.asarray(pixel_rays(jnp.asarray(uv, jnp.float64 if _x64() else jnp.float32), camera))


def _x64() -> bool:
    import jax

    return bool(jax.config.read("jax_enable_x64"))


def plane_points(
    camera,
    rotation: np.ndarray,
    translation: np.ndarray,
    *,
    supersample: int = 2,
    rows=None,
    rays: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Where every sub-pixel's ray meets the plane ``z = 0`` of the frame the pose refers to.

    **Arguments:** `camera` (:class:`silkjax.rectify.PinholeCamera`); `rotation` ``(3, 3)``,
    `translation` ``(3,)`` mm mapping plane-frame points to camera coordinates; `supersample`
    sub-pixels per axis; `rows` optional slice of camera rows; `rays` precomputed
    :func:`subpixel_rays` (then `supersample` and `rows` are not used).

    **Returns:** ``(points (h, W, s², 2) mm in the plane, hit (h, W, s²) bool)`` — `hit` is
    False where the ray misses the plane's front (parallel, or the plane behind the camera).
    """
    d = rays if rays is not None else subpixel_rays(camera, supersample, rows)
    d = np.asarray(d, np.float64)
    R = np.asarray(rotation, np.float64)
    t = np.asarray(translation, np.float64)
    Hm = np.stack([R[:, 0], R[:, 1], t], axis=1)
    q = d @ np.linalg.inv(Hm).T
    w = q[..., 2]
    hit = w > 1e-12
    ws = np.where(hit, w, 1.0)
    return q[..., :2] / ws[..., None], hit


def render_board_shot(
    spec: BoardSpec,
    camera,
    rotation: np.ndarray,
    translation: np.ndarray,
    *,
    supersample: int = 3,
    illumination: float = 1.0,
    noise: float = 0.0,
    seed: int = 0,
    rays: np.ndarray | None = None,
) -> np.ndarray:
    """A linear grey image ``(H, W)`` in [0, 1] of the ChArUco board seen by `camera` at the
    pose ``(rotation, translation)`` (board frame → camera, mm), with Gaussian noise of
    standard deviation `noise` (fraction of full scale); `rays` as for :func:`plane_points`."""
    xy, hit = plane_points(camera, rotation, translation, supersample=supersample, rays=rays)
    val = np.where(hit, board_reflectance(spec, xy[..., 0], xy[..., 1]), 0.3)
    img = illumination * val.mean(axis=-1)
    if noise > 0:
        img = img + noise * np.random.default_rng(seed).standard_normal(img.shape)
    return np.clip(img, 0.0, 1.0)


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis, np.float64) * angle)[0]


def calibration_poses(
    spec: BoardSpec, camera, count: int, *, seed: int = 0, fill: float = 0.7
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`count` varied board poses for calibration shots: the board tilted by 15–40° about
    random in-plane axes, turned about its normal, moved off the optical axis, at a distance
    where it fills about `fill` of the frame's width — every chessboard corner in view.

    **Returns:** ``[(R (3, 3), t (3,))]`` board frame → camera (mm).
    """
    import jax.numpy as jnp

    from silkjax.rectify import project

    rng = np.random.default_rng(seed)
    board = charuco_board(spec)
    corners = np.asarray(board.getChessboardCorners(), np.float64)
    bw, bh = spec.squares[0] * spec.square_mm, spec.squares[1] * spec.square_mm
    centre = np.array([bw / 2, bh / 2, 0.0])
    fx = float(camera.matrix[0, 0])
    dist = fx * bw / (fill * camera.width)
    poses = []
    tries = 0
    while len(poses) < count:
        tries += 1
        if tries > 200 * count:  # pragma: no cover - generous limits always succeed
            raise ValueError("calibration_poses: cannot keep the board in view; lower `fill`")
        tilt = math.radians(rng.uniform(15, 45))
        a = rng.uniform(0, 2 * math.pi)
        Rt = _rot([math.cos(a), math.sin(a), 0.0], tilt)
        Rn = _rot([0, 0, 1.0], math.radians(rng.uniform(-20, 20)))
        R = Rt @ Rn
        z = dist * rng.uniform(0.85, 1.4)
        off = rng.uniform(-0.3, 0.3, 2) * z * camera.width / fx
        t = np.array([off[0], off[1], z]) - R @ centre
        uv, z = project(jnp.asarray(corners), camera, jnp.asarray(R), jnp.asarray(t))
        uv = np.asarray(uv)
        m = 8.0
        if (
            np.all(np.asarray(z) > 0)
            and uv[:, 0].min() > m
            and uv[:, 0].max() < camera.width - 1 - m
            and uv[:, 1].min() > m
            and uv[:, 1].max() < camera.height - 1 - m
        ):
            poses.append((R, t))
    return poses


# ---------------------------------------------------------------------------------------------
# the marker frame on the sample holder


class MarkerLayout:
    """ArUco markers on the sample holder, in the sample frame (mm; z = 0 plane, x right, y up).

    - `ids` ``(M,)``; `corners` ``(M, 4, 3)`` mm, each marker's corners in OpenCV's order (the
      marker's own top-left, top-right, bottom-right, bottom-left as printed, seen from above
      with the sample frame's y up);
    - `dictionary`; `size_mm` marker side; `window_mm` ``(w, h)`` the sample window.
    """

    def __init__(self, ids, corners, dictionary: str, size_mm: float, window_mm):
        self.ids = np.asarray(ids, np.int64)
        self.corners = np.asarray(corners, np.float64)
        self.dictionary = dictionary
        self.size_mm = float(size_mm)
        self.window_mm = (float(window_mm[0]), float(window_mm[1]))

    def as_manifest(self) -> dict:
        """The ``[markers]`` table of ``capture.toml``."""
        return {
            "layout": "frame",
            "dictionary": self.dictionary,
            "size_mm": self.size_mm,
            "window_mm": list(self.window_mm),
            "per_side": int(len(self.ids) // 4),
            "first_id": int(self.ids.min()),
        }


def marker_layout(
    window_mm: tuple[float, float],
    size_mm: float,
    *,
    per_side: int = 3,
    gap_mm: float | None = None,
    dictionary: str = "DICT_4X4_50",
    first_id: int = 0,
) -> MarkerLayout:
    """The ``"frame"`` layout: `per_side` markers of side `size_mm` along each edge of the sample
    window ``(w, h)`` mm (centred on the sample origin), `gap_mm` (default size/4) outside the
    window's edge, evenly spread along the edge; ids counted from `first_id`, clockwise from the
    top edge."""
    _, key = _dictionary(dictionary)
    w, h = float(window_mm[0]), float(window_mm[1])
    s = float(size_mm)
    g = s / 4 if gap_mm is None else float(gap_mm)
    if per_side < 1:
        raise ValueError(f"marker_layout: `per_side` must be >= 1, got {per_side}")
    centres = []
    span = lambda L: [(-L / 2 + L * (k + 0.5) / per_side) for k in range(per_side)]
    cy = h / 2 + g + s / 2
    cx = w / 2 + g + s / 2
    centres += [(x, cy) for x in span(w)]  # top
    centres += [(cx, -y) for y in span(h)]  # right, top to bottom
    centres += [(-x, -cy) for x in span(w)]  # bottom, right to left
    centres += [(-cx, y) for y in span(h)]  # left, bottom to top
    half = s / 2
    corners = [
        [
            [x - half, y + half, 0],
            [x + half, y + half, 0],
            [x + half, y - half, 0],
            [x - half, y - half, 0],
        ]
        for x, y in centres
    ]
    ids = np.arange(first_id, first_id + len(centres))
    return MarkerLayout(ids, corners, key, s, (w, h))


def marker_reflectance(
    layout: MarkerLayout, x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Reflectance of the printed markers at sample-plane points (mm) and where they are.

    **Returns:** ``(reflectance, on_marker)`` of the points' shape; `on_marker` marks the
    markers' squares (their black borders included) and a white quiet zone of two cells
    around each (the holder's paper)."""
    out = np.full(np.shape(x), WHITE)
    on = np.zeros(np.shape(x), bool)
    for c, mid in zip(layout.corners, layout.ids):
        bits = _marker_bits(layout.dictionary, mid)
        n = bits.shape[0]
        x0, y0 = c[0, 0], c[0, 1]  # top-left (smallest x, largest y)
        u = (x - x0) / layout.size_mm
        v = (y0 - y) / layout.size_mm
        quiet = 2.0 / n
        zone = (u >= -quiet) & (u < 1 + quiet) & (v >= -quiet) & (v < 1 + quiet)
        m = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
        on |= zone
        if m.any():
            iu = np.clip((u[m] * n).astype(np.int64), 0, n - 1)
            iv = np.clip((v[m] * n).astype(np.int64), 0, n - 1)
            out[m] = np.where(bits[iv, iu], WHITE, BLACK)
    return out, on
