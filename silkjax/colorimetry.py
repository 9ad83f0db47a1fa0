"""Colorimetry kernels: spectra → CIE XYZ → CIELAB, CIEDE2000, XYZ → display RGB.

All spectra live on :data:`WAVELENGTHS` (400–700 nm, 5 nm, 61 samples, last axis). Tables (CMFs,
illuminants) come from :mod:`silkjax.datasets`; the functions here are pure JAX and take them as
arrays, so they batch, differentiate and run under ``jax_enable_x64``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from silkjax import datasets

__all__ = [
    "WAVELENGTHS",
    "MATRIX_XYZ_TO_SRGB",
    "cmfs",
    "illuminant",
    "spectra_to_xyz",
    "white_xyz",
    "xyz_to_lab",
    "delta_e00",
    "chromatic_adaptation_matrix",
    "xyz_to_srgb",
    "srgb_encode",
    "srgb_decode",
]

WAVELENGTHS: np.ndarray = np.arange(400.0, 700.0 + 1e-9, 5.0)
"""The silkjax wavelength grid in nm, shape ``(61,)``."""

# IEC 61966-2-1 sRGB primaries, D65 white (the matrix colour-science uses).
MATRIX_XYZ_TO_SRGB = np.array(
    [
        [3.2404542, -1.5371385, -0.4985314],
        [-0.9692660, 1.8760108, 0.0415560],
        [0.0556434, -0.2040259, 1.0572252],
    ]
)
_BRADFORD = np.array(
    [[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367], [0.0389, -0.0685, 1.0296]]
)
_CAT02 = np.array([[0.7328, 0.4296, -0.1624], [-0.7036, 1.6975, 0.0061], [0.0030, 0.0136, 0.9834]])


def cmfs() -> np.ndarray:
    """CIE 1931 2° CMFs on :data:`WAVELENGTHS`, shape ``(61, 3)``."""
    return datasets.cmfs()


def illuminant(name: str) -> np.ndarray:
    """Illuminant relative SPD by name on :data:`WAVELENGTHS`, shape ``(61,)`` (see
    :func:`silkjax.datasets.illuminant`)."""
    return datasets.illuminant(name)


def _check_grid(fn: str, arg: str, a: Array, axis_len: int = 61) -> None:
    if a.shape[-1] != axis_len:
        raise ValueError(
            f"{fn}: `{arg}` must have {axis_len} wavelength samples on its last axis "
            f"(400–700 nm at 5 nm), got shape {a.shape}"
        )


def spectra_to_xyz(spectra: ArrayLike, illuminant: ArrayLike, cmfs: ArrayLike) -> Array:
    """Tristimulus values of reflectance spectra under an illuminant (the source paper's eq. 3).

    ``X = k Σ S(λ) E(λ) x̄(λ) Δλ`` with ``k = 1 / Σ E(λ) ȳ(λ) Δλ``, so a perfect white diffuser
    has ``Y = 1``.

    **Arguments:**

    - `spectra`: reflectance factors, shape ``(..., 61)``.
    - `illuminant`: relative spectral power, shape ``(61,)``.
    - `cmfs`: colour-matching functions, shape ``(61, 3)``.

    **Returns:** XYZ, shape ``(..., 3)``.
    """
    spectra = jnp.asarray(spectra)
    e = jnp.asarray(illuminant, dtype=spectra.dtype)
    m = jnp.asarray(cmfs, dtype=spectra.dtype)
    _check_grid("spectra_to_xyz", "spectra", spectra)
    _check_grid("spectra_to_xyz", "illuminant", e)
    weights = e[:, None] * m / jnp.sum(e * m[:, 1])
    return spectra @ weights


def white_xyz(illuminant: ArrayLike, cmfs: ArrayLike) -> Array:
    """XYZ of the perfect white diffuser under `illuminant`, shape ``(3,)`` (``Y = 1``)."""
    e = jnp.asarray(illuminant)
    return spectra_to_xyz(jnp.ones_like(e), e, cmfs)


def xyz_to_lab(xyz: ArrayLike, white: ArrayLike) -> Array:
    """CIE 1976 L*a*b* of `xyz` ``(..., 3)`` relative to the reference `white` ``(3,)``."""
    xyz = jnp.asarray(xyz)
    t = xyz / jnp.asarray(white, dtype=xyz.dtype)
    eps, kappa = 216.0 / 24389.0, 24389.0 / 27.0
    f = jnp.where(t > eps, jnp.cbrt(jnp.maximum(t, eps)), (kappa * t + 16.0) / 116.0)
    L = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return jnp.stack([L, a, b], axis=-1)


def _atan2_deg(y: Array, x: Array) -> Array:
    h = jnp.degrees(jnp.arctan2(y, x))
    return jnp.where(h < 0.0, h + 360.0, h)


def _sqrt0(x: Array) -> Array:
    """``sqrt(max(x, 0))`` with a finite (zero) gradient at and below 0 (jnp.sqrt's is inf
    there, and inf · 0 = NaN in a chain rule)."""
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _hypot0(a: Array, b: Array) -> Array:
    """``hypot(a, b)`` with a zero gradient at ``a = b = 0`` (NaN from jnp.hypot)."""
    z = (a == 0.0) & (b == 0.0)
    return jnp.where(z, 0.0, jnp.hypot(jnp.where(z, 1.0, a), jnp.where(z, 1.0, b)))


def delta_e00(lab1: ArrayLike, lab2: ArrayLike) -> Array:
    """CIEDE2000 colour difference (kL = kC = kH = 1) between CIELAB arrays ``(..., 3)``.

    Follows Sharma, Wu & Dalal (2005), including their conventions for the mean hue when one
    chroma is zero. Returns shape ``(...)``.

    *References:* G. Sharma, W. Wu, E. N. Dalal, "The CIEDE2000 color-difference formula:
    implementation notes, supplementary test data, and mathematical observations", Color Res.
    Appl. 30 (2005).
    """
    lab1, lab2 = jnp.asarray(lab1), jnp.asarray(lab2)
    L1, a1, b1 = lab1[..., 0], lab1[..., 1], lab1[..., 2]
    L2, a2, b2 = lab2[..., 0], lab2[..., 1], lab2[..., 2]
    # (the where-guarded sqrt, hypot and atan2 keep the gradient finite for identical or
    # neutral colours, where jnp's are NaN; the values are the same)
    C1 = _hypot0(a1, b1)
    C2 = _hypot0(a2, b2)
    Cbar7 = ((C1 + C2) / 2.0) ** 7
    G = 0.5 * (1.0 - _sqrt0(Cbar7 / (Cbar7 + 25.0**7)))
    a1p, a2p = (1.0 + G) * a1, (1.0 + G) * a2
    C1p, C2p = _hypot0(a1p, b1), _hypot0(a2p, b2)
    zero1, zero2 = C1p == 0.0, C2p == 0.0
    h1p = jnp.where(zero1, 0.0, _atan2_deg(jnp.where(zero1, 1.0, b1), jnp.where(zero1, 1.0, a1p)))
    h2p = jnp.where(zero2, 0.0, _atan2_deg(jnp.where(zero2, 1.0, b2), jnp.where(zero2, 1.0, a2p)))

    dLp = L2 - L1
    dCp = C2p - C1p
    dh = h2p - h1p
    dh = jnp.where(dh > 180.0, dh - 360.0, jnp.where(dh < -180.0, dh + 360.0, dh))
    dh = jnp.where(zero1 | zero2, 0.0, dh)
    dHp = 2.0 * _sqrt0(C1p * C2p) * jnp.sin(jnp.radians(dh) / 2.0)

    Lbp = (L1 + L2) / 2.0
    Cbp = (C1p + C2p) / 2.0
    hsum = h1p + h2p
    hbar = jnp.where(
        jnp.abs(h1p - h2p) <= 180.0,
        hsum / 2.0,
        jnp.where(hsum < 360.0, (hsum + 360.0) / 2.0, (hsum - 360.0) / 2.0),
    )
    hbar = jnp.where(zero1 | zero2, hsum, hbar)
    T = (
        1.0
        - 0.17 * jnp.cos(jnp.radians(hbar - 30.0))
        + 0.24 * jnp.cos(jnp.radians(2.0 * hbar))
        + 0.32 * jnp.cos(jnp.radians(3.0 * hbar + 6.0))
        - 0.20 * jnp.cos(jnp.radians(4.0 * hbar - 63.0))
    )
    dtheta = 30.0 * jnp.exp(-(((hbar - 275.0) / 25.0) ** 2))
    Cbp7 = Cbp**7
    Rc = 2.0 * _sqrt0(Cbp7 / (Cbp7 + 25.0**7))
    Lm = (Lbp - 50.0) ** 2
    Sl = 1.0 + 0.015 * Lm / jnp.sqrt(20.0 + Lm)
    Sc = 1.0 + 0.045 * Cbp
    Sh = 1.0 + 0.015 * Cbp * T
    Rt = -jnp.sin(jnp.radians(2.0 * dtheta)) * Rc
    tL, tC, tH = dLp / Sl, dCp / Sc, dHp / Sh
    return _sqrt0(tL**2 + tC**2 + tH**2 + Rt * tC * tH)


def chromatic_adaptation_matrix(
    source_white: ArrayLike, target_white: ArrayLike, *, transform: str = "bradford"
) -> Array:
    """Von Kries-type adaptation matrix ``(3, 3)`` taking XYZ under `source_white` to
    `target_white` (both XYZ ``(3,)``), with the ``"bradford"`` or ``"cat02"`` cone space."""
    if transform not in ("bradford", "cat02"):
        raise ValueError(
            f"chromatic_adaptation_matrix: `transform` must be 'bradford' or 'cat02', got "
            f"{transform!r}"
        )
    src = jnp.asarray(source_white)
    m = jnp.asarray(_BRADFORD if transform == "bradford" else _CAT02, dtype=src.dtype)
    gain = (m @ jnp.asarray(target_white, dtype=src.dtype)) / (m @ src)
    return jnp.linalg.inv(m) @ (gain[:, None] * m)


def srgb_encode(linear: ArrayLike) -> Array:
    """The sRGB transfer function (IEC 61966-2-1) on linear values; input clipped to [0, 1]."""
    x = jnp.clip(jnp.asarray(linear), 0.0, 1.0)
    return jnp.where(
        x <= 0.0031308, 12.92 * x, 1.055 * jnp.power(jnp.maximum(x, 1e-12), 1 / 2.4) - 0.055
    )


def srgb_decode(encoded: ArrayLike) -> Array:
    """Inverse of :func:`srgb_encode`: sRGB-encoded values in [0, 1] to linear."""
    v = jnp.asarray(encoded)
    return jnp.where(v <= 0.04045, v / 12.92, jnp.power((jnp.maximum(v, 0.0) + 0.055) / 1.055, 2.4))


def xyz_to_srgb(
    xyz: ArrayLike,
    source_white: ArrayLike | None = None,
    *,
    transform: str = "bradford",
    encode: bool = True,
) -> Array:
    """XYZ ``(..., 3)`` (``Y = 1`` for white) to sRGB ``(..., 3)``.

    When `source_white` (XYZ of the scene white, ``(3,)``) is given the colours are first adapted
    to D65 with `transform`. With ``encode=True`` the result is gamma-encoded and clipped to
    [0, 1]; otherwise linear and unclipped.
    """
    xyz = jnp.asarray(xyz)
    m = jnp.asarray(MATRIX_XYZ_TO_SRGB, dtype=xyz.dtype)
    if source_white is not None:
        d65 = jnp.asarray([0.95047, 1.0, 1.08883], dtype=xyz.dtype)
        m = m @ chromatic_adaptation_matrix(source_white, d65, transform=transform)
    rgb = xyz @ m.T
    return srgb_encode(rgb) if encode else rgb
