"""Camera calibration from ChArUco board images with OpenCV, and the ``camera.json`` file.

A ChArUco board is a chessboard whose white squares carry ArUco markers: the markers identify
each chessboard corner, so a view need not show the whole board. :func:`calibrate` detects the
corners in every image (``cv2.aruco.CharucoDetector``), runs ``cv2.calibrateCamera`` (pinhole +
Brown–Conrady ``k1 k2 p1 p2 k3``), reports the RMS and per-image reprojection errors, and
refuses a calibration that is clearly bad (too few usable views, RMS above a limit).

``camera.json`` (schema ``silkjax.camera/1``)::

    {"schema": "silkjax.camera/1",
     "image_size": [W, H],                      # pixels
     "camera_matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],   # pixels, pixel centres at integers
     "distortion": [k1, k2, p1, p2, k3],        # OpenCV / Brown–Conrady
     "rms_px": 0.12, "per_image_rms_px": {"shot_00.png": 0.1, ...},
     "board": {"squares": [9, 6], "square_mm": 20, "marker_mm": 15, "dictionary": "DICT_5X5_100"},
     "views": 14, "created_by": "silkjax calibrate-camera"}

Only ``schema``, ``image_size``, ``camera_matrix`` and ``distortion`` are needed to use a file;
the rest documents how it was made.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from silkjax.io.errors import DataError

__all__ = [
    "SCHEMA",
    "BoardSpec",
    "parse_board",
    "charuco_board",
    "detect_board",
    "Calibration",
    "calibrate",
    "write_camera",
    "read_camera",
    "to_gray8",
]

SCHEMA = "silkjax.camera/1"
DEFAULT_MAX_RMS = 1.0
"""Pixels: a calibration whose RMS reprojection error is above this is refused (a good one on
a sharp board is 0.1–0.5 px)."""
DEFAULT_MIN_VIEWS = 6
MIN_CORNERS = 6
"""Chessboard corners a view must show to be used (fewer do not constrain its pose)."""


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: `squares` (columns, rows) of `square_mm`, markers of `marker_mm` from
    the OpenCV `dictionary` (e.g. ``"DICT_5X5_100"``)."""

    squares: tuple[int, int]
    square_mm: float
    marker_mm: float
    dictionary: str = "DICT_5X5_100"

    def as_dict(self) -> dict:
        return {
            "squares": list(self.squares),
            "square_mm": self.square_mm,
            "marker_mm": self.marker_mm,
            "dictionary": self.dictionary,
        }

    def text(self) -> str:
        return (
            f"{self.squares[0]}x{self.squares[1]},square={self.square_mm:g},"
            f"marker={self.marker_mm:g},dict={self.dictionary}"
        )


def _dictionary(name: str):
    import cv2

    key = name if name.startswith("DICT_") else f"DICT_{name}"
    if not hasattr(cv2.aruco, key):
        names = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise ValueError(f"unknown ArUco dictionary {name!r}; use one of {', '.join(names)}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key)), key


def parse_board(text: str) -> BoardSpec:
    """A board from ``"COLSxROWS,square=MM,marker=MM[,dict=DICT_5X5_100]"`` (squares, not
    inner corners), e.g. ``"9x6,square=20,marker=15"``.

    **Raises:** ``ValueError`` naming what is wrong."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    usage = (
        "expected COLSxROWS,square=MM,marker=MM[,dict=DICT_5X5_100], e.g. 9x6,square=20,marker=15"
    )
    if not parts:
        raise ValueError(f"board {text!r}: {usage}")
    try:
        cols, rows = (int(x) for x in parts[0].lower().split("x"))
    except ValueError:
        raise ValueError(f"board {text!r}: {parts[0]!r} is not COLSxROWS; {usage}") from None
    kv = {}
    for p in parts[1:]:
        if "=" not in p:
            raise ValueError(f"board {text!r}: {p!r} is not key=value; {usage}")
        k, v = (s.strip() for s in p.split("=", 1))
        if k not in ("square", "marker", "dict"):
            raise ValueError(f"board {text!r}: unknown key {k!r}; {usage}")
        kv[k] = v
    for k in ("square", "marker"):
        if k not in kv:
            raise ValueError(f"board {text!r}: {k}= is missing; {usage}")
    try:
        sq, mk = float(kv["square"]), float(kv["marker"])
    except ValueError:
        raise ValueError(f"board {text!r}: square and marker must be numbers (mm)") from None
    if cols < 3 or rows < 3:
        raise ValueError(f"board {text!r}: need at least 3x3 squares, got {cols}x{rows}")
    if not (math.isfinite(sq) and sq > 0 and math.isfinite(mk) and 0 < mk < sq):
        raise ValueError(
            f"board {text!r}: need 0 < marker < square (mm), got square={sq:g}, marker={mk:g}"
        )
    _, key = _dictionary(kv.get("dict", "DICT_5X5_100"))
    return BoardSpec((cols, rows), sq, mk, key)


def charuco_board(spec: BoardSpec):
    """The ``cv2.aruco.CharucoBoard`` of `spec` (board frame: origin at the top-left corner of
    the board, x along the columns, y along the rows, millimetres)."""
    import cv2

    d, _ = _dictionary(spec.dictionary)
    return cv2.aruco.CharucoBoard(tuple(spec.squares), spec.square_mm, spec.marker_mm, d)


def to_gray8(image: np.ndarray) -> np.ndarray:
    """An 8-bit grey image for the marker detector from a linear float image ``(H, W[, C])``
    (channel mean, scaled linearly to its 99.5th percentile: a gamma would bend the edges
    the corner refinement fits)."""
    g = np.asarray(image, np.float64)
    if g.ndim == 3:
        g = g.mean(axis=-1)
    g = np.where(np.isfinite(g), g, 0.0)
    top = np.percentile(g, 99.5)
    g = np.clip(g / (top if top > 0 else 1.0), 0.0, 1.0)
    return np.round(g * 255).astype(np.uint8)


def detect_board(image: np.ndarray, spec: BoardSpec) -> tuple[np.ndarray, np.ndarray]:
    """ChArUco corners of one image.

    **Arguments:** `image` ``(H, W)`` uint8 or a linear float image (:func:`to_gray8`).

    **Returns:** ``(object_points (N, 3) mm in the board frame, image_points (N, 2) px)``;
    ``N = 0`` when the board is not found.
    """
    import cv2

    g = image if image.dtype == np.uint8 and image.ndim == 2 else to_gray8(image)
    board = charuco_board(spec)
    det = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = det.detectBoard(g)
    if corners is None or ids is None or len(ids) == 0:
        return np.zeros((0, 3)), np.zeros((0, 2))
    obj, img = board.matchImagePoints(corners, ids)
    return np.asarray(obj, np.float64).reshape(-1, 3), np.asarray(img, np.float64).reshape(-1, 2)


@dataclass
class Calibration:
    """Result of :func:`calibrate`: `matrix` ``(3, 3)``, `distortion` ``(5,)``, `image_size`
    ``(W, H)``, `rms_px`, `per_image_rms_px` (name → RMS px of the views used), `rejected`
    (name → reason), `board`; `poses` name → ``(rvec, tvec)`` of the views used."""

    matrix: np.ndarray
    distortion: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    per_image_rms_px: dict
    rejected: dict
    board: BoardSpec
    poses: dict = field(default_factory=dict, repr=False)

    def to_json(self) -> dict:
        return {
            "schema": SCHEMA,
            "image_size": list(self.image_size),
            "camera_matrix": np.asarray(self.matrix).tolist(),
            "distortion": np.asarray(self.distortion).ravel().tolist(),
            "model": "pinhole + Brown-Conrady distortion (OpenCV k1 k2 p1 p2 k3)",
            "rms_px": self.rms_px,
            "per_image_rms_px": self.per_image_rms_px,
            "views": len(self.per_image_rms_px),
            "board": self.board.as_dict(),
            "created_by": "silkjax calibrate-camera",
        }


def calibrate(
    images: list[tuple[str, np.ndarray]],
    spec: BoardSpec,
    *,
    min_views: int = DEFAULT_MIN_VIEWS,
    max_rms: float = DEFAULT_MAX_RMS,
) -> Calibration:
    """Calibrate a camera from ChArUco board images.

    **Arguments:** `images` ``[(name, image)]`` (all the same size; uint8 grey or linear float);
    `spec` the board; `min_views` usable views required (each showing ≥ :data:`MIN_CORNERS`
    corners); `max_rms` the largest acceptable RMS reprojection error in pixels.

    **Returns:** :class:`Calibration`.

    **Raises:** :class:`~silkjax.io.errors.DataError` when images differ in size, too few views
    show the board, or the RMS is above `max_rms` (the message lists the worst views).
    """
    import cv2

    if not images:
        raise DataError(None, "calibrate-camera: no images given")
    size = None
    obj_pts, img_pts, names, rejected = [], [], [], {}
    for name, im in images:
        h, w = im.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise DataError(
                name,
                f"image is {w}x{h}, the first image is {size[0]}x{size[1]}: one camera, one size",
            )
        o, p = detect_board(im, spec)
        if len(o) < MIN_CORNERS:
            rejected[name] = f"{len(o)} board corners found (need {MIN_CORNERS})"
            continue
        obj_pts.append(o.astype(np.float32))
        img_pts.append(p.astype(np.float32))
        names.append(name)
    if len(names) < min_views:
        why = "; ".join(f"{os.path.basename(k)}: {v}" for k, v in list(rejected.items())[:3])
        raise DataError(
            None,
            f"calibrate-camera: {len(names)} of {len(images)} images show the board "
            f"({spec.text()}); need at least {min_views} views"
            + (f" ({why})" if why else "")
            + ": take more views at different tilts, or check --board",
        )
    flags = 0
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        obj_pts, img_pts, size, None, None, flags=flags, criteria=crit
    )
    per, poses = {}, {}
    for n, o, p, rv, tv in zip(names, obj_pts, img_pts, rvecs, tvecs):
        q, _ = cv2.projectPoints(o, rv, tv, K, dist)
        per[n] = float(np.sqrt(np.mean(np.sum((q.reshape(-1, 2) - p) ** 2, axis=1))))
        poses[n] = (np.asarray(rv).ravel(), np.asarray(tv).ravel())
    cal = Calibration(
        matrix=np.asarray(K, np.float64),
        distortion=np.asarray(dist, np.float64).ravel()[:5],
        image_size=size,
        rms_px=float(rms),
        per_image_rms_px=per,
        rejected=rejected,
        board=spec,
        poses=poses,
    )
    if not (math.isfinite(cal.rms_px) and cal.rms_px <= max_rms):
        worst = sorted(per.items(), key=lambda kv: -kv[1])[:3]
        raise DataError(
            None,
            f"calibrate-camera: RMS reprojection error {cal.rms_px:.3f} px is above the limit "
            f"{max_rms:g} px (worst views: "
            + ", ".join(f"{os.path.basename(k)} {v:.2f} px" for k, v in worst)
            + "): drop blurred views or check the board's dimensions",
        )
    return cal


def write_camera(path: str | os.PathLike, cal: Calibration, *, force: bool = False) -> None:
    """Write `cal` as ``camera.json`` (atomically; refuses to replace a file unless `force`)."""
    from silkjax.io.errors import refuse_overwrite

    path = os.fspath(path)
    refuse_overwrite(path, force)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(cal.to_json(), f, indent=1)
    os.replace(tmp, path)


def read_camera(path: str | os.PathLike, *, dtype=None):
    """Read and validate a ``camera.json``.

    **Returns:** :class:`silkjax.rectify.PinholeCamera`.

    **Raises:** :class:`~silkjax.io.errors.DataError` naming the file and field.
    """
    import jax.numpy as jnp

    from silkjax.rectify import PinholeCamera

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(
            path, "camera calibration file not found (make one with silkjax calibrate-camera)"
        )
    from silkjax.io.text import read_text  # UTF-8, a byte-order mark dropped, read errors named

    try:
        doc = json.loads(read_text(path, "camera calibration JSON"))
    except json.JSONDecodeError as e:
        raise DataError(
            path, f"not valid JSON ({e.msg} at line {e.lineno}); expected a {SCHEMA} file"
        ) from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise DataError(path, f"schema = {got!r}: expected {SCHEMA!r} (silkjax calibrate-camera)")
    try:
        size = [float(x) for x in doc["image_size"]]
        if len(size) != 2 or not all(math.isfinite(x) and x == int(x) for x in size):
            raise ValueError
        w, h = (int(x) for x in size)
        K = np.asarray(doc["camera_matrix"], np.float64)
        d = np.asarray(doc["distortion"], np.float64).ravel()
    except KeyError as e:
        raise DataError(path, f"field {e.args[0]!r} missing") from None
    except (TypeError, ValueError):
        raise DataError(
            path, "image_size must be [W, H], camera_matrix 3x3 numbers, distortion numbers"
        ) from None
    if w < 2 or h < 2:
        raise DataError(path, f"image_size = [{w}, {h}]: expected [W, H] in pixels")
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise DataError(path, f"camera_matrix: expected 3x3 finite numbers, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
        raise DataError(
            path, "camera_matrix: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
        )
    cx, cy = K[0, 2], K[1, 2]
    if not (0 <= cx <= w and 0 <= cy <= h):
        # a matrix from another resolution (or with cx, cy swapped): every ray would be wrong
        raise DataError(
            path,
            f"camera_matrix: principal point ({cx:g}, {cy:g}) px lies outside the {w}x{h} "
            "image_size (a calibration of another resolution?)",
        )
    if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
        raise DataError(path, f"distortion: expected 4 or 5 finite coefficients, got {d.size}")
    if d.size > 5 and np.any(d[5:] != 0):
        raise DataError(
            path,
            "distortion: only the k1 k2 p1 p2 k3 model is supported (rational terms are not 0)",
        )
    d = np.concatenate([d, np.zeros(5)])[:5]
    dt = dtype or jnp.float32
    return PinholeCamera(jnp.asarray(K, dt), jnp.asarray(d, dt), w, h)
