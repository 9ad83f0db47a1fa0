"""`fit_reflectance` and `predict`: any model of the family (or a per-pixel choice among several)
fitted per pixel by the generic batched Levenberg–Marquardt of :mod:`silkjax.models._solver`.

Model choice (``model="auto"`` or a tuple of names) is by K-fold cross-validation over the
pixel's configurations. With ``cv="grazing"`` (the default) the configurations are ranked by
``min(cos θi, cos θr)`` and dealt into `folds` contiguous blocks, so the most grazing block is
predicted from the others (an extrapolation, which is where a draped cloth's sheen is seen) and
the inner blocks are interpolations; ``cv="interleaved"`` deals them as ``j mod folds``. Each
candidate is fitted with one fold left out and predicts it, for every fold; its score is the
mean squared held-out error in the fit's loss units. Per pixel, candidates are ranked by their
number of parameters, and the *simplest* candidate whose held-out error is not significantly
worse than the best one's wins: its mean paired excess over the best is at most `select_se`
standard errors, paired per configuration (a view/light pair, its bands summed: bands share the
lobe's misfit) *or* per observation, whichever accepts (the more cautious of the two tests of
"the richer model predicts better"), or its mean error is within ``1 + select_gain`` (10 %) of
the best one's (a gain too small to matter); ties in size go to the lower score (:func:`_select`, float64
throughout). A candidate takes part only where every fold's fit had at least twice as many
observations as the candidate has parameters, and ``ggx_plane`` only where the rows' geometry
determines its width ratio across the plane of incidence
(:func:`silkjax.models.plane.width_determined`: ≥ 4 used configurations near the mirror
direction across that plane and within the fitted lobe; the 32 goniometer-like rows of
``rgl_textiles.npz`` have one). So
a richer model is chosen only where the
held-out views show that it predicts better; where the data cannot tell (few views, no
highlight, a highlight the simpler model already describes), the simpler model stays.

Measured on the 111 materials of ``rgl_textiles.npz`` and ``merl_dense.npz`` (fit on the 32
goniometer-like configurations, judged on the 3968 others; benchmarks/README.md): the grazing
folds with ``select_se = 1`` chose models whose held-out logrms averaged 0.032 on the 11 RGL
materials (the best candidate per material: 0.031; interleaved folds: 0.039) and 0.222 on MERL
(best candidate: 0.149). On a synthetic mix of the six ``auto`` candidates (128 px each, J = 32,
1 % noise) the true model is chosen on 96 % of pixels.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from silkjax.fit import RESULTS as _TS_RESULTS  # defined before silkjax.fit imports this
from silkjax.fit import _pixel_exponent, _times_pow2
from silkjax.models._base import Model
from silkjax.models._solver import (
    SolveOptions,
    _weights_matrix,
    layout,
    natural,
    natural_slope,
    refined_normal,
    solve,
    split,
    terms_at,
    transformed,
)

__all__ = ["RESULTS", "ReflectanceFit", "fit_reflectance", "predict", "AUTO_CANDIDATES"]


class RESULTS(_TS_RESULTS):
    """Per-pixel result codes (``ReflectanceFit.result``): the codes of
    :class:`silkjax.fit.RESULTS`, with the no-highlight message worded for any model."""

    messages = _TS_RESULTS.messages[:3] + (
        "converged without a specular highlight: the specular weights are ~0 so the lobe's "
        "shape is not determined (its standard errors say so); the diffuse values are valid",
    )


def _width_determined(L, V, N, used, theta):
    from silkjax.models.plane import width_determined

    return width_determined(L, V, N, used, theta[:, 0])  # θ[0]: the lobe's roughness α


_DETERMINED_BY: dict[str, Callable] = {"ggx_plane": _width_determined}
"""Candidates the choice admits only where ``f(lights (P, J, 3), views, normals (P, 3), used
(P, J), θ (P, nθ)) -> (P,) bool`` says the pixel's fitting rows can determine them (issue 13:
never a richer model where the data cannot determine it), θ the candidate's natural parameters
fitted on all the rows; elsewhere they are inactive."""

AUTO_CANDIDATES = ("paper", "paper_per_band", "ggx", "ggx_fresnel", "ggx2", "sheen")
"""Candidates of ``model="auto"`` (the anisotropic model is opt-in: name it in a tuple)."""


class ReflectanceFit(eqx.Module):
    """Per-pixel reflection fit, pixels in input order (``P``), ``B`` bands.

    - `candidates`: the model names that were fitted; `model` ``(P,)`` the chosen name per pixel
      (NumPy ``str``), `model_index` ``(P,)`` its index in `candidates`.
    - `params[name][p]`, `std[name][p]`: each candidate's fitted parameter ``p`` on every pixel
      (``(P, B)`` for per-band weights, ``(P,)`` otherwise; natural units as the model states
      them) and its standard error ``sqrt(diag((JᵀJ)⁻¹) σ²)`` (``finfo.max`` where the data do not
      determine it, never inf or NaN). :meth:`chosen` gives the chosen model's values.
    - `normals` ``(P, 3)``: the chosen model's normals (refined when ``refine_normals``, else the
      given ones); `normal_std` ``(P,)`` radians (0 when not refined).
    - `rms` ``(P,)`` weighted RMS residual (loss units) of the chosen model; `converged`,
      `num_steps`, `num_used`, `result` ``(P,)`` (codes of :class:`RESULTS`) likewise.
    - `cv_error` ``(P, M)`` mean squared held-out error per candidate (loss units; 0 when one
      model was fitted, ``finfo.max`` where a candidate could not be fitted).
    - `state`, `state_normals`: the raw parameter vectors and normals per candidate (what
      :func:`predict` evaluates).
    """

    candidates: tuple[str, ...] = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    bands: int = eqx.field(static=True)
    refine_normals: bool = eqx.field(static=True)
    model: Any
    model_index: Any
    params: dict
    std: dict
    normals: Any
    normal_std: Any
    rms: Any
    converged: Any
    num_steps: Any
    num_used: Any
    result: Any
    cv_error: Any
    state: dict
    state_normals: dict

    def chosen(self, name: str) -> np.ndarray:
        """Parameter `name` of each pixel's chosen model: ``(P, B)`` if any candidate has it
        per band (a neutral ``(P,)`` value is repeated over the bands), else ``(P,)``; 0 where
        the pixel's model has no such parameter."""
        idx = np.asarray(self.model_index)
        vals = [
            (m, np.asarray(self.params[c][name]))
            for m, c in enumerate(self.candidates)
            if name in self.params[c]
        ]
        if not vals:
            raise KeyError(f"ReflectanceFit.chosen: no candidate has a parameter {name!r}")
        shape = max((v.shape for _, v in vals), key=len)
        out = np.zeros(shape, vals[0][1].dtype)
        for m, v in vals:
            sel = idx == m
            out[sel] = v[sel] if v.shape == shape else v[sel][:, None]
        return out


def _registry() -> dict[str, Model]:
    from silkjax.models import MODELS

    return MODELS


def resolve(model) -> tuple[Model, ...]:
    reg = _registry()
    if isinstance(model, Model):
        return (model,)
    names = AUTO_CANDIDATES if model == "auto" else (model,) if isinstance(model, str) else model
    out = []
    for n in names:
        if isinstance(n, Model):
            out.append(n)
        elif n in reg:
            out.append(reg[n])
        else:
            raise ValueError(
                f"fit_reflectance: unknown `model` {n!r}; expected 'auto', one of "
                f"{tuple(reg)} or a tuple of them"
            )
    if not out:
        raise ValueError("fit_reflectance: `model` names no candidate")
    if len({m.name for m in out}) != len(out):
        raise ValueError(f"fit_reflectance: `model` lists a candidate twice: {names}")
    return tuple(sorted(out, key=lambda m: m.num_parameters(3)))


# ----------------------------------------------------------------------------------------------
# Jitted chunk functions (one compile per model, options and chunk shape).


@functools.partial(jax.jit, static_argnames=("folds", "cv", "refine"))
def _prepare(y, L, V, N, w, sat, graz, folds: int, cv: str, refine: bool):
    """Observation weights ``(P, J, B)`` and each configuration's fold ``(P, J)``. With refined
    normals the grazing test is loosened by 0.5 (the normal may turn ~30°); the solver applies
    the exact test at the current normal."""
    ci = jnp.einsum("pjc,pc->pj", L, N)
    cr = jnp.einsum("pjc,pc->pj", V, N)
    g = graz - 0.5 if refine else graz
    usable = (ci >= g) & (cr >= g)
    finite = jnp.isfinite(y)
    w = jnp.where(jnp.isfinite(w), jnp.maximum(w, 0.0), 0.0) * jnp.ones_like(y)
    w = jnp.where(finite & usable[..., None] & (y < sat), w, 0.0)
    y = jnp.where(finite, y, 0.0)
    J = y.shape[1]
    if cv == "grazing":  # blocks of configurations ranked from the most grazing one down
        rank = jnp.argsort(jnp.argsort(jnp.minimum(ci, cr), axis=1), axis=1)
        fold = (rank * folds) // J
    else:
        fold = jnp.broadcast_to(jnp.arange(J) % folds, ci.shape)
    return y, w, fold


@functools.partial(jax.jit, static_argnames=("model", "opts"))
def _solve_chunk(model: Model, opts: SolveOptions, y, w, N, L, V, prior, graz):
    used = jnp.sum(w > 0, axis=(1, 2)).astype(jnp.int32)
    x, cost, var_l, var_s, steps, done, active, dof = solve(
        model, y, w, N, L, V, prior, used, opts, graz
    )
    return dict(
        x=x, cost=cost, var_l=var_l, var_s=var_s, steps=steps, done=done, active=active,
        dof=dof, used=used, wsum=jnp.sum(w, axis=(1, 2)),
    )  # fmt: skip


def _rho(model: Model, x, N, L, V, B: int, refine: bool):
    """ρ ``(P, J, B)`` from states; the normal is refined from `N` when `refine`."""
    u, sw, z = split(model, x, B, refine)
    T = jax.vmap(lambda z, n, l, v: terms_at(model, z, n, l, v, refine))(z, N, L, V)
    return jnp.einsum("pjk,pbk->pjb", T, _weights_matrix(model, u, sw))


@functools.partial(jax.jit, static_argnames=("model", "opts"))
def _fold_errors(model: Model, opts: SolveOptions, x, N, L, V, y, w_held):
    rho = _rho(model, x, N, L, V, y.shape[2], opts.refine_normals)
    g = (lambda a: jnp.log1p(jnp.maximum(a, -0.5))) if opts.loss == "log" else (lambda a: a)
    e2 = (g(rho) - g(y)) ** 2
    return jnp.where(w_held > 0, e2, 0.0)  # (P, J, B)


@functools.partial(jax.jit, static_argnames=("model", "B", "refine"))
def _predict_chunk(model: Model, x, N, L, V, B: int, refine: bool):
    nt = len(model.params)
    nl, nw, *_ = layout(model, B, refine)
    k0 = nl * B + nw + nt  # the normal is given (already refined): drop δ
    return _rho(model, x[:, :k0], N, L, V, B, False)


# ----------------------------------------------------------------------------------------------


def _check(y_shape, lights, views, normals, weights, where="fit_reflectance") -> None:
    if len(y_shape) != 3:
        raise ValueError(f"{where}: `intensities` must have shape (P, J, B), got {tuple(y_shape)}")
    P, J, B = y_shape
    if B < 1:
        raise ValueError(
            f"{where}: `intensities` has no bands (shape {tuple(y_shape)}), expected B >= 1"
        )
    for name, a in (("lights", lights), ("views", views)):
        if tuple(np.shape(a)) not in ((J, 3), (P, J, 3)):
            raise ValueError(
                f"{where}: `{name}` must have shape ({J}, 3) or ({P}, {J}, 3), got {tuple(np.shape(a))}"
            )
    if tuple(np.shape(normals)) != (P, 3):
        raise ValueError(
            f"{where}: `normals` must have shape ({P}, 3), got {tuple(np.shape(normals))}"
        )
    if weights is not None and tuple(np.shape(weights)) not in ((P, J), (P, J, B)):
        raise ValueError(
            f"{where}: `weights` must have shape ({P}, {J}) or ({P}, {J}, {B}), got {tuple(np.shape(weights))}"
        )


def _check_units(where, name, a) -> None:
    a = np.asarray(a, np.float64)
    norm = np.linalg.norm(a, axis=-1)
    bad = ~(np.abs(norm - 1.0) <= 1e-3)
    if np.any(bad):
        i = np.argwhere(bad)[0]
        at = ", ".join(str(int(v)) for v in i)
        raise ValueError(
            f"{where}: `{name}`[{at}] has length {norm[tuple(i)]:.4g}, must be a unit vector "
            "(normalise the directions)"
        )


def _select(
    e2: np.ndarray,
    held: np.ndarray,
    active: np.ndarray,
    size: np.ndarray,
    select_se: float,
    min_gain: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel model choice from cross-validated errors (NumPy, float64 throughout).

    **Arguments:** `e2` ``(P, M, J, B)`` squared held-out errors of each candidate (every
    observation held out once; loss units), `held` ``(P, J, B)`` the observations that were
    scored, `active` ``(P, M)`` whether the candidate could be fitted, `size` ``(M,)`` the
    candidates' numbers of parameters, `select_se` the margin in standard errors, `min_gain`
    the smallest relative reduction of the mean held-out error that counts (a candidate within
    ``(1 + min_gain)`` times the best one's error is acceptable whatever the standard errors).

    The unit of the paired comparison is the *configuration* (a view/light pair, its bands
    summed): one configuration's bands share the lobe's misfit, so treating them as independent
    observations would shrink the standard error by up to √B and let a richer model through on
    noise. Per pixel the best candidate has the lowest mean error; a candidate is acceptable if
    its mean paired excess over the best is at most `select_se` standard errors of that excess
    (sample variance over the scored configurations); the smallest acceptable candidate wins,
    ties in size going to the lower error.

    **Returns:** ``(choice (P,) int8, score (P, M) float64)``, `score` the mean squared held-out
    error per scored observation (``inf`` where a candidate is inactive or no observation was
    scored).
    """
    e2 = np.where(np.isfinite(e2), np.asarray(e2, np.float64), 1e30)
    held = np.asarray(held, bool)
    E = np.sum(np.where(held[:, None], e2, 0.0), axis=-1)  # (P, M, J): per configuration
    unit = np.any(held, axis=-1)  # (P, J): configurations scored
    nobs = np.sum(held, axis=(1, 2))
    ok_px = nobs > 0
    score = np.where(
        np.asarray(active, bool) & ok_px[:, None],
        np.sum(E, axis=-1) / np.maximum(nobs, 1)[:, None],
        np.inf,
    )
    P, M = score.shape
    best = np.argmin(score, axis=1)

    def within(d, mask):  # mean paired excess <= select_se standard errors, over `mask` units
        n = np.maximum(np.sum(mask, axis=-1), 1)[:, None]
        mean = np.sum(np.where(mask[:, None], d, 0.0), axis=-1) / n
        dev = np.where(mask[:, None], d - mean[..., None], 0.0)
        var = np.sum(dev * dev, axis=-1) / np.maximum(n - 1, 1)
        return mean <= select_se * np.sqrt(var / n) * (1.0 + 1e-9) + 1e-300

    pick = lambda a: np.take_along_axis(a, best[:, None, None], axis=1)
    eo = np.where(held[:, None], e2, 0.0).reshape(P, M, -1)  # (P, M, J*B): per observation
    sb = np.take_along_axis(score, best[:, None], axis=1)
    ok = np.isfinite(score) & (
        within(E - pick(E), unit)
        | within(eo - pick(eo), held.reshape(P, -1))
        | (score <= (1.0 + min_gain) * sb)
    )
    ok[np.arange(P), best] = True
    order = np.argsort(np.argsort(np.where(np.isfinite(score), score, np.inf), axis=1), axis=1)
    rank = np.where(ok, np.asarray(size)[None, :] * float(M + 1) + order, np.inf)
    return np.argmin(rank, axis=1).astype(np.int8), score


def _params_of(model: Model, x, var_l, var_s, cost, dof, B, refine, dtype):
    """Natural parameters and standard errors of one candidate (NumPy)."""
    big = np.finfo(dtype).max
    x = np.asarray(x, np.float64)
    nl, nw, nt, nd, _ = layout(model, B, refine)
    P = x.shape[0]
    u = x[:, : nl * B].reshape(P, B, nl)
    sw = x[:, nl * B : nl * B + nw]
    xt = x[:, nl * B + nw : nl * B + nw + nt]
    s2 = np.maximum(np.asarray(cost, np.float64), 0.0) / np.asarray(dof, np.float64)
    vl = np.asarray(var_l, np.float64)
    vs = np.asarray(var_s, np.float64)

    def err(scale, var, s2b):
        with np.errstate(invalid="ignore", over="ignore"):
            e = np.abs(scale) * np.sqrt(var * s2b)
        return np.where(np.isfinite(e) & (e < big), e, big).astype(dtype)  # f64 past f32: inf

    params, std = {}, {}
    for i, k in enumerate(model.band_terms):
        v = np.exp(u[..., i])
        params[model.terms[k].name] = v.astype(dtype)
        std[model.terms[k].name] = err(v, vl[..., i], s2[:, None])
    for i, k in enumerate(model.shared_terms):
        v = np.exp(sw[:, i])
        params[model.terms[k].name] = v.astype(dtype)
        std[model.terms[k].name] = err(v, vs[:, i], s2)
    th = np.asarray(natural(model, jnp.asarray(xt)), np.float64)
    sl = np.asarray(natural_slope(model, jnp.asarray(xt)), np.float64)
    for i, p in enumerate(model.params):
        v = th[:, i]
        if p.transform == "angle":
            v = p.lower + np.mod(v - p.lower, p.upper - p.lower)
        params[p.name] = v.astype(dtype)
        std[p.name] = err(sl[:, i], vs[:, nw + i], s2)
    nstd = np.zeros(P, dtype)
    if refine:
        nstd = err(1.0, np.maximum(vs[:, -2], vs[:, -1]), s2)
    return params, std, nstd


def fit_reflectance(
    intensities: ArrayLike,
    lights: ArrayLike,
    views: ArrayLike,
    normals: ArrayLike,
    *,
    model: str | Model | Sequence[str | Model] = "paper",
    weights: ArrayLike | None = None,
    loss: str = "linear",
    refine_normals: bool = False,
    normal_weight: float | ArrayLike = 1e-2,
    saturation: float | None = None,
    grazing: float = 0.05,
    method: str = "batched",
    max_steps: int = 200,
    xtol: float = 1e-5,
    folds: int = 4,
    cv: str = "grazing",
    select_se: float = 1.0,
    select_gain: float = 0.1,
    chunk_size: int = 4096,
    paper_fast_path: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> ReflectanceFit:
    """Fit a reflection model of :mod:`silkjax.models` per pixel, or choose one per pixel.

    **Arguments:**

    - `intensities`: ``(P, J, B)`` white-normalised reflectance factors (any array-like that
      slices; read chunk by chunk).
    - `lights`, `views`: unit directions ``(J, 3)`` or ``(P, J, 3)`` pointing away from the
      surface (sample frame, DESIGN.md §2).
    - `normals`: ``(P, 3)`` unit normals (the start and the prior when `refine_normals`).
    - `model`: ``"paper"`` (the paper's Torrance–Sparrow model, fitted by
      :func:`silkjax.fit.fit_torrance_sparrow` when the loss is linear, the normals fixed and
      the method batched), a name of ``silkjax.models.MODELS``, a tuple of names (chosen per
      pixel by cross-validation, see the module docstring) or ``"auto"``
      (:data:`AUTO_CANDIDATES`).
    - `weights`: optional ``(P, J)`` or ``(P, J, B)`` observation weights; 0 drops one.
      Saturated, non-finite, back-facing and grazing (cos < `grazing`) observations get 0.
    - `loss`: ``"linear"`` (least squares in ρ, the paper's) or ``"log"`` (in ``log(1 + ρ)``).
    - `refine_normals`: fit the normal's two angles too (issue 17), regularised towards the
      given normal by ``normal_weight · |Δn|²`` (radians²) added to the pixel's cost
      ``Σ w r²``: with weights ``1/σ²`` that is ``1/σ_n²`` for a normal known to ``σ_n``
      radians; scalar or ``(P,)`` (e.g. a photometric-stereo confidence).
    - `method`: ``"batched"`` (fast) or ``"optimistix"`` (the reference LM, vmapped).
    - `max_steps`, `xtol`: LM iteration limit and step tolerance (log/transformed units).
    - `folds`, `cv`, `select_se`: cross-validation folds, their layout (``"grazing"`` or
      ``"interleaved"``, see the module docstring) and the selection margin (standard errors)
      when several candidates are given.
    - `select_gain`: a richer candidate must also predict the held-out views at least this
      much better (relative mean squared error: 0.1 = 10 %) than a simpler one to replace it.
    - `chunk_size`: pixels per compiled call (the tail is padded: one compile for any P).
    - `paper_fast_path`: fit ``model="paper"`` (linear loss, fixed normals, batched) by
      :func:`silkjax.fit.fit_torrance_sparrow`; False uses the generic solver (a test pins the
      two to each other).
    - `progress`: called as ``progress(pixels_done, P)`` after each chunk.

    **Returns:** :class:`ReflectanceFit` of NumPy arrays, all finite.
    """
    where = "fit_reflectance"
    y_shape = tuple(np.shape(intensities))
    as_np = lambda a: a if a is None or hasattr(a, "shape") else np.asarray(a)
    lights, views, normals, weights = map(as_np, (lights, views, normals, weights))
    _check(y_shape, lights, views, normals, weights)
    cands = resolve(model)
    if loss not in ("linear", "log"):
        raise ValueError(f"{where}: `loss` must be 'linear' or 'log', got {loss!r}")
    if method not in ("batched", "optimistix"):
        raise ValueError(f"{where}: `method` must be 'batched' or 'optimistix', got {method!r}")
    if max_steps < 1:
        raise ValueError(f"{where}: `max_steps` must be >= 1, got {max_steps}")
    P, J, B = y_shape
    if cv not in ("interleaved", "grazing"):
        raise ValueError(f"{where}: `cv` must be 'interleaved' or 'grazing', got {cv!r}")
    if not select_gain >= 0 or not select_se >= 0:
        raise ValueError(
            f"{where}: `select_se` and `select_gain` must be >= 0, got {select_se} and {select_gain}"
        )
    if len(cands) > 1 and not 2 <= folds <= J:
        raise ValueError(f"{where}: `folds` must be within [2, J={J}], got {folds}")
    dtype = np.dtype(getattr(intensities, "dtype", np.float32))
    if not np.issubdtype(dtype, np.floating) or dtype == np.float16:
        dtype = np.dtype(np.float32)
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        dtype = np.dtype(np.float32)
    prior = np.broadcast_to(np.asarray(normal_weight, dtype), (P,))
    if np.any(~(prior >= 0)):
        raise ValueError(f"{where}: `normal_weight` must be >= 0 and finite")
    for name, a in (("lights", lights), ("views", views), ("normals", normals)):
        _check_units(where, name, a)
    opts = SolveOptions(loss, bool(refine_normals), method, int(max_steps), float(xtol))
    if np.ndim(saturation) != 0 or not (saturation is None or saturation > 0):
        raise ValueError(  # NaN dropped every observation silently
            f"{where}: `saturation` must be a number > 0 (or None), got {saturation!r}"
        )
    if np.ndim(grazing) != 0 or not 0.0 <= grazing < 1.0:
        raise ValueError(f"{where}: `grazing` must be a cosine in [0, 1), got {grazing!r}")
    if P == 0:  # no pixels: one blank pixel's fit, every per-pixel array cut to length 0
        z = np.tile(np.asarray([0.0, 0.0, 1.0], dtype), (J, 1))
        one = fit_reflectance(
            np.zeros((1, J, B), dtype), z, z, z[:1], model=model, loss=loss,
            refine_normals=refine_normals, saturation=saturation, grazing=grazing,
            method=method, max_steps=max_steps, xtol=xtol, folds=folds, cv=cv,
            select_se=select_se, select_gain=select_gain, paper_fast_path=paper_fast_path,
        )  # fmt: skip
        cut = lambda a: a[:0] if isinstance(a, np.ndarray) and a.ndim else a
        return jax.tree_util.tree_map(cut, one)

    if (
        len(cands) == 1
        and cands[0].name == "paper"
        and loss == "linear"
        and not refine_normals
        and method == "batched"
        and paper_fast_path
    ):
        return _paper_fast(intensities, lights, views, normals, weights, saturation, grazing, opts, chunk_size, progress, dtype)  # fmt: skip

    chunk = max(1, min(int(chunk_size), P))
    sat = np.asarray(np.inf if saturation is None else saturation, dtype)
    graz = np.asarray(grazing, dtype)
    nf = folds if len(cands) > 1 else 1
    M = len(cands)
    store: dict[str, dict[str, np.ndarray]] = {m.name: {} for m in cands}
    score = np.zeros((P, M), np.float64)  # 0 when one model is fitted
    ky_all = np.zeros(P, np.int32)  # each pixel's power-of-two scale exponent (see below)

    def load(a, lo, hi, fill=0.0, vec=False):
        part = np.asarray(a[lo:hi], dtype)
        if hi - lo < chunk:
            pad = np.full((chunk - (hi - lo),) + part.shape[1:], fill, dtype)
            if vec:
                pad[..., :2], pad[..., 2] = 0.0, 1.0
            part = np.concatenate([part, pad])
        return jnp.asarray(part)

    def dirs(a, lo, hi):
        if np.ndim(a) == 3:
            return load(a, lo, hi, vec=True)
        return jnp.broadcast_to(jnp.asarray(np.asarray(a, dtype)), (chunk, J, 3))

    for lo in range(0, P, chunk):
        hi = min(lo + chunk, P)
        n = hi - lo
        y = load(intensities, lo, hi, fill=np.nan)
        L, V = dirs(lights, lo, hi), dirs(views, lo, hi)
        N = load(normals, lo, hi, vec=True)
        if weights is None:
            w = jnp.ones((chunk, J, B), dtype)
        else:
            w = load(weights, lo, hi)
            w = w[..., None] * jnp.ones((1, 1, B), dtype) if w.ndim == 2 else w
        pr = load(prior, lo, hi)
        y, w, fold = _prepare(y, L, V, N, w, sat, graz, nf, cv, bool(refine_normals))
        # a pixel far from 1 is fitted scaled by a power of two (exact; the model is linear in
        # its weights; the normal prior scaled with the cost), its weights (here), rms, peak and
        # held-out errors (below) scaled back; the cost stays scaled (the standard errors are
        # invariant): float32 sums overflowed past ~1e6 and the normal equations underflowed below
        # ~1e-6 (silkjax.fit._fit does the same); pixels in [2^-20, 2^20] are untouched
        ky = _pixel_exponent(y) if loss == "linear" else jnp.zeros((chunk,), jnp.int32)
        y, pr = _times_pow2(y, ky), _times_pow2(pr, 2 * ky)
        kyn = np.asarray(ky)[:n]
        ky_all[lo:hi] = kyn
        for mod in cands:
            res = _solve_chunk(mod, opts, y, w, N, L, V, pr, graz)
            out = {k: np.asarray(v)[:n] for k, v in res.items()}
            nlw = (
                layout(mod, B, bool(refine_normals))[0] * B
                + layout(mod, B, bool(refine_normals))[1]
            )
            out["x"] = out["x"].copy()
            out["x"][:, :nlw] -= (kyn * np.log(2.0))[:, None].astype(out["x"].dtype)
            if M > 1 and mod.name in _DETERMINED_BY:  # can the rows determine it at all?
                nl, nw, nt, *_ = layout(mod, B, bool(refine_normals))
                theta = natural(mod, res["x"][:, nl * B + nw : nl * B + nw + nt])
                out["determined"] = np.asarray(_DETERMINED_BY[mod.name](L, V, N, jnp.any(w > 0, axis=2), theta))[:n]  # fmt: skip
            if M > 1:
                e2_all, fold_used = [], []
                for f in range(nf):
                    held = (fold == f)[:, :, None]
                    rf = _solve_chunk(mod, opts, y, jnp.where(held, 0.0, w), N, L, V, pr, graz)
                    e2_all.append(np.asarray(_fold_errors(mod, opts, rf["x"], N, L, V, y, jnp.where(held, w, 0.0)))[:n])  # fmt: skip
                    fold_used.append(np.where(np.asarray(rf["active"]), np.asarray(rf["used"]), 0)[:n])  # fmt: skip
                out["e2"] = np.sum(e2_all, axis=0)  # (n, J, B): each observation held out once
                out["fold_used"] = np.min(fold_used, axis=0)  # (n,): the fewest a fold fit had
                out["held"] = np.asarray(w > 0)[:n]  # (n, J, B): the observations scored
            for k, v in out.items():
                if k not in store[mod.name]:
                    store[mod.name][k] = np.empty((P,) + v.shape[1:], v.dtype)
                store[mod.name][k][lo:hi] = v
        if progress is not None:
            progress(hi, P)

    # selection
    if M > 1:
        e2s = np.stack([store[m.name]["e2"] for m in cands], axis=1)  # (P, M, J, B)
        active = np.stack([store[m.name]["active"] for m in cands], axis=1)
        size = np.array([layout(m, B, bool(refine_normals))[-1] for m in cands])
        # a candidate is determined by the data only if every fold's fit had at least twice as
        # many observations as the candidate has parameters (few views: the simpler one stays)
        used = np.stack([store[m.name]["fold_used"] for m in cands], axis=1)
        active = active & (used >= 2 * size[None, :])
        for m, mod in enumerate(cands):  # a parameter the rows' geometry cannot determine
            if "determined" in store[mod.name]:
                active[:, m] &= store[mod.name]["determined"]
        choice, score = _select(
            e2s, store[cands[0].name]["held"], active, size, select_se, select_gain
        )
        score = np.ldexp(score, -2 * ky_all[:, None])  # the held-out errors were scaled
    else:
        choice = np.zeros(P, np.int8)

    params, std, state, state_normals = {}, {}, {}, {}
    N_all = np.asarray(normals, dtype)
    sel = {k: None for k in ("rms", "converged", "num_steps", "num_used", "result", "normal_std")}
    normals_out = N_all.copy()
    for m, mod in enumerate(cands):
        st = store[mod.name]
        p, s, nstd = _params_of(mod, st["x"], st["var_l"], st["var_s"], st["cost"], st["dof"], B, refine_normals, dtype)  # fmt: skip
        nl, nw, nt, nd, k = layout(mod, B, refine_normals)
        if refine_normals:
            nn = np.asarray(refined_normal(jnp.asarray(N_all), jnp.asarray(st["x"][:, -2:], dtype)))
        else:
            nn = N_all
        active, done = st["active"], st["done"]
        hl = [t.name for t in mod.terms if t.name != "diffuse"]
        peak = np.max(np.stack([np.max(np.reshape(p[h], (P, -1)), axis=1) for h in hl]), axis=0)
        peak = np.ldexp(peak.astype(np.float64), ky_all)  # relative to a scaled pixel's level
        code = np.where(
            ~active,
            RESULTS.too_few_observations,
            np.where(
                ~done, RESULTS.max_steps_reached, np.where(peak <= 1e-5, RESULTS.no_highlight, 0)
            ),
        ).astype(np.int8)
        rms = np.where(
            active, np.sqrt(np.maximum(st["cost"], 0) / np.maximum(st["wsum"], 1e-30)), 0.0
        )
        rms = np.ldexp(rms.astype(np.float64), -ky_all)  # "cost" is the scaled pixel's
        vals = dict(
            rms=rms.astype(dtype), converged=(code == 0) | (code == RESULTS.no_highlight),
            num_steps=st["steps"], num_used=st["used"], result=code, normal_std=nstd,
        )  # fmt: skip
        here = choice == m
        for key, v in vals.items():
            if sel[key] is None:
                sel[key] = np.zeros_like(v)
            sel[key][here] = v[here]
        normals_out[here] = nn[here]
        params[mod.name], std[mod.name] = p, s
        state[mod.name] = st["x"].astype(dtype)
        state_normals[mod.name] = nn.astype(dtype)
    big = np.finfo(dtype).max
    names = np.array([m.name for m in cands])
    return ReflectanceFit(
        candidates=tuple(m.name for m in cands),
        loss=loss,
        bands=B,
        refine_normals=bool(refine_normals),
        model=names[choice],
        model_index=choice,
        params=params,
        std=std,
        normals=normals_out,
        normal_std=sel["normal_std"],
        rms=sel["rms"],
        converged=sel["converged"],
        num_steps=sel["num_steps"],
        num_used=sel["num_used"],
        result=sel["result"],
        cv_error=np.where(np.isfinite(score), np.minimum(score, big), big).astype(dtype),
        state=state,
        state_normals=state_normals,
    )


def _paper_fast(intensities, lights, views, normals, weights, saturation, grazing, opts, chunk_size, progress, dtype):  # fmt: skip
    """model="paper": the paper's fast path (:func:`silkjax.fit.fit_torrance_sparrow`),
    converted to a :class:`ReflectanceFit`."""
    from silkjax.fit import fit_torrance_sparrow
    from silkjax.models.paper import PAPER, REFRACTIVE_INDEX

    r = fit_torrance_sparrow(
        intensities, lights, views, normals, weights=weights, refractive_index=REFRACTIVE_INDEX,
        saturation=saturation, grazing=grazing, max_steps=opts.max_steps,
        xtol=max(opts.xtol, 1e-4), chunk_size=max(chunk_size, 1), progress=progress,
    )  # fmt: skip
    P, B = r.diffuse.shape
    tiny = 1e-30
    mu = np.clip(r.roughness, PAPER.params[0].lower * 1.0001, PAPER.params[0].upper * 0.9999)
    x = np.concatenate(
        [np.log(np.maximum(r.diffuse, tiny)), np.log(np.maximum(r.specular, tiny))[:, None],
         transformed(PAPER, mu[:, None])], axis=1,
    ).astype(dtype)  # fmt: skip
    params = {"diffuse": r.diffuse, "specular": r.specular, "roughness": r.roughness}
    std = {"diffuse": r.diffuse_std, "specular": r.specular_std, "roughness": r.roughness_std}
    N = np.asarray(normals, dtype)
    return ReflectanceFit(
        candidates=("paper",), loss="linear", bands=B, refine_normals=False, model=np.array(["paper"] * P),
        model_index=np.zeros(P, np.int8), params={"paper": params}, std={"paper": std},
        normals=N, normal_std=np.zeros(P, dtype), rms=r.rms, converged=r.converged,
        num_steps=r.num_steps, num_used=r.num_used, result=r.result,
        cv_error=np.zeros((P, 1), dtype), state={"paper": x}, state_normals={"paper": N},
    )  # fmt: skip


def predict(
    result: ReflectanceFit,
    lights: ArrayLike,
    views: ArrayLike,
    normals: ArrayLike | None = None,
    *,
    chunk_size: int = 4096,
) -> np.ndarray:
    """Reflectance factors ``(P, J', B)`` of a fit at new configurations.

    **Arguments:** `result` from :func:`fit_reflectance`; `lights`, `views` unit directions
    ``(J', 3)`` or ``(P, J', 3)`` pointing away from the surface; `normals` ``(P, 3)`` (default:
    each candidate's fitted normals, i.e. the refined ones when the fit refined them).

    **Returns:** NumPy ``(P, J', B)``; each pixel evaluated with its chosen model.
    """
    reg = _registry()
    first = result.state[result.candidates[0]]
    P = first.shape[0]
    dtype = first.dtype
    Jp = np.shape(lights)[-2]
    if tuple(np.shape(lights)) not in ((Jp, 3), (P, Jp, 3)) or np.shape(views) != np.shape(lights):
        raise ValueError(
            f"predict: `lights` and `views` must both have shape (J', 3) or ({P}, J', 3), got "
            f"{tuple(np.shape(lights))} and {tuple(np.shape(views))}"
        )
    if normals is not None and tuple(np.shape(normals)) != (P, 3):
        raise ValueError(
            f"predict: `normals` must have shape ({P}, 3), got {tuple(np.shape(normals))}"
        )
    # as the fit checks them: NaN directions predicted 0 and long ones a scaled ρ, silently
    for name, a in (("lights", lights), ("views", views), ("normals", normals)):
        if a is not None:
            _check_units("predict", name, a)
    out = None
    idx = np.asarray(result.model_index)
    chunk = max(1, min(chunk_size, P))
    for m, name in enumerate(result.candidates):
        mod = reg[name]
        x = result.state[name]
        sel = np.nonzero(idx == m)[0]
        if sel.size == 0:
            continue
        N_all = result.state_normals[name] if normals is None else np.asarray(normals, dtype)
        for lo in range(0, sel.size, chunk):
            ids = sel[lo : lo + chunk]
            pad = chunk - ids.size
            g = np.concatenate([ids, np.full(pad, ids[0])])
            L = np.asarray(lights, dtype)
            V = np.asarray(views, dtype)
            L = L[g] if L.ndim == 3 else np.broadcast_to(L, (chunk, Jp, 3))
            V = V[g] if V.ndim == 3 else np.broadcast_to(V, (chunk, Jp, 3))
            B = result.bands
            rho = np.asarray(
                _predict_chunk(
                    mod,
                    jnp.asarray(x[g]),
                    jnp.asarray(N_all[g]),
                    jnp.asarray(L),
                    jnp.asarray(V),
                    B,
                    result.refine_normals,
                )  # fmt: skip
            )[: ids.size]
            if out is None:
                out = np.zeros((P, Jp, B), dtype)
            out[ids] = rho
    return out
