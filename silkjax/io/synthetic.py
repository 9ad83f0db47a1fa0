"""Write a complete synthetic capture dataset with its ground truth (DESIGN.md §7).

The woven silk sample of :func:`silkjax.synthetic.woven_sample` is "photographed" through the
two-shot camera model: real measured sensitivities (colour-science's camera data), silkjax's comb
filter, an illuminant, vignetting that differs between the shots, a dark level with fixed-pattern
noise, shot and read noise, clipping at full scale and 16-bit quantisation. Besides the
goniometric sample views it writes dark, white, chart, mirrored-ball and photometric-stereo frames,
``capture.toml`` and ``frames.csv`` (a dataset ``silkjax fit`` reads like a real one), and the
ground truth in ``truth/`` (which ``silkjax fit`` never reads).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable

import numpy as np

from silkjax.io.capture import write_capture
from silkjax.io.images import write_exr, write_image
from silkjax.io.spectra import write_spectra_csv

__all__ = ["SimulationOptions", "write_synthetic_capture", "read_truth"]

TRUTH_CHANNELS = ("alpha", "beta", "mu", "n", "N.x", "N.y", "N.z", "thread")


class SimulationOptions:
    """Settings of :func:`write_synthetic_capture` (all have sensible defaults)."""

    def __init__(
        self,
        height: int = 256,
        width: int = 256,
        *,
        weave: str = "satin",
        pitch: float = 8.0,
        views: int = 32,
        ps_lights: int = 12,
        noise: float = 0.005,
        read_noise: float = 0.0005,
        camera: str = "nikon5100",
        illuminant: str = "D65",
        comb_shift: tuple[float, float] = (0.0, 0.0),
        light_error_deg: float = 0.7,
        exposure_open: float = 0.02,
        white_level: float = 0.8,
        bands: int = 6,
        seed: int = 0,
    ):
        if bands not in (3, 6):
            raise ValueError(
                f"SimulationOptions: `bands` must be 3 (open shot only) or 6, got {bands}"
            )
        self.bands = bands
        self.height, self.width, self.weave, self.pitch = height, width, weave, pitch
        self.views, self.ps_lights, self.noise, self.read_noise = (
            views,
            ps_lights,
            noise,
            read_noise,
        )
        self.camera, self.illuminant, self.comb_shift = camera, illuminant, tuple(comb_shift)
        self.light_error_deg, self.exposure_open = light_error_deg, exposure_open
        self.white_level, self.seed = white_level, seed

    def as_dict(self) -> dict:
        return dict(vars(self))


def _angles_deg(v: np.ndarray) -> tuple[float, float]:
    th = math.degrees(math.acos(max(-1.0, min(1.0, v[2]))))
    ph = math.degrees(math.atan2(v[1], v[0])) if th > 1e-9 else 0.0
    return round(th, 2), round(ph, 2)


def _direction(th: float, ph: float) -> np.ndarray:
    t, p = math.radians(th), math.radians(ph)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def _rotate_small(v: np.ndarray, rng: np.random.Generator, sigma_rad: float) -> np.ndarray:
    w = rng.normal(0.0, sigma_rad, 3)
    w -= w.dot(v) * v  # rotation axis perpendicular to v: a tilt of |w| radians
    a = np.linalg.norm(w)
    if a == 0:
        return v
    k = w / a
    out = v * math.cos(a) + np.cross(k, v) * math.sin(a)
    return out / np.linalg.norm(out)


def write_synthetic_capture(
    out: str | os.PathLike,
    options: SimulationOptions | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Simulate a capture of a woven silk sample into the new folder `out`.

    **Arguments:** `out` a folder that does not exist or is empty; `options`
    (:class:`SimulationOptions`); `progress(done, total)` called after each frame.

    **Returns:** a summary dict (frame counts, exposures, paths), also written to
    ``truth/simulation.json``.
    """
    import jax.numpy as jnp

    from silkjax import camera as cam
    from silkjax import datasets, preprocess, synthetic

    o = options or SimulationOptions()
    out = os.fspath(out)
    if os.path.exists(out) and os.listdir(out):
        raise FileExistsError(f"{out}: exists and is not empty; a dataset is never overwritten")
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    os.makedirs(os.path.join(out, "truth"), exist_ok=True)
    H, W = o.height, o.width
    rng = np.random.default_rng(o.seed + 1000)

    q = datasets.camera_sensitivities(o.camera)
    E = datasets.illuminant(o.illuminant)
    A = np.asarray(cam.system_matrix(q, E, np.stack([np.ones(61), np.asarray(cam.comb_filter())])))
    rate = A.sum(axis=1).reshape(2, 3)
    t_open = o.exposure_open
    t_comb = float(f"{t_open * rate[0].max() / rate[1].max():.4g}")
    exposure = {"open": t_open, "comb": t_comb}
    # counts per second are proportional to each band's spectral weight (one light, one sensor
    # gain); the open exposure makes a white at normal incidence fill `white_level`, the comb
    # exposure is longer by the filter's loss
    c = o.white_level / (rate[0].max() * t_open)
    k = {"open": c * rate[0], "comb": c * rate[1]}
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((yy - (H - 1) / 2) ** 2 + (xx - (W - 1) / 2) ** 2) / (
        ((H - 1) / 2) ** 2 + ((W - 1) / 2) ** 2
    )
    vignette = {"open": 1 - 0.25 * r2, "comb": 1 - 0.32 * r2}
    fixed_pattern = rng.uniform(0, 1, (H, W, 3))

    def dark_level(t):
        return 0.004 + 0.003 * fixed_pattern + 0.05 * t

    def expose(rho: np.ndarray, shot: str, shift=(0.0, 0.0)) -> np.ndarray:
        t = exposure[shot]
        signal = t * k[shot][None, None, :] * vignette[shot][..., None] * rho
        if shift != (0.0, 0.0):
            signal = np.asarray(preprocess.translate(jnp.asarray(signal), jnp.asarray(shift)))
        sigma = np.sqrt(o.noise**2 * np.maximum(signal, 0) + o.read_noise**2)
        raw = signal + dark_level(t) + sigma * rng.standard_normal(signal.shape)
        return np.clip(raw, 0.0, 1.0)

    frames: list[dict] = []
    plan: list[tuple] = []
    nan = math.nan
    shots = ("open", "comb") if o.bands == 6 else ("open",)
    for shot in shots:
        for i in range(2):
            plan.append(("dark", shot, (nan, nan, nan, nan), f"dark_{shot}_{i}"))
    for shot in shots:
        plan.append(("white", shot, (0.0, 0.0, 0.0, 0.0), f"white_{shot}"))
    for shot in shots:
        plan.append(("chart", shot, (45.0, 0.0, 0.0, 0.0), f"chart_{shot}"))
    K = o.ps_lights
    ps_nominal = []
    for i in range(K):
        th = 35.0 if i % 2 == 0 else 55.0
        ps_nominal.append((th, round(-180.0 + 360.0 * i / K, 2)))
    ps_true = [
        _rotate_small(_direction(*a), rng, math.radians(o.light_error_deg)) for a in ps_nominal
    ]
    for i, (th, ph) in enumerate(ps_nominal):
        plan.append(("ball", "open", (th, ph, 0.0, 0.0), f"ball_{i:02d}", i))
    for i, (th, ph) in enumerate(ps_nominal):
        plan.append(("ps", "open", (th, ph, 0.0, 0.0), f"ps_{i:02d}", i))
    L, V = synthetic.configurations(o.views, seed=o.seed)
    views = []
    for j in range(o.views):
        a = _angles_deg(L[j]) + _angles_deg(V[j])
        views.append(a)
        for shot in shots:
            plan.append(("sample", shot, a, f"view_{j:03d}_{shot}"))

    sample = synthetic.woven_sample(H, W, weave=o.weave, pitch=o.pitch, seed=o.seed)
    d6 = sample.diffuse_bands(A)
    cc_names, cc = datasets.colorchecker()
    chart_bands = np.asarray(cam.responses(jnp.asarray(cc), jnp.asarray(A)))
    chart_rho, corners = synthetic.chart_image(H, W, chart_bands, 4, 6)
    ball_radius = 0.4 * min(H, W)

    for n, item in enumerate(plan):
        kind, shot, (tl, pl, tv, pv), stem = item[:4]
        sl = slice(0, 3) if shot == "open" else slice(3, 6)
        if kind == "dark":
            sigma = o.read_noise
            raw = np.clip(dark_level(exposure[shot]) + sigma * rng.standard_normal((H, W, 3)), 0, 1)
        elif kind == "white":
            raw = expose(np.full((H, W, 3), 0.99 * math.cos(math.radians(tl))), shot)
        elif kind == "chart":
            raw = expose(chart_rho[..., sl] * math.cos(math.radians(tl)), shot)
        elif kind == "ball":
            img, mask = synthetic.mirror_ball(H, W, ps_true[item[4]], radius=ball_radius)
            raw = expose(np.repeat(img[..., None], 3, axis=2), shot)
        elif kind == "ps":
            rho = synthetic.render_bands(
                sample, d6[..., sl], ps_true[item[4]], np.array([0.0, 0.0, 1.0])
            )
            raw = expose(rho, shot)
        else:
            rho = synthetic.render_bands(
                sample, d6[..., sl], _direction(tl, pl), _direction(tv, pv)
            )
            raw = expose(rho, shot, o.comb_shift if shot == "comb" else (0.0, 0.0))
        rel = f"images/{stem}.tif"
        write_image(os.path.join(out, rel), raw, bits=16)
        frames.append(
            dict(
                file=rel,
                kind=kind,
                shot=shot,
                theta_l=tl,
                phi_l=pl,
                theta_v=tv,
                phi_v=pv,
                exposure_s=exposure[shot],
            )
        )
        if progress:
            progress(n + 1, len(plan))

    _, mask = synthetic.mirror_ball(H, W, np.array([0.0, 0.0, 1.0]), radius=ball_radius)
    write_image(os.path.join(out, "ball_mask.png"), mask.astype(np.float32), bits=8)
    write_spectra_csv(os.path.join(out, "chart_reference.csv"), cc_names, cc)
    manifest = {
        "sample": {
            "name": f"synthetic {o.weave} silk ({sample.dye_names[0]} warp, {sample.dye_names[1]} weft)"
        },
        "camera": {
            "bands": [f"{s}.{c}" for s in shots for c in "RGB"],
            "saturation": 0.98,
            "model": f"simulated {o.camera}"
            + (" with silkjax's comb filter" if o.bands == 6 else ""),
        },
        "illuminant": {"name": o.illuminant},
        "white": {"reflectance": 0.99},
        "chart": {
            "reference": "chart_reference.csv",
            "rows": 4,
            "cols": 6,
            "corners": [[round(float(x), 3), round(float(y), 3)] for x, y in corners],
            "patches": list(cc_names),
        },
        "ball": {"mask": "ball_mask.png"},
        "geometry": {"refractive_index": 1.55, "normals": "photometric"},
    }
    write_capture(
        out,
        manifest,
        frames,
        comment="Synthetic capture written by silkjax (silkjax simulate); ground truth in truth/.",
    )
    truth = np.concatenate(
        [
            np.stack(
                [sample.alpha, sample.specular, sample.roughness, sample.refractive_index], -1
            ),
            sample.normals,
            sample.thread[..., None].astype(np.float64),
        ],
        axis=-1,
    ).astype(np.float32)
    write_exr(os.path.join(out, "truth", "truth.exr"), truth, TRUTH_CHANNELS)
    write_spectra_csv(os.path.join(out, "truth", "dyes.csv"), ("warp", "weft"), sample.dyes)
    np.savetxt(
        os.path.join(out, "truth", "ps_lights.txt"),
        np.asarray(ps_true),
        fmt="%.8f",
        header="true photometric-stereo light directions (x right, y up, z to camera)",
    )
    summary = {
        "options": o.as_dict(),
        "frames": len(frames),
        "sample_views": o.views,
        "exposure_s": exposure,
        "dyes": list(sample.dye_names),
        "truth": {
            "maps": "truth/truth.exr",
            "channels": list(TRUTH_CHANNELS),
            "diffuse_spectra": "alpha * dyes.csv[thread] (thread 0 = warp, 1 = weft)",
        },
    }
    with open(os.path.join(out, "truth", "simulation.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def read_truth(dataset: str | os.PathLike) -> dict:
    """Ground truth of a synthetic dataset: maps ``alpha, beta, mu, n`` ``(H, W)``, ``normals``
    ``(H, W, 3)``, ``thread`` ``(H, W)`` int, ``dyes`` ``(2, 61)``, ``diffuse`` spectra
    ``(H, W, 61)``."""
    from silkjax.io.errors import DataError
    from silkjax.io.images import read_image
    from silkjax.io.spectra import read_spectra_csv

    d = os.path.join(os.fspath(dataset), "truth")
    if not os.path.isfile(os.path.join(d, "truth.exr")):
        raise DataError(d, "no truth.exr: not a synthetic dataset written by silkjax simulate")
    m = read_image(os.path.join(d, "truth.exr"), channels=TRUTH_CHANNELS)
    dyes = read_spectra_csv(os.path.join(d, "dyes.csv")).values
    thread = np.rint(m[..., 7]).astype(int)
    return {
        "alpha": m[..., 0],
        "beta": m[..., 1],
        "mu": m[..., 2],
        "n": m[..., 3],
        "normals": m[..., 4:7],
        "thread": thread,
        "dyes": dyes,
        "diffuse": m[..., 0, None] * dyes[thread],
    }
