"""The fit stage's reflection fit through the model family (:func:`silkjax.fit.fit_reflectance`):
``silkjax fit --model NAME|auto`` and ``--normals refine``.

With the defaults (``model="paper"``, ``normals="photometric"``) the tile kernel keeps the
paper's fast path (:func:`silkjax.fit.fit_torrance_sparrow`) and nothing here runs. Otherwise
:func:`fit_tile_models` fits the tile with the family's generic Levenberg–Marquardt and returns an
object with the fields the tile kernel reads from a Torrance–Sparrow fit (so the existing maps
are filled from the chosen model where they have a meaning: β is the model's ``specular``
weight, μ its ``roughness``), the normals (refined ones with ``--normals refine``) and the
extra per-pixel arrays of the model maps (``model.exr``, ``params.exr``, ``fibre.exr``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from silkjax.pipeline.errors import PipelineError

NORMALS = ("photometric", "refine")
"""``--normals`` choices: the photometric-stereo (or given) normals as they are, or refined
inside the reflection fit, started from them."""

HELD_OUT_EVERY = 4
"""The held-out check leaves every 4th view out of a refit (:func:`held_out_views`)."""

NORMAL_PRIOR = 1e-2
"""Weight (per radian², in the fit's cost units: reflectance factor² summed over the
observations) of the pull of a refined normal towards its start, times the photometric-stereo
confidence where one is known. Weak on purpose: 10° away from the start costs about as much as
one observation 0.017 off, so the highlights across the goniometric views decide the normal and
the prior only holds it where they carry no information (no highlight seen)."""


def model_names(settings) -> tuple[str, ...]:
    """The candidate models of a run: ``settings.model`` resolved (``"paper"`` follows
    ``--distribution``/``--specular``: the paper's Gaussian lobe, shared or per-band β)."""
    from silkjax.models import AUTO_CANDIDATES, MODELS

    m = settings.model
    if m == "paper":
        if settings.distribution != "gaussian":
            return (settings.distribution,)  # beckmann / ggx of the family (per-band weight)
        return ("paper_per_band",) if settings.specular == "per_band" else ("paper",)
    names = AUTO_CANDIDATES if m == "auto" else tuple(s.strip() for s in m.split(","))
    bad = [n for n in names if n not in MODELS]
    if bad:
        raise PipelineError(
            f"--model {m}: unknown model {bad[0]!r}; expected 'paper', 'auto' or one of "
            f"{', '.join(MODELS)} (several: comma-separated)"
        )
    return tuple(names)


def uses_family(settings) -> bool:
    """Whether the run fits through :func:`silkjax.fit.fit_reflectance` (any model but the
    paper's, or refined normals)."""
    return settings.model != "paper" or settings.normals == "refine"


def check_settings(settings, refractive_index: float, fit_refractive_index: bool) -> None:
    """Stop before any pixel is read on an unknown model, normals mode or a combination the
    family does not offer (one line naming the option)."""
    if settings.normals not in NORMALS:
        raise PipelineError(f"--normals {settings.normals}: expected one of {', '.join(NORMALS)}")
    if not uses_family(settings):
        return
    names = model_names(settings)
    from silkjax.models.paper import REFRACTIVE_INDEX

    if abs(refractive_index - REFRACTIVE_INDEX) > 1e-6 and {"paper", "paper_per_band"} & set(names):
        raise PipelineError(
            f"[geometry] refractive_index = {refractive_index:g}: the model family's paper model "
            f"has n = {REFRACTIVE_INDEX} (fit with --model ggx_ior, or without --normals refine)"
        )
    if fit_refractive_index:
        raise PipelineError(
            "--fit-n with --model/--normals refine: the model family fits n only as the "
            "'ggx_ior' model (pass --model ggx_ior, or leave out --fit-n)"
        )


@dataclass
class FamilyFit:
    """The tile kernel's view of a :class:`silkjax.fit.ReflectanceFit` (NumPy, ``P`` pixels):
    the fields of a Torrance–Sparrow fit it reads, the `normals` and the model map `extra`."""

    diffuse: np.ndarray
    specular: np.ndarray
    roughness: np.ndarray
    refractive_index: np.ndarray
    diffuse_std: np.ndarray
    specular_std: np.ndarray
    roughness_std: np.ndarray
    refractive_index_std: np.ndarray
    rms: np.ndarray
    result: np.ndarray
    converged: np.ndarray
    num_used: np.ndarray
    normals: np.ndarray
    extra: dict


def param_channels(names: tuple[str, ...], bands: tuple[str, ...]) -> tuple[str, ...]:
    """Channels of ``params.exr``: ``MODEL.PARAM`` (``MODEL.PARAM.BAND`` for per-band weights)
    of every candidate, in candidate order."""
    from silkjax.models import MODELS

    out = []
    for n in names:
        m = MODELS[n]
        for t in m.terms:
            if t.per_band:
                out += [f"{n}.{t.name}.{b}" for b in bands]
            else:
                out.append(f"{n}.{t.name}")
        out += [f"{n}.{p.name}" for p in m.params]
    return tuple(out)


def param_units(names: tuple[str, ...]) -> dict[str, str]:
    """``MODEL.PARAM`` → unit and range, for maps.json."""
    from silkjax.models import MODELS

    out = {}
    for n in names:
        m = MODELS[n]
        for t in m.terms:
            out[f"{n}.{t.name}"] = f"{t.unit}, {t.lower:g}..{t.upper:g}: {t.description}"
        for p in m.params:
            out[f"{n}.{p.name}"] = f"{p.unit}, {p.lower:g}..{p.upper:g}: {p.description}"
    return out


def fit_tile_models(y, w, L, V, N, settings, refractive_index: float, confidence=None):
    """:func:`silkjax.fit.fit_reflectance` on a tile: ``y``, ``w`` ``(P, J, B)``, ``L``, ``V``
    ``(J, 3)``, start normals ``N`` ``(P, 3)``, optional photometric-stereo `confidence`
    ``(P,)`` in [0, 1]. Returns a :class:`FamilyFit`."""
    from silkjax import fit

    names = model_names(settings)
    refine = settings.normals == "refine"
    P, J, B = y.shape
    prior = NORMAL_PRIOR * (
        np.ones(P, np.float32) if confidence is None else np.clip(confidence, 1e-3, 1.0)
    )

    def run(N0):
        r = fit.fit_reflectance(
            y,
            L,
            V,
            N0,
            model=names if len(names) > 1 else names[0],
            weights=w,
            refine_normals=refine,
            normal_weight=prior.astype(np.float32),
            max_steps=max(settings.max_steps, 100),
            chunk_size=P,
            paper_fast_path=False,
        )
        return _family_fit(r, settings, P, B)

    out = run(N)
    if refine:
        # a second start at the brightest view's half vector: where photometric stereo is tilted
        # far (a grey silk's sheen), the highlight is outside the first start's basin; the lower
        # residual of the two wins (the first start unless the second is better by 1 %)
        alt = run(highlight_normals(y, w, L, V, N))
        out = merge(out, alt, alt.rms < 0.99 * out.rms)
    out.extra.update(held_out_check(y, w, L, V, out.normals, settings))
    return out


def highlight_normals(y, w, L, V, N) -> np.ndarray:
    """Per pixel, the half vector ``(L + V)/|L + V|`` of its brightest usable view (band mean);
    `N` where a pixel has no usable view. ``y``, ``w`` ``(P, J, B)``, ``L``, ``V`` ``(J, 3)``,
    ``N`` ``(P, 3)``; returns ``(P, 3)`` unit vectors."""
    wb = np.asarray(w, np.float32)
    used = wb.sum(axis=2)
    s = np.where(
        used > 0, (np.asarray(y, np.float32) * wb).sum(axis=2) / np.maximum(used, 1e-9), -np.inf
    )
    j = np.argmax(s, axis=1)
    H = np.asarray(L, np.float32)[j] + np.asarray(V, np.float32)[j]
    H = H / np.maximum(np.linalg.norm(H, axis=1, keepdims=True), 1e-9)
    return np.where(np.isfinite(s.max(axis=1))[:, None], H, np.asarray(N, np.float32)).astype(
        np.float32
    )


def merge(a: FamilyFit, b: FamilyFit, take_b: np.ndarray) -> FamilyFit:
    """Per pixel, `b` where `take_b` ``(P,)`` else `a`."""

    def pick(u, v):
        t = take_b.reshape((-1,) + (1,) * (np.ndim(u) - 1))
        return np.where(t, v, u)

    fields = {k: pick(getattr(a, k), getattr(b, k)) for k in a.__dataclass_fields__ if k != "extra"}
    return FamilyFit(**fields, extra={k: pick(a.extra[k], b.extra[k]) for k in a.extra})


def _family_fit(r, settings, P: int, B: int) -> FamilyFit:
    """The :class:`FamilyFit` of a :class:`silkjax.fit.ReflectanceFit` of `P` pixels."""
    from silkjax.models import MODELS
    from silkjax.models.paper import REFRACTIVE_INDEX

    zeros = np.zeros(P, np.float32)
    big = np.float32(np.finfo(np.float32).max)
    idx = np.asarray(r.model_index)

    def pick(store, name, default, shape, rms=False):
        """`name` of each pixel's chosen model, shaped `shape` (a per-band value averaged to
        one, RMS for standard errors, a single one repeated per band); `default` where the
        chosen model has no such parameter."""
        out = np.broadcast_to(np.asarray(default, np.float32), shape).copy()
        for m, c in enumerate(r.candidates):
            if name not in store[c]:
                continue
            v = np.asarray(store[c][name], np.float64)
            if v.ndim == 2 and len(shape) == 1:
                v = np.sqrt(np.mean(v**2, axis=1)) if rms else v.mean(axis=1)
            elif v.ndim == 1 and len(shape) == 2:
                v = np.repeat(v[:, None], shape[1], axis=1)
            sel = idx == m
            out[sel] = np.minimum(v[sel], big).astype(np.float32)
        return out

    chosen = lambda name, default, shape: pick(r.params, name, default, shape)  # noqa: E731
    chosen_std = lambda name, shape: pick(r.std, name, big, shape, rms=True)  # noqa: E731
    bshape = (P,) if settings.specular == "shared" else (P, B)

    beta = chosen("specular", 0.0, bshape)
    n_idx = chosen("refractive_index", REFRACTIVE_INDEX, (P,))
    chans = param_channels(r.candidates, tuple(f"b{i}" for i in range(B)))
    cols = []
    for c in r.candidates:
        m = MODELS[c]
        for t in m.terms:
            cols.append(np.asarray(r.params[c][t.name], np.float32).reshape(P, -1))
        for p in m.params:
            cols.append(np.asarray(r.params[c][p.name], np.float32).reshape(P, 1))
    params = np.concatenate(cols, axis=1)
    assert params.shape[1] == len(chans)
    fibre = zeros
    if "anisotropic" in r.candidates:
        fibre = np.asarray(r.params["anisotropic"]["fibre_angle"], np.float32)
    beta_std = chosen_std("specular", bshape)
    extra = {
        "model_index": np.asarray(r.model_index, np.float32),
        "params": params,
        "fibre": np.where(np.asarray(r.model) == "anisotropic", fibre, -1.0).astype(np.float32),
        "normal_std": np.asarray(r.normal_std, np.float32),
    }
    return FamilyFit(
        diffuse=chosen("diffuse", 0.0, (P, B)),
        specular=beta,
        roughness=chosen("roughness", 0.0, (P,)),
        refractive_index=n_idx,
        diffuse_std=chosen_std("diffuse", (P, B)),
        specular_std=beta_std,
        roughness_std=chosen_std("roughness", (P,)),
        refractive_index_std=pick(r.std, "refractive_index", 0.0, (P,), rms=True),
        rms=np.asarray(r.rms, np.float32),
        result=np.asarray(r.result),
        converged=np.asarray(r.converged),
        num_used=np.asarray(r.num_used),
        normals=np.asarray(r.normals, np.float32),
        extra=extra,
    )


# ----------------------------------------------------------------------------------------------
# Held-out views and the model maps


def held_out_views(J: int, folds: int = HELD_OUT_EVERY) -> np.ndarray:
    """The views ``(J,)`` bool left out of the held-out check's fit: every `folds`-th view from
    the last one down (``j ≡ J − 1 mod folds``), so a quarter of the views, spread over the
    goniometric range, are predicted from the other three quarters."""
    j = np.arange(J)
    return (J - 1 - j) % folds == 0 if J >= 2 * folds else np.zeros(J, bool)


def held_out_check(y, w, L, V, N, settings) -> dict:
    """Refit the tile's chosen model(s) without the views of :func:`held_out_views` (the
    normals as the full fit left them, fixed) and predict those views with
    :func:`silkjax.fit.predict`: per pixel and held-out view, the RMS over bands of predicted
    minus measured reflectance factor ``heldout_view`` ``(P, H)`` (0 where not usable) and its
    number of usable bands ``heldout_count`` ``(P, H)``."""
    from silkjax import fit

    P, J, B = y.shape
    held = held_out_views(J)
    names = model_names(settings)
    if not held.any():
        return {
            "heldout_view": np.zeros((P, 0), np.float32),
            "heldout_count": np.zeros((P, 0), np.float32),
        }
    w_fit = np.where(held[None, :, None], 0.0, w).astype(np.float32)
    r = fit.fit_reflectance(
        y, L, V, N, model=names if len(names) > 1 else names[0], weights=w_fit,
        max_steps=max(settings.max_steps, 100), chunk_size=P, paper_fast_path=False,
    )  # fmt: skip
    # directions (J, 3) or per pixel (P, J, 3) (a perspective capture)
    pred = fit.predict(r, np.asarray(L)[..., held, :], np.asarray(V)[..., held, :], chunk_size=P)
    wh = np.asarray(w)[:, held] > 0
    e2 = np.where(wh, (pred - np.asarray(y)[:, held]) ** 2, 0.0).sum(axis=2)
    n = wh.sum(axis=2).astype(np.float32)
    rms = np.sqrt(e2 / np.maximum(n, 1.0))
    return {"heldout_view": np.where(n > 0, rms, 0.0).astype(np.float32), "heldout_count": n}


MAP_NAMES = ("model.exr", "params.exr", "normal_std.exr", "heldout.exr", "fibre.exr")
"""The model maps (:func:`map_files`)."""


def map_files(cap, settings) -> dict[str, tuple[tuple[str, ...], str]]:
    """The model maps of a run through the model family (none for the paper's default)."""
    if not uses_family(settings):
        return {}
    names = model_names(settings)
    J = len(cap.sample_geometries())
    held = np.flatnonzero(held_out_views(J))
    files = {
        "model.exr": (
            ("model",),
            "index of each pixel's reflection model in maps.json 'models' (chosen per pixel "
            "by held-out views when there are several)",
        ),
        "params.exr": (
            param_channels(names, tuple(cap.bands)),
            "every candidate model's fitted parameters (MODEL.PARAM, MODEL.PARAM.BAND for "
            "per-band weights; maps.json 'model_params' gives units and ranges)",
        ),
        "normal_std.exr": (
            ("normal_std",),
            "standard error of the refined normal (radians; 0 when the normals are not refined)",
        ),
        "heldout.exr": (
            ("rms",) + tuple(f"view{j}" for j in held),
            "held-out check: the chosen model refitted without the views viewJ (every "
            f"{HELD_OUT_EVERY}th) predicts them; RMS over bands of predicted minus measured "
            "reflectance factor per view, and 'rms' over all of them (0 where not usable)",
        ),
    }
    if "anisotropic" in names:
        files["fibre.exr"] = (
            ("fibre_angle",),
            "fibre (tangent) direction of the anisotropic model, radians from the sample's x "
            "axis in [0, pi); -1 where another model was chosen",
        )
    return files


def tile_channels(name: str, t: dict) -> np.ndarray:
    """The channels ``(P, C)`` of model map `name` from a fitted tile's arrays."""
    P = t["alpha"].shape[0]
    col = lambda a: np.asarray(a, np.float32).reshape(P, -1)  # noqa: E731
    if name == "heldout.exr":
        v, n = col(t["heldout_view"]), col(t["heldout_count"])
        tot = np.sqrt(
            (v**2 * n).sum(axis=1, keepdims=True) / np.maximum(n.sum(axis=1, keepdims=True), 1)
        )
        return np.concatenate([tot, v], axis=1)
    key = {"model.exr": "model_index", "params.exr": "params", "normal_std.exr": "normal_std", "fibre.exr": "fibre"}[name]  # fmt: skip
    big = np.finfo(np.float32).max
    return np.clip(np.nan_to_num(col(t[key]), nan=0.0), -big, big)


def maps_json(settings) -> dict:
    """maps.json entries of a run through the model family."""
    if not uses_family(settings):
        return {"model": "paper", "normals_mode": settings.normals}
    names = model_names(settings)
    return {
        "model": settings.model,
        "models": list(names),
        "model_params": param_units(names),
        "normals_mode": settings.normals,
        "heldout": f"every {HELD_OUT_EVERY}th view left out of a refit and predicted (heldout.exr)",
    }


def report_section(out: str, cap, settings) -> str:
    """report.html's section on the models and the held-out check (figure
    ``previews/heldout.png``: per-view error bars and the per-pixel map), read back from the
    written maps; ``""`` for the paper's default run."""
    import html
    import os

    from silkjax.io.images import read_image

    if not uses_family(settings):
        return ""
    files = map_files(cap, settings)
    names = model_names(settings)
    ch = files["heldout.exr"][0]
    ho = read_image(os.path.join(out, "heldout.exr"), channels=ch)
    valid = read_image(os.path.join(out, "valid.exr"), channels=("valid",))[..., 0] > 0.5
    idx = np.rint(read_image(os.path.join(out, "model.exr"), channels=("model",))[..., 0])
    views = [c for c in ch if c != "rms"]
    sel = valid & np.isfinite(ho[..., 0])
    per_view = [float(np.sqrt(np.mean(ho[..., 1 + k][sel] ** 2))) if sel.any() else float("nan") for k in range(len(views))]  # fmt: skip
    overall = float(np.sqrt(np.mean(ho[..., 0][sel] ** 2))) if sel.any() else float("nan")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.bar(range(len(views)), per_view, color="tab:blue")
    a.set_xticks(range(len(views)), [v[4:] for v in views])
    a.set_xlabel("held-out view (index in the dataset's sample views)")
    a.set_ylabel("RMS predicted − measured (reflectance factor)")
    a.set_title("held-out views, valid pixels")
    m = b.imshow(np.where(valid, ho[..., 0], np.nan), cmap="magma")
    b.set_title("held-out RMS per pixel (blank: not valid)")
    b.set_axis_off()
    fig.colorbar(m, ax=b, label="reflectance factor")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "previews", "heldout.png"), dpi=100)
    plt.close(fig)
    esc = html.escape
    L, V = (np.asarray(x, np.float64) for x in cap.sample_directions())
    deg = lambda d: np.degrees(np.arccos(np.clip(d[2], -1.0, 1.0)))  # noqa: E731
    vrows = "".join(
        f"<tr><td>{esc(v[4:])}</td><td>{deg(L[int(v[4:])]):.0f}°</td>"
        f"<td>{deg(V[int(v[4:])]):.0f}°</td><td>{e:.4f}</td></tr>"
        for v, e in zip(views, per_view)
    )
    mrows = "".join(
        f"<tr><td>{esc(n)}</td><td>{100 * float(np.mean(idx[valid] == k)) if valid.any() else 0:.1f} %</td></tr>"
        for k, n in enumerate(names)
    )  # fmt: skip
    return f"""<h2>Reflection models and the held-out check</h2>
<p>Model: <code>{esc(settings.model)}</code>; normals: <code>{esc(settings.normals)}</code>
(refined inside the reflection fit, started from photometric stereo, when “refine”). Pixels per
chosen model (valid pixels; <code>model.exr</code>, parameters in <code>params.exr</code>):</p>
<table><tr><th>model</th><th>pixels</th></tr>{mrows}</table>
<p>Held-out check: every {HELD_OUT_EVERY}th view was left out of a refit of each pixel's chosen
model (normals kept as the full fit left them) and predicted with <code>silkjax.fit.predict</code>.
RMS of predicted minus measured reflectance factor over the valid pixels and bands:
<b>{overall:.4f}</b> over all held-out views; per view below and as a map in
<code>heldout.exr</code>.</p>
<table><tr><th>view</th><th>light θ</th><th>camera θ</th><th>RMS</th></tr>{vrows}</table>
<p><img src="previews/heldout.png" width="1100"></p>"""
