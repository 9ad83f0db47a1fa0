"""The interface every reflection model of :mod:`silkjax.models` implements, and the lobe
functions the models share.

A model is *linear in band weights times parameter-dependent terms*::

    ρ_jb = Σ_k w_bk T_k(θ; N, T, L_j, V_j)

for configurations ``j``, bands ``b`` and terms ``k``. Each term's weight is either per band
(``w_bk``, e.g. the diffuse value ``d_b``, a coloured specular weight) or one for all bands
(``w_k``, the paper's neutral β). ``θ`` are the model's shared nonlinear parameters
(roughness, Fresnel exponent, fibre angle, ...). The generic solver
(:mod:`silkjax.models._solver`) fits every model of this form with the arrow-structured
Levenberg–Marquardt of :mod:`silkjax.fit`: the per-band weights are the band-local block, the
shared weights, ``θ`` (and, optionally, the normal's two angles) the shared block. A per-band
Fresnel ``F0_b`` fits this form too: Schlick's ``F = F0 + (1 − F0)(1 − cos θH)^p`` splits the lobe
into two terms, ``w_b,0 (1 − (1−c)^p) lobe + w_b,1 (1−c)^p lobe``, with ``F0_b = w_b,0/(w_b,0 +
w_b,1)`` and the specular weight ``w_b,0 + w_b,1``.

Values are white-normalised reflectance factors ``ρ = π f cos θi`` (1 for a white Lambertian
surface at any angle), directions unit vectors pointing away from the surface, angles in
radians. Every term is finite everywhere and exactly 0 where light or view is behind the surface.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from silkjax.reflectance import fresnel

__all__ = ["Param", "Term", "Model", "Frame", "make_frame"]


@dataclasses.dataclass(frozen=True)
class Param:
    """A shared nonlinear parameter: `name`, range ``[lower, upper]`` (the fit cannot leave it:
    ``p = lower + (upper − lower) σ(x)``; ``transform="angle"`` is unbounded and reported modulo
    ``upper − lower`` from `lower`), `unit`, what it is, and the values the start-point search
    tries (`grid`)."""

    name: str
    lower: float
    upper: float
    unit: str
    description: str
    grid: tuple[float, ...]
    transform: str = "bounded"


@dataclasses.dataclass(frozen=True)
class Term:
    """A linear term: its weight's `name`, whether the weight is per band (``(P, B)``) or one
    for all bands (``(P,)``), its range and unit."""

    name: str
    per_band: bool
    lower: float
    upper: float
    unit: str
    description: str


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """A reflection model of the family (see the module docstring).

    - `name`: registry name (``silkjax.models.MODELS``).
    - `terms`: the linear terms, in the order `evaluate` returns them.
    - `params`: the shared nonlinear parameters ``θ``.
    - `evaluate(theta (nθ,), frame) -> (J, K)`: the terms for one pixel, ``theta`` in natural
      units (as `params` state them).
    - `physical`: reciprocal and energy-conserving within the stated ranges (tested).
    - `albedo_terms`: terms whose weights must sum to at most 1 for energy conservation.
    - `anisotropic`: uses the frame's tangent (fibre) direction.
    """

    name: str
    description: str
    terms: tuple[Term, ...]
    params: tuple[Param, ...]
    evaluate: Callable[[Array, Frame], Array]
    physical: bool = True
    albedo_terms: tuple[str, ...] = ()
    anisotropic: bool = False
    references: str = ""

    def __hash__(self) -> int:  # static argument of jitted functions: identity by name
        return hash(("silkjax.models.Model", self.name))

    def __eq__(self, other) -> bool:
        return isinstance(other, Model) and other.name == self.name

    @property
    def band_terms(self) -> tuple[int, ...]:
        return tuple(i for i, t in enumerate(self.terms) if t.per_band)

    @property
    def shared_terms(self) -> tuple[int, ...]:
        return tuple(i for i, t in enumerate(self.terms) if not t.per_band)

    def num_parameters(self, bands: int) -> int:
        """Parameters per pixel with `bands` bands (without refined normals)."""
        return len(self.band_terms) * bands + len(self.shared_terms) + len(self.params)

    def reflectance(self, weights: Array, theta: Array, frame: Frame) -> Array:
        """``ρ (J, B)`` of one pixel from term weights ``(B, K)`` (shared terms repeated per
        band) and ``θ (nθ,)``."""
        T = self.evaluate(theta, frame)  # (J, K)
        return T @ weights.T


class Frame(eqx.Module):
    """One pixel's shading frame and its observations: normal `n`, tangent `t` and bitangent
    `b` ``(3,)`` (``t`` the reference fibre direction: the image x axis projected into the
    tangent plane), lights `l` and views `v` ``(J, 3)`` pointing away from the surface."""

    n: Array
    t: Array
    b: Array
    l: Array
    v: Array

    @property
    def cos_i(self) -> Array:
        return self.l @ self.n

    @property
    def cos_r(self) -> Array:
        return self.v @ self.n

    @property
    def half(self) -> Array:
        s = self.l + self.v
        q = jnp.sum(s * s, axis=-1, keepdims=True)
        ok = q > 1e-24
        return jnp.where(ok, s / jnp.sqrt(jnp.where(ok, q, 1.0)), self.n)

    def lit(self) -> Array:
        return (self.cos_i > 0) & (self.cos_r > 0)

    def rotated(self, psi: Array) -> Frame:
        """The frame with its tangent turned by `psi` (radians) about the normal."""
        c, s = jnp.cos(psi), jnp.sin(psi)
        return Frame(self.n, c * self.t + s * self.b, c * self.b - s * self.t, self.l, self.v)


def _unit(a: Array) -> Array:
    q = jnp.sum(a * a, axis=-1, keepdims=True)
    return a / jnp.sqrt(jnp.maximum(q, 1e-30))


def tangent_basis(n: Array) -> tuple[Array, Array]:
    """Tangent ``t`` (the x axis projected into the plane ⟂ `n`; the y axis where `n` is near
    x) and bitangent ``b = n × t`` of unit normals ``(..., 3)``."""
    ex = jnp.zeros_like(n).at[..., 0].set(1.0)
    ey = jnp.zeros_like(n).at[..., 1].set(1.0)
    ref = jnp.where(jnp.abs(n[..., :1]) < 0.9, ex, ey)
    t = _unit(ref - jnp.sum(ref * n, axis=-1, keepdims=True) * n)
    return t, jnp.cross(n, t)


def make_frame(n: Array, l: Array, v: Array) -> Frame:
    """:class:`Frame` of a unit normal ``(3,)`` and directions ``(J, 3)``."""
    t, b = tangent_basis(n)
    return Frame(n, t, b, l, v)


# ----------------------------------------------------------------------------------------------
# Lobe functions (per observation, arrays of cosines; safe gradients at the mirror direction).


def safe_sqrt(a: Array) -> Array:
    ok = a > 1e-30
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, a, 1.0)), 0.0)


def ggx_d(cos_nh: Array, alpha: Array) -> Array:
    """Normalised GGX / Trowbridge–Reitz distribution ``α²/(π (cos²φ(α² − 1) + 1)²)``."""
    a2 = alpha * alpha
    c = jnp.clip(cos_nh, 0.0, 1.0)
    q = c * c * (a2 - 1.0) + 1.0
    return jnp.where(cos_nh > 0, a2 / (math.pi * q * q), 0.0)


def gtr_d(cos_nh: Array, alpha: Array, gamma: Array) -> Array:
    """Normalised generalised Trowbridge–Reitz distribution (Burley 2012)
    ``c_γ / (1 + (α² − 1) cos²φ)^γ`` with ``c_γ = (γ − 1)(α² − 1) / (π (1 − α^{2(1−γ)}))``; γ = 2 is
    GGX, γ → 1 heavier tails, large γ tends to Beckmann."""
    a2 = alpha * alpha
    c = jnp.clip(cos_nh, 0.0, 1.0)
    t = 1.0 + (a2 - 1.0) * c * c
    norm = (gamma - 1.0) * (a2 - 1.0) / (math.pi * (1.0 - a2 ** (1.0 - gamma)))
    return jnp.where(cos_nh > 0, norm / t**gamma, 0.0)


def beckmann_d(cos_nh: Array, alpha: Array) -> Array:
    """Normalised Beckmann distribution ``exp(−tan²φ/α²)/(π α² cos⁴φ)``."""
    c = jnp.clip(cos_nh, 1e-6, 1.0)
    c2 = c * c
    a2 = alpha * alpha
    return jnp.where(cos_nh > 0, jnp.exp(-(1.0 - c2) / (c2 * a2)) / (math.pi * a2 * c2 * c2), 0.0)


def smith_ggx_g1(cos_v: Array, alpha: Array) -> Array:
    """Smith masking of the GGX distribution, exact: ``2 / (1 + sqrt(1 + α² tan²θ))``."""
    c = jnp.clip(cos_v, 1e-6, 1.0)
    t2 = (1.0 - c * c) / (c * c)
    return jnp.where(cos_v > 0, 2.0 / (1.0 + jnp.sqrt(1.0 + alpha * alpha * t2)), 0.0)


def smith_beckmann_g1(cos_v: Array, alpha: Array) -> Array:
    """Smith masking of the Beckmann distribution (Walter et al.'s rational approximation)."""
    c = jnp.clip(cos_v, 1e-6, 1.0)
    tan = safe_sqrt(1.0 - c * c) / c
    a = 1.0 / jnp.maximum(alpha * tan, 1e-6)
    g = jnp.where(a >= 1.6, 1.0, (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a))
    return jnp.where(cos_v > 0, g, 0.0)


def smith_ggx_aniso_g1(w_t: Array, w_b: Array, w_n: Array, ax: Array, ay: Array) -> Array:
    """Smith masking of the anisotropic GGX distribution for a direction with tangent-frame
    components ``(w_t, w_b, w_n)``."""
    c = jnp.clip(w_n, 1e-6, 1.0)
    a2t2 = (ax * ax * w_t * w_t + ay * ay * w_b * w_b) / (c * c)
    return jnp.where(w_n > 0, 2.0 / (1.0 + jnp.sqrt(1.0 + a2t2)), 0.0)


def ggx_aniso_d(h_t: Array, h_b: Array, h_n: Array, ax: Array, ay: Array) -> Array:
    """Normalised anisotropic GGX ``1/(π αx αy ((h_t/αx)² + (h_b/αy)² + h_n²)²)``."""
    q = (h_t / ax) ** 2 + (h_b / ay) ** 2 + h_n * h_n
    return jnp.where(h_n > 0, 1.0 / (math.pi * ax * ay * q * q), 0.0)


def charlie_d(cos_nh: Array, r: Array) -> Array:
    """Estevez–Kulla "Charlie" sheen distribution ``(2 + 1/r) sin^{1/r}φ / (2π)``."""
    c = jnp.clip(cos_nh, 0.0, 1.0)
    s2 = jnp.maximum(1.0 - c * c, 1e-12)
    return jnp.where(cos_nh > 0, (2.0 + 1.0 / r) * s2 ** (0.5 / r) / (2.0 * math.pi), 0.0)


def schlick_weight(cos_lh: Array, exponent: Array | float = 5.0) -> Array:
    """Schlick's grazing factor ``(1 − cos θH)^p`` (p = 5 is Schlick's approximation)."""
    return jnp.clip(1.0 - jnp.clip(cos_lh, 0.0, 1.0), 1e-12, 1.0) ** exponent


def microfacet_factor(frame: Frame) -> tuple[Array, Array, Array, Array, Array]:
    """``(cos θi, cos θr, cos φ, cos θH, lit)`` of one frame, back-facing observations clipped
    so the lobes stay finite (they are zeroed by `lit`)."""
    ci, cr = frame.cos_i, frame.cos_r
    h = frame.half
    ch = h @ frame.n
    cd = jnp.clip(jnp.sum(frame.l * h, axis=-1), 0.0, 1.0)
    return ci, cr, ch, cd, frame.lit()


def reflectance_factor(lobe_d_g: Array, cos_r: Array, lit: Array) -> Array:
    """``ρ = π D G / (4 cos θr)`` (``f = D G/(4 cosθi cosθr)``, ``ρ = π f cos θi``); 0 unless lit."""
    cr = jnp.where(lit, cos_r, 1.0)
    return jnp.where(lit, math.pi * lobe_d_g / (4.0 * cr), 0.0)


def dielectric_fresnel(cos_lh: Array, n: Array | float) -> Array:
    return fresnel(cos_lh, n)


def lambert(frame: Frame) -> Array:
    """The diffuse term ``cos θi`` (0 unless lit)."""
    return jnp.where(frame.lit(), frame.cos_i, 0.0)
