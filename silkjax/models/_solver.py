"""One batched Levenberg–Marquardt for every model of the family (:mod:`silkjax.models._base`).

Per pixel the unknowns are the log band weights ``u (B, nl)`` (band-local: band b's residuals
depend only on ``u_b``) and the shared vector ``s = [log shared weights, x_θ, δ]`` (``x_θ`` the
nonlinear parameters through their range transform, ``δ`` the normal's two tangent-plane
angles when refining the normal). The normal equations therefore have the arrow structure of
:mod:`silkjax.fit`: one ``nl×nl`` block per band, an ``nl×ns`` coupling per band and one
``ns×ns`` shared block, solved by the Schur complement of the band blocks with unrolled
Cholesky factorisations (pixels first, entries broadcast elementwise).

The Jacobian of the terms with respect to ``(x_θ, δ)`` comes from ``jax.jacfwd`` of the model's
per-pixel `evaluate` under ``vmap``; the weights enter linearly, so their columns are the terms
themselves. Adding a model therefore needs no change here.

Residuals are ``g(ρ) − g(y)`` with ``g`` the identity (``loss="linear"``, the paper's) or
``log(1 + ρ)`` (``loss="log"``: the held-out metric of benchmarks/bench_models.py; it weighs the
highlight's shape and the dark tails alike). With normal refinement a prior residual
``sqrt(λ_n) δ`` pulls the normal towards the given one (λ_n the per-pixel `normal_weight`).

Start point by variable projection: for each point of the model's grid of nonlinear
parameters (the normal fixed), the weights by non-negative least squares per band (two active-set
passes), in closed form; the grid point with the lowest cost wins.

References: D. W. Marquardt, SIAM J. Appl. Math. 11 (1963); G. H. Golub and V. Pereyra, SIAM J.
Numer. Anal. 10 (1973).
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from silkjax.models._base import Frame, Model, tangent_basis

__all__ = ["SolveOptions", "solve", "layout", "natural", "terms_at", "reflectance_at"]


@dataclasses.dataclass(frozen=True)
class SolveOptions:
    """Static configuration of the generic fit (a change recompiles).

    - `loss`: ``"linear"`` | ``"log"`` (residuals in ``log(1 + ρ)``).
    - `refine_normals`: fit the normal's two angles (shared nonlinear parameters).
    - `method`: ``"batched"`` (arrow-structured LM) | ``"optimistix"`` (reference).
    - `max_steps`, `xtol` (largest relative step), `ftol` (cost decrease below ``ftol · σ²``).
    """

    loss: str = "linear"
    refine_normals: bool = False
    method: str = "batched"
    max_steps: int = 100
    xtol: float = 1e-5
    ftol: float = 1e-4


def layout(model: Model, B: int, refine: bool) -> tuple[int, int, int, int, int]:
    """``(nl, nw, nθ, nδ, k)``: band terms, shared weights, nonlinear parameters, normal angles,
    parameters in all."""
    nl, nw, nt = len(model.band_terms), len(model.shared_terms), len(model.params)
    nd = 2 if refine else 0
    return nl, nw, nt, nd, nl * B + nw + nt + nd


def _sigmoid(x):
    return 1.0 / (1.0 + jnp.exp(-x))


def natural(model: Model, x_theta: Array) -> Array:
    """Nonlinear parameters in natural units from their transformed values ``(..., nθ)``."""
    cols = []
    for i, p in enumerate(model.params):
        x = x_theta[..., i]
        if p.transform == "angle":
            cols.append(x)
        else:
            cols.append(p.lower + (p.upper - p.lower) * _sigmoid(x))
    return jnp.stack(cols, axis=-1)


def natural_slope(model: Model, x_theta: Array) -> Array:
    """``dp/dx`` of :func:`natural` ``(..., nθ)``."""
    cols = []
    for i, p in enumerate(model.params):
        x = x_theta[..., i]
        if p.transform == "angle":
            cols.append(jnp.ones_like(x))
        else:
            s = _sigmoid(x)
            cols.append((p.upper - p.lower) * s * (1.0 - s))
    return jnp.stack(cols, axis=-1)


def transformed(model: Model, theta) -> np.ndarray:
    """Inverse of :func:`natural` (NumPy, for grid points inside the ranges)."""
    out = []
    for i, p in enumerate(model.params):
        v = np.asarray(theta)[..., i]
        if p.transform == "angle":
            out.append(v)
        else:
            q = np.clip((v - p.lower) / (p.upper - p.lower), 1e-6, 1 - 1e-6)
            out.append(np.log(q / (1 - q)))
    return np.stack(out, axis=-1)


def refined_normal(n0: Array, delta: Array) -> Array:
    """The normal turned from unit `n0` ``(..., 3)`` by the tangent-plane angles `delta`
    ``(..., 2)`` (radians to first order): ``unit(n0 + δ₁ t + δ₂ b)``."""
    t, b = tangent_basis(n0)
    m = n0 + delta[..., :1] * t + delta[..., 1:2] * b
    return m / jnp.sqrt(jnp.sum(m * m, axis=-1, keepdims=True))


def terms_at(model: Model, z: Array, n0: Array, l: Array, v: Array, refine: bool) -> Array:
    """Terms ``(J, K)`` of one pixel at ``z = [x_θ, δ]``."""
    nt = len(model.params)
    theta = natural(model, z[:nt])
    n = refined_normal(n0, z[nt : nt + 2]) if refine else n0
    t, b = tangent_basis(n)
    return model.evaluate(theta, Frame(n, t, b, l, v))


def _weights_matrix(model: Model, u: Array, sw: Array) -> Array:
    """Natural term weights ``(..., B, K)`` from log band weights ``(..., B, nl)`` and log shared
    weights ``(..., nw)``."""
    B = u.shape[-2]
    K = len(model.terms)
    cols = [None] * K
    for i, k in enumerate(model.band_terms):
        cols[k] = jnp.exp(u[..., i])
    for i, k in enumerate(model.shared_terms):
        cols[k] = jnp.broadcast_to(jnp.exp(sw[..., i])[..., None], u.shape[:-1])
    del B
    return jnp.stack(cols, axis=-1)


def reflectance_at(model: Model, x: Array, n0: Array, l: Array, v: Array, B: int, refine: bool):
    """``ρ (P, J, B)`` of parameter vectors ``x (P, k)`` (see :func:`split`) at normals ``n0
    (P, 3)`` and directions ``(P, J, 3)``."""
    u, sw, z = split(model, x, B, refine)
    T = jax.vmap(lambda z, n, l, v: terms_at(model, z, n, l, v, refine))(z, n0, l, v)
    W = _weights_matrix(model, u, sw)
    return jnp.einsum("pjk,pbk->pjb", T, W)


def split(model: Model, x: Array, B: int, refine: bool):
    """``x (P, k)`` -> ``(u (P, B, nl), log shared weights (P, nw), z (P, nθ + nδ))``; the
    layout is ``[u band-major, shared weights, x_θ, δ]``."""
    nl, nw, nt, nd, _ = layout(model, B, refine)
    P = x.shape[0]
    u = x[:, : nl * B].reshape(P, B, nl)
    sw = x[:, nl * B : nl * B + nw]
    z = x[:, nl * B + nw :]
    return u, sw, z


def join(u: Array, sw: Array, z: Array) -> Array:
    P = u.shape[0]
    return jnp.concatenate([u.reshape(P, -1), sw, z], axis=-1)


# ----------------------------------------------------------------------------------------------
# Small SPD solves on (..., n, n) arrays, unrolled at trace time.


def _cholesky(M: Array):
    n = M.shape[-1]
    L = [[None] * n for _ in range(n)]
    ok = jnp.ones(M.shape[:-2], bool)
    for j in range(n):
        s = M[..., j, j] - sum((L[j][k] ** 2 for k in range(j)), jnp.zeros_like(M[..., 0, 0]))
        good = s > 1e-10 * jnp.maximum(M[..., j, j], jnp.finfo(M.dtype).tiny)
        ok = ok & good
        d = jnp.sqrt(jnp.where(good, s, 1.0))
        L[j][j] = jnp.where(good, d, 1.0)
        for i in range(j + 1, n):
            acc = M[..., i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros_like(d))
            L[i][j] = jnp.where(good, acc / L[j][j], 0.0)
    return L, ok


def _cho_solve(L, b: Array) -> Array:
    """Solve with a factor from :func:`_cholesky`; `b` ``(..., n)``."""
    n = len(L)
    y = []
    for i in range(n):
        acc = b[..., i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(b[..., 0]))
        y.append(acc / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), jnp.zeros_like(y[i]))
        x[i] = acc / L[i][i]
    return jnp.stack(x, axis=-1)


def _cho_solve_mat(L, Bm: Array) -> Array:
    """Solve for each column of ``Bm (..., n, m)``."""
    return jnp.stack([_cho_solve(L, Bm[..., :, c]) for c in range(Bm.shape[-1])], axis=-1)


def _damp(M: Array, lam: Array) -> Array:
    d = jnp.diagonal(M, axis1=-2, axis2=-1)
    floor = 1e-9 * jnp.mean(d, axis=-1, keepdims=True) + jnp.finfo(M.dtype).tiny * 1e6
    add = lam[..., None] * jnp.maximum(d, floor)
    return M + add[..., None] * jnp.eye(M.shape[-1], dtype=M.dtype)


# ----------------------------------------------------------------------------------------------
# The batched kernel.


def _loss(y, opts: SolveOptions):
    return jnp.log1p(jnp.maximum(y, -0.5)) if opts.loss == "log" else y


class _Problem:
    """Everything fixed during the fit of one chunk (a plain container, closed over)."""

    def __init__(self, model, y, w, n0, l, v, prior, opts, grazing=None):
        self.model, self.y, self.w, self.n0, self.l, self.v = model, y, w, n0, l, v
        self.prior, self.opts, self.grazing = prior, opts, grazing
        self.gy = _loss(y, opts)
        self.B = y.shape[2]


def _usable(pb: _Problem, w: Array, delta: Array | None) -> Array:
    """With refined normals, observations count only where light and view are above `grazing`
    at the current normal (the given one when `delta` is None)."""
    if pb.grazing is None or not pb.opts.refine_normals:
        return w
    n = pb.n0 if delta is None else refined_normal(pb.n0, delta)
    ci = jnp.einsum("pjc,pc->pj", pb.l, n)
    cr = jnp.einsum("pjc,pc->pj", pb.v, n)
    ok = (ci >= pb.grazing) & (cr >= pb.grazing)
    return jnp.where(ok[..., None], w, 0.0)


def _normal_equations(x: Array, pb: _Problem):
    """Cost and the arrow blocks at ``x (P, k)``: ``A (P, B, nl, nl)``, ``C (P, B, nl, ns)``,
    ``D (P, ns, ns)``, ``gl (P, B, nl)``, ``gs (P, ns)``."""
    model, opts, B = pb.model, pb.opts, pb.B
    refine = opts.refine_normals
    u, sw, z = split(model, x, B, refine)

    def one(z, n, l, v):
        f = lambda zz: terms_at(model, zz, n, l, v, refine)
        jac, val = jax.jacfwd(lambda zz: (f(zz), f(zz)), has_aux=True)(z)
        return val, jac

    T, dT = jax.vmap(one)(z, pb.n0, pb.l, pb.v)  # (P, J, K), (P, J, K, nz)
    W = _weights_matrix(model, u, sw)  # (P, B, K)
    rho = jnp.einsum("pjk,pbk->pjb", T, W)
    if opts.loss == "log":
        g = jnp.log1p(rho)
        gp = 1.0 / (1.0 + rho)
    else:
        g, gp = rho, jnp.ones_like(rho)
    r = g - pb.gy
    w = _usable(pb, pb.w, z[:, -2:] if refine else None)
    wr = w * r
    bt, st = model.band_terms, model.shared_terms
    Jl = jnp.stack([W[:, None, :, k] * T[:, :, None, k] for k in bt], -1) * gp[..., None]
    cols = [jnp.broadcast_to(W[:, None, :1, k] * T[:, :, None, k], rho.shape) for k in st]
    Jz = jnp.einsum("pjkq,pbk->pjbq", dT, W)  # (P, J, B, nz)
    Js = Jz if not cols else jnp.concatenate([jnp.stack(cols, -1), Jz], axis=-1)
    Js = Js * gp[..., None]
    cost = jnp.sum(wr * r, axis=(1, 2))
    wJl = w[..., None] * Jl
    A = jnp.einsum("pjbi,pjbk->pbik", wJl, Jl)
    C = jnp.einsum("pjbi,pjbm->pbim", wJl, Js)
    D = jnp.einsum("pjbm,pjbn->pmn", w[..., None] * Js, Js)
    gl = jnp.einsum("pjbi,pjb->pbi", Jl, wr)
    gs = jnp.einsum("pjbm,pjb->pm", Js, wr)
    if refine:
        lam_n = pb.prior
        dlt = z[:, -2:]
        cost = cost + lam_n * jnp.sum(dlt * dlt, axis=-1)
        ns = Js.shape[-1]
        idx = jnp.arange(ns - 2, ns)
        D = D.at[:, idx, idx].add(lam_n[:, None])
        gs = gs.at[:, ns - 2 :].add(lam_n[:, None] * dlt)
    return cost, A, C, D, gl, gs


def _schur_step(A, C, D, gl, gs, lam):
    La, _ = _cholesky(_damp(A, lam[:, None]))
    AiC = _cho_solve_mat(La, C)  # (P, B, nl, ns)
    Aig = _cho_solve(La, gl)  # (P, B, nl)
    S = _damp(D, lam) - jnp.einsum("pbim,pbin->pmn", C, AiC)
    rs = gs - jnp.einsum("pbim,pbi->pm", C, Aig)
    Ls, _ = _cholesky(S)
    ds = _cho_solve(Ls, rs)
    dl = Aig - jnp.einsum("pbim,pm->pbi", AiC, ds)
    return -dl, -ds


def covariance_diag(A, C, D):
    """Diagonal of ``(JᵀJ)⁻¹`` as ``(P, B, nl)`` and ``(P, ns)``; ``inf`` where a block is
    singular (a parameter the data do not determine)."""
    La, ok_a = _cholesky(A)
    nl = A.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(nl, dtype=A.dtype), A.shape)
    Ai = _cho_solve_mat(La, eye)
    AiC = _cho_solve_mat(La, C)
    S = D - jnp.einsum("pbim,pbin->pmn", C, AiC)
    Ls, ok_s = _cholesky(S)
    ns = S.shape[-1]
    Si = _cho_solve_mat(Ls, jnp.broadcast_to(jnp.eye(ns, dtype=S.dtype), S.shape))
    vl = jnp.diagonal(Ai, axis1=-2, axis2=-1) + jnp.einsum("pbim,pmn,pbin->pbi", AiC, Si, AiC)
    vs = jnp.diagonal(Si, axis1=-2, axis2=-1)
    inf = jnp.asarray(jnp.inf, A.dtype)
    okl = (ok_a & ok_s[:, None])[..., None]
    return jnp.where(okl & (vl >= 0), vl, inf), jnp.where(ok_s[:, None] & (vs >= 0), vs, inf)


def _lm_loop(x, lam, steps, stop, pb: _Problem, dof, until: int):
    """LM iterations until at most `until` pixels still run. One evaluation of the normal
    equations per iteration (at the trial point; the first trial is `x` itself, accepted
    against an infinite cost), so the model is traced once per loop."""
    opts = pb.opts
    dt = x.dtype
    P = x.shape[0]
    xtol = jnp.asarray(opts.xtol, dt)
    ftol = jnp.asarray(opts.ftol, dt)
    _, A0, C0, D0, gl0, gs0 = jax.eval_shape(lambda x: _normal_equations(x, pb), x)
    zeros = lambda s: jnp.zeros(s.shape, s.dtype)
    blocks = tuple(zeros(s) for s in (A0, C0, D0, gl0, gs0))
    first = jnp.ones((P,), bool)

    def cond(state):
        return jnp.sum(~state[4]) > until

    def body(state):
        x, xt, cost, blocks, stop, conv, lam, steps, first = state
        cn, *nb = _normal_equations(xt, pb)
        accept = (cn <= cost) & jnp.isfinite(cn) & ~stop
        step_size = jnp.max(jnp.abs(xt - x), axis=-1)
        small = ~first & (step_size <= xtol)
        # a small decrease means convergence only for a Gauss–Newton-like step (a heavily
        # damped step is short and decreases the cost little anywhere)
        flat = ~first & accept & (cost - cn <= ftol * cost / dof) & (lam <= 1e-2)

        def pick(new, old):
            m = accept.reshape(accept.shape + (1,) * (new.ndim - 1))
            return jnp.where(m, new, old)

        x = pick(xt, x)
        cost = pick(cn, cost)
        blocks = jax.tree_util.tree_map(pick, tuple(nb), blocks)
        lam = jnp.where(
            stop | first, lam, jnp.where(accept, jnp.maximum(lam * 0.3, 1e-7), lam * 10.0)
        )
        steps = steps + (~stop & ~first).astype(jnp.int32)
        conv = conv | (~stop & (small | flat | (lam > 1e10)))
        stop = stop | conv | (steps >= opts.max_steps)
        dl, ds = _schur_step(*blocks, lam)
        step = jnp.concatenate([dl.reshape(P, -1), ds], axis=-1)
        step = jnp.clip(jnp.where(jnp.isfinite(step), step, 0.0), -3.0, 3.0)
        xt = jnp.where(stop[:, None], x, x + step)
        return x, xt, cost, blocks, stop, conv, lam, steps, jnp.zeros_like(first)

    cost0 = jnp.full((P,), jnp.inf, dt)
    state = (x, x, cost0, blocks, stop, jnp.zeros_like(stop), lam, steps, first)
    x, _, _, _, stop, conv, lam, steps, _ = jax.lax.while_loop(cond, body, state)
    return x, lam, steps, stop, conv


def _sub(pb: _Problem, g: Array) -> _Problem:
    return _Problem(
        pb.model, pb.y[g], pb.w[g], pb.n0[g], pb.l[g], pb.v[g], pb.prior[g], pb.opts, pb.grazing
    )


def _lm_batched(x0: Array, pb: _Problem, active: Array, dof: Array):
    """Pixel-batched LM with per-pixel accept/reject and compaction of slow pixels (as in
    :func:`silkjax.fit._lm_batched`: P, P/4, P/16, ... buffers)."""
    P = x0.shape[0]
    lam = jnp.full((P,), 1e-3, x0.dtype)
    steps = jnp.zeros((P,), jnp.int32)
    stop = ~active
    x = x0
    sizes = [P]
    while sizes[-1] // 4 >= 256:
        sizes.append(sizes[-1] // 4)
    conv = jnp.zeros_like(stop)
    for level, cap in enumerate(sizes):
        until = sizes[level + 1] if level + 1 < len(sizes) else 0
        if level == 0:
            x, lam, steps, stop, conv = _lm_loop(x, lam, steps, stop, pb, dof, until)
            continue
        (idx,) = jnp.nonzero(~stop, size=cap, fill_value=P)
        real = idx < P
        g = jnp.minimum(idx, P - 1)
        xs, ls, ss, st, cs = _lm_loop(
            x[g], lam[g], steps[g], stop[g] | ~real, _sub(pb, g), dof[g], until
        )
        put = lambda a, v, idx=idx: a.at[idx].set(v, mode="drop")
        x, lam, steps = put(x, xs), put(lam, ls), put(steps, ss)
        stop, conv = put(stop, st | ~real), put(conv, cs | conv[g])
    return x, steps, conv | ~active


def _residual_one(x: Array, args) -> Array:
    """Readable per-pixel residuals (the optimistix reference): weighted ``g(ρ) − g(y)``,
    plus the normal prior."""
    model, opts, y, w, n0, l, v, prior, grazing = args
    B = y.shape[1]
    refine = opts.refine_normals
    u, sw, z = split(model, x[None], B, refine)
    if refine and grazing is not None:
        n = refined_normal(n0, z[0, -2:])
        w = jnp.where(((l @ n >= grazing) & (v @ n >= grazing))[:, None], w, 0.0)
    T = terms_at(model, z[0], n0, l, v, refine)
    rho = T @ _weights_matrix(model, u, sw)[0].T
    r = (jnp.sqrt(w) * (_loss(rho, opts) - _loss(y, opts))).reshape(-1)
    if refine:
        r = jnp.concatenate([r, jnp.sqrt(prior) * z[0, -2:]])
    return r


def _lm_optimistix(x0, pb: _Problem, active):
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=pb.opts.xtol, atol=1e-10)

    def one(x0, y, w, n0, l, v, prior):
        args = (pb.model, pb.opts, y, w, n0, l, v, prior, pb.grazing)
        sol = optx.least_squares(
            _residual_one, solver, x0, args, max_steps=pb.opts.max_steps, throw=False
        )
        return sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful

    x, steps, ok = jax.vmap(one)(x0, pb.y, pb.w, pb.n0, pb.l, pb.v, pb.prior)
    x = jnp.where(active[:, None], x, x0)
    return x, jnp.where(active, steps, 0).astype(jnp.int32), ok | ~active


def start_grid(model: Model) -> np.ndarray:
    """The model's start-point grid ``(C, nθ)`` in natural units."""
    return np.array(list(itertools.product(*[p.grid for p in model.params])), np.float64)


def _start(pb: _Problem) -> Array:
    """Variable-projection start ``x0 (P, k)`` (normal angles 0)."""
    model, opts, B = pb.model, pb.opts, pb.B
    y, w = pb.y, _usable(pb, pb.w, None)
    P = y.shape[0]
    dt = y.dtype
    K = len(model.terms)
    nl, nw, nt, nd, _ = layout(model, B, opts.refine_normals)
    grid = jnp.asarray(transformed(model, start_grid(model)), dt)
    zero_d = jnp.zeros((P, nd), dt)
    floor = jnp.asarray(1e-6, dt)
    eye = jnp.eye(K, dtype=dt)

    def nnls(T):
        M = jnp.einsum("pjk,pjb,pjl->pbkl", T, w, T)
        rhs = jnp.einsum("pjk,pjb->pbk", T, w * y)
        ridge = 1e-9 * jnp.trace(M, axis1=-2, axis2=-1)[..., None, None] + 1e-30
        keep = jnp.ones(rhs.shape, bool)
        sol = jnp.zeros_like(rhs)
        for _ in range(3):  # active set: drop negative weights, resolve
            m2 = keep[..., :, None] & keep[..., None, :]
            Mk = jnp.where(m2, M, 0.0) + jnp.where(keep[..., None], ridge * eye, eye)
            L, _ = _cholesky(Mk)
            sol = _cho_solve(L, jnp.where(keep, rhs, 0.0))
            keep = keep & (sol > 0)
        return jnp.where(keep & jnp.isfinite(sol), sol, 0.0)  # (P, B, K)

    def one(best, xt):
        xt_p = jnp.broadcast_to(xt, (P, nt))
        z = jnp.concatenate([xt_p, zero_d], axis=-1)
        T = jax.vmap(lambda z, n, l, v: terms_at(model, z, n, l, v, opts.refine_normals))(
            z, pb.n0, pb.l, pb.v
        )
        Wn = nnls(T)
        for k in model.shared_terms:  # one weight for all bands: the mean
            Wn = Wn.at[:, :, k].set(jnp.mean(Wn[:, :, k], axis=1, keepdims=True))
        Wn = jnp.maximum(Wn, floor)
        rho = jnp.einsum("pjk,pbk->pjb", T, Wn)
        r = _loss(rho, opts) - pb.gy
        c = jnp.sum(w * r * r, axis=(1, 2))
        c = jnp.where(jnp.isfinite(c), c, jnp.inf)
        bc, bW, bz = best
        better = c < bc
        return (
            jnp.where(better, c, bc),
            jnp.where(better[:, None, None], Wn, bW),
            jnp.where(better[:, None], z, bz),
        ), None

    init = (
        jnp.full((P,), jnp.inf, dt),
        jnp.full((P, B, K), 1e-3, dt),
        jnp.concatenate([jnp.broadcast_to(grid[len(grid) // 2], (P, nt)), zero_d], axis=-1),
    )
    (_, W, z), _ = jax.lax.scan(one, init, grid)
    logW = jnp.log(jnp.maximum(W, floor))
    u = jnp.stack([logW[:, :, k] for k in model.band_terms], -1)
    sw = (
        jnp.stack([logW[:, 0, k] for k in model.shared_terms], -1)
        if model.shared_terms
        else jnp.zeros((P, 0), dt)
    )
    return join(u, sw, z)


def solve(model: Model, y, w, n0, l, v, prior, used, opts: SolveOptions, grazing=None):
    """Fit one chunk. `y`, `w` ``(P, J, B)`` (w = 0 drops an observation), `n0` ``(P, 3)``,
    `l`, `v` ``(P, J, 3)``, `prior` ``(P,)`` normal weight, `used` ``(P,)`` usable observations,
    `grazing`: with refined normals, the cosine below which an observation is dropped at the
    current normal (`w` then holds every observation that may become usable).

    Returns ``(x, x0, cost, var_l, var_s, steps, converged, active, k)``."""
    pb = _Problem(model, y, w, n0, l, v, prior, opts, grazing)
    B = y.shape[2]
    *_, k = layout(model, B, opts.refine_normals)
    active = used >= k + 1
    dt = y.dtype
    dof = jnp.maximum(used - k, 1).astype(dt)
    x0 = _start(pb)
    if opts.method == "batched":
        x, steps, done = _lm_batched(x0, pb, active, dof)
    else:
        x, steps, done = _lm_optimistix(x0, pb, active)
    x = jnp.where(active[:, None], x, x0)
    cost, A, C, D, _, _ = _normal_equations(x, pb)
    var_l, var_s = covariance_diag(A, C, D)
    if opts.refine_normals:
        dlt = x[:, -2:]
        cost = cost - prior * jnp.sum(dlt * dlt, axis=-1)
    return x, cost, var_l, var_s, steps, done, active, dof
