"""Goniometer geometry: angles <-> unit vectors, the half vector and the angles of the
Torrance–Sparrow model (DESIGN.md §3).

Conventions (DESIGN.md §2): the sample frame has the surface in ``z = 0`` and the macro normal
``+z``; light ``L`` and view ``V`` are unit vectors pointing *away from* the surface. ``theta`` is
the polar angle from ``+z``, ``phi`` the azimuth from ``+x`` towards ``+y``. Kernels take radians;
files store degrees and their readers convert.

With ``H = (L + V)/‖L + V‖`` and a (per-pixel) normal ``N``:
``θi = ∠(N, L)``, ``θr = ∠(N, V)``, ``φ = ∠(N, H)`` (the facet angle of D), ``θH = ∠(L, H)``
(the Fresnel angle).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

__all__ = ["Geometry", "direction", "angles", "half_vector", "geometry"]


def direction(theta: ArrayLike, phi: ArrayLike) -> Array:
    """Unit vector ``(..., 3)`` from polar angle `theta` and azimuth `phi` (radians, any
    broadcastable shapes): ``(sin θ cos φ, sin θ sin φ, cos θ)``."""
    theta, phi = jnp.broadcast_arrays(jnp.asarray(theta), jnp.asarray(phi))
    if not jnp.issubdtype(theta.dtype, jnp.floating):
        theta, phi = theta.astype(jnp.float32), phi.astype(jnp.float32)
    s = jnp.sin(theta)
    return jnp.stack([s * jnp.cos(phi), s * jnp.sin(phi), jnp.cos(theta)], axis=-1)


def angles(v: ArrayLike) -> tuple[Array, Array]:
    """Polar angle and azimuth (radians) of vectors ``(..., 3)`` (need not be unit length);
    azimuth in ``(-π, π]``, 0 for vectors along ``±z``."""
    v = jnp.asarray(v)
    r = jnp.linalg.norm(v, axis=-1)
    theta = jnp.arccos(jnp.clip(v[..., 2] / jnp.where(r > 0, r, 1.0), -1.0, 1.0))
    return theta, jnp.arctan2(v[..., 1], v[..., 0])


def half_vector(light: ArrayLike, view: ArrayLike) -> Array:
    """``H = (L + V)/‖L + V‖`` for unit vectors ``(..., 3)``; ``+z`` where ``L = −V``."""
    s = jnp.asarray(light) + jnp.asarray(view)
    n = jnp.linalg.norm(s, axis=-1, keepdims=True)
    ok = n > 1e-12
    z = jnp.zeros_like(s).at[..., 2].set(1.0)
    return jnp.where(ok, s / jnp.where(ok, n, 1.0), z)


class Geometry(eqx.Module):
    """Per-observation cosines of the Torrance–Sparrow model; all fields broadcast to one shape.

    - `cos_i` ``N·L`` (cos θi), `cos_r` ``N·V`` (cos θr), `cos_nh` ``N·H`` (cos φ), `cos_lh`
      ``L·H`` (cos θH, also ``V·H``). Unclipped: back-facing observations have ``cos_i <= 0`` or
      ``cos_r <= 0``.
    """

    cos_i: Array
    cos_r: Array
    cos_nh: Array
    cos_lh: Array

    @property
    def phi(self) -> Array:
        """Facet angle ``φ = ∠(N, H)`` in radians."""
        return jnp.arccos(jnp.clip(self.cos_nh, -1.0, 1.0))

    def lit(self, grazing: float = 0.0) -> Array:
        """True where both light and view are more than `grazing` (a cosine) above the surface."""
        return (self.cos_i > grazing) & (self.cos_r > grazing)


def geometry(normal: ArrayLike, light: ArrayLike, view: ArrayLike) -> Geometry:
    """Cosines of the model's angles for unit `normal`, `light` and `view` vectors ``(..., 3)``
    (broadcast against each other; directions point away from the surface).

    **Returns:** :class:`Geometry` with fields of the broadcast shape without the last axis.
    """
    N, L, V = jnp.asarray(normal), jnp.asarray(light), jnp.asarray(view)
    H = half_vector(L, V)
    dot = lambda a, b: jnp.sum(a * b, axis=-1)
    return Geometry(dot(N, L), dot(N, V), dot(N, H), jnp.clip(dot(L, H), 0.0, 1.0))
