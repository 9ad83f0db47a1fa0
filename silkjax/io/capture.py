"""Capture datasets (DESIGN.md §5): a folder with ``capture.toml``, ``frames.csv`` and images.

:func:`read_capture` validates everything that can be checked without reading pixels before
any work starts — schema version, every field of the manifest, every line of ``frames.csv``,
paths staying inside the folder, image headers (size and channels), angle ranges, missing or
duplicate entries, unknown bands, missing chart/white/dark frames — and raises
:class:`~silkjax.io.errors.DataError` naming the file, line and field. Pixels are then read in
row bands (:meth:`Capture.read_rows`), so big captures need not fit in memory.

The format, with a complete example, is documented in ``docs/capture-format.md``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import tomllib
from dataclasses import dataclass, field

import numpy as np

from silkjax.io import rig as _rig
from silkjax.io.errors import DataError
from silkjax.io.images import image_info, read_image, rgb_channels
from silkjax.io.raw import DEMOSAIC, is_raw, raw_info
from silkjax.io.text import read_text

__all__ = [
    "SCHEMA",
    "KINDS",
    "SHOTS",
    "COLUMNS",
    "Frame",
    "Capture",
    "read_capture",
    "write_capture",
]

SCHEMA = "silkjax.capture/1"
KINDS = ("sample", "dark", "white", "ball", "ps", "chart")
SHOTS = ("open", "comb")
COLUMNS = ("file", "kind", "shot", "theta_l", "phi_l", "theta_v", "phi_v", "exposure_s")
OPTIONAL_COLUMNS = ("iso",)
"""Columns frames.csv may have besides :data:`COLUMNS`."""
CHANNELS = ("R", "G", "B")
EXPOSURE_RANGE = (1e-7, 1e5)
"""Plausible exposure times in seconds (outside them a value is a typo and float32 arithmetic
on it overflows or underflows)."""
KEYS = {
    "sample": ("name", "description"),
    "camera": ("bands", "saturation", "model"),
    "illuminant": ("name", "spectrum"),
    "white": ("reflectance",),
    "chart": ("reference", "responses", "calibration", "rows", "cols", "corners", "patches"),
    "ball": ("mask",),
    "geometry": ("refractive_index", "fit_refractive_index", "normals"),
    "raw": ("demosaic",),
}
# the perspective-rig keys (silkjax.io.rig): [camera] calibration, [geometry] projection, grid,
# mm_per_px, camera and lamp distances, and the [markers] table
KEYS["camera"] += _rig.CAMERA_KEYS
KEYS["geometry"] += _rig.GEOMETRY_KEYS
KEYS["markers"] = _rig.MARKER_KEYS
"""The tables of ``capture.toml`` and their keys (anything else is reported as a likely typo)."""


@dataclass(frozen=True)
class Frame:
    """One line of ``frames.csv``. Angles in degrees (NaN where not given, e.g. darks)."""

    line: int
    file: str
    path: str
    kind: str
    shot: str
    theta_l: float
    phi_l: float
    theta_v: float
    phi_v: float
    exposure_s: float
    iso: float | None = None
    """The ISO speed (frames.csv's optional ``iso`` column, else a RAW file's metadata; None
    when neither gives it)."""

    @property
    def light_angles(self) -> tuple[float, float]:
        return (self.theta_l, self.phi_l)

    @property
    def geometry_key(self) -> tuple[float, float, float, float]:
        return (self.theta_l, self.phi_l, self.theta_v, self.phi_v)


@dataclass(frozen=True)
class ChartSpec:
    """How the spectral calibration is obtained: ``source`` is ``"frames"`` (chart images,
    `reference` spectra, `rows`×`cols` patches inside `corners`), ``"responses"`` (a responses
    CSV and `reference`), or ``"calibration"`` (an existing calibration JSON)."""

    source: str
    reference: str | None = None
    responses: str | None = None
    calibration: str | None = None
    rows: int = 0
    cols: int = 0
    corners: np.ndarray | None = None
    patches: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Capture:
    """A validated capture dataset (see :func:`read_capture`)."""

    root: str
    name: str
    bands: tuple[str, ...]
    shots: tuple[str, ...]
    saturation: float
    illuminant: str
    illuminant_spectrum: np.ndarray
    chart: ChartSpec
    white_reflectance: float
    ball_mask: str | None
    refractive_index: float
    fit_refractive_index: bool
    normals: str
    width: int
    height: int
    frames: tuple[Frame, ...]
    fingerprint: str
    """Names, sizes and modification times of the manifest, frames.csv and the frames (a cheap
    identity; :func:`silkjax.pipeline.fit_capture` resumes on content hashes instead)."""
    manifest: dict = field(repr=False, default_factory=dict)
    channels: dict = field(repr=False, default_factory=dict)
    """Per image path, the channels to read in R, G, B order (from the headers)."""
    rig: _rig.RigSpec | None = field(repr=False, default=None)
    """Perspective captures (``[geometry] projection = "perspective"``): the camera, grid,
    distances and markers (:class:`silkjax.io.rig.RigSpec`); None for rectified frames."""
    formats: dict = field(repr=False, default_factory=dict)
    """Per frame path, the pixel format of its header (``"uint16"``, ``"uint8"``, ``"half"`` …)."""
    demosaic: str = "linear"
    """How RAW frames are demosaiced (``[raw] demosaic``, :data:`silkjax.io.raw.DEMOSAIC`):
    ``"linear"`` (bilinear, full size, the default) or ``"half"`` (each 2×2 Bayer cell one
    pixel). Every reader of the capture's frames passes it on."""
    inputs: tuple[str, ...] = ()
    """Every input file that is not a frame: capture.toml, frames.csv and the files the manifest
    names (illuminant spectrum, chart reference/responses/calibration, ball mask, normal map,
    the perspective rig's ``[camera] calibration``): their content hashes key a resumed fit."""

    def of(self, kind: str, shot: str | None = None) -> list[Frame]:
        """Frames of one kind (and shot), in ``frames.csv`` order."""
        return [f for f in self.frames if f.kind == kind and (shot is None or f.shot == shot)]

    def sample_geometries(self) -> list[dict[str, Frame]]:
        """The goniometric sample views: one ``{shot: frame}`` per light/view configuration, in
        the order of their first line."""
        groups: dict[tuple, dict[str, Frame]] = {}
        for f in self.of("sample"):
            groups.setdefault(f.geometry_key, {})[f.shot] = f
        return list(groups.values())

    def sample_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit light and view directions ``(J, 3)`` of :meth:`sample_geometries` (sample frame,
        pointing away from the surface), float32."""
        return directions(self.sample_geometries())

    def dark_for(self, frame: Frame) -> list[Frame]:
        """The dark frames matching `frame`'s shot and exposure."""
        return [
            d
            for d in self.of("dark", frame.shot)
            if math.isclose(d.exposure_s, frame.exposure_s, rel_tol=1e-6)
        ]

    def read_rows(self, frame: Frame, y0: int, y1: int) -> np.ndarray:
        """Rows ``y0:y1`` of a frame as linear float32 ``(y1 − y0, W, 3)``, channels R, G, B."""
        return read_image(
            frame.path, rows=(y0, y1), channels=self.channels[frame.path], demosaic=self.demosaic
        )


def directions(geometries: list[dict[str, Frame]]) -> tuple[np.ndarray, np.ndarray]:
    """Light and view unit vectors ``(J, 3)`` of views given as ``{shot: frame}`` (degrees in
    the files, :func:`silkjax.geometry.direction` for the vectors)."""
    from silkjax.geometry import direction

    f = [next(iter(g.values())) for g in geometries]
    ang = np.radians([[x.theta_l, x.phi_l, x.theta_v, x.phi_v] for x in f])
    L = np.asarray(direction(ang[:, 0], ang[:, 1]), np.float32)
    V = np.asarray(direction(ang[:, 2], ang[:, 3]), np.float32)
    return L, V


# ---------------------------------------------------------------------------------------------


def _inside(root: str, rel: str, where: str, line: int | None, src: str) -> str:
    """Resolve a manifest path; it must stay inside the dataset folder."""
    if not isinstance(rel, str) or not rel.strip():
        raise DataError(src, f"{where}: expected a file path relative to the dataset", line=line)
    if "\0" in rel:  # os.path would raise a bare "embedded null byte"
        raise DataError(src, f"{where}: {rel!r} holds a NUL character", line=line)
    if os.path.isabs(rel):
        raise DataError(
            src, f"{where}: '{rel}' is absolute; paths must be relative to the dataset", line=line
        )
    full = os.path.realpath(os.path.join(root, rel))
    if os.path.commonpath([full, os.path.realpath(root)]) != os.path.realpath(root):
        raise DataError(src, f"{where}: '{rel}' leads outside the dataset folder {root}", line=line)
    if not os.path.isfile(full):
        slash = "\\" in rel and os.path.isfile(os.path.join(root, *rel.split("\\")))
        hint = "; write paths with '/' (a Windows '\\' is part of a name here)" if slash else ""
        raise DataError(src, f"{where}: file '{rel}' not found in {root}{hint}", line=line)
    return full


def _get(doc: dict, table: str, key: str, src: str, typ, default=None, required=False):
    t = doc.get(table, {})
    if not isinstance(t, dict):
        raise DataError(src, f"[{table}] must be a table")
    if key not in t:
        if required:
            raise DataError(src, f"[{table}] {key}: missing (required)")
        return default
    v = t[key]
    if typ is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, typ) or (typ is not bool and isinstance(v, bool)):
        names = typ.__name__ if isinstance(typ, type) else "/".join(x.__name__ for x in typ)
        raise DataError(src, f"[{table}] {key} = {v!r}: expected {names}")
    return v


def _angle(text: str, col: str, lo: float, hi: float, src: str, line: int, optional: bool):
    t = text.strip()
    if not t:
        if optional:
            return math.nan
        raise DataError(src, f"column '{col}' is empty (degrees required)", line=line)
    try:
        v = float(t)
    except ValueError:
        raise DataError(src, f"column '{col}' = {t!r}: not a number", line=line) from None
    if not math.isfinite(v) or not lo <= v <= hi:
        raise DataError(
            src, f"column '{col}' = {v:g}, must be within [{lo:g}, {hi:g}] degrees", line=line
        )
    return v


def _positive(value, col: str, what: str, src: str, line: int) -> float:
    """A positive finite number from column `col`'s text (or a value read elsewhere, e.g. a RAW
    file's metadata); `what` names the quantity in the error."""
    try:
        v = float(value)
    except ValueError:
        raise DataError(src, f"column '{col}' = {value!r}: not a number", line=line) from None
    if not (math.isfinite(v) and v > 0):
        raise DataError(src, f"column '{col}' = {v:g}: must be a positive {what}", line=line)
    return v


def _fingerprint(paths: list[str]) -> str:
    h = hashlib.sha256()
    for p in paths:
        st = os.stat(p)
        h.update(f"{os.path.basename(p)}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:32]


def read_capture(folder: str | os.PathLike) -> Capture:
    """Read and validate a capture dataset folder (see the module docstring).

    Every check that needs only the manifest, ``frames.csv`` and the image headers runs here;
    pixel checks (non-finite values, all-saturated frames) run when the frames are read.

    **Raises:** :class:`~silkjax.io.errors.DataError` naming the file, line and field.
    """
    from silkjax import datasets
    from silkjax.io.spectra import _csv_rows, read_spectra

    root = os.path.abspath(os.fspath(folder))
    if not os.path.isdir(root):
        raise DataError(root, "not a folder (expected a capture dataset with capture.toml)")
    mpath = os.path.join(root, "capture.toml")
    if not os.path.isfile(mpath):
        raise DataError(root, "no capture.toml: not a capture dataset (see docs/capture-format.md)")
    try:
        doc = tomllib.loads(read_text(mpath, "capture manifest"))
    except tomllib.TOMLDecodeError as e:
        raise DataError(mpath, f"not valid TOML: {e}") from None
    schema = doc.get("schema")
    if schema != SCHEMA:
        raise DataError(
            mpath, f"schema = {schema!r}: this silkjax reads {SCHEMA!r} (set schema at the top)"
        )
    for table, value in doc.items():
        if table == "schema":
            continue
        if table not in KEYS:
            raise DataError(
                mpath, f"unknown table or key {table!r}; the tables are {', '.join(KEYS)}"
            )
        if not isinstance(value, dict):
            raise DataError(mpath, f"[{table}] must be a table")
        for key in value:
            if key not in KEYS[table]:
                raise DataError(
                    mpath, f"[{table}] {key}: unknown key; [{table}] takes {', '.join(KEYS[table])}"
                )
    name = _get(doc, "sample", "name", mpath, str, default=os.path.basename(root))

    # camera
    bands = _get(doc, "camera", "bands", mpath, list, required=True)
    known = [f"{s}.{c}" for s in SHOTS for c in CHANNELS]
    for b in bands:
        if b not in known:
            raise DataError(
                mpath, f"[camera] bands: unknown band {b!r}; bands are {', '.join(known)}"
            )
    shots = tuple(s for s in SHOTS if any(b.startswith(s + ".") for b in bands))
    expect = tuple(f"{s}.{c}" for s in shots for c in CHANNELS)
    if tuple(bands) != expect:
        raise DataError(
            mpath,
            f"[camera] bands = {bands}: give all three channels of each shot in the order "
            f"{list(expect)}",
        )
    if "open" not in shots:
        raise DataError(mpath, "[camera] bands: the open shot (open.R, open.G, open.B) is required")
    saturation = _get(doc, "camera", "saturation", mpath, float, default=0.98)
    if not 0 < saturation <= 1:
        raise DataError(
            mpath, f"[camera] saturation = {saturation}: must be in (0, 1] of full scale"
        )

    # RAW frames: the demosaic (frames.csv and the headers below are read with it)
    demosaic = _get(doc, "raw", "demosaic", mpath, str, default="linear")
    if demosaic not in DEMOSAIC:
        raise DataError(
            mpath,
            f"[raw] demosaic = {demosaic!r}: expected one of {', '.join(map(repr, DEMOSAIC))} "
            "(bilinear full size, or one pixel per 2x2 Bayer cell)",
        )

    # illuminant
    ill_name = _get(doc, "illuminant", "name", mpath, str)
    ill_file = _get(doc, "illuminant", "spectrum", mpath, str)
    if ill_file is not None:
        p = _inside(root, ill_file, "[illuminant] spectrum", None, mpath)
        table = read_spectra(p)
        if table.values.shape[0] != 1:
            raise DataError(p, f"expected one spectrum column, got {table.values.shape[0]}")
        spd = np.asarray(table.values[0], np.float64)
        if not np.all(np.isfinite(spd)) or np.any(spd < 0) or spd.max() <= 0:
            raise DataError(p, "illuminant spectrum must be finite, non-negative and not all 0")
        ill_name = ill_name or os.path.splitext(os.path.basename(p))[0]
    else:
        ill_name = ill_name or "D65"
        try:
            spd = datasets.illuminant(ill_name)
        except ValueError:
            raise DataError(
                mpath,
                f"[illuminant] name = {ill_name!r}: unknown; use one of "
                f"{', '.join(datasets.illuminant_names())} or spectrum = 'file.csv'",
            ) from None

    # white, geometry
    white_r = _get(doc, "white", "reflectance", mpath, float, default=0.99)
    if not 0 < white_r <= 1.05:
        raise DataError(
            mpath, f"[white] reflectance = {white_r}: expected a reflectance factor in (0, 1]"
        )
    n_idx = _get(doc, "geometry", "refractive_index", mpath, float, default=1.55)
    if not 1.0 < n_idx < 4.0:
        raise DataError(mpath, f"[geometry] refractive_index = {n_idx}: must be in (1, 4)")
    fit_n = _get(doc, "geometry", "fit_refractive_index", mpath, bool, default=False)
    normals = _get(doc, "geometry", "normals", mpath, str, default="photometric")
    if normals not in ("photometric", "flat"):
        normals = _inside(root, normals, "[geometry] normals", None, mpath)

    # frames.csv
    fpath = os.path.join(root, "frames.csv")
    if not os.path.isfile(fpath):
        raise DataError(root, "no frames.csv (the list of images) in the dataset")
    frames: list[Frame] = []
    seen_files: dict[str, int] = {}
    # csv's own errors (a field over its size limit …) as a DataError naming the line
    rows = _csv_rows(fpath, read_text(fpath, "frames list"))
    if not rows:
        raise DataError(fpath, "empty file: expected a header line", line=1)
    hline, header = rows[0][0], [h.strip() for h in rows[0][1]]
    twice = sorted({c for c in header if header.count(c) > 1})
    if twice:
        # csv would read the first and ignore the other: which one the user meant is unknown
        raise DataError(fpath, f"column(s) {twice} appear twice in the header", line=hline)
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise DataError(
            fpath, f"header lacks column(s) {missing}; expected {list(COLUMNS)}", line=hline
        )
    unknown = [c for c in header if c not in COLUMNS + OPTIONAL_COLUMNS]
    if unknown:
        raise DataError(
            fpath,
            f"unknown column(s) {unknown}; expected {list(COLUMNS)} (optional: "
            f"{', '.join(OPTIONAL_COLUMNS)})",
            line=hline,
        )
    col = {c: header.index(c) for c in COLUMNS + OPTIONAL_COLUMNS if c in header}
    for line, row in rows[1:]:
        if len(row) != len(header):
            raise DataError(fpath, f"{len(row)} fields, the header has {len(header)}", line=line)
        get = lambda c, row=row: row[col[c]].strip() if c in col else ""
        kind = get("kind")
        if kind not in KINDS:
            raise DataError(
                fpath,
                f"column 'kind' = {kind!r}: expected one of {', '.join(KINDS)}",
                line=line,
            )
        shot = get("shot")
        if shot not in SHOTS:
            raise DataError(
                fpath,
                f"column 'shot' = {shot!r}: expected one of {', '.join(SHOTS)}",
                line=line,
            )
        if shot not in shots:
            raise DataError(
                fpath,
                f"column 'shot' = {shot!r}, but [camera] bands has no {shot}.* bands",
                line=line,
            )
        rel = get("file")
        full = _inside(root, rel, "column 'file'", line, fpath)
        if full in seen_files:
            raise DataError(
                fpath,
                f"file '{rel}' is listed twice (also on line {seen_files[full]})",
                line=line,
            )
        seen_files[full] = line
        opt_l = kind == "dark"
        opt_v = kind == "dark"
        tl = _angle(get("theta_l"), "theta_l", 0, 90, fpath, line, opt_l)
        pl = _angle(get("phi_l"), "phi_l", -360, 360, fpath, line, opt_l)
        tv = _angle(get("theta_v"), "theta_v", 0, 90, fpath, line, opt_v)
        pv = _angle(get("phi_v"), "phi_v", -360, 360, fpath, line, opt_v)
        meta = (
            raw_info(full, demosaic=demosaic)
            if is_raw(full) and not (get("exposure_s") and get("iso"))
            else None
        )
        if not get("exposure_s"):
            # a RAW file carries its exposure time; other images need the column
            if meta is None:
                raise DataError(
                    fpath,
                    f"column 'exposure_s' is empty and '{rel}' is not a RAW file (whose "
                    "metadata would give it): give the exposure time in seconds",
                    line=line,
                )
            if meta.exposure_s is None:
                raise DataError(
                    fpath,
                    f"column 'exposure_s' is empty and the RAW file '{rel}' has no exposure "
                    "time in its metadata: give it in seconds",
                    line=line,
                )
        iso = None
        if get("iso"):
            iso = _positive(get("iso"), "iso", "ISO speed", fpath, line)
        elif meta is not None:
            iso = meta.iso
        t = _positive(
            get("exposure_s") or meta.exposure_s,
            "exposure_s",
            "time in seconds",
            fpath,
            line,
        )
        if not EXPOSURE_RANGE[0] <= t <= EXPOSURE_RANGE[1]:
            raise DataError(
                fpath,
                f"column 'exposure_s' = {t:g} s is not a plausible exposure (expected "
                f"{EXPOSURE_RANGE[0]:g} to {EXPOSURE_RANGE[1]:g} s)",
                line=line,
            )
        frames.append(Frame(line, rel, full, kind, shot, tl, pl, tv, pv, t, iso))
    if not frames:
        raise DataError(fpath, "lists no frames")
    # silkjax scales the frames by exposure time only: a gain that differs between them would
    # bias every level silently
    with_iso = [f for f in frames if f.iso is not None]
    for fr in with_iso[1:]:
        if not math.isclose(fr.iso, with_iso[0].iso, rel_tol=1e-6):
            f0 = with_iso[0]
            raise DataError(
                fpath,
                f"'{fr.file}' is at ISO {fr.iso:g}, but '{f0.file}' (line {f0.line}) at ISO "
                f"{f0.iso:g}: all frames must share one ISO (levels are scaled by exposure_s "
                "only)",
                line=fr.line,
            )

    # images: one size, RGB
    W = H = None
    first = None
    channels = {}
    formats = {}
    for fr in frames:
        info = image_info(fr.path, demosaic=demosaic)
        formats[fr.path] = info.format
        try:
            channels[fr.path] = rgb_channels(fr.file, info.channels)
        except DataError as e:
            raise DataError(fpath, f"'{fr.file}': {e.detail}", line=fr.line) from None
        if W is None:
            W, H, first = info.width, info.height, fr
        elif (info.width, info.height) != (W, H):
            raise DataError(
                fpath,
                f"'{fr.file}' is {info.width}x{info.height}, but '{first.file}' (line "
                f"{first.line}) is {W}x{H}: all images must be the same size",
                line=fr.line,
            )

    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise DataError(fpath, msg)

    if "raw" in doc and not any(is_raw(f.path) for f in frames):
        raise DataError(
            mpath, "[raw] demosaic is given, but no frame in frames.csv is a camera RAW file"
        )

    cap_frames = tuple(frames)
    by = lambda k, s=None: [f for f in cap_frames if f.kind == k and (s is None or f.shot == s)]

    # sample views: one frame per shot per geometry, no duplicates
    need(by("sample"), "no 'sample' frames: nothing to fit")
    lit = [f for f in cap_frames if f.kind != "dark"]
    thetas = [a for f in lit for a in (f.theta_l, f.theta_v) if not math.isnan(a)]
    if thetas and 0 < max(thetas) <= math.pi / 2 + 1e-6:
        # every light and view within 1.6 degrees of the normal: no goniometric capture is
        # shot so; these are radians (pi/2 = 1.571), which would be read as near-normal views
        top = max(lit, key=lambda f: max(f.theta_l, f.theta_v))
        raise DataError(
            fpath,
            f"every theta_l and theta_v is at most {max(thetas):g} (the largest on this line): "
            "these look like radians; frames.csv angles are in degrees (e.g. 30, not 0.5236)",
            line=top.line,
        )
    groups: dict[tuple, dict[str, Frame]] = {}
    for fr in by("sample"):
        g = groups.setdefault(fr.geometry_key, {})
        if fr.shot in g:
            raise DataError(
                fpath,
                f"duplicate sample frame: {fr.shot} shot at theta_l={fr.theta_l:g}, "
                f"phi_l={fr.phi_l:g}, theta_v={fr.theta_v:g}, phi_v={fr.phi_v:g} is also on "
                f"line {g[fr.shot].line}",
                line=fr.line,
            )
        g[fr.shot] = fr
    for g in groups.values():
        for s in shots:
            if s not in g:
                other = next(iter(g.values()))
                raise DataError(
                    fpath,
                    f"sample view at theta_l={other.theta_l:g}, phi_l={other.phi_l:g}, "
                    f"theta_v={other.theta_v:g}, phi_v={other.phi_v:g} has no {s} shot",
                    line=other.line,
                )
    need(
        len(groups) >= 4,
        f"{len(groups)} sample views; the fit needs at least 4 (30 or more is typical)",
    )

    # white and dark
    for s in shots:
        need(by("white", s), f"no 'white' frame for the {s} shot: the white reference is required")
    for fr in cap_frames:
        if fr.kind == "dark":
            continue
        if not any(
            math.isclose(d.exposure_s, fr.exposure_s, rel_tol=1e-6) for d in by("dark", fr.shot)
        ):
            raise DataError(
                fpath,
                f"no 'dark' frame for the {fr.shot} shot at exposure {fr.exposure_s:g} s "
                f"(needed by '{fr.file}')",
                line=fr.line,
            )

    # perspective rig: chart corners and ball mask then refer to the rectified grid
    rig = _rig.read_rig(doc, root, mpath, (W, H))
    FW, FH = (W, H) if rig is None else rig.grid

    # chart
    chart = _chart_spec(doc, root, mpath, fpath, by, shots)
    if chart.corners is not None:
        c = chart.corners
        out = (c[:, 0] < -0.5) | (c[:, 0] > FW - 0.5) | (c[:, 1] < -0.5) | (c[:, 1] > FH - 0.5)
        if out.any():
            raise DataError(
                mpath, f"[chart] corners {c[out].tolist()} lie outside the {FW}x{FH} frames"
            )

    # photometric stereo and ball
    ps = by("ps")
    if normals == "photometric":
        ps_open = by("ps", "open")
        need(
            len(ps_open) >= 3,
            f"[geometry] normals = 'photometric' needs at least 3 'ps' frames (open shot), "
            f"found {len(ps_open)}",
        )
    for fr in ps:
        if fr.theta_v > 1.0:
            raise DataError(
                fpath,
                f"'ps' frame with theta_v = {fr.theta_v:g}: photometric-stereo frames are shot "
                "with the camera on the sample's normal (theta_v = 0)",
                line=fr.line,
            )
    ball = by("ball", "open")
    ball_mask = None
    if ball:
        mrel = _get(doc, "ball", "mask", mpath, str)
        if mrel is None:
            raise DataError(
                mpath, "[ball] mask: missing; 'ball' frames need a mask image marking the ball"
            )
        ball_mask = _inside(root, mrel, "[ball] mask", None, mpath)
        info = image_info(ball_mask)
        if (info.width, info.height) != (FW, FH):
            raise DataError(
                ball_mask, f"mask is {info.width}x{info.height}, the frames are {FW}x{FH}"
            )
        ps_keys = {f.light_angles for f in by("ps", "open")}
        for fr in ball:
            if fr.light_angles not in ps_keys:
                raise DataError(
                    fpath,
                    f"'ball' frame at theta_l={fr.theta_l:g}, phi_l={fr.phi_l:g} has no 'ps' frame "
                    "under the same light",
                    line=fr.line,
                )
        bkeys = [f.light_angles for f in ball]
        for fr in by("ps", "open"):
            if fr.light_angles not in bkeys:
                raise DataError(
                    fpath,
                    f"'ps' frame at theta_l={fr.theta_l:g}, phi_l={fr.phi_l:g} has no 'ball' frame "
                    "under the same light (give one per light, or none to use the nominal angles)",
                    line=fr.line,
                )
        if len(set(bkeys)) != len(bkeys):
            raise DataError(fpath, "two 'ball' frames under the same light")

    paths = [mpath, fpath] + [f.path for f in cap_frames]
    inputs = [mpath, fpath]
    if ill_file is not None:
        inputs.append(os.path.join(root, ill_file))
    for p in (chart.reference, chart.responses, chart.calibration, ball_mask):
        if p is not None:
            inputs.append(p)
    if normals not in ("photometric", "flat"):
        inputs.append(normals)
    if rig is not None:  # the perspective rig's camera.json ([camera] calibration)
        inputs.append(rig.calibration)
    return Capture(
        root=root,
        name=name,
        bands=tuple(bands),
        shots=shots,
        saturation=float(saturation),
        illuminant=ill_name,
        illuminant_spectrum=np.asarray(spd, np.float64),
        chart=chart,
        white_reflectance=float(white_r),
        ball_mask=ball_mask,
        refractive_index=float(n_idx),
        fit_refractive_index=bool(fit_n),
        normals=normals,
        width=int(W),
        height=int(H),
        frames=cap_frames,
        fingerprint=_fingerprint(paths),
        manifest=doc,
        channels=channels,
        rig=rig,
        formats=formats,
        demosaic=demosaic,
        inputs=tuple(dict.fromkeys(os.path.realpath(p) for p in inputs)),
    )


def _chart_spec(doc, root, mpath, fpath, by, shots) -> ChartSpec:
    t = doc.get("chart")
    if t is None:
        raise DataError(
            mpath,
            "no [chart] table: the spectral calibration needs a colour chart (chart frames with "
            "reference spectra, a responses CSV, or a calibration JSON)",
        )
    if "calibration" in t:
        p = _inside(
            root, _get(doc, "chart", "calibration", mpath, str), "[chart] calibration", None, mpath
        )
        return ChartSpec("calibration", calibration=p)
    ref = _get(doc, "chart", "reference", mpath, str, required=True)
    ref = _inside(root, ref, "[chart] reference", None, mpath)
    if "responses" in t:
        p = _inside(
            root, _get(doc, "chart", "responses", mpath, str), "[chart] responses", None, mpath
        )
        return ChartSpec("responses", reference=ref, responses=p)
    for s in shots:
        if not by("chart", s):
            raise DataError(
                fpath,
                f"no 'chart' frame for the {s} shot: [chart] without responses or calibration "
                "calibrates on chart frames",
            )
        if len(by("chart", s)) > 1:
            raise DataError(
                fpath, f"{len(by('chart', s))} 'chart' frames for the {s} shot; give one"
            )
    rows = _get(doc, "chart", "rows", mpath, int, required=True)
    cols = _get(doc, "chart", "cols", mpath, int, required=True)
    if rows < 1 or cols < 1 or rows * cols < 8:
        raise DataError(mpath, f"[chart] rows x cols = {rows}x{cols}: need at least 8 patches")
    corners = _get(doc, "chart", "corners", mpath, list, required=True)
    try:
        c = np.asarray(corners, float)
    except (TypeError, ValueError):
        c = np.zeros(0)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        raise DataError(
            mpath,
            "[chart] corners: expected four [x, y] pixel positions (top-left, top-right, "
            "bottom-right, bottom-left of the patch grid)",
        )
    patches = _get(doc, "chart", "patches", mpath, list)
    if patches is not None:
        if len(patches) != rows * cols or not all(isinstance(p, str) for p in patches):
            raise DataError(
                mpath,
                f"[chart] patches: expected {rows * cols} names (row-major), got {len(patches)}",
            )
        twice = sorted({p for p in patches if patches.count(p) > 1})
        if twice or not all(p.strip() for p in patches):
            # two chart patches paired with one reference spectrum (a typo for another name)
            raise DataError(
                mpath,
                f"[chart] patches: {twice} named twice"
                if twice
                else "[chart] patches: an empty name",
            )
        patches = tuple(patches)
    return ChartSpec("frames", reference=ref, rows=rows, cols=cols, corners=c, patches=patches)


# ---------------------------------------------------------------------------------------------


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float | np.floating | np.integer):
        return repr(float(v)) if isinstance(v, float | np.floating) else str(int(v))
    if isinstance(v, str):
        # a TOML basic string: JSON's escapes are TOML's (\n, \t, \", \\, \uXXXX); DEL, which
        # JSON leaves as is, must be escaped too (a plan's multi-line description made the
        # capture's manifest unreadable)
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def write_capture(
    folder: str | os.PathLike, manifest: dict, frames: list[dict], *, comment: str = ""
) -> None:
    """Write ``capture.toml`` (``schema`` first, then one table per key of `manifest`) and
    ``frames.csv`` (`frames`: dicts with the :data:`COLUMNS`) into an existing `folder`. Refuses
    to replace existing files."""
    folder = os.fspath(folder)
    mpath, fpath = os.path.join(folder, "capture.toml"), os.path.join(folder, "frames.csv")
    for p in (mpath, fpath):
        if os.path.exists(p):
            raise FileExistsError(f"{p}: exists; a capture is never overwritten")
    lines = [f"# {x}" for x in comment.splitlines()] + [f"schema = {_toml(SCHEMA)}", ""]
    for table, kv in manifest.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml(v)}" for k, v in kv.items()]
        lines.append("")
    with open(mpath, "w", encoding="utf-8") as f:  # read_capture reads UTF-8, whatever the locale
        f.write("\n".join(lines))
    fmt = lambda v: (
        ""
        if isinstance(v, float) and math.isnan(v)
        else (f"{v:.6g}" if isinstance(v, float) else str(v))
    )
    with open(fpath, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for fr in frames:
            w.writerow([fmt(fr.get(c, math.nan)) for c in COLUMNS])
