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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RectifiedView", "Rectifier"]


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
    orthographic / distant-light approximation.
    """

    def __init__(self, cap, *, use_markers: bool = True, distant: bool = False):
        import jax.numpy as jnp

        from silkjax import rectify as rc

        if cap.rig is None:
            raise ValueError("Rectifier: the capture is rectified already (no perspective rig)")
        self.cap, self.rig, self.distant = cap, cap.rig, distant
        self.use_markers = use_markers and cap.rig.markers is not None
        W, H = self.rig.grid
        self.grid = rc.sample_grid(H, W, self.rig.mm_per_px)
        self._grid_np = np.asarray(self.grid, np.float64)
        self._poses: dict = {}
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
        d = self.rig.lamp_distance_mm
        th, ph = math.radians(frame.theta_l), math.radians(frame.phi_l)
        u = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        return u * (d if math.isfinite(d) else 1e9)

    def _irradiance(self, points: np.ndarray, frame) -> tuple[np.ndarray, np.ndarray]:
        import jax.numpy as jnp

        from silkjax.rectify import point_light

        if self.distant or not math.isfinite(self.rig.lamp_distance_mm):
            th, ph = math.radians(frame.theta_l), math.radians(frame.phi_l)
            u = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
            return np.broadcast_to(u, points.shape).copy(), np.ones(points.shape[:-1])
        L, E = point_light(
            jnp.asarray(points, jnp.float32),
            self._lamp(frame),
            profile_exponent=self.rig.lamp_profile_exponent,
        )
        return np.asarray(L, np.float64), np.asarray(E, np.float64)

    def flat(self, shot: str) -> np.ndarray:
        """Flat field ``(Hc, Wc, 3)`` in camera coordinates from the shot's white frames."""
        if shot in self._flat:
            return self._flat[shot]
        from silkjax.io.perspective import plane_points

        acc = []
        for w in self.cap.of("white", shot):
            key = (w.theta_v, w.phi_v)
            if self.use_markers and key not in self._poses:
                # the white card hides the markers: measure the pose on a frame the camera
                # took from the same arm position
                same = [
                    f
                    for f in self.cap.frames
                    if f.kind in ("ps", "chart", "sample") and (f.theta_v, f.phi_v) == key
                ]
                if same:
                    self.pose(same[0], self._read(same[0]))
            raw = self._read(w)
            p = self.pose(w)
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
