"""Cloth: a GGX specular lobe plus the Estevez–Kulla "Charlie" sheen lobe, both per band.

``ρ_b = d_b cos θi + k_b L_GGX(α) + s_b π D_C(r) V cos θi`` with the sheen distribution
``D_C = (2 + 1/r) sin^{1/r}φ / (2π)`` (microfibres standing off the surface: it peaks at grazing
half vectors, giving the rim and retro-reflection of cloth) and the visibility
``V = 1/(4 (cos θi + cos θr − cos θi cos θr))`` (Neubelt and Pettineo). Reciprocal;
energy-conserving for ``d_b + k_b + s_b ≤ 1``.

References: A. C. Estevez and C. Kulla, "Production friendly microfacet sheen BRDF", SIGGRAPH
2017 talk; D. Neubelt and M. Pettineo, "Crafting a next-gen material pipeline for The Order:
1886", SIGGRAPH 2013 course.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from silkjax.models._base import Frame, Model, Param, Term, charlie_d, lambert, microfacet_factor
from silkjax.models.microfacet import ALPHA, SPECULAR, ggx_lobe
from silkjax.models.paper import DIFFUSE


def charlie_lobe(frame: Frame, r):
    """``π D_C V cos θi`` (0 unless lit)."""
    ci, cr, ch, cd, lit = microfacet_factor(frame)
    ci_, cr_ = jnp.where(lit, ci, 1.0), jnp.where(lit, cr, 1.0)
    vis = 1.0 / (4.0 * (ci_ + cr_ - ci_ * cr_))
    return jnp.where(lit, math.pi * charlie_d(ch, r) * vis * ci_, 0.0)


def _evaluate(theta, frame: Frame):
    a, r = theta[0], theta[1]
    return jnp.stack([lambert(frame), ggx_lobe(frame, a), charlie_lobe(frame, r)], axis=-1)


SHEEN = Model(
    "sheen",
    "GGX specular + Estevez–Kulla Charlie sheen, per-band weights (cloth)",
    (DIFFUSE, SPECULAR, Term("sheen", True, 0.0, 1.0, "1", "s_b, sheen weight per band")),
    (ALPHA, Param("sheen_roughness", 0.05, 1.0, "1", "r, Charlie sheen roughness", (0.2, 0.5, 0.9))),
    _evaluate,
    albedo_terms=("diffuse", "specular", "sheen"),
    references="Estevez and Kulla, SIGGRAPH 2017; Neubelt and Pettineo, SIGGRAPH 2013",
)  # fmt: skip
