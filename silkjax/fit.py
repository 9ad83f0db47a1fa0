"""Per-pixel Torrance–Sparrow fit: diffuse band values, specular weight β, roughness μ (and
optionally the refractive index n) from goniometric observations, by Levenberg–Marquardt.

Model (white-normalised band form, :mod:`silkjax.reflectance`)::

    ρ_jb = d_b cosθi_j + β_b F_j D(μ, φ_j) G_j / cosθr_j

for configurations ``j = 1..J`` and bands ``b = 1..B``; ``β_b = β`` for a neutral highlight
(``specular="shared"``, the paper's model) or one β per band (``specular="per_band"``, for the
coloured sheen of dyed silk). The paper's single-band fit of (α, β, μ) is ``B = 1``.

Algorithm, per pixel:

1. *Start point by variable projection.* For fixed μ the model is linear in (d, β); on a grid of
   μ values solve that small non-negative least-squares problem in closed form and keep the best.
2. *Levenberg–Marquardt* on ``x = log(parameters)`` (positivity by reparameterisation;
   ``n = 1 + exp(x_n)``) minimising ``Σ w_jb (ρ_jb(x) − y_jb)²``.

Two implementations of step 2 give the same answer (a test pins them pixel by pixel):

- ``method="batched"`` (default, fast): pixels on the last axis; the normal equations have an
  arrow structure (each band's local parameters couple only through the shared ones), so they
  are solved in closed form by a Schur complement of at most 3×3; Marquardt damping with
  per-pixel accept/reject; a pixel stops updating once its step is below `xtol`, and a chunk stops
  when all its pixels have.
- ``method="optimistix"``: ``optimistix.least_squares`` with ``LevenbergMarquardt`` vmapped over
  pixels (``throw=False``): the reference and robust path.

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
from silkjax.geometry import geometry as _geometry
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
    - `method`: ``"batched"`` | ``"optimistix"``.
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
# Batched kernel. Layout: pixels first, ``(P, J, B)`` observations, ``(P, J)`` geometry, ``(P, k)``
# parameters; reductions run over the minor (configuration, band) axes. Measured on this CPU, the
# minor-axis reductions are 2.7x faster than pixels-last column reductions (benchmarks/README.md).


class _Data(eqx.Module):
    y: Array  # (P, J, B)
    w: Array  # (P, J, B)
    ci: Array  # (P, J) cos θi, 0 where not lit
    t: Array  # (P, J) parameter-free argument of D
    s: Array  # (P, J) F·G/cosθr·(D factor) at the fixed n
    gf: Array  # (P, J) G/cosθr·(D factor) (for a fitted n)
    clh: Array  # (P, J) cos θH (for a fitted n)
    n0: Array  # (P,) refractive index (start / fixed)


def _sizes(B: int, opts: FitOptions) -> tuple[int, int]:
    nb = B if opts.specular == "per_band" else 1
    return nb, B + nb + 1 + int(opts.fit_refractive_index)


def _normal_equations(x: Array, data: _Data, opts: FitOptions):
    """Cost, gradient and Gauss–Newton matrix at ``x (P, k)`` in arrow form.

    Returns ``(cost, A, C, Dm, gl, gs)``: ``A`` the nl×nl local blocks (entries ``(P, B)``),
    ``C`` the nl×ns coupling (``(P, B)``), ``Dm`` the ns×ns shared block (``(P,)``), and the local
    and shared gradients. Local parameters of band b: ``log d_b`` (and ``log β_b`` per band);
    shared: ``log β`` (when shared), ``log μ``, (``log(n − 1)``).
    """
    B = data.y.shape[2]
    nb, _ = _sizes(B, opts)
    kind = opts.distribution
    d = jnp.exp(x[:, :B])  # (P, B)
    beta = jnp.exp(x[:, B : B + nb])  # (P, nb)
    mu = jnp.exp(x[:, B + nb])  # (P,)
    D, dD = _dist_eval(data.t, mu[:, None], kind)  # (P, J)
    if opts.fit_refractive_index:
        n = 1.0 + jnp.exp(x[:, B + nb + 1])
        F, dF = jax.jvp(lambda nn: fresnel(data.clh, nn), (n[:, None],), ((n - 1.0)[:, None],))
        s, ds = F * data.gf, dF * data.gf
    else:
        s = data.s
    q = s * D  # (P, J)
    jd = d[:, None, :] * data.ci[:, :, None]  # (P, J, B): ∂/∂log d_b (band b only)
    jb = beta[:, None, :] * q[:, :, None]  # (P, J, nb→B): ∂/∂log β
    r = jd + jb - data.y
    w = data.w
    wr = w * r
    cost = jnp.sum(wr * r, axis=(1, 2))
    shared_cols = [beta[:, None, :] * (s * dD)[:, :, None]]  # ∂/∂log μ
    if opts.fit_refractive_index:
        shared_cols.append(beta[:, None, :] * (ds * D)[:, :, None])
    if opts.specular == "per_band":
        local_cols = [jd, jb]
    else:
        local_cols = [jd]
        shared_cols = [jb] + shared_cols
    sum_j = lambda a: jnp.sum(a, axis=1)
    sum_jb = lambda a: jnp.sum(a, axis=(1, 2))
    wl = [w * c for c in local_cols]
    ws = [w * c for c in shared_cols]
    A = [[sum_j(wl[i] * lc) for lc in local_cols] for i in range(len(wl))]
    C = [[sum_j(wl[i] * sc) for sc in shared_cols] for i in range(len(wl))]
    Dm = [[sum_jb(ws[i] * sc) for sc in shared_cols] for i in range(len(ws))]
    gl = [sum_j(c * wr) for c in local_cols]
    gs = [sum_jb(c * wr) for c in shared_cols]
    return cost, A, C, Dm, gl, gs


def _schur(A, C, Dm, lam=None):
    """Inverse local blocks ``Ai``, ``Ai C`` and the Schur complement of the (damped) arrow
    matrix."""
    nl, ns = len(A), len(Dm)
    if lam is not None:
        A = [
            [A[i][k] * (1.0 + lam[:, None]) if i == k else A[i][k] for k in range(nl)]
            for i in range(nl)
        ]
        Dm = [
            [Dm[i][k] * (1.0 + lam) if i == k else Dm[i][k] for k in range(ns)] for i in range(ns)
        ]
    Ai, ok_l = _inv_sym(A)
    AiC = [[sum(Ai[i][m] * C[m][k] for m in range(nl)) for k in range(ns)] for i in range(nl)]
    S = [
        [
            Dm[k][l] - jnp.sum(sum(C[m][k] * AiC[m][l] for m in range(nl)), axis=-1)
            for l in range(ns)
        ]
        for k in range(ns)
    ]
    return Ai, AiC, S, ok_l


def _solve_arrow(A, C, Dm, gl, gs, lam):
    """Solve ``(JᵀJ + λ diag(JᵀJ)) δ = −Jᵀr`` by the Schur complement of the local blocks.
    Returns the step as lists (local entries ``(P, B)``, shared ``(P,)``)."""
    nl, ns = len(A), len(Dm)
    Ai, AiC, S, _ = _schur(A, C, Dm, lam)
    Aig = _matvec(Ai, gl)
    rhs = [gs[k] - jnp.sum(sum(C[m][k] * Aig[m] for m in range(nl)), axis=-1) for k in range(ns)]
    Si, _ = _inv_sym(S)
    ds = _matvec(Si, rhs)
    dl = [Aig[i] - sum(AiC[i][k] * ds[k][:, None] for k in range(ns)) for i in range(nl)]
    return [-v for v in dl], [-v for v in ds]


def _pack(local, shared, opts: FitOptions) -> Array:
    """Lists in arrow order -> ``(P, k)`` in parameter order [d (B), β (nb), μ, (n)]."""
    if opts.specular == "per_band":
        cols = [local[0], local[1], shared[0][:, None]]
        rest = shared[1:]
    else:
        cols = [local[0], shared[0][:, None], shared[1][:, None]]
        rest = shared[2:]
    cols += [v[:, None] for v in rest]
    return jnp.concatenate(cols, axis=-1)


def _covariance_diag(A, C, Dm, opts: FitOptions) -> Array:
    """Diagonal of ``(JᵀJ)⁻¹`` in parameter order ``(P, k)``; ``finfo.max`` for parameters the
    data do not determine (singular blocks)."""
    nl, ns = len(A), len(Dm)
    Ai, AiC, S, ok_l = _schur(A, C, Dm)
    Si, ok_s = _inv_sym(S)
    big = jnp.finfo(Dm[0][0].dtype).max
    local = []
    for i in range(nl):
        v = Ai[i][i]
        for k in range(ns):
            for l in range(ns):
                v = v + AiC[i][k] * Si[k][l][:, None] * AiC[i][l]
        local.append(jnp.where(ok_l & ok_s[:, None], v, big))
    shared = [jnp.where(ok_s, Si[k][k], big) for k in range(ns)]
    return _pack(local, shared, opts)


def _start(data: _Data, opts: FitOptions) -> Array:
    """Variable-projection start ``x0 (P, k)``: for each μ on the grid, the non-negative LS
    solution for (d, β) in closed form; the μ with the lowest cost wins."""
    y, w, ci = data.y, data.w, data.ci
    P, _, B = y.shape
    dt = y.dtype
    c3 = ci[:, :, None]
    wc = w * c3
    cc = jnp.sum(wc * c3, axis=1)  # (P, B)
    cy = jnp.sum(wc * y, axis=1)
    yy = jnp.sum(w * y * y, axis=1)
    safe = lambda a: jnp.where(a > 0, a, 1.0)
    s = data.s
    if opts.fit_refractive_index:
        s = fresnel(data.clh, data.n0[:, None]) * data.gf
    grid = jnp.asarray(opts.roughness_grid, dt)

    def band_cost(d, b, cq, qq, qy):
        return yy - 2 * d * cy - 2 * b * qy + d * d * cc + 2 * d * b * cq + b * b * qq

    def one(mu):
        D, _ = _dist_eval(data.t, mu, opts.distribution)
        q = (s * D)[:, :, None]  # (P, J, 1)
        wq = w * q
        cq = jnp.sum(wq * c3, axis=1)  # (P, B)
        qq = jnp.sum(wq * q, axis=1)
        qy = jnp.sum(wq * y, axis=1)
        if opts.specular == "per_band":  # exact 2×2 NNLS per band
            det = cc * qq - cq * cq
            okd = det > 1e-12 * safe(cc * qq)
            d_u = jnp.where(okd, (qq * cy - cq * qy) / safe(det), 0.0)
            b_u = jnp.where(okd, (cc * qy - cq * cy) / safe(det), 0.0)
            both = okd & (d_u >= 0) & (b_u >= 0)
            d1 = jnp.where(cc > 0, jnp.maximum(cy, 0) / safe(cc), 0.0)
            b1 = jnp.where(qq > 0, jnp.maximum(qy, 0) / safe(qq), 0.0)
            use_d = band_cost(d1, 0.0, cq, qq, qy) <= band_cost(0.0, b1, cq, qq, qy)
            d = jnp.where(both, d_u, jnp.where(use_d, d1, 0.0))
            b = jnp.where(both, b_u, jnp.where(use_d, 0.0, b1))
        else:  # shared β: eliminate each d_b, solve for β, clip, one projected pass
            num = jnp.sum(qy - jnp.where(cc > 0, cq * cy / safe(cc), 0.0), axis=1)
            den = jnp.sum(qq - jnp.where(cc > 0, cq * cq / safe(cc), 0.0), axis=1)
            b = jnp.maximum(jnp.where(den > 0, num / safe(den), 0.0), 0.0)[:, None]
            d = jnp.where(cc > 0, jnp.maximum(cy - b * cq, 0.0) / safe(cc), 0.0)
            qq_all = jnp.sum(qq, axis=1)
            b = jnp.maximum(
                jnp.where(qq_all > 0, jnp.sum(qy - d * cq, axis=1) / safe(qq_all), 0.0), 0.0
            )[:, None]
            d = jnp.where(cc > 0, jnp.maximum(cy - b * cq, 0.0) / safe(cc), 0.0)
        return jnp.sum(band_cost(d, b, cq, qq, qy), axis=1), d, b

    def body(carry, mu):
        best, bd, bb, bm = carry
        c, d, b = one(mu)
        better = c < best
        return (
            jnp.where(better, c, best),
            jnp.where(better[:, None], d, bd),
            jnp.where(better[:, None], b, bb),
            jnp.where(better, mu, bm),
        ), None

    nb, _ = _sizes(B, opts)
    init = (
        jnp.full((P,), jnp.inf, dt),
        jnp.zeros((P, B), dt),
        jnp.zeros((P, nb), dt),
        jnp.full((P,), grid[len(opts.roughness_grid) // 2], dt),
    )
    (_, d, b, mu), _ = jax.lax.scan(body, init, grid)
    floor = jnp.asarray(1e-6, dt)
    cols = [jnp.log(jnp.maximum(d, floor)), jnp.log(jnp.maximum(b, floor)), jnp.log(mu)[:, None]]
    if opts.fit_refractive_index:
        cols.append(jnp.log(jnp.maximum(data.n0 - 1.0, 1e-3))[:, None])
    return jnp.concatenate(cols, axis=-1)


def _lm_loop(x, lam, steps, stop, data: _Data, dof: Array, opts: FitOptions, until: int):
    """LM iterations on all given pixels until fewer than `until` are still running (or none),
    each pixel at most ``opts.max_steps`` steps in total. Returns ``(x, lam, steps, stop, conv)``."""
    dt = x.dtype
    cost, A, C, Dm, gl, gs = _normal_equations(x, data, opts)
    xtol = jnp.asarray(opts.xtol, dt)
    ftol = jnp.asarray(opts.ftol, dt)
    conv = jnp.zeros_like(stop)

    def cond(state):
        return jnp.sum(~state[8]) > until

    def body(state):
        x, cost, A, C, Dm, gl, gs, lam, stop, conv, steps = state
        dl, ds = _solve_arrow(A, C, Dm, gl, gs, lam)
        step = _pack(dl, ds, opts)
        step = jnp.clip(jnp.where(jnp.isfinite(step), step, 0.0), -5.0, 5.0)
        xn = x + step
        cn, An, Cn, Dn, gln, gsn = _normal_equations(xn, data, opts)
        accept = (cn <= cost) & jnp.isfinite(cn) & ~stop
        small = jnp.max(jnp.abs(step), axis=-1) <= xtol
        flat = accept & (cost - cn <= ftol * cost / dof)

        def pick(new, old):
            m = accept.reshape(accept.shape + (1,) * (new.ndim - 1))
            return jnp.where(m, new, old)

        x = pick(xn, x)
        cost = pick(cn, cost)
        A, C, Dm, gl, gs = jax.tree_util.tree_map(pick, (An, Cn, Dn, gln, gsn), (A, C, Dm, gl, gs))
        lam = jnp.where(stop, lam, jnp.where(accept, jnp.maximum(lam * 0.3, 1e-7), lam * 10.0))
        steps = steps + (~stop).astype(jnp.int32)
        conv = conv | (~stop & (small | flat | (lam > 1e10)))
        stop = stop | conv | (steps >= opts.max_steps)
        return x, cost, A, C, Dm, gl, gs, lam, stop, conv, steps

    state = (x, cost, A, C, Dm, gl, gs, lam, stop, conv, steps)
    x, *_, lam, stop, conv, steps = jax.lax.while_loop(cond, body, state)
    return x, lam, steps, stop, conv


def _lm_batched(x0: Array, data: _Data, active: Array, dof: Array, opts: FitOptions):
    """Pixel-batched LM with per-pixel accept/reject; returns ``(x, steps, converged)``.

    A pixel stops when its step is below `xtol`, or when an accepted step lowered the cost by
    less than ``ftol · σ²`` (σ² = cost/dof, the residual variance): the parameters then sit within
    a small fraction of their standard errors of the optimum.

    Slow pixels do not hold up the chunk: all pixels iterate together until at most a quarter
    are still running; those are gathered into a buffer a quarter the size and go on there, and
    so on (P, P/4, P/16, ...). A pixel's iterates do not depend on which pixels share its batch.
    """
    P = x0.shape[0]
    lam = jnp.full((P,), 1e-3, x0.dtype)
    steps = jnp.zeros((P,), jnp.int32)
    stop = ~active
    conv = jnp.zeros_like(stop)
    x = x0
    sizes = [P]
    while sizes[-1] // 4 >= 256:
        sizes.append(sizes[-1] // 4)
    for level, cap in enumerate(sizes):
        until = sizes[level + 1] if level + 1 < len(sizes) else 0
        if level == 0:
            x, lam, steps, stop, c = _lm_loop(x, lam, steps, stop, data, dof, opts, until)
            conv = c
            continue
        (idx,) = jnp.nonzero(~stop, size=cap, fill_value=P)
        real = idx < P
        g = jnp.minimum(idx, P - 1)
        sub = jax.tree_util.tree_map(lambda a, g=g: a[g], data)
        xs, ls, ss, st, cs = _lm_loop(
            x[g], lam[g], steps[g], stop[g] | ~real, sub, dof[g], opts, until
        )
        put = lambda a, v, idx=idx: a.at[idx].set(v, mode="drop")
        x, lam, steps = put(x, xs), put(lam, ls), put(steps, ss)
        stop, conv = put(stop, st | ~real), put(conv, cs | conv[g])
    return x, steps, conv | ~active


def _residual_one(x: Array, args) -> Array:
    """Per-pixel weighted residuals ``(J·B,)`` of the log-parameters ``x (k,)``: the readable
    reference of the model, used by the optimistix path."""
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
    x, steps, ok = jax.vmap(one)(x0, d.y, d.w, d.ci, d.t, d.s, d.gf, d.clh)
    x = jnp.where(active[:, None], x, x0)
    return x, jnp.where(active, steps, 0).astype(jnp.int32), ok | ~active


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
    N = jnp.asarray(normals, dt)[:, None, :]  # (P, 1, 3)
    L = jnp.asarray(lights, dt)
    V = jnp.asarray(views, dt)
    g = _geometry(N, L if L.ndim == 3 else L[None], V if V.ndim == 3 else V[None])  # (P, J)
    lit = g.lit(0.0)
    usable = lit & (g.cos_i >= grazing) & (g.cos_r >= grazing)
    finite = jnp.isfinite(y)
    w = jnp.ones_like(y) if weights is None else jnp.asarray(weights, dt)
    if w.ndim == 2:
        w = w[..., None]
    w = jnp.where(jnp.isfinite(w), jnp.maximum(w, 0.0), 0.0)
    w = jnp.where(finite & usable[..., None] & (y < saturation), w, 0.0) * jnp.ones_like(y)
    y = jnp.where(finite, y, 0.0)
    n0 = jnp.broadcast_to(jnp.asarray(refractive_index, dt), y.shape[:1])
    ci = jnp.where(lit, g.cos_i, 0.0)
    t = _dist_arg(g.cos_nh, distribution)
    s = specular_geometry(g, n0[:, None], distribution)
    F = fresnel(g.cos_lh, n0[:, None])
    gf = jnp.where(F > 0, s / jnp.where(F > 0, F, 1.0), 0.0)
    used = jnp.sum(w > 0, axis=(1, 2)).astype(jnp.int32)
    clh = jnp.broadcast_to(g.cos_lh, ci.shape)
    return _Data(y, w, ci, t, s, gf, clh, n0), used


def _check_options(opts: FitOptions) -> None:
    if opts.distribution not in DISTRIBUTIONS:
        raise ValueError(
            f"fit_torrance_sparrow: `distribution` must be one of {DISTRIBUTIONS}, got {opts.distribution!r}"
        )
    if opts.specular not in ("shared", "per_band"):
        raise ValueError(
            f"fit_torrance_sparrow: `specular` must be 'shared' or 'per_band', got {opts.specular!r}"
        )
    if opts.method not in ("batched", "optimistix"):
        raise ValueError(
            f"fit_torrance_sparrow: `method` must be 'batched' or 'optimistix', got {opts.method!r}"
        )
    if len(opts.roughness_grid) < 1 or min(opts.roughness_grid) <= 0:
        raise ValueError(
            f"fit_torrance_sparrow: `roughness_grid` must hold positive values, got {opts.roughness_grid}"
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
    B = y.shape[2]
    nb, k = _sizes(B, opts)
    active = used >= k + 1
    x0 = _start(data, opts)
    if opts.method == "batched":
        x, steps, done = _lm_batched(x0, data, active, jnp.maximum(used - k, 1).astype(dt), opts)
    else:
        x, steps, done = _lm_optimistix(x0, data, active, opts)
    x = jnp.where(active[:, None], x, x0)
    cost, A, C, Dm, _, _ = _normal_equations(x, data, opts)
    var_log = _covariance_diag(A, C, Dm, opts)
    p = jnp.exp(x)  # natural parameters; d/dx = p (and n − 1 for n = 1 + exp(x))
    scale = p
    if opts.fit_refractive_index:
        p = p.at[:, -1].add(1.0)
    dof = jnp.maximum(used - k, 1).astype(dt)
    sigma2 = cost / dof
    big = jnp.finfo(dt).max
    std = scale * jnp.sqrt(var_log * sigma2[:, None])
    std = jnp.where((var_log < big) & jnp.isfinite(std), std, big)
    rms = jnp.sqrt(cost / jnp.maximum(jnp.sum(data.w, axis=(1, 2)), jnp.finfo(dt).tiny))
    beta = p[:, B : B + nb]
    no_hl = jnp.max(beta, axis=-1) <= 1e-5
    code = jnp.where(
        ~active,
        RESULTS.too_few_observations,
        jnp.where(~done, RESULTS.max_steps_reached, jnp.where(no_hl, RESULTS.no_highlight, 0)),
    ).astype(jnp.int8)
    act = active[:, None]
    beta = jnp.where(act, beta, 0.0)
    n = p[:, -1] if opts.fit_refractive_index else data.n0
    n_std = std[:, -1] if opts.fit_refractive_index else jnp.zeros_like(n)
    shared = opts.specular == "shared"
    return FitResult(
        diffuse=jnp.where(act, p[:, :B], 0.0),
        specular=beta[:, 0] if shared else beta,
        roughness=p[:, B + nb],
        refractive_index=n,
        diffuse_std=std[:, :B],
        specular_std=std[:, B] if shared else std[:, B : B + nb],
        roughness_std=std[:, B + nb],
        refractive_index_std=n_std,
        rms=jnp.where(active, rms, 0.0),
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
    - `method`: ``"batched"`` (fast) or ``"optimistix"`` (reference).
    - `roughness_grid`: μ values of the start-point search (default 12 values, 0.02 … 1).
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
    if np.any(~(n_arr > 1.0)):
        raise ValueError("fit_torrance_sparrow: `refractive_index` must be > 1")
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
