"""`silkjax fit DATASET --out DIR`: the end-to-end pipeline on a capture dataset.

Stages (each with a progress bar; a summary table at the end):

1. **validate** the dataset (:func:`silkjax.io.capture.read_capture`: manifest, frames.csv, image
   headers) — before anything is written;
2. **scan** every frame's pixels in row bands: non-finite values and all-saturated frames stop
   the run here, naming the file; a saturated white reference too;
3. **calibrate** spectral estimation on the chart (dark-subtracted, white-normalised chart
   frames -> patch means -> :func:`silkjax.spectral.calibrate`), or load the given calibration;
4. **lights** from the mirrored ball (or the nominal angles when there are no ball frames);
5. **register** the comb shot on the open shot (upsampled cross-correlation per view; ``--align`` applies
   the median shift);
6. **fit** tile by tile (bands of rows): dark/white/exposure correction, photometric-stereo normals,
   the Torrance–Sparrow fit, spectra from the fitted diffuse band values. Each finished tile is
   saved in ``DIR/.partial/``; a killed run started again with the same command resumes from the
   finished tiles;
7. **write** the maps (streamed row by row), previews, report and ``summary.json`` (last: a
   folder without it is not a finished fit).

The dataset is only ever read. Output files are never overwritten without ``--force``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

PARTIAL = ".partial"
STATE = "run.json"


class PipelineError(Exception):
    """A user-facing error of the pipeline: one sentence, exit status 1."""


@dataclass(frozen=True)
class FitSettings:
    """Options of `silkjax fit` that change the results (a resumed run must use the same)."""

    distribution: str = "gaussian"
    specular: str = "shared"
    fit_refractive_index: bool | None = None  # None: the dataset's [geometry] setting
    align: bool = False
    ps_method: str = "suv"
    max_steps: int = 50
    tile_rows: int | None = None
    full_spectra: bool = False


CHROMA_MIN = 0.2
"""Below this chroma (see :func:`silkjax.photometric.specular_free`) a pixel is too grey for
the specular-free projection and gets robust grey photometric stereo instead. Measured on the
real DiLiGenT objects: below 0.2 the SUV shading is too noisy and loses to grey robust PS
(ball, chroma 0.1-0.2: 7.4 against 2.6 deg; cat, mostly below 0.1: 17.6 against 6.6); at
0.2-0.3 it wins slightly on the ball (2.22 against 2.33 deg). The synthetic silk dyes are at
0.28-0.42, where it removes a 20 deg bias."""


def ps_normals(Y: np.ndarray, Wt: np.ndarray, lights: np.ndarray, method: str):
    """Normals from the photometric-stereo observations ``Y (P, K, 3)`` with usable mask
    ``Wt (P, K)``. ``"suv"``: least squares on the specular-free SUV shading, refitted without
    the lights in each pixel's attached shadow, and robust grey photometric stereo where a pixel
    is too grey (:data:`CHROMA_MIN`); ``"robust"``/``"lstsq"``: on the grey signal."""
    import jax.numpy as jnp

    from silkjax import photometric

    L = jnp.asarray(lights, jnp.float32)
    grey = photometric.normals(
        jnp.asarray(Y.mean(axis=2)),
        L,
        weights=jnp.asarray(Wt),
        method="robust" if method == "suv" else method,
    )
    if method != "suv":
        return np.asarray(grey.normals), np.asarray(grey.valid), np.asarray(grey.albedo)
    shade, chroma = photometric.specular_free(jnp.asarray(Y))
    suv = photometric.normals(shade, L, weights=jnp.asarray(Wt), method="lstsq")
    # attached shadows: drop the lights below 5 deg above each pixel's first-pass horizon, refit
    lit = (np.asarray(suv.normals) @ np.asarray(L).T) > np.sin(np.radians(5.0))
    suv = photometric.normals(shade, L, weights=jnp.asarray(Wt * lit), method="lstsq")
    use = np.asarray(chroma >= CHROMA_MIN) & np.asarray(suv.valid)
    N = np.where(use[:, None], np.asarray(suv.normals), np.asarray(grey.normals))
    return N.astype(np.float32), np.asarray(grey.valid) | use, np.asarray(grey.albedo)


# ---------------------------------------------------------------------------------------------
# progress


class Progress:
    """A progress bar per stage on stderr (tqdm), silent when `enabled` is false."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled

    def bar(self, total: int, desc: str, unit: str = "it"):
        from tqdm import tqdm

        return tqdm(
            total=total,
            desc=f"{desc:<12}",
            unit=unit,
            unit_scale=unit == "px",
            disable=not self.enabled,
            file=sys.stderr,
            leave=True,
            dynamic_ncols=True,
            mininterval=0.1 if sys.stderr.isatty() else 2.0,
        )


# ---------------------------------------------------------------------------------------------
# output folder state


def _state_path(out: str) -> str:
    return os.path.join(out, PARTIAL, STATE)


def prepare_out(
    out: str, dataset_root: str, fingerprint: str, settings: dict, force: bool
) -> dict | None:
    """Check the output folder; returns the saved state of a resumable run or None.

    Refuses: a folder inside (or equal to) the dataset; a finished fit, another run's partial
    state or foreign files without `force`.
    """
    o = os.path.realpath(out)
    d = os.path.realpath(dataset_root)
    if os.path.commonpath([o, d]) == d:
        raise PipelineError(
            f"{out}: the output folder is inside the dataset {dataset_root}; silkjax never "
            "writes into a dataset, choose a folder outside it"
        )
    if not os.path.exists(out):
        return None
    if not os.path.isdir(out):
        raise PipelineError(f"{out}: exists and is not a folder")
    state = None
    sp = _state_path(out)
    if os.path.isfile(sp):
        try:
            with open(sp) as f:
                state = json.load(f)
        except (OSError, json.JSONDecodeError):
            state = None
    if force:
        shutil.rmtree(os.path.join(out, PARTIAL), ignore_errors=True)
        return None
    if os.path.isfile(os.path.join(out, "summary.json")):
        raise PipelineError(
            f"{out}: holds a finished fit; pass --force to overwrite it or choose another folder"
        )
    if state is not None:
        if state.get("fingerprint") == fingerprint and state.get("settings") == settings:
            return state
        raise PipelineError(
            f"{out}: holds an unfinished fit of another dataset or with other options; run "
            "that command again to resume it, or pass --force to start over"
        )
    if os.listdir(out):
        raise PipelineError(
            f"{out}: folder exists and is not empty; pass --force or choose another folder"
        )
    return None


def _atomic_json(path: str, doc: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _save_npz(path: str, **arrays) -> None:
    tmp = path + ".tmp.npz"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# reading frames


class FrameReader:
    """Reads rows of the dataset's frames (channel order cached) and applies dark, white and
    exposure correction. Darks are averaged per (shot, exposure); the white level per shot is the
    mean over the white frames of ``(white − dark) / (t · cos θl · r_white)``."""

    def __init__(self, cap):
        self.cap = cap
        self._darks: dict[tuple, np.ndarray] = {}
        self._open: dict = {}
        self._last: dict[str, int] = {}

    def raw(self, frame, y0: int, y1: int) -> np.ndarray:
        from silkjax.io.images import RowReader

        rr = self._open.get(frame.path)
        if rr is None or y0 < self._last.get(frame.path, 0):
            # reading forward through an open file decodes each strip once; going back reopens
            if rr is not None:
                rr.close()
            if len(self._open) >= 512:
                for r in self._open.values():
                    r.close()
                self._open.clear()
            rr = self._open[frame.path] = RowReader(
                frame.path, channels=self.cap.channels[frame.path]
            )
        self._last[frame.path] = y1
        return rr.read(y0, y1)

    def close(self) -> None:
        for r in self._open.values():
            r.close()
        self._open.clear()

    def dark(self, frame, y0: int, y1: int) -> np.ndarray:
        key = (frame.shot, round(frame.exposure_s, 9), y0, y1)
        if key not in self._darks:
            if len(self._darks) > 8:
                self._darks.clear()
            ds = self.cap.dark_for(frame)
            self._darks[key] = np.mean([self.raw(d, y0, y1) for d in ds], axis=0)
        return self._darks[key]

    def white_level(self, shot: str, y0: int, y1: int) -> np.ndarray:
        from silkjax import preprocess

        levels = []
        for w in self.cap.of("white", shot):
            raw = self.raw(w, y0, y1)
            lv = np.asarray(
                preprocess.white_level(
                    raw,
                    self.dark(w, y0, y1),
                    w.exposure_s,
                    math.cos(math.radians(w.theta_l)),
                    self.cap.white_reflectance,
                )
            )
            # a saturated white pixel (a hot pixel, a speck) gives no level: its pixels are
            # masked in every frame rather than scaled wrongly
            levels.append(np.where(raw >= self.cap.saturation, 0.0, lv))
        lv = np.asarray(levels)
        return np.where(np.all(lv > 0, axis=0), lv.mean(axis=0), 0.0)

    def corrected(
        self, frame, y0: int, y1: int, level: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reflectance factors ``(h, W, 3)`` and the usable mask (finite, below saturation)."""
        from silkjax import preprocess

        raw = self.raw(frame, y0, y1)
        v, ok = preprocess.correct(
            raw,
            self.dark(frame, y0, y1),
            np.float32(frame.exposure_s),
            level,
            np.float32(self.cap.saturation),
        )
        v, ok = np.asarray(v), np.asarray(ok)
        return v, ok


# ---------------------------------------------------------------------------------------------
# stages


def scan(cap, reader: FrameReader, progress: Progress, band_rows: int = 256) -> dict:
    """Read every frame once: non-finite pixels and all-saturated frames are errors; returns
    per-frame statistics and central grey crops of the sample views for registration."""
    H, W = cap.height, cap.width
    c = min(512, H, W)
    cy0, cx0 = (H - c) // 2, (W - c) // 2
    stats, crops = {}, {}
    with progress.bar(len(cap.frames), "scan", "frame") as bar:
        for f in cap.frames:
            bad, first, sat, total = 0, None, 0, 0
            mean = 0.0
            crop = np.zeros((c, c), np.float32) if f.kind == "sample" else None
            for y0 in range(0, H, band_rows):
                y1 = min(H, y0 + band_rows)
                px = reader.raw(f, y0, y1)
                fin = np.isfinite(px).all(axis=2)
                if not fin.all():
                    nb = np.argwhere(~fin)
                    bad += len(nb)
                    if first is None:
                        first = (int(nb[0][0]) + y0, int(nb[0][1]))
                    continue
                s = (
                    (px >= cap.saturation).all(axis=2)
                    if f.kind != "white"
                    else (px >= cap.saturation).any(axis=2)
                )
                sat += int(s.sum())
                total += s.size
                mean += float(px.sum())
                if crop is not None:
                    a, b = max(y0, cy0), min(y1, cy0 + c)
                    if a < b:
                        crop[a - cy0 : b - cy0] = px[a - y0 : b - y0, cx0 : cx0 + c].mean(axis=2)
            where = f"{f.path} (frames.csv line {f.line})"
            if bad:
                raise PipelineError(
                    f"{where}: {bad} non-finite (NaN or inf) pixel(s), the first at row {first[0]}, "
                    f"column {first[1]}; re-export the frame (silkjax masks saturation itself)"
                )
            if f.kind == "white" and sat > 0.001 * max(total, 1):
                raise PipelineError(
                    f"{where}: the white reference is saturated at {sat} pixel(s) "
                    f"({100 * sat / max(total, 1):.2f} %); shoot it with a shorter exposure"
                )
            if total and sat >= 0.99 * total:
                raise PipelineError(
                    f"{where}: {100 * sat / total:.1f} % of the pixels are saturated (>= "
                    f"{cap.saturation:g} of full scale); retake the frame with a shorter exposure"
                )
            stats[f.path] = {
                "file": f.file,
                "kind": f.kind,
                "shot": f.shot,
                "saturated_fraction": sat / max(total, 1),
                "mean": mean / max(total * 3, 1),
            }
            if crop is not None:
                crops[f.path] = crop
            bar.update(1)
    return {"frames": stats, "crops": crops}


def calibrate_chart(cap, reader: FrameReader) -> tuple:
    """The spectral calibration and what it was computed from (for the report)."""
    import jax.numpy as jnp

    from silkjax import chart, spectral
    from silkjax.io.calibration import load_calibration
    from silkjax.io.spectra import match_patches, read_responses_csv, read_spectra

    spec = cap.chart
    if spec.source == "calibration":
        cal = load_calibration(spec.calibration)
        if tuple(cal.bands) != tuple(cap.bands):
            raise PipelineError(
                f"{spec.calibration}: calibrated for bands {list(cal.bands)}, the dataset has "
                f"{list(cap.bands)}"
            )
        return cal, None
    ref = read_spectra(spec.reference)
    if spec.source == "responses":
        resp = read_responses_csv(spec.responses, cap.bands)
        names, C, R = match_patches(resp, ref)
        noise = None
    else:
        corners = np.asarray(spec.corners, float)
        y0 = max(0, int(math.floor(corners[:, 1].min())) - 1)
        y1 = min(cap.height, int(math.ceil(corners[:, 1].max())) + 2)
        imgs = []
        for shot in cap.shots:
            f = cap.of("chart", shot)[0]
            v, ok = reader.corrected(f, y0, y1, reader.white_level(shot, y0, y1))
            v = v / max(math.cos(math.radians(f.theta_l)), 1e-6)
            imgs.append(np.where(ok, v, np.nan))
        img = np.concatenate(imgs, axis=2)
        try:
            stats = chart.extract_patches(
                np.nan_to_num(img, nan=-1.0), corners - np.array([0.0, y0]), spec.rows, spec.cols
            )
        except ValueError as e:
            raise PipelineError(f"{os.path.join(cap.root, 'capture.toml')}: [chart] {e}") from None
        sat_patch = [k for k in range(spec.rows * spec.cols) if np.any(stats.means[k] < 0)]
        if sat_patch:
            raise PipelineError(
                f"chart frames: patch(es) {sat_patch} are saturated; shoot the chart with a "
                "shorter exposure"
            )
        names = spec.patches or ref.names[: spec.rows * spec.cols]
        missing = [n for n in names if n not in ref.names]
        if missing:
            raise PipelineError(
                f"{spec.reference}: no reference spectrum for chart patch(es) {missing}"
            )
        R = np.stack([ref.values[ref.names.index(n)] for n in names])
        C = stats.means
        noise = stats.noise_std
        names = tuple(names)
    cal = spectral.calibrate(
        jnp.asarray(C, jnp.float32),
        jnp.asarray(R, jnp.float32),
        noise_std=None if noise is None else jnp.asarray(noise, jnp.float32),
        bands=tuple(cap.bands),
    )
    est = np.asarray(spectral.estimate(cal, jnp.asarray(C, jnp.float32)))
    return cal, {"names": list(names), "responses": C, "reference": R, "estimated": est}


def calibrate_lights(cap, reader: FrameReader) -> dict:
    """Light directions of the photometric-stereo frames: from the mirrored ball, else nominal."""
    from silkjax import geometry, photometric
    from silkjax.io.images import read_image

    ps = cap.of("ps", "open")
    nominal = np.asarray(
        geometry.direction(np.radians([f.theta_l for f in ps]), np.radians([f.phi_l for f in ps])),
        np.float64,
    )
    balls = {f.light_angles: f for f in cap.of("ball", "open")}
    if not ps:
        return {"lights": nominal, "nominal": nominal, "source": "none", "deviation_deg": []}
    if not balls:
        return {
            "lights": nominal,
            "nominal": nominal,
            "source": "nominal angles",
            "deviation_deg": [0.0] * len(ps),
        }
    m = read_image(cap.ball_mask, colorspace="linear").max(axis=2) > 0.5
    if m.sum() < 50:
        raise PipelineError(
            f"{cap.ball_mask}: the ball mask marks {int(m.sum())} pixels; it must mark the ball"
        )
    rows = np.flatnonzero(m.any(axis=1))
    cols = np.flatnonzero(m.any(axis=0))
    y0, y1 = int(rows[0]), int(rows[-1]) + 1
    x0, x1 = max(0, int(cols[0]) - 2), min(m.shape[1], int(cols[-1]) + 3)
    # only the ball's bounding box, in grey: bounded memory for large frames
    imgs = np.stack([reader.raw(balls[f.light_angles], y0, y1)[:, x0:x1].mean(axis=2) for f in ps])
    L = photometric.lights_from_ball(imgs, m[y0:y1, x0:x1])
    dev = np.degrees(np.arccos(np.clip(np.sum(L * nominal, axis=1), -1, 1)))
    return {
        "lights": L,
        "nominal": nominal,
        "source": "mirrored ball",
        "deviation_deg": dev.tolist(),
    }


def register(cap, crops: dict) -> dict:
    """Shift of the comb shot relative to the open shot, per sample view (upsampled cross-correlation)."""
    import jax.numpy as jnp

    from silkjax import preprocess

    if "comb" not in cap.shots:
        return {"shifts": np.zeros((0, 2)), "median": np.zeros(2)}
    shifts = []
    for g in cap.sample_geometries():
        a, b = crops[g["open"].path], crops[g["comb"].path]
        shifts.append(np.asarray(preprocess.estimate_shift(jnp.asarray(a), jnp.asarray(b))))
    s = np.asarray(shifts, np.float64)
    return {"shifts": s, "median": np.median(s, axis=0)}


# ---------------------------------------------------------------------------------------------
# the tile kernel


def fit_tile(cap, reader, ctx: dict, y0: int, y1: int, settings: FitSettings) -> dict:
    """Fit the rows ``y0:y1``; returns flat per-pixel arrays (numpy)."""
    import jax.numpy as jnp

    from silkjax import fit, preprocess, spectral
    from silkjax.colorimetry import spectra_to_xyz
    from silkjax.io.images import read_image

    H, W = cap.height, cap.width
    P_pad = ctx["tile_pixels"]
    shift = ctx["shift"] if settings.align else None
    halo = int(math.ceil(abs(shift).max())) + 1 if shift is not None else 0
    r0, r1 = max(0, y0 - halo), min(H, y1 + halo)
    inner = slice(y0 - r0, y0 - r0 + (y1 - y0))
    P = (y1 - y0) * W
    levels = {s: reader.white_level(s, r0, r1) for s in cap.shots}
    geoms = ctx["geometries"]
    J, B = len(geoms), len(cap.bands)
    y = np.zeros((P_pad, J, B), np.float32)
    w = np.zeros((P_pad, J, B), np.float32)
    for j, g in enumerate(geoms):
        for si, s in enumerate(cap.shots):
            v, ok = reader.corrected(g[s], r0, r1, levels[s])
            if s == "comb" and shift is not None:
                v = np.asarray(preprocess.translate(jnp.asarray(v), jnp.asarray(-shift)))
                ok = (
                    np.asarray(
                        preprocess.translate(jnp.asarray(ok, jnp.float32), jnp.asarray(-shift))
                    )
                    > 0.999
                )
            y[:P, j, 3 * si : 3 * si + 3] = v[inner].reshape(P, 3)
            w[:P, j, 3 * si : 3 * si + 3] = ok[inner].reshape(P, 3)
    # normals: photometric stereo, then alternate with the fit (see `refine_normals`)
    fit_n = (
        cap.fit_refractive_index
        if settings.fit_refractive_index is None
        else settings.fit_refractive_index
    )

    def ts_fit(N):
        return fit.fit_torrance_sparrow(
            y,
            ctx["L"],
            ctx["V"],
            N,
            weights=w,
            refractive_index=cap.refractive_index,
            fit_refractive_index=fit_n,
            distribution=settings.distribution,
            specular=settings.specular,
            max_steps=settings.max_steps,
            chunk_size=P_pad,
        )

    ps_valid = np.ones(P_pad, bool)
    albedo = np.zeros(P_pad, np.float32)
    if cap.normals == "photometric":
        ps = cap.of("ps", "open")
        Y = np.zeros((P_pad, len(ps), 3), np.float32)
        Wt = np.zeros((P_pad, len(ps)), np.float32)
        for k, f in enumerate(ps):
            v, ok = reader.corrected(f, y0, y1, levels["open"][inner])
            Y[:P, k] = v.reshape(P, 3)
            Wt[:P, k] = ok.all(axis=2).reshape(P)
        N, ps_valid, albedo = ps_normals(Y, Wt, ctx["lights"], settings.ps_method)
        r = ts_fit(N)
    elif cap.normals == "flat":
        N = np.tile(np.array([0, 0, 1], np.float32), (P_pad, 1))
        r = ts_fit(N)
    else:
        N = np.tile(np.array([0, 0, 1], np.float32), (P_pad, 1))
        n = read_image(cap.normals, rows=(y0, y1), channels=("N.x", "N.y", "N.z")).reshape(P, 3)
        nn = np.linalg.norm(n, axis=1, keepdims=True)
        if not np.all(np.isfinite(n)) or np.any(np.abs(nn - 1) > 1e-2):
            bad = np.flatnonzero(~np.isfinite(nn[:, 0]) | (np.abs(nn[:, 0] - 1) > 1e-2))[0]
            raise PipelineError(
                f"{cap.normals}: not a unit normal at row {y0 + bad // W}, column {bad % W}"
            )
        N[:P] = n / nn
        r = ts_fit(N)
    cal = ctx["calibration"]
    d = jnp.asarray(r.diffuse, jnp.float32)
    coef = np.asarray(spectral.features(d, cal.degree) @ cal.weights.astype(jnp.float32))
    S = spectral.estimate(cal, d)
    alpha = np.asarray(spectra_to_xyz(S, ctx["illuminant"], ctx["cmfs"])[..., 1])
    valid = ps_valid & np.asarray(r.converged)
    out = {
        "diffuse": r.diffuse,
        "coefficients": coef,
        "alpha": alpha,
        "beta": r.specular,
        "mu": r.roughness,
        "n": r.refractive_index,
        "diffuse_std": r.diffuse_std,
        "beta_std": r.specular_std,
        "mu_std": r.roughness_std,
        "n_std": r.refractive_index_std,
        "rms": r.rms,
        "result": r.result,
        "num_used": r.num_used,
        "valid": valid,
        "normals": N,
        "ps_valid": ps_valid,
        "albedo": albedo,
    }
    out = {k: np.asarray(v)[:P] for k, v in out.items()}
    # observations of the report's sample pixels that fall in this tile
    picks = [(i, yy, xx) for i, (yy, xx) in enumerate(ctx["sample_pixels"]) if y0 <= yy < y1]
    for i, yy, xx in picks:
        p = (yy - y0) * W + xx
        out[f"obs{i}_y"], out[f"obs{i}_w"] = y[p], w[p]
    return out


# ---------------------------------------------------------------------------------------------
# the whole run


def run_fit(
    dataset: str,
    out: str,
    *,
    settings: FitSettings = FitSettings(),
    force: bool = False,
    echo=print,
    show_progress: bool = True,
    stop_after_tiles: int | None = None,
) -> dict:
    """Run `silkjax fit`; returns the summary (also written to ``out/summary.json``).

    `stop_after_tiles` interrupts the run (``KeyboardInterrupt``) after that many newly fitted
    tiles, as a kill would: for tests of resuming.
    """
    import jax.numpy as jnp

    from cli import fit_report
    from silkjax import datasets
    from silkjax.io.calibration import save_calibration
    from silkjax.io.capture import read_capture

    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    progress = Progress(show_progress)

    def stage(name, t0):
        timings[name] = time.perf_counter() - t0
        return time.perf_counter()

    t = time.perf_counter()
    cap = read_capture(dataset)
    sdict = asdict(settings)
    state = prepare_out(out, cap.root, cap.fingerprint, sdict, force)
    geoms = cap.sample_geometries()
    H, W = cap.height, cap.width
    echo(
        f"{cap.name}: {W}x{H} px, {len(geoms)} views x {len(cap.shots)} shots, "
        f"{len(cap.of('ps', 'open'))} photometric-stereo lights, {len(cap.frames)} frames"
    )
    t = stage("validate", t)
    reader = FrameReader(cap)
    sc = scan(cap, reader, progress)
    t = stage("scan", t)

    os.makedirs(os.path.join(out, PARTIAL, "tiles"), exist_ok=True)
    tiles_dir = os.path.join(out, PARTIAL, "tiles")
    cal, chart_info = calibrate_chart(cap, reader)
    save_calibration(os.path.join(out, "calibration.json"), cal, force=True)
    echo(
        f"spectral calibration: {cal.n_basis} basis vectors, LOO mean dE00 "
        f"{float(cal.loo_delta_e):.2f} on the chart ({cap.chart.source})"
    )
    t = stage("calibrate", t)
    lights = calibrate_lights(cap, reader)
    if lights["source"] == "mirrored ball":
        echo(
            f"lights from the mirrored ball: {len(lights['lights'])} directions, "
            f"{np.mean(lights['deviation_deg']):.2f} deg mean from the nominal angles"
        )
    t = stage("lights", t)
    reg = register(cap, sc["crops"])
    med = reg["median"]
    reg_note = ""
    if "comb" in cap.shots:
        reg_note = f"comb shot offset from open: dy={med[0]:+.2f}, dx={med[1]:+.2f} px (median of {len(geoms)} views)"
        if np.abs(med).max() > 0.25 and not settings.align:
            reg_note += "; pass --align to correct it"
        elif settings.align:
            reg_note += "; aligned"
        echo(reg_note)
    t = stage("register", t)

    L, V = cap.sample_directions()
    tile_rows = settings.tile_rows or max(1, 16384 // W)
    tile_rows = min(tile_rows, H)
    n_tiles = math.ceil(H / tile_rows)
    sample_pixels = [(int(H * fy), int(W * fx)) for fy in (0.3, 0.7) for fx in (0.23, 0.5, 0.77)]
    ctx = {
        "tile_pixels": tile_rows * W,
        "shift": np.asarray(med, np.float32),
        "geometries": geoms,
        "L": L,
        "V": V,
        "lights": lights["lights"],
        "calibration": cal,
        "illuminant": jnp.asarray(cap.illuminant_spectrum, jnp.float32),
        "cmfs": jnp.asarray(datasets.cmfs(), jnp.float32),
        "sample_pixels": sample_pixels,
        "settings_obj": settings,
    }
    done = {
        i for i in range(n_tiles) if os.path.isfile(os.path.join(tiles_dir, f"tile_{i:05d}.npz"))
    }
    if state is not None and done:
        echo(f"resuming: {len(done)} of {n_tiles} tiles already fitted in {out}")
    _atomic_json(
        _state_path(out),
        {
            "fingerprint": cap.fingerprint,
            "settings": sdict,
            "tile_rows": tile_rows,
            "tiles": n_tiles,
            "dataset": cap.root,
        },
    )
    new = 0
    with progress.bar(H * W, "fit", "px") as bar:
        bar.update(sum(min(tile_rows, H - i * tile_rows) * W for i in done))
        for i in range(n_tiles):
            if i in done:
                continue
            y0, y1 = i * tile_rows, min(H, (i + 1) * tile_rows)
            res = fit_tile(cap, reader, ctx, y0, y1, settings)
            _save_npz(os.path.join(tiles_dir, f"tile_{i:05d}.npz"), **res)
            bar.update((y1 - y0) * W)
            new += 1
            if stop_after_tiles is not None and new >= stop_after_tiles and i < n_tiles - 1:
                raise KeyboardInterrupt
    reader.close()
    t = stage("fit", t)

    maps = fit_report.write_maps(out, cap, cal, tiles_dir, n_tiles, tile_rows, settings, progress)
    t = stage("write maps", t)
    summary = fit_report.summarise(cap, maps, lights, reg, timings, settings)
    summary["registration_note"] = reg_note
    fit_report.write_report(out, cap, cal, chart_info, maps, lights, reg, sc, summary, ctx)
    t = stage("report", t)
    summary["timings_s"] = timings
    summary["total_s"] = time.perf_counter() - t_start
    shutil.rmtree(os.path.join(out, PARTIAL), ignore_errors=True)
    _atomic_json(os.path.join(out, "summary.json"), summary)
    return summary
