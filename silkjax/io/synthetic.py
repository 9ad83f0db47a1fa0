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

import hashlib
import json
import math
import os
from collections.abc import Callable

import numpy as np

from silkjax.io.capture import write_capture
from silkjax.io.images import write_exr, write_image
from silkjax.io.spectra import write_spectra_csv

__all__ = ["SimulationOptions", "SyntheticScene", "write_synthetic_capture", "read_truth"]

TRUTH_CHANNELS = ("alpha", "beta", "mu", "n", "N.x", "N.y", "N.z", "thread")
SHEEN_CHANNELS = ("specular", "roughness", "elongation", "fibre_angle")
"""Channels of ``truth/sheen.exr`` (an ``"anisotropic"`` sample): the anisotropic model's k,
α, e and fibre angle ψ (radians in [0, π), from the image x axis projected into the tangent
plane; :mod:`silkjax.models.anisotropic`)."""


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
        dye: str = "colour",
        seed: int = 0,
        projection: str = "rectified",
        rig: dict | None = None,
        reflection: str = "paper",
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
        self.dye = dye  # "colour" (the two CIE 2017 dyes), "white" or "grey" (spectrally flat)
        # "rectified" (frames in the sample's frame, distant light and camera) or "perspective"
        # (a calibrated pinhole camera on the arm, a point lamp: silkjax.io.perspective_sim;
        # `rig` overrides its RIG_DEFAULTS)
        if projection not in ("rectified", "perspective"):
            raise ValueError(
                "SimulationOptions: `projection` must be 'rectified' or 'perspective', "
                f"got {projection!r}"
            )
        self.projection, self.rig = projection, dict(rig or {})
        # "paper" (the paper's Torrance–Sparrow, the reproducible default) or "anisotropic"
        # (warp and weft fibre directions, the family's anisotropic sheen)
        from silkjax.synthetic import REFLECTIONS

        if reflection not in REFLECTIONS:
            raise ValueError(
                f"SimulationOptions: `reflection` must be one of {REFLECTIONS}, got {reflection!r}"
            )
        self.reflection = reflection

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


class SyntheticScene:
    """The simulated camera and what it can be pointed at: the woven sample, a white
    reference, a colour chart, a mirrored ball, or a capped lens (dark). Shared by
    :func:`write_synthetic_capture` and the rig's simulated camera.

    Frames are rendered in the sample's frame (rectified: the same pixel is the same point of the
    sample in every frame). Noise is seeded by the frame's name, so the same frame renders the
    same bytes whenever it is taken (a resumed capture equals an uninterrupted one).
    """

    def __init__(self, options: SimulationOptions | None = None):
        import jax.numpy as jnp

        from silkjax import camera as cam
        from silkjax import datasets, synthetic

        o = self.options = options or SimulationOptions()
        H, W = o.height, o.width
        rng = np.random.default_rng(o.seed + 1000)
        q = datasets.camera_sensitivities(o.camera)
        E = datasets.illuminant(o.illuminant)
        self.system = np.asarray(
            cam.system_matrix(q, E, np.stack([np.ones(61), np.asarray(cam.comb_filter())]))
        )
        rate = self.system.sum(axis=1).reshape(2, 3)
        t_open = o.exposure_open
        t_comb = float(f"{t_open * rate[0].max() / rate[1].max():.4g}")
        self.exposure = {"open": t_open, "comb": t_comb}
        # counts per second are proportional to each band's spectral weight (one light, one
        # sensor gain); the open exposure makes a white at normal incidence fill `white_level`,
        # the comb exposure is longer by the filter's loss
        c = o.white_level / (rate[0].max() * t_open)
        self.gain = {"open": c * rate[0], "comb": c * rate[1]}
        yy, xx = np.mgrid[0:H, 0:W]
        r2 = ((yy - (H - 1) / 2) ** 2 + (xx - (W - 1) / 2) ** 2) / (
            ((H - 1) / 2) ** 2 + ((W - 1) / 2) ** 2
        )
        self.vignette = {"open": 1 - 0.25 * r2, "comb": 1 - 0.32 * r2}
        self.fixed_pattern = rng.uniform(0, 1, (H, W, 3))
        self.shots = ("open", "comb") if o.bands == 6 else ("open",)
        self.sample = synthetic.woven_sample(
            H, W, weave=o.weave, pitch=o.pitch, dye=o.dye, seed=o.seed,
            reflection=getattr(o, "reflection", "paper"),
        )  # fmt: skip
        self.diffuse = self.sample.diffuse_bands(self.system)
        self.chart_names, self.chart_spectra = datasets.colorchecker()
        chart_bands = np.asarray(
            cam.responses(jnp.asarray(self.chart_spectra), jnp.asarray(self.system))
        )
        self.chart_rho, self.chart_corners = synthetic.chart_image(H, W, chart_bands, 4, 6)
        self.ball_radius = 0.4 * min(H, W)
        _, self.ball_mask = synthetic.mirror_ball(
            H, W, np.array([0.0, 0.0, 1.0]), radius=self.ball_radius
        )

    def _rng(self, key: str) -> np.random.Generator:
        h = int.from_bytes(
            hashlib.sha256(f"{self.options.seed}:{key}".encode()).digest()[:8], "little"
        )
        return np.random.default_rng(h)

    def dark_level(self, t: float) -> np.ndarray:
        return 0.004 + 0.003 * self.fixed_pattern + 0.05 * t

    def _expose(self, rho, shot, key, shift=(0.0, 0.0)) -> np.ndarray:
        import jax.numpy as jnp

        from silkjax import preprocess

        o = self.options
        t = self.exposure[shot]
        signal = t * self.gain[shot][None, None, :] * self.vignette[shot][..., None] * rho
        if tuple(shift) != (0.0, 0.0):
            signal = np.asarray(preprocess.translate(jnp.asarray(signal), jnp.asarray(shift)))
        rng = self._rng(key)
        sigma = np.sqrt(o.noise**2 * np.maximum(signal, 0) + o.read_noise**2)
        raw = signal + self.dark_level(t) + sigma * rng.standard_normal(signal.shape)
        return np.clip(raw, 0.0, 1.0)

    def frame(
        self,
        target: str,
        shot: str,
        light: np.ndarray | None,
        view: np.ndarray | None,
        key: str,
        *,
        exposure_s: float | None = None,
    ) -> np.ndarray:
        """Raw values ``(H, W, 3)`` in [0, 1] of full scale.

        **Arguments:** `target` ``"sample"``, ``"white"``, ``"chart"``, ``"ball"`` or
        ``"dark"`` (``"ps"`` is the sample too); `shot` ``"open"``/``"comb"``; `light`,
        `view` unit vectors in the sample frame; `key` names the frame (seeds its noise);
        `exposure_s` must be the shot's exposure (:attr:`exposure`) if given.
        """
        from silkjax import synthetic

        o = self.options
        if exposure_s is not None and abs(exposure_s - self.exposure[shot]) > 1e-9:
            raise ValueError(
                f"SyntheticScene: the {shot} shot is simulated at {self.exposure[shot]} s, "
                f"asked for {exposure_s} s"
            )
        sl = slice(0, 3) if shot == "open" else slice(3, 6)
        H, W = o.height, o.width
        if target == "dark":
            rng = self._rng(key)
            raw = self.dark_level(self.exposure[shot]) + o.read_noise * rng.standard_normal(
                (H, W, 3)
            )
            return np.clip(raw, 0, 1)
        cos_l = float(light[2])
        if target == "white":
            return self._expose(np.full((H, W, 3), 0.99 * cos_l), shot, key)
        if target == "chart":
            return self._expose(self.chart_rho[..., sl] * cos_l, shot, key)
        if target == "ball":
            img, _ = synthetic.mirror_ball(H, W, np.asarray(light), radius=self.ball_radius)
            return self._expose(np.repeat(img[..., None], 3, axis=2), shot, key)
        if target in ("sample", "ps"):
            rho = synthetic.render_bands(
                self.sample, self.diffuse[..., sl], np.asarray(light), np.asarray(view)
            )
            shift = o.comb_shift if shot == "comb" else (0.0, 0.0)
            return self._expose(rho, shot, key, shift)
        raise ValueError(f"SyntheticScene.frame: unknown target {target!r}")

    def manifest(self) -> dict:
        """The ``capture.toml`` tables of a capture of this scene."""
        o, sample = self.options, self.sample
        return {
            "sample": {
                "name": f"synthetic {o.weave} silk ({sample.dye_names[0]} warp, {sample.dye_names[1]} weft"
                + (", anisotropic sheen)" if sample.reflection == "anisotropic" else ")")
            },
            "camera": {
                "bands": [f"{s}.{c}" for s in self.shots for c in "RGB"],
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
                "corners": [
                    [round(float(x), 3), round(float(y), 3)] for x, y in self.chart_corners
                ],
                "patches": list(self.chart_names),
            },
            "ball": {"mask": "ball_mask.png"},
            "geometry": {"refractive_index": 1.55, "normals": "photometric"},
        }

    def write_static_files(
        self, out: str, *, ps_lights: np.ndarray | None = None, truth: bool = True
    ) -> None:
        """The ball mask, the chart's reference spectra and (`truth`) the ground truth."""
        write_image(os.path.join(out, "ball_mask.png"), self.ball_mask.astype(np.float32), bits=8)
        write_spectra_csv(
            os.path.join(out, "chart_reference.csv"), self.chart_names, self.chart_spectra
        )
        if truth:
            self.write_truth(out, ps_lights=ps_lights)

    def write_truth(self, out: str, *, ps_lights: np.ndarray | None = None) -> None:
        """The ground truth in ``out/truth/`` (which ``silkjax fit`` never reads)."""
        sample = self.sample
        os.makedirs(os.path.join(out, "truth"), exist_ok=True)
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
        if sample.reflection == "anisotropic":
            sheen = np.stack(
                [sample.specular, sample.roughness, sample.elongation, sample.fibre_angle], -1
            ).astype(np.float32)
            write_exr(os.path.join(out, "truth", "sheen.exr"), sheen, SHEEN_CHANNELS)
        if ps_lights is not None:
            np.savetxt(
                os.path.join(out, "truth", "ps_lights.txt"),
                np.asarray(ps_lights),
                fmt="%.8f",
                header="true photometric-stereo light directions (x right, y up, z to camera)",
            )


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
    from silkjax import synthetic

    o = options or SimulationOptions()
    out = os.fspath(out)
    if os.path.exists(out) and os.listdir(out):
        raise FileExistsError(f"{out}: exists and is not empty; a dataset is never overwritten")
    if getattr(o, "projection", "rectified") == "perspective":
        from silkjax.io.perspective_sim import write_perspective_capture

        return write_perspective_capture(out, o, progress=progress)
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    scene = SyntheticScene(o)
    rng = np.random.default_rng(o.seed + 2000)
    exposure, shots = scene.exposure, scene.shots
    nan = math.nan
    plan: list[tuple] = []
    for shot in shots:
        for i in range(2):
            plan.append(("dark", shot, (nan, nan, nan, nan), f"dark_{shot}_{i}", None))
    for shot in shots:
        plan.append(("white", shot, (0.0, 0.0, 0.0, 0.0), f"white_{shot}", None))
    for shot in shots:
        plan.append(("chart", shot, (45.0, 0.0, 0.0, 0.0), f"chart_{shot}", None))
    K = o.ps_lights
    ps_nominal = [
        (35.0 if i % 2 == 0 else 55.0, round(-180.0 + 360.0 * i / K, 2)) for i in range(K)
    ]
    # the lights' true directions miss the nominal angles a little: the ball calibrates them
    ps_true = [
        _rotate_small(_direction(*a), rng, math.radians(o.light_error_deg)) for a in ps_nominal
    ]
    for i, (th, ph) in enumerate(ps_nominal):
        plan.append(("ball", "open", (th, ph, 0.0, 0.0), f"ball_{i:02d}", ps_true[i]))
    for i, (th, ph) in enumerate(ps_nominal):
        plan.append(("ps", "open", (th, ph, 0.0, 0.0), f"ps_{i:02d}", ps_true[i]))
    L, V = synthetic.configurations(o.views, seed=o.seed)
    for j in range(o.views):
        a = _angles_deg(L[j]) + _angles_deg(V[j])
        for shot in shots:
            plan.append(("sample", shot, a, f"view_{j:03d}_{shot}", None))
    frames: list[dict] = []
    for n, (kind, shot, (tl, pl, tv, pv), stem, true_light) in enumerate(plan):
        light = (
            true_light
            if true_light is not None
            else (None if kind == "dark" else _direction(tl, pl))
        )
        view = None if kind == "dark" else _direction(tv, pv)
        raw = scene.frame(kind, shot, light, view, stem)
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
    scene.write_static_files(out, ps_lights=np.asarray(ps_true))
    write_capture(
        out,
        scene.manifest(),
        frames,
        comment="Synthetic capture written by silkjax (silkjax simulate); ground truth in truth/.",
    )
    summary = {
        "options": o.as_dict(),
        "frames": len(frames),
        "sample_views": o.views,
        "exposure_s": exposure,
        "dyes": list(scene.sample.dye_names),
        "reflection": scene.sample.reflection,
        "truth": {
            "maps": "truth/truth.exr",
            "channels": list(TRUTH_CHANNELS),
            "diffuse_spectra": "alpha * dyes.csv[thread] (thread 0 = warp, 1 = weft)",
        },
    }
    if scene.sample.reflection == "anisotropic":
        summary["truth"]["sheen"] = {
            "maps": "truth/sheen.exr",
            "channels": list(SHEEN_CHANNELS),
            "model": "silkjax.models anisotropic (beta = specular k, mu = GGX roughness alpha "
            "in truth.exr; neutral: the same k in every band)",
        }
    with open(os.path.join(out, "truth", "simulation.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def read_truth(dataset: str | os.PathLike) -> dict:
    """Ground truth of a synthetic dataset: maps ``alpha, beta, mu, n`` ``(H, W)``, ``normals``
    ``(H, W, 3)``, ``thread`` ``(H, W)`` int, ``dyes`` ``(2, 61)``, ``diffuse`` spectra
    ``(H, W, 61)``, ``reflection`` (``"paper"`` or ``"anisotropic"``); for an anisotropic
    sample also ``specular``, ``roughness``, ``elongation``, ``fibre_angle`` ``(H, W)`` of
    ``truth/sheen.exr``."""
    from silkjax.io.errors import DataError
    from silkjax.io.images import read_image
    from silkjax.io.spectra import read_spectra_csv

    d = os.path.join(os.fspath(dataset), "truth")
    if not os.path.isfile(os.path.join(d, "truth.exr")):
        raise DataError(d, "no truth.exr: not a synthetic dataset written by silkjax simulate")
    m = read_image(os.path.join(d, "truth.exr"), channels=TRUTH_CHANNELS)
    dyes = read_spectra_csv(os.path.join(d, "dyes.csv")).values
    thread = np.rint(m[..., 7]).astype(int)
    out = {
        "alpha": m[..., 0],
        "beta": m[..., 1],
        "mu": m[..., 2],
        "n": m[..., 3],
        "normals": m[..., 4:7],
        "thread": thread,
        "dyes": dyes,
        "diffuse": m[..., 0, None] * dyes[thread],
        "reflection": "paper",
    }
    sheen = os.path.join(d, "sheen.exr")
    if os.path.isfile(sheen):
        v = read_image(sheen, channels=SHEEN_CHANNELS)
        out.update({c: v[..., i] for i, c in enumerate(SHEEN_CHANNELS)}, reflection="anisotropic")
    return out
