"""The lights stage: photometric-stereo light directions from the mirrored ball."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from silkjax.pipeline.errors import PipelineError
from silkjax.pipeline.frames import FrameReader


@dataclass
class Lights:
    """Light directions of the photometric-stereo frames.

    **Fields:**

    - `lights`: unit directions towards the lights ``(K, 3)``.
    - `nominal`: the directions of frames.csv's angles ``(K, 3)``.
    - `source`: ``"mirrored ball"``, ``"nominal angles"`` or ``"none"`` (no PS frames).
    - `deviation_deg`: angle between `lights` and `nominal` per light (degrees).
    - `precision_deg`: how well the ball locates each light (degrees): a one-pixel error in the
      highlight's position on a ball of radius ``r`` px moves the light by ``2 / (r cos(θ/2))``
      rad (θ the nominal light's angle from the camera); empty without a ball.
    """

    lights: np.ndarray
    nominal: np.ndarray
    source: str
    deviation_deg: list[float]
    precision_deg: list[float] = field(default_factory=list)


DEVIATION_MIN_DEG = 10.0
"""The lights stage stops when a light found on the ball is further than
``max(DEVIATION_MIN_DEG, DEVIATION_SIGMAS · precision)`` from frames.csv's angles."""
DEVIATION_SIGMAS = 3.0


def ball_precision_deg(radius_px: float, nominal: np.ndarray) -> np.ndarray:
    """Angular precision (degrees) of lights located on a mirrored ball of `radius_px` pixels,
    per nominal light direction ``(K, 3)`` (camera along +z): a one-pixel error in the
    highlight's position tilts the ball normal ``n = (L + v)/‖L + v‖`` by ``1 / (r n_z)`` rad and
    the reflected light by twice that."""
    n_z = np.sqrt(np.clip((1.0 + nominal[:, 2]) / 2.0, 1e-6, 1.0))  # cos(θ/2)
    return np.degrees(2.0 / (max(radius_px, 1e-6) * n_z))


def ball_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The rows ``y0:y1`` and columns ``x0:x1`` the lights stage reads of each ball frame: the
    ball mask's bounding box, two columns wider on each side (within the frame)."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    y0, y1 = int(rows[0]), int(rows[-1]) + 1
    x0, x1 = max(0, int(cols[0]) - 2), min(mask.shape[1], int(cols[-1]) + 3)
    return y0, y1, x0, x1


def ball_grey(rows: np.ndarray, x0: int, x1: int) -> np.ndarray:
    """Grey float64 ``(h, x1 − x0)`` of raw rows ``(h, W, 3)``, columns ``x0:x1``: the channel
    mean (element-wise, so any band of rows gives the same values as the whole box)."""
    a = rows[:, x0:x1].astype(np.float64)
    return (a[..., 0] + a[..., 1] + a[..., 2]) / 3  # = mean(axis=2), without its slow path


def ball_light(grey: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The light direction ``(3,)`` found on one ball frame's grey box (:func:`ball_grey` of
    the :func:`ball_box` rows) with the mask's box: what :func:`calibrate_lights` computes for
    that frame (:func:`silkjax.photometric.lights_from_ball` treats each image on its own)."""
    from silkjax import photometric

    return photometric.lights_from_ball(grey[None], mask)[0]


def calibrate_lights(
    cap, reader: FrameReader, *, mask: np.ndarray | None = None, accept=frozenset()
) -> Lights:
    """Light directions of the photometric-stereo frames: from the mirrored ball, else nominal.
    `mask` is the ball's mask ``(H, W)`` bool when already read (it is read otherwise).

    Stops (:class:`PipelineError`, naming the ball frame) when a light found on the ball is
    implausibly far from frames.csv's angles for the ball's size (see
    :data:`DEVIATION_MIN_DEG`), unless `accept` holds ``"lights"``."""
    from silkjax import geometry, photometric
    from silkjax.io.images import read_image

    ps = cap.of("ps", "open")
    nominal = np.asarray(
        geometry.direction(np.radians([f.theta_l for f in ps]), np.radians([f.phi_l for f in ps])),
        np.float64,
    )
    balls = {f.light_angles: f for f in cap.of("ball", "open")}
    if not ps:
        return Lights(nominal, nominal, "none", [])
    if not balls:
        return Lights(nominal, nominal, "nominal angles", [0.0] * len(ps))
    m = (
        mask
        if mask is not None
        else read_image(cap.ball_mask, colorspace="linear").max(axis=2) > 0.5
    )
    if m.sum() < 50:
        raise PipelineError(
            f"{cap.ball_mask}: the ball mask marks {int(m.sum())} pixels; it must mark the ball"
        )
    box = ball_box(m)
    y0, y1, x0, x1 = box
    frames = list(dict.fromkeys(balls[f.light_angles] for f in ps))  # each ball frame once
    found = getattr(reader, "ball_lights", {})  # a rectified reader has none
    if all(found.get(f.path, (None,))[0] == box for f in frames):
        # found by the scan in its one read of each frame (ball_light: the same computation)
        L = np.stack([found[balls[f.light_angles].path][1] for f in ps])
    else:
        # only the ball's bounding box, in grey: bounded memory for large frames; the frames
        # decoded READ_THREADS at a time (decoding releases the GIL; each read by one thread)
        from concurrent.futures import ThreadPoolExecutor

        from silkjax.pipeline.tiles import READ_THREADS

        def grey(f) -> np.ndarray:
            return ball_grey(reader.raw(f, y0, y1), x0, x1)

        with ThreadPoolExecutor(READ_THREADS) as pool:
            read = dict(zip(frames, pool.map(grey, frames)))
        imgs = np.stack([read[balls[f.light_angles]] for f in ps])
        try:
            L = photometric.lights_from_ball(imgs, m[y0:y1, x0:x1])
        except photometric.NotAMirrorBall as e:
            f = balls[ps[e.index].light_angles]
            raise PipelineError(f"{f.path}: {e.reason}") from None
    dev = np.degrees(np.arccos(np.clip(np.sum(L * nominal, axis=1), -1, 1)))
    radius = photometric.fit_circle(m[y0:y1, x0:x1])[2]
    prec = ball_precision_deg(radius, nominal)
    limit = np.maximum(DEVIATION_MIN_DEG, DEVIATION_SIGMAS * prec)
    bad = np.flatnonzero(dev > limit)
    if bad.size and "lights" not in accept:
        from silkjax.pipeline.checks import hint

        k = int(bad[np.argmax(dev[bad] - limit[bad])])
        f = balls[ps[k].light_angles]
        raise PipelineError(
            f"{f.path}: the light found on the mirrored ball is {dev[k]:.1f} deg from frames.csv's "
            f"angles (theta_l {ps[k].theta_l:g}, phi_l {ps[k].phi_l:g} deg); a ball of radius "
            f"{radius:.0f} px locates it to about {prec[k]:.1f} deg, so more than {limit[k]:.0f} "
            f"deg means wrong angles in frames.csv, a lamp that moved or a wrong ball mask "
            f"({bad.size} of {len(ps)} lights are that far) {hint('lights')}"
        )
    return Lights(L, nominal, "mirrored ball", dev.tolist(), prec.tolist())
