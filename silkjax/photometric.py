"""Photometric stereo: normals and albedo from images under known lights, lights from a mirrored
ball, and height from normals.

Conventions (DESIGN.md §2): orthographic camera looking down −z, view direction ``v = +z``; the
frame has x to the image's right, y to the image's top, z towards the camera. Light directions are
unit vectors from the surface towards the light. Images are flattened to a pixel axis ``P`` by the
caller (``image.reshape(-1, K)``); maps come back in the same pixel order.

Lambertian model ``y_k = ρ · max(n·l_k, 0)``: ``N' = Y L⁺``, ``N = N'/‖N'‖``, ``ρ = ‖N'‖``.
Methods of :func:`normals`: ``"lstsq"`` (the source paper's least squares), ``"trimmed"`` (rank
trimming of the darkest and brightest observations, silkjax's robust method before issue 17),
``"irls"`` (iteratively reweighted least squares with an attached-shadow model and Tukey's
biweight on the residuals), ``"irls_curve"`` (the same IRLS that also fits each pixel's shading
curve, a smooth departure from Lambert's cosine, and divides it out) and ``"robust"`` (the IRLS
whose solves fit the normal and the shading curve jointly; see :func:`normals`).
"""

from __future__ import annotations

import itertools
import math
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from silkjax._linalg import adjugate_sym3

__all__ = [
    "PSResult",
    "normals",
    "lights_from_ball",
    "NotAMirrorBall",
    "BALL_HIGHLIGHT_MAX",
    "fit_circle",
    "relative_intensities",
    "height_from_normals",
    "angular_error",
    "specular_free",
    "METHODS",
    "KERNELS",
    "native_problem",
    "HEIGHT_METHODS",
]


class PSResult(eqx.Module):
    """Photometric-stereo result, pixels in input order.

    - `normals` ``(P, 3)`` unit normals (``(0, 0, 1)`` where not valid);
    - `albedo` ``(P,)`` or ``(P, B)`` for multi-band input (0 where not valid);
    - `residual` ``(P,)`` RMS of the weighted Lambertian residual over the observations used;
    - `valid` ``(P,)`` bool; `num_used` ``(P,)`` observations used.
    - `outlier_fraction` ``(P,)``: fraction of the pixel's usable observations with the light
      above its horizon (predicted ``n·l > shadow``) that the Lambertian fit does not explain
      (``|residual| > 3σ``, :data:`OUTLIER_CUT`, σ the pixel's noise scale): highlights,
      cast shadows, other non-Lambertian readings. Computed the same way for every method.
    - `std_error` ``(P,)``: standard error of the normal's direction in radians,
      ``(s/ρ) · sqrt(tr G⁻¹ − nᵀ G⁻¹ n)``, ``s`` the `residual`, ``G = Σ w l lᵀ`` over the
      observations used
      (noise only: a bias from unmodelled reflection is not in it).
    - `confidence` ``(P,)`` in [0, 1]: ``(1 − outlier_fraction) / (1 + (std_error / 2°)²)``;
      0 where not valid.
    """

    normals: Array
    albedo: Array
    residual: Array
    valid: Array
    num_used: Array
    outlier_fraction: Array
    std_error: Array
    confidence: Array


METHODS = ("lstsq", "trimmed", "irls", "irls_curve", "robust")
"""Methods of :func:`normals`."""

ROBUST_THRESHOLD = 1.5
"""Tukey biweight cut of ``method="robust"`` in units of the pixel's noise scale σ (the RMS
residual of the readings in use with 3 degrees of freedom removed, made consistent for Gaussian
noise by the truncation factor of :func:`_truncated_rms`). Chosen on SYNTHETIC data only
(spheres, 12 and 96 lights; Lambertian with noise, Gaussian and GGX specular lobes of several
widths, Wolff diffuse, soft terminators, ambient, cast shadows, mesoscale self-shadowing, 8-bit
quantisation; 24 scenes): mean error 2.79 deg at 1.5, 2.91 at 2.0, 3.20 at 2.5, 3.57 at 3.0
(trimmed: 5.57, lstsq ~9). Scales without the consistency factor (an unweighted RMS, a
biweight-weighted RMS) were also tried: they shrink below the noise and flag clean readings as
outliers, for no better accuracy (2.78 and 2.87 deg at their best cuts). The DiLiGenT objects
the tests use were not used to choose it."""

ROBUST_SHADOW = 0.05
"""Attached-shadow cut of ``method="robust"``: observations whose predicted shading ``n·l`` is at
most this are left out (the Lambertian ``max(n·l, 0)`` is not linear there). Chosen on
synthetic scenes (an earlier 21-scene set, cut 3 with the weighted scale: 0.0 and 0.05 within
0.2 deg; 0.1 +0.2, 0.2 +0.7 deg)."""

ROBUST_ITERATIONS = 8
"""Reweighting steps of ``"irls"`` and ``"irls_curve"`` (the same earlier synthetic set: 3 steps +0.4 deg,
5 +0.15, 12 -0.06 against 8)."""

JOINT_ITERATIONS = 4
"""Reweighting steps of ``method="robust"`` (the joint solve, :func:`_joint`). Chosen on the
SYNTHETIC scenes of ``benchmarks/choose_ps_robust.py`` only (24 scenes, mean error, with
:data:`JOINT_CURVE_FROM` = 1): 3 steps 2.36 deg, 4 2.27, 5 2.23, 6 2.20, 8 2.18 (the
curve-dividing ``"irls_curve"``, 8 steps: 2.31; it needs 12 to reach 2.24). 4 is the fewest
steps that are better than ``"irls_curve"`` on these scenes; each further step costs about 0.6
of a least-squares solve. These figures predate :data:`ROBUST_CURVE_MIN`: re-run with it, the
same rule would pick 3 steps from step 0 (2.214 deg; 4 steps from 1, kept: 2.185) — not
changed, see benchmarks/README.md, "bench_ps.py", the curve gate."""

JOINT_CURVE_FROM = 1
"""Reweighting step of ``method="robust"`` from which the solves fit the shading curve (the
first solve after the least-squares start is plain). Synthetic scenes as
:data:`JOINT_ITERATIONS`, 4 steps: from step 0 2.29 deg, 1 2.27, 2 2.33 (5 steps: 2.23 / 2.27
from 1 / 2). Unlike ``"irls_curve"`` the joint solve does not lock normals near the biased
least-squares start: noise-free Lambertian spheres with attached shadows
(``tests/test_photometric.py``) are recovered to 0.03 deg from any of these steps. Curve
bound :data:`ROBUST_CURVE` 0.5 instead of 1: 2.43 deg; a ridge on the curve term (its
Schur complement times 1.1 or 1.3): 2.61 / 2.82 deg."""

ROBUST_CURVE = 1.0
"""Bound on the shading-curve parameter ``a`` of ``"irls_curve"`` and ``"robust"``: ``y ≈ ρ f(s)``,
``f(s) = s (1 + a (s − 1))``, ``s = n·l`` (``a > 0``: darker than Lambert at low ``n·l`` and
brighter near the normal, as a broad glossy lobe, a rough or Fresnel-weighted diffuse; ``a < 0``
the reverse). ``|a| ≤ 1`` is exactly the range where ``f`` stays non-negative and increasing on
[0, 1], so 1 is the largest physical bound. Chosen with :data:`ROBUST_CURVE_FROM` on SYNTHETIC
scenes only (``benchmarks/choose_ps_robust.py``, the 24 scenes of :data:`ROBUST_THRESHOLD`):
mean error 2.31 deg at bound 1 from step 2, 2.40 at bound 0.5, 2.52 at 0.25, 2.79 without the
curve (the IRLS of ``method="irls"``); the DiLiGenT objects the tests use were not used to
choose it."""

ROBUST_CURVE_MIN = 8.0
"""Fewest readings in use (the usable weights of the readings the step's biweight keeps,
summed: a count without `weights`) for which a step of ``method="robust"`` fits the shading
curve; pixels with fewer take that step's 3×3 Lambertian solve (``c = 0``, σ with 3 degrees of
freedom). The joint solve has 4 unknowns: with 3–7 readings the curve term absorbs noise and
the normal swings (1 % noise, 12 lights, readings kept at random: with 3 / 5 / 7 readings the
95th percentile error was 25 / 7.4 / 2.4 deg against plain IRLS's 12 / 1.9 / 1.2, some valid
albedos 30-270× the true one). Chosen on the SYNTHETIC scenes of
``benchmarks/choose_ps_robust.py`` only (24 scenes; mean error; the 96-light scenes are the
same at every value): 0 (the curve everywhere, before) 2.274 deg, 5 2.263, 6 2.229, 7 2.199,
**8 2.185**, 9 2.194, 10 2.243, 12 2.553; on the same scenes with each pixel's readings cut
at random to 3–16 (others NaN): 10.26, 9.16, 9.10, 9.11, 9.17, 9.26, 9.34, 9.47 deg. 8 is
twice the unknowns of the joint solve."""

ROBUST_CURVE_FROM = 2
"""Reweighting step of ``"irls_curve"`` from which the shading curve is fitted: the first
steps are plain biweight IRLS, so that the curve does not absorb the attached-shadow bias of the
least-squares start. Synthetic scenes (as :data:`ROBUST_CURVE`, bound 1): from step 1 2.26
deg, 2 2.31, 3 2.38, 4 2.44; from step 0 or 1 the curve locks some normals near the biased
start instead: noise-free Lambertian spheres with attached shadows (12 lights,
``tests/test_photometric.py``) keep errors up to 4.4 deg on 152 of 2000 pixels from step 1, none
above 0.04 deg from step 2, so 2 is the earliest step that recovers exact Lambertian data."""

STOP_WEIGHT = 1e-3
STOP_GAIN = 1e-4
STOP_FRACTION = 1e-3
"""The reweighting of ``"irls"``/``"irls_curve"`` stops before `iterations` steps once, in a block
of pixels (:data:`CHUNK`), at most this fraction of the pixels had a weight moved by more than
:data:`STOP_WEIGHT` or a shading-curve gain by more than :data:`STOP_GAIN` in the last step
(changes that move a normal by well under 0.01 deg; a few pixels whose reading toggles at the
attached-shadow cut do not keep a whole block iterating). Clean blocks stop after 4–5 steps.
``"robust"`` runs its :data:`JOINT_ITERATIONS` steps without a test (a test reads the old and
the new weights, a pass of its own, for a step count that is already small)."""

OUTLIER_CUT = 3.0
"""Residual, in units of the pixel's noise scale σ (the RMS residual of the observations used,
divided by the truncation factor of the robust method's cut), beyond which a reading counts in
:attr:`PSResult.outlier_fraction`. On clean Gaussian noise 3.4 % of the readings exceed it
(24 lights; a Gaussian alone would give 0.3 %: the scale kept by the 1.5σ cut of the robust
solve is still a little below the noise)."""

CONFIDENCE_SCALE = float(np.radians(2.0))
"""Standard error (radians) at which :attr:`PSResult.confidence` halves (a scale, not fitted)."""


def _kth_smallest(y: Array, k: int, steps: int = 32) -> Array:
    """Per row of ``y (P, K)``, a value ``t`` with at most `k` entries below it and at least
    ``k + 1`` at or below it: the ``(k+1)``-th smallest, found by bisection on the value (a
    partial selection: `steps` passes of compare-and-count over K, no sort, which XLA's CPU
    backend runs slowly)."""
    lo = jnp.min(y, axis=-1)
    hi = jnp.max(y, axis=-1)

    def body(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        below = jnp.sum(y < mid[:, None], axis=-1)
        return jnp.where(below <= k, mid, lo), jnp.where(below <= k, hi, mid)

    lo, hi = jax.lax.fori_loop(0, steps, body, (lo, hi))
    # the smallest entry at or above lo is the order statistic (exact up to ties)
    return jnp.min(jnp.where(y >= lo[:, None], y, jnp.inf), axis=-1)


def _trimmed_weights(y: Array, usable: Array, low: float, high: float) -> Array:
    """Per pixel, weight 0 on the darkest `low` and brightest `high` fraction of the K
    observations (shadows and highlights), 1 on the rest, times `usable`. ``y (P, K)``. The cut
    values come from a partial selection (:func:`_kth_smallest`); ties with them are kept."""
    K = y.shape[-1]
    lo = int(np.floor(low * K))
    hi = K - int(np.floor(high * K))
    w = usable
    if lo > 0:
        w = w * (y >= _kth_smallest(y, lo)[:, None])
    if hi < K:
        w = w * (y <= -_kth_smallest(-y, K - hi)[:, None])
    return w


def _shade(x: Array, L: Array) -> Array:
    """``x_p · l_pk`` ``(P, K)`` for ``x (P, 3)`` and shared lights ``(K, 3)`` (one matmul) or
    per-pixel lights ``(P, K, 3)`` (elementwise over (P, K), no reduction over a third axis)."""
    if L.ndim == 2:
        return x @ L.T
    return x[:, 0:1] * L[..., 0] + x[:, 1:2] * L[..., 1] + x[:, 2:3] * L[..., 2]


def _gram(w: Array, L: Array) -> Array:
    """``Σ_k w_pk l_k l_kᵀ`` as the six upper-triangle entries ``(P, 6)`` (one matmul for shared
    lights ``(K, 3)``; six (P, K) reductions for per-pixel lights ``(P, K, 3)``)."""
    i, j = (0, 0, 0, 1, 1, 2), (0, 1, 2, 1, 2, 2)
    if L.ndim == 2:
        return w @ (L[:, i] * L[:, j])
    return jnp.stack([jnp.sum(w * L[..., a] * L[..., b], axis=-1) for a, b in zip(i, j)], -1)


def _back(v: Array, L: Array) -> Array:
    """``Σ_k v_pk l_pk`` ``(P, 3)`` for ``v (P, K)`` and shared or per-pixel lights."""
    if L.ndim == 2:
        return v @ L
    return jnp.stack([jnp.sum(v * L[..., m], axis=-1) for m in range(3)], -1)


def _wsolve(grey: Array, L: Array, w: Array) -> tuple[Array, Array, Array]:
    """Weighted least squares per pixel: ``(x (P, 3), det (P,), gram (P, 6))``; lights
    ``(K, 3)`` or ``(P, K, 3)``."""
    g = _gram(w, L)
    r = _back(w * grey, L)
    (A, Bc, C, E, F, I), det = adjugate_sym3(*(g[:, m] for m in range(6)))
    safe = jnp.where(jnp.abs(det) > 0, det, 1.0)
    x0 = (A * r[:, 0] + Bc * r[:, 1] + C * r[:, 2]) / safe
    x1 = (Bc * r[:, 0] + E * r[:, 1] + F * r[:, 2]) / safe
    x2 = (C * r[:, 0] + F * r[:, 1] + I * r[:, 2]) / safe
    return jnp.stack([x0, x1, x2], axis=-1), det, g


def _rms(w: Array, r: Array, floor: Array, dof: int = 0) -> Array:
    """Weighted RMS of `r` over the last axis, ``Σ w r² / (Σ w − dof)``, at least `floor`."""
    num = jnp.sum(w * r * r, axis=-1)
    return jnp.maximum(jnp.sqrt(num / jnp.maximum(jnp.sum(w, axis=-1) - dof, 1.0)), floor)


def _truncated_rms(c: float) -> float:
    """RMS of a standard normal variable restricted to ``|x| < c``: the RMS residual of the
    readings a cut at ``c σ`` keeps is ``κ σ`` for Gaussian noise, so dividing by κ keeps the
    scale consistent from step to step instead of shrinking below the noise."""
    c = float(c)
    pdf = math.exp(-0.5 * c * c) / math.sqrt(2 * math.pi)
    mass = math.erf(c / math.sqrt(2))
    return math.sqrt(max(1.0 - 2 * c * pdf / mass, 1e-6))


def _curve_slope(a11, a12, a22, r1, r2, curve: float) -> Array:
    """The shading curve's slope ``a`` ``(P,)`` of :func:`_irls`: the 2×2 weighted least squares
    ``[a11 a12; a12 a22] (ρ, ρa) = (r1, r2)`` solved in closed form, ``a = ρa / ρ`` clipped to
    ``|a| ≤ curve``, 0 where the system is singular or ``ρ ≤ 0``."""
    det = a11 * a22 - a12 * a12
    good = (det > 1e-6 * a11 * a22) & (a11 > 0)
    safe = jnp.where(good, det, 1.0)
    rho_c = (a22 * r1 - a12 * r2) / safe
    rho_a = (a11 * r2 - a12 * r1) / safe
    a = jnp.where(good & (rho_c > 0), rho_a / jnp.where(rho_c > 0, rho_c, 1.0), 0.0)
    return jnp.clip(a, -curve, curve)


def _irls(
    grey: Array,
    L: Array,
    usable: Array,
    threshold: float,
    shadow: float,
    iterations: int,
    curve: float = 0.0,
    curve_from: int = 0,
) -> tuple[Array, Array]:
    """Iteratively reweighted least squares, Tukey's biweight on the residual in units of the
    pixel's RMS residual, observations in predicted attached shadow left out; started from
    least squares on every usable observation. With `curve` > 0, from step `curve_from` on,
    each step also fits the pixel's shading curve ``y ≈ ρ s (1 + a (s − 1))`` (``s = n·l`` of
    the current normal, ``|a| ≤ curve``; two linear unknowns ``ρ``, ``ρa``, weighted by the
    step's weights) and divides it out of the observations the next solve sees (the gain
    ``1 / (1 + a (s − 1))``). Returns the final weights and gains ``(P, K)``."""
    dtype = grey.dtype
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)
    kappa = _truncated_rms(threshold)

    def step(i, w, gain):
        yc = grey * gain
        x, _, _ = _wsolve(yc, L, w)
        pred = _shade(x, L)  # ρ n·l
        rho = jnp.linalg.norm(x, axis=-1)
        r = yc - pred
        sigma = _rms(jnp.where(w > 0, usable, 0.0), r, 1e-3 * rho + tiny, 3) / kappa
        u = r / (threshold * sigma[:, None])
        tukey = jnp.square(jnp.maximum(1.0 - u * u, 0.0))
        lit = pred > shadow * rho[:, None]
        w = usable * jnp.where(lit, tukey, 0.0)
        if curve > 0:  # only from step `curve_from` on (a cond: earlier steps skip the work)
            gain = jax.lax.cond(i >= curve_from, fit_gain, lambda *_: gain, w, pred, rho)
        return w, gain

    def fit_gain(w, pred, rho):
        """The shading curve's gains ``1 / (1 + a (s − 1))`` ``(P, K)`` from the step's
        weights and prediction."""
        sh = jnp.clip(pred / jnp.where(rho > 0, rho, 1.0)[:, None], 0.0, 1.0)
        b = sh * (sh - 1.0)
        ws, wb = w * sh, w * b
        # the five sums over K as one matmul against a block of ones (XLA:CPU runs small
        # matmuls faster than reductions fed by products)
        K = grey.shape[-1]
        cat = jnp.concatenate([ws * sh, ws * b, wb * b, ws * grey, wb * grey], axis=-1)
        ones = jnp.repeat(jnp.eye(5, dtype=dtype), K, axis=0)  # (5K, 5)
        m = cat @ ones
        a = _curve_slope(*(m[:, j] for j in range(5)), curve)
        return 1.0 / jnp.maximum(1.0 + a[:, None] * (sh - 1.0), 0.05)

    # stop early once a step changes no weight by more than STOP_WEIGHT and no gain by more than
    # STOP_GAIN anywhere in the block (after the curve has been fitted at least once)
    first = curve_from + 1 if curve > 0 else 1

    def cond(c):
        i, _, _, change = c
        return (i < iterations) & ((i <= first) | (change > 0))

    def body(c):
        i, w, gain, _ = c
        w2, gain2 = step(i, w, gain)
        moved = jnp.max(jnp.abs(w2 - w), axis=-1) > STOP_WEIGHT
        if curve > 0:
            moved = moved | (jnp.max(jnp.abs(gain2 - gain), axis=-1) > STOP_GAIN)
        return i + 1, w2, gain2, (jnp.mean(moved) > STOP_FRACTION).astype(jnp.int32)

    one = jnp.ones_like(grey)
    _, w, gain, _ = jax.lax.while_loop(cond, body, (jnp.int32(0), usable, one, jnp.int32(1)))
    return w, gain


def _monomials(degree: int) -> tuple[tuple[tuple[int, ...], int], ...]:
    """The distinct monomials of `degree` in three variables, as (index tuple, multinomial
    multiplicity): ``Σ_k w_k (l_k·n)^d = Σ_c mult_c · n^c · Σ_k w_k l_k^c``."""
    out = []
    for c in itertools.combinations_with_replacement(range(3), degree):
        cnt = np.bincount(c, minlength=3)
        mult = math.factorial(degree) // int(np.prod([math.factorial(int(x)) for x in cnt]))
        out.append((c, mult))
    return tuple(out)


_M1, _M2, _M3, _M4 = (_monomials(d) for d in (1, 2, 3, 4))


def _moment_rows(L: Array, monomials) -> Array:
    """``(len(monomials), K)``: the products ``l_k^c`` of each monomial for lights ``(K, 3)``."""
    return jnp.stack([jnp.prod(L[:, list(c)], axis=1) for c, _ in monomials], 0)


def _contract(moments: Array, monomials, n: tuple[Array, Array, Array]) -> Array:
    """``Σ_c mult_c · moments_c · n^c`` per pixel: a moment tensor contracted with ``n``."""
    total = 0.0
    for j, (c, mult) in enumerate(monomials):
        t = moments[j] if mult == 1 else moments[j] * float(mult)
        for i in c:
            t = t * n[i]
        total = total + t
    return total


def _irls_t(
    grey: Array,
    L: Array,
    usable: Array,
    threshold: float,
    shadow: float,
    iterations: int,
    curve: float = 0.0,
    curve_from: int = 0,
) -> tuple[Array, Array]:
    """:func:`_irls` for shared lights ``L (K, 3)`` with the block laid out light-major:
    ``grey``, ``usable`` and the returned weights and gains are ``(K, P)``, so every
    elementwise pass runs along the pixels and every sum over the lights is a small matmul
    or a reduction over K rows. The same steps and model as :func:`_irls`, with fewer passes
    over (K, P) (on XLA:CPU each pass costs about the same whatever it computes):

    - the Gram of the new weights is computed at the end of a step, with
      :data:`MOMENT_LIGHTS` or more lights together with the shading curve's five sums as
      moments of the new weights, ``Σ_k w_k (l_k·n)^d = Σ_c mult_c n^c Σ_k w_k l_k^c``
      (d ≤ 4): one (31, K) @ (K, P) matmul on the weights (its first six rows the Gram) and
      one (9, K) @ (K, P) on weights × observations, instead of five products and five
      sums. Exact where a weight is non-zero (there ``0 < n·l ≤ 1``, so the clip of the
      shading is inactive); the sums are grouped differently, so results agree with the
      direct sums to float rounding. With fewer lights the five sums are taken directly
      (ones-row matmuls), which is faster there;
    - the stop test counts, per pixel, the readings whose weight or gain moved (one pass)
      instead of two maxima.
    """
    dtype = grey.dtype
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)
    kappa = _truncated_rms(threshold)
    fit = curve > 0
    LL = _moment_rows(L, _M2)  # (6, K), _gram's order (00, 01, 02, 11, 12, 22)
    K = grey.shape[0]
    moments = fit and K >= MOMENT_LIGHTS
    TA = jnp.concatenate([LL, _moment_rows(L, _M3), _moment_rows(L, _M4)], 0) if moments else LL
    onesK = jnp.ones((1, K), dtype)
    TB = jnp.concatenate([L.T, LL], 0)  # (9, K)
    Lt = L.T
    l0, l1, l2 = L[:, 0:1], L[:, 1:2], L[:, 2:3]

    def step(g, w, gain, fit_now):
        """One step from the Gram `g` ``(6, P)`` of the weights `w` and the gains: the next
        Gram, weights and gains."""
        yc = grey if gain is None else grey * gain
        r = Lt @ (w * yc)  # (3, P)
        (A, Bc, C, E, F, I), det = adjugate_sym3(*(g[j] for j in range(6)))
        safe = jnp.where(jnp.abs(det) > 0, det, 1.0)
        x0 = (A * r[0] + Bc * r[1] + C * r[2]) / safe
        x1 = (Bc * r[0] + E * r[1] + F * r[2]) / safe
        x2 = (C * r[0] + F * r[1] + I * r[2]) / safe
        pred = l0 * x0 + l1 * x1 + l2 * x2  # (K, P)
        rho = jnp.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        res = yc - pred
        m = jnp.where(w > 0, usable, 0.0)
        num = jnp.sum(m * res * res, axis=0)
        den = jnp.sum(m, axis=0)
        floor = 1e-3 * rho + tiny
        sigma = jnp.maximum(jnp.sqrt(num / jnp.maximum(den - 3, 1.0)), floor) / kappa
        u = res / (threshold * sigma)
        tukey = jnp.square(jnp.maximum(1.0 - u * u, 0.0))
        w2 = usable * jnp.where(pred > shadow * rho, tukey, 0.0)
        mA = TA @ w2
        if not fit_now:
            return mA[:6], w2, gain
        safe_rho = jnp.where(rho > 0, rho, 1.0)
        sh = jnp.clip(pred / safe_rho, 0.0, 1.0)
        if moments:
            n = (x0 / safe_rho, x1 / safe_rho, x2 / safe_rho)
            mB = TB @ (w2 * grey)
            s2 = _contract(mA[:6], _M2, n)  # Σ w s²
            s3 = _contract(mA[6:16], _M3, n)  # Σ w s³
            s4 = _contract(mA[16:31], _M4, n)  # Σ w s⁴
            r1 = _contract(mB[:3], _M1, n)  # Σ w s y
            q2 = _contract(mB[3:9], _M2, n)  # Σ w s² y
            # b = s (s − 1): Σ w s b = s3 − s2, Σ w b² = s4 − 2 s3 + s2, Σ w b y = q2 − r1
            sums = (s2, s3 - s2, s4 - 2.0 * s3 + s2, r1, q2 - r1)
        else:  # the five sums directly, each a ones-row matmul
            b = sh * (sh - 1.0)
            ws, wb = w2 * sh, w2 * b
            sums = [(onesK @ t)[0] for t in (ws * sh, ws * b, wb * b, ws * grey, wb * grey)]
        a = _curve_slope(*sums, curve)
        return mA[:6], w2, 1.0 / jnp.maximum(1.0 + a * (sh - 1.0), 0.05)

    first = curve_from + 1 if fit else 1
    # the steps before `curve_from` (plain biweight, gains 1) run in their own loop, the rest
    # with the curve in every step: no conditional inside the loop body (XLA:CPU copies the
    # (K, P) operands of a conditional), the same steps and the same arithmetic
    n0 = min(curve_from, iterations) if fit else 0
    g, w = LL @ usable, usable
    if n0 > 0:
        g, w = jax.lax.fori_loop(0, n0, lambda _, c: step(c[0], c[1], None, False)[:2], (g, w))

    def cond(c):
        i, _, _, _, change = c
        return (i < iterations) & ((i <= first) | (change > 0))

    def body(c):
        i, g, w, gain, _ = c
        g2, w2, gain2 = step(g, w, gain if fit else None, fit)
        moved = jnp.abs(w2 - w) > STOP_WEIGHT
        if fit:
            moved = moved | (jnp.abs(gain2 - gain) > STOP_GAIN)
        count = jnp.sum(moved.astype(dtype), axis=0)  # readings that moved, per pixel
        change = (jnp.mean(count > 0) > STOP_FRACTION).astype(jnp.int32)
        return i + 1, g2, w2, gain2 if fit else gain, change

    one = jnp.ones_like(grey)
    state = (jnp.int32(n0), g, w, one, jnp.int32(1))
    _, _, w, gain, _ = jax.lax.while_loop(cond, body, state)
    return w, gain


def _contract_partial(moments: Array, monomials, n: tuple[Array, Array, Array]) -> list:
    """``Σ_k w_k l_ki (l_k·n)^(d−1)`` for ``i = 0, 1, 2``: the gradient of :func:`_contract`
    with respect to ``n`` divided by the degree ``d``."""
    d = len(monomials[0][0])
    out = [0.0, 0.0, 0.0]
    for j, (c, mult) in enumerate(monomials):
        for i in sorted(set(c)):
            rest = list(c)
            rest.remove(i)
            t = moments[j] * (mult * c.count(i) / d)
            for m in rest:
                t = t * n[m]
            out[i] = out[i] + t
    return out


def _solve_joint(g, r, v, beta, q, curve: float, joint: bool, allow=None):
    """The weighted least squares of :func:`_joint` per pixel in closed form: with ``G`` the
    Gram ``(6, …)`` of the lights (upper triangle), ``r = Σ w y l``, ``v = Σ w b l``,
    ``beta = Σ w b²``, ``q = Σ w b y`` (``b = s (s − 1)``), the 4×4 system
    ``[G v; vᵀ beta] (x, c) = (r, q)`` by its Schur complement: ``u = G⁻¹ r``,
    ``z = G⁻¹ v``, ``c = (q − v·u) / (beta − v·z)``, ``x = u − c z``. ``c`` is clipped to
    ``|c| ≤ curve ρ`` (``|a| ≤ curve``, ``ρ`` the albedo of the unclipped solution), ``x``
    then solved for the clipped ``c`` (exact: ``x = G⁻¹ (r − c v)`` for fixed ``c``); ``c = 0``
    where the complement is singular, and where `allow` (a per-pixel boolean, optional) is
    False: there the 3×3 solve. Without `joint` the 3×3 solve, ``c = 0``. Returns
    ``(x (3 arrays), c, det)``."""
    (A, Bc, C, E, F, I), det = adjugate_sym3(*(g[j] for j in range(6)))
    safe = jnp.where(jnp.abs(det) > 0, det, 1.0)

    def inv(t):
        return (
            (A * t[0] + Bc * t[1] + C * t[2]) / safe,
            (Bc * t[0] + E * t[1] + F * t[2]) / safe,
            (C * t[0] + F * t[1] + I * t[2]) / safe,
        )

    u = inv(r)
    if not joint:
        return u, jnp.zeros_like(u[0]), det
    z = inv(v)
    den = beta - (v[0] * z[0] + v[1] * z[1] + v[2] * z[2])
    good = den > 1e-6 * beta
    if allow is not None:
        good = good & allow
    c = (q - (v[0] * u[0] + v[1] * u[1] + v[2] * u[2])) / jnp.where(good, den, 1.0)
    c = jnp.where(good, c, 0.0)
    x = tuple(u[m] - c * z[m] for m in range(3))
    rho = jnp.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    cc = jnp.clip(c, -curve * rho, curve * rho)
    x = tuple(x[m] + (c - cc) * z[m] for m in range(3))
    return x, cc, det


def _joint(
    grey: Array,
    L: Array,
    usable: Array,
    threshold: float,
    shadow: float,
    iterations: int,
    curve: float,
    curve_from: int,
    curve_min: float = 0.0,
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """The reweighting of ``method="robust"``: Tukey's biweight IRLS with the attached-shadow
    model whose solves, from step `curve_from` on, fit the pixel's shading curve jointly with
    the normal. The model ``y ≈ ρ s + c s (s − 1)`` (``s = n·l``; ``c = ρ a`` of the shading
    curve ``ρ s (1 + a (s − 1))``, ``|a| ≤ curve``) is linear in ``x = ρ n`` and ``c`` once
    the curve's regressor ``b = s (s − 1)`` is taken at the previous step's normal: each step
    is one 4×4 weighted least squares (:func:`_solve_joint`), so the normal and the curve move
    together instead of alternating. Residuals, the noise scale σ, the biweight and the shadow
    cut as in :func:`_irls` (σ with 4 degrees of freedom removed once the curve is fitted).
    The curve is fitted only in pixels whose new weights keep at least `curve_min` readings
    (the usable weights of the readings with weight > 0 summed; :data:`ROBUST_CURVE_MIN`);
    the others take the 3×3 Lambertian solve of that step.

    Direct sums in the input layout: ``grey``, ``usable`` ``(P, K)`` with shared ``(K, 3)``
    or per-pixel ``(P, K, 3)`` lights (see :func:`_joint_t` for the light-major one with
    moments). Returns ``(w (P, K), x (P, 3), c (P,), n_b (P, 3), gram (P, 6), det (P,))``:
    the last step's weights, its solution, and the normal its ``b`` was taken at."""
    dtype = grey.dtype
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)
    kappa = _truncated_rms(threshold)
    x, det, g = _wsolve(grey, L, usable)
    c = jnp.zeros(grey.shape[0], dtype)
    w, nb, dof = usable, x, 3
    for i in range(iterations):
        pred = _shade(x, L)
        rho = jnp.linalg.norm(x, axis=-1)
        s = pred / jnp.where(rho > 0, rho, 1.0)[:, None]
        curv = c[:, None] * s * (s - 1.0)
        m = jnp.where(w > 0, usable, 0.0)
        sigma = _rms(m, (grey - curv) - pred, 1e-3 * rho + tiny, dof) / kappa
        res = grey - pred - curv  # (the same sums as _joint_t's)
        u = res / (threshold * sigma[:, None])
        w = usable * jnp.where(
            pred > shadow * rho[:, None], jnp.square(jnp.maximum(1 - u * u, 0.0)), 0.0
        )
        fitted = curve > 0 and i >= curve_from
        allow = jnp.sum(jnp.where(w > 0, usable, 0.0), axis=-1) >= curve_min
        dof = jnp.where(allow, 4.0, 3.0) if fitted else 3  # that of the next solution
        g = _gram(w, L)
        r = _back(w * grey, L)
        b = jnp.clip(s, 0.0, 1.0)
        b = b * (b - 1.0)
        wb = w * b
        v = _back(wb, L)
        beta = jnp.sum(wb * b, axis=-1)
        q = jnp.sum(wb * grey, axis=-1)
        nb = x / jnp.where(rho > 0, rho, 1.0)[:, None]
        xs, c, det = _solve_joint(g.T, r.T, v.T, beta, q, curve, fitted, allow)
        x = jnp.stack(xs, -1)
    return w, x, c, nb, g, det


def _joint_t(
    grey: Array,
    L: Array,
    usable: Array | None,
    threshold: float,
    shadow: float,
    iterations: int,
    curve: float,
    curve_from: int,
    curve_min: float = 0.0,
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """:func:`_joint` for shared lights ``L (K, 3)``, light-major: ``grey``, ``usable`` and the
    returned weights ``(K, P)``, the per-pixel results with the pixel axis last
    (``x``, ``n_b`` ``(3, P)``, ``gram`` ``(6, P)``). With `usable` None the usable readings
    are the finite ones of `grey` (found inside every pass, no mask is stored). Every sum a
    step needs comes from two matmuls, moments of the new weights ``Σ_k w_k l_k^c`` for the
    monomials of degree 2–4 (31 rows; the first six the Gram) and of weights × observations
    for degree 1–2 (9 rows), contracted with the previous normal (``Σ w s^d l``, ``Σ w s^d``,
    ``Σ w s^d y``; exact, since ``b`` is a polynomial in ``s = n·l``), and the next step's
    noise scale from the same pass (:func:`_joint`): a step is one elementwise pass over the
    block and four matmuls."""
    dtype = grey.dtype
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)
    kappa = _truncated_rms(threshold)
    LL = _moment_rows(L, _M2)
    TA = jnp.concatenate([LL, _moment_rows(L, _M3), _moment_rows(L, _M4)], 0)  # (31, K)
    TB = jnp.concatenate([L.T, LL], 0)  # (9, K)
    l0, l1, l2 = L[:, 0:1], L[:, 1:2], L[:, 2:3]
    onesK = jnp.ones((1, grey.shape[0]), dtype)

    def rowsum(t):  # Σ over the lights as a ones-row matmul (faster than a reduction on XLA:CPU)
        return (onesK @ t)[0]

    if usable is None:
        fin = jnp.isfinite(grey)
        y = jnp.where(fin, grey, 0.0)
        u = fin.astype(dtype)
        uy = y  # 0 where not usable
    else:
        y, u = grey, usable
        uy = u * y
    g = LL @ u
    x, _, det = _solve_joint(g, L.T @ uy, None, None, None, curve, False)
    c = jnp.zeros(grey.shape[1], dtype)
    # the first step's noise scale: the least-squares residuals over the usable readings
    res = y - (l0 * x[0] + l1 * x[1] + l2 * x[2])
    num, den, dof = rowsum(u * res * res), g[0] + g[3] + g[5], 3  # Σ u = tr G (unit lights)
    w, m, nb = u, u, x
    for i in range(iterations):
        pred = l0 * x[0] + l1 * x[1] + l2 * x[2]  # (K, P)
        rho = jnp.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
        inv_rho = 1.0 / jnp.where(rho > 0, rho, 1.0)
        s = pred * inv_rho
        curv = c * s * (s - 1.0)
        if i > 0:  # this solution's residuals over the readings the previous weights kept
            # (written as its own expression, so that XLA:CPU computes it inside this sum
            # instead of storing the residuals for the weights' pass as well)
            r1 = (y - curv) - pred
            num = rowsum(m * r1 * r1)
        sigma = jnp.maximum(jnp.sqrt(num / jnp.maximum(den - dof, 1.0)), 1e-3 * rho + tiny)
        sigma = sigma / kappa
        res = y - pred - curv
        uu = res / (threshold * sigma)
        w = u * jnp.where(pred > shadow * rho, jnp.square(jnp.maximum(1.0 - uu * uu, 0.0)), 0.0)
        m = jnp.where(w > 0, u, 0.0)
        den = rowsum(m)
        fitted = curve > 0 and i >= curve_from
        allow = den >= curve_min  # readings enough to fit the curve too
        dof = jnp.where(allow, 4.0, 3.0) if fitted else 3  # that of the next solution
        mA = (TA if fitted else LL) @ w
        mB = (TB if fitted else L.T) @ (w * y)
        nb = (x[0] * inv_rho, x[1] * inv_rho, x[2] * inv_rho)
        if fitted:
            s1 = _contract_partial(mA[:6], _M2, nb)  # Σ w s l
            s2 = _contract_partial(mA[6:16], _M3, nb)  # Σ w s² l
            v = [s2[m] - s1[m] for m in range(3)]  # Σ w b l
            S2 = _contract(mA[:6], _M2, nb)
            S3 = _contract(mA[6:16], _M3, nb)
            S4 = _contract(mA[16:31], _M4, nb)
            q = _contract(mB[3:9], _M2, nb) - _contract(mB[:3], _M1, nb)  # Σ w b y
            beta = S4 - 2.0 * S3 + S2
            x, c, det = _solve_joint(mA[:6], mB[:3], v, beta, q, curve, True, allow)
        else:
            x, c, det = _solve_joint(mA[:6], mB[:3], None, None, None, curve, False)
        g = mA[:6]
    return w, jnp.stack(x), c, jnp.stack(nb), g, det


def _check_lights(L: np.ndarray, where: str) -> None:
    """Value checks on concrete light directions ``(K, 3)``: finite, non-zero, not coplanar."""
    if not np.all(np.isfinite(L)):
        bad = np.flatnonzero(~np.all(np.isfinite(L), axis=1)).tolist()
        raise ValueError(f"{where}: `lights` rows {bad} are not finite")
    norm = np.linalg.norm(L, axis=1)
    if np.any(norm < 1e-6):
        raise ValueError(
            f"{where}: `lights` rows {np.flatnonzero(norm < 1e-6).tolist()} are zero vectors"
        )
    sv = np.linalg.svd(L / norm[:, None], compute_uv=False)
    if sv[-1] < 1e-3 * sv[0]:
        raise ValueError(
            f"{where}: the {L.shape[0]} light directions are coplanar (singular values "
            f"{np.round(sv, 4).tolist()}): photometric stereo needs at least 3 lights that do "
            "not lie in one plane through the origin"
        )


def _check_pixel_lights(L: np.ndarray, where: str) -> None:
    """:func:`_check_lights` for per-pixel light directions ``(P, K, 3)``: every pixel's K
    directions finite, non-zero and not coplanar (the smallest eigenvalue of the pixel's
    ``Σ l lᵀ / K``, unit directions, against the largest); names the first bad pixels."""
    fin = np.all(np.isfinite(L), axis=(1, 2))
    if not np.all(fin):
        bad = np.flatnonzero(~fin)[:5].tolist()
        raise ValueError(f"{where}: per-pixel `lights` of pixels {bad} are not finite")
    norm = np.linalg.norm(L, axis=-1)
    if np.any(norm < 1e-6):
        bad = np.flatnonzero(np.any(norm < 1e-6, axis=1))[:5].tolist()
        raise ValueError(f"{where}: per-pixel `lights` of pixels {bad} hold zero vectors")
    U = L / norm[..., None]
    ev = np.linalg.eigvalsh(np.einsum("pki,pkj->pij", U, U) / L.shape[1])
    flat = np.sqrt(np.maximum(ev[:, 0], 0.0)) < 1e-3 * np.sqrt(ev[:, 2])
    if np.any(flat):
        bad = np.flatnonzero(flat)
        raise ValueError(
            f"{where}: the {L.shape[1]} per-pixel light directions of {bad.size} pixels "
            f"(first {bad[:5].tolist()}) are coplanar: photometric stereo needs at least 3 "
            "lights that do not lie in one plane through the origin"
        )


def normals(
    intensities: ArrayLike,
    lights: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    method: str = "lstsq",
    band_weights: ArrayLike | None = None,
    drop_dark: float = 0.4,
    drop_bright: float = 0.1,
    threshold: float = ROBUST_THRESHOLD,
    shadow: float = ROBUST_SHADOW,
    iterations: int | None = None,
    curve: float = ROBUST_CURVE,
    curve_from: int | None = None,
    curve_min: float | None = None,
    min_observations: int = 3,
    threads: int | None = None,
    kernel: str = "jax",
) -> PSResult:
    """Per-pixel normals and albedo by Lambertian photometric stereo.

    **Arguments:**

    - `intensities`: ``(P, K)`` grey or ``(P, K, B)`` multi-band observations, linear, already
      divided by each light's intensity. Non-finite entries are left out (weight 0).
    - `lights`: unit light directions ``(K, 3)`` shared by all pixels (towards the light; x
      right, y up, z to camera), ``K ≥ 3`` and not coplanar; or ``(P, K, 3)``, each pixel's own
      directions (a near lamp seen from different surface points); every method works with
      either, per pixel.
    - `weights`: optional ``(P, K)`` observation weights (0 drops a shadowed, saturated or
      specular observation). Without weights and with ``method="lstsq"`` one shared
      pseudo-inverse serves all pixels; otherwise every pixel gets its own weighted 3×3 solve
      (closed form).
    - `method`:
        - ``"lstsq"``: least squares (the source paper's method);
        - ``"trimmed"``: per pixel, drop the darkest `drop_dark` and the brightest `drop_bright`
          fraction of the observations (by a partial selection), then least squares;
        - ``"irls"``: iteratively reweighted least squares. Started from least squares on
          every usable observation; each of `iterations` steps leaves out the observations in
          the current normal's attached shadow (``n·l ≤ shadow``) and weights the others by
          Tukey's biweight ``(1 − (r / (threshold·σ))²)²`` (0 beyond), ``r`` the Lambertian
          residual and σ the pixel's RMS residual over the observations the previous step
          used, so highlights and cast shadows get weight 0 and the cut tightens as the fit
          improves. No order statistics.
        - ``"irls_curve"`` (``"robust"`` until the joint solve replaced it): ``"irls"`` with a
          smooth attached-shadow and low-frequency reflectance model. From step `curve_from`
          on, each step also fits the pixel's shading curve ``y ≈ ρ s (1 + a (s − 1))``
          (``s = n·l`` of the current normal, two linear unknowns by weighted least squares,
          ``|a| ≤ curve``) and divides it out of the observations before the next Lambertian
          solve: a broad glossy lobe or a diffuse darker than Lambert towards the terminator
          (rough, Fresnel-weighted) no longer tilts the normal, while sparse highlights and
          cast shadows are still cut by the biweight. Normal and curve alternate, so it
          converges slowly (8 steps by default, still improving at 12).
        - ``"robust"`` (issue 17): the same model, ``y ≈ ρ s + c s (s − 1)`` (``c = ρ a``),
          with the normal and the curve in ONE weighted least squares per step: with the
          curve's regressor ``s (s − 1)`` taken at the previous step's normal the model is
          linear in ``ρ n`` and ``c``, a 4×4 solve per pixel in closed form
          (:func:`_joint`); the first solve after the least-squares start is the plain
          Lambertian one (`curve_from` 1). Converges in fewer steps (4 by default) to a
          more accurate fit (DiLiGenT cat 5.4 against 6.7 deg). Residuals, outlier fractions
          and the confidence are those of the linearised observations (the fitted curve term
          taken out). All hyper-parameters were chosen on synthetic data only
          (:data:`ROBUST_THRESHOLD`, :data:`ROBUST_CURVE`, :data:`JOINT_ITERATIONS`).
      Combined with `weights` when both are given.
    - `band_weights`: ``(B,)`` weights turning multi-band observations into the grey signal that
      determines the normal (default: equal); the albedo is then fitted per band.
    - `threshold`, `shadow`, `iterations`: biweight cut (units of σ), attached-shadow cut and
      reweighting steps of ``"irls"``/``"irls_curve"``/``"robust"`` (default
      :data:`ROBUST_ITERATIONS`, for ``"robust"`` :data:`JOINT_ITERATIONS`); `curve` (in
      [0, 1]) and `curve_from`: the shading-curve bound and first step of ``"irls_curve"``
      and ``"robust"`` (default :data:`ROBUST_CURVE_FROM`, for ``"robust"``
      :data:`JOINT_CURVE_FROM`; ``curve=0`` gives the plain IRLS); `curve_min`: ``"robust"``
      fits the curve only in pixels whose current weights keep at least this many readings
      (default :data:`ROBUST_CURVE_MIN`, 8: twice the joint solve's unknowns), the others
      take the Lambertian step.
    - `min_observations`: pixels with fewer usable observations are not valid.
    - `threads`: pixel groups computed concurrently for concrete (not traced) input, each
      group its own call of the same jitted program from its own thread (XLA:CPU runs one
      program's independent blocks one after another). Default
      ``SILKJAX_PS_THREADS`` if set (>= 1), else the CPUs this process may run on (at most
      :data:`MAX_THREADS`). Groups are whole blocks, at least :data:`MIN_GROUP_BLOCKS` each
      (least squares :data:`MIN_GROUP_BLOCKS_LSTSQ`),
      so the results are bitwise those of one call; small inputs, and every call under a
      trace (jit, vmap, grad), run as one program. A speed setting only: it pays where the
      cores are free (DiLiGenT cat, 2-core machine at load 0.3-1.7: robust 1.8x, lstsq 1.3x faster
      than one program); on a machine loaded by other work it gains nothing (robust) or costs
      (lstsq, memory-bound: up to 1.35x slower at load 4 on 2 cores); set ``threads=1``
      there.
    - `kernel`: ``"jax"`` (the default and the reference: the pure-JAX kernels above),
      ``"native"`` or ``"auto"``. ``"native"`` runs ``method="robust"`` in the optional C++
      kernel of :mod:`silkjax.native` (compiled with the system C++ compiler on first use,
      cached; ``ps_robust.cc``): the same start, joint IRLS, cuts and diagnostics, with the sums
      taken directly per pixel, several pixels per SIMD vector, the pixels spread over
      `threads` threads (default ``SILKJAX_NATIVE_THREADS`` if set, else the CPUs this
      process may run on). It covers one band or several (the grey solve natively, then the
      per-band albedo from its shading), with or without `weights`, float32 and float64, on
      host (concrete) arrays; results agree with the JAX path to float rounding (float64: to
      ~1e-11 deg; float32: normals ~3e-3 deg at the 99th percentile, both float32 paths
      being that far from the float64 result), except where a reading tips at a cut (a few
      pixels in 10 000 change `num_used`), and invalid pixels always get the normal
      ``(0, 0, 1)``. Measured on the 2-core CI machine, DiLiGenT ball / cat (96 lights), one
      thread: 3.5x / 4.6x NumPy's lstsq, 3.6-3.8x the JAX robust path (~4-5 ns of CPU per
      reading); see benchmarks/README.md, "bench_ps.py". Other methods, per-pixel lights,
      float16/bfloat16 intensities and traced input (jit, vmap, grad) raise a ``ValueError``
      naming them; a kernel that cannot be built raises
      :class:`silkjax.native.NativeUnavailableError` saying why. ``"auto"``: the native
      kernel where it covers the call, runs on a CPU backend and can be built, else JAX.

    **Returns:** :class:`PSResult`. Every output is finite; invalid pixels get normal
    ``(0, 0, 1)``, albedo 0 and confidence 0.

    **Raises:** `ValueError` for bad shapes, an unknown method, fewer than 3 lights, no pixels,
    and (for concrete arrays) non-finite, zero or coplanar light directions.

    *References:* R. J. Woodham, "Photometric method for determining surface orientation from
    multiple images", Opt. Eng. 19(1), 1980 (least squares). P. W. Holland, R. E. Welsch,
    "Robust regression using iteratively reweighted least-squares", Comm. Stat. 6(9), 1977, and
    A. E. Beaton, J. W. Tukey, "The fitting of power series ...", Technometrics 16(2), 1974
    (biweight). A per-pixel monotone shading curve as the departure from Lambert: S. Ikehata,
    K. Aizawa, "Photometric stereo using constrained bivariate regression for general isotropic
    surfaces", CVPR 2014 (here its one-parameter quadratic, inside the IRLS); Y. Mukaigawa,
    Y. Ishii, T. Shakunaga, "Analysis of photometric factors based on photometric
    linearization", JOSA A 24(10), 2007 (dividing a fitted reflectance factor out before a
    linear solve). Robust photometric stereo as outlier rejection: S. Ikehata, D. Wipf, Y.
    Matsushita, K. Aizawa, "Robust photometric stereo using sparse regression", CVPR 2012; L.
    Wu et al., "Robust photometric stereo via low-rank matrix completion and recovery", ACCV
    2010.
    """
    if kernel not in KERNELS:
        raise ValueError(f"normals: `kernel` must be one of {KERNELS}, got {kernel!r}")
    # the native kernel reads a NumPy input in place (no copy to a JAX buffer first)
    y = intensities if kernel != "jax" and isinstance(intensities, np.ndarray) else None
    y = jnp.asarray(intensities) if y is None else y
    if y.ndim not in (2, 3):
        raise ValueError(
            f"normals: `intensities` must have shape (P, K) or (P, K, B), got {y.shape}"
        )
    if jnp.shape(lights) not in ((y.shape[1], 3), (y.shape[0], y.shape[1], 3)):
        raise ValueError(
            f"normals: `lights` must have shape ({y.shape[1]}, 3) (shared) or "
            f"({y.shape[0]}, {y.shape[1]}, 3) (per pixel) to match intensities {y.shape}, got "
            f"{jnp.shape(lights)}"
        )
    if method not in METHODS:
        raise ValueError(f"normals: `method` must be one of {METHODS}, got {method!r}")
    if y.shape[1] < 3:
        raise ValueError(
            f"normals: photometric stereo needs at least 3 lights, got K = {y.shape[1]}"
        )
    if iterations is None:
        iterations = JOINT_ITERATIONS if method == "robust" else ROBUST_ITERATIONS
    if curve_from is None:
        curve_from = JOINT_CURVE_FROM if method == "robust" else ROBUST_CURVE_FROM
    if not 0.0 <= curve <= 1.0 or curve_from < 0 or iterations < 1:
        raise ValueError(
            "normals: `curve` must be in [0, 1], `curve_from` >= 0 and `iterations` >= 1, got "
            f"{curve}, {curve_from}, {iterations}"
        )
    if y.shape[0] == 0:
        raise ValueError(
            "normals: no pixels (P = 0): the mask or the valid observations select nothing"
        )
    if not isinstance(lights, jax.core.Tracer):
        if len(jnp.shape(lights)) == 2:
            _check_lights(np.asarray(lights, np.float64), "normals")
        else:
            _check_pixel_lights(np.asarray(lights, np.float64), "normals")
    kw = dict(
        method=method,
        drop_dark=drop_dark,
        drop_bright=drop_bright,
        threshold=threshold,
        shadow=shadow,
        iterations=iterations,
        curve=curve,
        curve_from=curve_from,
        curve_min=ROBUST_CURVE_MIN if curve_min is None else float(curve_min),
        min_observations=min_observations,
    )
    traced = any(isinstance(a, jax.core.Tracer) for a in (y, lights, weights, band_weights))
    per_pixel = len(jnp.shape(lights)) == 3
    if kernel != "jax":
        why = _native_problem(method, per_pixel, traced, y.dtype)
        if why is None and kernel == "auto":
            why = native_problem(method)
        if why is None:
            return _normals_native(y, lights, weights, band_weights, threads=threads, **kw)
        if kernel == "native":
            raise ValueError(f"normals(kernel='native'): {why}; use kernel='jax'")
        y = jnp.asarray(y)
    bounds = [] if traced else _groups(y.shape, method, per_pixel, weights is not None, threads)
    if len(bounds) < 2:
        return _normals(y, lights, weights, band_weights, **kw)

    def group(b):
        lo, hi = b
        sl = lambda a: None if a is None else a[lo:hi]  # noqa: E731
        res = _normals(
            y[lo:hi], sl(lights) if per_pixel else lights, sl(weights), band_weights, **kw
        )
        return jax.block_until_ready(res)

    # a pool per call (no state kept between calls); the first group runs in this thread
    with ThreadPoolExecutor(len(bounds) - 1) as pool:
        rest = [pool.submit(group, b) for b in bounds[1:]]
        parts = [group(bounds[0])] + [f.result() for f in rest]
    return _concat(parts)


KERNELS = ("jax", "native", "auto")
"""`kernel` choices of :func:`normals`."""


def _native_dtype(dtype) -> np.dtype | None:
    """The dtype the native kernel computes in for intensities of `dtype`, as the JAX path
    does (:func:`_normals`: a float dtype kept, JAX-canonicalised, i.e. float64 is float32
    unless x64 is enabled; any other, integers and bool, float32), or None where that is not
    float32 or float64 (float16, bfloat16: the JAX path computes in them)."""
    dt = np.dtype(dtype)
    dt = jax.dtypes.canonicalize_dtype(dt if jnp.issubdtype(dt, jnp.floating) else np.float32)
    dt = np.dtype(dt).newbyteorder("=")
    return dt if dt in (np.dtype(np.float32), np.dtype(np.float64)) else None


def _native_problem(method: str, per_pixel: bool, traced: bool, dtype=None) -> str | None:
    """Why the native kernel does not cover this call (one clause), or None."""
    if dtype is not None and _native_dtype(dtype) is None:
        return (
            f"{np.dtype(dtype).name} intensities are not supported (float32 or float64; "
            "integers run in float32)"
        )
    if method != "robust":
        return f"only method='robust' has a native kernel, not method={method!r}"
    if per_pixel:
        return (
            "per-pixel lights (P, K, 3) are not supported, only lights (K, 3) shared by all pixels"
        )
    if traced:
        return (
            "traced input (under jit, vmap or grad) is not supported: the kernel runs on host "
            "arrays"
        )
    return None


def native_problem(method: str = "robust") -> str | None:
    """Why :func:`normals` with ``kernel="auto"`` would leave `method` (shared lights, host
    arrays) to JAX, as one clause: a method without a native kernel, JAX's default device not
    a CPU, or a native kernel that cannot be built here, saying why (this builds and loads it
    on a machine's first use); None where the native kernel runs."""
    why = _native_problem(method, False, False)
    if why is not None:
        return why
    if jax.default_backend() != "cpu":
        return f"JAX's default device is a {jax.default_backend()}"
    from silkjax import native

    try:
        native.ps_require()
    except native.NativeUnavailableError as e:  # why, for the run's log and summary.json
        return "the native kernel is not available: " + str(e).removeprefix("silkjax.native: ")
    return None


def _normals_native(
    y,
    lights,
    weights,
    band_weights,
    *,
    threads: int | None,
    method: str,
    threshold: float,
    shadow: float,
    iterations: int,
    curve: float,
    curve_from: int,
    curve_min: float,
    min_observations: int,
    **_,
) -> PSResult:
    """``method="robust"`` through the native kernel (:func:`silkjax.native.ps_robust_arrays`):
    the inputs prepared as :func:`_normals` prepares them (dtype, unit lights, the grey signal
    of several bands), the kernel on host arrays, the results as a :class:`PSResult`. Raises
    :class:`silkjax.native.NativeUnavailableError` where the kernel cannot be built."""
    from silkjax import native

    dt = _native_dtype(y.dtype)
    L = jnp.asarray(lights, dt)
    L = np.asarray(L / jnp.linalg.norm(L, axis=-1, keepdims=True))
    bands = None
    if np.ndim(y) == 3:
        yj = jnp.asarray(y, dt)
        bw = jnp.ones((yj.shape[2],), dt) if band_weights is None else jnp.asarray(band_weights, dt)
        grey = np.asarray(yj @ bw / jnp.sum(bw))
        bands = np.asarray(yj)
    else:
        grey = np.asarray(y, dt)
    w = None
    if weights is not None:
        w = np.asarray(weights, dt)
        if w.shape != grey.shape:
            raise ValueError(f"normals: `weights` must have shape {grey.shape}, got {w.shape}")
    n = native.threads() if threads is None else ps_threads(threads)
    out = native.ps_robust_arrays(
        grey,
        L,
        w,
        bands,
        threshold=threshold,
        shadow=shadow,
        iterations=iterations,
        curve=curve,
        curve_from=curve_from,
        curve_min=curve_min,
        min_observations=min_observations,
        kappa=_truncated_rms(threshold),
        outlier_cut=OUTLIER_CUT,
        confidence_scale=CONFIDENCE_SCALE,
        threads=n,
    )
    return PSResult(**jax.device_put(out))  # one transfer call for the eight arrays


MAX_THREADS = 8
"""Most pixel groups :func:`normals` computes concurrently by default."""

MIN_GROUP_BLOCKS = 4
"""Fewest blocks per pixel group of :func:`normals` (below it, one program), least squares:
:data:`MIN_GROUP_BLOCKS_LSTSQ`. Measured on the 2-core CI machine, robust at 96 lights (1024-px
blocks), 2 groups against one call: 2 blocks each 0.98x, 4 blocks 1.08x at load 1.8 (at load
3: 0.92-0.96x; 8 blocks each 1.09-1.48x): see benchmarks/README.md, "bench_ps.py"."""

MIN_GROUP_BLOCKS_LSTSQ = 8
""":data:`MIN_GROUP_BLOCKS` for ``"lstsq"`` (2048-px blocks at 96 lights, memory-bound): 2
groups against one call, 1 block each 0.54x, 2 blocks 0.80x, 4 blocks 0.90-1.05x at load
1.4-1.8; DiLiGenT cat (11 blocks each) 1.11-1.31x."""


def ps_threads(threads: int | None = None) -> int:
    """Pixel groups :func:`normals` computes concurrently: `threads` if given, else
    ``SILKJAX_PS_THREADS`` if set, else the CPUs this process may run on (at most
    :data:`MAX_THREADS`). Raises `ValueError` unless it is a positive integer."""
    from silkjax._cpus import env_threads, usable_cpus

    if threads is None:
        n = env_threads("SILKJAX_PS_THREADS")
        return min(usable_cpus(), MAX_THREADS) if n is None else n
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"normals: `threads` must be a positive integer, got {threads!r}")
    return threads


def _block_pixels(K: int, method: str, per_pixel: bool, weighted: bool, multi: bool) -> int:
    """Pixels per block of :func:`_normals` for a large input (as its code picks them)."""
    c = CHUNK * CHUNK_LIGHTS // max(K, CHUNK_LIGHTS)
    if method == "robust" and not per_pixel and not weighted and not multi:
        c = min(max(ROBUST_BLOCK * 96 // K, 1), c)
    return c


def _groups(shape, method, per_pixel, weighted, threads) -> list[tuple[int, int]]:
    """``[(start, stop)]`` pixel groups of :func:`normals`: whole blocks, the first groups
    of equal size (one compiled shape), the last one the rest (at least as many blocks);
    ``[]`` where one program is run."""
    P, K = shape[0], shape[1]
    n = ps_threads(threads)
    c = _block_pixels(K, method, per_pixel, weighted, len(shape) == 3)
    nb = -(-P // c)
    g = min(n, nb // (MIN_GROUP_BLOCKS_LSTSQ if method == "lstsq" else MIN_GROUP_BLOCKS))
    # the last group keeps at least one whole block (a shorter input gets shorter blocks)
    while g >= 2 and P - (g - 1) * (nb // g) * c < c:
        g -= 1
    if g < 2:
        return []
    size = (nb // g) * c
    starts = [i * size for i in range(g)]
    return [(s, starts[i + 1] if i + 1 < g else P) for i, s in enumerate(starts)]


@jax.jit
def _concat(parts):
    return jax.tree.map(lambda *a: jnp.concatenate(a), *parts)


CHUNK = 16384
"""Pixels per block of :func:`normals` at up to :data:`CHUNK_LIGHTS` lights (more lights: fewer
pixels, the same number of observations per block): every method's passes over a block stay in
cache (measured on the 2-core CI machine: 2.3x faster than whole-image passes for the robust
method at 1024² x 12 lights; at 96 lights, 2048-pixel blocks run the robust method on the
DiLiGenT ball and cat 2.3-2.9x faster than 16 384-pixel ones, least squares 1.8-2.3x)."""

CHUNK_LIGHTS = 12

MOMENT_LIGHTS = 32
"""From this many shared lights on, the ``"irls_curve"`` shading-curve sums come from moments
(see :func:`_irls_t`). A speed switch only (results agree to float rounding). Measured on the
2-core CI machine under load: at 12 lights (2048² px) direct sums 4.52 s against moments 5.40
s; at 96 (DiLiGenT ball and cat) moments 115 / 364 ms against direct 122 / 445 ms. The
crossover between 12 and 96 lights was not measured."""


@eqx.filter_jit
def _normals(
    y: Array,
    lights: ArrayLike,
    weights: ArrayLike | None,
    band_weights: ArrayLike | None,
    *,
    method: str,
    drop_dark: float,
    drop_bright: float,
    threshold: float,
    shadow: float,
    iterations: int,
    curve: float,
    curve_from: int,
    curve_min: float,
    min_observations: int,
) -> PSResult:
    if not jnp.issubdtype(y.dtype, jnp.floating):
        y = y.astype(jnp.float32)
    L = jnp.asarray(lights, y.dtype)
    L = L / jnp.linalg.norm(L, axis=-1, keepdims=True)
    per_pixel = L.ndim == 3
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
    w_in = None
    if weights is not None:
        w_in = jnp.asarray(weights, y.dtype)
        if w_in.shape != grey.shape:
            raise ValueError(f"normals: `weights` must have shape {grey.shape}, got {w_in.shape}")
    shared = method == "lstsq" and weights is None and not per_pixel
    pinv = None if per_pixel else jnp.linalg.pinv(L)  # (3, K)
    # the robust method on one band with shared lights and no weights runs light-major (K, c)
    # from start to end (:func:`_robust_light_major`): the raw grey transposed once for the
    # whole input instead of a transpose inside the block, which XLA:CPU fuses into, and so
    # repeats in, every pass that reads the block
    light_major = method == "robust" and not per_pixel and weights is None and not multi
    # the other methods find the usable observations inside the block (no whole-image passes
    # before it: least squares 1.5-2x faster at 96 lights, the same results), except the
    # IRLS methods and the robust method with weights or bands, whose blocks get them
    # prepared for the whole input as before: a different fusion there changes XLA:CPU's
    # rounding in the dots, which their reweighting amplifies (tested: the same results)
    prepared = method in ("irls", "irls_curve") or (
        method == "robust" and (weights is not None or multi)
    )
    if prepared:
        finite = jnp.isfinite(grey)
        grey = jnp.where(finite, grey, 0.0)
        if w_in is None:
            w_in = finite.astype(y.dtype)
        else:
            w_in = jnp.where(jnp.isfinite(w_in), jnp.maximum(w_in, 0.0), 0.0) * finite

    def usable_of(g_raw, w_raw):
        """The block's observations with non-finite ones set to 0, and their usable weights
        (the given weights clipped at 0, 0 where either is not finite). Elementwise, inside
        the block: no whole-image pass before the blocks."""
        finite = jnp.isfinite(g_raw)
        g = jnp.where(finite, g_raw, 0.0)
        if w_raw is None:
            return g, finite.astype(g.dtype)
        return g, jnp.where(jnp.isfinite(w_raw), jnp.maximum(w_raw, 0.0), 0.0) * finite

    def block(args):
        opts = (threshold, shadow, iterations, curve, curve_from, curve_min)
        if prepared:
            g_, u_ = args["grey"], args["weights"]
        else:
            g_, u_ = usable_of(args["grey"], args.get("weights"))
        gain = None
        L = args["lights"] if per_pixel else L_shared
        if shared:
            # one pseudo-inverse for the block; a non-finite observation needs per-pixel solves
            x, det, gram = jax.lax.cond(
                jnp.all(u_ > 0), lambda: _pinv_solve(g_, L, pinv), lambda: _wsolve(g_, L, u_)
            )
            wk = u_
        else:
            if method == "lstsq":
                wk = u_
            elif method == "trimmed":
                wk = _trimmed_weights(g_, u_, drop_dark, drop_bright)
            elif method == "robust":
                if not per_pixel and not multi:  # light-major from start to end
                    wk, x, a, nb, gram, det = _joint_t(g_.T, L, u_.T, *opts)
                    fin = (threshold, shadow, min_observations)
                    out = _finish_t(g_.T, L, u_.T, wk, x, a, nb, det, gram, *fin)
                    return (out[-1],) + out[:-1]
                if per_pixel:
                    wk, x, a, nb, gram, det = _joint(g_, L, u_, *opts)
                else:
                    wk, x, a, nb, gram, det = _joint_t(g_.T, L, u_.T, *opts)
                    wk, x, nb, gram = wk.T, x.T, nb.T, gram.T
                # the linearised observations: the fitted curve term c s (s − 1) taken out
                sb = jnp.clip(_shade(nb, L), 0.0, 1.0)
                g_ = g_ - a[:, None] * sb * (sb - 1.0)
                if multi:  # the same curve as a gain on each band: 1 / (1 + a (s − 1))
                    rho = jnp.linalg.norm(x, axis=-1)
                    a = a / jnp.where(rho > 0, rho, 1.0)
                    gain = 1.0 / jnp.maximum(1.0 + a[:, None] * (sb - 1.0), 0.05)
            else:
                c = curve if method == "irls_curve" else 0.0
                if per_pixel:
                    wk, gain = _irls(g_, L, u_, threshold, shadow, iterations, c, curve_from)
                else:
                    wk, gain = _irls_t(g_.T, L, u_.T, threshold, shadow, iterations, c, curve_from)
                    wk, gain = wk.T, gain.T
                g_ = g_ * gain
            if method != "robust":
                x, det, gram = _wsolve(g_, L, wk)
        out = _finish(g_, L, u_, wk, x, det, gram, threshold, shadow, min_observations)
        albedo, shading = out[0], out[-1]
        if multi:
            yb = jnp.where(jnp.isfinite(args["bands"]), args["bands"], 0.0)
            if gain is not None:
                yb = yb * gain[..., None]
            num = jnp.einsum("pk,pk,pkb->pb", wk, shading, yb)
            den = jnp.sum(wk * shading**2, axis=-1)[:, None]
            albedo = jnp.where(out[2][:, None], num / jnp.where(den > 0, den, 1.0), 0.0)
        return (out[-2], albedo) + out[1:-2]

    P, K = grey.shape
    if light_major:
        opts = (threshold, shadow, iterations, curve, curve_from, curve_min, min_observations)
        return _robust_light_major(grey, L, *opts)
    c = min(CHUNK * CHUNK_LIGHTS // max(K, CHUNK_LIGHTS), P)
    nb = -(-P // c)
    pad = nb * c - P

    def split(a):
        a = jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1))
        return a.reshape((nb, c) + a.shape[1:])

    L_shared = L
    args = {"grey": split(grey)}
    if w_in is not None:
        args["weights"] = split(w_in)
    if multi:
        args["bands"] = split(y)
    if per_pixel:
        args["lights"] = split(L)
    res = jax.lax.map(block, args)
    n, albedo, residual, ok, used, frac, std, conf = (
        r.reshape((nb * c,) + r.shape[2:])[:P] for r in res
    )
    return PSResult(n, albedo, residual, ok, used, frac, std, conf)


ROBUST_BLOCK = 1024
"""Pixels per block of the single-band robust method with shared lights and no weights
(:func:`_robust_light_major`), at 96 lights (other light counts: the same number of
observations per block, ``ROBUST_BLOCK · 96 / K`` pixels, at most :data:`CHUNK`). A speed
setting only; measured on the 2-core CI machine under load (DiLiGenT ball and cat, 96 lights):
see benchmarks/README.md, "bench_ps.py"."""


def _robust_light_major(
    grey, L, threshold, shadow, iterations, curve, curve_from, curve_min, min_observations
):
    """``method="robust"`` for one band, shared lights ``L (K, 3)`` and no weights: the raw
    grey ``(P, K)`` is transposed once to ``(K, P)`` (one pass, no padded copy) and the blocks
    are read from it in place (``(K, c)`` windows, the last one moved back to end at ``P``,
    its overlap computed twice and written with the same values), each block light-major from
    the raw readings to the per-pixel outputs (:func:`_joint_t`, :func:`_finish_t`). Returns
    the :class:`PSResult`."""
    P, K = grey.shape
    c = min(max(ROBUST_BLOCK * 96 // K, 1), CHUNK * CHUNK_LIGHTS // max(K, CHUNK_LIGHTS), P)
    nb = -(-P // c)
    grey_t = grey.T
    dtype = grey.dtype
    opts = (threshold, shadow, iterations, curve, curve_from, curve_min)

    def body(i, outs):
        start = jnp.minimum(i * c, P - c)
        y_t = jax.lax.dynamic_slice_in_dim(grey_t, start, c, axis=1)
        wk, x, a, nb_, gram, det = _joint_t(y_t, L, None, *opts)
        out = _finish_t(y_t, L, None, wk, x, a, nb_, det, gram, threshold, shadow, min_observations)
        vals = (out[-1],) + out[:-1]
        return tuple(
            jax.lax.dynamic_update_slice_in_dim(o, v.astype(o.dtype), start, axis=0)
            for o, v in zip(outs, vals)
        )

    init = (
        jnp.zeros((P, 3), dtype),
        jnp.zeros((P,), dtype),
        jnp.zeros((P,), dtype),
        jnp.zeros((P,), bool),
        jnp.zeros((P,), jnp.int32),
        jnp.zeros((P,), dtype),
        jnp.zeros((P,), dtype),
        jnp.zeros((P,), dtype),
    )
    outs = jax.lax.fori_loop(0, nb, body, init)
    return PSResult(*outs)


def _pinv_solve(grey: Array, L: Array, pinv: Array) -> tuple[Array, Array, Array]:
    """Least squares with every observation: ``grey @ pinv.T``, with the shared Gram matrix."""
    g0 = _gram(jnp.ones((1, L.shape[0]), grey.dtype), L)
    _, d0 = adjugate_sym3(*(g0[:, m] for m in range(6)))
    P = grey.shape[0]
    return grey @ pinv.T, jnp.broadcast_to(d0, (P,)), jnp.broadcast_to(g0, (P, 6))


def _finish(grey, L, usable, wk, n_raw, det, g, threshold, shadow, min_observations):
    """Normals, albedo, residual and the diagnostics of :class:`PSResult` from a block's solve;
    the last entry is the shading ``n·l (P, K)`` (for the multi-band albedo)."""
    dtype = grey.dtype
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)
    # counts as float sums (exact: integers far below 2**24), then integers as before: XLA:CPU
    # reduces (P, K) booleans through an int32 copy and a slow reduce-window
    count = lambda t: jnp.sum(t.astype(dtype), axis=-1).astype(jnp.int32)  # noqa: E731
    used = count(wk > 0)
    scale = jnp.sum(wk, axis=-1) ** 3 / 27.0
    ok = (used >= min_observations) & (jnp.abs(det) > 1e-6 * jnp.maximum(scale, tiny))
    rho = jnp.linalg.norm(n_raw, axis=-1)
    ok = ok & (rho > 0) & jnp.all(jnp.isfinite(n_raw), axis=-1)
    n = jnp.where(
        ok[:, None],
        n_raw / jnp.where(rho > 0, rho, 1.0)[:, None],
        jnp.array([0.0, 0.0, 1.0], dtype),
    )
    shading = _shade(n, L)  # (P, K)
    r = grey - rho[:, None] * shading
    res = jnp.sqrt(jnp.sum(wk * r**2, axis=-1) / jnp.maximum(jnp.sum(wk, axis=-1), 1.0))
    # diagnostics, the same for every method
    # σ: RMS residual of the observations used, made consistent for the cut that kept them
    sigma = _rms((wk > 0).astype(dtype), r, 1e-3 * rho + tiny, 3) / _truncated_rms(threshold)
    lit = (usable > 0) & (shading > shadow)
    out = lit & (jnp.abs(r) > OUTLIER_CUT * sigma[:, None])
    # in the float dtype (int32 / int32 divides in float32, even under x64)
    fsum = lambda t: jnp.sum(t.astype(dtype), axis=-1)  # noqa: E731
    frac = fsum(out) / jnp.maximum(fsum(lit), 1.0)
    return _tail(ok, (n[:, 0], n[:, 1], n[:, 2]), rho, res, frac, used, g.T, det, dtype) + (
        n,
        shading,
    )


def _finish_t(grey, L, usable, wk, x, c, nb, det, g, threshold, shadow, min_observations):
    """:func:`_finish` for ``method="robust"`` in the light-major layout of :func:`_joint_t`:
    ``grey``, ``usable``, ``wk`` ``(K, P)`` (`usable` None: the finite readings of `grey`);
    ``x``, ``nb`` ``(3, P)``, ``c`` ``(P,)`` (the fitted curve term ``c s (s − 1)``,
    ``s = nb·l``, is taken out of the observations: the residuals are those of the linearised
    observations), ``g`` ``(6, P)``. No (K, P) array is transposed: every sum over the lights
    is a ones-row matmul over the rows, in two rounds (the noise scale needs the first); the
    two counts of the first round (readings used, readings lit) are summed as one array
    ``used + B·lit`` (``B`` a power of two above K; exact: integer sums below 2**24 in float32).
    Returns the per-pixel outputs of :func:`_finish` with the normals ``(P, 3)``."""
    dtype = grey.dtype
    tiny = jnp.asarray(jnp.finfo(dtype).tiny, dtype)
    K = grey.shape[0]
    l0, l1, l2 = L[:, 0:1], L[:, 1:2], L[:, 2:3]
    if usable is None:
        fin = jnp.isfinite(grey)
        grey, seen = jnp.where(fin, grey, 0.0), fin
    else:
        seen = usable > 0
    pos = wk > 0
    onesK = jnp.ones((1, K), dtype)

    def rowsum(t):  # Σ over the lights as a ones-row matmul (faster than a reduction on XLA:CPU)
        return (onesK @ t.astype(dtype))[0]

    rho = jnp.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    good = (rho > 0) & jnp.all(jnp.isfinite(x), axis=0)
    inv = 1.0 / jnp.where(rho > 0, rho, 1.0)
    n = (
        jnp.where(good, x[0] * inv, 0.0),
        jnp.where(good, x[1] * inv, 0.0),
        jnp.where(good, x[2] * inv, 1.0),
    )
    shading = l0 * n[0] + l1 * n[1] + l2 * n[2]  # (K, P)
    sb = jnp.clip(l0 * nb[0] + l1 * nb[1] + l2 * nb[2], 0.0, 1.0)
    r = grey - c * sb * (sb - 1.0) - rho * shading
    r2 = r * r
    lit = seen & (shading > shadow)
    B = 1 << int(K).bit_length()  # > K
    if B * B <= 2 ** (jnp.finfo(dtype).nmant + 1):
        both = rowsum(jnp.where(pos, 1.0, 0.0) + jnp.where(lit, float(B), 0.0))
        n_lit = jnp.floor(both / B)
        n_used = both - B * n_lit
    else:
        n_used, n_lit = rowsum(pos), rowsum(lit)
    used = n_used.astype(jnp.int32)
    scale = (g[0] + g[3] + g[5]) ** 3 / 27.0  # Σ w = trace of the Gram (unit lights)
    ok = (used >= min_observations) & (jnp.abs(det) > 1e-6 * jnp.maximum(scale, tiny)) & good
    res = jnp.sqrt(rowsum(wk * r2) / jnp.maximum(g[0] + g[3] + g[5], 1.0))
    num = rowsum(jnp.where(pos, r2, 0.0))
    sigma = jnp.maximum(jnp.sqrt(num / jnp.maximum(n_used - 3, 1.0)), 1e-3 * rho + tiny)
    sigma = sigma / _truncated_rms(threshold)
    out = lit & (jnp.abs(r) > OUTLIER_CUT * sigma)
    frac = rowsum(out) / jnp.maximum(n_lit, 1.0)
    n_out = (jnp.where(ok, n[0], 0.0), jnp.where(ok, n[1], 0.0), jnp.where(ok, n[2], 1.0))
    return _tail(ok, n, rho, res, frac, used, g, det, dtype) + (jnp.stack(n_out, -1),)


def _tail(ok, n, rho, res, frac, used, g, det, dtype):
    """The per-pixel end of :func:`_finish`: the standard error of the direction (``tr G⁻¹ −
    nᵀ G⁻¹ n``, ``G⁻¹ = adj(G) / det``, `g` ``(6, P)``), the confidence and the masked
    outputs ``(albedo, residual, valid, num_used, outlier_fraction, std_error,
    confidence)``."""
    (A, Bc, C, E, F, I), _ = adjugate_sym3(*(g[m] for m in range(6)))
    nx, ny, nz = n
    quad = A * nx * nx + E * ny * ny + I * nz * nz + 2 * (Bc * nx * ny + C * nx * nz + F * ny * nz)
    safe = jnp.where(jnp.abs(det) > 0, det, 1.0)
    var_dir = jnp.maximum((A + E + I - quad) / safe, 0.0)
    std = jnp.where(ok, jnp.sqrt(var_dir) * res / jnp.where(rho > 0, rho, 1.0), 0.0)
    conf = jnp.where(ok, (1.0 - frac) / (1.0 + (std / CONFIDENCE_SCALE) ** 2), 0.0)
    return (
        jnp.where(ok, rho, 0.0),
        jnp.where(ok, res, 0.0),
        ok,
        used,
        jnp.where(ok, frac, 0.0).astype(dtype),
        std.astype(dtype),
        conf.astype(dtype),
    )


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


BALL_HIGHLIGHT_MAX = 0.1
"""Largest fraction of the ball's pixels above the highlight's half level (halfway from the
ball's median to the peak) that :func:`lights_from_ball` takes for a mirror's highlight.
Measured: 0.20-0.31 % on a real chrome ball (tests' uw_psmImages_chrome, 12 lights), 0.02-0.13 %
on DiLiGenT's glossy ball (its specular peak sits where a mirror's would, so it calibrates too);
a matte sphere's shading puts ~27 % of the ball there whatever the light (and its brightest
point is where n = l, not the mirror's n = h: the lights come out wrong by their own angle)."""


class NotAMirrorBall(ValueError):
    """:func:`lights_from_ball` was given an image (`index`) whose bright region is too large
    for a mirror's highlight (:data:`BALL_HIGHLIGHT_MAX`); `reason` says so without naming the
    image (callers that know its file name it)."""

    def __init__(self, reason: str, index: int):
        super().__init__(f"lights_from_ball: image {index}: {reason}")
        self.reason, self.index = reason, index


def _highlight(img: np.ndarray, mask: np.ndarray, radius: float) -> tuple[float, float, float]:
    """Sub-pixel highlight position: intensity-weighted centroid of the brightest blob; and the
    fraction of the ball's pixels above its half level."""
    k = max(1, int(round(radius / 60)))
    blurred = np.where(mask, _box_blur(img, k), -np.inf)  # a lone hot pixel cannot win
    y0, x0 = np.unravel_index(np.argmax(blurred), img.shape)
    w = max(3, int(round(radius / 8)))
    # the window clipped to the image on all four sides (a highlight near an edge of the box)
    ys, xs = np.mgrid[
        max(0, y0 - w) : min(img.shape[0], y0 + w + 1),
        max(0, x0 - w) : min(img.shape[1], x0 + w + 1),
    ]
    win = img[ys, xs] * mask[ys, xs]
    peak = win.max()
    on_ball = img[mask]  # once: ~2 M pixels on a 2048² frame's ball
    floor = np.median(on_ball)
    level = floor + 0.5 * (peak - floor)
    bright = float(np.mean(on_ball > level))
    wt = np.clip(win - level, 0.0, None)
    if wt.sum() <= 0:
        return float(x0), float(y0), bright
    return float((wt * xs).sum() / wt.sum()), float((wt * ys).sum() / wt.sum()), bright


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

    **Raises:** :class:`NotAMirrorBall` (a ``ValueError``, with the image's `index`) where more
    than :data:`BALL_HIGHLIGHT_MAX` of the ball is above the highlight's half level: a matte
    sphere (whose lights would come out wrong by their own angle) or an overexposed frame.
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
        hx, hy, bright = _highlight(img, m, r)
        if bright > BALL_HIGHLIGHT_MAX:
            raise NotAMirrorBall(
                f"{100 * bright:.0f} % of the ball is above half its "
                f"highlight's peak, where a mirrored ball's highlight covers under "
                f"{100 * BALL_HIGHLIGHT_MAX:g} %: a matte sphere, or an overexposed frame? (the "
                "lights need a chrome ball)",
                i,
            )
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


HEIGHT_METHODS = ("fc", "poisson", "l1")
"""Methods of :func:`height_from_normals`."""


def _gradients(n: Array) -> tuple[Array, Array]:
    """``(dz/dx along columns, dz/d(row))`` from normals (x right, y up: rows run towards −y)."""
    nz = jnp.where(jnp.abs(n[..., 2]) > 1e-3, n[..., 2], 1e-3)
    return -n[..., 0] / nz, n[..., 1] / nz


def _frankot_chellappa(p: Array, q: Array) -> Array:
    H, W = p.shape
    wx = jnp.fft.fftfreq(W) * 2 * jnp.pi
    wy = jnp.fft.fftfreq(H) * 2 * jnp.pi
    WX, WY = jnp.meshgrid(wx, wy)
    denom = WX**2 + WY**2
    P, Q = jnp.fft.fft2(p), jnp.fft.fft2(q)
    Z = (-1j * WX * P - 1j * WY * Q) / jnp.where(denom > 0, denom, 1.0)
    Z = jnp.where(denom > 0, Z, 0.0)
    return jnp.real(jnp.fft.ifft2(Z)).astype(p.dtype)


@eqx.filter_jit
def _weighted_poisson(
    p: Array, q: Array, c: Array, z0: Array, *, iterations: int, reweight: int
) -> Array:
    """Minimise ``Σ wx (z[i,j+1] − z[i,j] − gx)² + Σ wy (z[i+1,j] − z[i,j] − gy)²`` by
    conjugate gradients from `z0`. An edge's weight is the mean confidence `c` of its two
    pixels and its gradient their confidence-weighted mean, so a pixel of confidence 0 takes
    its height from its neighbours' normals. With `reweight` > 0, that many IRLS rounds of the
    L1 version (edge weights ``w / max(|residual|, ε)``)."""

    def edge(a, b, ga, gb):
        s = a + b
        return 0.5 * s, jnp.where(s > 0, (a * ga + b * gb) / jnp.where(s > 0, s, 1.0), 0.0)

    wx, gx = edge(c[:, 1:], c[:, :-1], p[:, 1:], p[:, :-1])
    wy, gy = edge(c[1:, :], c[:-1, :], q[1:, :], q[:-1, :])
    eps = jnp.asarray(1e-3, p.dtype)
    reg = jnp.asarray(1e-6, p.dtype)  # fixes the free constant (and isolated pixels)

    def dx(z):
        return z[:, 1:] - z[:, :-1]

    def dy(z):
        return z[1:, :] - z[:-1, :]

    def dxT(e):
        return jnp.pad(e, ((0, 0), (1, 0))) - jnp.pad(e, ((0, 0), (0, 1)))

    def dyT(e):
        return jnp.pad(e, ((1, 0), (0, 0))) - jnp.pad(e, ((0, 1), (0, 0)))

    def solve(z, ax, ay):
        A = lambda v: dxT(ax * dx(v)) + dyT(ay * dy(v)) + reg * v
        b = dxT(ax * gx) + dyT(ay * gy)
        diag = (
            jnp.pad(ax, ((0, 0), (1, 0)))
            + jnp.pad(ax, ((0, 0), (0, 1)))
            + jnp.pad(ay, ((1, 0), (0, 0)))
            + jnp.pad(ay, ((0, 1), (0, 0)))
            + reg
        )
        z, _ = jax.scipy.sparse.linalg.cg(A, b, x0=z, maxiter=iterations, M=lambda v: v / diag)
        return z

    z = solve(z0, wx, wy)

    def round_(_, z):
        ax = wx / jnp.maximum(jnp.abs(dx(z) - gx), eps)
        ay = wy / jnp.maximum(jnp.abs(dy(z) - gy), eps)
        return solve(z, ax, ay)

    return jax.lax.fori_loop(0, reweight, round_, z)


def height_from_normals(
    normal_map: ArrayLike,
    mask: ArrayLike | None = None,
    *,
    method: str = "fc",
    confidence: ArrayLike | None = None,
    iterations: int = 500,
    reweight: int = 5,
) -> Array:
    """Height map from a normal map.

    - ``"fc"``: Frankot–Chellappa (FFT, periodic boundary; gradients outside `mask` set to 0).
    - ``"poisson"``: weighted least squares on the pixel-to-pixel height differences, each
      edge weighted by the mean `confidence` of its two pixels (e.g.
      :attr:`PSResult.confidence`) with their confidence-weighted mean gradient (a pixel of
      confidence 0 is filled from its neighbours), edges leaving `mask` dropped (a free
      boundary, no periodic wrap); solved by Jacobi-preconditioned conjugate gradients started from the
      Frankot–Chellappa heights.
    - ``"l1"``: the same with the L1 norm of the edge residuals, by `reweight` rounds of
      iteratively reweighted least squares: robust to outlier normals and to height
      discontinuities, where the integrability error concentrates on a few edges.

    **Arguments:** `normal_map` ``(H, W, 3)`` (x right, y up, z to camera); `mask` ``(H, W)``
    bool; `confidence` ``(H, W)`` in [0, 1] (default 1); `iterations` conjugate-gradient steps
    per solve.

    **Returns:** heights ``(H, W)`` in pixel units (heights grow towards the camera), zero mean
    over the mask and 0 outside it.

    **Raises:** `ValueError` for bad shapes, an unknown method or a mask that selects nothing.

    *References:* R. T. Frankot, R. Chellappa, "A method for enforcing integrability in shape
    from shading algorithms", IEEE PAMI 10(4), 1988. A. Agrawal, R. Raskar, R. Chellappa,
    "What is the range of surface reconstructions from a gradient field?", ECCV 2006 (weighted
    and L1 integration). Y. Quéau, J.-D. Durou, J.-F. Aujol, "Normal integration: a survey",
    J. Math. Imaging Vis. 60, 2018.
    """
    n = jnp.asarray(normal_map)
    if n.ndim != 3 or n.shape[-1] != 3:
        raise ValueError(f"height_from_normals: `normal_map` must be (H, W, 3), got {n.shape}")
    if method not in HEIGHT_METHODS:
        raise ValueError(
            f"height_from_normals: `method` must be one of {HEIGHT_METHODS}, got {method!r}"
        )
    if not jnp.issubdtype(n.dtype, jnp.floating):
        n = n.astype(jnp.float32)
    H, W = n.shape[:2]
    mk = jnp.ones((H, W), bool) if mask is None else jnp.asarray(mask, bool)
    if mk.shape != (H, W):
        raise ValueError(f"height_from_normals: `mask` must be ({H}, {W}), got {mk.shape}")
    if not isinstance(mk, jax.core.Tracer) and not bool(jnp.any(mk)):
        raise ValueError("height_from_normals: the mask selects no pixel")
    p, q = _gradients(n)
    p, q = jnp.where(mk, p, 0.0), jnp.where(mk, q, 0.0)
    z = _frankot_chellappa(p, q)
    if method != "fc":
        c = jnp.ones((H, W), n.dtype) if confidence is None else jnp.asarray(confidence, n.dtype)
        if c.shape != (H, W):
            raise ValueError(f"height_from_normals: `confidence` must be ({H}, {W}), got {c.shape}")
        c = jnp.where(mk & jnp.isfinite(c), jnp.clip(c, 0.0, 1.0), 0.0)
        z = _weighted_poisson(
            p, q, c, z, iterations=iterations, reweight=reweight if method == "l1" else 0
        )
    cnt = jnp.maximum(jnp.sum(mk), 1)
    return jnp.where(mk, z - jnp.sum(jnp.where(mk, z, 0)) / cnt, 0.0).astype(n.dtype)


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
