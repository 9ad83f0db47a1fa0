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
    r = fit.fit_reflectance(
        y,
        L,
        V,
        N,
        model=names if len(names) > 1 else names[0],
        weights=w,
        refine_normals=refine,
        normal_weight=prior.astype(np.float32),
        max_steps=max(settings.max_steps, 100),
        chunk_size=P,
        paper_fast_path=False,
    )
    zeros = np.zeros(P, np.float32)
    big = np.float32(np.finfo(np.float32).max)

    def chosen(name, like):
        try:
            return np.asarray(r.chosen(name), np.float32)
        except KeyError:
            return like

    def chosen_std(name, like):
        out = None
        for m, c in enumerate(r.candidates):
            if name not in r.std[c]:
                continue
            v = np.asarray(r.std[c][name], np.float32)
            out = np.zeros(v.shape, np.float32) if out is None or out.shape != v.shape else out
            sel = np.asarray(r.model_index) == m
            out[sel] = v[sel]
        return like if out is None else out

    beta = chosen("specular", zeros)
    if beta.ndim == 2 and settings.specular == "shared" and settings.model == "paper":
        beta = beta.mean(axis=1)
    n_idx = chosen("refractive_index", np.full(P, refractive_index, np.float32))
    from silkjax.models.paper import REFRACTIVE_INDEX

    if "refractive_index" not in sum((list(r.params[c]) for c in r.candidates), []):
        n_idx = np.full(P, REFRACTIVE_INDEX, np.float32)
    chans = param_channels(r.candidates, tuple(f"b{i}" for i in range(B)))
    cols = []
    for c in r.candidates:
        from silkjax.models import MODELS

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
    beta_std = chosen_std("specular", np.full(beta.shape, big))
    if beta_std.ndim > beta.ndim:
        beta_std = np.sqrt(np.mean(beta_std.astype(np.float64) ** 2, axis=-1)).astype(np.float32)
    extra = {
        "model_index": np.asarray(r.model_index, np.float32),
        "params": params,
        "fibre": np.where(np.asarray(r.model) == "anisotropic", fibre, -1.0).astype(np.float32),
        "normal_std": np.asarray(r.normal_std, np.float32),
    }
    return FamilyFit(
        diffuse=chosen("diffuse", np.zeros((P, B), np.float32)),
        specular=beta,
        roughness=chosen("roughness", zeros),
        refractive_index=n_idx,
        diffuse_std=chosen_std("diffuse", np.full((P, B), big)),
        specular_std=beta_std,
        roughness_std=chosen_std("roughness", np.full(P, big)),
        refractive_index_std=chosen_std("refractive_index", zeros),
        rms=np.asarray(r.rms, np.float32),
        result=np.asarray(r.result),
        converged=np.asarray(r.converged),
        num_used=np.asarray(r.num_used),
        normals=np.asarray(r.normals, np.float32),
        extra=extra,
    )
