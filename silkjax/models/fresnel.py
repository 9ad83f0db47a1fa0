"""GGX lobe with a fitted, coloured Fresnel factor: F0 per band and a fitted grazing exponent.

``ρ_b = d_b cos θi + (a_b (1 − s) + g_b s) π D G₂ / (4 cos θr)``, ``s = (1 − cos θH)^p``: the
generalised Schlick factor ``F_b = F0_b + (1 − F0_b) s`` times a specular weight ``k_b``, written as
two linear terms, ``a_b = k_b F0_b`` (`specular_f0`) and ``g_b = k_b`` (`specular_grazing`, the
weight at grazing incidence), so ``F0_b = a_b / g_b`` (when ``a_b ≤ g_b``). p = 5 is Schlick's
approximation; p is fitted in [1, 10] (how fast the sheen rises towards grazing). D is GGX with
Smith G₂. Reciprocal; energy-conserving for ``d_b + max(a_b, g_b) ≤ 1``.

References: C. Schlick, "An inexpensive BRDF model for physically-based rendering",
Computer Graphics Forum 13 (1994); Walter et al., EGSR 2007.
"""

from __future__ import annotations

import jax.numpy as jnp

from silkjax.models._base import (
    Frame,
    Model,
    Param,
    Term,
    ggx_d,
    lambert,
    microfacet_factor,
    reflectance_factor,
    schlick_weight,
    smith_ggx_g1,
)
from silkjax.models.microfacet import ALPHA
from silkjax.models.paper import DIFFUSE


def _evaluate(theta, frame: Frame):
    a, p = theta[0], theta[1]
    ci, cr, ch, cd, lit = microfacet_factor(frame)
    lobe = reflectance_factor(ggx_d(ch, a) * smith_ggx_g1(ci, a) * smith_ggx_g1(cr, a), cr, lit)
    s = schlick_weight(cd, p)
    return jnp.stack([lambert(frame), (1.0 - s) * lobe, s * lobe], axis=-1)


GGX_FRESNEL = Model(
    "ggx_fresnel",
    "GGX D, Smith G, per-band Schlick Fresnel (F0 and grazing weight per band, fitted exponent)",
    (
        DIFFUSE,
        Term("specular_f0", True, 0.0, 1.0, "1", "a_b = k_b F0_b, specular weight at normal incidence"),
        Term("specular_grazing", True, 0.0, 1.0, "1", "g_b = k_b, specular weight at grazing incidence"),
    ),
    (ALPHA, Param("fresnel_exponent", 1.0, 10.0, "1", "p of (1 − cos θH)^p (5: Schlick)", (2.0, 5.0))),
    _evaluate,
    albedo_terms=("diffuse", "specular_grazing"),
    references="Schlick, CGF 13 (1994); Walter et al., EGSR 2007",
)  # fmt: skip
