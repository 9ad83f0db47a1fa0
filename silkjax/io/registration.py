"""Sample-plane registration of perspective frames: the ArUco marker frame on the sample holder
gives each frame's camera pose (OpenCV: ``cv2.aruco.ArucoDetector``, ``cv2.solvePnP`` refined
by ``cv2.solvePnPRefineLM``), checked against the pose the arm angles give.

:func:`register_frame` stops with one sentence naming the frame when its markers cannot be
found (too few in view, occluded) or when the measured pose disagrees with the arm angles by
more than the ``[markers]`` tolerances. A capture without a ``[markers]`` table takes the arm
pose (:func:`arm_pose_of`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from silkjax.io.errors import DataError

__all__ = [
    "MIN_MARKERS",
    "FramePose",
    "layout_of",
    "arm_pose_of",
    "detect_markers",
    "register_frame",
]

MIN_MARKERS = 3
"""Markers a frame must show for its pose to be measured (4 corners each: 12 points)."""


@dataclass(frozen=True)
class FramePose:
    """A frame's camera pose ``X_cam = R X + t`` (mm), how it was found, and its check.

    `source` ``"markers"`` or ``"arm"``; `ids` the markers used; `reprojection_px` the
    distance of every detected marker corner from its reprojection under the pose ``(4·M,)``;
    `arm_rotation_deg` / `arm_centre_mm` how far the pose lies from the arm's."""

    rotation: np.ndarray
    translation: np.ndarray
    source: str
    ids: tuple[int, ...] = ()
    reprojection_px: np.ndarray | None = None
    arm_rotation_deg: float = 0.0
    arm_centre_mm: float = 0.0

    @property
    def centre(self) -> np.ndarray:
        return -self.rotation.T @ self.translation


def layout_of(markers: dict):
    """The :class:`silkjax.io.perspective.MarkerLayout` of a validated ``[markers]`` table
    (:class:`silkjax.io.rig.RigSpec` ``.markers``)."""
    from silkjax.io.perspective import marker_layout

    return marker_layout(
        markers["window_mm"],
        markers["size_mm"],
        per_side=markers["per_side"],
        gap_mm=markers["gap_mm"],
        dictionary=markers["dictionary"],
        first_id=markers["first_id"],
    )


def arm_pose_of(frame, distance_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The nominal pose of `frame`'s camera from its arm angles (theta_v, phi_v, degrees) at
    `distance_mm` (:func:`silkjax.rectify.arm_pose`)."""
    from silkjax.rectify import arm_pose

    R, t = arm_pose(math.radians(frame.theta_v), math.radians(frame.phi_v), float(distance_mm))
    return np.asarray(R, np.float64), np.asarray(t, np.float64)


def detect_markers(image: np.ndarray, layout) -> dict[int, np.ndarray]:
    """ArUco markers of `layout`'s dictionary in a frame (linear float ``(H, W[, C])`` or
    uint8), corners refined to sub-pixel.

    **Returns:** ``{id: corners (4, 2) px}`` for the ids that belong to `layout` (others are
    ignored)."""
    import cv2

    from silkjax.io.camera_calibration import _dictionary, to_gray8

    g = image if image.dtype == np.uint8 and image.ndim == 2 else to_gray8(image)
    d, _ = _dictionary(layout.dictionary)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 3
    params.cornerRefinementMaxIterations = 100
    params.cornerRefinementMinAccuracy = 0.001
    det = cv2.aruco.ArucoDetector(d, params)
    corners, ids, _ = det.detectMarkers(g)
    known = set(int(i) for i in layout.ids)
    out = {}
    if ids is not None:
        for c, i in zip(corners, np.asarray(ids).ravel()):
            if int(i) in known:
                out[int(i)] = np.asarray(c, np.float64).reshape(4, 2)
    return out


def _sample(g: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a grey image at float positions (clamped to the image)."""
    H, W = g.shape
    x = np.clip(x, 0, W - 1.001)
    y = np.clip(y, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    return (
        g[y0, x0] * (1 - fx) * (1 - fy)
        + g[y0, x0 + 1] * fx * (1 - fy)
        + g[y0 + 1, x0] * (1 - fx) * fy
        + g[y0 + 1, x0 + 1] * fx * fy
    )


def refine_corners(
    gray: np.ndarray, corners: np.ndarray, camera, *, cells: int = 6, samples: int = 24
) -> np.ndarray:
    """Sub-pixel marker corners from its four edges: along each edge (its middle 70 %), the
    position of the step from the black border to the white margin (from the area under the
    normalised profile), undistorted with the camera's model, a straight line fitted to them, and the
    corners as the lines' intersections, distorted back into the frame. A corner detector
    (``cornerSubPix``) is pulled into the black square at a marker's convex corner by about a
    quarter pixel; edge lines are not.

    **Arguments:** `gray` ``(H, W)`` float image; `corners` ``(4, 2)`` px (detector order);
    `camera` the calibrated camera; `cells` the marker's side in cells (bits + 2 border
    cells): the search across an edge stays within 0.4 of a cell of it.

    **Returns:** refined corners ``(4, 2)`` px (the input where an edge is too short or flat,
    or where a refined corner moves by more than a third of a cell).
    """
    import cv2

    K = np.asarray(camera.matrix, np.float64)
    dist = np.asarray(camera.distortion, np.float64)
    g = np.asarray(gray, np.float64)
    lines = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        e = b - a
        L = float(np.linalg.norm(e))
        if L < 8:
            return corners
        u = e / L
        n = np.array([-u[1], u[0]])
        s = np.linspace(0.15, 0.85, samples)[:, None] * e + a
        reach = min(3.0, 0.4 * L / cells)
        if reach < 0.75:
            return corners
        offs = np.linspace(-reach, reach, 61)
        pts = s[:, None, :] + offs[None, :, None] * n
        prof = _sample(g, pts[..., 0], pts[..., 1])
        grad = np.abs(np.gradient(prof, axis=1))
        if grad.max() <= 0:
            return corners
        # the edge from the area under the normalised profile (unbiased for a box-integrated
        # step read bilinearly, which a half-way crossing or a gradient peak is not: they lock
        # to the pixel grid on edges aligned with it)
        lo = np.median(prof[:, :8], axis=1)
        hi = np.median(prof[:, -8:], axis=1)
        span = hi - lo
        if np.any(np.abs(span) < 1e-6):
            return corners
        q = np.clip((prof - lo[:, None]) / span[:, None], 0.0, 1.0)
        area = np.trapezoid(q, offs, axis=1)
        o = reach - area  # q rises from 0 to 1 across the edge at o
        edge = s + o[:, None] * n
        und = cv2.undistortPoints(edge.reshape(-1, 1, 2), K, dist, criteria=(3, 50, 1e-12)).reshape(
            -1, 2
        )
        c = und.mean(axis=0)
        _, _, vt = np.linalg.svd(und - c)
        lines.append((c, vt[0]))
    out = np.empty((4, 2))
    for k in range(4):
        (c1, d1), (c2, d2) = lines[k - 1], lines[k]  # the edges meeting at corner k
        A = np.stack([d1, -d2], axis=1)
        if abs(np.linalg.det(A)) < 1e-9:
            return corners
        ab = np.linalg.solve(A, c2 - c1)
        out[k] = c1 + ab[0] * d1
    from silkjax.rectify import distort

    xy = np.asarray(distort(out, dist))
    new = np.stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], axis=1)
    cell = float(np.linalg.norm(corners[1] - corners[0])) / cells
    if not np.all(np.isfinite(new)) or np.max(np.linalg.norm(new - corners, axis=1)) > cell / 3:
        return corners
    return new


def register_frame(
    image: np.ndarray,
    frame,
    camera,
    layout,
    *,
    distance_mm: float,
    tolerance_deg: float = 2.0,
    tolerance_mm: float = 5.0,
    name: str | None = None,
    refine: bool = True,
) -> FramePose:
    """Measure a frame's camera pose from the marker frame and check it against the arm.

    **Arguments:** `image` the camera frame; `frame` its :class:`silkjax.io.capture.Frame`
    (arm angles; `file` names it in errors); `camera` the calibrated
    :class:`silkjax.rectify.PinholeCamera`; `layout` the marker layout (:func:`layout_of`);
    `distance_mm` the camera arm's radius; `tolerance_deg`, `tolerance_mm` the largest
    rotation and camera-centre differences from the arm pose; `refine` the corners from the
    markers' edge lines (:func:`refine_corners`).

    **Returns:** :class:`FramePose` (source ``"markers"``).

    **Raises:** :class:`~silkjax.io.errors.DataError` naming the frame: fewer than
    :data:`MIN_MARKERS` markers found, or the pose off the arm's by more than the tolerance.
    """
    import cv2

    from silkjax.rectify import rotation_angle_deg

    where = name or getattr(frame, "file", "frame")
    line = getattr(frame, "line", None)
    found = detect_markers(image, layout)
    if refine and found:
        g = np.asarray(image, np.float64)
        g = g.mean(axis=-1) if g.ndim == 3 else g
        from silkjax.io.camera_calibration import _dictionary

        cells = _dictionary(layout.dictionary)[0].markerSize + 2
        found = {i: refine_corners(g, c, camera, cells=cells) for i, c in found.items()}
    if len(found) < MIN_MARKERS:
        raise DataError(
            where,
            f"found {len(found)} of {len(layout.ids)} holder markers"
            + (f" (ids {sorted(found)})" if found else "")
            + f"; at least {MIN_MARKERS} are needed to measure the camera pose: are the markers "
            "occluded, out of view or of another dictionary than [markers] dictionary "
            f"= {layout.dictionary!r}?",
            line=line,
        )
    ids = sorted(found)
    index = {int(i): k for k, i in enumerate(layout.ids)}
    obj = np.concatenate([layout.corners[index[i]] for i in ids]).astype(np.float64)
    img = np.concatenate([found[i] for i in ids]).astype(np.float64)
    K = np.asarray(camera.matrix, np.float64)
    dist = np.asarray(camera.distortion, np.float64)
    R0, t0 = arm_pose_of(frame, distance_mm)
    rv0 = cv2.Rodrigues(R0)[0]
    ok, rv, tv = cv2.solvePnP(
        obj,
        img,
        K,
        dist,
        rvec=rv0.copy(),
        tvec=t0.reshape(3, 1).copy(),
        useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        raise DataError(where, "solvePnP found no camera pose for the detected markers", line=line)
    rv, tv = cv2.solvePnPRefineLM(obj, img, K, dist, rv, tv)
    R = cv2.Rodrigues(rv)[0]
    t = np.asarray(tv, np.float64).ravel()
    proj, _ = cv2.projectPoints(obj, rv, tv, K, dist)
    err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
    d_rot = rotation_angle_deg(R, R0)
    d_c = float(np.linalg.norm(-R.T @ t - (-R0.T @ t0)))
    if d_rot > tolerance_deg or d_c > tolerance_mm:
        raise DataError(
            where,
            f"the camera pose from {len(ids)} markers differs from the arm's (theta_v = "
            f"{frame.theta_v:g}, phi_v = {frame.phi_v:g} deg at {distance_mm:g} mm) by "
            f"{d_rot:.2f} deg and {d_c:.1f} mm (tolerance {tolerance_deg:g} deg, "
            f"{tolerance_mm:g} mm): check the frame's arm angles in frames.csv and "
            "[geometry] camera_distance_mm",
            line=line,
        )
    return FramePose(R, t, "markers", tuple(ids), err, d_rot, d_c)
