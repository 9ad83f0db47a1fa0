"""The reference renderer (DESIGN.md §3, "Rendering"): fitted maps -> spectral radiance (eq. 1) ->
CIE XYZ -> chromatic adaptation -> display RGB.

``XYZ = Σ C(λ) x̄ȳz̄(λ) / Σ E(λ) ȳ(λ)``, so a perfect white diffuser lit at normal incidence has
``Y = 1`` under any illuminant. The scene's white is then adapted to the display's (D65 for sRGB
and Display P3) with CAT02 or Bradford, converted with the display's primaries and encoded with
its transfer function (sRGB's for both).

Maps fitted through the model family (``silkjax fit --model NAME|auto``: ``model.exr``,
``params.exr``) render every model of :mod:`silkjax.models` with the models' own ``evaluate``
functions: per pixel ``ρ(λ) = T_0 S(λ) + Σ_k w_k T_k`` with ``T`` the chosen model's terms at the
light and view (``T_0`` the diffuse ``cos θi``), ``S`` the diffuse spectrum and ``w_k`` the other
terms' weights, averaged over the camera's bands. The anisotropic model's fibre angle turns the
frame's reference tangent (the map's x axis projected into the tangent plane).

Coloured highlights: where a term's weights differ between bands (most family models, and
``fit_torrance_sparrow(specular="per_band")``'s β) and the fit's spectral calibration
(``calibration.json``, the same camera-bands → basis conversion that makes ``S`` of the diffuse
band values) is usable, the weights are a spectral weight ``w_k(λ)`` (:func:`spectral_tints`:
the estimate of the weights relative to the estimate of the white, so equal weights give
exactly their value, clipped to ≥ 0 by desaturating towards neutral) and
``ρ(λ) = T_0 S(λ) + Σ_k T_k w_k(λ)``. Elsewhere (shared weights, no or an unusable calibration:
:func:`tint_note` says which) the pixel renders bit for bit as the neutral mean-weight rule.

This module computes the spectral product per pixel (61 samples) as the reference. Because eq. 1
is linear in S(λ) and E(λ), with S in a k-vector basis the integral collapses to a 3×(k+1)
matrix per illuminant (:func:`basis_xyz`; for the spectral weights the same with ``E / Ŝ(1)``);
the GPU renderer (:mod:`silkjax.viewer`) uses that, and a test pins the two together.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from silkjax.colorimetry import MATRIX_XYZ_TO_SRGB, chromatic_adaptation_matrix, srgb_encode
from silkjax.geometry import geometry
from silkjax.models import MODELS, make_frame
from silkjax.reflectance import _specular_lobe, spectral_radiance
from silkjax.spectral import features

__all__ = [
    "DISPLAYS",
    "DISPLAY_WHITE",
    "RenderMaps",
    "FAMILY_THETA",
    "FAMILY_WEIGHTS",
    "pack_family",
    "family_band_weights",
    "white_estimate",
    "tint_usable",
    "spectral_tints",
    "tint_maps",
    "tint_note",
    "basis_xyz",
    "render_xyz",
    "display_matrix",
    "to_display",
    "render",
]

# XYZ -> linear RGB, D65 white (the matrices colour-science uses for these spaces)
DISPLAYS = {
    "srgb": np.asarray(MATRIX_XYZ_TO_SRGB),
    "display-p3": np.array(
        [
            [2.4934969119414268, -0.9313836179191245, -0.4027107844507171],
            [-0.8294889695615748, 1.7626640603183463, 0.023624685841943605],
            [0.035845830243784474, -0.07617238926804183, 0.9568845240076874],
        ]
    ),
}
"""XYZ to linear display RGB matrices (both with a D65 white and the sRGB transfer function)."""

DISPLAY_WHITE = np.array([0.95045593, 1.0, 1.08905775])
"""XYZ of the displays' D65 white point (x, y = 0.3127, 0.3290), Y = 1."""


FAMILY_THETA = 3
"""Shared nonlinear parameters a model of the family may have for rendering (θ, in order)."""
FAMILY_WEIGHTS = 2
"""Linear terms besides the diffuse one a model of the family may have for rendering."""


def pack_family(
    models: tuple[str, ...] | list[str],
    channels: tuple[str, ...] | list[str],
    params: np.ndarray,
    index: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's chosen model's parameters from a fit's ``params.exr``: `models` the
    candidates' names, `channels` ``params.exr``'s (``MODEL.PARAM``, ``MODEL.TERM.BAND``),
    `params` ``(H, W, C)``, `index` ``(H, W)`` into `models`.

    **Returns:** ``theta (H, W, FAMILY_THETA)`` (the model's ``params`` in order, 0 padded) and
    ``weights (H, W, FAMILY_WEIGHTS)`` (its non-diffuse terms' weights, averaged over bands), NumPy
    float32; parameters are clipped to their stated ranges and NaN replaced (never a NaN
    pixel)."""
    ch = {c: i for i, c in enumerate(channels)}
    p = np.asarray(params, np.float64)
    idx = np.asarray(index)
    theta = np.zeros(idx.shape + (FAMILY_THETA,))
    weights = np.zeros(idx.shape + (FAMILY_WEIGHTS,))
    for k, name in enumerate(models):
        if name not in MODELS:
            raise ValueError(f"pack_family: unknown model {name!r} (not in silkjax.models.MODELS)")
        m = MODELS[name]
        if m.terms[0].name != "diffuse" or len(m.terms) - 1 > FAMILY_WEIGHTS:
            raise ValueError(f"pack_family: model {name!r} does not fit the renderer's layout")
        if len(m.params) > FAMILY_THETA:
            raise ValueError(f"pack_family: model {name!r} has more than {FAMILY_THETA} parameters")
        sel = idx == k
        if not sel.any():
            continue

        def cols(prefix: str) -> list[int]:
            out = [i for c, i in ch.items() if c == prefix or c.startswith(prefix + ".")]
            if not out:
                raise ValueError(f"pack_family: params.exr has no channel {prefix!r}")
            return out

        for j, t in enumerate(m.terms[1:]):
            weights[..., j][sel] = p[..., cols(f"{name}.{t.name}")].mean(axis=-1)[sel]
        for j, q in enumerate(m.params):
            v = np.nan_to_num(p[..., cols(f"{name}.{q.name}")[0]][sel], nan=q.lower)
            if q.transform == "angle":
                v = q.lower + np.mod(v - q.lower, q.upper - q.lower)
            # within the parameter's range (a failed pixel's value cannot make the lobe NaN)
            theta[..., j][sel] = np.clip(v, q.lower, q.upper)
    big = np.finfo(np.float32).max
    weights = np.clip(np.nan_to_num(weights), -big, big)
    return theta.astype(np.float32), weights.astype(np.float32)


TINT_MIN_WHITE = 0.05
"""The calibration's estimate of the white reference must exceed this fraction of its maximum
at every wavelength for a spectral tint (else the highlights render neutral)."""


def family_band_weights(
    models: tuple[str, ...] | list[str],
    channels: tuple[str, ...] | list[str],
    params: np.ndarray,
    index: np.ndarray,
) -> tuple[np.ndarray, tuple[str, ...]] | None:
    """Each pixel's chosen model's non-diffuse term weights per band from a fit's ``params.exr``
    (arguments as :func:`pack_family`).

    **Returns:** ``(weights (H, W, FAMILY_WEIGHTS, B), bands)`` (a shared weight repeated over
    the bands, 0 padded, NaN as 0; `bands` the band names of the ``MODEL.TERM.BAND`` channels),
    or None where no model among `models` has a per-band non-diffuse term."""
    ch = {c: i for i, c in enumerate(channels)}
    bands: tuple[str, ...] | None = None
    for name in models:
        for t in MODELS[name].terms[1:] if name in MODELS else ():
            if t.per_band:
                pre = f"{name}.{t.name}."
                bands = tuple(c[len(pre) :] for c in channels if c.startswith(pre))
                break
        if bands:
            break
    if not bands:
        return None
    p = np.asarray(params, np.float64)
    idx = np.asarray(index)
    out = np.zeros(idx.shape + (FAMILY_WEIGHTS, len(bands)))
    for k, name in enumerate(models):
        sel = idx == k
        if not sel.any():
            continue
        for j, t in enumerate(MODELS[name].terms[1:]):
            if t.per_band:
                cols = [ch.get(f"{name}.{t.name}.{b}") for b in bands]
                if None in cols:
                    raise ValueError(
                        f"pack_family: params.exr lacks {name}.{t.name} for some of the bands "
                        f"{', '.join(bands)}"
                    )
                out[..., j, :][sel] = p[..., cols][sel]
            else:
                c = ch.get(f"{name}.{t.name}")
                if c is None:
                    raise ValueError(f"pack_family: params.exr has no channel {name}.{t.name!r}")
                out[..., j, :][sel] = p[..., c][sel][:, None]
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0), bands


def white_estimate(calibration, mean: ArrayLike, basis: ArrayLike) -> np.ndarray:
    """The calibration's spectral estimate of the white reference (every band 1: what the
    camera bands, relative to the white, read on the white itself) in the maps' basis, ``(61,)``.
    `calibration` a :class:`silkjax.spectral.SpectralCalibration`."""
    B = len(calibration.bands)
    c1 = features(np.ones((1, B)), calibration.degree) @ np.asarray(calibration.weights)
    return np.asarray(mean, np.float64) + (np.asarray(basis, np.float64) @ c1[0])


def tint_usable(calibration, mean: ArrayLike, basis: ArrayLike, bands: tuple[str, ...]) -> str:
    """Why `calibration` cannot tint highlights of weights over `bands` rendered in the basis
    (`mean`, `basis`) of the maps; ``""`` where it can."""
    if calibration is None:
        return "no spectral calibration (calibration.json) with the maps"
    cb = tuple(calibration.bands)
    if set(cb) != set(bands) or len(cb) != len(bands):
        return f"calibration bands {', '.join(cb)} are not the weights' ({', '.join(bands)})"
    m, V = np.asarray(mean, np.float64), np.asarray(basis, np.float64)
    cm, cV = np.asarray(calibration.mean, np.float64), np.asarray(calibration.basis, np.float64)
    if cV.shape != V.shape or not (np.allclose(cm, m, atol=1e-5) and np.allclose(cV, V, atol=1e-5)):
        return "the calibration's basis is not the maps' (basis.csv)"
    if not np.all(np.isfinite(np.asarray(calibration.weights))):
        return "the calibration holds non-finite weights"
    s = white_estimate(calibration, m, V)
    if not (np.all(np.isfinite(s)) and s.min() > TINT_MIN_WHITE * s.max() > 0):
        return "the calibration's estimate of the white is not positive at every wavelength"
    return ""


def spectral_tints(
    weights: np.ndarray, calibration, bands: tuple[str, ...], *, chunk: int = 65536
) -> tuple[np.ndarray, np.ndarray]:
    """Spectral weights of coloured (per-band) linear terms, in the calibration's basis.

    The per-band weights ``w_b`` of a term are reflectance factors relative to the white, as the
    diffuse band values are, so the calibration that turns diffuse band values into spectra
    turns them into the term's spectral weight: ``w(λ) = max_b w_b · Ŝ(w / max_b w_b) / Ŝ(1)``
    (the estimate ``Ŝ`` taken on responses within [0, 1], as on the chart, and scaled back;
    ``Ŝ(1)`` the estimate of the white, so equal weights ``c`` give exactly ``c`` at every
    wavelength). Where the estimate dips below 0 the weight is desaturated towards its neutral
    ``w̄ = mean_b w_b`` just enough to stay ≥ 0 (hue kept): ``w̄ + γ (w(λ) − w̄)``.

    **Arguments:** `weights` ``(..., K, B)`` (bands in `bands`' order; negative or NaN read as
    0); `calibration` a :class:`silkjax.spectral.SpectralCalibration` (see :func:`tint_usable`);
    `chunk` pixels per NumPy pass (bounded memory).

    **Returns:** ``tint (..., K, N + 1)`` float32 with ``w(λ) = (tint_0 · mean + basis @
    tint_1: ) / Ŝ(1)(λ)`` (`mean`, `basis` the calibration's), and ``coloured (...)`` bool: a
    term's weights differ between bands (elsewhere the tint is the neutral ``w̄``)."""
    order = [tuple(bands).index(b) for b in calibration.bands]
    w = np.clip(np.nan_to_num(np.asarray(weights, np.float64)[..., order]), 0.0, None)
    lead = w.shape[:-2]
    K, B = w.shape[-2:]
    W_ = np.asarray(calibration.weights, np.float64)
    m = np.asarray(calibration.mean, np.float64)
    V = np.asarray(calibration.basis, np.float64)
    N = V.shape[1]
    c1 = features(np.ones((1, B)), calibration.degree)[0] @ W_  # (N,) the white
    s_w = m + V @ c1
    A = W_ @ V.T  # (F, 61): features -> the estimate relative to the white's
    A[B] += m  # the intercept's row carries the mean
    A /= s_w
    flat = w.reshape(-1, K, B)
    tint = np.zeros((flat.shape[0], K, N + 1))
    wbar = flat.mean(axis=-1)
    tint[..., 0] = wbar
    tint[..., 1:] = wbar[..., None] * c1
    coloured_term = np.any(flat != flat[..., :1], axis=-1) & (wbar > 0)
    rows = np.flatnonzero(coloured_term.reshape(-1))
    for r0 in range(0, rows.size, chunk):
        r = rows[r0 : r0 + chunk]
        x = flat.reshape(-1, B)[r]
        wb = wbar.reshape(-1)[r]
        top = x.max(axis=-1)
        phi = features(x / top[:, None], calibration.degree)  # (R, F)
        cx = phi @ W_  # (R, N)
        low = top * (phi @ A).min(axis=-1)  # the least of the term's w(λ) over λ
        # w̄ + γ (w − w̄) >= 0 at every wavelength: γ = w̄ / (w̄ − min w) where min w < 0
        gamma = np.where(low < 0, wb / np.maximum(wb - low, 1e-30), 1.0)
        gamma = np.clip(gamma, 0.0, 1.0)
        t = tint.reshape(-1, N + 1)
        t[r, 0] = (1 - gamma) * wb + gamma * top
        t[r, 1:] = (1 - gamma)[:, None] * wb[:, None] * c1 + (gamma * top)[:, None] * cx
    big = np.finfo(np.float32).max
    tint = np.clip(tint, -big, big).astype(np.float32).reshape(lead + (K, N + 1))
    return tint, coloured_term.reshape(lead + (K,)).any(axis=-1)


def _tint_inputs(maps: dict) -> tuple[np.ndarray | None, tuple[str, ...], str]:
    """The per-band non-diffuse weights ``(H, W, K, B)`` of the dict of
    :func:`silkjax.io.maps.read_maps` (None where every weight is shared), their bands and why
    the calibration cannot tint them (``""`` where it can)."""
    mm = maps.get("model_maps")
    if mm is not None:
        got = family_band_weights(mm["models"], mm["channels"], mm["params"], mm["model"])
    elif maps.get("beta_bands") is not None and np.asarray(maps["beta_bands"]).shape[-1] > 1:
        got = (np.asarray(maps["beta_bands"], np.float64)[..., None, :], tuple(maps["bands"]))
    else:
        got = None
    if got is None:
        return None, (), ""
    w, bands = got
    if not np.any(np.any(w != w[..., :1], axis=-1) & (w.mean(axis=-1) > 0)):
        return None, bands, ""  # every weight equal over the bands: nothing to tint
    cal = maps.get("calibration")
    why = maps.get("calibration_note") or tint_usable(cal, maps["mean"], maps["basis"], bands)
    return w, bands, why


def tint_note(maps: dict) -> str:
    """What :func:`tint_maps` does with the dict of :func:`silkjax.io.maps.read_maps`, in one
    line for the user: ``"coloured highlights: ..."``, ``"highlights neutral (band-mean
    weights): WHY"``, or ``""`` where every weight is shared by the bands (nothing to tint)."""
    w, _, why = _tint_inputs(maps)
    if w is None:
        return ""
    if why:
        return f"highlights neutral (band-mean weights): {why}"
    return "coloured highlights: per-band weights tinted through the spectral calibration"


def tint_maps(maps: dict) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """The spectral tints of the dict of :func:`silkjax.io.maps.read_maps`: from the per-band
    weights of ``model_maps`` (the model family) or ``beta_bands`` ``(H, W, B)`` with ``bands``
    (a per-band Torrance–Sparrow fit), and ``calibration`` (a
    :class:`silkjax.spectral.SpectralCalibration`, the fit's ``calibration.json``; or
    ``calibration_note`` saying why there is none).

    **Returns:** ``(tint (H, W, K, N + 1), coloured (H, W), white (61,))`` as
    :func:`spectral_tints` and :func:`white_estimate` give them, or ``(None, None, None)``
    where the highlights render neutral (band-mean weights): :func:`tint_note` says why."""
    w, bands, why = _tint_inputs(maps)
    if w is None or why:
        return None, None, None
    cal = maps["calibration"]
    tint, coloured = spectral_tints(w, cal, bands)
    white = white_estimate(cal, maps["mean"], maps["basis"]).astype(np.float32)
    return tint, coloured, white


class RenderMaps(eqx.Module):
    """Maps to render, image-shaped ``(H, W, ...)`` (rows down; normals x right, y up, z out).

    - `diffuse`: the diffuse spectral reflectance α·S, as basis coefficients ``(H, W, N)`` with
      `mean` ``(61,)`` and `basis` ``(61, N)``, or as spectra ``(H, W, 61)`` with `mean` and
      `basis` None;
    - `specular` β ``(H, W)``, `roughness` μ ``(H, W)``, `refractive_index` n ``(H, W)``;
    - `normals` ``(H, W, 3)`` unit vectors;
    - `distribution` (static): the facet distribution the maps were fitted with;
    - `shadowing` (static): ``"v-cavity"`` (the paper's G, what the fit uses) or ``"smith"``;
    - for maps of the model family: `models` (static) the candidates' names, `model` ``(H, W)``
      int32 each pixel's index into them, `theta` ``(H, W, FAMILY_THETA)`` and `weights`
      ``(H, W, FAMILY_WEIGHTS)`` from :func:`pack_family`; then `specular`, `roughness` and
      `refractive_index` are not used;
    - coloured highlights (per-band weights and a usable calibration, :func:`tint_maps`): `tint`
      ``(H, W, K, N + 1)`` each non-diffuse term's spectral weight in the basis (K =
      FAMILY_WEIGHTS for the family, 1 for β), `coloured` ``(H, W)`` bool the pixels it
      applies to (elsewhere the band-mean weights, neutral), `white` ``(61,)`` the
      calibration's estimate of the white (:func:`tint_note` says whether and why not).
    """

    diffuse: Array
    specular: Array
    roughness: Array
    refractive_index: Array
    normals: Array
    mean: Array | None = None
    basis: Array | None = None
    distribution: str = eqx.field(static=True, default="gaussian")
    shadowing: str = eqx.field(static=True, default="v-cavity")
    model: Array | None = None
    theta: Array | None = None
    weights: Array | None = None
    models: tuple[str, ...] = eqx.field(static=True, default=())
    tint: Array | None = None
    coloured: Array | None = None
    white: Array | None = None

    @classmethod
    def from_maps(cls, maps: dict, *, shadowing: str = "v-cavity") -> RenderMaps:
        """From the dict of :func:`silkjax.io.maps.read_maps` (float32 arrays; its
        ``model_maps`` when the fit went through the model family; ``calibration`` and, for a
        per-band β, ``beta_bands`` and ``bands`` for coloured highlights, see
        :func:`tint_maps`)."""
        f = lambda k: jnp.asarray(maps[k], jnp.float32)  # noqa: E731
        fam = {}
        mm = maps.get("model_maps")
        if mm is not None:
            theta, weights = pack_family(mm["models"], mm["channels"], mm["params"], mm["model"])
            fam = dict(
                model=jnp.asarray(mm["model"], jnp.int32),
                theta=jnp.asarray(theta),
                weights=jnp.asarray(weights),
                models=tuple(mm["models"]),
            )
        tint, coloured, white = tint_maps(maps)
        if tint is not None:
            fam.update(
                tint=jnp.asarray(tint),
                coloured=jnp.asarray(coloured),
                white=jnp.asarray(white),
            )
        return cls(
            f("coefficients"),
            f("beta"),
            f("mu"),
            f("n"),
            f("normals"),
            f("mean"),
            f("basis"),
            distribution=maps["distribution"],
            shadowing=shadowing,
            **fam,
        )

    def spectra(self) -> Array:
        """The diffuse spectral reflectance ``(H, W, 61)``."""
        if self.basis is None:
            return jnp.asarray(self.diffuse)
        return jnp.asarray(self.mean) + jnp.asarray(self.diffuse) @ jnp.asarray(self.basis).T


def basis_xyz(illuminant: ArrayLike, cmfs: ArrayLike, mean: ArrayLike, basis: ArrayLike) -> Array:
    """The spectral integral collapsed for a basis: XYZ of the mean and of each basis vector
    under `illuminant`, ``(3, N + 1)`` (column 0 the mean), normalised so that the illuminant
    itself (a white diffuser) has ``Y = 1``. ``XYZ(α·S) = M @ [1, c]``."""
    E = jnp.asarray(illuminant)
    cm = jnp.asarray(cmfs, E.dtype)
    w = E[:, None] * cm / jnp.sum(E * cm[:, 1])  # (61, 3)
    vecs = jnp.concatenate(
        [jnp.asarray(mean, E.dtype)[:, None], jnp.asarray(basis, E.dtype)], axis=1
    )
    return w.T @ vecs


def render_xyz(
    maps: RenderMaps, light: ArrayLike, view: ArrayLike, illuminant: ArrayLike, cmfs: ArrayLike
) -> Array:
    """CIE XYZ ``(H, W, 3)`` of eq. 1 for a distant light and viewer.

    **Arguments:** `maps`; `light`, `view` unit vectors ``(3,)`` (sample frame, pointing away
    from the surface); `illuminant` E(λ) ``(61,)``; `cmfs` ``(61, 3)``.

    **Returns:** XYZ with the white diffuser at normal incidence at ``Y = 1``. Pixels of
    ``maps.coloured`` add their terms' spectral weights ``T_k w_k(λ)`` (clipped to ≥ 0) to
    ``T_0 S(λ)``; the others are rendered exactly as without a tint.
    """
    N = jnp.asarray(maps.normals)
    dt = N.dtype
    E = jnp.asarray(illuminant, dt)
    cm = jnp.asarray(cmfs, dt)
    L, V = jnp.asarray(light, dt), jnp.asarray(view, dt)
    if maps.models:
        norm = jnp.sum(E * cm[:, 1])
        diffuse, spec, T = _family_eval(maps, L, V)
        S = maps.spectra().astype(dt)
        xyz = diffuse[..., None] * ((S * E) @ cm / norm) + spec[..., None] * (E @ cm / norm)
        if maps.tint is None:
            return xyz
        rho = diffuse[..., None] * S + _tinted(maps, T, dt)
        return jnp.where(jnp.asarray(maps.coloured)[..., None], (rho * E) @ cm / norm, xyz)
    g = geometry(N, L, V)
    mu, n_idx = jnp.asarray(maps.roughness, dt), jnp.asarray(maps.refractive_index, dt)
    S = maps.spectra().astype(dt)
    norm = jnp.sum(E * cm[:, 1])
    if maps.tint is None:
        C = spectral_radiance(
            g,
            jnp.ones(N.shape[:-1], dt),
            S,
            E,
            jnp.asarray(maps.specular, dt),
            mu,
            n_idx,
            distribution=maps.distribution,
            shadowing=maps.shadowing,
        )
        return C @ cm / norm
    # eq. 1's two terms evaluated once for both kinds of pixel (spectral_radiance's arithmetic
    # for the neutral ones, the spectral weights for the coloured ones)
    lam = jnp.where(g.lit(0.0), g.cos_i, 0.0)
    lobe = _specular_lobe(g, mu, n_idx, maps.distribution, maps.shadowing)
    spec = jnp.asarray(maps.specular, dt) * lobe
    C = (lam[..., None] * S + spec[..., None]) * E
    rho = lam[..., None] * S + _tinted(maps, lobe[..., None], dt)
    return jnp.where(jnp.asarray(maps.coloured)[..., None], rho * E, C) @ cm / norm


def _tinted(maps: RenderMaps, T: Array, dt) -> Array:
    """``Σ_k T_k w_k(λ)`` ``(H, W, 61)`` for the terms' values `T` ``(H, W, K)`` and the maps'
    spectral weights (:func:`spectral_tints`), clipped to ≥ 0."""
    t = jnp.asarray(maps.tint, dt)  # (H, W, K, N + 1)
    K = t.shape[-2]
    vecs = jnp.concatenate(
        [jnp.asarray(maps.mean, dt)[:, None], jnp.asarray(maps.basis, dt)], axis=1
    )  # (61, N + 1)
    w = (t @ vecs.T) / jnp.asarray(maps.white, dt)  # (H, W, K, 61)
    return jnp.maximum(jnp.sum(T[..., :K, None] * w, axis=-2), 0.0)


def family_terms(maps: RenderMaps, light: Array, view: Array) -> tuple[Array, Array]:
    """For maps of the model family: the diffuse term ``T_0`` and the specular sum
    ``Σ_k w_k T_k`` ``(H, W)`` of each pixel's model at `light`, `view` ``(3,)``, from the
    models' own ``evaluate`` (every candidate evaluated, each pixel's chosen one kept)."""
    lam, spec, _ = _family_eval(maps, light, view)
    return lam, spec


def _family_eval(maps: RenderMaps, light: Array, view: Array) -> tuple[Array, Array, Array]:
    """:func:`family_terms` and the non-diffuse terms ``T_k`` ``(H, W, FAMILY_WEIGHTS)``."""
    N = jnp.asarray(maps.normals)
    dt = N.dtype
    shape = N.shape[:-1]
    n = N.reshape(-1, 3)
    th = jnp.asarray(maps.theta, dt).reshape(-1, FAMILY_THETA)
    w = jnp.asarray(maps.weights, dt).reshape(-1, FAMILY_WEIGHTS)
    idx = jnp.asarray(maps.model).reshape(-1)
    lam = jnp.zeros(n.shape[0], dt)
    spec = jnp.zeros(n.shape[0], dt)
    terms = jnp.zeros((n.shape[0], FAMILY_WEIGHTS), dt)
    for k, name in enumerate(maps.models):
        m = MODELS[name]

        def one(n_, th_, m=m):
            return m.evaluate(th_[: len(m.params)], make_frame(n_, light[None], view[None]))[0]

        T = jax.vmap(one)(n, th)  # (P, K)
        s = jnp.sum(T[:, 1:] * w[:, : T.shape[1] - 1], axis=1)
        lam = jnp.where(idx == k, T[:, 0], lam)
        spec = jnp.where(idx == k, s, spec)
        pad = jnp.zeros((n.shape[0], FAMILY_WEIGHTS), dt).at[:, : T.shape[1] - 1].set(T[:, 1:])
        terms = jnp.where((idx == k)[:, None], pad, terms)
    return lam.reshape(shape), spec.reshape(shape), terms.reshape(shape + (FAMILY_WEIGHTS,))


def display_matrix(
    scene_white: ArrayLike, *, space: str = "srgb", adaptation: str = "cat02"
) -> Array:
    """``(3, 3)`` matrix from scene XYZ to linear display RGB: adapt `scene_white` (XYZ,
    ``Y = 1``) to the display's D65 white with `adaptation` (``"cat02"`` or ``"bradford"``),
    then the display primaries (`space` ``"srgb"`` or ``"display-p3"``).

    ``adaptation="none"`` skips the adaptation: the scene's XYZ go to the display as they are,
    so a warm lamp looks warm on the screen (what a camera with a fixed daylight balance shows,
    and how a viewer adapted to the display, not to the lamp, would see it)."""
    if space not in DISPLAYS:
        raise ValueError(f"display_matrix: `space` must be one of {tuple(DISPLAYS)}, got {space!r}")
    w = jnp.asarray(scene_white)
    if adaptation == "none":
        return jnp.asarray(DISPLAYS[space], w.dtype)
    cat = chromatic_adaptation_matrix(w, jnp.asarray(DISPLAY_WHITE, w.dtype), transform=adaptation)
    return jnp.asarray(DISPLAYS[space], w.dtype) @ cat


def to_display(
    xyz: ArrayLike,
    scene_white: ArrayLike,
    *,
    space: str = "srgb",
    adaptation: str = "cat02",
    encode: bool = True,
    viewing: tuple | None = None,
    appearance_model: str = "cam16",
) -> Array:
    """Scene XYZ ``(..., 3)`` to display RGB ``(..., 3)``: encoded and clipped to [0, 1] with
    `encode`, else linear (unclipped, for a linear EXR).

    Without `viewing` the scene white is adapted to the display's with `adaptation` (a von
    Kries transform). With ``viewing = (scene, display)``
    (:class:`silkjax.appearance.Viewing` each) the colours are mapped through
    `appearance_model` (``"cam16"`` or ``"ciecam02"``): what the scene looks like under the
    scene's conditions (e.g. a bright gallery) is reproduced under the display's (a dim room).
    """
    x = jnp.asarray(xyz)
    w = jnp.asarray(scene_white, x.dtype)
    if viewing is None:
        rgb = x @ display_matrix(w, space=space, adaptation=adaptation).T
    else:
        from silkjax import appearance

        if space not in DISPLAYS:
            raise ValueError(f"to_display: `space` must be one of {tuple(DISPLAYS)}, got {space!r}")
        scene, display = viewing
        d = appearance.match(
            x, w, scene, jnp.asarray(DISPLAY_WHITE, x.dtype), display, model=appearance_model
        )
        rgb = d @ jnp.asarray(DISPLAYS[space], x.dtype).T
    return srgb_encode(rgb) if encode else rgb


@functools.partial(
    jax.jit, static_argnames=("space", "adaptation", "encode", "viewing", "appearance_model")
)
def render(
    maps: RenderMaps,
    light: ArrayLike,
    view: ArrayLike,
    illuminant: ArrayLike,
    cmfs: ArrayLike,
    *,
    space: str = "srgb",
    adaptation: str = "cat02",
    encode: bool = True,
    viewing: tuple | None = None,
    appearance_model: str = "cam16",
) -> Array:
    """Display RGB ``(H, W, 3)`` of the maps under `illuminant` (see :func:`render_xyz` and
    :func:`to_display`); the scene white is the illuminant's."""
    E = jnp.asarray(illuminant)
    cm = jnp.asarray(cmfs, E.dtype)
    white = E @ cm / jnp.sum(E * cm[:, 1])
    return to_display(
        render_xyz(maps, light, view, illuminant, cmfs),
        white,
        space=space,
        adaptation=adaptation,
        encode=encode,
        viewing=viewing,
        appearance_model=appearance_model,
    )
