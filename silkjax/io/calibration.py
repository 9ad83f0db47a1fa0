"""Save and load :class:`silkjax.spectral.SpectralCalibration` as versioned JSON.

Schema ``silkjax.calibration/1``::

    {"schema": "silkjax.calibration/1", "bands": [...], "degree": 1,
     "wavelengths_nm": [400, ..., 700], "mean": [61], "basis": [[N] x 61], "weights": [[N] x F],
     "noise_std": [B], "ridge": float, "ridge_grid": [R], "loo": {"rmse", "gfc", "delta_e00",
     "rmse_noisy", "table": [[R] x N]}, "created_by": "silkjax x.y"}
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from silkjax.colorimetry import WAVELENGTHS
from silkjax.io.errors import DataError, refuse_overwrite
from silkjax.io.spectra import KNOWN_BANDS
from silkjax.io.text import read_text

SCHEMA = "silkjax.calibration/1"

__all__ = ["SCHEMA", "save_calibration", "load_calibration"]


def _list(a) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


def save_calibration(path: str | os.PathLike, cal, *, force: bool = False) -> None:
    """Write `cal` to `path` as JSON (atomically). Refuses to overwrite unless `force`, and
    refuses (``ValueError``, nothing written) a calibration holding non-finite values."""
    from silkjax import __version__

    path = os.fspath(path)
    refuse_overwrite(path, force)
    for key in ("mean", "basis", "weights", "noise_std", "ridge", "loo_rmse", "loo_delta_e"):
        if not np.all(np.isfinite(np.asarray(getattr(cal, key), np.float64))):
            raise ValueError(
                f"{path}: the calibration's {key!r} holds non-finite values (the chart data are "
                "ill-conditioned: check the responses and reference for outliers); nothing written"
            )
    doc = {
        "schema": SCHEMA,
        "bands": list(cal.bands),
        "degree": int(cal.degree),
        "wavelengths_nm": _list(WAVELENGTHS),
        "mean": _list(cal.mean),
        "basis": _list(cal.basis),
        "weights": _list(cal.weights),
        "noise_std": _list(cal.noise_std),
        "ridge": float(cal.ridge),
        "ridge_grid": _list(cal.ridge_grid),
        "loo": {
            "rmse": float(cal.loo_rmse),
            "gfc": float(cal.loo_gfc),
            "delta_e00": float(cal.loo_delta_e),
            "rmse_noisy": float(cal.loo_rmse_noisy),
            "table": _list(cal.loo_table),
        },
        "created_by": f"silkjax {__version__}",
    }
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _array(path, doc, key, shape, *, finite=True) -> np.ndarray:
    if key not in doc:
        raise DataError(path, f"field {key!r} is missing")
    try:
        a = np.asarray(doc[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(path, f"field {key!r} is not a numeric array") from None
    if len(shape) != a.ndim or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise DataError(path, f"field {key!r} has shape {a.shape}, expected {want}")
    if finite and not np.all(np.isfinite(a)):
        raise DataError(path, f"field {key!r} holds non-finite values")
    return a


def load_calibration(path: str | os.PathLike, *, dtype=None):
    """Read a calibration JSON written by :func:`save_calibration`; validates schema and shapes."""
    import jax.numpy as jnp

    from silkjax.spectral import SpectralCalibration, features

    path = os.fspath(path)
    try:
        doc = json.loads(read_text(path, "calibration JSON"))
    except json.JSONDecodeError as e:
        raise DataError(path, f"not valid JSON ({e.msg})", line=e.lineno) from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else None
        raise DataError(path, f"schema is {got!r}, expected {SCHEMA!r}")
    bands = doc.get("bands")
    if not isinstance(bands, list) or not bands or not all(isinstance(b, str) for b in bands):
        raise DataError(path, "field 'bands' must be a non-empty list of band names")
    unknown = [b for b in bands if b not in KNOWN_BANDS]
    twice = sorted({b for b in bands if bands.count(b) > 1})
    if unknown or twice:
        raise DataError(
            path,
            f"field 'bands' = {bands}: "
            + (f"unknown {unknown}" if unknown else f"{twice} given twice")
            + f"; silkjax's bands are {', '.join(KNOWN_BANDS)}, each once",
        )
    degree = doc.get("degree")
    if isinstance(degree, bool) or degree not in (1, 2):
        raise DataError(path, f"field 'degree' = {degree!r}, must be 1 or 2")
    wl = _array(path, doc, "wavelengths_nm", (61,))
    if not np.allclose(wl, WAVELENGTHS):
        raise DataError(path, "field 'wavelengths_nm' is not the 400–700 nm / 5 nm grid")
    B = len(bands)
    F = features(np.zeros((1, B)), degree).shape[-1]
    mean = _array(path, doc, "mean", (61,))
    basis = _array(path, doc, "basis", (61, None))
    N = basis.shape[1]
    if N < 1:
        raise DataError(path, "field 'basis' has no basis vectors: shape (61, 0)")
    weights = _array(path, doc, "weights", (F, N))
    noise = _array(path, doc, "noise_std", (B,))
    ridge = doc.get("ridge")
    if (
        isinstance(ridge, bool)
        or not isinstance(ridge, (int, float))
        or not (math.isfinite(ridge) and ridge >= 0)
    ):
        raise DataError(path, f"field 'ridge' = {ridge!r}, must be a finite number >= 0")
    loo = doc.get("loo")
    if not isinstance(loo, dict):
        raise DataError(path, "field 'loo' (the leave-one-out metrics) is missing")
    for key in ("rmse", "gfc", "delta_e00", "rmse_noisy"):
        v = loo.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DataError(path, f"field 'loo.{key}' = {v!r}: missing or not a finite number")
    grid = _array(path, doc, "ridge_grid", (None,))
    table = _array(path, loo, "table", (None, grid.size))
    dt = dtype or jnp.asarray(0.0).dtype
    f = lambda x: jnp.asarray(x, dt)  # noqa: E731
    return SpectralCalibration(
        mean=f(mean),
        basis=f(basis),
        weights=f(weights),
        noise_std=f(noise),
        ridge=f(ridge),
        loo_rmse=f(loo["rmse"]),
        loo_gfc=f(loo["gfc"]),
        loo_delta_e=f(loo["delta_e00"]),
        loo_rmse_noisy=f(loo["rmse_noisy"]),
        loo_table=f(table),
        ridge_grid=f(grid),
        bands=tuple(bands),
        degree=int(degree),
    )
