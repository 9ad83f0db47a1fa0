"""Synthetic pixels of any model of the family with known truth (tests, benchmarks).

:func:`draw` gives per-pixel parameters drawn uniformly in ranges where each model's parameters
are determined by ~32 well-spread configurations (:data:`TRUTH_RANGES`; a highlight always
present); :func:`observe` renders them with relative (shot-like) Gaussian noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from silkjax.models._base import Model
from silkjax.models._fit import _rho
from silkjax.models._solver import join, transformed

__all__ = ["TRUTH_RANGES", "draw", "observe"]

TRUTH_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "paper": {"diffuse": (0.05, 0.9), "specular": (0.1, 1.0), "roughness": (0.05, 0.5)},
    "paper_per_band": {"diffuse": (0.05, 0.9), "specular": (0.1, 1.0), "roughness": (0.05, 0.5)},
    "beckmann": {"diffuse": (0.05, 0.6), "specular": (0.1, 0.4), "roughness": (0.05, 0.5)},
    "ggx": {"diffuse": (0.05, 0.6), "specular": (0.1, 0.4), "roughness": (0.05, 0.5)},
    "ggx_ior": {
        "diffuse": (0.05, 0.6),
        "specular": (0.1, 0.4),
        "roughness": (0.05, 0.3),
        "refractive_index": (1.3, 2.0),
    },  # fmt: skip
    "gtr": {
        "diffuse": (0.05, 0.6),
        "specular": (0.1, 0.4),
        "roughness": (0.05, 0.3),
        "tail": (1.5, 3.0),
    },  # fmt: skip
    "ggx_fresnel": {
        "diffuse": (0.05, 0.6),
        "specular_f0": (0.02, 0.1),
        "specular_grazing": (0.3, 0.8),
        "roughness": (0.05, 0.3),
        "fresnel_exponent": (1.5, 3.0),
    },  # fmt: skip
    "ggx2": {
        "diffuse": (0.05, 0.5),
        "specular": (0.1, 0.3),
        "specular2": (0.1, 0.3),
        "roughness": (0.04, 0.1),
        "roughness_ratio": (2.5, 4.0),
    },  # fmt: skip
    "sheen": {
        "diffuse": (0.05, 0.5),
        "specular": (0.1, 0.3),
        "sheen": (0.2, 0.4),
        "roughness": (0.05, 0.3),
        "sheen_roughness": (0.3, 0.8),
    },  # fmt: skip
    "anisotropic": {
        "diffuse": (0.05, 0.6),
        "specular": (0.1, 0.4),
        "roughness": (0.05, 0.2),
        "elongation": (2.0, 5.0),
        "fibre_angle": (0.0, np.pi),
    },  # fmt: skip
    "ggx_plane": {
        "diffuse": (0.05, 0.6),
        "specular": (0.1, 0.4),
        "roughness": (0.05, 0.2),
        "plane_elongation": (1.2, 2.0),
        "refractive_index": (1.3, 2.0),
    },  # fmt: skip
}


def draw(model: Model, num_pixels: int, num_bands: int, *, seed: int = 0):
    """Truth parameters ``{name: (P, B) or (P,)}`` and the state ``(P, k)`` the fit uses."""
    rng = np.random.default_rng(seed)
    rng_of = TRUTH_RANGES.get(model.name, {})
    P, B = num_pixels, num_bands
    truth = {}
    for t in model.terms:
        lo, hi = rng_of.get(t.name, (0.1, 0.3))
        truth[t.name] = rng.uniform(lo, hi, (P, B) if t.per_band else (P,))
    for p in model.params:
        lo, hi = rng_of.get(p.name, (p.grid[0], p.grid[-1]))
        truth[p.name] = rng.uniform(lo, hi, P)
    u = np.stack([np.log(truth[model.terms[k].name]) for k in model.band_terms], -1)
    sw = np.stack([np.log(truth[model.terms[k].name]) for k in model.shared_terms], -1) if model.shared_terms else np.zeros((P, 0))  # fmt: skip
    th = transformed(model, np.stack([truth[p.name] for p in model.params], -1))
    return truth, np.asarray(join(jnp.asarray(u), jnp.asarray(sw), jnp.asarray(th)))


def observe(
    model: Model,
    state,
    lights,
    views,
    normals,
    *,
    noise: float = 0.01,
    seed: int = 1,
    dtype=np.float32,
) -> np.ndarray:
    """Observations ``(P, J, B)`` of states ``(P, k)`` (from :func:`draw`) under ``(J, 3)``
    lights/views and ``(P, 3)`` normals, with Gaussian noise of standard deviation ``noise · ρ``."""
    x = jnp.asarray(state, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    P = x.shape[0]
    L = jnp.broadcast_to(jnp.asarray(lights, x.dtype), (P,) + np.shape(lights)[-2:])
    V = jnp.broadcast_to(jnp.asarray(views, x.dtype), (P,) + np.shape(views)[-2:])
    nl, nw = len(model.band_terms), len(model.shared_terms)
    B = (x.shape[1] - nw - len(model.params)) // nl
    rho = np.asarray(_rho(model, x, jnp.asarray(normals, x.dtype), L, V, B, False), np.float64)
    rng = np.random.default_rng(seed)
    return (rho * (1.0 + noise * rng.standard_normal(rho.shape))).astype(dtype)
