"""The rectify stage of a perspective capture: camera frames to reflectance factors on the
sample grid, with per-pixel light and view directions.

Runs after the scan and before anything is fitted (:func:`silkjax.pipeline.fit_capture`):

1. **register**: every sample, photometric-stereo and chart frame's camera pose from the marker
   frame (:func:`silkjax.io.registration.register_frame`), checked against its arm angles. A
   frame whose markers cannot be found or whose pose disagrees stops the run naming the frame
   (a :class:`~silkjax.io.errors.DataError`), before any frame is rectified.
2. **lamp profile**: measured from the white frames
   (:func:`silkjax.io.rectify_capture.measure_lamp_profile`) where they allow it, else the
   stated ``cos^m``.
3. **rectify**: every frame resampled onto the grid (:class:`silkjax.io.rectify_capture.Rectifier`:
   flat field in camera coordinates, area resampling, coverage, per-pixel irradiance ``P(ψ)/r²``
   divided out), its light and view directions ``(H, W, 3)`` per grid pixel. Each rectified
   frame is kept in ``out/.partial/rectified/`` (a resumed run reads them back).

The fit then reads the rectified frames through :class:`RectifiedReader` on the grid-sized
capture :attr:`Rectification.cap`, and :func:`tile_directions` gives each tile its ``(P, J, 3)``
directions. ``FitSettings(distant=True)`` keeps the registration and resampling but gives one
light and view direction per frame and no irradiance correction (the orthographic /
distant-light approximation of rigs that approximate it).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, field

import numpy as np

from silkjax.pipeline import state as _state

RECTIFIED = "rectified"
"""Folder in ``out/.partial`` holding the rectified frames of a run."""
REPORT_FRAMES = 3
"""Frames whose marker detections and rectified images the report shows."""


@dataclass
class Rectification:
    """What the rectify stage produced.

    **Fields:** `cap` the capture on the rectified grid (``width``/``height`` the grid's; the
    frames as in the dataset), `reader` its :class:`RectifiedReader`, `frames` per registered
    frame a dict (file, kind, shot, pose source, markers, reprojection median/max px, distance
    from the arm pose, θi and θr spread in degrees, coverage), `profile` the lamp profile
    (:meth:`silkjax.io.rectify_capture.LampProfile.as_dict`), `distant` the setting,
    `detections` ``{file: {id: corners (4, 2)}}`` and `thumbnails` ``{file: grey (h, w)}`` of
    the camera frames the report shows (with `thumb_scale` camera px per thumbnail px).
    """

    cap: object
    reader: RectifiedReader
    frames: list[dict]
    profile: dict
    distant: bool
    detections: dict = field(default_factory=dict)
    thumbnails: dict = field(default_factory=dict)
    thumb_scale: float = 1.0
    seconds: dict = field(default_factory=dict)

    def summary(self) -> dict:
        rep = [f["reprojection_median_px"] for f in self.frames if f["reprojection_median_px"]]
        return {
            "distant": self.distant,
            "lamp_profile": self.profile,
            "frames_registered": len(self.frames),
            "reprojection_median_px": float(np.median(rep)) if rep else None,
            "reprojection_max_px": max(
                (f["reprojection_max_px"] for f in self.frames if f["reprojection_max_px"]),
                default=None,
            ),
            "theta_i_spread_deg_max": max(
                (f["theta_i_spread_deg"] for f in self.frames), default=0
            ),
            "theta_r_spread_deg_max": max(
                (f["theta_r_spread_deg"] for f in self.frames), default=0
            ),
            "seconds": self.seconds,
            "ps_lights": "per pixel",
        }


class RectifiedReader:
    """The :class:`silkjax.pipeline.frames.FrameReader` interface over rectified frames: rows of
    reflectance factors on the grid (white level 1: the rectification divided it out).

    A chart frame's values get the nominal cosine ``cos θl`` instead of each pixel's own
    (:func:`silkjax.pipeline.calibrate.calibrate_chart` divides by the nominal one)."""

    def __init__(self, views: dict, frames: dict, width: int):
        self.views, self._frames, self.width = views, frames, width

    def _view(self, frame):
        try:
            return self.views[frame.path]
        except KeyError:
            raise KeyError(f"{frame.file}: not rectified (a {frame.kind} frame)") from None

    def raw(self, frame, y0: int, y1: int) -> np.ndarray:
        return self.corrected(frame, y0, y1, None)[0]

    def white_level(self, shot: str, y0: int, y1: int) -> np.ndarray:
        return np.ones((y1 - y0, self.width, 3), np.float32)

    def corrected(self, frame, y0: int, y1: int, level) -> tuple[np.ndarray, np.ndarray]:
        v = self._view(frame)
        rho = np.asarray(v["rho"][y0:y1], np.float32)
        ok = np.asarray(v["usable"][y0:y1], bool)
        if frame.kind == "chart":
            cos = np.clip(np.asarray(v["light"][y0:y1, :, 2]), 1e-3, None)
            rho = rho * np.float32(math.cos(math.radians(frame.theta_l))) / cos[..., None]
        return rho, np.repeat(ok[..., None], 3, axis=-1)

    def close(self) -> None:
        return None


def _fit_frames(cap) -> list:
    """The frames the fit reads: sample views (both shots), photometric stereo, chart."""
    return [f for f in cap.frames if f.kind in ("sample", "ps", "chart")]


def _spread(a: np.ndarray, usable: np.ndarray) -> float:
    """Range (degrees) of the angle from the normal of unit vectors ``(H, W, 3)`` over the
    usable pixels."""
    if not usable.any():
        return 0.0
    th = np.degrees(np.arccos(np.clip(a[..., 2][usable], -1.0, 1.0)))
    return float(th.max() - th.min())


def _thumb(img: np.ndarray, size: int = 240) -> tuple[np.ndarray, float]:
    g = np.asarray(img, np.float32).mean(axis=-1)
    k = max(1, int(math.ceil(max(g.shape) / size)))
    h, w = (g.shape[0] // k) * k, (g.shape[1] // k) * k
    return g[:h, :w].reshape(h // k, k, w // k, k).mean(axis=(1, 3)), float(k)


def rectify_stage(cap, out: str, settings, bars, *, echo, checkpoint) -> Rectification:
    """Register, measure the lamp profile and rectify every frame the fit reads (see the module
    docstring). `bars` a :class:`silkjax.pipeline.progress.StageProgress`.

    **Raises:** :class:`~silkjax.io.errors.DataError` naming the first frame whose markers are
    missing or whose pose disagrees with its arm angles (nothing is rectified then)."""
    import time

    from silkjax.io.rectify_capture import Rectifier, measure_lamp_profile
    from silkjax.io.registration import detect_markers

    distant = bool(getattr(settings, "distant", False))
    folder = os.path.join(out, _state.PARTIAL, RECTIFIED)
    os.makedirs(folder, exist_ok=True)
    meta_path = os.path.join(folder, "frames.json")
    frames = _fit_frames(cap)
    names = {f.path: f"{i:05d}.npz" for i, f in enumerate(frames)}
    cached = None
    views: dict = {}
    if os.path.isfile(meta_path) and all(
        os.path.isfile(os.path.join(folder, n)) for n in names.values()
    ):
        # camera.json is among the capture's hashed inputs (Capture.inputs): a changed
        # calibration has already stopped the resume in prepare_out, naming it
        try:
            with open(meta_path) as fh:
                cached = json.load(fh)
            for f in frames:
                with np.load(os.path.join(folder, names[f.path])) as z:
                    views[f.path] = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
            # a cache damaged by a crash or a full disk: rectified again, not a traceback on
            # every resume
            echo(
                f"resuming: the rectified frames in {folder} are unreadable "
                f"({type(e).__name__}: {e}); rectifying them again"
            )
            cached, views = None, {}
    seconds: dict[str, float] = {}
    show = _report_frames(frames)
    detections, thumbs, scale = {}, {}, 1.0
    rect = Rectifier(cap, distant=distant)
    if cached is None:
        # 1. every frame's pose before anything is rectified (a bad frame stops the run here)
        t0 = time.perf_counter()
        with bars.bar(len(frames), "register", "frame") as bar:
            for f in frames:
                img = rect._read(f)
                rect.pose(f, img)
                if f.path in show:
                    thumbs[f.file], scale = _thumb(img)
                    if rect.layout is not None:
                        detections[f.file] = {
                            int(k): v.tolist() for k, v in detect_markers(img, rect.layout).items()
                        }
                bar.update(1)
        seconds["register"] = time.perf_counter() - t0
        checkpoint("rectify:register")
        # 2. the lamp's profile from the white frames
        t0 = time.perf_counter()
        prof = None if distant else measure_lamp_profile(rect)
        if prof is not None:
            rect.profile = prof
        seconds["profile"] = time.perf_counter() - t0
        if not distant:
            pd = rect.profile.as_dict()
            if pd["source"] == "measured":
                echo(
                    f"lamp profile measured from {len(pd['frames'])} white frame pair(s): "
                    f"P(20 deg) = {float(rect.profile(np.radians(20.0))):.3f} "
                    f"(log rms {pd['rms_log']:.3f})"
                )
            else:
                echo(
                    "lamp profile: the stated cos^m (m = "
                    f"{pd['exponent']:g}); no white frames under a second lamp position"
                )
        # 3. rectification
        t0 = time.perf_counter()
        meta = []
        with bars.bar(len(frames), "rectify", "frame") as bar:
            for f in frames:
                v = rect.view(f)
                p = rect.pose(f)
                rep = p.reprojection_px
                d = {
                    "file": f.file,
                    "kind": f.kind,
                    "shot": f.shot,
                    "theta_v": f.theta_v,
                    "phi_v": f.phi_v,
                    "source": p.source,
                    "markers": len(p.ids),
                    "reprojection_median_px": None if rep is None else float(np.median(rep)),
                    "reprojection_max_px": None if rep is None else float(np.max(rep)),
                    "arm_rotation_deg": float(p.arm_rotation_deg),
                    "arm_centre_mm": float(p.arm_centre_mm),
                    "theta_i_spread_deg": _spread(v.light, v.usable),
                    "theta_r_spread_deg": _spread(v.view, v.usable),
                    "coverage": float(v.usable.mean()),
                }
                arrays = {"rho": v.rho, "usable": v.usable, "light": v.light, "view": v.view}
                _state.save_npz(os.path.join(folder, names[f.path]), **arrays)
                views[f.path] = arrays
                meta.append(d)
                bar.update(1)
                checkpoint(f"rectify:{f.file}")
        seconds["rectify"] = time.perf_counter() - t0
        doc = {
            "frames": meta,
            "profile": rect.profile.as_dict() if not distant else {"source": "distant"},
            "detections": detections,
            "thumbnails": {k: v.tolist() for k, v in thumbs.items()},
            "thumb_scale": scale,
            "seconds": seconds,
        }
        _state.atomic_json(meta_path, doc)
    else:
        doc = cached
        echo(f"resuming: {len(frames)} rectified frames read back from {folder}")
    W, H = cap.rig.grid
    gcap = dataclasses.replace(cap, width=int(W), height=int(H))
    return Rectification(
        cap=gcap,
        reader=RectifiedReader(views, {f.path: f for f in frames}, int(W)),
        frames=doc["frames"],
        profile=doc["profile"],
        distant=distant,
        detections={
            k: {int(i): np.asarray(c) for i, c in v.items()} for k, v in doc["detections"].items()
        },
        thumbnails={k: np.asarray(v, np.float32) for k, v in doc["thumbnails"].items()},
        thumb_scale=float(doc["thumb_scale"]),
        seconds=doc["seconds"],
    )


def _report_frames(frames) -> set:
    """Paths of the frames the report shows: the chart, a photometric-stereo frame, the first
    and the most oblique sample view (open shot)."""
    pick = []
    for kind in ("chart", "ps"):
        k = [f for f in frames if f.kind == kind]
        if k:
            pick.append(k[0])
    s = [f for f in frames if f.kind == "sample" and f.shot == "open"]
    if s:
        pick.append(max(s, key=lambda f: f.theta_v))
    return {f.path for f in pick[: max(REPORT_FRAMES, 1)]}


def tile_directions(
    rect: Rectification, geometries: list, ps_frames: list, y0: int, y1: int, P_pad: int
):
    """Per-pixel directions of the rows ``y0:y1``, padded to `P_pad` pixels (the padding looks
    along the normal): sample lights and views ``(P_pad, J, 3)`` of the open shot of every view
    in `geometries`, and photometric-stereo lights ``(P_pad, K, 3)`` of `ps_frames`."""
    views = rect.reader.views
    W = rect.reader.width
    P = (y1 - y0) * W

    def stack(frames, key):
        a = np.zeros((P_pad, len(frames), 3), np.float32)
        a[..., 2] = 1.0
        for j, f in enumerate(frames):
            a[:P, j] = views[f.path][key][y0:y1].reshape(P, 3)
        return a

    opens = [g["open"] for g in geometries]
    L, V = stack(opens, "light"), stack(opens, "view")
    Lps = stack(ps_frames, "light") if ps_frames else None
    return L, V, Lps


def mean_directions(rect: Rectification, geometries: list) -> tuple[np.ndarray, np.ndarray]:
    """Each view's light and view direction ``(J, 3)`` averaged over its usable pixels (for the
    report's curves and the summary)."""
    out = []
    for key in ("light", "view"):
        rows = []
        for g in geometries:
            v = rect.reader.views[g["open"].path]
            m = np.asarray(v["usable"], bool)
            a = np.asarray(v[key])[m] if m.any() else np.asarray(v[key]).reshape(-1, 3)
            u = a.mean(axis=0)
            rows.append(u / np.linalg.norm(u))
        out.append(np.asarray(rows, np.float32))
    return out[0], out[1]


def load_tile_directions(rect: Rectification, cap, ctx, y0: int, y1: int, settings):
    """:func:`silkjax.pipeline.tiles.load_tile` on the rectified frames, and the tile's
    :class:`~silkjax.pipeline.tiles.FitContext` with its per-pixel directions: ``L``, ``V``
    ``(P_pad, J, 3)`` (unless distant) and the photometric-stereo ``lights``."""
    from silkjax.pipeline.tiles import load_tile

    inp = load_tile(cap, rect.reader, ctx, y0, y1, settings)
    if rect.distant:
        return inp, ctx
    ps = cap.of("ps", "open") if cap.normals == "photometric" else []
    L, V, Lps = tile_directions(rect, ctx.geometries, ps, y0, y1, ctx.tile_pixels)
    # photometric stereo with each pixel's own lamp directions (ps_normals takes (P, K, 3))
    lights = ctx.lights if Lps is None else Lps
    return inp, dataclasses.replace(ctx, L=L, V=V, lights=lights)


def report_section(out: str, rect: Rectification, *, rows_shown: int = 200) -> str:
    """The report's perspective section: marker detections drawn on thumbnails of a few camera
    frames, their rectified thumbnails, the reprojection error per frame (table and figure),
    the per-pixel spread of θi and θr per frame and the lamp profile. Writes
    ``previews/markers.png``, ``previews/rectified.png`` and ``previews/reprojection.png``;
    returns the HTML."""
    import html

    from silkjax.pipeline.figures import _plt

    plt = _plt()
    figs = os.path.join(out, "previews")
    os.makedirs(figs, exist_ok=True)
    shown = [f for f in rect.frames if f["file"] in rect.thumbnails]
    by_file = {f.file: f for f in rect.cap.frames}
    if shown:
        n = len(shown)
        fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 6.4), squeeze=False)
        for k, f in enumerate(shown):
            ax = axes[0, k]
            th = rect.thumbnails[f["file"]]
            ax.imshow(th, cmap="gray", vmin=0, vmax=max(float(np.percentile(th, 99.5)), 1e-6))
            s = rect.thumb_scale
            for mid, c in rect.detections.get(f["file"], {}).items():
                q = (np.asarray(c) + 0.5) / s - 0.5
                q = np.vstack([q, q[:1]])
                ax.plot(q[:, 0], q[:, 1], "-", color="lime", lw=1.0)
                ax.plot(q[0, 0], q[0, 1], "o", color="red", ms=2.5)
                ax.text(
                    q[:4, 0].mean(),
                    q[:4, 1].mean(),
                    str(mid),
                    color="yellow",
                    fontsize=6,
                    ha="center",
                    va="center",
                )
            rep = f["reprojection_median_px"]
            ax.set_title(
                f"{f['file']}\n{f['markers']} markers, reprojection "
                + (f"{rep:.3f} px" if rep is not None else "(arm pose)"),
                fontsize=8,
            )
            ax.axis("off")
            ax = axes[1, k]
            v = rect.reader.views[by_file[f["file"]].path]
            rho = np.asarray(v["rho"], np.float32)
            top = max(float(np.percentile(rho, 99.5)), 1e-6)
            ax.imshow(np.clip(rho / top, 0, 1) ** (1 / 2.2))
            ax.set_title(
                f"rectified ({f['coverage'] * 100:.1f} % covered)\n"
                f"θi spread {f['theta_i_spread_deg']:.1f}°, θr spread "
                f"{f['theta_r_spread_deg']:.1f}°",
                fontsize=8,
            )
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(os.path.join(figs, "markers.png"), dpi=90)
        plt.close(fig)
    reg = [f for f in rect.frames if f["reprojection_median_px"] is not None]
    if reg:
        fig, ax = plt.subplots(1, 2, figsize=(12, 3.6))
        x = np.arange(len(rect.frames))
        med = [f["reprojection_median_px"] or 0.0 for f in rect.frames]
        mx = [f["reprojection_max_px"] or 0.0 for f in rect.frames]
        ax[0].bar(x, mx, color="#bbb", label="max")
        ax[0].bar(x, med, color="C0", label="median")
        ax[0].set_xlabel("frame (order of the table below)")
        ax[0].set_ylabel("marker corner reprojection (px)")
        ax[0].legend(fontsize=8)
        ax[1].plot(x, [f["theta_i_spread_deg"] for f in rect.frames], "o-", ms=3, label="θi")
        ax[1].plot(x, [f["theta_r_spread_deg"] for f in rect.frames], "s-", ms=3, label="θr")
        ax[1].set_xlabel("frame")
        ax[1].set_ylabel("spread across the sample (deg)")
        ax[1].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(figs, "reprojection.png"), dpi=90)
        plt.close(fig)
    esc = html.escape

    def num(v, fmt):
        return "–" if v is None else format(v, fmt)

    rows = "".join(
        f"<tr><td>{k}</td><td>{esc(f['file'])}</td><td>{f['kind']}</td><td>{f['theta_v']:g}, "
        f"{f['phi_v']:g}</td><td>{esc(f['source'])}</td><td>{f['markers']}</td>"
        f"<td>{num(f['reprojection_median_px'], '.3f')}</td>"
        f"<td>{num(f['reprojection_max_px'], '.3f')}</td>"
        f"<td>{f['arm_rotation_deg']:.2f} / {f['arm_centre_mm']:.2f}</td>"
        f"<td>{f['theta_i_spread_deg']:.2f}</td><td>{f['theta_r_spread_deg']:.2f}</td>"
        f"<td>{100 * f['coverage']:.1f}</td></tr>"
        for k, f in enumerate(rect.frames[:rows_shown])
    )
    prof = rect.profile
    if prof.get("source") == "measured":
        a1, a2 = prof["coefficients"]
        pt = ", ".join(
            f"P({d}°) = {math.exp(a1 * math.radians(d) ** 2 + a2 * math.radians(d) ** 4):.3f}"
            for d in (10, 20, 30)
        )
        ptxt = (
            f"measured from the white frames {esc(', '.join(prof['frames']))} against the one "
            f"under the lamp nearest the normal ({prof['pixels']} camera pixels, log residual "
            f"rms {prof['rms_log']:.4f}): log P(ψ) = {a1:.4f} ψ² + {a2:.4f} ψ⁴; {pt}"
        )
    elif prof.get("source") == "stated":
        ptxt = (
            f"the stated cos^m ψ, m = {prof['exponent']:g} ([geometry] lamp_profile_exponent): "
            "the white frames do not show the lamp from two positions"
        )
    else:
        ptxt = "not used (distant-light setting)"
    mode = (
        "distant-light / orthographic setting: one light and view direction per frame, no "
        "irradiance correction"
        if rect.distant
        else "each rectified pixel's own light and view direction (point lamp, the camera "
        "centre of the frame's pose), irradiance 1/r² and the lamp's profile divided out"
    )
    more = (
        f" (the first {rows_shown} of {len(rect.frames)})" if len(rect.frames) > rows_shown else ""
    )
    img = lambda n, w: (  # noqa: E731
        f'<img src="previews/{n}" width="{w}">' if os.path.isfile(os.path.join(figs, n)) else ""
    )
    return f"""<h2>Perspective capture: registration and rectification</h2>
<p>The frames are camera images; every frame the fit reads was registered to the sample plane by
its marker frame (ArUco, solvePnP refined), checked against its arm angles, and resampled onto the
{rect.cap.width}×{rect.cap.height} grid. Directions: {mode}. Lamp profile: {ptxt}.</p>
<p>{img("markers.png", 1250)}<br>Top: camera frames with the detected markers (corner 0 red);
bottom: the same frames rectified (reflectance factors, gamma 2.2).</p>
<p>{img("reprojection.png", 1200)}</p>
<table><tr><th>#</th><th>frame</th><th>kind</th><th>θv, φv (deg)</th><th>pose</th>
<th>markers</th><th>reprojection median (px)</th><th>max (px)</th>
<th>from the arm (deg / mm)</th><th>θi spread (deg)</th><th>θr spread (deg)</th>
<th>covered (%)</th></tr>{rows}</table><p>Per frame{more}; the spreads are the range of the
angles of incidence and reflection (from the sample normal) over the frame's covered grid
pixels.</p>"""
