"""Synthetic goniometric data with known ground truth (DESIGN.md §7), for tests, benchmarks and
the built-in demo.

This first part makes per-pixel observations of the Torrance–Sparrow band model: well-spread
light/view configurations (in and out of the plane of incidence), parameter truths, and noisy,
saturating observations. Everything is seeded: the same arguments give the same arrays.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from silkjax.geometry import geometry
from silkjax.reflectance import band_reflectance

__all__ = ["Truth", "configurations", "draw_truth", "observations", "tilted_normals"]


class Truth(eqx.Module):
    """Ground-truth parameters per pixel: `diffuse` ``(P, B)``, `specular` β ``(P,)`` or
    ``(P, B)``, `roughness` μ ``(P,)``, `refractive_index` ``(P,)``."""

    diffuse: np.ndarray
    specular: np.ndarray
    roughness: np.ndarray
    refractive_index: np.ndarray


def configurations(
    num: int,
    *,
    max_facet_angle: float = 0.8,
    max_half_angle: float = 1.0,
    min_cos: float = 0.15,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """`num` light/view pairs for a sample with normal ``+z`` that sample the specular lobe
    from its peak to its tail and the diffuse term at many incidence angles.

    The half vectors make facet angles ``φ_j = max_facet_angle · (j/(num−1))^1.6`` (dense near
    the mirror direction, so narrow lobes are seen) at golden-angle azimuths; each pair is split
    by a half angle ``θH`` drawn in ``[0.05, max_half_angle]`` about the half vector, in a plane of
    random orientation (so most pairs lie out of the plane of incidence). Pairs with cos θi or
    cos θr below `min_cos` are redrawn.

    **Returns:** ``(lights, views)``, unit vectors ``(num, 3)`` pointing away from the surface.
    """
    if num < 2:
        raise ValueError(f"configurations: `num` must be >= 2, got {num}")
    rng = np.random.default_rng(seed)
    L = np.empty((num, 3))
    V = np.empty((num, 3))
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for j in range(num):
        phi = max_facet_angle * (j / (num - 1)) ** 1.6
        az = j * golden
        H = np.array([np.sin(phi) * np.cos(az), np.sin(phi) * np.sin(az), np.cos(phi)])
        a = np.cross(H, [1.0, 0.0, 0.0] if abs(H[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(H, a)
        for _ in range(1000):
            th = rng.uniform(0.05, max_half_angle)
            psi = rng.uniform(0.0, 2.0 * np.pi)
            u = np.cos(psi) * a + np.sin(psi) * b
            lj = np.cos(th) * H + np.sin(th) * u
            vj = np.cos(th) * H - np.sin(th) * u
            if lj[2] >= min_cos and vj[2] >= min_cos:
                break
        else:  # pragma: no cover - the loop always finds one for sane limits
            raise ValueError("configurations: limits leave no valid light/view pair")
        L[j], V[j] = lj, vj
    return L, V


def draw_truth(
    num_pixels: int,
    num_bands: int,
    *,
    diffuse: tuple[float, float] = (0.05, 0.9),
    specular: tuple[float, float] = (0.01, 1.0),
    roughness: tuple[float, float] = (0.05, 0.5),
    refractive_index: float = 1.55,
    per_band: bool = False,
    seed: int = 0,
) -> Truth:
    """Parameters drawn uniformly in the given ranges (fixed seed)."""
    rng = np.random.default_rng(seed)
    P, B = num_pixels, num_bands
    beta_shape = (P, B) if per_band else (P,)
    return Truth(
        diffuse=rng.uniform(*diffuse, (P, B)),
        specular=rng.uniform(*specular, beta_shape),
        roughness=rng.uniform(*roughness, P),
        refractive_index=np.full(P, float(refractive_index)),
    )


def tilted_normals(num_pixels: int, max_tilt: float, *, seed: int = 0) -> np.ndarray:
    """Unit normals ``(P, 3)`` tilted from ``+z`` by up to `max_tilt` radians, random azimuth."""
    rng = np.random.default_rng(seed)
    t = np.sqrt(rng.uniform(0, 1, num_pixels)) * max_tilt
    a = rng.uniform(0, 2 * np.pi, num_pixels)
    return np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)], axis=-1)


def observations(
    truth: Truth,
    lights: np.ndarray,
    views: np.ndarray,
    normals: np.ndarray,
    *,
    noise: float = 0.01,
    read_noise: float = 0.0,
    saturation: float | None = None,
    distribution: str = "gaussian",
    dtype=np.float32,
    seed: int = 1,
) -> np.ndarray:
    """Band observations ``(P, J, B)`` of the truth under ``lights``/``views`` ``(J, 3)`` or
    ``(P, J, 3)`` and ``normals (P, 3)``.

    Noise is Gaussian with standard deviation ``noise · ρ`` (relative, shot-like) plus
    `read_noise` (absolute); values at or above `saturation` are clipped to it, as a sensor does.
    """
    N = jnp.asarray(normals)[:, None, :]
    Lj = jnp.asarray(lights)
    Vj = jnp.asarray(views)
    g = geometry(N, Lj if Lj.ndim == 3 else Lj[None], Vj if Vj.ndim == 3 else Vj[None])
    beta = np.asarray(truth.specular)
    beta = beta[:, None, :] if beta.ndim == 2 else beta[:, None, None]
    rho = band_reflectance(
        g,
        jnp.asarray(truth.diffuse)[:, None, :],
        jnp.asarray(beta),
        jnp.asarray(truth.roughness)[:, None],
        jnp.asarray(truth.refractive_index)[:, None],
        distribution=distribution,
    )
    rho = np.asarray(rho, np.float64)
    rng = np.random.default_rng(seed)
    sigma = np.sqrt((noise * rho) ** 2 + read_noise**2)
    y = rho + sigma * rng.standard_normal(rho.shape)
    if saturation is not None:
        y = np.minimum(y, saturation)
    return y.astype(dtype)
