"""The perspective simulator: a synthetic capture as a real goniometer's camera takes it.

:func:`write_perspective_capture` (reached through
``write_synthetic_capture(out, SimulationOptions(projection="perspective"))`` or ``silkjax
simulate --projection perspective``) renders every frame through a pinhole camera on the
camera arm — a 50 mm-class lens, a sensor of given size, Brown–Conrady distortion — at a finite
distance, looking at the sample origin. The sample (the woven silk of
:func:`silkjax.synthetic.woven_sample`, one cell per rectified-grid pixel, ``mm_per_px`` on a
side) sits in a window of a holder printed with an ArUco marker frame
(:func:`silkjax.io.perspective.marker_layout`); the lamp is a point source at a finite distance
on the light arm with ``1/r²`` falloff and a ``cos^m`` beam profile. Every camera pixel is the
mean of ``s × s`` sub-pixel rays (each with its own light and view direction), so the
highlight, the foreshortening and the marker edges are integrated as a sensor does; vignetting
(in camera coordinates), dark level, shot and read noise, clipping and 16-bit quantisation are
as in the rectified simulator.

Frames: dark, white (a white card covering the whole field, lamp on the normal; for the open
shot also with the lamp at the :data:`PROFILE_WHITES` angles, from which the fit measures the
lamp's angular profile: ``capture.toml`` does not state it), chart (the
chart in the window), photometric stereo (camera on the normal), the goniometric sample views,
and ``calibration/board_XX.png``: shots of a ChArUco board from which the simulator calibrates
the camera (:func:`silkjax.io.camera_calibration.calibrate`) into ``camera.json``, as a user
would. There are no mirrored-ball frames: the lamp positions are given in ``capture.toml``
(``[geometry] lamp_distance_mm`` with the arm angles), the PS lights sit exactly at their
nominal angles.

Sample views: the rectified simulator's light/view pairs redrawn with the camera arm within
the rig's ``max_view_deg`` (60°) of the normal, the lamp in the rectified simulator's range
(:func:`view_configurations`). Reflection: the paper's Torrance–Sparrow model, or with
``SimulationOptions(reflection="anisotropic")`` the anisotropic sheen along the warp and weft fibres, evaluated by the anisotropic model itself
(:mod:`silkjax.models.anisotropic`) for every sub-ray's own light and view direction in its
cell's tangent frame, the same material the rectified simulator renders.

The truth stays on the rectified grid in ``truth/`` (``truth.exr``, and ``sheen.exr`` for the
anisotropic sample, as the rectified simulator writes them), with ``truth/camera_true.json`` (the true intrinsics) and ``truth/rig.json`` (the
true pose of every frame, which differs from the arm angles by the arm's small errors).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable

import numpy as np

__all__ = ["RIG_DEFAULTS", "Rig", "view_configurations", "write_perspective_capture"]

RIG_DEFAULTS = {
    "focal_mm": 50.0,
    "sensor_mm": (36.0, 24.0),
    "distortion": (-0.08, 0.03, 0.0005, -0.0003, 0.0),
    "camera_distance_mm": 150.0,
    "lamp_distance_mm": 110.0,
    "lamp_profile_exponent": 1.0,
    "sample_mm": 38.4,
    "oversample": 4.0,
    "frame_px": None,
    "marker_mm": 6.0,
    "markers_per_side": 3,
    "marker_dictionary": "DICT_4X4_50",
    "holder_reflectance": 0.25,
    "supersample": 2,
    "max_view_deg": 60.0,
    "pose_error_deg": 0.15,
    "pose_error_mm": 0.3,
    "calibration_shots": 12,
    "board": None,
}
"""The simulated rig (``SimulationOptions(rig=...)`` overrides any of them):

- `focal_mm`, `sensor_mm` (w, h), `distortion` (k1 k2 p1 p2 k3): the lens and sensor;
- `camera_distance_mm`: camera centre to sample origin (the camera arm's radius);
- `lamp_distance_mm`, `lamp_profile_exponent`: the point lamp (``cos^m`` beam aimed at the
  origin);
- `sample_mm`: the sample window's longer side (sets ``mm_per_px`` of the rectified grid);
- `oversample`: camera pixels per grid cell at the nadir (sets the frame size unless
  `frame_px` ``(w, h)`` is given). Default 4, a real rig camera's resolution rather than a
  figure tuned to a target: a 20+ MP lab camera over a sample filling a third of the frame
  gives ≥ 4 px per grid cell at the nadir, so still ≥ 2 px across a cell foreshortened by
  half at θv = 60°; tests may set a smaller rig;
- `max_view_deg`: the camera arm's largest zenith angle θv (default 60°, the issue's rig; the
  lamp arm is not capped by it);
- `marker_mm`, `markers_per_side`, `marker_dictionary`: the marker frame around the window;
- `holder_reflectance`: the holder's matte grey;
- `supersample`: sub-pixels per camera pixel axis;
- `pose_error_deg`, `pose_error_mm`: the arm's random pose errors (markers measure them);
- `calibration_shots`, `board` (a :func:`silkjax.io.camera_calibration.parse_board` spec,
  default sized to the sample).
"""


PROFILE_WHITES = ((35.0, 0.0), (35.0, 90.0))
"""Light angles (θl, φl) of the extra white frames (open shot, camera on the normal) from which
the fit measures the lamp's angular profile (:func:`silkjax.io.rectify_capture.measure_lamp_profile`)."""


class Rig:
    """The resolved simulated rig of a :class:`~silkjax.io.synthetic.SimulationOptions`."""

    def __init__(self, options):
        from silkjax.io.camera_calibration import parse_board
        from silkjax.io.perspective import marker_layout
        from silkjax.rectify import PinholeCamera

        unknown = set(options.rig) - set(RIG_DEFAULTS)
        if unknown:
            raise ValueError(
                f"SimulationOptions: unknown rig setting(s) {sorted(unknown)}; "
                f"known: {', '.join(RIG_DEFAULTS)}"
            )
        r = self.settings = {**RIG_DEFAULTS, **options.rig}
        H, W = options.height, options.width
        self.height, self.width = H, W
        self.mm_per_px = float(r["sample_mm"]) / max(H, W)
        self.window_mm = (W * self.mm_per_px, H * self.mm_per_px)
        sw, sh = r["sensor_mm"]
        D = float(r["camera_distance_mm"])
        if r["frame_px"] is None:
            wc = r["oversample"] * D * sw / (r["focal_mm"] * self.mm_per_px)
            wc = int(2 * math.ceil(wc / 2))
            hc = int(2 * math.ceil(wc * sh / sw / 2))
        else:
            wc, hc = (int(x) for x in r["frame_px"])
        self.camera = PinholeCamera.from_lens(r["focal_mm"], (sw, sh), (wc, hc), r["distortion"])
        self.camera_distance = D
        self.lamp_distance = float(r["lamp_distance_mm"])
        self.profile = float(r["lamp_profile_exponent"])
        self.layout = marker_layout(
            self.window_mm,
            r["marker_mm"],
            per_side=int(r["markers_per_side"]),
            dictionary=r["marker_dictionary"],
        )
        sq = round(max(self.window_mm) / 5, 2)
        self.board = parse_board(
            r["board"] or f"9x6,square={sq:g},marker={round(0.75 * sq, 2):g},dict=DICT_5X5_100"
        )
        self.supersample = int(r["supersample"])

    def manifest(self, calibration: str = "camera.json") -> dict:
        """The rig's additions to ``capture.toml``'s ``[camera]`` and ``[geometry]`` tables and
        its ``[markers]`` table."""
        return {
            "camera": {"calibration": calibration},
            "geometry": {
                "projection": "perspective",
                "grid": [self.width, self.height],
                "mm_per_px": self.mm_per_px,
                "camera_distance_mm": self.camera_distance,
                "lamp_distance_mm": self.lamp_distance,
                # the lamp's profile is not stated: the fit measures it from the white frames
                # (the true exponent is in truth/rig.json)
            },
            "markers": self.layout.as_manifest(),
        }


def view_configurations(num: int, rig: Rig, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The light/view pairs of the rig's sample views: those of
    :func:`silkjax.synthetic.configurations` (the rectified simulator's views) with the camera
    arm within ``rig.settings["max_view_deg"]`` of the normal (its `max_view`). The rectified
    simulator lets either arm reach ~80°; a camera on a real arm rarely goes past 60° (at 60°
    the sample is already foreshortened by half and the marker frame is small in the image),
    so the perspective rig's views are redrawn under that cap. The lamp is not a camera: it
    keeps the rectified simulator's range (cos θl ≥ 0.15, θl up to ~81°). Under a cap below
    ~57° the half vectors' and half angles' ranges shrink with it so that pairs exist.

    **Returns:** ``(lights, views)``, unit vectors ``(num, 3)``.
    """
    from silkjax import synthetic

    cap = float(rig.settings["max_view_deg"])
    if not 10.0 <= cap <= 80.0:
        raise ValueError(f"SimulationOptions: rig `max_view_deg` must be in [10, 80], got {cap:g}")
    c = math.radians(cap)
    # half vectors and half angles no wider than the cap (unchanged at 60 deg: 0.8 and 1.0 rad)
    return synthetic.configurations(
        num,
        max_facet_angle=min(0.8, 0.8 * c),
        max_half_angle=min(1.0, c),
        max_view=c,
        seed=seed,
    )


def _small_rotation(rng, sigma_rad: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(rng.normal(0.0, sigma_rad, 3))[0]


def _camera_json(cam, **extra) -> dict:
    from silkjax.io.camera_calibration import SCHEMA

    return {
        "schema": SCHEMA,
        "image_size": [cam.width, cam.height],
        "camera_matrix": np.asarray(cam.matrix, np.float64).tolist(),
        "distortion": np.asarray(cam.distortion, np.float64).tolist(),
        **extra,
    }


def _sample_brdf(N, L, V, diffuse, beta, mu, n_idx) -> np.ndarray:
    """Band values of the sample's cells under the paper's model (the model the fit inverts),
    jitted once per shape."""
    import jax.numpy as jnp

    f = jnp.float32
    val = _brdf_jit(
        jnp.asarray(N, f),
        jnp.asarray(L, f),
        jnp.asarray(V, f),
        jnp.asarray(diffuse, f),
        jnp.asarray(beta, f),
        jnp.asarray(mu, f),
        jnp.asarray(n_idx, f),
    )
    return np.asarray(val, np.float64)


def _sample_anisotropic(N, L, V, diffuse, k, theta) -> np.ndarray:
    """Band values ``(..., B)`` of an ``"anisotropic"`` sample's cells: the anisotropic model's
    own ``evaluate`` (:mod:`silkjax.models.anisotropic`, as
    :func:`silkjax.synthetic.render_bands` renders the rectified sample) with every sub-ray's
    own light `L` and view `V` ``(..., 3)``, the cells' normals `N` ``(..., 3)`` and their
    tangent frames (:func:`silkjax.models.make_frame`: the fibre angle ψ of `theta` ``(..., 3)``
    = (α, e, ψ) is measured from the sample plane's x axis projected into the tangent plane,
    the rectified grid's x axis), `diffuse` ``(..., B)`` and the neutral weight `k` ``(...)``."""
    import jax.numpy as jnp

    f = jnp.float32
    sh = np.shape(N)[:-1]
    T = _aniso_jit(
        *(jnp.asarray(np.reshape(a, (-1, 3)), f) for a in (N, theta, L, V))
    )  # (P, 2): Lambert and the anisotropic lobe
    T = np.asarray(T, np.float64).reshape(sh + (2,))
    return np.asarray(diffuse, np.float64) * T[..., :1] + (np.asarray(k) * T[..., 1])[..., None]


def _brdf(N, L, V, diffuse, beta, mu, n_idx):
    from silkjax.geometry import geometry
    from silkjax.reflectance import band_reflectance

    return band_reflectance(geometry(N, L, V), diffuse, beta[..., None], mu, n_idx)


def _aniso(n, theta, light, view):
    """The anisotropic model's terms ``(P, 2)`` of rays ``n, theta, light, view (P, 3)``."""
    import jax

    from silkjax.models import MODELS, make_frame

    m = MODELS["anisotropic"]
    one = lambda n_, t_, l_, v_: m.evaluate(t_, make_frame(n_, l_[None], v_[None]))[0]  # noqa: E731
    return jax.vmap(one)(n, theta, light, view)


class _Lazy:
    """`fn`, jitted on first use (importing this module does not import jax)."""

    def __init__(self, fn):
        self.fn, self.jitted = fn, None

    def __call__(self, *a):
        if self.jitted is None:
            import jax

            self.jitted = jax.jit(self.fn)
        return self.jitted(*a)


_brdf_jit = _Lazy(_brdf)
_aniso_jit = _Lazy(_aniso)


class _Renderer:
    """Renders camera frames of the scene (sample, holder, markers, white card, chart)."""

    def __init__(self, scene, rig: Rig):
        from silkjax.io.perspective import subpixel_rays

        self.scene, self.rig = scene, rig
        cam = rig.camera
        self.rays = subpixel_rays(cam, rig.supersample)
        Hc, Wc = cam.height, cam.width
        yy, xx = np.mgrid[0:Hc, 0:Wc]
        r2 = ((yy - (Hc - 1) / 2) ** 2 + (xx - (Wc - 1) / 2) ** 2) / (
            ((Hc - 1) / 2) ** 2 + ((Wc - 1) / 2) ** 2
        )
        self.vignette = {"open": 1 - 0.25 * r2, "comb": 1 - 0.32 * r2}
        rng = np.random.default_rng(scene.options.seed + 3000)
        self.fixed_pattern = rng.uniform(0, 1, (Hc, Wc, 3))

    def dark_level(self, t: float) -> np.ndarray:
        return 0.004 + 0.003 * self.fixed_pattern + 0.05 * t

    def reflectance(
        self, target: str, shot: str, lamp: np.ndarray, R: np.ndarray, t: np.ndarray, band_rows=64
    ) -> np.ndarray:
        """Irradiance-weighted band values ``(Hc, Wc, 3)`` of a camera frame (before the
        camera's gain, vignetting and noise)."""
        import jax.numpy as jnp

        from silkjax.io.perspective import marker_reflectance, plane_points
        from silkjax.rectify import camera_centre, point_light

        sc, rig = self.scene, self.rig
        sl = slice(0, 3) if shot == "open" else slice(3, 6)
        H, W, s = rig.height, rig.width, rig.mm_per_px
        C = np.asarray(camera_centre(jnp.asarray(R), jnp.asarray(t)), np.float64)
        Hc = rig.camera.height
        out = np.zeros((Hc, rig.camera.width, 3))
        sample = sc.sample
        sheen = None  # an anisotropic sample's (α, e, ψ) per cell
        if sample.reflection == "anisotropic":
            sheen = np.stack([sample.roughness, sample.elongation, sample.fibre_angle], axis=-1)
        for y0 in range(0, Hc, band_rows):
            y1 = min(Hc, y0 + band_rows)
            # every band has band_rows rows (the last one padded): one compiled program
            rays = self.rays[y0 : y0 + band_rows]
            if rays.shape[0] < band_rows:
                pad = np.repeat(rays[-1:], band_rows - rays.shape[0], axis=0)
                rays = np.concatenate([rays, pad], axis=0)
            xy, hit = plane_points(rig.camera, R, t, rays=rays)
            x, y = xy[..., 0], xy[..., 1]
            X = np.stack([x, y, np.zeros_like(x)], axis=-1)
            L, E = point_light(jnp.asarray(X, jnp.float32), lamp, profile_exponent=rig.profile)
            L, E = np.asarray(L, np.float64), np.asarray(E, np.float64)
            V = C - X
            V /= np.linalg.norm(V, axis=-1, keepdims=True)
            cos_i = np.clip(L[..., 2], 0.0, None)
            col = np.floor(x / s + W / 2).astype(np.int64)
            row = np.floor(-y / s + H / 2).astype(np.int64)
            window = (col >= 0) & (col < W) & (row >= 0) & (row < H)
            ci, ri = np.clip(col, 0, W - 1), np.clip(row, 0, H - 1)
            if target == "white":
                rho = np.repeat((0.99 * cos_i)[..., None], 3, axis=-1)
            else:
                paper, on = marker_reflectance(rig.layout, x, y)
                flat = np.where(on, paper, rig.settings["holder_reflectance"])
                rho = np.repeat((flat * cos_i)[..., None], 3, axis=-1)
                if target == "chart":
                    inner = sc.chart_rho[ri, ci][..., sl] * cos_i[..., None]
                    rho = np.where(window[..., None], inner, rho)
                elif target in ("sample", "ps") and sheen is not None:
                    val = _sample_anisotropic(
                        sample.normals[ri, ci],
                        L,
                        V,
                        sc.diffuse[ri, ci][..., sl],
                        sample.specular[ri, ci],
                        sheen[ri, ci],
                    )
                    rho = np.where(window[..., None], val, rho)
                elif target in ("sample", "ps"):
                    val = _sample_brdf(
                        sample.normals[ri, ci],
                        L,
                        V,
                        sc.diffuse[ri, ci][..., sl],
                        sample.specular[ri, ci],
                        sample.roughness[ri, ci],
                        sample.refractive_index[ri, ci],
                    )
                    rho = np.where(window[..., None], val, rho)
                elif target != "holder":
                    raise ValueError(f"perspective renderer: unknown target {target!r}")
            rho = np.where(hit[..., None], rho * E[..., None], 0.0)
            out[y0:y1] = rho.mean(axis=-2)[: y1 - y0]
        return out

    def expose(self, rho: np.ndarray, shot: str, key: str) -> np.ndarray:
        o, sc = self.scene.options, self.scene
        t = sc.exposure[shot]
        signal = t * sc.gain[shot][None, None, :] * self.vignette[shot][..., None] * rho
        rng = sc._rng(key)
        sigma = np.sqrt(o.noise**2 * np.maximum(signal, 0) + o.read_noise**2)
        raw = signal + self.dark_level(t) + sigma * rng.standard_normal(signal.shape)
        return np.clip(raw, 0.0, 1.0)

    def dark(self, shot: str, key: str) -> np.ndarray:
        o, sc = self.scene.options, self.scene
        rng = sc._rng(key)
        raw = self.dark_level(sc.exposure[shot]) + o.read_noise * rng.standard_normal(
            self.fixed_pattern.shape
        )
        return np.clip(raw, 0.0, 1.0)


def write_perspective_capture(
    out: str | os.PathLike, options, *, progress: Callable[[int, int], None] | None = None
) -> dict:
    """Simulate a capture through the rig's perspective camera into the new folder `out` (see
    the module docstring). Called by :func:`silkjax.io.synthetic.write_synthetic_capture` for
    ``projection="perspective"``.

    **Returns:** the summary dict (also ``truth/simulation.json``).
    """
    from silkjax.io import camera_calibration as cc
    from silkjax.io.capture import write_capture
    from silkjax.io.images import write_image
    from silkjax.io.perspective import calibration_poses, render_board_shot, subpixel_rays
    from silkjax.io.synthetic import (
        SHEEN_CHANNELS,
        TRUTH_CHANNELS,
        SyntheticScene,
        _angles_deg,
        _direction,
    )
    from silkjax.rectify import arm_pose

    o = options
    out = os.fspath(out)
    if os.path.exists(out) and os.listdir(out):
        raise FileExistsError(f"{out}: exists and is not empty; a dataset is never overwritten")
    rig = Rig(o)
    scene = SyntheticScene(o)
    ren = _Renderer(scene, rig)
    for d in ("images", "calibration", "truth"):
        os.makedirs(os.path.join(out, d), exist_ok=True)
    exposure, shots = scene.exposure, scene.shots
    nan = math.nan
    plan: list[tuple] = []
    for shot in shots:
        for i in range(2):
            plan.append(("dark", shot, (nan, nan, nan, nan), f"dark_{shot}_{i}"))
    for shot in shots:
        plan.append(("white", shot, (0.0, 0.0, 0.0, 0.0), f"white_{shot}"))
    # the white card under the lamp off the normal: with the frame above, the lamp's angular
    # profile is measured (the flat field cancels in their ratio)
    for th, ph in PROFILE_WHITES:
        plan.append(("white", "open", (th, ph, 0.0, 0.0), f"white_open_l{th:02.0f}_{ph:03.0f}"))
    for shot in shots:
        plan.append(("chart", shot, (45.0, 0.0, 0.0, 0.0), f"chart_{shot}"))
    K = o.ps_lights
    for i in range(K):
        th, ph = (35.0 if i % 2 == 0 else 55.0, round(-180.0 + 360.0 * i / K, 2))
        plan.append(("ps", "open", (th, ph, 0.0, 0.0), f"ps_{i:02d}"))
    L, V = view_configurations(o.views, rig, seed=o.seed)
    for j in range(o.views):
        a = _angles_deg(L[j]) + _angles_deg(V[j])
        for shot in shots:
            plan.append(("sample", shot, a, f"view_{j:03d}_{shot}"))
    cal_n = int(rig.settings["calibration_shots"])
    total = len(plan) + cal_n
    done = 0

    # the camera calibration shots, and the calibration a user would make from them
    rng = np.random.default_rng(o.seed + 4000)
    poses = calibration_poses(rig.board, rig.camera, cal_n, seed=o.seed + 5)
    rays = subpixel_rays(rig.camera, 3)
    shots_8 = []
    for i, (R, t) in enumerate(poses):
        img = render_board_shot(
            rig.board, rig.camera, R, t, noise=0.003, seed=o.seed + i, rays=rays
        )
        rel = f"calibration/board_{i:02d}.png"
        write_image(os.path.join(out, rel), img.astype(np.float32), bits=16)
        shots_8.append((rel, cc.to_gray8(img)))
        done += 1
        if progress:
            progress(done, total)
    cal = cc.calibrate(shots_8, rig.board)
    cc.write_camera(os.path.join(out, "camera.json"), cal)

    frames, truth_poses = [], {}
    sig_r = math.radians(float(rig.settings["pose_error_deg"]))
    sig_t = float(rig.settings["pose_error_mm"])
    for kind, shot, (tl, pl, tv, pv), stem in plan:
        rel = f"images/{stem}.tif"
        if kind == "dark":
            raw = ren.dark(shot, stem)
        else:
            lamp = rig.lamp_distance * _direction(tl, pl)
            R0, t0 = (
                np.asarray(x, np.float64)
                for x in arm_pose(math.radians(tv), math.radians(pv), rig.camera_distance)
            )
            # the arm's small pose error: a rotation of the camera about its centre and a shift
            # of the centre; one per arm position (both shots of a view share it)
            key = (tv, pv)
            if key not in truth_poses:
                dR = _small_rotation(rng, sig_r)
                C = -R0.T @ t0 + rng.normal(0.0, sig_t, 3)
                Rt = dR @ R0
                truth_poses[key] = (Rt, -Rt @ C)
            R, t = truth_poses[key]
            rho = ren.reflectance(kind, shot, lamp, R, t)
            raw = ren.expose(rho, shot, stem)
        write_image(os.path.join(out, rel), raw.astype(np.float32), bits=16)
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
        done += 1
        if progress:
            progress(done, total)

    scene.write_static_files(out, truth=False)
    os.remove(os.path.join(out, "ball_mask.png"))  # no ball frames in a perspective capture
    scene.write_truth(out)
    with open(os.path.join(out, "truth", "camera_true.json"), "w") as f:
        json.dump(
            _camera_json(rig.camera, created_by="silkjax simulate (true camera)"), f, indent=1
        )
    with open(os.path.join(out, "truth", "rig.json"), "w") as f:
        json.dump(
            {
                "note": "true camera poses (X_cam = R X_sample + t, mm) per arm position "
                "theta_v, phi_v (degrees); the arm angles in frames.csv miss them by the "
                "simulated pose error",
                "settings": {
                    k: (list(v) if isinstance(v, tuple) else v) for k, v in rig.settings.items()
                },
                "poses": [
                    {"theta_v": k[0], "phi_v": k[1], "R": R.tolist(), "t": t.tolist()}
                    for k, (R, t) in truth_poses.items()
                ],
            },
            f,
            indent=1,
        )
    manifest = scene.manifest()
    manifest.pop("ball", None)
    extra = rig.manifest()
    manifest["camera"].update(extra["camera"])
    manifest["camera"]["model"] += f", {rig.settings['focal_mm']:g} mm lens (perspective rig)"
    manifest["geometry"].update(extra["geometry"])
    manifest["markers"] = extra["markers"]
    write_capture(
        out,
        manifest,
        frames,
        comment="Synthetic perspective capture written by silkjax (silkjax simulate "
        "--projection perspective); ground truth in truth/.",
    )
    fx = float(np.asarray(rig.camera.matrix)[0, 0])
    summary = {
        "options": {**o.as_dict(), "rig": rig.settings},
        "frames": len(frames),
        "calibration_shots": cal_n,
        "sample_views": o.views,
        "exposure_s": exposure,
        "dyes": list(scene.sample.dye_names),
        "reflection": scene.sample.reflection,
        "camera": {
            "frame_px": [rig.camera.width, rig.camera.height],
            "fx_px": fx,
            "calibrated_fx_px": float(cal.matrix[0, 0]),
            "calibration_rms_px": cal.rms_px,
            "mm_per_px": rig.mm_per_px,
        },
        "truth": {
            "maps": "truth/truth.exr",
            "channels": list(TRUTH_CHANNELS),
            "camera": "truth/camera_true.json",
            "poses": "truth/rig.json",
        },
    }
    if scene.sample.reflection == "anisotropic":
        summary["truth"]["sheen"] = {
            "maps": "truth/sheen.exr",
            "channels": list(SHEEN_CHANNELS),
            "model": "silkjax.models anisotropic, on the rectified grid (as the rectified "
            "simulator's sheen.exr)",
        }
    with open(os.path.join(out, "truth", "simulation.json"), "w") as f:
        json.dump(
            summary, f, indent=1, default=lambda v: list(v) if isinstance(v, tuple) else str(v)
        )
    return summary
