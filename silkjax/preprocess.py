"""Preprocessing kernels for captured frames (DESIGN.md §3, "Camera"): dark subtraction,
white-reference normalisation, exposure scaling, saturation masks, and the registration of the
comb shot onto the open shot.

After :func:`normalise` the data are white-normalised reflectance factors per band: a perfect
white diffuser lit at normal incidence gives 1 in every band. All functions take and return
arrays (any leading shape, channels last) and work in float32 or float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "white_level",
    "normalise",
    "saturation_mask",
    "correct",
    "estimate_shift",
    "translate",
]


def white_level(
    white: ArrayLike,
    dark: ArrayLike,
    exposure_s: ArrayLike,
    cos_incidence: ArrayLike = 1.0,
    reflectance: ArrayLike = 1.0,
) -> Array:
    """Response of a perfect white diffuser at normal incidence per second of exposure.

    ``(white − dark) / (t · cos θi · r_white)``: the white reference (a Lambertian diffuser of
    reflectance factor `reflectance`, e.g. 0.99 for sintered PTFE) shot at incidence θi and
    exposure `exposure_s` seconds. Per pixel it holds vignetting, the filter's transmission and
    the illumination's fall-off, which :func:`normalise` divides out.

    **Arguments:** `white`, `dark` raw values ``(..., C)``; `exposure_s` seconds; `cos_incidence`
    of the white frame's light; `reflectance` scalar or ``(C,)``.

    **Returns:** ``(..., C)`` raw units per second.
    """
    w = jnp.asarray(white)
    return (w - jnp.asarray(dark, w.dtype)) / (
        jnp.asarray(exposure_s, w.dtype)
        * jnp.asarray(cos_incidence, w.dtype)
        * jnp.asarray(reflectance, w.dtype)
    )


def normalise(raw: ArrayLike, dark: ArrayLike, exposure_s: ArrayLike, level: ArrayLike) -> Array:
    """Reflectance factors ``(raw − dark) / (t · level)`` with `level` from :func:`white_level`.

    A pixel whose white level is not positive (a dead pixel, a dark corner of the white frame)
    gives 0, never inf or NaN; mask it with :func:`saturation_mask`'s companion checks.

    **Arguments:** `raw`, `dark` ``(..., C)``; `exposure_s` seconds (scalar or broadcastable);
    `level` ``(..., C)``.
    """
    r = jnp.asarray(raw)
    lv = jnp.asarray(level, r.dtype)
    ok = lv > 0
    return jnp.where(
        ok,
        (r - jnp.asarray(dark, r.dtype))
        / (jnp.asarray(exposure_s, r.dtype) * jnp.where(ok, lv, 1)),
        0.0,
    )


def saturation_mask(raw: ArrayLike, saturation: ArrayLike) -> Array:
    """True where an observation is usable: finite and below the sensor's `saturation` level
    (raw units, same scale as `raw`). Shape of `raw`."""
    r = jnp.asarray(raw)
    return jnp.isfinite(r) & (r < jnp.asarray(saturation, r.dtype))


@jax.jit
def correct(
    raw: ArrayLike, dark: ArrayLike, exposure_s: ArrayLike, level: ArrayLike, saturation: ArrayLike
) -> tuple[Array, Array]:
    """:func:`normalise` and :func:`saturation_mask` in one compiled call (the per-frame step
    of a capture's preprocessing); also marks pixels whose white level is not positive.

    **Returns:** ``(reflectance factors, usable)``, both of the shape of `raw`.
    """
    r = jnp.asarray(raw)
    ok = saturation_mask(r, saturation) & (jnp.asarray(level, r.dtype) > 0)
    return normalise(r, dark, exposure_s, level), ok


def estimate_shift(reference: ArrayLike, moving: ArrayLike, *, upsample: int = 20) -> Array:
    """Sub-pixel translation of `moving` relative to `reference` by upsampled cross-correlation.

    The cross-correlation (inverse DFT of the cross-power spectrum) peaks at the shift. The
    integer peak is refined by evaluating that inverse DFT on a grid of ``1/upsample`` px around
    it (matrix-multiply DFT, Guizar-Sicairos et al.), free of the bias of a parabola through the
    integer samples. The spectrum is not phase-normalised: low frequencies, where blur and
    interpolation keep the phase linear, carry the weight. Each image is mean-subtracted and
    Hann-windowed, so borders do not dominate.

    **Arguments:** two grey images ``(H, W)`` of the same size (e.g. the open and comb shots
    of one view, averaged over channels); `upsample` the refinement factor.

    **Returns:** ``(dy, dx)`` in pixels (rows down, columns right): ``moving(y, x) ≈
    reference(y − dy, x − dx)``, so :func:`translate` by ``(−dy, −dx)`` registers `moving`.

    *Reference:* M. Guizar-Sicairos, S. T. Thurman, J. R. Fienup, "Efficient subpixel image
    registration algorithms", Opt. Lett. 33 (2008).
    """
    a = jnp.asarray(reference)
    b = jnp.asarray(moving, a.dtype)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(
            f"estimate_shift: expected two (H, W) images of one size, got {a.shape} and {b.shape}"
        )
    H, W = a.shape
    win = jnp.outer(jnp.hanning(H), jnp.hanning(W)).astype(a.dtype)
    fa = jnp.fft.fft2((a - a.mean()) * win)
    fb = jnp.fft.fft2((b - b.mean()) * win)
    R = fb * jnp.conj(fa)
    corr = jnp.real(jnp.fft.ifft2(R))
    k = jnp.argmax(corr)
    wrap = lambda p, n: jnp.where(p > n // 2, p - n, p)
    py, px = wrap(k // W, H), wrap(k % W, W)
    # inverse DFT on a fine grid of +-1 px around the integer peak
    n = 2 * upsample + 1
    off = (jnp.arange(n) - upsample) / upsample
    ys = py + off
    xs = px + off
    ky = jnp.fft.fftfreq(H) * H
    kx = jnp.fft.fftfreq(W) * W
    Ey = jnp.exp(2j * jnp.pi * ys[:, None] * ky[None, :] / H)  # (n, H)
    Ex = jnp.exp(2j * jnp.pi * kx[:, None] * xs[None, :] / W)  # (W, n)
    fine = jnp.real(Ey @ R @ Ex)
    j = jnp.argmax(fine)
    return jnp.stack([ys[j // n], xs[j % n]]).astype(a.dtype)


def translate(image: ArrayLike, shift: ArrayLike) -> Array:
    """Translate an image by ``shift = (dy, dx)`` pixels with bilinear interpolation:
    ``out(y, x) = image(y − dy, x − dx)``, edges clamped.

    **Arguments:** `image` ``(H, W)`` or ``(H, W, C)``; `shift` ``(2,)`` (rows down, columns
    right).
    """
    img = jnp.asarray(image)
    s = jnp.asarray(shift, img.dtype if jnp.issubdtype(img.dtype, jnp.floating) else jnp.float32)
    H, W = img.shape[:2]
    y = jnp.arange(H, dtype=s.dtype)[:, None] - s[0]
    x = jnp.arange(W, dtype=s.dtype)[None, :] - s[1]
    y0, x0 = jnp.floor(y), jnp.floor(x)
    fy, fx = y - y0, x - x0
    iy0 = jnp.clip(y0.astype(jnp.int32), 0, H - 1)
    iy1 = jnp.clip(y0.astype(jnp.int32) + 1, 0, H - 1)
    ix0 = jnp.clip(x0.astype(jnp.int32), 0, W - 1)
    ix1 = jnp.clip(x0.astype(jnp.int32) + 1, 0, W - 1)
    if img.ndim == 3:
        fy, fx = fy[..., None], fx[..., None]
    top = img[iy0, ix0] * (1 - fx) + img[iy0, ix1] * fx
    bot = img[iy1, ix0] * (1 - fx) + img[iy1, ix1] * fx
    return top * (1 - fy) + bot * fy
