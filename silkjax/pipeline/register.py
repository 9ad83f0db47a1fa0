"""The register stage: the comb shot's offset from the open shot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Registration:
    """**Fields:** `shifts` per sample view ``(J, 2)`` (dy, dx pixels), their `median` ``(2,)``,
    and whether the fit translates the comb shots by it (`aligned`, set by the run from
    :attr:`silkjax.pipeline.settings.FitSettings.align`)."""

    shifts: np.ndarray
    median: np.ndarray
    aligned: bool = False


def register(cap, crops: dict) -> Registration:
    """Shift of the comb shot relative to the open shot, per sample view (upsampled
    cross-correlation of the scan's central crops)."""
    import jax.numpy as jnp

    from silkjax import preprocess

    if "comb" not in cap.shots:
        return Registration(np.zeros((0, 2)), np.zeros(2))
    shifts = []
    for g in cap.sample_geometries():
        a, b = crops[g["open"].path], crops[g["comb"].path]
        shifts.append(np.asarray(preprocess.estimate_shift(jnp.asarray(a), jnp.asarray(b))))
    s = np.asarray(shifts, np.float64)
    return Registration(s, np.median(s, axis=0))
