"""Read the maps written by ``silkjax fit`` (``maps.json`` and the EXR files it lists)."""

from __future__ import annotations

import json
import os

import numpy as np

from silkjax.io.errors import DataError
from silkjax.io.images import read_image

__all__ = ["read_maps"]


def read_maps(folder: str | os.PathLike) -> dict:
    """The maps of a fit folder as NumPy arrays: ``coefficients`` ``(H, W, N)``, ``mean``
    ``(61,)``, ``basis`` ``(61, N)``, ``beta``, ``mu``, ``n`` ``(H, W)`` (β averaged over bands
    for a per-band fit), ``normals`` ``(H, W, 3)``, ``valid`` ``(H, W)`` bool, and
    ``distribution``, ``illuminant`` (the dataset's) from ``maps.json``; for a fit through the
    model family (``--model``), also ``model_maps``: ``models`` (the candidates' names),
    ``model`` ``(H, W)`` (index into them), ``channels`` and ``params`` ``(H, W, C)`` of
    ``params.exr``."""
    folder = os.fspath(folder)
    mp = os.path.join(folder, "maps.json")
    if not os.path.isfile(mp):
        raise DataError(folder, "no maps.json: not an output folder of silkjax fit")
    with open(mp) as f:
        doc = json.load(f)
    if doc.get("schema") != "silkjax.maps/1":
        raise DataError(mp, f"schema {doc.get('schema')!r}: this silkjax reads 'silkjax.maps/1'")
    maps = doc["maps"]

    def get(name):
        if name not in maps:
            raise DataError(mp, f"lists no {name}")
        return read_image(os.path.join(folder, name), channels=maps[name]["channels"])

    basis = np.loadtxt(os.path.join(folder, "basis.csv"), delimiter=",", skiprows=1, ndmin=2)
    beta = get("beta.exr")
    out = {
        "coefficients": get("diffuse.exr"),
        "mean": basis[:, 1],
        "basis": basis[:, 2:],
        "beta": beta.mean(axis=2),
        "mu": get("mu.exr")[..., 0],
        "n": get("n.exr")[..., 0],
        "normals": get("normals.exr"),
        "valid": get("valid.exr")[..., 0] > 0.5,
        "distribution": doc.get("distribution", "gaussian"),
        "illuminant": doc.get("illuminant", "D65"),
    }
    if "model.exr" in maps:
        names = doc.get("models")
        if not names:
            raise DataError(mp, "lists model.exr but no 'models'")
        idx = get("model.exr")[..., 0]
        if not np.all(np.isfinite(idx)) or idx.min() < 0 or idx.max() > len(names) - 1:
            raise DataError(
                os.path.join(folder, "model.exr"), f"model index outside 0..{len(names) - 1}"
            )
        out["model_maps"] = {
            "models": list(names),
            "model": np.rint(idx).astype(np.int32),
            "channels": list(maps["params.exr"]["channels"]),
            "params": get("params.exr"),
        }
    if out["basis"].shape[1] != out["coefficients"].shape[2]:
        raise DataError(folder, "basis.csv and diffuse.exr disagree on the number of basis vectors")
    return out
