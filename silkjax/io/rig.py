"""The perspective-rig keys of ``capture.toml`` (docs/capture-format.md, "Perspective captures").

A capture whose frames are camera images (not yet rectified to the sample) says so with
``[geometry] projection = "perspective"`` and gives what rectification needs:

- ``[camera] calibration``: a ``camera.json`` (schema ``silkjax.camera/1``, from ``silkjax
  calibrate-camera``) whose image size is the frames' size;
- ``[geometry] grid = [W, H]`` and ``mm_per_px``: the rectified grid on the sample plane;
- ``[geometry] camera_distance_mm``: the camera centre's distance from the sample origin (the
  camera arm's radius: with the arm angles it gives each frame's nominal pose);
- ``[geometry] lamp_distance_mm`` (a number, or ``"distant"`` for a lamp at infinity) and
  optionally ``lamp_profile_exponent`` (the lamp's ``cos^m`` beam, 0 = isotropic; used only
  when the white frames cannot measure the profile: white frames from one camera position
  under two lamp positions, :func:`silkjax.io.rectify_capture.measure_lamp_profile`);
- ``[markers]`` (optional): the ArUco marker frame around the sample window — ``layout =
  "frame"``, ``dictionary``, ``size_mm``, ``window_mm = [w, h]``, ``per_side``, ``first_id``,
  ``gap_mm``, and the tolerances ``pose_tolerance_deg`` / ``pose_tolerance_mm`` between the pose
  the markers give and the arm's.

:func:`read_rig` validates them (called by :func:`silkjax.io.capture.read_capture`) and raises
:class:`~silkjax.io.errors.DataError` naming the file and key.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from silkjax.io.errors import DataError

__all__ = ["PROJECTIONS", "CAMERA_KEYS", "GEOMETRY_KEYS", "MARKER_KEYS", "RigSpec", "read_rig"]

PROJECTIONS = ("rectified", "perspective")
CAMERA_KEYS = ("calibration",)
GEOMETRY_KEYS = (
    "projection",
    "grid",
    "mm_per_px",
    "camera_distance_mm",
    "lamp_distance_mm",
    "lamp_profile_exponent",
)
MARKER_KEYS = (
    "layout",
    "dictionary",
    "size_mm",
    "window_mm",
    "per_side",
    "first_id",
    "gap_mm",
    "pose_tolerance_deg",
    "pose_tolerance_mm",
)
"""The keys this module adds to ``capture.toml``'s tables."""


@dataclass(frozen=True)
class RigSpec:
    """Validated perspective-rig settings of a capture (see the module docstring).
    `lamp_distance_mm` is ``math.inf`` for a distant lamp; `markers` is None without a
    ``[markers]`` table, else a dict of its validated values."""

    calibration: str
    camera: object
    grid: tuple[int, int]
    mm_per_px: float
    camera_distance_mm: float
    lamp_distance_mm: float
    lamp_profile_exponent: float
    markers: dict | None


def _num(t: dict, table: str, key: str, src: str, *, required: bool, default=None, lo=0.0):
    if key not in t:
        if required:
            raise DataError(
                src, f"[{table}] {key}: missing (required for projection = 'perspective')"
            )
        return default
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= lo:
        raise DataError(src, f"[{table}] {key} = {v!r}: expected a number > {lo:g}")
    return float(v)


def read_rig(doc: dict, root: str, src: str, frame_size: tuple[int, int]) -> RigSpec | None:
    """Validate the perspective keys of a parsed ``capture.toml`` `doc`.

    **Arguments:** `root` the dataset folder; `src` the manifest path (for messages);
    `frame_size` ``(W, H)`` of the frames.

    **Returns:** :class:`RigSpec`, or None for a rectified capture (``projection`` absent or
    ``"rectified"``; then none of the perspective keys may be given).
    """
    from silkjax.io.camera_calibration import read_camera

    geo = doc.get("geometry", {}) or {}
    cam = doc.get("camera", {}) or {}
    mk = doc.get("markers")
    projection = geo.get("projection", "rectified")
    if projection not in PROJECTIONS:
        raise DataError(
            src, f"[geometry] projection = {projection!r}: expected one of {', '.join(PROJECTIONS)}"
        )
    if projection == "rectified":
        given = [f"[geometry] {k}" for k in GEOMETRY_KEYS[1:] if k in geo]
        given += [f"[camera] {k}" for k in CAMERA_KEYS if k in cam]
        given += ["[markers]"] if mk is not None else []
        if given:
            raise DataError(
                src,
                f"{', '.join(given)} given, but the frames are rectified: set [geometry] "
                "projection = 'perspective' for camera images",
            )
        return None
    if "calibration" not in cam:
        raise DataError(
            src,
            "[camera] calibration: missing; projection = 'perspective' needs the camera's "
            "camera.json (silkjax calibrate-camera)",
        )
    rel = cam["calibration"]
    if not isinstance(rel, str) or not rel.strip() or os.path.isabs(rel):
        raise DataError(src, f"[camera] calibration = {rel!r}: expected a path inside the dataset")
    full = os.path.realpath(os.path.join(root, rel))
    if os.path.commonpath([full, os.path.realpath(root)]) != os.path.realpath(root):
        raise DataError(src, f"[camera] calibration: '{rel}' leads outside the dataset folder")
    camera = read_camera(full)  # names the file and field
    if (camera.width, camera.height) != tuple(frame_size):
        raise DataError(
            full,
            f"image_size = [{camera.width}, {camera.height}], but the frames are "
            f"{frame_size[0]}x{frame_size[1]}: a calibration of another camera or resolution",
        )
    grid = geo.get("grid")
    if (
        not isinstance(grid, list)
        or len(grid) != 2
        or not all(isinstance(g, int) and not isinstance(g, bool) and g >= 8 for g in grid)
    ):
        raise DataError(
            src, f"[geometry] grid = {grid!r}: expected [W, H], the rectified grid in pixels (>= 8)"
        )
    s = _num(geo, "geometry", "mm_per_px", src, required=True)
    D = _num(geo, "geometry", "camera_distance_mm", src, required=True)
    lamp = geo.get("lamp_distance_mm")
    if lamp == "distant":
        lamp_d = math.inf
    else:
        if lamp is None:
            raise DataError(
                src,
                "[geometry] lamp_distance_mm: missing; give the lamp's distance in mm or 'distant'",
            )
        lamp_d = _num(geo, "geometry", "lamp_distance_mm", src, required=True)
    half = 0.5 * math.hypot(grid[0] * s, grid[1] * s)
    for key, d in (("camera_distance_mm", D), ("lamp_distance_mm", lamp_d)):
        if d <= half:
            # closer to the origin than the grid's corners: inside the sample window (or a
            # distance in metres or centimetres where millimetres are read)
            raise DataError(
                src,
                f"[geometry] {key} = {d:g}: closer than the rectified grid's corners "
                f"({half:.4g} mm from its centre, grid x mm_per_px); distances are in "
                "millimetres",
            )
    m = _num(geo, "geometry", "lamp_profile_exponent", src, required=False, default=0.0, lo=-1e-12)
    markers = None
    if mk is not None:
        markers = _markers(mk, src)
        w, h = markers["window_mm"]
        gw, gh = grid[0] * s, grid[1] * s
        if gw > w * 1.001 or gh > h * 1.001:
            raise DataError(
                src,
                f"[geometry] grid x mm_per_px = {gw:g} x {gh:g} mm is larger than the marker "
                f"frame's window {w:g} x {h:g} mm: the grid would cover the markers",
            )
    return RigSpec(
        calibration=full,
        camera=camera,
        grid=(int(grid[0]), int(grid[1])),
        mm_per_px=s,
        camera_distance_mm=D,
        lamp_distance_mm=lamp_d,
        lamp_profile_exponent=m,
        markers=markers,
    )


def _markers(t: dict, src: str) -> dict:
    from silkjax.io.camera_calibration import _dictionary

    if not isinstance(t, dict):
        raise DataError(src, "[markers] must be a table")
    for k in t:
        if k not in MARKER_KEYS:
            raise DataError(
                src, f"[markers] {k}: unknown key; [markers] takes {', '.join(MARKER_KEYS)}"
            )
    layout = t.get("layout", "frame")
    if layout != "frame":
        raise DataError(src, f"[markers] layout = {layout!r}: the one layout is 'frame'")
    name = t.get("dictionary", "DICT_4X4_50")
    try:
        _, name = _dictionary(str(name))
    except ValueError as e:
        raise DataError(src, f"[markers] dictionary: {e}") from None
    size = _num(t, "markers", "size_mm", src, required=True)
    win = t.get("window_mm")
    if (
        not isinstance(win, list)
        or len(win) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and v > 0 for v in win)
    ):
        raise DataError(src, f"[markers] window_mm = {win!r}: expected [w, h] in mm")
    per = t.get("per_side", 3)
    first = t.get("first_id", 0)
    for k, v in (("per_side", per), ("first_id", first)):
        if not isinstance(v, int) or isinstance(v, bool) or v < (1 if k == "per_side" else 0):
            raise DataError(
                src, f"[markers] {k} = {v!r}: expected an integer >= {1 if k == 'per_side' else 0}"
            )
    gap = _num(t, "markers", "gap_mm", src, required=False, default=size / 4, lo=-1e-12)
    tol_deg = _num(t, "markers", "pose_tolerance_deg", src, required=False, default=2.0)
    tol_mm = _num(t, "markers", "pose_tolerance_mm", src, required=False, default=5.0)
    return {
        "layout": layout,
        "dictionary": name,
        "size_mm": size,
        "window_mm": (float(win[0]), float(win[1])),
        "per_side": per,
        "first_id": first,
        "gap_mm": gap,
        "pose_tolerance_deg": tol_deg,
        "pose_tolerance_mm": tol_mm,
    }


def is_perspective(dataset: str | os.PathLike) -> bool:
    """Whether the dataset's ``capture.toml`` declares ``[geometry] projection =
    "perspective"`` (False when it cannot be read: :func:`~silkjax.io.capture.read_capture`
    then reports why)."""
    import tomllib

    from silkjax.io.text import read_text  # a byte-order mark dropped, as read_capture does

    try:
        doc = tomllib.loads(read_text(os.path.join(os.fspath(dataset), "capture.toml")))
    except (DataError, tomllib.TOMLDecodeError):
        return False
    geo = doc.get("geometry")
    return isinstance(geo, dict) and geo.get("projection") == "perspective"
