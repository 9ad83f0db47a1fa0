"""Photometric stereo: normals and albedo from images under known lights, lights from a mirrored
ball, and height from normals.

Conventions (DESIGN.md §2): orthographic camera looking down −z, view direction ``v = +z``; the
frame has x to the image's right, y to the image's top, z towards the camera. Light directions are
unit vectors from the surface towards the light. Images are flattened to a pixel axis ``P`` by the
caller (``image.reshape(-1, K)``); maps come back in the same pixel order.

Lambertian model ``y_k = ρ · max(n·l_k, 0)``: ``N' = Y L⁺``, ``N = N'/‖N'‖``, ``ρ = ‖N'‖``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from silkjax._linalg import adjugate_sym3

__all__ = [
    "PSResult",
    "normals",
    "lights_from_ball",
    "fit_circle",
    "relative_intensities",
    "height_from_normals",
    "angular_error",
    "specular_free",
]


class PSResult(eqx.Module):
    """Photometric-stereo result, pixels in input order.

    - `normals` ``(P, 3)`` unit normals (``(0, 0, 1)`` where not valid);
    - `albedo` ``(P,)`` or ``(P, B)`` for multi-band input (0 where not valid);
    - `residual` ``(P,)`` RMS of the weighted Lambertian residual over the observations used;
    - `valid` ``(P,)`` bool; `num_used` ``(P,)`` observations used.
    """

    normals: Array
    albedo: Array
    residual: Array
    valid: Array
    num_used: Array


def _solve3(G: Array, r: Array) -> tuple[Array, Array]:
    """Closed-form solve of batched symmetric 3×3 systems ``G x = r`` (``G (..., 3, 3)``,
    ``r (..., 3)``) by the adjugate; returns ``(x, det)``."""
    (A, Bc, C, E, F, I), det = adjugate_sym3(
        G[..., 0, 0], G[..., 0, 1], G[..., 0, 2], G[..., 1, 1], G[..., 1, 2], G[..., 2, 2]
    )
    safe = jnp.where(jnp.abs(det) > 0, det, 1.0)
    x0 = (A * r[..., 0] + Bc * r[..., 1] + C * r[..., 2]) / safe
    x1 = (Bc * r[..., 0] + E * r[..., 1] + F * r[..., 2]) / safe
    x2 = (C * r[..., 0] + F * r[..., 1] + I * r[..., 2]) / safe
    return jnp.stack([x0, x1, x2], axis=-1), det


def _robust_weights(y: Array, low: float, high: float) -> Array:
    """Per pixel, weight 0 on the darkest `low` and brightest `high` fraction of the K
    observations (shadows and highlights), 1 on the rest. ``y (P, K)``. One sort per pixel; ties
    with the cut values are kept."""
    K = y.shape[-1]
    lo = int(np.floor(low * K))
    hi = K - int(np.floor(high * K))
    s = jnp.sort(y, axis=-1)
    return ((y >= s[:, lo : lo + 1]) & (y <= s[:, hi - 1 : hi])).astype(y.dtype)


@eqx.filter_jit
def normals(
    intensities: ArrayLike,
    lights: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    method: str = "lstsq",
    band_weights: ArrayLike | None = None,
    drop_dark: float = 0.4,
    drop_bright: float = 0.1,
    min_observations: int = 3,
) -> PSResult:
    """Per-pixel normals and albedo by Lambertian photometric stereo.

    **Arguments:**

    - `intensities`: ``(P, K)`` grey or ``(P, K, B)`` multi-band observations, linear, already
      divided by each light's intensity.
    - `lights`: unit light directions ``(K, 3)`` (towards the light; x right, y up, z to camera).
    - `weights`: optional ``(P, K)`` observation weights (0 drops a shadowed, saturated or
      specular observation). Without weights and with ``method="lstsq"`` one shared
      pseudo-inverse serves all pixels; with weights every pixel gets its own weighted 3×3 solve
      (closed form).
    - `method`: ``"lstsq"`` (classic least squares) or ``"robust"``: per pixel, drop the darkest
      `drop_dark` and the brightest `drop_bright` fraction of the observations (attached shadows
      and specular highlights of non-Lambertian surfaces such as silk), then solve the weighted
      problem. Combined with `weights` when both are given.
    - `band_weights`: ``(B,)`` weights turning multi-band observations into the grey signal that
      determines the normal (default: equal); the albedo is then fitted per band.
    - `min_observations`: pixels with fewer usable observations are not valid.

    **Returns:** :class:`PSResult`. Every output is finite; invalid pixels get normal
    ``(0, 0, 1)`` and albedo 0.
    """
    y = jnp.asarray(intensities)
    if not jnp.issubdtype(y.dtype, jnp.floating):
        y = y.astype(jnp.float32)
    L = jnp.asarray(lights, y.dtype)
    if y.ndim not in (2, 3):
        raise ValueError(
            f"normals: `intensities` must have shape (P, K) or (P, K, B), got {y.shape}"
        )
    if L.shape != (y.shape[1], 3):
        raise ValueError(
            f"normals: `lights` must have shape ({y.shape[1]}, 3) to match intensities {y.shape}, got {L.shape}"
        )
    if method not in ("lstsq", "robust"):
        raise ValueError(f"normals: `method` must be 'lstsq' or 'robust', got {method!r}")
    multi = y.ndim == 3
    if multi:
        bw = (
            jnp.ones((y.shape[2],), y.dtype)
            if band_weights is None
            else jnp.asarray(band_weights, y.dtype)
        )
        grey = y @ bw / jnp.sum(bw)
    else:
        grey = y
    grey = jnp.where(jnp.isfinite(grey), grey, 0.0)
    w = None if weights is None else jnp.asarray(weights, y.dtype)
    if w is not None and w.shape != grey.shape:
        raise ValueError(f"normals: `weights` must have shape {grey.shape}, got {w.shape}")
    if method == "robust":
        rw = _robust_weights(grey, drop_dark, drop_bright)
        w = rw if w is None else w * rw

    if w is None:
        pinv = jnp.linalg.pinv(L)  # (3, K): one factorisation, P right-hand sides
        n_raw = grey @ pinv.T
        used = jnp.full(grey.shape[:1], grey.shape[1], jnp.int32)
        ok = jnp.ones(grey.shape[:1], bool) & (grey.shape[1] >= min_observations)
        wk = jnp.ones_like(grey)
    else:
        wk = jnp.where(jnp.isfinite(w), jnp.maximum(w, 0.0), 0.0)
        G = jnp.einsum("pk,ki,kj->pij", wk, L, L)
        r = jnp.einsum("pk,pk,ki->pi", wk, grey, L)
        n_raw, det = _solve3(G, r)
        used = jnp.sum(wk > 0, axis=-1).astype(jnp.int32)
        scale = jnp.sum(wk, axis=-1) ** 3 / 27.0
        ok = (used >= min_observations) & (
            jnp.abs(det) > 1e-6 * jnp.maximum(scale, jnp.finfo(y.dtype).tiny)
        )
    rho = jnp.linalg.norm(n_raw, axis=-1)
    ok = ok & (rho > 0) & jnp.all(jnp.isfinite(n_raw), axis=-1)
    n = jnp.where(
        ok[:, None],
        n_raw / jnp.where(rho > 0, rho, 1.0)[:, None],
        jnp.array([0.0, 0.0, 1.0], y.dtype),
    )
    shading = n @ L.T  # (P, K)
    pred = rho[:, None] * shading
    res = jnp.sqrt(
        jnp.sum(wk * (grey - pred) ** 2, axis=-1) / jnp.maximum(jnp.sum(wk, axis=-1), 1.0)
    )
    if multi:
        yb = jnp.where(jnp.isfinite(y), y, 0.0)
        num = jnp.einsum("pk,pk,pkb->pb", wk, shading, yb)
        den = jnp.sum(wk * shading**2, axis=-1)[:, None]
        albedo = jnp.where(ok[:, None], num / jnp.where(den > 0, den, 1.0), 0.0)
    else:
        albedo = jnp.where(ok, rho, 0.0)
    return PSResult(n, albedo, jnp.where(ok, res, 0.0), ok, used)


def angular_error(a: ArrayLike, b: ArrayLike) -> Array:
    """Angle in degrees between unit-vector arrays ``(..., 3)``."""
    d = jnp.sum(jnp.asarray(a) * jnp.asarray(b), axis=-1)
    return jnp.degrees(jnp.arccos(jnp.clip(d, -1.0, 1.0)))


def fit_circle(mask: np.ndarray) -> tuple[float, float, float]:
    """Least-squares circle through the boundary of a binary disc mask ``(H, W)``.

    The boundary is the set of pixel centres on the disc's outline (mask pixels with a 4-neighbour
    outside); the algebraic (Kåsa) fit ``x² + y² + D x + E y + F = 0`` is solved by least squares,
    then the radius is enlarged by half a pixel, since centres of edge pixels lie half a pixel
    inside the true outline. Returns ``(cx, cy, r)`` in pixels (x right, y down, pixel centres at
    integers).
    """
    m = np.asarray(mask, bool)
    if m.ndim != 2 or m.sum() < 10:
        raise ValueError(
            f"fit_circle: `mask` must be a 2-D disc of at least 10 pixels, got shape {m.shape} with {int(m.sum())}"
        )
    pad = np.pad(m, 1)
    inner = pad[1:-1, 1:-1] & pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    ys, xs = np.nonzero(m & ~inner)
    A = np.column_stack([xs, ys, np.ones_like(xs)]).astype(float)
    b = -(xs.astype(float) ** 2 + ys.astype(float) ** 2)
    (D, E, F), *_ = np.linalg.lstsq(A, b, rcond=None)
    cx, cy = -D / 2, -E / 2
    r = np.sqrt(max(cx * cx + cy * cy - F, 0.0))
    return float(cx), float(cy), float(r + 0.5)


def _box_blur(img: np.ndarray, k: int) -> np.ndarray:
    """Mean over a (2k+1)² window, same size (summed-area table, edges clamped)."""
    p = np.pad(img, k, mode="edge").astype(np.float64)
    s = np.pad(p.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    n = 2 * k + 1
    return (s[n:, n:] - s[:-n, n:] - s[n:, :-n] + s[:-n, :-n]) / (n * n)


def _highlight(img: np.ndarray, mask: np.ndarray, radius: float) -> tuple[float, float]:
    """Sub-pixel highlight position: intensity-weighted centroid of the brightest blob."""
    k = max(1, int(round(radius / 60)))
    blurred = np.where(mask, _box_blur(img, k), -np.inf)  # a lone hot pixel cannot win
    y0, x0 = np.unravel_index(np.argmax(blurred), img.shape)
    w = max(3, int(round(radius / 8)))
    ys, xs = np.mgrid[max(0, y0 - w) : y0 + w + 1, max(0, x0 - w) : x0 + w + 1]
    ys, xs = ys[: img.shape[0] - max(0, y0 - w)], xs[:, : img.shape[1] - max(0, x0 - w)]
    win = img[ys, xs] * mask[ys, xs]
    peak = win.max()
    floor = np.median(img[mask])
    level = floor + 0.5 * (peak - floor)
    wt = np.clip(win - level, 0.0, None)
    if wt.sum() <= 0:
        return float(x0), float(y0)
    return float((wt * xs).sum() / wt.sum()), float((wt * ys).sum() / wt.sum())


def lights_from_ball(images: ArrayLike, mask: ArrayLike) -> np.ndarray:
    """Light directions from images of a mirrored (chrome) ball.

    The ball's outline is fitted to the mask boundary (:func:`fit_circle`); in each image the
    highlight is located with sub-pixel accuracy (the brightest blob after a small box blur, so
    stray bright pixels do not count, then the intensity-weighted centroid of the pixels above
    half its peak); the ball normal ``n`` there is reflected about the view ``v = (0, 0, 1)``:
    ``L = 2 (n·v) n − v``.

    **Arguments:** `images` ``(K, H, W)`` (grey, linear or not: only positions matter); `mask`
    ``(H, W)`` true on the ball.

    **Returns:** unit light directions ``(K, 3)``, x right, y up, z towards the camera.
    """
    imgs = np.asarray(images, dtype=np.float64)
    m = np.asarray(mask, bool)
    if imgs.ndim != 3 or imgs.shape[1:] != m.shape:
        raise ValueError(
            f"lights_from_ball: expected images (K, H, W) and mask (H, W), got {imgs.shape} and {m.shape}"
        )
    cx, cy, r = fit_circle(m)
    out = np.zeros((imgs.shape[0], 3))
    v = np.array([0.0, 0.0, 1.0])
    for i, img in enumerate(imgs):
        hx, hy = _highlight(img, m, r)
        nx, ny = (hx - cx) / r, -(hy - cy) / r
        s = nx * nx + ny * ny
        if s > 1:
            nx, ny, s = nx / np.sqrt(s), ny / np.sqrt(s), 1.0
        n = np.array([nx, ny, np.sqrt(1.0 - s)])
        L = 2.0 * n.dot(v) * n - v
        out[i] = L / np.linalg.norm(L)
    return out


def relative_intensities(
    images: ArrayLike, mask: ArrayLike, lights: ArrayLike, normal: ArrayLike = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """Relative light intensities from images of a flat matte (Lambertian) reference.

    For a matte target of normal `normal` the mean brightness over `mask` in image ``k`` is
    ``ρ · e_k · (n · l_k)``; dividing by ``n · l_k`` leaves the intensity ``e_k`` up to the
    common albedo. **Arguments:** `images` ``(K, H, W)`` or ``(K, H, W, C)`` linear; `mask`
    ``(H, W)``; `lights` ``(K, 3)``; `normal` of the reference ``(3,)``.

    **Returns:** intensities ``(K,)`` or ``(K, C)``, scaled to a mean of 1 (divide each image by
    its row before photometric stereo).
    """
    imgs = np.asarray(images, np.float64)
    m = np.asarray(mask, bool)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    cos = np.asarray(lights, float) @ n
    if np.any(cos <= 0.05):
        raise ValueError(
            f"relative_intensities: lights {np.flatnonzero(cos <= 0.05).tolist()} graze or miss the reference (n·l <= 0.05)"
        )
    mean = imgs[:, m].mean(axis=1)  # (K,) or (K, C)
    e = mean / (cos if mean.ndim == 1 else cos[:, None])
    return e / e.mean(axis=0)


def height_from_normals(normal_map: ArrayLike, mask: ArrayLike | None = None) -> Array:
    """Height map from a normal map by Frankot–Chellappa integration (FFT, periodic boundary).

    **Arguments:** `normal_map` ``(H, W, 3)`` (x right, y up, z to camera); `mask` ``(H, W)``
    (outside it the gradients are set to 0).

    **Returns:** heights ``(H, W)`` in pixel units, zero mean over the mask.

    *References:* R. T. Frankot, R. Chellappa, "A method for enforcing integrability in shape
    from shading algorithms", IEEE PAMI 10(4), 1988.
    """
    n = jnp.asarray(normal_map)
    H, W = n.shape[:2]
    nz = jnp.where(jnp.abs(n[..., 2]) > 1e-3, n[..., 2], 1e-3)
    p = -n[..., 0] / nz  # dz/dx (x right)
    q = n[..., 1] / nz  # dz/d(row): y up means rows run towards −y
    if mask is not None:
        mk = jnp.asarray(mask, bool)
        p, q = jnp.where(mk, p, 0.0), jnp.where(mk, q, 0.0)
    wx = jnp.fft.fftfreq(W) * 2 * jnp.pi
    wy = jnp.fft.fftfreq(H) * 2 * jnp.pi
    WX, WY = jnp.meshgrid(wx, wy)
    denom = WX**2 + WY**2
    P, Q = jnp.fft.fft2(p), jnp.fft.fft2(q)
    Z = (-1j * WX * P - 1j * WY * Q) / jnp.where(denom > 0, denom, 1.0)
    Z = jnp.where(denom > 0, Z, 0.0)
    z = jnp.real(jnp.fft.ifft2(Z)).astype(n.dtype)
    if mask is not None:
        mk = jnp.asarray(mask, bool)
        z = jnp.where(mk, z - jnp.sum(jnp.where(mk, z, 0)) / jnp.maximum(jnp.sum(mk), 1), 0.0)
    return z


def specular_free(observations: ArrayLike, source: ArrayLike | None = None) -> tuple[Array, Array]:
    """Specular-free shading of colour observations by the SUV colour-space projection.

    Under the dichromatic model an observation is ``y = a·c + s·e``: diffuse shading ``a`` times
    the surface colour ``c`` plus a specular part ``s`` of the illuminant's colour ``e``. The
    component of ``y`` orthogonal to ``e`` holds no specular reflection, and its length
    ``‖y − (y·ê)ê‖ = a·‖c⊥‖`` is Lambertian shading with albedo ``‖c⊥‖``: photometric stereo on
    it gives normals unbiased by highlights (silk's highlights otherwise tilt them by tens of
    degrees). It needs a coloured surface: the returned `chroma` says how well it is
    conditioned (0 for a grey pixel, where it carries no signal).

    **Arguments:** `observations` ``(..., K, C)`` per light (``C ≥ 2`` bands, linear; after
    white normalisation the illuminant's colour is ``(1, …, 1)``); `source` the illuminant colour
    ``(C,)`` in the same bands (default all ones).

    **Returns:** ``(shading (..., K), chroma (...))`` with chroma the ratio of the summed
    orthogonal to the summed total observation lengths.

    *Reference:* S. P. Mallick, T. Zickler, D. J. Kriegman, P. N. Belhumeur, "Beyond Lambert:
    reconstructing specular surfaces using color", CVPR 2005.
    """
    y = jnp.asarray(observations)
    C = y.shape[-1]
    e = jnp.ones(C, y.dtype) if source is None else jnp.asarray(source, y.dtype)
    e = e / jnp.linalg.norm(e)
    perp = y - (y @ e)[..., None] * e
    shading = jnp.linalg.norm(perp, axis=-1)
    total = jnp.sum(jnp.linalg.norm(y, axis=-1), axis=-1)
    chroma = jnp.sum(shading, axis=-1) / jnp.where(total > 0, total, 1.0)
    return shading, chroma
