"""Anisotropic GGX lobe along a per-pixel fibre direction (silk's sheen is anisotropic).

The fibre direction ``t_f = cos ψ t + sin ψ b`` is the frame's reference tangent (the image x
axis projected into the tangent plane) turned by the fitted angle ψ ∈ [0, π) about the normal.
A cylindrical fibre reflects into a cone about its axis, so the facet normals spread *across* the
fibre: the GGX widths are α along the fibre and ``e α`` across it (`elongation` e ∈ [1, 30]; e = 1
is isotropic and leaves ψ undetermined). ``ρ_b = d_b cos θi + k_b π F D_aniso G₂ / (4 cos θr)``
with anisotropic Smith G₂ and the dielectric Fresnel factor at n = 1.55. Reciprocal;
energy-conserving for ``d_b + k_b ≤ 1``.

References: Walter et al., EGSR 2007; E. Heitz, "Understanding the masking-shadowing function in
microfacet-based BRDFs", JCGT 3(2) 2014 (anisotropic GGX and its Smith term).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from silkjax.models._base import (
    Frame,
    Model,
    Param,
    dielectric_fresnel,
    ggx_aniso_d,
    lambert,
    microfacet_factor,
    reflectance_factor,
    smith_ggx_aniso_g1,
)
from silkjax.models.microfacet import ALPHA, SPECULAR
from silkjax.models.paper import DIFFUSE, REFRACTIVE_INDEX

FIBRE_ANGLE = Param(
    "fibre_angle", 0.0, math.pi, "rad", "ψ, fibre direction from the image x axis (mod π)",
    (0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4), transform="angle",
)  # fmt: skip


def aniso_lobe(frame: Frame, alpha, elongation, psi):
    f = frame.rotated(psi)
    ci, cr, ch, cd, lit = microfacet_factor(f)
    h = f.half
    ax, ay = alpha, alpha * elongation
    comp = lambda w: (w @ f.t, w @ f.b, w @ f.n)
    D = ggx_aniso_d(*comp(h), ax, ay)
    g = smith_ggx_aniso_g1(*comp(f.l), ax, ay) * smith_ggx_aniso_g1(*comp(f.v), ax, ay)
    return reflectance_factor(dielectric_fresnel(cd, REFRACTIVE_INDEX) * D * g, cr, lit)


def _evaluate(theta, frame: Frame):
    return jnp.stack([lambert(frame), aniso_lobe(frame, theta[0], theta[1], theta[2])], axis=-1)


ANISOTROPIC = Model(
    "anisotropic",
    "anisotropic GGX along a fitted per-pixel fibre direction, Smith G, per-band weight",
    (DIFFUSE, SPECULAR),
    (
        ALPHA,
        Param("elongation", 1.0, 30.0, "1", "e, lobe width across / along the fibre", (1.5, 4.0, 10.0)),
        FIBRE_ANGLE,
    ),
    _evaluate,
    albedo_terms=("diffuse", "specular"),
    anisotropic=True,
    references="Walter et al., EGSR 2007; Heitz, JCGT 3(2) 2014",
)  # fmt: skip
