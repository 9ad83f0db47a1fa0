"""Simulation model of the two-shot six-band camera (DESIGN.md §3, "Camera").

Band ``k`` of shot ``s`` sees ``c_k = t ∫ C(λ) T_s(λ) q_k(λ) E(λ) dλ`` with ``T_open = 1`` and
``T_comb`` the comb (periodic multi-bandpass) filter. After dark subtraction and white-reference
normalisation (each band divided by its response to a perfect white diffuser) the data are
reflectance factors per band: that is what :func:`responses` returns. Exposure is set so that the
white fills each shot's full scale, so the noise model is expressed relative to white.

The default comb filter, :data:`DEFAULT_COMB`, is silkjax's design for RGB cameras: a raised-cosine
comb of period 105 nm and phase 445 nm, sharpness 2, transmitting 2–95 %. Its pass bands (445,
550, 655 nm) fall on the blue, green and red peaks of typical Bayer sensitivities and its stop
bands (≈ 497 and ≈ 602 nm) on their overlaps, so the comb shot splits each colour channel into the
"inner" part of its band while the open shot keeps the whole band: the two shots carry
complementary information. It was designed from the sensitivities' layout, not fitted to a test
chart. A coarse grid over period, phase and sharpness scored by leave-one-out on the rawtoaces
training set finds combs with lower noise-free error (e.g. period 95 nm, phase 471 nm) whose
open/comb differences amplify pixel noise more, giving worse CIEDE2000 at 0.5 % shot noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from silkjax.colorimetry import WAVELENGTHS

__all__ = [
    "DEFAULT_COMB",
    "comb_filter",
    "system_matrix",
    "responses",
    "add_noise",
    "band_names",
]

DEFAULT_COMB = {"period": 105.0, "phase": 445.0, "sharpness": 2.0, "t_min": 0.02, "t_max": 0.95}
"""Parameters of silkjax's default comb filter (see the module docstring), in nm."""


def comb_filter(
    wavelengths: ArrayLike = WAVELENGTHS,
    *,
    period: ArrayLike = DEFAULT_COMB["period"],
    phase: ArrayLike = DEFAULT_COMB["phase"],
    sharpness: ArrayLike = DEFAULT_COMB["sharpness"],
    t_min: ArrayLike = DEFAULT_COMB["t_min"],
    t_max: ArrayLike = DEFAULT_COMB["t_max"],
) -> Array:
    """Transmission of a comb (periodic multi-bandpass) filter.

    ``T(λ) = t_min + (t_max − t_min) · ((1 + cos(2π (λ − phase) / period)) / 2) ** sharpness``:
    pass bands centred on ``phase + j · period``; a larger `sharpness` narrows them.

    **Arguments:** `wavelengths` in nm ``(W,)``; `period` and `phase` in nm; `sharpness` ≥ 0;
    transmissions `t_min`, `t_max` in [0, 1].

    **Returns:** transmission, shape ``(W,)``.
    """
    lam = jnp.asarray(wavelengths)
    raised = 0.5 * (1.0 + jnp.cos(2.0 * jnp.pi * (lam - phase) / period))
    return t_min + (t_max - t_min) * raised**sharpness


def band_names(shots: tuple[str, ...] = ("open", "comb"), channels: str = "RGB") -> tuple[str, ...]:
    """Band names in silkjax's order, shot-major: ``("open.R", …, "comb.B")``."""
    return tuple(f"{s}.{c}" for s in shots for c in channels)


def system_matrix(
    sensitivities: ArrayLike, illuminant: ArrayLike, filters: ArrayLike | None = None
) -> Array:
    """Spectral weights of each band: ``A[b] = T_s(λ) q_k(λ) E(λ)``, shot-major.

    **Arguments:**

    - `sensitivities`: camera channel sensitivities ``(61, C)``.
    - `illuminant`: relative SPD ``(61,)``.
    - `filters`: transmissions of the shots ``(S, 61)``; ``None`` means one open shot. The usual
      two-shot camera is ``jnp.stack([jnp.ones(61), comb_filter()])``.

    **Returns:** ``A`` of shape ``(S · C, 61)``, rows ordered ``(shot, channel)``.
    """
    q = jnp.asarray(sensitivities)
    e = jnp.asarray(illuminant, dtype=q.dtype)
    if q.ndim != 2 or q.shape[0] != 61:
        raise ValueError(f"system_matrix: `sensitivities` must have shape (61, C), got {q.shape}")
    t = (
        jnp.ones((1, 61), q.dtype)
        if filters is None
        else jnp.atleast_2d(jnp.asarray(filters, q.dtype))
    )
    if t.shape[-1] != 61:
        raise ValueError(f"system_matrix: `filters` must have shape (S, 61), got {t.shape}")
    a = t[:, None, :] * q.T[None, :, :] * e[None, None, :]
    return a.reshape(-1, 61)


def responses(reflectance: ArrayLike, system: ArrayLike) -> Array:
    """White-normalised camera responses of reflectance spectra.

    ``c_b = Σ A_b(λ) S(λ) / Σ A_b(λ)``: a perfect white diffuser gives 1 in every band.

    **Arguments:** `reflectance` ``(..., 61)``; `system` from :func:`system_matrix`, ``(B, 61)``.

    **Returns:** reflectance factors per band, ``(..., B)``.
    """
    s = jnp.asarray(reflectance)
    a = jnp.asarray(system, dtype=s.dtype)
    if s.shape[-1] != 61 or a.ndim != 2 or a.shape[-1] != 61:
        raise ValueError(
            f"responses: expected reflectance (..., 61) and system (B, 61), got {s.shape} and "
            f"{a.shape}"
        )
    return s @ (a / jnp.sum(a, axis=1, keepdims=True)).T


def add_noise(
    key: Array, clean: ArrayLike, *, shot: ArrayLike = 0.005, read: ArrayLike = 0.0
) -> Array:
    """Add sensor noise to white-normalised responses.

    Gaussian approximation of photon shot noise plus read noise, relative to the white level:
    ``σ² = shot² · max(c, 0) + read²`` (so ``shot = 0.005`` is 0.5 % noise on a white patch and
    ``0.005·√c`` on a patch of response ``c``).

    **Arguments:** a PRNG `key`; `clean` responses ``(..., B)``; `shot`, `read` as fractions of
    the white level (scalars or per band ``(B,)``).

    **Returns:** noisy responses, same shape and dtype as `clean`.
    """
    c = jnp.asarray(clean)
    sigma = jnp.sqrt(
        jnp.asarray(shot, c.dtype) ** 2 * jnp.maximum(c, 0.0) + jnp.asarray(read, c.dtype) ** 2
    )
    return c + sigma * jax.random.normal(key, c.shape, c.dtype)
