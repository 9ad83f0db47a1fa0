"""The paper's Torrance–Sparrow model (the reproducible default) and its coloured variant.

``ρ_b = d_b cos θi + β F(n, θH) exp(−(φ/μ)²) G / cos θr`` with the unnormalised Gaussian facet
distribution of the source paper, the V-cavity ``G = min(1, 2(N·H)(N·V)/(V·H), 2(N·H)(N·L)/(V·H))``,
the dielectric Fresnel factor at n = 1.55 and one neutral β per pixel (``"paper"``) or one β per
band (``"paper_per_band"``, for dyed silk's coloured sheen). Reciprocal; not energy-conserving
(D is not normalised, as in the paper), so the energy test does not apply.

References: K. E. Torrance and E. M. Sparrow, JOSA 57 (1967).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from silkjax.geometry import Geometry
from silkjax.models._base import Frame, Model, Param, Term, lambert, microfacet_factor, safe_sqrt
from silkjax.reflectance import specular_geometry

REFRACTIVE_INDEX = 1.55

ROUGHNESS = Param(
    "roughness", 0.005, 1.5, "rad", "μ, width of the Gaussian facet distribution",
    tuple(float(v) for v in np.geomspace(0.02, 1.0, 12)),
)  # fmt: skip
DIFFUSE = Term("diffuse", True, 0.0, 1.0, "reflectance factor", "d_b = α S_b, band diffuse value")


def gaussian_lobe(frame: Frame, mu) -> jnp.ndarray:
    """``F exp(−(φ/μ)²) G / cos θr`` (0 unless lit)."""
    ci, cr, ch, cd, lit = microfacet_factor(frame)
    phi = jnp.arctan2(safe_sqrt(1.0 - jnp.clip(ch, -1.0, 1.0) ** 2), ch)
    s = specular_geometry(Geometry(ci, cr, ch, cd), REFRACTIVE_INDEX, "gaussian")
    return jnp.where(lit, s * jnp.exp(-((phi / mu) ** 2)), 0.0)


def _evaluate(theta, frame: Frame):
    return jnp.stack([lambert(frame), gaussian_lobe(frame, theta[0])], axis=-1)


_SPEC = "β, specular weight (unnormalised Gaussian D, so β·D ≤ β)"
PAPER = Model(
    name="paper",
    description="Torrance–Sparrow: Gaussian D, V-cavity G, Fresnel n = 1.55, neutral β (the paper)",
    terms=(DIFFUSE, Term("specular", False, 0.0, np.inf, "reflectance factor", _SPEC)),
    params=(ROUGHNESS,),
    evaluate=_evaluate,
    physical=False,
    references="K. E. Torrance and E. M. Sparrow, JOSA 57 (1967)",
)
PAPER_PER_BAND = Model(
    name="paper_per_band",
    description="Torrance–Sparrow with one β per band (coloured highlight)",
    terms=(DIFFUSE, Term("specular", True, 0.0, np.inf, "reflectance factor", _SPEC)),
    params=(ROUGHNESS,),
    evaluate=_evaluate,
    physical=False,
    references=PAPER.references,
)
