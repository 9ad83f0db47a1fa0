"""Sensitivity-free spectral reflectance estimation from multi-band camera responses.

The statistical calibration of the source paper: from M chart patches measured by the camera
(responses ``(M, B)``) and by a spectrophotometer (reference spectra ``(M, 61)``), build

- a PCA basis of the reference spectra: mean ``m (61,)`` and ``N`` basis vectors ``(61, N)``;
- a ridge-regularised matrix from camera features (the responses with an affine term, optionally
  with second-order terms) to basis coefficients,

so that ``Ŝ = m + basis · (Wᵀ φ(c))``. The camera's sensitivity curves are never needed. The basis
size ``N`` and the ridge strength are chosen by exact leave-one-out cross-validation (the held-out
patch is removed from the PCA too), scoring the expected error *including* the noise the images
will carry (`noise_std`), since a calibration that is optimal on noise-free chart means can amplify
pixel noise badly.

Noise regularisation: for responses with independent noise of standard deviation ``σ_b`` the
expected normal equations gain ``M · diag(σ²)`` on the response terms (Tikhonov regularisation by the
noise covariance); for second-order terms the variance of each product is added on the diagonal.

:func:`wiener` is the alternative for users who do know their camera's sensitivities.
"""

from __future__ import annotations

import functools
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from silkjax import colorimetry
from silkjax.colorimetry import WAVELENGTHS

__all__ = [
    "WAVELENGTHS",
    "SpectralCalibration",
    "calibrate",
    "estimate",
    "features",
    "wiener",
    "markov_covariance",
    "rmse",
    "gfc",
    "delta_e00",
    "DEFAULT_RIDGE_GRID",
]

DEFAULT_RIDGE_GRID = tuple([0.0] + [float(x) for x in np.logspace(-9, -1, 17)])
"""Ridge strengths searched by leave-one-out (relative to the mean response power)."""


class SpectralCalibration(eqx.Module):
    """A sensitivity-free spectral calibration (see the module docstring).

    **Fields:**

    - `mean`: mean reference spectrum ``(61,)``.
    - `basis`: PCA basis ``(61, N)``, orthonormal columns.
    - `weights`: feature → coefficient matrix ``(F, N)``; features from :func:`features`.
    - `noise_std`: the per-band noise ``(B,)`` the calibration was regularised for.
    - `ridge`: the ridge strength used (scalar array).
    - `loo_rmse`, `loo_gfc`, `loo_delta_e`: leave-one-out metrics of the chosen setting on the
      noise-free chart responses (mean spectral RMSE, mean GFC, mean CIEDE2000 under D65).
    - `loo_rmse_noisy`: expected LOO spectral RMSE with `noise_std` noise on the responses.
    - `loo_table`: expected LOO RMSE for every (N, ridge) tried, shape ``(N_max, R)``.
    - `ridge_grid`: the ridge strengths tried ``(R,)``.
    - `bands`: band names (static), `degree`: feature order (static, 1 or 2).
    """

    mean: Array
    basis: Array
    weights: Array
    noise_std: Array
    ridge: Array
    loo_rmse: Array
    loo_gfc: Array
    loo_delta_e: Array
    loo_rmse_noisy: Array
    loo_table: Array
    ridge_grid: Array
    bands: tuple[str, ...] = eqx.field(static=True)
    degree: int = eqx.field(static=True, default=1)

    @property
    def n_basis(self) -> int:
        return int(self.basis.shape[1])

    @property
    def n_bands(self) -> int:
        return len(self.bands)


def features(responses: ArrayLike, degree: int = 1) -> Array | np.ndarray:
    """Regression features of responses ``(..., B)``: ``[c_1 … c_B, 1]`` for ``degree=1``, plus
    the products ``c_i c_j`` (i ≤ j) for ``degree=2``. Returns ``(..., F)``: a NumPy array in
    the input's dtype for a NumPy input (host-side users such as the renderer's tints, in
    float64 whatever JAX's precision), a JAX array otherwise."""
    xp = np if isinstance(responses, np.ndarray) else jnp
    c = xp.asarray(responses)
    if degree not in (1, 2):
        raise ValueError(f"features: `degree` must be 1 or 2, got {degree}")
    # static column slices and elementwise products (no gather: XLA fuses them into one loop)
    cols = [c[..., i : i + 1] for i in range(c.shape[-1])]
    parts = [c, xp.ones_like(c[..., :1])]
    if degree == 2:
        idx = itertools.combinations_with_replacement(range(c.shape[-1]), 2)
        parts += [cols[i] * cols[j] for i, j in idx]
    return xp.concatenate(parts, axis=-1)


def _feature_noise(c: Array, sigma: Array, degree: int) -> Array:
    """Mean over patches of each feature's noise variance, ``(F,)`` (diagonal approximation)."""
    B = c.shape[-1]
    var = [sigma**2, jnp.zeros((1,), c.dtype)]
    if degree == 2:
        s2 = sigma**2
        out = []
        for i, j in itertools.combinations_with_replacement(range(B), 2):
            if i == j:
                out.append(jnp.mean(4 * c[:, i] ** 2 * s2[i]) + 2 * s2[i] ** 2)
            else:
                out.append(jnp.mean(c[:, i] ** 2 * s2[j] + c[:, j] ** 2 * s2[i]) + s2[i] * s2[j])
        var.append(jnp.stack(out))
    return jnp.concatenate(var)


def _penalty_mask(n_bands: int, degree: int, dtype) -> Array:
    """1 on the feature terms the ridge penalises, 0 on the intercept."""
    f = features(jnp.zeros((1, n_bands), dtype), degree)[0]
    mask = jnp.ones_like(f)
    return mask.at[n_bands].set(0.0)


def _fit_fold(X, R, w, noise_var, penalty, ridges, n_max):
    """Weighted PCA + ridge solutions for every ridge in one fold. Returns mean, V (61, n_max),
    and W (R, F, n_max)."""
    sw = jnp.sum(w)
    m = jnp.sum(w[:, None] * R, axis=0) / sw
    _, _, vt = jnp.linalg.svd((R - m) * jnp.sqrt(w)[:, None], full_matrices=False)
    V = vt[:n_max].T
    A = (R - m) @ V
    G = (X * w[:, None]).T @ X
    rhs = (X * w[:, None]).T @ A
    scale = jnp.trace(G) / G.shape[0]

    def solve(lam):
        reg = G + jnp.diag(sw * noise_var + lam * scale * penalty)
        return jnp.linalg.solve(reg, rhs)

    return m, V, jax.vmap(solve)(ridges)


def _loo(X, R, noise_var, penalty, ridges, n_max):
    """Exact LOO: per held-out patch i, the prediction error for every (ridge, N).

    Returns err2 ``(M, R, N)`` (squared spectral error, summed over λ, noise included),
    and the noise-free predictions ``(M, R, N, 61)``."""
    M = X.shape[0]

    def fold(i):
        w = jnp.ones((M,), X.dtype).at[i].set(0.0)
        m, V, W = _fit_fold(X, R, w, noise_var, penalty, ridges, n_max)
        a = jnp.einsum("f,rfn->rn", X[i], W)  # (R, N)
        contrib = a[:, :, None] * V.T[None]  # (R, N, 61)
        pred = m + jnp.cumsum(contrib, axis=1)  # prediction with first k+1 vectors
        clean = jnp.sum((pred - R[i]) ** 2, axis=-1)
        noise = jnp.cumsum(jnp.einsum("f,rfn->rn", noise_var, W**2), axis=1)
        return clean + noise, pred

    return jax.vmap(fold)(jnp.arange(M))  # all folds at once (batched SVDs and solves)


def calibrate(
    responses: ArrayLike,
    reference: ArrayLike,
    *,
    noise_std: ArrayLike | None = None,
    n_basis: int | None = None,
    ridge: float | None = None,
    degree: int | None = None,
    bands: tuple[str, ...] | None = None,
    ridge_grid: tuple[float, ...] = DEFAULT_RIDGE_GRID,
    max_basis: int | None = None,
) -> SpectralCalibration:
    """Build a sensitivity-free spectral calibration from chart patches.

    **Arguments:**

    - `responses`: camera responses of the M patches ``(M, B)``, white-normalised reflectance
      factors (dark-subtracted, divided by the white reference).
    - `reference`: the patches' measured reflectance spectra ``(M, 61)`` on :data:`WAVELENGTHS`.
    - `noise_std`: standard deviation of the per-pixel noise the calibration will be applied to,
      one value or per band ``(B,)``, in response units. ``None`` means noise-free.
    - `n_basis`: number of PCA basis vectors N; ``None`` chooses it by leave-one-out.
    - `ridge`: ridge strength (relative to the mean feature power); ``None`` chooses it by LOO
      from `ridge_grid`.
    - `degree`: 1 for responses plus an affine term, 2 to add second-order terms; ``None``
      chooses between them by leave-one-out (second-order terms only pay off with many patches).
    - `bands`: band names (default ``("b0", …)``), kept for I/O and checks.
    - `max_basis`: largest N tried by LOO (default ``min(M − 2, 61, F)`` with F the number of
      features: more basis vectors than features cannot be separated by the regression).

    **Returns:** a :class:`SpectralCalibration` with its LOO metrics.

    Computed in the dtype of the inputs (float64 recommended for calibration: it is small).
    """
    C = jnp.asarray(responses)
    R = jnp.asarray(reference, dtype=C.dtype)
    if C.ndim != 2 or R.ndim != 2 or R.shape[1] != 61 or C.shape[0] != R.shape[0]:
        raise ValueError(
            "calibrate: expected `responses` (M, B) and `reference` (M, 61) with the same M, got "
            f"{C.shape} and {R.shape}"
        )
    M, B = C.shape
    if M < 4:
        raise ValueError(f"calibrate: need at least 4 chart patches, got {M}")
    if not (bool(jnp.all(jnp.isfinite(C))) and bool(jnp.all(jnp.isfinite(R)))):
        raise ValueError("calibrate: `responses` and `reference` must be finite")
    if bands is None:
        bands = tuple(f"b{i}" for i in range(B))
    if len(bands) != B:
        raise ValueError(f"calibrate: {len(bands)} band names for {B} response columns")
    sigma = (
        jnp.zeros((B,), C.dtype)
        if noise_std is None
        else jnp.broadcast_to(jnp.asarray(noise_std, C.dtype), (B,))
    )
    if n_basis is not None and not 1 <= n_basis <= min(M - 2, 61):
        raise ValueError(f"calibrate: `n_basis` must be in [1, {min(M - 2, 61)}], got {n_basis}")
    if degree not in (None, 1, 2):
        raise ValueError(f"calibrate: `degree` must be 1, 2 or None, got {degree}")
    ridges = jnp.asarray(ridge_grid if ridge is None else (ridge,), C.dtype)
    fits = [
        _select(C, R, sigma, d, ridges, n_basis, max_basis)
        for d in ((1, 2) if degree is None else (degree,))
    ]
    deg, table, r_best, k_best, pred, m, basis, weights = min(
        fits, key=lambda f: float(f[1][f[2], f[3]])
    )
    lam = ridges[r_best]
    loo_rmse, loo_gfc, loo_de = _loo_metrics(pred, R)
    return SpectralCalibration(
        mean=m,
        basis=basis,
        weights=weights,
        noise_std=sigma,
        ridge=lam,
        loo_rmse=loo_rmse,
        loo_gfc=loo_gfc,
        loo_delta_e=loo_de,
        loo_rmse_noisy=table[r_best, k_best],
        loo_table=table.T,
        ridge_grid=ridges,
        bands=tuple(bands),
        degree=deg,
    )


def _select(C, R, sigma, degree, ridges, n_basis, max_basis):
    """LOO over (ridge, N) for one feature degree; refit the best on all patches."""
    M, _ = C.shape
    F = features(jnp.zeros((1, C.shape[1]), C.dtype), degree).shape[1]
    n_max = max_basis if max_basis is not None else min(M - 2, 61, F)
    n_max = max(1, min(n_max, M - 2, 61), n_basis or 0)
    table, r_best, k_best, pred, m, V, W = _select_jit(
        C, R, sigma, ridges, degree=degree, n_max=n_max, n_basis=n_basis
    )
    k = int(k_best)
    return degree, table, int(r_best), k, pred, m, V[:, : k + 1], W[:, : k + 1]


@functools.partial(jax.jit, static_argnames=("degree", "n_max", "n_basis"))
def _select_jit(C, R, sigma, ridges, *, degree, n_max, n_basis):
    """One compiled program per (shapes, degree, n_max): features, LOO table, choice, refit and
    the chosen setting's LOO predictions (eager small ops would each compile on first use)."""
    M, B = C.shape
    X = features(C, degree)
    noise_var = _feature_noise(C, sigma, degree)
    penalty = _penalty_mask(B, degree, C.dtype)
    err2, preds = _loo(X, R, noise_var, penalty, ridges, n_max)
    table = jnp.mean(jnp.sqrt(err2 / 61.0), axis=0)  # (R, N): mean per-patch RMSE
    if n_basis is not None:
        r_best, k_best = jnp.argmin(table[:, n_basis - 1]), n_basis - 1
    else:
        r_best, k_best = jnp.divmod(jnp.argmin(table), table.shape[1])
    m, V, W = _fit_fold(
        X, R, jnp.ones((M,), C.dtype), noise_var, penalty, ridges[r_best][None], n_max
    )
    return table, r_best, k_best, preds[:, r_best, k_best], m, V, W[0]


@jax.jit
def _loo_metrics(pred: Array, R: Array) -> tuple[Array, Array, Array]:
    d65 = colorimetry.illuminant("D65")
    return jnp.mean(rmse(pred, R)), jnp.mean(gfc(pred, R)), jnp.mean(delta_e00(pred, R, d65))


@jax.jit
def estimate(calibration: SpectralCalibration, responses: ArrayLike) -> Array:
    """Estimate reflectance spectra from camera responses.

    **Arguments:** a :class:`SpectralCalibration`; `responses` ``(..., B)`` with the bands in the
    calibration's order (any leading shape: patches, or an image ``(H, W, B)``).

    **Returns:** reflectance spectra ``(..., 61)`` on :data:`WAVELENGTHS`, in the dtype of
    `responses`. The estimate is linear and not clipped (slightly negative values can appear on
    very dark, saturated colours).

    Large images on a CPU: one call on a whole image returns a new ``(..., 61)`` array, 61
    floats a pixel, and first touching that much fresh memory can cost more than the
    arithmetic (2048² at once: 0.56 s, of which a fresh 1 GiB array alone is 0.29 s; see
    benchmarks/README.md). Bands of ~65 536 pixels, each used as it comes (``silkjax spectra``
    writes each to the file), take 0.18 s.
    """
    c = jnp.asarray(responses)
    if c.shape[-1] != calibration.n_bands:
        raise ValueError(
            f"estimate: `responses` must have {calibration.n_bands} bands "
            f"({', '.join(calibration.bands)}) on the last axis, got shape {c.shape}"
        )
    dt = c.dtype if jnp.issubdtype(c.dtype, jnp.floating) else jnp.float32
    c = c.astype(dt)
    B = calibration.n_bands
    # one (..., F) x (F, 61) product: the mean spectrum rides on the intercept feature's row
    mtx = calibration.weights @ calibration.basis.T  # (F, 61)
    mtx = mtx.at[B].add(calibration.mean).astype(dt)
    return features(c, calibration.degree) @ mtx


def markov_covariance(rho: float = 0.98, n: int = 61) -> np.ndarray:
    """First-order Markov prior covariance ``K_ij = ρ^|i−j|`` ``(n, n)``, a smoothness prior for
    :func:`wiener` when no training spectra are at hand."""
    i = np.arange(n)
    return rho ** np.abs(i[:, None] - i[None, :])


def wiener(
    responses: ArrayLike,
    system: ArrayLike,
    *,
    prior_mean: ArrayLike,
    prior_cov: ArrayLike,
    noise_std: ArrayLike = 0.0,
) -> Array:
    """Wiener (linear MMSE) estimation with known camera sensitivities.

    ``Ŝ = μ + K Aᵀ (A K Aᵀ + Σ)⁻¹ (c − A μ)`` with ``A`` the white-normalised system matrix.

    **Arguments:**

    - `responses`: white-normalised responses ``(..., B)``.
    - `system`: :func:`silkjax.camera.system_matrix` ``(B, 61)`` (normalised here by each row's
      sum, matching :func:`silkjax.camera.responses`).
    - `prior_mean` ``(61,)`` and `prior_cov` ``(61, 61)``: the spectral prior, e.g. the mean and
      covariance of training spectra, or a constant mean with :func:`markov_covariance`.
    - `noise_std`: response noise, scalar or ``(B,)``.

    **Returns:** spectra ``(..., 61)``.
    """
    c = jnp.asarray(responses)
    a = jnp.asarray(system, c.dtype)
    a = a / jnp.sum(a, axis=1, keepdims=True)
    mu = jnp.asarray(prior_mean, c.dtype)
    K = jnp.asarray(prior_cov, c.dtype)
    if a.shape != (c.shape[-1], 61):
        raise ValueError(f"wiener: `system` must have shape ({c.shape[-1]}, 61), got {a.shape}")
    sig = jnp.broadcast_to(jnp.asarray(noise_std, c.dtype), (a.shape[0],))
    S = a @ K @ a.T + jnp.diag(sig**2)
    gain = jnp.linalg.solve(S, a @ K).T  # (61, B)
    return mu + (c - mu @ a.T) @ gain.T


def rmse(estimated: ArrayLike, reference: ArrayLike) -> Array:
    """Spectral root-mean-square error over the last axis, ``(...)``."""
    d = jnp.asarray(estimated) - jnp.asarray(reference)
    return jnp.sqrt(jnp.mean(d**2, axis=-1))


def gfc(estimated: ArrayLike, reference: ArrayLike) -> Array:
    """Goodness-of-fit coefficient ``|Σ s ŝ| / √(Σ s² Σ ŝ²)`` over the last axis, ``(...)``;
    1 is a perfect shape match."""
    e, r = jnp.asarray(estimated), jnp.asarray(reference)
    num = jnp.abs(jnp.sum(e * r, axis=-1))
    den = jnp.sqrt(jnp.sum(e**2, axis=-1) * jnp.sum(r**2, axis=-1))
    return num / jnp.maximum(den, jnp.finfo(den.dtype).tiny)


def delta_e00(
    estimated: ArrayLike, reference: ArrayLike, illuminant: ArrayLike | None = None
) -> Array:
    """CIEDE2000 between reflectance spectra ``(..., 61)`` seen under `illuminant` ``(61,)``
    (default D65) by the CIE 1931 2° observer, white = the perfect diffuser. Returns ``(...)``."""
    e = colorimetry.illuminant("D65") if illuminant is None else illuminant
    cm = colorimetry.cmfs()
    white = colorimetry.white_xyz(e, cm)
    lab_e = colorimetry.xyz_to_lab(colorimetry.spectra_to_xyz(estimated, e, cm), white)
    lab_r = colorimetry.xyz_to_lab(colorimetry.spectra_to_xyz(reference, e, cm), white)
    return colorimetry.delta_e00(lab_e, lab_r)
