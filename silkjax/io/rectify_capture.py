"""Rectification of a perspective capture to reflectance factors on the sample grid, with
per-pixel light and view directions (the stage that turns camera images into what the fit
takes; :mod:`silkjax.rectify` has the kernels, :mod:`silkjax.io.registration` the poses).

For every frame, in the camera's coordinates: ``(raw − dark) / (t · F)`` with the flat field
``F`` measured from the white frame — the white card's signal divided by what the lamp puts on
it at each pixel's sample-plane point (``r_white · cos θi · E(X)``, ``E`` the lamp's relative
irradiance, :func:`silkjax.rectify.point_light`) — so vignetting, the filter and the sensor's
gains are divided out in the camera's frame, where they belong; then the frame is resampled
onto the grid (:func:`silkjax.rectify.rectify`, area-averaged, footprint-sized supersampling)
and divided by its own lamp irradiance ``E_j(X)`` per grid pixel. The result is the
reflectance factor ``ρ(L_j(X), V_j(X))`` of eq. (1) per grid pixel, with ``L_j(X)`` towards the
lamp and ``V_j(X)`` towards the camera centre of the frame's pose. With ``distant = True`` the
same data get one direction per frame and no irradiance correction (the orthographic /
distant-light approximation), for comparison.

The lamp's angular profile ``P(ψ)`` (radiant intensity relative to its axis, ``ψ`` the angle
from the axis aimed at the sample origin) is *measured* from the white frames when the capture
has white frames of one camera position under two or more lamp positions
(:func:`measure_lamp_profile`): the ratio of two such frames cancels the flat field, leaving
``cos θi,a P(ψa) r0² / (cos θi,0 P(ψ0) ra²)`` per camera pixel, and ``log P(ψ) = a1 ψ² + a2 ψ⁴``
is fitted to it by linear least squares. Without such frames the stated ``cos^m`` profile of
``[geometry] lamp_profile_exponent`` is used (:class:`LampProfile`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["LampProfile", "RectifiedView", "Rectifier", "measure_lamp_profile"]


@dataclass(frozen=True)
class LampProfile:
    """A lamp's angular profile ``P(ψ)``, ``P(0) = 1``.

    `source` ``"measured"`` (``log P = a1 ψ² + a2 ψ⁴``, ψ in radians, `coefficients` ``(a1,
    a2)``; `rms` the fit's residual in log units, `pixels` the camera pixels it used, `frames`
    the white frames) or ``"stated"`` (``cos^m ψ``, `exponent` m from ``capture.toml``)."""

    source: str
    exponent: float = 0.0
    coefficients: tuple[float, float] = (0.0, 0.0)
    rms: float = 0.0
    pixels: int = 0
    frames: tuple[str, ...] = ()

    def __call__(self, psi: np.ndarray) -> np.ndarray:
        psi = np.asarray(psi, np.float64)
        if self.source == "measured":
            a1, a2 = self.coefficients
            return np.exp(a1 * psi**2 + a2 * psi**4)
        return np.clip(np.cos(psi), 0.0, 1.0) ** self.exponent

    def as_dict(self) -> dict:
        return {
            "source": self.source,
            "exponent": self.exponent,
            "coefficients": list(self.coefficients),
            "rms_log": self.rms,
            "pixels": self.pixels,
            "frames": list(self.frames),
        }


def lamp_position(frame, distance_mm: float) -> np.ndarray:
    """The lamp's position ``(3,)`` mm from the frame's light angles (a distant lamp at 1e9)."""
    th, ph = math.radians(frame.theta_l), math.radians(frame.phi_l)
    u = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    return u * (distance_mm if math.isfinite(distance_mm) else 1e9)


def lamp_irradiance(
    points: np.ndarray, position: np.ndarray, profile
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directions ``(..., 3)`` to a point lamp at `position` aimed at the sample origin, its
    relative irradiance normal to the ray ``P(ψ) |p|² / r²`` ``(...,)`` (1 at the origin) and
    the off-axis angle ψ ``(...,)`` radians, for sample-plane `points` ``(..., 3)`` mm."""
    p = np.asarray(position, np.float64)
    d = p - np.asarray(points, np.float64)
    r2 = np.sum(d * d, axis=-1)
    L = d / np.sqrt(r2)[..., None]
    a = -p / np.linalg.norm(p)
    psi = np.arccos(np.clip(np.sum(-L * a, axis=-1), -1.0, 1.0))
    return L, profile(psi) * np.sum(p * p) / r2, psi


@dataclass
class RectifiedView:
    """One rectified frame: `rho` ``(H, W, 3)`` reflectance factors, `usable` ``(H, W)``
    (covered by the frame and not saturated), `light`, `view` ``(H, W, 3)`` unit vectors (the
    same vector everywhere when distant), the pose's `source` and marker reprojection median."""

    rho: np.ndarray
    usable: np.ndarray
    light: np.ndarray
    view: np.ndarray
    source: str
    reprojection_px: float | None


class Rectifier:
    """Rectifies the frames of a perspective :class:`~silkjax.io.capture.Capture`.

    **Arguments:** `cap` with ``cap.rig`` set; `use_markers` measure each frame's pose from the
    marker frame when ``[markers]`` is given (else the arm pose); `distant` the
    orthographic / distant-light approximation; `profile` the lamp's angular profile (None:
    the stated ``cos^m`` of ``[geometry] lamp_profile_exponent``; :func:`measure_lamp_profile`
    measures it).
    """

    def __init__(
        self,
        cap,
        *,
        use_markers: bool = True,
        distant: bool = False,
        profile: LampProfile | None = None,
    ):
        import jax.numpy as jnp

        from silkjax import rectify as rc

        if cap.rig is None:
            raise ValueError("Rectifier: the capture is rectified already (no perspective rig)")
        self.cap, self.rig, self.distant = cap, cap.rig, distant
        self.use_markers = use_markers and cap.rig.markers is not None
        W, H = self.rig.grid
        self.grid = rc.sample_grid(H, W, self.rig.mm_per_px)
        self._grid_np = np.asarray(self.grid, np.float64)
        self.profile = profile or LampProfile("stated", exponent=cap.rig.lamp_profile_exponent)
        self._poses: dict = {}
        self._by_file: dict = {}
        self._darks: dict = {}
        self._flat: dict = {}
        self.layout = None
        if self.use_markers:
            from silkjax.io.registration import layout_of

            self.layout = layout_of(self.rig.markers)
        del jnp

    # -- poses ------------------------------------------------------------------------------
    def pose(self, frame, image=None):
        """The frame's camera pose: from its markers (checked against the arm) or the arm's."""
        from silkjax.io.registration import FramePose, arm_pose_of, register_frame

        key = (frame.theta_v, frame.phi_v)
        if frame.path in self._by_file:
            return self._by_file[frame.path]
        if frame.kind != "white" and self.use_markers and image is not None:
            m = self.rig.markers
            p = register_frame(
                image,
                frame,
                self.rig.camera,
                self.layout,
                distance_mm=self.rig.camera_distance_mm,
                tolerance_deg=m["pose_tolerance_deg"],
                tolerance_mm=m["pose_tolerance_mm"],
            )
            self._poses.setdefault(key, p)
            self._by_file[frame.path] = p
            return p
        if key in self._poses:  # a white card hides the markers: the same arm position's pose
            return self._poses[key]
        R, t = arm_pose_of(frame, self.rig.camera_distance_mm)
        return FramePose(R, t, "arm")

    # -- radiometry -------------------------------------------------------------------------
    def _read(self, frame) -> np.ndarray:
        return np.asarray(self.cap.read_rows(frame, 0, self.cap.height), np.float64)

    def dark(self, frame) -> np.ndarray:
        k = (frame.shot, round(frame.exposure_s, 9))
        if k not in self._darks:
            self._darks[k] = np.mean([self._read(d) for d in self.cap.dark_for(frame)], axis=0)
        return self._darks[k]

    def _lamp(self, frame) -> np.ndarray:
        return lamp_position(frame, self.rig.lamp_distance_mm)

    def _irradiance(self, points: np.ndarray, frame) -> tuple[np.ndarray, np.ndarray]:
        if self.distant or not math.isfinite(self.rig.lamp_distance_mm):
            th, ph = math.radians(frame.theta_l), math.radians(frame.phi_l)
            u = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
            return np.broadcast_to(u, points.shape).copy(), np.ones(points.shape[:-1])
        L, E, _ = lamp_irradiance(points, self._lamp(frame), self.profile)
        return L, E

    def white_pose(self, w):
        """The pose of a white frame: the white card hides the markers, so the pose measured
        on a frame the camera took from the same arm position (or the arm's)."""
        key = (w.theta_v, w.phi_v)
        if self.use_markers and key not in self._poses:
            same = [
                f
                for f in self.cap.frames
                if f.kind in ("ps", "chart", "sample") and (f.theta_v, f.phi_v) == key
            ]
            if same:
                self.pose(same[0], self._read(same[0]))
        return self.pose(w)

    def flat(self, shot: str) -> np.ndarray:
        """Flat field ``(Hc, Wc, 3)`` in camera coordinates from the shot's white frames."""
        if shot in self._flat:
            return self._flat[shot]
        from silkjax.io.perspective import plane_points

        acc = []
        for w in self.cap.of("white", shot):
            raw = self._read(w)
            p = self.white_pose(w)
            xy, hit = plane_points(self.rig.camera, p.rotation, p.translation, supersample=1)
            X = np.concatenate([xy[:, :, 0], np.zeros(xy.shape[:2] + (1,))], axis=-1)
            L, E = self._irradiance(X, w)
            lit = self.cap.white_reflectance * np.clip(L[..., 2], 0, None) * E
            sig = (raw - self.dark(w)) / w.exposure_s
            ok = hit[..., 0] & (lit > 1e-6) & np.all(raw < self.cap.saturation, axis=-1)
            acc.append(np.where(ok[..., None], sig / np.where(ok, lit, 1.0)[..., None], 0.0))
        self._flat[shot] = np.mean(acc, axis=0)
        return self._flat[shot]

    # -- frames -----------------------------------------------------------------------------
    def view(self, frame) -> RectifiedView:
        """Rectify one sample / ps / chart frame."""
        import jax.numpy as jnp

        from silkjax import rectify as rc

        raw = self._read(frame)
        p = self.pose(frame, raw)
        F = self.flat(frame.shot)
        good = F > 0
        y = np.where(good, (raw - self.dark(frame)) / (frame.exposure_s * np.where(good, F, 1)), 0)
        bad = (~np.all(good, axis=-1) | np.any(raw >= self.cap.saturation, axis=-1)).astype(float)
        cam, s = self.rig.camera, self.rig.mm_per_px
        R = jnp.asarray(p.rotation, jnp.float32)
        t = jnp.asarray(p.translation, jnp.float32)
        n = rc.supersampling(float(np.max(rc.footprint(self.grid, s, cam, R, t))))
        stack = jnp.asarray(np.concatenate([y, bad[..., None]], axis=-1), jnp.float32)
        out, cov = rc.rectify(stack, self.grid, s, cam, R, t, supersample=n)
        out, cov = np.asarray(out, np.float64), np.asarray(cov)
        L, E = self._irradiance(self._grid_np, frame)
        C = p.centre
        if self.distant:
            th, ph = math.radians(frame.theta_v), math.radians(frame.phi_v)
            v = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
            V = np.broadcast_to(v, L.shape).copy()
        else:
            V = C[None, None, :] - self._grid_np
            V /= np.linalg.norm(V, axis=-1, keepdims=True)
        rho = out[..., :3] / E[..., None]
        usable = (cov >= 0.999) & (out[..., 3] == 0)
        rep = None if p.reprojection_px is None else float(np.median(p.reprojection_px))
        return RectifiedView(
            np.where(usable[..., None], rho, 0.0).astype(np.float32),
            usable,
            L.astype(np.float32),
            V.astype(np.float32),
            p.source,
            rep,
        )


def measure_lamp_profile(rect: Rectifier, *, step: int = 2) -> LampProfile | None:
    """The lamp's angular profile from the white frames (see the module docstring).

    Pairs every white frame with the white frame of the same shot and camera position whose
    lamp is nearest the normal; needs at least one pair with different lamp positions. Uses
    every `step`-th camera pixel where the card is lit (cos θi > 0.2), unsaturated and well
    above the dark level.

    **Returns:** the measured :class:`LampProfile`, or None when no pair exists (or the lamp is
    distant).
    """
    from silkjax.io.perspective import plane_points

    cap, rig = rect.cap, rect.rig
    if not math.isfinite(rig.lamp_distance_mm):
        return None
    rows_x, rows_y, used = [], [], []
    for shot in cap.shots:
        whites = cap.of("white", shot)
        by_pos: dict = {}
        for w in whites:
            by_pos.setdefault((w.theta_v, w.phi_v), []).append(w)
        for group in by_pos.values():
            if len({(w.theta_l, w.phi_l) for w in group}) < 2:
                continue
            base = min(group, key=lambda w: w.theta_l)
            p = rect.white_pose(base)
            xy, hit = plane_points(rig.camera, p.rotation, p.translation, supersample=1)
            X = np.concatenate(
                [xy[::step, ::step, 0], np.zeros(xy[::step, ::step, 0].shape[:-1] + (1,))], axis=-1
            )
            hit = hit[::step, ::step, 0]

            def signal(w):
                raw = rect._read(w)[::step, ::step]
                sig = (raw - rect.dark(w)[::step, ::step]).mean(axis=-1) / w.exposure_s
                ok = np.all(raw < cap.saturation, axis=-1) & (raw.mean(axis=-1) > 0.02)
                return sig, ok

            s0, ok0 = signal(base)
            L0, E0, psi0 = lamp_irradiance(X, rect._lamp(base), LampProfile("stated"))
            for w in group:
                if (w.theta_l, w.phi_l) == (base.theta_l, base.phi_l):
                    continue
                sa, oka = signal(w)
                La, Ea, psia = lamp_irradiance(X, rect._lamp(w), LampProfile("stated"))
                m = hit & ok0 & oka & (L0[..., 2] > 0.2) & (La[..., 2] > 0.2) & (s0 > 0) & (sa > 0)
                if m.sum() < 100:
                    continue
                g = (La[..., 2] * Ea) / (L0[..., 2] * E0)
                rows_y.append(np.log(sa[m] / s0[m]) - np.log(g[m]))
                rows_x.append(
                    (
                        len(used),
                        np.stack([psia[m] ** 2 - psi0[m] ** 2, psia[m] ** 4 - psi0[m] ** 4], 1),
                    )
                )
                used.append(w.file)
    if not used:
        return None
    n = len(used)
    A = np.concatenate(
        [np.concatenate([np.eye(n)[np.full(len(x), i)], x], axis=1) for i, x in rows_x]
    )
    b = np.concatenate(rows_y)
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    rms = float(np.sqrt(np.mean((A @ coef - b) ** 2)))
    return LampProfile(
        "measured",
        coefficients=(float(coef[n]), float(coef[n + 1])),
        rms=rms,
        pixels=int(len(b)),
        frames=tuple(used),
    )
