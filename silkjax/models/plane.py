"""GGX lobe whose width across the plane of incidence differs from its width in it, with a fitted
refractive index (``"ggx_plane"``).

An isotropic BRDF is a function of the Rusinkiewicz angles ``(θh, θd, φd)``; the microfacet lobes
of :mod:`silkjax.models.microfacet` depend on ``φd`` only through Smith G and ``1/(cos θi cos θr)``,
so at a given ``(θh, θd)`` a half vector tilted *in* the plane of incidence (light, view and normal coplanar) and one tilted
*across* it are reflected alike. The measured satins are not: on the held-out rows of
``rgl_textiles.npz`` near the mirror direction, ``log(ρ/cos θi)`` is higher across than in the
plane by +0.37 (blue) and +0.31 (purple), where fitted GGX lobes give +0.02; the felts,
Spectralon, paper (+0.02 to +0.05) and the median MERL material (+0.017) are as GGX predicts,
cardboard +0.08 (benchmarks/README.md). This model fits that ratio: the GGX distribution is
anisotropic in the frame of the plane of incidence, with width α along ``d``, the tangential part
of ``l − v``, and ``e α`` across it (`plane_elongation` e; e = 1 is :data:`~silkjax.models.GGX_IOR`).
``d`` changes sign when light and view swap, so the model stays reciprocal and isotropic (it
turns with the configuration, not with the sample). Where ``|d|`` vanishes (retro-reflection,
both directions along the normal) the quadratic form blends continuously to the isotropic one of
the same determinant, ``α² e``.

``ρ_b = d_b cos θi + k_b π F(n, θd) D G₂ / (4 cos θr)``: D the normalised anisotropic GGX with
inverse squared widths ``A = s/α² + (1 − s)/(α² e)`` along ``d`` and ``B = s/(e α)² + (1 −
s)/(α² e)`` across, ``s = |d|²/(|d|² + 10⁻⁴)``, ``D = √(AB) / (π (A h_d² + B h_e² + h_n²)²)``; G₂
the anisotropic Smith term with the same widths; F the dielectric Fresnel factor at the fitted
n. Reciprocal; energy-conserving for ``d_b + k_b ≤ 1`` (tested by quadrature).

Fitted on the 32 goniometer-like rows alone it reaches held-out logrms 0.105 (satin blue) and
0.083 (satin purple), against ``ggx_ior``'s 0.113 / 0.091, but those rows barely determine e (20
lie in the plane of incidence, the 12 others ≥ 12.5° from the mirror direction): on MERL it
predicts worse than ``ggx_ior`` on most materials, and cross-validation within the rows does not
prefer it, so it is not an ``auto`` candidate (name it in ``model=``).

Where a pixel is one candidate of several, the choice admits it only where its fitting rows can
determine e (:func:`width_determined`): at least :data:`MIN_ACROSS_ROWS` used configurations
near the mirror direction *across* the plane of incidence (:func:`across_plane_rows`) and within
the fitted lobe. The 32 goniometer-like rows have one; elsewhere the candidate is inactive and
the choice among the others is exactly what it is without it. With 12 such rows added to the 32
(``bench_models.py --plan offplane``) the choice among the bench's candidates plus this one
reaches 0.096 (blue) and 0.075 (purple) on 3956 held-out rows, and picks it on 8 of the 100 MERL
materials (MERL mean 0.0827 against 0.0828 without it; benchmarks/README.md).

References: S. Rusinkiewicz, "A new change of variables for efficient BRDF representation", EGWR
1998; Walter et al., EGSR 2007; E. Heitz, JCGT 3(2) 2014 (anisotropic GGX and its Smith term).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from silkjax.models._base import (
    Frame,
    Model,
    Param,
    dielectric_fresnel,
    lambert,
    microfacet_factor,
    reflectance_factor,
)
from silkjax.models.microfacet import ALPHA, SPECULAR
from silkjax.models.paper import DIFFUSE

MIRROR_CONE = 15.0
"""Degrees: the largest θh (half vector from the normal) of a configuration that sees the lobe's
width across the plane of incidence (:func:`across_plane_rows`)."""
ACROSS_TOLERANCE = 30.0
"""Degrees: how far Rusinkiewicz's φd may be from ±90° (the plane of l, v perpendicular to the
plane of n, h) in such a configuration."""
MIN_ACROSS_ROWS = 4
"""Used configurations of :func:`across_plane_rows` within the lobe a pixel needs before model
choice admits ``ggx_plane`` (:func:`width_determined`): one per cross-validation fold of the
default 4."""
LOBE_REACH = 2.0
"""A configuration is within the lobe of roughness α where ``tan θh ≤ LOBE_REACH · α``: there
the isotropic GGX D is at least 1/25 of its peak (:func:`width_determined`)."""

BLEND = 1e-4
"""``|d|²`` at which the plane's frame has half its weight (``|d| = 0.01``: θ ≈ 0.3° from retro)."""

ELONGATION = Param(
    "plane_elongation", 0.5, 3.0, "1",
    "e, lobe width across the plane of incidence / along it (1: isotropic GGX)",
    (0.8, 1.0, 1.3, 1.8),
)  # fmt: skip
REFRACTIVE_INDEX = Param(
    "refractive_index", 1.05, 3.0, "1", "n of the dielectric Fresnel factor", (1.2, 1.55, 2.2)
)


@jax.jit
def across_plane_rows(lights, views, normals):
    """Whether each configuration sees the lobe's width across the plane of incidence near the
    mirror direction: θh ≤ :data:`MIRROR_CONE` and Rusinkiewicz's φd within
    :data:`ACROSS_TOLERANCE` of ±90° (θh ≥ 1°, where φd is defined).

    **Arguments:** `lights`, `views` ``(..., J, 3)`` unit directions away from the surface,
    `normals` ``(..., 3)`` unit normals (broadcast over ``J``).

    **Returns:** ``(..., J)`` bool (JAX array).
    """
    n = jnp.asarray(normals)[..., None, :]
    l, v = jnp.asarray(lights), jnp.asarray(views)
    s = l + v
    h = s / jnp.maximum(jnp.linalg.norm(s, axis=-1, keepdims=True), 1e-12)
    ch = jnp.sum(h * n, axis=-1, keepdims=True)
    t = n - ch * h  # in the plane of n and h, perpendicular to h: |t| = sin θh
    lp = l - jnp.sum(l * h, axis=-1, keepdims=True) * h  # l across h
    tn, ln = jnp.linalg.norm(t, axis=-1), jnp.linalg.norm(lp, axis=-1)
    cos_pd = jnp.abs(jnp.sum(t * lp, axis=-1)) / jnp.maximum(tn * ln, 1e-12)
    lit = (jnp.sum(l * n, -1) > 0) & (jnp.sum(v * n, -1) > 0)
    near = (ch[..., 0] >= math.cos(math.radians(MIRROR_CONE))) & (tn >= math.sin(math.radians(1.0)))  # fmt: skip
    across = cos_pd <= math.sin(math.radians(ACROSS_TOLERANCE))
    return lit & near & across & (ln > 1e-6)


@jax.jit
def width_determined(lights, views, normals, used, roughness=None):
    """Whether a pixel's fitting rows can determine ``ggx_plane``'s width ratio: at least
    :data:`MIN_ACROSS_ROWS` *used* configurations of :func:`across_plane_rows`, and, given the
    lobe's fitted `roughness` α, within the lobe (``tan θh ≤`` :data:`LOBE_REACH` ``· α``).
    Beyond it a row sees only the lobe's tail, whose fall-off the ratio also changes: on the
    sharp MERL metals and plastics (α ≈ 0.01–0.04, rows near the mirror direction at θh ≥ 3°)
    the ratio then runs to its bound and predicts worse (benchmarks/README.md).

    **Arguments:** `lights`, `views` ``(P, J, 3)``, `normals` ``(P, 3)``, `used` ``(P, J)``
    bool, the configurations the fit uses (any band); `roughness` ``(P,)`` or None.

    **Returns:** ``(P,)`` bool (JAX array).
    """
    rows = across_plane_rows(lights, views, normals) & jnp.asarray(used, bool)
    if roughness is not None:
        s = jnp.asarray(lights) + jnp.asarray(views)
        ch = jnp.sum(s * jnp.asarray(normals)[:, None, :], axis=-1)
        sh = jnp.linalg.norm(jnp.cross(s, jnp.asarray(normals)[:, None, :]), axis=-1)
        reach = LOBE_REACH * jnp.asarray(roughness)[:, None]
        rows = rows & (sh <= reach * ch)  # tan θh = sin/cos of the unnormalised half vector
    return jnp.sum(rows, axis=-1) >= MIN_ACROSS_ROWS


def plane_widths(frame: Frame, alpha, elongation):
    """Per observation: the unit tangents along ``d`` (tangential ``l − v``) and across it
    ``(J, 3)`` and the inverse squared widths ``A``, ``B`` ``(J,)`` (see the module docstring)."""
    n = frame.n
    d = frame.l - frame.v
    d = d - (d @ n)[:, None] * n[None]
    q = jnp.sum(d * d, axis=-1)
    ok = q > 1e-24
    dt = jnp.where(ok[:, None], d / jnp.sqrt(jnp.where(ok, q, 1.0))[:, None], frame.t[None])
    db = jnp.cross(n[None], dt)
    s = q / (q + BLEND)
    a2 = alpha * alpha
    iso = 1.0 / (a2 * elongation)
    A = s / a2 + (1.0 - s) * iso
    B = s / (a2 * elongation * elongation) + (1.0 - s) * iso
    return dt, db, A, B


def plane_lobe(frame: Frame, alpha, elongation, n_ior):
    """``π F D G₂ / (4 cos θr)`` of the plane-of-incidence GGX lobe (0 unless lit)."""
    ci, cr, ch, cd, lit = microfacet_factor(frame)
    dt, db, A, B = plane_widths(frame, alpha, elongation)
    h = frame.half
    hd, he = jnp.sum(h * dt, -1), jnp.sum(h * db, -1)
    q = A * hd * hd + B * he * he + ch * ch
    D = jnp.where(ch > 0, jnp.sqrt(A * B) / (math.pi * q * q), 0.0)

    def g1(w, cw):  # anisotropic Smith: projected width² = (w_d²/A + w_e²/B) / w_n²
        wd, we = jnp.sum(w * dt, -1), jnp.sum(w * db, -1)
        c = jnp.clip(cw, 1e-6, 1.0)
        a2t2 = (wd * wd / A + we * we / B) / (c * c)
        return jnp.where(cw > 0, 2.0 / (1.0 + jnp.sqrt(1.0 + a2t2)), 0.0)

    g = g1(frame.l, ci) * g1(frame.v, cr)
    return reflectance_factor(dielectric_fresnel(cd, n_ior) * D * g, cr, lit)


def _evaluate(theta, frame: Frame):
    lobe = plane_lobe(frame, theta[0], theta[1], theta[2])
    return jnp.stack([lambert(frame), lobe], axis=-1)


GGX_PLANE = Model(
    "ggx_plane",
    "GGX D elongated across the plane of incidence (fitted ratio), Smith G, fitted refractive "
    "index n, per-band specular weight",
    (DIFFUSE, SPECULAR),
    (ALPHA, ELONGATION, REFRACTIVE_INDEX),
    _evaluate,
    albedo_terms=("diffuse", "specular"),
    references="Rusinkiewicz, EGWR 1998; Walter et al., EGSR 2007; Heitz, JCGT 3(2) 2014",
)
