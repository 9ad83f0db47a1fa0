"""Microfacet lobes with Smith shadowing-masking: Beckmann, GGX / Trowbridge–Reitz and the
generalised Trowbridge–Reitz (GTR) distribution, a coloured (per-band) specular weight and the
dielectric Fresnel factor at n = 1.55 (``"beckmann"``, ``"ggx"``, ``"gtr"``); ``"ggx_ior"`` also
fits the refractive index n.

``ρ_b = d_b cos θi + k_b π F D G₂ / (4 cos θr)``, i.e. ``f = d_b/π + k_b F D G₂/(4 cosθi cosθr)``,
with ``G₂ = G₁(L) G₁(V)`` (separable Smith). Reciprocal; energy-conserving for
``d_b + k_b ≤ 1`` (D normalised, F ≤ 1, G ≤ 1). GTR uses GGX's Smith term (exact only at γ = 2).

References: P. Beckmann and A. Spizzichino (1963); T. S. Trowbridge and K. P. Reitz, JOSA 65
(1975); B. Walter, S. Marschner, H. Li, K. Torrance, "Microfacet models for refraction through
rough surfaces", EGSR 2007; B. Burley, "Physically-based shading at Disney", SIGGRAPH course 2012.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from silkjax.models._base import (
    Frame,
    Model,
    Param,
    Term,
    beckmann_d,
    dielectric_fresnel,
    ggx_d,
    gtr_d,
    lambert,
    microfacet_factor,
    reflectance_factor,
    smith_beckmann_g1,
    smith_ggx_g1,
)
from silkjax.models.paper import DIFFUSE, REFRACTIVE_INDEX

ALPHA = Param(
    "roughness", 0.005, 1.0, "1", "α, slope RMS (Beckmann) / GGX width",
    tuple(float(v) for v in np.geomspace(0.02, 0.8, 10)),
)  # fmt: skip
SPECULAR = Term("specular", True, 0.0, 1.0, "1", "k_b, specular weight per band")


def ggx_lobe(frame: Frame, alpha, n=REFRACTIVE_INDEX, fresnel=True):
    """``π F D G₂ / (4 cos θr)`` of the GGX distribution (0 unless lit)."""
    ci, cr, ch, cd, lit = microfacet_factor(frame)
    g = smith_ggx_g1(ci, alpha) * smith_ggx_g1(cr, alpha)
    F = dielectric_fresnel(cd, n) if fresnel else 1.0
    return reflectance_factor(F * ggx_d(ch, alpha) * g, cr, lit)


def _beckmann(theta, frame: Frame):
    a = theta[0]
    ci, cr, ch, cd, lit = microfacet_factor(frame)
    g = smith_beckmann_g1(ci, a) * smith_beckmann_g1(cr, a)
    spec = reflectance_factor(
        dielectric_fresnel(cd, REFRACTIVE_INDEX) * beckmann_d(ch, a) * g, cr, lit
    )
    return jnp.stack([lambert(frame), spec], axis=-1)


def _ggx(theta, frame: Frame):
    return jnp.stack([lambert(frame), ggx_lobe(frame, theta[0])], axis=-1)


def _ggx_ior(theta, frame: Frame):
    return jnp.stack([lambert(frame), ggx_lobe(frame, theta[0], theta[1])], axis=-1)


def _gtr(theta, frame: Frame):
    a, gamma = theta[0], theta[1]
    ci, cr, ch, cd, lit = microfacet_factor(frame)
    g = smith_ggx_g1(ci, a) * smith_ggx_g1(cr, a)
    F = dielectric_fresnel(cd, REFRACTIVE_INDEX)
    return jnp.stack([lambert(frame), reflectance_factor(F * gtr_d(ch, a, gamma) * g, cr, lit)], -1)


_REFS = "Walter et al., EGSR 2007; Burley, SIGGRAPH 2012 course"
BECKMANN = Model(
    "beckmann", "Beckmann D, Smith G, Fresnel n = 1.55, per-band specular weight",
    (DIFFUSE, SPECULAR), (ALPHA,), _beckmann, albedo_terms=("diffuse", "specular"), references=_REFS,
)  # fmt: skip
GGX = Model(
    "ggx", "GGX (Trowbridge–Reitz) D, Smith G, Fresnel n = 1.55, per-band specular weight",
    (DIFFUSE, SPECULAR), (ALPHA,), _ggx, albedo_terms=("diffuse", "specular"), references=_REFS,
)  # fmt: skip
GGX_IOR = Model(
    "ggx_ior", "GGX D, Smith G, fitted refractive index n, per-band specular weight",
    (DIFFUSE, SPECULAR),
    (ALPHA, Param("refractive_index", 1.05, 3.0, "1", "n of the dielectric Fresnel factor", (1.2, 1.55, 2.2))),
    _ggx_ior, albedo_terms=("diffuse", "specular"), references=_REFS,
)  # fmt: skip
GTR = Model(
    "gtr", "generalised Trowbridge–Reitz D (tail exponent γ), Smith G (GGX), Fresnel n = 1.55",
    (DIFFUSE, SPECULAR),
    (
        Param("roughness", 0.005, 0.95, "1", "α, GTR width", tuple(float(v) for v in np.geomspace(0.02, 0.8, 8))),
        Param("tail", 1.2, 6.0, "1", "γ, tail exponent (2 = GGX; larger: lighter tails)", (1.5, 2.0, 3.5)),
    ),
    _gtr, albedo_terms=("diffuse", "specular"), references=_REFS,
)  # fmt: skip
