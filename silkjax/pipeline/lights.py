"""The lights stage: photometric-stereo light directions from the mirrored ball."""

from __future__ import annotations

from dataclasses import dataclass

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
    """

    lights: np.ndarray
    nominal: np.ndarray
    source: str
    deviation_deg: list[float]


def calibrate_lights(cap, reader: FrameReader, *, mask: np.ndarray | None = None) -> Lights:
    """Light directions of the photometric-stereo frames: from the mirrored ball, else nominal.
    `mask` is the ball's mask ``(H, W)`` bool when already read (it is read otherwise)."""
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
    rows = np.flatnonzero(m.any(axis=1))
    cols = np.flatnonzero(m.any(axis=0))
    y0, y1 = int(rows[0]), int(rows[-1]) + 1
    x0, x1 = max(0, int(cols[0]) - 2), min(m.shape[1], int(cols[-1]) + 3)
    # only the ball's bounding box, in grey: bounded memory for large frames
    imgs = np.stack([reader.raw(balls[f.light_angles], y0, y1)[:, x0:x1].mean(axis=2) for f in ps])
    L = photometric.lights_from_ball(imgs, m[y0:y1, x0:x1])
    dev = np.degrees(np.arccos(np.clip(np.sum(L * nominal, axis=1), -1, 1)))
    return Lights(L, nominal, "mirrored ball", dev.tolist())
