"""The Torrance–Sparrow reflection model of DESIGN.md §3, per observation.

Spectral form (eq. 1 of the source paper)::

    C(λ) = α cosθi S(λ) E(λ) + β F(n, θH) D(μ, φ) G(N, V, L) / cosθr · E(λ)

White-normalised band form (what the fit uses; the data are reflectance factors per band)::

    ρ_b = d_b cosθi + β_b F D G / cosθr          (d_b = α S_b; β_b = β for a neutral highlight)

- F: unpolarised dielectric Fresnel factor at ``c = cos θH``, ``g = sqrt(n² − 1 + c²)``:
  ``F = ½ ((g−c)/(g+c))² (1 + ((c(g+c)−1)/(c(g−c)+1))²)``.
- D: facet distribution of ``φ = ∠(N, H)`` with roughness μ:
  ``"gaussian"`` ``exp(−(φ/μ)²)`` (Torrance–Sparrow, the default, unnormalised as in the paper,
  μ in radians); ``"beckmann"`` ``exp(−tan²φ/μ²)/(π μ² cos⁴φ)``; ``"ggx"``
  ``μ²/(π (cos²φ (μ² − 1) + 1)²)`` (μ is the slope RMS / GGX α; both normalised).
- G: ``min(1, 2(N·H)(N·V)/(V·H), 2(N·H)(N·L)/(V·H))``.

Every term is finite everywhere: observations with the light or the view behind the surface
(``cos θi <= 0`` or ``cos θr <= 0``) contribute exactly 0, and ``G/cos θr`` is evaluated as
``min(1/cosθr, 2 N·H/V·H, 2 N·H N·L/(V·H N·V))``, which stays bounded at grazing view. The fit
also gives weight 0 to grazing observations (cos < 0.05, DESIGN.md §2).

References: K. E. Torrance and E. M. Sparrow, "Theory for off-specular reflection from roughened
surfaces", JOSA 57 (1967); R. L. Cook and K. E. Torrance, "A reflectance model for computer
graphics", ACM TOG 1 (1982); B. Walter et al., "Microfacet models for refraction through rough
surfaces", EGSR 2007 (GGX).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from silkjax.geometry import Geometry

__all__ = [
    "DISTRIBUTIONS",
    "fresnel",
    "distribution",
    "masking",
    "specular_geometry",
    "band_reflectance",
    "spectral_radiance",
    "smith_g1",
    "SHADOWING",
]

DISTRIBUTIONS = ("gaussian", "beckmann", "ggx")


def _check_distribution(kind: str, where: str) -> None:
    if kind not in DISTRIBUTIONS:
        raise ValueError(f"{where}: `distribution` must be one of {DISTRIBUTIONS}, got {kind!r}")


def fresnel(cos_lh: ArrayLike, refractive_index: ArrayLike) -> Array:
    """Unpolarised Fresnel reflectance of a dielectric of index ``n > 1`` at ``c = cos θH``
    (clipped to [0, 1]); 1 at grazing incidence, ``((n−1)/(n+1))²`` at normal incidence."""
    c = jnp.clip(jnp.asarray(cos_lh), 0.0, 1.0)
    n = jnp.asarray(refractive_index, c.dtype)
    g = jnp.sqrt(n * n - 1.0 + c * c)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def _dist_arg(cos_nh: Array, kind: str) -> Array:
    """The parameter-free argument ``t`` of D: φ² (gaussian), tan²φ (beckmann), cos²φ (ggx).
    Computed once per observation by the fit."""
    # (clip's gradient at a tie is 1/2: at N·H = 1 exactly that halved dD/dcos φ)
    c = jnp.where(cos_nh > 1.0, 1.0, jnp.maximum(cos_nh, 1e-6))
    if kind == "gaussian":
        # arccos' gradient is -inf at c = 1 (the exact mirror direction, common on a
        # goniometer) and 0 · inf = NaN: there φ² takes its one-sided slope -2 (value 0 as
        # before); elsewhere arccos(c)² unchanged
        below = c < 1.0
        lin = 2.0 * (1.0 - cos_nh)
        at_one = lin - jax.lax.stop_gradient(lin)  # 0, slope -2 in cos φ
        return jnp.where(below, jnp.arccos(jnp.where(below, c, 0.0)) ** 2, at_one)
    if kind == "beckmann":
        return (1.0 - c * c) / (c * c)
    return c * c


def _dist_factor(cos_nh: Array, kind: str) -> Array:
    """The parameter-free factor of D (1/cos⁴φ for Beckmann, else 1); 0 where ``N·H <= 0``."""
    if kind == "beckmann":
        c = jnp.where(cos_nh > 1.0, 1.0, jnp.maximum(cos_nh, 1e-6))  # full slope at 1
        f = 1.0 / (c * c * c * c)
    else:
        f = jnp.ones_like(cos_nh)
    return jnp.where(cos_nh > 0, f, 0.0)


def _dist_eval(t: Array, mu: Array, kind: str) -> tuple[Array, Array]:
    """The μ-dependent part of D and its derivative with respect to ``log μ``."""
    m2 = mu * mu
    if kind == "gaussian":
        D = jnp.exp(-t / m2)
        return D, D * (2.0 * t / m2)
    if kind == "beckmann":
        D = jnp.exp(-t / m2) / (math.pi * m2)
        return D, D * (2.0 * t / m2 - 2.0)
    q = t * (m2 - 1.0) + 1.0
    D = m2 / (math.pi * q * q)
    return D, D * (2.0 - 4.0 * t * m2 / q)


def distribution(cos_nh: ArrayLike, roughness: ArrayLike, kind: str = "gaussian") -> Array:
    """Facet distribution ``D(μ, φ)`` at ``cos φ = N·H`` (see the module docstring); 0 where
    ``N·H <= 0``."""
    _check_distribution(kind, "distribution")
    c = jnp.asarray(cos_nh)
    D, _ = _dist_eval(_dist_arg(c, kind), jnp.asarray(roughness, c.dtype), kind)
    return D * _dist_factor(c, kind)


def masking(geom: Geometry) -> Array:
    """Geometric attenuation ``G = min(1, 2(N·H)(N·V)/(V·H), 2(N·H)(N·L)/(V·H))``."""
    vh = jnp.maximum(geom.cos_lh, 1e-6)
    k = 2.0 * jnp.maximum(geom.cos_nh, 0.0) / vh
    return jnp.clip(jnp.minimum(k * geom.cos_r, k * geom.cos_i), 0.0, 1.0)


def specular_geometry(
    geom: Geometry, refractive_index: ArrayLike = 1.55, kind: str = "gaussian"
) -> Array:
    """The roughness-free factor of the specular lobe, ``F · G / cos θr`` times D's
    parameter-free factor; exactly 0 where light or view is behind the surface."""
    _check_distribution(kind, "specular_geometry")
    lit = geom.lit(0.0)
    cr = jnp.where(lit, geom.cos_r, 1.0)
    ci = jnp.where(lit, geom.cos_i, 1.0)
    k = 2.0 * jnp.maximum(geom.cos_nh, 0.0) / jnp.maximum(geom.cos_lh, 1e-6)
    g_over_cr = jnp.minimum(jnp.minimum(1.0 / cr, k), k * ci / cr)
    F = fresnel(geom.cos_lh, refractive_index)
    return jnp.where(lit, F * g_over_cr * _dist_factor(geom.cos_nh, kind), 0.0)


SHADOWING = ("v-cavity", "smith")
"""Shadowing-masking terms: the paper's V-cavity G (the fit's), or Smith's separable G for the
normalised Beckmann and GGX distributions (what physically based renderers such as Mitsuba use;
the two differ by up to about 1.5x near 75-80 deg at mu = 0.5)."""


def smith_g1(cos_v: ArrayLike, cos_vh: ArrayLike, roughness: ArrayLike, kind: str) -> Array:
    """Smith's masking of one direction ``v`` (``cos_v = N·v``, ``cos_vh = v·H``) for the
    Beckmann (Walter et al.'s rational approximation, exact to about 0.35 %) or GGX (exact)
    distribution of roughness α = μ; 0 where ``v`` sees the back of the facet."""
    cv = jnp.asarray(cos_v)
    c = jnp.where(cv > 1.0, 1.0, jnp.maximum(cv, 1e-6))
    mu = jnp.asarray(roughness, c.dtype)
    s2 = 1.0 - c * c
    # sqrt's slope is inf at 0 (a view along the normal): NaN gradients; G1 is flat there
    tan = jnp.where(s2 > 0, jnp.sqrt(jnp.where(s2 > 0, s2, 1.0)), 0.0) / c
    if kind == "beckmann":
        a = 1.0 / jnp.maximum(mu * tan, 1e-12)
        g = jnp.where(
            a >= 1.6, 1.0, (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a)
        )
    elif kind == "ggx":
        g = 2.0 / (1.0 + jnp.sqrt(1.0 + (mu * tan) ** 2))
    else:
        raise ValueError(
            f"smith_g1: Smith shadowing needs the normalised 'beckmann' or 'ggx' distribution, got {kind!r}"
        )
    return jnp.where((jnp.asarray(cos_vh) > 0) & (jnp.asarray(cos_v) > 0), g, 0.0)


def _specular_lobe(
    geom: Geometry, roughness, refractive_index, kind, shadowing="v-cavity"
) -> Array:
    c = geom.cos_nh
    D, _ = _dist_eval(_dist_arg(c, kind), jnp.asarray(roughness, c.dtype), kind)
    if shadowing == "v-cavity":
        return specular_geometry(geom, refractive_index, kind) * D
    if shadowing != "smith":
        raise ValueError(f"`shadowing` must be one of {SHADOWING}, got {shadowing!r}")
    lit = geom.lit(0.0)
    cr = jnp.where(lit, geom.cos_r, 1.0)
    # L·H = V·H for the half vector
    G = smith_g1(geom.cos_i, geom.cos_lh, roughness, kind) * smith_g1(
        geom.cos_r, geom.cos_lh, roughness, kind
    )
    F = fresnel(geom.cos_lh, refractive_index)
    return jnp.where(lit, F * G / cr * _dist_factor(c, kind) * D, 0.0)


def band_reflectance(
    geom: Geometry,
    diffuse: ArrayLike,
    specular: ArrayLike,
    roughness: ArrayLike,
    refractive_index: ArrayLike = 1.55,
    *,
    distribution: str = "gaussian",
) -> Array:
    """White-normalised band values ``ρ_b = d_b cosθi + β_b F D G / cosθr``.

    **Arguments:**

    - `geom`: :class:`~silkjax.geometry.Geometry` with fields of shape ``S`` (any).
    - `diffuse`: band diffuse values ``d_b = α S_b``, shape broadcastable to ``S + (B,)``.
    - `specular`: β, broadcastable to ``S + (B,)``: pass ``beta[..., None]`` for a neutral
      highlight, ``(..., B)`` for a coloured one.
    - `roughness`: μ (radians for the Gaussian; slope RMS / GGX α otherwise), broadcastable to ``S``.
    - `refractive_index`: n > 1, broadcastable to ``S``.
    - `distribution`: ``"gaussian"`` | ``"beckmann"`` | ``"ggx"``.

    **Returns:** ``S + (B,)`` reflectance factors; 0 where light or view is behind the surface.
    """
    _check_distribution(distribution, "band_reflectance")
    d = jnp.asarray(diffuse)
    beta = jnp.asarray(specular, d.dtype)
    lit = geom.lit(0.0)
    lobe = _specular_lobe(geom, roughness, refractive_index, distribution)
    spec = beta * lobe[..., None]
    diff = d * jnp.where(lit, geom.cos_i, 0.0)[..., None]
    return diff + spec


def spectral_radiance(
    geom: Geometry,
    alpha: ArrayLike,
    reflectance: ArrayLike,
    illuminant: ArrayLike,
    specular: ArrayLike,
    roughness: ArrayLike,
    refractive_index: ArrayLike = 1.55,
    *,
    distribution: str = "gaussian",
    shadowing: str = "v-cavity",
) -> Array:
    """Spectral radiance of eq. 1, ``α cosθi S(λ)E(λ) + β F D G / cosθr · E(λ)``.

    **Arguments:** `geom` with fields of shape ``S``; `alpha`, `specular` (β), `roughness` (μ),
    `refractive_index` broadcastable to ``S``; `reflectance` S(λ) broadcastable to ``S + (W,)``;
    `illuminant` E(λ) ``(W,)`` (both on the same wavelength grid, nm); `shadowing`
    ``"v-cavity"`` (the paper's G) or ``"smith"`` (Beckmann/GGX only, see :data:`SHADOWING`).

    **Returns:** ``S + (W,)`` radiance in the illuminant's units (white diffuser at normal
    incidence gives ``E(λ)``).
    """
    _check_distribution(distribution, "spectral_radiance")
    S = jnp.asarray(reflectance)
    E = jnp.asarray(illuminant, S.dtype)
    lit = geom.lit(0.0)
    a = jnp.asarray(alpha, S.dtype) * jnp.where(lit, geom.cos_i, 0.0)
    spec = jnp.asarray(specular, S.dtype) * _specular_lobe(
        geom, roughness, refractive_index, distribution, shadowing
    )
    return (a[..., None] * S + spec[..., None]) * E
