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
terms' weights, averaged over the camera's bands (so a coloured highlight renders neutral, at
its mean weight, as β does for the paper's per-band fit). The anisotropic model's fibre angle
turns the frame's reference tangent (the map's x axis projected into the tangent plane).

This module computes the spectral product per pixel (61 samples) as the reference. Because eq. 1
is linear in S(λ) and E(λ), with S in a k-vector basis the integral collapses to a 3×(k+1)
matrix per illuminant (:func:`basis_xyz`); the GPU renderer (:mod:`silkjax.viewer`) uses that,
and a test pins the two together.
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
from silkjax.reflectance import spectral_radiance

__all__ = [
    "DISPLAYS",
    "DISPLAY_WHITE",
    "RenderMaps",
    "FAMILY_THETA",
    "FAMILY_WEIGHTS",
    "pack_family",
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
      `refractive_index` are not used.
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

    @classmethod
    def from_maps(cls, maps: dict, *, shadowing: str = "v-cavity") -> RenderMaps:
        """From the dict of :func:`silkjax.io.maps.read_maps` (float32 arrays; its
        ``model_maps`` when the fit went through the model family)."""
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

    **Returns:** XYZ with the white diffuser at normal incidence at ``Y = 1``.
    """
    N = jnp.asarray(maps.normals)
    dt = N.dtype
    E = jnp.asarray(illuminant, dt)
    if maps.models:
        cm = jnp.asarray(cmfs, dt)
        norm = jnp.sum(E * cm[:, 1])
        diffuse, spec = family_terms(maps, jnp.asarray(light, dt), jnp.asarray(view, dt))
        S = maps.spectra().astype(dt)
        return diffuse[..., None] * ((S * E) @ cm / norm) + spec[..., None] * (E @ cm / norm)
    g = geometry(N, jnp.asarray(light, dt), jnp.asarray(view, dt))
    C = spectral_radiance(
        g,
        jnp.ones(N.shape[:-1], dt),
        maps.spectra().astype(dt),
        E,
        jnp.asarray(maps.specular, dt),
        jnp.asarray(maps.roughness, dt),
        jnp.asarray(maps.refractive_index, dt),
        distribution=maps.distribution,
        shadowing=maps.shadowing,
    )
    cm = jnp.asarray(cmfs, dt)
    return C @ cm / jnp.sum(E * cm[:, 1])


def family_terms(maps: RenderMaps, light: Array, view: Array) -> tuple[Array, Array]:
    """For maps of the model family: the diffuse term ``T_0`` and the specular sum
    ``Σ_k w_k T_k`` ``(H, W)`` of each pixel's model at `light`, `view` ``(3,)``, from the
    models' own ``evaluate`` (every candidate evaluated, each pixel's chosen one kept)."""
    N = jnp.asarray(maps.normals)
    dt = N.dtype
    shape = N.shape[:-1]
    n = N.reshape(-1, 3)
    th = jnp.asarray(maps.theta, dt).reshape(-1, FAMILY_THETA)
    w = jnp.asarray(maps.weights, dt).reshape(-1, FAMILY_WEIGHTS)
    idx = jnp.asarray(maps.model).reshape(-1)
    lam = jnp.zeros(n.shape[0], dt)
    spec = jnp.zeros(n.shape[0], dt)
    for k, name in enumerate(maps.models):
        m = MODELS[name]

        def one(n_, th_, m=m):
            return m.evaluate(th_[: len(m.params)], make_frame(n_, light[None], view[None]))[0]

        T = jax.vmap(one)(n, th)  # (P, K)
        s = jnp.sum(T[:, 1:] * w[:, : T.shape[1] - 1], axis=1)
        lam = jnp.where(idx == k, T[:, 0], lam)
        spec = jnp.where(idx == k, s, spec)
    return lam.reshape(shape), spec.reshape(shape)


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
