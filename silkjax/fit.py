"""Per-pixel Torrance–Sparrow fit: diffuse band values, specular weight β, roughness μ (and
optionally the refractive index n) from goniometric observations, by Levenberg–Marquardt.

Model (white-normalised band form, :mod:`silkjax.reflectance`)::

    ρ_jb = d_b cosθi_j + β_b F_j D(μ, φ_j) G_j / cosθr_j

for configurations ``j = 1..J`` and bands ``b = 1..B``; ``β_b = β`` for a neutral highlight
(``specular="shared"``, the paper's model) or one β per band (``specular="per_band"``, for the
coloured sheen of dyed silk). The paper's single-band fit of (α, β, μ) is ``B = 1``.

Algorithm, per pixel:

1. *Start point by variable projection.* For fixed μ the model is linear in (d, β); on a grid of
   μ values solve that small non-negative least-squares problem in closed form, keep the best,
   and refine μ once by the vertex of the parabola (in log μ) through it and its neighbours.
2. *Levenberg–Marquardt* on ``x = log(parameters)`` (positivity by reparameterisation;
   ``n = 1 + exp(x_n)``) minimising ``Σ w_jb (ρ_jb(x) − y_jb)²``.

Three implementations of step 2 give the same answer (tests pin them pixel by pixel):

- ``method="batched"`` (default, fast): pixels first, ``(P, J)`` arrays per band; the normal equations have an
  arrow structure (each band's local parameters couple only through the shared ones), so they
  are solved in closed form by a Schur complement of at most 3×3; Marquardt damping with
  per-pixel accept/reject; a pixel stops once its next step is below `xtol` or predicts a cost
  decrease below ``ftol · σ²`` (it is then within ~√ftol standard errors of the optimum), and a
  chunk stops when all its pixels have.
- ``method="optimistix"``: ``optimistix.least_squares`` with ``LevenbergMarquardt`` vmapped over
  pixels (``throw=False``): the reference and robust path.
- ``method="native"`` (optional): the ``"batched"`` algorithm per pixel in C++ through the XLA
  FFI (:mod:`silkjax.native`, built on first use with the system C++ compiler), geometry and
  masks included; CPU, shared β, fixed n; several times faster per pixel (benchmarks/README.md).

Everything that does not depend on the parameters (cos θi, F·G/cos θr, the facet angle) is
computed once per pixel. Observations that are saturated, non-finite, back-facing or grazing
(cos θi or cos θr below `grazing`) get weight 0; a pixel with fewer usable observations than
parameters + 1 is not fitted, keeps finite values and is flagged.

References: K. E. Torrance and E. M. Sparrow, JOSA 57 (1967); G. H. Golub and V. Pereyra,
"The differentiation of pseudo-inverses and nonlinear least squares problems whose variables
separate", SIAM J. Numer. Anal. 10 (1973); D. W. Marquardt, SIAM J. Appl. Math. 11 (1963).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from silkjax._linalg import adjugate_sym3
from silkjax.geometry import Geometry
from silkjax.reflectance import (
    DISTRIBUTIONS,
    _dist_arg,
    _dist_eval,
    fresnel,
    specular_geometry,
)

__all__ = [
    "RESULTS",
    "FitResult",
    "FitOptions",
    "fit_torrance_sparrow",
    "fit_chunk",
    "prepare",
    "default_roughness_grid",
]


class RESULTS:
    """Per-pixel result codes of :func:`fit_torrance_sparrow` (``FitResult.result``)."""

    successful = 0
    max_steps_reached = 1
    too_few_observations = 2
    no_highlight = 3
    messages = (
        "converged",
        "not converged within max_steps: raise max_steps, or weight out outlying observations",
        "fewer usable observations than parameters + 1 (saturated, shadowed, grazing or "
        "non-finite ones are dropped): add configurations, raise `saturation` or lower `grazing`",
        "converged without a specular highlight: beta is ~0 so roughness is not determined "
        "(its standard error says so); the diffuse values are valid",
    )

    @classmethod
    def message(cls, code: int) -> str:
        return cls.messages[int(code)]


class FitResult(eqx.Module):
    """Per-pixel fit, pixels in input order (``P``), ``B`` bands.

    - `diffuse` ``(P, B)`` band diffuse values ``d_b = α S_b`` (reflectance factors);
    - `specular` β: ``(P,)`` (``specular="shared"``) or ``(P, B)`` (``"per_band"``);
    - `roughness` μ ``(P,)`` (radians for the Gaussian distribution);
    - `refractive_index` ``(P,)`` (the fixed value unless fitted);
    - `*_std` standard errors of each, ``sqrt(diag((JᵀJ)⁻¹) σ²)`` with σ² the residual variance
      ``Σ w r² / (m − k)`` (``refractive_index_std`` is 0 when n is fixed); parameters the data do
      not determine get ``finfo(dtype).max``, never inf or NaN;
    - `rms` ``(P,)`` weighted RMS residual ``sqrt(Σ w r² / Σ w)``;
    - `converged` ``(P,)`` bool (result ``successful`` or ``no_highlight``);
    - `num_steps` ``(P,)`` LM iterations; `num_used` ``(P,)`` observations with weight > 0;
    - `result` ``(P,)`` int8 codes of :class:`RESULTS` (``RESULTS.message(code)`` says what to do).

    Arrays are NumPy from :func:`fit_torrance_sparrow` (host memory, any P) and JAX from
    :func:`fit_chunk`.
    """

    diffuse: Any
    specular: Any
    roughness: Any
    refractive_index: Any
    diffuse_std: Any
    specular_std: Any
    roughness_std: Any
    refractive_index_std: Any
    rms: Any
    converged: Any
    num_steps: Any
    num_used: Any
    result: Any


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """Static configuration of the compiled fit (a change recompiles).

    - `distribution`: ``"gaussian"`` | ``"beckmann"`` | ``"ggx"``.
    - `specular`: ``"shared"`` (one β per pixel) | ``"per_band"`` (one β per band, shared μ).
    - `fit_refractive_index`: also fit n (start: the given refractive index).
    - `method`: ``"batched"`` | ``"optimistix"`` | ``"native"`` (the optional C++ kernel of
      :mod:`silkjax.native`: same algorithm as ``"batched"``, shared β and fixed n only).
    - `roughness_grid`: μ values of the variable-projection start.
    - `max_steps`: LM iterations at most.
    - `xtol`: a pixel has converged when its LM step changes no parameter by more than this
      relative amount (the step is in log-parameters); also the optimistix rtol.
    - `ftol`: ... or when a step lowers the cost by less than ``ftol · σ²`` (σ² the pixel's
      residual variance), i.e. the parameters are within a small fraction of their standard
      errors of the optimum (batched method).
    """

    distribution: str = "gaussian"
    specular: str = "shared"
    fit_refractive_index: bool = False
    method: str = "batched"
    roughness_grid: tuple[float, ...] = ()
    max_steps: int = 50
    xtol: float = 1e-4
    ftol: float = 1e-3


def default_roughness_grid(distribution: str = "gaussian", size: int = 12) -> tuple[float, ...]:
    """Log-spaced μ values for the start point: 0.02 … 1.0 (radians for the Gaussian, slope RMS
    or GGX α otherwise)."""
    return tuple(float(v) for v in np.geomspace(0.02, 1.0, size))


# ----------------------------------------------------------------------------------------------
# Small dense linear algebra on nested lists of pixel arrays (unrolled at trace time).


def _inv_sym(M: list[list[Array]]) -> tuple[list[list[Array]], Array]:
    """Inverse of a symmetric n×n (n <= 3) matrix of same-shaped arrays; returns
    ``(inverse, ok)`` where ok is False where the matrix is (numerically) singular."""
    n = len(M)
    tiny = jnp.finfo(M[0][0].dtype).tiny
    if n == 1:
        a = M[0][0]
        ok = a > tiny
        return [[jnp.where(ok, 1.0 / jnp.where(ok, a, 1.0), 0.0)]], ok
    if n == 2:
        a, b, d = M[0][0], M[0][1], M[1][1]
        det = a * d - b * b
        ok = det > 1e-12 * jnp.maximum(a * d, tiny)
        s = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
        return [[d * s, -b * s], [-b * s, a * s]], ok
    a, d, f = M[0][0], M[1][1], M[2][2]
    (A, Bc, C, E, F, I), det = adjugate_sym3(a, M[0][1], M[0][2], d, M[1][2], f)
    ok = det > 1e-12 * jnp.maximum(a * d * f, tiny)
    s = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
    return [[A * s, Bc * s, C * s], [Bc * s, E * s, F * s], [C * s, F * s, I * s]], ok


def _matvec(M, v):
    return [sum(M[i][k] * v[k] for k in range(len(v))) for i in range(len(M))]


# ----------------------------------------------------------------------------------------------
# Batched kernel. Layout: every array is ``(P,)`` or ``(P, J)`` (pixels first, configurations on
# the minor axis), bands are Python tuples of ``(P, J)`` arrays and parameters tuples of ``(P,)``
# arrays, so that every reduction is a minor-axis sum ``(P, J) -> (P,)`` and everything else is
# elementwise. Measured on this CPU with XLA's default pipeline (benchmarks/README.md): a sum
# over J of a ``(P, J, B)`` array (B = 1 included) goes through XLA:CPU's YNNPACK reduce, which
# does not fuse its elementwise producers and ran 10-30x slower than the fused ``(P, J) -> (P,)``
# sum; pixels-last column sums were 2-3x slower again. With this layout the default settings
# are as fast as with ``--xla_cpu_experimental_ynn_fusion_type=``.


class _Data(eqx.Module):
    y: tuple[Array, ...]  # B × (P, J) observations
    w: tuple[Array, ...]  # B × (P, J) weights (0: not used)
    ci: Array  # (P, J) cos θi, 0 where not lit
    t: Array  # (P, J) parameter-free argument of D
    s: Array  # (P, J) F·G/cosθr·(D factor) at the fixed n
    gf: Array  # (P, J) G/cosθr·(D factor) (for a fitted n)
    clh: Array  # (P, J) cos θH (for a fitted n)
    n0: Array  # (P,) refractive index (start / fixed)
    cc: tuple[Array, ...]  # B × (P,) Σ_j w ci² (parameter-free Gauss–Newton entry of d_b)
    cy: tuple[Array, ...]  # B × (P,) Σ_j w ci y (parameter-free part of the d_b gradient)
    W: Array | None  # (P, J) Σ_b w_b (None for B = 1: it is w)
    wy: Array | None  # (P, J) Σ_b w_b y_b (None for B = 1: computed where it is used)


def _sizes(B: int, opts: FitOptions) -> tuple[int, int]:
    nb = B if opts.specular == "per_band" else 1
    return nb, B + nb + 1 + int(opts.fit_refractive_index)


def _sum_j(a: Array) -> Array:
    return jnp.sum(a, axis=-1)


def _normal_equations(x: tuple[Array, ...], data: _Data, opts: FitOptions):
    """Cost, gradient and Gauss–Newton matrix at ``x`` (k arrays ``(P,)``) in arrow form.

    Returns ``(cost, A, C, Dm, gl, gs)``: per band b the nl×nl local block ``A[b]`` and the
    nl×ns coupling ``C[b]``, the ns×ns shared block ``Dm``, the local gradients ``gl[b]`` and
    the shared gradient ``gs`` (all entries ``(P,)``). Local parameters of band b: ``log d_b``
    (and ``log β_b`` per band); shared: ``log β`` (when shared), ``log μ``, (``log(n − 1)``).

    Every Jacobian column is a per-pixel factor times a ``(P, J)`` function: local columns
    ``d_b ci`` (and ``β_b q``), shared columns ``β_b u`` with ``u`` one of ``q = s D``,
    ``s ∂D/∂log μ``, ``∂s/∂log(n−1) D``. So the shared sums combine the bands elementwise first
    (``Σ_b w_b β_b²``, ``Σ_b β_b w_b r_b``) and need one reduction each, whatever B.
    """
    B = len(data.y)
    nb, _ = _sizes(B, opts)
    per_band = opts.specular == "per_band"
    d = [jnp.exp(x[b]) for b in range(B)]
    beta = [jnp.exp(x[B + i]) for i in range(nb)]
    mu = jnp.exp(x[B + nb])
    D, dD = _dist_eval(data.t, mu[:, None], opts.distribution)  # (P, J)
    if opts.fit_refractive_index:
        n = 1.0 + jnp.exp(x[B + nb + 1])
        F, dF = jax.jvp(lambda nn: fresnel(data.clh, nn), (n[:, None],), ((n - 1.0)[:, None],))
        s, ds = F * data.gf, dF * data.gf
    else:
        s = data.s
    q = s * D
    u = [s * dD]  # shared functions (times β_b)
    if opts.fit_refractive_index:
        u.append(ds * D)
    if not per_band:
        u = [q] + u
    bb = lambda b: beta[b if per_band else 0][:, None]
    r = [d[b][:, None] * data.ci + bb(b) * q - data.y[b] for b in range(B)]
    wr = [data.w[b] * r[b] for b in range(B)]
    cost = _sum_j(sum(wr[b] * r[b] for b in range(B)))
    if not per_band:
        return (cost,) + _shared_blocks(d, beta[0], u, data)
    w_bb = sum(data.w[b] * bb(b) * bb(b) for b in range(B))  # Σ_b w_b β_b²
    r_bb = sum(wr[b] * bb(b) for b in range(B))  # Σ_b β_b w_b r_b
    ns = len(u)
    Dm = [[None] * ns for _ in range(ns)]
    for k in range(ns):
        for m in range(k, ns):
            Dm[k][m] = Dm[m][k] = _sum_j(w_bb * u[k] * u[m])
    gs = [_sum_j(u[k] * r_bb) for k in range(ns)]
    A, C, gl = [], [], []
    for b in range(B):
        be = beta[b if per_band else 0]
        wb = data.w[b]
        if per_band:  # local (log d_b, log β_b): functions (ci, q), factors (d_b, β_b)
            wq = wb * q
            cq = _sum_j(wq * data.ci)
            A.append(
                [
                    [d[b] * d[b] * data.cc[b], d[b] * be * cq],
                    [d[b] * be * cq, be * be * _sum_j(wq * q)],
                ]
            )
            C.append(
                [
                    [d[b] * be * _sum_j(wb * data.ci * uk) for uk in u],
                    [be * be * _sum_j(wq * uk) for uk in u],
                ]
            )
            gl.append([d[b] * _sum_j(wr[b] * data.ci), be * _sum_j(wr[b] * q)])
        else:
            wc = wb * data.ci
            A.append([[d[b] * d[b] * data.cc[b]]])
            C.append([[d[b] * be * _sum_j(wc * uk) for uk in u]])
            gl.append([d[b] * _sum_j(wr[b] * data.ci)])
    return cost, A, C, Dm, gl, gs


def _shared_blocks(d: list[Array], beta: Array, u: list[Array], data: _Data):
    """The arrow blocks of a shared β (``u[0] = q``), with the gradient from the linear
    identities ``r_b = d_b ci + β q − y_b``::

        Σ w_b r_b ci      = d_b cc_b + β Σ w_b ci q − cy_b
        Σ_b β w_b r_b u_k = β Σ_b d_b Σ w_b ci u_k + β² Σ W q u_k − β Σ wy u_k

    so the gradient costs ``ns`` reductions (``Σ wy u_k``) instead of ``B + ns``, and the
    shared block one ``(P, J)`` weight ``W = Σ_b w_b`` instead of B. (Rounding in the
    cancellation is ~1e-7 of the terms: ~1e-4 standard errors in the step at 1 % noise.)"""
    B = len(d)
    W = data.w[0] if data.W is None else data.W
    wy = data.w[0] * data.y[0] if data.wy is None else data.wy
    ns = len(u)
    b2 = beta * beta
    Dm = [[None] * ns for _ in range(ns)]
    for k in range(ns):
        wu = W * u[k]
        for m in range(k, ns):
            Dm[k][m] = Dm[m][k] = b2 * _sum_j(wu * u[m])
    cu = [[_sum_j(data.w[b] * data.ci * uk) for uk in u] for b in range(B)]
    yu = [_sum_j(wy * uk) for uk in u]
    A = [[[d[b] * d[b] * data.cc[b]]] for b in range(B)]
    C = [[[d[b] * beta * cu[b][k] for k in range(ns)]] for b in range(B)]
    gl = [[d[b] * (d[b] * data.cc[b] + beta * cu[b][0] - data.cy[b])] for b in range(B)]
    gs = [
        beta * sum(d[b] * cu[b][k] for b in range(B)) + Dm[0][k] - beta * yu[k] for k in range(ns)
    ]
    return A, C, Dm, gl, gs


def _damp(M, lam):
    n = len(M)
    return [[M[i][k] * (1.0 + lam) if i == k else M[i][k] for k in range(n)] for i in range(n)]


def _schur(A, C, Dm, lam=None):
    """Inverse local blocks ``Ai[b]``, ``Ai[b] C[b]`` and the Schur complement of the (damped)
    arrow matrix."""
    ns = len(Dm)
    if lam is not None:
        A = [_damp(Ab, lam) for Ab in A]
        Dm = _damp(Dm, lam)
    Ai, AiC, ok_l = [], [], []
    for Ab, Cb in zip(A, C):
        inv, ok = _inv_sym(Ab)
        nl = len(Ab)
        Ai.append(inv)
        AiC.append(
            [[sum(inv[i][m] * Cb[m][k] for m in range(nl)) for k in range(ns)] for i in range(nl)]
        )
        ok_l.append(ok)
    S = [
        [
            Dm[k][l]
            - sum(sum(Cb[m][k] * AiCb[m][l] for m in range(len(Cb))) for Cb, AiCb in zip(C, AiC))
            for l in range(ns)
        ]
        for k in range(ns)
    ]
    return Ai, AiC, S, ok_l


def _solve_arrow(A, C, Dm, gl, gs, lam):
    """Solve ``(JᵀJ + λ diag(JᵀJ)) δ = −Jᵀr`` by the Schur complement of the local blocks.
    Returns the step as lists (per band local entries, shared entries; all ``(P,)``)."""
    ns = len(Dm)
    Ai, AiC, S, _ = _schur(A, C, Dm, lam)
    Aig = [_matvec(Aib, glb) for Aib, glb in zip(Ai, gl)]
    rhs = [
        gs[k] - sum(sum(Cb[m][k] * g[m] for m in range(len(g))) for Cb, g in zip(C, Aig))
        for k in range(ns)
    ]
    Si, _ = _inv_sym(S)
    ds = _matvec(Si, rhs)
    dl = [
        [g[i] - sum(AiCb[i][k] * ds[k] for k in range(ns)) for i in range(len(g))]
        for g, AiCb in zip(Aig, AiC)
    ]
    return [[-v for v in row] for row in dl], [-v for v in ds]


def _pack(local, shared, opts: FitOptions) -> list[Array]:
    """Arrow order (per band local lists, shared list) -> parameter order
    [d (B), β (nb), μ, (n)]."""
    d = [row[0] for row in local]
    if opts.specular == "per_band":
        return d + [row[1] for row in local] + list(shared)
    return d + list(shared)


def _covariance_diag(A, C, Dm, opts: FitOptions) -> list[Array]:
    """Diagonal of ``(JᵀJ)⁻¹`` in parameter order (k arrays ``(P,)``); ``finfo.max`` for
    parameters the data do not determine (singular blocks)."""
    ns = len(Dm)
    Ai, AiC, S, ok_l = _schur(A, C, Dm)
    Si, ok_s = _inv_sym(S)
    big = jnp.finfo(Dm[0][0].dtype).max
    local = []
    for Aib, AiCb, okb in zip(Ai, AiC, ok_l):
        row = []
        for i in range(len(Aib)):
            v = Aib[i][i]
            for k in range(ns):
                for l in range(ns):
                    v = v + AiCb[i][k] * Si[k][l] * AiCb[i][l]
            row.append(jnp.where(okb & ok_s, v, big))
        local.append(row)
    shared = [jnp.where(ok_s, Si[k][k], big) for k in range(ns)]
    return _pack(local, shared, opts)


def _start(data: _Data, opts: FitOptions) -> list[Array]:
    """Variable-projection start (k arrays ``(P,)``): for each μ on the grid, the non-negative
    LS solution for (d, β) in closed form; the μ with the lowest cost wins."""
    y, w, ci = data.y, data.w, data.ci
    B = len(y)
    P = ci.shape[0]
    dt = ci.dtype
    nb, _ = _sizes(B, opts)
    safe = lambda a: jnp.where(a > 0, a, 1.0)
    div = lambda a, b: jnp.where(b > 0, a / safe(b), 0.0)
    s = data.s
    if opts.fit_refractive_index:
        s = fresnel(data.clh, data.n0[:, None]) * data.gf
    grid = jnp.asarray(sorted(opts.roughness_grid), dt)
    cc = data.cc
    wc = [w[b] * ci for b in range(B)]
    cy = data.cy
    # cost up to the constant Σ w y²: d² cc − 2 d cy − 2 β qy + 2 d β cq + β² qq, per band
    per_band = opts.specular == "per_band"
    if not per_band:
        W = w[0] if data.W is None else data.W
        wy = w[0] * y[0] if data.wy is None else data.wy

    def one(mu):
        D, _ = _dist_eval(data.t, mu, opts.distribution)
        q = s * D  # (P, J)
        cq = [_sum_j(wc[b] * q) for b in range(B)]
        if per_band:  # exact 2×2 NNLS per band
            cost = 0.0
            ds, bs = [], []
            for b in range(B):
                wq = w[b] * q
                qq, qy = _sum_j(wq * q), _sum_j(wq * y[b])
                c_, cy_, cq_ = cc[b], cy[b], cq[b]
                det = c_ * qq - cq_ * cq_
                okd = det > 1e-12 * safe(c_ * qq)
                d_u = jnp.where(okd, (qq * cy_ - cq_ * qy) / safe(det), 0.0)
                b_u = jnp.where(okd, (c_ * qy - cq_ * cy_) / safe(det), 0.0)
                both = okd & (d_u >= 0) & (b_u >= 0)
                d1 = div(jnp.maximum(cy_, 0), c_)
                b1 = div(jnp.maximum(qy, 0), qq)
                use_d = -d1 * cy_ <= -b1 * qy  # the better one-parameter fit (d1 cy = d1² cc)
                db = jnp.where(both, d_u, jnp.where(use_d, d1, 0.0))
                be = jnp.where(both, b_u, jnp.where(use_d, 0.0, b1))
                cost = cost + db * (db * c_ - 2 * cy_ + 2 * be * cq_) + be * (be * qq - 2 * qy)
                ds.append(db)
                bs.append(be)
            return cost, ds, bs
        # shared β: eliminate each d_b, solve for β, clip, one projected pass
        qq, qy = _sum_j(W * q * q), _sum_j(wy * q)
        num = qy - sum(div(cq[b] * cy[b], cc[b]) for b in range(B))
        den = qq - sum(div(cq[b] * cq[b], cc[b]) for b in range(B))
        be = jnp.maximum(div(num, den), 0.0)
        ds = [div(jnp.maximum(cy[b] - be * cq[b], 0.0), cc[b]) for b in range(B)]
        be = jnp.maximum(div(qy - sum(ds[b] * cq[b] for b in range(B)), qq), 0.0)
        ds = [div(jnp.maximum(cy[b] - be * cq[b], 0.0), cc[b]) for b in range(B)]
        cost = sum(ds[b] * (ds[b] * cc[b] - 2 * cy[b] + 2 * be * cq[b]) for b in range(B))
        cost = cost + be * (be * qq - 2 * qy)
        return cost, ds, [be]

    def body(carry, mu):
        best, bd, bb, bm, c_lo, m_lo, c_hi, m_hi, prev_c, prev_m, was_best = carry
        c, d, b = one(mu)
        better = c < best
        pick = lambda new, old: [jnp.where(better, n_, o_) for n_, o_ in zip(new, old)]
        after = was_best & ~better  # the grid point just above the best so far
        return (
            jnp.where(better, c, best),
            pick(d, bd),
            pick(b, bb),
            jnp.where(better, mu, bm),
            jnp.where(better, prev_c, c_lo),
            jnp.where(better, prev_m, m_lo),
            jnp.where(better, jnp.inf, jnp.where(after, c, c_hi)),
            jnp.where(after, mu, m_hi),
            c,
            jnp.broadcast_to(mu, prev_m.shape),
            better,
        ), None

    inf = jnp.full((P,), jnp.inf, dt)
    mid = jnp.full((P,), grid[len(opts.roughness_grid) // 2], dt)
    zeros = jnp.zeros((P,), dt)
    init = (inf, [zeros] * B, [zeros] * nb, mid, inf, mid, inf, mid, inf, mid, zeros > 0)
    (best, d, b, mu, c_lo, m_lo, c_hi, m_hi, *_), _ = jax.lax.scan(body, init, grid)
    # refine μ by the vertex of the parabola through the best grid point and its neighbours
    # (in log μ), then one more closed-form (d, β) solve there; kept only if it is better
    x0, x1, x2 = jnp.log(m_lo), jnp.log(mu), jnp.log(m_hi)
    inner = jnp.isfinite(c_lo) & jnp.isfinite(c_hi)
    f0, f2 = jnp.where(inner, c_lo - best, 0.0), jnp.where(inner, c_hi - best, 0.0)
    h0, h2 = x1 - x0, x2 - x1
    den = h0 * f2 + h2 * f0
    num = h0 * h0 * f2 - h2 * h2 * f0
    ok = inner & (den > 0)
    xr = jnp.clip(x1 + 0.5 * num / jnp.where(ok, den, 1.0), x0, x2)
    mu_r = jnp.where(ok, jnp.exp(xr), mu)
    c, dr, br = one(mu_r[:, None])
    better = ok & (c < best)
    d = [jnp.where(better, n_, o_) for n_, o_ in zip(dr, d)]
    b = [jnp.where(better, n_, o_) for n_, o_ in zip(br, b)]
    mu = jnp.where(better, mu_r, mu)
    floor = jnp.asarray(1e-6, dt)
    x = [jnp.log(jnp.maximum(v, floor)) for v in d + b] + [jnp.log(mu)]
    if opts.fit_refractive_index:
        x.append(jnp.log(jnp.maximum(data.n0 - 1.0, 1e-3)))
    return x


def _step(A, C, Dm, gl, gs, lam, opts: FitOptions):
    """The damped Gauss–Newton step (parameter order, clipped, finite) and the decrease of
    the cost it predicts, ``−2 gᵀδ − δᵀ(JᵀJ)δ = −gᵀδ + λ δᵀ diag(JᵀJ) δ``."""
    dl, ds = _solve_arrow(A, C, Dm, gl, gs, lam)
    gd = sum(sum(g * v for g, v in zip(gb, db)) for gb, db in zip(gl, dl))
    gd = gd + sum(g * v for g, v in zip(gs, ds))
    dd = sum(sum(Ab[i][i] * v * v for i, v in enumerate(db)) for Ab, db in zip(A, dl))
    dd = dd + sum(Dm[k][k] * v * v for k, v in enumerate(ds))
    step = [jnp.clip(jnp.where(jnp.isfinite(v), v, 0.0), -5.0, 5.0) for v in _pack(dl, ds, opts)]
    return step, lam * dd - gd


def _lm_loop(x, lam, steps, stop, data: _Data, dof: Array, opts: FitOptions, until: int):
    """LM iterations on all given pixels until fewer than `until` are still running (or none),
    each pixel at most ``opts.max_steps`` steps in total. Returns ``(x, lam, steps, stop, conv,
    ne)`` with ``ne = (cost, A, C, Dm)`` the normal equations at the returned ``x``.

    Each iteration evaluates the model once (at the trial point) and solves for the next step
    at once, so that a pixel whose next step predicts a negligible decrease stops without
    taking it."""
    dt = lam.dtype
    xtol = jnp.asarray(opts.xtol, dt)
    ftol = jnp.asarray(opts.ftol, dt)

    def done(cost, step, pred, lam):
        small = functools.reduce(jnp.maximum, [jnp.abs(v) for v in step]) <= xtol
        # predicted decrease below ftol·σ²: within ~sqrt(ftol) standard errors of the optimum
        near = (pred <= ftol * cost / dof) & (lam <= 1e-2)
        return small | near

    cost, A, C, Dm, gl, gs = _normal_equations(x, data, opts)
    step, pred = _step(A, C, Dm, gl, gs, lam, opts)
    conv = ~stop & done(cost, step, pred, lam)
    stop = stop | conv

    def cond(state):
        return jnp.sum(~state[10]) > until

    def body(state):
        x, cost, A, C, Dm, gl, gs, step, pred, lam, stop, conv, steps = state
        xn = [a + b for a, b in zip(x, step)]
        cn, An, Cn, Dn, gln, gsn = _normal_equations(xn, data, opts)
        accept = (cn <= cost) & jnp.isfinite(cn) & ~stop
        flat = accept & (cost - cn <= ftol * cost / dof)
        pick = lambda new, old: jnp.where(accept, new, old)
        x, cost, A, C, Dm, gl, gs = jax.tree_util.tree_map(
            pick, (xn, cn, An, Cn, Dn, gln, gsn), (x, cost, A, C, Dm, gl, gs)
        )
        lam = jnp.where(stop, lam, jnp.where(accept, jnp.maximum(lam * 0.3, 1e-7), lam * 10.0))
        steps = steps + (~stop).astype(jnp.int32)
        step, pred = _step(A, C, Dm, gl, gs, lam, opts)
        conv = conv | (~stop & (flat | done(cost, step, pred, lam) | (lam > 1e10)))
        stop = stop | conv | (steps >= opts.max_steps)
        return x, cost, A, C, Dm, gl, gs, step, pred, lam, stop, conv, steps

    state = (x, cost, A, C, Dm, gl, gs, step, pred, lam, stop, conv, steps)
    x, cost, A, C, Dm, _, _, _, _, lam, stop, conv, steps = jax.lax.while_loop(cond, body, state)
    return x, lam, steps, stop, conv, (cost, A, C, Dm)


def _lm_batched(x0: list[Array], data: _Data, active: Array, dof: Array, opts: FitOptions):
    """Pixel-batched LM with per-pixel accept/reject; returns ``(x, steps, converged, ne)``
    with ``ne = (cost, A, C, Dm)`` at ``x`` (for the standard errors: no second evaluation).

    A pixel stops when its step is below `xtol`, or when an accepted step lowered the cost by
    less than ``ftol · σ²`` (σ² = cost/dof, the residual variance): the parameters then sit within
    a small fraction of their standard errors of the optimum.

    Slow pixels do not hold up the chunk: all pixels iterate together until at most a quarter
    are still running; those are gathered into a buffer a quarter the size and go on there, and
    so on (P, P/4, P/16, ...). A pixel's iterates do not depend on which pixels share its batch.
    """
    P = active.shape[0]
    dt = data.ci.dtype
    lam = jnp.full((P,), 1e-3, dt)
    steps = jnp.zeros((P,), jnp.int32)
    stop = ~active
    conv = jnp.zeros_like(stop)
    x = list(x0)
    sizes = [P]
    while sizes[-1] // 4 >= 256:
        sizes.append(sizes[-1] // 4)
    for level, cap in enumerate(sizes):
        until = sizes[level + 1] if level + 1 < len(sizes) else 0
        if level == 0:
            x, lam, steps, stop, conv, ne = _lm_loop(x, lam, steps, stop, data, dof, opts, until)
            continue
        (idx,) = jnp.nonzero(~stop, size=cap, fill_value=P)
        real = idx < P
        g = jnp.minimum(idx, P - 1)
        take = lambda a, g=g: a[g]
        sub = jax.tree_util.tree_map(take, data)
        xs, ls, ss, st, cs, nes = _lm_loop(
            [take(v) for v in x], lam[g], steps[g], stop[g] | ~real, sub, dof[g], opts, until
        )
        put = lambda a, v, idx=idx: a.at[idx].set(v, mode="drop")
        x = [put(a, v) for a, v in zip(x, xs)]
        ne = jax.tree_util.tree_map(put, ne, nes)
        lam, steps = put(lam, ls), put(steps, ss)
        stop, conv = put(stop, st | ~real), put(conv, cs | conv[g])
    return x, steps, conv | ~active, ne


def _residual_one(x: Array, args) -> Array:
    """Per-pixel weighted residuals ``(J·B,)`` of the log-parameters ``x (k,)``: the readable
    reference of the model, used by the optimistix path (``y``, ``w`` ``(J, B)``)."""
    y, w, ci, t, s, gf, clh, opts = args
    B = y.shape[1]
    nb, _ = _sizes(B, opts)
    d = jnp.exp(x[:B])
    beta = jnp.exp(x[B : B + nb])
    mu = jnp.exp(x[B + nb])
    D, _ = _dist_eval(t, mu, opts.distribution)
    if opts.fit_refractive_index:
        s = fresnel(clh, 1.0 + jnp.exp(x[B + nb + 1])) * gf
    model = d[None] * ci[:, None] + beta[None] * (s * D)[:, None]
    return (jnp.sqrt(w) * (model - y)).reshape(-1)


def _lm_optimistix(x0: Array, data: _Data, active: Array, opts: FitOptions):
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=opts.xtol, atol=1e-8)

    def one(x0, y, w, ci, t, s, gf, clh):
        args = (y, w, ci, t, s, gf, clh, opts)
        sol = optx.least_squares(
            _residual_one, solver, x0, args, max_steps=opts.max_steps, throw=False
        )
        return sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful

    d = data
    y, w = jnp.stack(d.y, axis=-1), jnp.stack(d.w, axis=-1)
    x, steps, ok = jax.vmap(one)(x0, y, w, d.ci, d.t, d.s, d.gf, d.clh)
    x = jnp.where(active[:, None], x, x0)
    return x, jnp.where(active, steps, 0).astype(jnp.int32), ok | ~active


def _dot3(a: Array, b: Array) -> Array:
    """``a · b`` over the last axis of length 3, written out (elementwise, no reduction)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def prepare(
    intensities: ArrayLike,
    lights: ArrayLike,
    views: ArrayLike,
    normals: ArrayLike,
    weights: ArrayLike | None,
    refractive_index: ArrayLike,
    saturation: ArrayLike,
    grazing: ArrayLike,
    distribution: str,
) -> tuple[_Data, Array]:
    """Per-pixel geometry (computed once, it does not depend on the parameters) and observation
    weights of one chunk. Returns the kernel's data and the usable observations per pixel."""
    y = jnp.asarray(intensities)
    dt = y.dtype
    B = y.shape[2]
    N = jnp.asarray(normals, dt)[:, None, :]  # (P, 1, 3)
    L = jnp.asarray(lights, dt)
    V = jnp.asarray(views, dt)
    L = L if L.ndim == 3 else L[None]
    V = V if V.ndim == 3 else V[None]
    Hs = L + V
    hn = jnp.sqrt(_dot3(Hs, Hs))
    okh = hn > 1e-12
    H = jnp.where(
        okh[..., None], Hs / jnp.where(okh, hn, 1.0)[..., None], jnp.array([0.0, 0.0, 1.0], dt)
    )
    g = Geometry(_dot3(N, L), _dot3(N, V), _dot3(N, H), jnp.clip(_dot3(L, H), 0.0, 1.0))
    shape = jnp.broadcast_shapes(g.cos_i.shape, g.cos_r.shape, g.cos_nh.shape, g.cos_lh.shape)
    g = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, shape), g)  # (P, J)
    lit = g.lit(0.0)
    usable = lit & (g.cos_i >= grazing) & (g.cos_r >= grazing)
    wt = None
    if weights is not None:
        wt = jnp.asarray(weights, dt)
        wt = jnp.where(jnp.isfinite(wt), jnp.maximum(wt, 0.0), 0.0)
    ys, ws = [], []
    for b in range(B):
        yb = y[:, :, b]
        finite = jnp.isfinite(yb)
        wb = jnp.ones_like(yb) if wt is None else (wt if wt.ndim == 2 else wt[:, :, b])
        ws.append(jnp.where(finite & usable & (yb < saturation), wb, 0.0))
        ys.append(jnp.where(finite, yb, 0.0))
    n0 = jnp.broadcast_to(jnp.asarray(refractive_index, dt), y.shape[:1])
    ci = jnp.where(lit, g.cos_i, 0.0)
    t = _dist_arg(g.cos_nh, distribution)
    s = specular_geometry(g, n0[:, None], distribution)
    F = fresnel(g.cos_lh, n0[:, None])
    gf = jnp.where(F > 0, s / jnp.where(F > 0, F, 1.0), 0.0)
    used = sum(_sum_j((wb > 0).astype(jnp.int32)) for wb in ws)
    cc = tuple(_sum_j(wb * ci * ci) for wb in ws)
    cy = tuple(_sum_j(wb * ci * yb) for wb, yb in zip(ws, ys))
    W = sum(ws) if B > 1 else None
    wy = sum(wb * yb for wb, yb in zip(ws, ys)) if B > 1 else None
    return _Data(tuple(ys), tuple(ws), ci, t, s, gf, g.cos_lh, n0, cc, cy, W, wy), used


def _check_options(opts: FitOptions) -> None:
    if opts.distribution not in DISTRIBUTIONS:
        raise ValueError(
            f"fit_torrance_sparrow: `distribution` must be one of {DISTRIBUTIONS}, got {opts.distribution!r}"
        )
    if opts.specular not in ("shared", "per_band"):
        raise ValueError(
            f"fit_torrance_sparrow: `specular` must be 'shared' or 'per_band', got {opts.specular!r}"
        )
    if opts.method not in ("batched", "optimistix", "native"):
        raise ValueError(
            f"fit_torrance_sparrow: `method` must be 'batched', 'optimistix' or 'native', got {opts.method!r}"
        )
    if opts.method == "native":
        from silkjax import native

        native.check_options(opts.distribution, opts.specular, opts.fit_refractive_index)
        native.require()
    if len(opts.roughness_grid) < 1 or not all(0 < v < np.inf for v in opts.roughness_grid):
        raise ValueError(
            f"fit_torrance_sparrow: `roughness_grid` must hold finite positive values, got {opts.roughness_grid}"
        )
    if opts.max_steps < 1:
        raise ValueError(f"fit_torrance_sparrow: `max_steps` must be >= 1, got {opts.max_steps}")


@functools.partial(jax.jit, static_argnames=("options",))
def fit_chunk(
    intensities: ArrayLike,
    lights: ArrayLike,
    views: ArrayLike,
    normals: ArrayLike,
    weights: ArrayLike | None = None,
    refractive_index: ArrayLike = 1.55,
    saturation: ArrayLike = np.inf,
    grazing: ArrayLike = 0.05,
    *,
    options: FitOptions = FitOptions(),
) -> FitResult:
    """One jitted fit of all given pixels (no chunking, one device): the kernel behind
    :func:`fit_torrance_sparrow`, for use inside a user's own jitted pipeline. Arguments as
    there (arrays; `options` is static); returns a :class:`FitResult` of JAX arrays."""
    return _fit(
        intensities, lights, views, normals, weights, refractive_index, saturation, grazing, options
    )


@functools.lru_cache(maxsize=16)
def _sharded_fit(mesh, options: FitOptions, pixel_args: tuple[bool | None, ...]):
    """`fit_chunk` under ``shard_map``: each device fits its own block of pixels (the fit is
    independent per pixel, so no communication). `pixel_args` says per argument whether it is
    split along pixels (True), replicated (False) or absent (None). Cached: one compile per
    mesh, options and argument layout."""
    from jax.sharding import PartitionSpec as PS

    def f(*given):
        it = iter(given)
        full = [None if flag is None else next(it) for flag in pixel_args]
        return _fit(*full, options)

    specs = tuple(PS("pixels") if flag else PS() for flag in pixel_args if flag is not None)
    return jax.jit(
        jax.shard_map(f, mesh=mesh, in_specs=specs, out_specs=PS("pixels"), check_vma=False)
    )


# A pixel's intensities (or weights) far from 1 are scaled by a power of two before the fit and
# its values scaled back after: the model is linear in (d, β) and the weights enter only
# relative to each other, and power-of-two scaling is exact, so this changes nothing but
# over- and underflow. Without it, float32 cost sums and 3×3 determinants (~ (w y²)³) overflow
# past y ~ 1e6 (an infinite rms reported as converged) and underflow below y ~ 1e-6 or weights
# ~ 1e-13 (every block "singular": a silently wrong μ at the grid's edge). Pixels whose
# largest finite |value| lies in [2^-20, 2^20] are left exactly as they are.
_SCALE_LO, _SCALE_HI = 2.0**-20, 2.0**20


def _pixel_exponent(a):
    """Per-pixel power-of-two exponent ``k`` (int32 ``(P,)``) such that ``a · 2^k`` has its
    largest finite absolute value in ``[1, 2)``; 0 where that value is 0 or in range."""
    m = jnp.where(jnp.isfinite(a), jnp.abs(a), 0)
    m = jnp.max(m.reshape(m.shape[0], -1), axis=1) if m.size else jnp.zeros(m.shape[:1], m.dtype)
    _, e = jnp.frexp(m)  # m = f 2^e, f in [0.5, 1)
    need = (m > 0) & ((m < _SCALE_LO) | (m > _SCALE_HI))
    return jnp.where(need, 1 - e, 0).astype(jnp.int32)


def _times_pow2(a, k):
    """``a · 2^k`` (``k`` per pixel, broadcast over a's trailing axes) in two normal-range
    factors (a single 2^k may be subnormal, which XLA:CPU flushes to zero); results beyond
    the dtype's range are clipped to ``±finfo.max``."""
    k = k.reshape(k.shape + (1,) * (a.ndim - 1))
    one = jnp.ones((), a.dtype)
    h = k // 2
    out = a * jnp.ldexp(one, h).astype(a.dtype) * jnp.ldexp(one, k - h).astype(a.dtype)
    big = jnp.finfo(a.dtype).max
    return jnp.where(jnp.isnan(a), a, jnp.clip(out, -big, big))


def _fit(
    intensities, lights, views, normals, weights, refractive_index, saturation, grazing, options
):
    opts = options
    if not opts.roughness_grid:
        opts = dataclasses.replace(opts, roughness_grid=default_roughness_grid(opts.distribution))
    _check_options(opts)
    y = jnp.asarray(intensities)
    if not jnp.issubdtype(y.dtype, jnp.floating):
        y = y.astype(jnp.float32)
    dt = y.dtype
    B = y.shape[2]
    nb, k = _sizes(B, opts)
    ky = _pixel_exponent(y)
    # a scaled pixel's saturated readings are dropped here, before the scaling (same weight 0)
    y = jnp.where((ky != 0)[:, None, None] & (y >= jnp.asarray(saturation, dt)), jnp.nan, y)
    y = _times_pow2(y, ky)
    if weights is not None:
        weights = jnp.asarray(weights, dt)
        weights = _times_pow2(weights, _pixel_exponent(weights))
    if opts.method == "native":  # prepare, start, LM and covariance in C++ (silkjax.native)
        from silkjax.native import fit_raw

        xs, var_log, cost, steps, done, used, sum_w = fit_raw(
            y, lights, views, normals, weights, refractive_index, saturation, grazing, opts
        )
        x = [xs[:, i] for i in range(k)]
        n0 = jnp.broadcast_to(jnp.asarray(refractive_index, dt), y.shape[:1])
    else:
        data, used = prepare(
            y,
            lights,
            views,
            normals,
            weights,
            refractive_index,
            jnp.asarray(saturation, dt),
            jnp.asarray(grazing, dt),
            opts.distribution,
        )
        active = used >= k + 1
        x0 = _start(data, opts)
        if opts.method == "batched":
            # inactive pixels never move: x and the normal equations stay those of x0
            x, steps, done, (cost, A, C, Dm) = _lm_batched(
                x0, data, active, jnp.maximum(used - k, 1).astype(dt), opts
            )
        else:
            xs, steps, done = _lm_optimistix(jnp.stack(x0, axis=-1), data, active, opts)
            x = [xs[:, i] for i in range(k)]
            cost, A, C, Dm, _, _ = _normal_equations(x, data, opts)
        var_log = jnp.stack(_covariance_diag(A, C, Dm, opts), axis=-1)
        sum_w, n0 = sum(_sum_j(wb) for wb in data.w), data.n0
    active = used >= k + 1
    x = jnp.stack(x, axis=-1)
    p = jnp.exp(x)  # natural parameters; d/dx = p (and n − 1 for n = 1 + exp(x))
    scale = p
    if opts.fit_refractive_index:
        p = p.at[:, -1].add(1.0)
    dof = jnp.maximum(used - k, 1).astype(dt)
    sigma2 = cost / dof
    big = jnp.finfo(dt).max
    std = scale * jnp.sqrt(var_log * sigma2[:, None])
    std = jnp.where((var_log < big) & jnp.isfinite(std), std, big)
    rms = jnp.sqrt(cost / jnp.maximum(sum_w, jnp.finfo(dt).tiny))
    beta = p[:, B : B + nb]
    no_hl = jnp.max(beta, axis=-1) <= 1e-5
    code = jnp.where(
        ~active,
        RESULTS.too_few_observations,
        jnp.where(~done, RESULTS.max_steps_reached, jnp.where(no_hl, RESULTS.no_highlight, 0)),
    ).astype(jnp.int8)
    act = active[:, None]
    beta = jnp.where(act, beta, 0.0)
    n = p[:, -1] if opts.fit_refractive_index else n0
    n_std = std[:, -1] if opts.fit_refractive_index else jnp.zeros_like(n)
    shared = opts.specular == "shared"
    back = lambda a: _times_pow2(a, -ky)  # the intensities' scale back on (d, β, rms)
    beta = back(beta)
    std_db = jnp.where(std[:, : B + nb] < big, back(std[:, : B + nb]), big)
    return FitResult(
        diffuse=back(jnp.where(act, p[:, :B], 0.0)),
        specular=beta[:, 0] if shared else beta,
        roughness=p[:, B + nb],
        refractive_index=n,
        diffuse_std=std_db[:, :B],
        specular_std=std_db[:, B] if shared else std_db[:, B : B + nb],
        roughness_std=std[:, B + nb],
        refractive_index_std=n_std,
        rms=back(jnp.where(active, rms, 0.0)),
        converged=(code == RESULTS.successful) | (code == RESULTS.no_highlight),
        num_steps=steps,
        num_used=used,
        result=code,
    )


def _check_shapes(y_shape, lights, views, normals, weights) -> None:
    where = "fit_torrance_sparrow"
    if len(y_shape) != 3:
        raise ValueError(f"{where}: `intensities` must have shape (P, J, B), got {tuple(y_shape)}")
    P, J, B = y_shape
    if B < 1:
        raise ValueError(
            f"{where}: `intensities` has no bands (shape {tuple(y_shape)}), expected B >= 1"
        )
    for name, a in (("lights", lights), ("views", views)):
        if tuple(a.shape) not in ((J, 3), (P, J, 3)):
            raise ValueError(
                f"{where}: `{name}` must have shape ({J}, 3) or ({P}, {J}, 3), got {tuple(a.shape)}"
            )
    if tuple(normals.shape) != (P, 3):
        raise ValueError(f"{where}: `normals` must have shape ({P}, 3), got {tuple(normals.shape)}")
    if weights is not None and tuple(weights.shape) not in ((P, J), (P, J, B)):
        raise ValueError(
            f"{where}: `weights` must have shape ({P}, {J}) or ({P}, {J}, {B}), got {tuple(weights.shape)}"
        )


def fit_torrance_sparrow(
    intensities: ArrayLike,
    lights: ArrayLike,
    views: ArrayLike,
    normals: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    refractive_index: float | ArrayLike = 1.55,
    fit_refractive_index: bool = False,
    distribution: str = "gaussian",
    specular: str = "shared",
    saturation: float | None = None,
    grazing: float = 0.05,
    method: str = "batched",
    roughness_grid: Sequence[float] | None = None,
    max_steps: int = 50,
    xtol: float = 1e-4,
    chunk_size: int = 16384,
    devices: Sequence[jax.Device] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> FitResult:
    """Fit the Torrance–Sparrow model per pixel (see the module docstring for the algorithm).

    **Arguments:**

    - `intensities`: ``(P, J, B)`` white-normalised reflectance factors per pixel, configuration
      and band; any array-like that slices (a NumPy memmap streams from disk chunk by chunk).
    - `lights`, `views`: unit directions ``(J, 3)`` shared by all pixels or ``(P, J, 3)`` per
      pixel, pointing away from the surface (sample frame, DESIGN.md §2).
    - `normals`: ``(P, 3)`` unit normals (e.g. from photometric stereo; ``(0, 0, 1)`` if flat).
    - `weights`: optional ``(P, J)`` or ``(P, J, B)`` observation weights (e.g. inverse
      variances); 0 drops an observation. Saturated (``>= saturation``), non-finite, back-facing
      and grazing (cos θi or cos θr ``< grazing``) observations always get 0.
    - `refractive_index`: n, scalar or ``(P,)`` (the start value when `fit_refractive_index`).
    - `distribution`: facet distribution ``"gaussian"`` (the paper's, μ in radians),
      ``"beckmann"`` or ``"ggx"``.
    - `specular`: ``"shared"`` β (neutral highlight) or ``"per_band"`` β with a shared μ.
    - `method`: ``"batched"`` (fast, default) or ``"optimistix"`` (reference), or ``"native"``:
      the optional C++/XLA FFI kernel of :mod:`silkjax.native` (same algorithm and results as
      ``"batched"``, CPU, several times faster; needs a C++ compiler on first use, supports
      ``specular="shared"`` with a fixed refractive index only, else a ``ValueError``). It is
      called directly on the host arrays, without XLA (:func:`silkjax.native.fit_arrays`):
      in-memory float arrays go in one call when there is no `progress`, other inputs
      `chunk_size` rows at a time; `devices` does not apply.
    - `roughness_grid`: μ values of the start-point search (default 12 values, 0.02 … 1; the
      best is refined by a parabola through its neighbours).
    - `max_steps`, `xtol`: LM iteration limit and relative step tolerance.
    - `chunk_size`: pixels per compiled call (the tail is padded, so one compile serves any P);
      rounded up to a multiple of the number of devices.
    - `devices`: devices to shard each chunk's pixel axis over (default: ``jax.devices()``).
    - `progress`: called as ``progress(pixels_done, P)`` after each chunk.

    **Returns:** :class:`FitResult` of NumPy arrays. All values are finite.
    """
    y_shape = tuple(np.shape(intensities))
    as_np = lambda a: a if a is None or hasattr(a, "shape") else np.asarray(a)
    lights, views, normals, weights = map(as_np, (lights, views, normals, weights))
    _check_shapes(y_shape, lights, views, normals, weights)
    opts = FitOptions(
        distribution=distribution,
        specular=specular,
        fit_refractive_index=fit_refractive_index,
        method=method,
        roughness_grid=tuple(float(v) for v in roughness_grid)
        if roughness_grid is not None
        else default_roughness_grid(distribution),
        max_steps=int(max_steps),
        xtol=float(xtol),
    )
    _check_options(opts)
    P, J, B = y_shape
    dtype = np.dtype(getattr(intensities, "dtype", np.float32))
    if not np.issubdtype(dtype, np.floating) or dtype == np.float16:
        dtype = np.dtype(np.float32)
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        dtype = np.dtype(np.float32)
    n_arr = np.asarray(refractive_index, dtype)
    if n_arr.ndim not in (0, 1) or (n_arr.ndim == 1 and n_arr.shape != (P,)):
        raise ValueError(
            f"fit_torrance_sparrow: `refractive_index` must be a scalar or shape ({P},), got {n_arr.shape}"
        )
    if np.any(~((n_arr > 1.0) & (n_arr <= 1e6))):  # inf or 1e30: an overflowing Fresnel, NaN
        raise ValueError("fit_torrance_sparrow: `refractive_index` must be > 1 and finite (<= 1e6)")
    devices = list(devices) if devices is not None else jax.devices()
    nd = len(devices)
    chunk = max(1, min(int(chunk_size), P))
    chunk = -(-chunk // nd) * nd
    sharding = None
    if nd > 1:
        from jax.sharding import AxisType, NamedSharding
        from jax.sharding import PartitionSpec as PS

        mesh = jax.make_mesh((nd,), ("pixels",), axis_types=(AxisType.Auto,), devices=devices)
        sharding = NamedSharding(mesh, PS("pixels"))
        replicated = NamedSharding(mesh, PS())
    else:
        sharding = replicated = devices[0]

    sat = np.asarray(np.inf if saturation is None else saturation, dtype)
    graz = np.asarray(grazing, dtype)
    if sat.ndim != 0 or not sat > 0:  # NaN here dropped every observation silently
        raise ValueError(
            f"fit_torrance_sparrow: `saturation` must be a number > 0 (or None), got {saturation!r}"
        )
    if graz.ndim != 0 or not 0.0 <= graz < 1.0:
        raise ValueError(
            f"fit_torrance_sparrow: `grazing` must be a cosine in [0, 1), got {grazing!r}"
        )
    per_pixel = lambda a: (
        a is not None and np.ndim(a) >= 1 and np.shape(a)[0] == P and np.ndim(a) == 3
    )

    def load(a, lo, hi, shard, fill=0.0):
        part = np.asarray(a[lo:hi], dtype)
        if hi - lo < chunk:  # pad the tail: unit +z vectors, n = fill, zero signal
            pad = np.full((chunk - (hi - lo),) + part.shape[1:], fill, dtype)
            if part.shape[-1:] == (3,) and a is not intensities:
                pad[..., :2], pad[..., 2] = 0.0, 1.0
            part = np.concatenate([part, pad])
        return jax.device_put(part, shard)

    def check_units(name, a, lo=0):
        a = np.asarray(a, np.float64)
        norm = np.linalg.norm(a, axis=-1)
        bad = ~(np.abs(norm - 1.0) <= 1e-3)
        if np.any(bad):
            i = np.argwhere(bad)[0]
            at = ", ".join(str(int(v) + (lo if k == 0 else 0)) for k, v in enumerate(i))
            raise ValueError(
                f"fit_torrance_sparrow: `{name}`[{at}] has length {norm[tuple(i)]:.4g}, "
                "must be a unit vector (normalise the directions)"
            )

    for name, a in (("lights", lights), ("views", views)):
        if not per_pixel(a):
            check_units(name, a)
        elif opts.method == "native":  # the XLA path checks each chunk as it loads it
            for lo in range(0, P, chunk):  # per-pixel ones were not checked: a length-2
                check_units(name, a[lo : lo + chunk], lo)  # light halved d silently
    if P == 0:  # no pixels: empty arrays of the fields' shapes and dtypes
        one = jax.eval_shape(
            lambda: fit_chunk(
                jnp.zeros((1, J, B), dtype), jnp.zeros((J, 3), dtype) + jnp.array([0, 0, 1], dtype),
                jnp.zeros((J, 3), dtype) + jnp.array([0, 0, 1], dtype),
                jnp.array([[0, 0, 1]], dtype), None, 1.5,
                options=dataclasses.replace(opts, method="batched"),
            )
        )  # fmt: skip
        return FitResult(
            **{
                f.name: np.empty((0,) + getattr(one, f.name).shape[1:], getattr(one, f.name).dtype)
                for f in dataclasses.fields(one)
            }
        )
    if opts.method == "native":  # the C++ kernel on the host arrays directly, no XLA dispatch
        from silkjax import native

        # (the kernel scales a pixel far from 1 by a power of two itself, as _fit does)
        res = native.fit_arrays(
            intensities, lights, views, normals, weights, n_arr, sat, graz, opts, dtype,
            chunk_size, progress,
        )  # fmt: skip
        return FitResult(**res)
    L_full = None if per_pixel(lights) else jax.device_put(np.asarray(lights, dtype), replicated)
    V_full = None if per_pixel(views) else jax.device_put(np.asarray(views, dtype), replicated)
    out: dict[str, np.ndarray] = {}
    pending = None

    def collect(item):
        lo, hi, res = item
        for f in dataclasses.fields(res):
            v = np.asarray(getattr(res, f.name))[: hi - lo]
            if f.name not in out:
                out[f.name] = np.empty((P,) + v.shape[1:], v.dtype)
            out[f.name][lo:hi] = v
        if progress is not None:
            progress(hi, P)

    pixel_args = (
        True,
        L_full is None,
        V_full is None,
        True,
        None if weights is None else True,
        n_arr.ndim == 1,
        False,
        False,
    )
    if nd > 1:
        run = _sharded_fit(mesh, opts, pixel_args)
    else:
        run = lambda *a: fit_chunk(*a, options=opts)
    for lo in range(0, P, chunk):
        hi = min(lo + chunk, P)
        check_units("normals", normals[lo:hi], lo)
        for name, a in (("lights", lights), ("views", views)):
            if per_pixel(a):
                check_units(name, a[lo:hi], lo)
        args = [
            load(intensities, lo, hi, sharding, fill=np.nan),  # padded pixels: no observations
            L_full if L_full is not None else load(lights, lo, hi, sharding),
            V_full if V_full is not None else load(views, lo, hi, sharding),
            load(normals, lo, hi, sharding),
            None if weights is None else load(weights, lo, hi, sharding),
            jax.device_put(n_arr, replicated)
            if n_arr.ndim == 0
            else load(n_arr, lo, hi, sharding, fill=1.5),
            jax.device_put(sat, replicated),
            jax.device_put(graz, replicated),
        ]
        if nd > 1:
            args = [a for a in args if a is not None]
        res = run(*args)
        if pending is not None:
            collect(pending)  # overlaps the host copy with the next chunk's compute
        pending = (lo, hi, res)
    if pending is not None:
        collect(pending)
    return FitResult(**out)


# ----------------------------------------------------------------------------------------------
# The reflection-model family (issue 13): any model of silkjax.models, a per-pixel choice among
# several, and normal refinement. `fit_torrance_sparrow` above stays the paper's fast path
# (`fit_reflectance(model="paper")` dispatches to it).
from silkjax.models import fit_reflectance, predict  # noqa: E402

__all__ += ["fit_reflectance", "predict"]
