"""The calibrate stage: spectral estimation calibrated on the colour chart."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from silkjax.pipeline.checks import hint
from silkjax.pipeline.errors import PipelineError
from silkjax.pipeline.frames import FrameReader

LOO_MAX = 10.0
"""A chart calibration whose leave-one-out mean ΔE00 exceeds this did not see the chart's
patches (corners on the wrong area, or a reference of another chart)."""
CHART_LEVEL = (0.5, 2.0)
"""The chart's patches, white-normalised, must read within this factor of their reference
spectra's mean (median over the patches): outside it the white level is wrong."""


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


def _row_bands(regions) -> list[tuple[int, int, list[int]]]:
    """Row bands ``(a, b, patches)`` covering the pixel rows of every patch that has pixels:
    each patch's rows lie in one band; overlapping or touching ranges share a band."""
    spans = sorted(
        (int(ys.min()), int(ys.max()) + 1, k) for k, (ys, _) in enumerate(regions) if ys.size
    )
    bands: list[list] = []
    for a, b, k in spans:
        if bands and a <= bands[-1][1]:
            bands[-1][1] = max(bands[-1][1], b)
            bands[-1][2].append(k)
        else:
            bands.append([a, b, [k]])
    return [(a, b, ks) for a, b, ks in bands]


def calibrate_chart(
    cap, reader: FrameReader, *, reference=None, accept: frozenset[str] = frozenset()
) -> ChartCalibration:
    """The spectral calibration and what it was computed from. `reference` is the chart
    reference table already read (:class:`silkjax.pipeline.checks.Preflight`)."""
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
    ref = reference if reference is not None else read_spectra(spec.reference)
    if spec.source == "responses":
        resp = read_responses_csv(spec.responses, cap.bands)
        names, C, R = match_patches(resp, ref)
        noise = None
    else:
        corners = np.asarray(spec.corners, float)
        y0 = max(0, int(math.floor(corners[:, 1].min())) - 1)
        y1 = min(cap.height, int(math.ceil(corners[:, 1].max())) + 2)
        local = corners - np.array([0.0, y0])  # the rows y0:y1 as the image of the patches
        try:
            regions = chart.patch_pixels(
                local, spec.rows, spec.cols, (y1 - y0, cap.width), _name="extract_patches"
            )
        except ValueError as e:
            raise PipelineError(f"{os.path.join(cap.root, 'capture.toml')}: [chart] {e}") from None
        # only the rows the patches' central parts cover are read and corrected (about half of
        # the chart's), band by band; every step is per pixel, so the values are those of the
        # whole chart's rows
        vals = [np.zeros((0, 3 * len(cap.shots))) for _ in regions]  # empty: patch_stats says
        for a, b, ks in _row_bands(regions):
            imgs = []
            for shot in cap.shots:
                f = cap.of("chart", shot)[0]
                lv = reader.white_level(shot, y0 + a, y0 + b)
                v, ok = reader.corrected(f, y0 + a, y0 + b, lv)
                v = v / max(math.cos(math.radians(f.theta_l)), 1e-6)
                imgs.append(np.where(ok, v, np.nan))
            img = np.nan_to_num(np.concatenate(imgs, axis=2), nan=-1.0, copy=False)
            for k in ks:
                ys, xs = regions[k]
                vals[k] = img[ys - a, xs].astype(np.float64)
        try:
            stats = chart.patch_stats(vals, spec.cols)
        except ValueError as e:
            raise PipelineError(f"{os.path.join(cap.root, 'capture.toml')}: [chart] {e}") from None
        sat_patch = [k for k in range(spec.rows * spec.cols) if np.any(stats.means[k] < 0)]
        if sat_patch:
            files = ", ".join(cap.of("chart", s)[0].file for s in cap.shots)
            raw = [reader.raw(cap.of("chart", s)[0], y0, y1) for s in cap.shots]
            if any(np.any(r >= cap.saturation) for r in raw):
                raise PipelineError(
                    f"chart frames {files}: patch(es) {sat_patch} are saturated; shoot the chart "
                    "with a shorter exposure"
                )
            raise PipelineError(
                f"chart frames {files}: patch(es) {sat_patch} have no usable pixels (the white "
                "reference gives no level there: a masked or dark white frame)"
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
        ratio = float(np.median(C.mean(axis=1) / np.maximum(R.mean(axis=1), 1e-3)))
        lo, hi = CHART_LEVEL
        if not lo <= ratio <= hi and "white-level" not in accept:
            whites = ", ".join(w.file for w in cap.of("white"))
            why = "darker" if ratio > hi else "brighter"
            raise PipelineError(
                f"white reference {whites}: {why} than its expected level: the chart's patches "
                f"read {ratio:.2f} times their reference reflectances in {spec.reference} "
                f"(check the white frames' exposure_s and [white] reflectance) "
                + hint("white-level")
            )
    cal = spectral.calibrate(
        jnp.asarray(C, jnp.float32),
        jnp.asarray(R, jnp.float32),
        noise_std=None if noise is None else jnp.asarray(noise, jnp.float32),
        bands=tuple(cap.bands),
    )
    loo = float(cal.loo_delta_e)
    if not loo <= LOO_MAX and "chart" not in accept:
        where = (
            spec.responses if spec.source == "responses" else f"{cap.root}/capture.toml: [chart]"
        )
        raise PipelineError(
            f"{where}: the chart calibration's leave-one-out mean dE00 is {loo:.1f} (a chart "
            f"gives 1 to 5, at most {LOO_MAX:g}): the corners miss the patches or the "
            "reference spectra are of another chart " + hint("chart")
        )
    est = np.asarray(spectral.estimate(cal, jnp.asarray(C, jnp.float32)))
    return ChartCalibration(cal, ChartPatches(list(names), np.asarray(C), np.asarray(R), est))
