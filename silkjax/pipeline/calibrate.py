"""The calibrate stage: spectral estimation calibrated on the colour chart."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from silkjax.pipeline.errors import PipelineError
from silkjax.pipeline.frames import FrameReader


@dataclass
class ChartPatches:
    """What a calibration was computed from (for the report).

    **Fields:**

    - `names`: patch names, ``(C,)``.
    - `responses`: band values per patch ``(C, B)`` (reflectance factors).
    - `reference`: reference spectra ``(C, W)``.
    - `estimated`: spectra estimated from `responses` ``(C, W)``.
    """

    names: list[str]
    responses: np.ndarray
    reference: np.ndarray
    estimated: np.ndarray


@dataclass
class ChartCalibration:
    """Result of :func:`calibrate_chart`: the calibration (a
    :class:`silkjax.spectral.SpectralCalibration`) and its chart data (``None`` when it was
    loaded from a file)."""

    calibration: object
    chart: ChartPatches | None


def calibrate_chart(cap, reader: FrameReader) -> ChartCalibration:
    """The spectral calibration and what it was computed from."""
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
        return ChartCalibration(cal, None)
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
    return ChartCalibration(cal, ChartPatches(list(names), np.asarray(C), np.asarray(R), est))
