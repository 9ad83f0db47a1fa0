"""Two GGX lobes (a sharp and a wide one), each with a per-band weight, Smith G and the
dielectric Fresnel factor at n = 1.55.

``ρ_b = d_b cos θi + k_b L(α) + k2_b L(r α)``, ``L(α) = π F D_GGX(α) G₂ / (4 cos θr)``; the second
lobe is `roughness_ratio` r ∈ [1.5, 20] times wider, so the lobes cannot swap. Reciprocal;
energy-conserving for ``d_b + k_b + k2_b ≤ 1``.

References: Walter et al., EGSR 2007; e.g. A. Ngan, F. Durand, W. Matusik, "Experimental analysis
of BRDF models", EGSR 2005 (two-lobe fits of measured materials).
"""

from __future__ import annotations

import jax.numpy as jnp

from silkjax.models._base import Frame, Model, Param, Term, lambert
from silkjax.models.microfacet import ALPHA, SPECULAR, ggx_lobe
from silkjax.models.paper import DIFFUSE


def _evaluate(theta, frame: Frame):
    a, r = theta[0], theta[1]
    return jnp.stack([lambert(frame), ggx_lobe(frame, a), ggx_lobe(frame, a * r)], axis=-1)


GGX2 = Model(
    "ggx2",
    "two GGX lobes (sharp + wide), per-band weights, Smith G, Fresnel n = 1.55",
    (DIFFUSE, SPECULAR, Term("specular2", True, 0.0, 1.0, "1", "k2_b, weight of the wide lobe")),
    (ALPHA, Param("roughness_ratio", 1.5, 20.0, "1", "r, width of the wide lobe / the sharp one", (2.0, 4.0, 8.0))),
    _evaluate,
    albedo_terms=("diffuse", "specular", "specular2"),
    references="Walter et al., EGSR 2007; Ngan et al., EGSR 2005",
)  # fmt: skip
