"""Synthetic goniometric data with known ground truth (DESIGN.md §7), for tests, benchmarks and
the built-in demo.

This first part makes per-pixel observations of the Torrance–Sparrow band model: well-spread
light/view configurations (in and out of the plane of incidence), parameter truths, and noisy,
saturating observations. Everything is seeded: the same arguments give the same arrays.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from silkjax.geometry import geometry
from silkjax.reflectance import band_reflectance

__all__ = ["Truth", "configurations", "draw_truth", "observations", "tilted_normals"]

REFLECTIONS = ("paper", "anisotropic")
"""Reflection of :func:`woven_sample`: the paper's Torrance–Sparrow (the reproducible default) or
the family's anisotropic GGX lobe along the warp and weft fibres (:mod:`silkjax.models`)."""


class Truth(eqx.Module):
    """Ground-truth parameters per pixel: `diffuse` ``(P, B)``, `specular` β ``(P,)`` or
    ``(P, B)``, `roughness` μ ``(P,)``, `refractive_index` ``(P,)``."""

    diffuse: np.ndarray
    specular: np.ndarray
    roughness: np.ndarray
    refractive_index: np.ndarray


def configurations(
    num: int,
    *,
    max_facet_angle: float = 0.8,
    max_half_angle: float = 1.0,
    min_cos: float = 0.15,
    max_view: float | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """`num` light/view pairs for a sample with normal ``+z`` that sample the specular lobe
    from its peak to its tail and the diffuse term at many incidence angles.

    The half vectors make facet angles ``φ_j = max_facet_angle · (j/(num−1))^1.6`` (dense near
    the mirror direction, so narrow lobes are seen) at golden-angle azimuths; each pair is split
    by a half angle ``θH`` drawn in ``[0.05, max_half_angle]`` about the half vector, in a plane of
    random orientation (so most pairs lie out of the plane of incidence). Pairs with cos θi or
    cos θr below `min_cos` are redrawn, and with `max_view` (radians; None: no further limit,
    the default) also pairs whose view zenith θr exceeds it: a camera arm that stops short of
    the lamp's range.

    **Returns:** ``(lights, views)``, unit vectors ``(num, 3)`` pointing away from the surface.
    """
    if num < 2:
        raise ValueError(f"configurations: `num` must be >= 2, got {num}")
    if max_view is not None and not 0.0 < max_view <= 0.5 * np.pi:
        raise ValueError(f"configurations: `max_view` must be in (0, pi/2] radians, got {max_view}")
    # the view's own bound: cos θr ≥ min_cos, and ≥ cos(max_view) when given
    min_cos_view = min_cos if max_view is None else max(min_cos, float(np.cos(max_view)))
    rng = np.random.default_rng(seed)
    L = np.empty((num, 3))
    V = np.empty((num, 3))
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for j in range(num):
        phi = max_facet_angle * (j / (num - 1)) ** 1.6
        az = j * golden
        H = np.array([np.sin(phi) * np.cos(az), np.sin(phi) * np.sin(az), np.cos(phi)])
        a = np.cross(H, [1.0, 0.0, 0.0] if abs(H[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(H, a)
        for _ in range(1000):
            th = rng.uniform(0.05, max_half_angle)
            psi = rng.uniform(0.0, 2.0 * np.pi)
            u = np.cos(psi) * a + np.sin(psi) * b
            lj = np.cos(th) * H + np.sin(th) * u
            vj = np.cos(th) * H - np.sin(th) * u
            if lj[2] >= min_cos and vj[2] >= min_cos_view:
                break
        else:  # pragma: no cover - the loop always finds one for sane limits
            raise ValueError("configurations: limits leave no valid light/view pair")
        L[j], V[j] = lj, vj
    return L, V


def draw_truth(
    num_pixels: int,
    num_bands: int,
    *,
    diffuse: tuple[float, float] = (0.05, 0.9),
    specular: tuple[float, float] = (0.01, 1.0),
    roughness: tuple[float, float] = (0.05, 0.5),
    refractive_index: float = 1.55,
    per_band: bool = False,
    seed: int = 0,
) -> Truth:
    """Parameters drawn uniformly in the given ranges (fixed seed)."""
    rng = np.random.default_rng(seed)
    P, B = num_pixels, num_bands
    beta_shape = (P, B) if per_band else (P,)
    return Truth(
        diffuse=rng.uniform(*diffuse, (P, B)),
        specular=rng.uniform(*specular, beta_shape),
        roughness=rng.uniform(*roughness, P),
        refractive_index=np.full(P, float(refractive_index)),
    )


def tilted_normals(num_pixels: int, max_tilt: float, *, seed: int = 0) -> np.ndarray:
    """Unit normals ``(P, 3)`` tilted from ``+z`` by up to `max_tilt` radians, random azimuth."""
    rng = np.random.default_rng(seed)
    t = np.sqrt(rng.uniform(0, 1, num_pixels)) * max_tilt
    a = rng.uniform(0, 2 * np.pi, num_pixels)
    return np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)], axis=-1)


def observations(
    truth: Truth,
    lights: np.ndarray,
    views: np.ndarray,
    normals: np.ndarray,
    *,
    noise: float = 0.01,
    read_noise: float = 0.0,
    saturation: float | None = None,
    distribution: str = "gaussian",
    dtype=np.float32,
    seed: int = 1,
) -> np.ndarray:
    """Band observations ``(P, J, B)`` of the truth under ``lights``/``views`` ``(J, 3)`` or
    ``(P, J, 3)`` and ``normals (P, 3)``.

    Noise is Gaussian with standard deviation ``noise · ρ`` (relative, shot-like) plus
    `read_noise` (absolute); values at or above `saturation` are clipped to it, as a sensor does.
    """
    N = jnp.asarray(normals)[:, None, :]
    Lj = jnp.asarray(lights)
    Vj = jnp.asarray(views)
    g = geometry(N, Lj if Lj.ndim == 3 else Lj[None], Vj if Vj.ndim == 3 else Vj[None])
    beta = np.asarray(truth.specular)
    beta = beta[:, None, :] if beta.ndim == 2 else beta[:, None, None]
    rho = band_reflectance(
        g,
        jnp.asarray(truth.diffuse)[:, None, :],
        jnp.asarray(beta),
        jnp.asarray(truth.roughness)[:, None],
        jnp.asarray(truth.refractive_index)[:, None],
        distribution=distribution,
    )
    rho = np.asarray(rho, np.float64)
    rng = np.random.default_rng(seed)
    sigma = np.sqrt((noise * rho) ** 2 + read_noise**2)
    y = rho + sigma * rng.standard_normal(rho.shape)
    if saturation is not None:
        y = np.minimum(y, saturation)
    return y.astype(dtype)


# ---------------------------------------------------------------------------------------------
# The woven silk sample and its capture through the two-shot camera (DESIGN.md §7).

WEAVES = ("satin", "twill")
"""Weaves of :func:`woven_sample`: a 5-end warp-faced satin (move 2) and a 3/1 twill."""

DEFAULT_DYES = ("TCS4 (CIE 2017)", "TCS24 (CIE 2017)")
"""Warp and weft dyes: two measured reflectances of the CIE 2017 colour evaluation samples (a
crimson and a gold, a classic silk damask pair). They are not ColorChecker patches, so the chart
calibration never saw them."""

NEUTRAL_DYES = {"white": 0.8, "grey": 0.3}
"""Flat reflectances of :func:`woven_sample`'s ``dye="white"`` and ``dye="grey"`` variants."""


class WovenSample(eqx.Module):
    """Ground truth of a woven silk sample, image-shaped ``(H, W)`` (rows down, columns right;
    normals with x right, y up, z out of the sample).

    - `thread` ``(H, W)`` int8: 0 where a warp thread (running down the image) is on top, 1 for
      the weft (running across).
    - `alpha` ``(H, W)``: diffuse weight; the diffuse spectral reflectance is
      ``alpha · dyes[thread]``.
    - `specular` β, `roughness` μ (Gaussian, radians) ``(H, W)``; `refractive_index` ``(H, W)``.
    - `normals` ``(H, W, 3)`` unit vectors.
    - `dyes` ``(2, 61)`` warp and weft reflectance spectra; `dye_names` their names (static).
    - `reflection` (static): ``"paper"`` (β, μ of the paper's model) or ``"anisotropic"``: the
      anisotropic model of :mod:`silkjax.models` with `specular` its neutral weight k (the same
      in every band), `roughness` its GGX width α along the fibre, `elongation` ``(H, W)`` e
      and `fibre_angle` ``(H, W)`` ψ ∈ [0, π): each thread's axis (warp: down the image, weft:
      across) projected into the tangent plane, measured from the frame's reference tangent as
      the model defines it (the image x axis projected into the tangent plane). None for
      ``"paper"``.
    """

    thread: np.ndarray
    alpha: np.ndarray
    specular: np.ndarray
    roughness: np.ndarray
    refractive_index: np.ndarray
    normals: np.ndarray
    dyes: np.ndarray
    dye_names: tuple[str, ...] = eqx.field(static=True, default=("warp", "weft"))
    elongation: np.ndarray | None = None
    fibre_angle: np.ndarray | None = None
    reflection: str = eqx.field(static=True, default="paper")

    def diffuse_spectra(self, rows: slice = slice(None)) -> np.ndarray:
        """Diffuse spectral reflectance ``alpha · dyes[thread]``, ``(h, W, 61)`` for `rows`."""
        return self.alpha[rows, :, None] * np.asarray(self.dyes)[self.thread[rows]]

    def diffuse_bands(self, system: np.ndarray) -> np.ndarray:
        """White-normalised band diffuse values ``d_b = α c_b(dye)`` ``(H, W, B)`` for a camera
        `system` matrix ``(B, 61)`` (:func:`silkjax.camera.system_matrix`)."""
        a = np.asarray(system, np.float64)
        dye_bands = np.asarray(self.dyes, np.float64) @ (a / a.sum(axis=1, keepdims=True)).T
        return self.alpha[..., None] * dye_bands[self.thread]


def _smooth_field(rng: np.random.Generator, H: int, W: int, cells: int) -> np.ndarray:
    """A smooth random field in [-1, 1] (bilinear upsampling of a coarse uniform grid)."""
    gy, gx = cells + 2, max(2, int(round(cells * W / H))) + 2
    g = rng.uniform(-1, 1, (gy, gx))
    y = np.linspace(0.5, gy - 1.5, H)
    x = np.linspace(0.5, gx - 1.5, W)
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    fy, fx = (y - y0)[:, None], (x - x0)[None, :]
    return (
        g[y0][:, x0] * (1 - fy) * (1 - fx)
        + g[y0][:, x0 + 1] * (1 - fy) * fx
        + g[y0 + 1][:, x0] * fy * (1 - fx)
        + g[y0 + 1][:, x0 + 1] * fy * fx
    )


def weave_pattern(weave: str, warp_index: np.ndarray, weft_index: np.ndarray) -> np.ndarray:
    """True where the warp thread is on top at (warp i, weft j) crossings of `weave`."""
    if weave == "satin":  # 5-end satin, move 2: the weft shows once per repeat
        return (warp_index - 2 * weft_index) % 5 != 0
    if weave == "twill":  # 3/1 twill: warp over three, under one, stepping by one per pick
        return (warp_index - weft_index) % 4 != 0
    raise ValueError(f"weave_pattern: `weave` must be one of {WEAVES}, got {weave!r}")


def woven_sample(
    height: int,
    width: int,
    *,
    weave: str = "satin",
    pitch: float = 8.0,
    dyes: np.ndarray | None = None,
    dye_names: tuple[str, str] = DEFAULT_DYES,
    dye: str = "colour",
    warp: tuple[float, float] = (12.0, 0.2),
    weft: tuple[float, float] = (6.0, 0.32),
    refractive_index: float = 1.55,
    max_tilt: float = 0.55,
    bend: float = 0.35,
    seed: int = 0,
    reflection: str = "paper",
    warp_sheen: tuple[float, float, float] = (0.35, 0.06, 5.0),
    weft_sheen: tuple[float, float, float] = (0.25, 0.12, 3.0),
) -> WovenSample:
    """A woven silk sample with thread-shaped normals and spatially varying α, β, μ.

    Warp threads run down the image, weft threads across, `pitch` pixels apart; `weave` sets
    which is on top at each crossing (:func:`weave_pattern`). On top, a thread's normal tilts
    across it by up to `max_tilt` radians (a round thread) and along it by up to `bend` radians
    where it dives under the crossing thread at the end of a float. The diffuse weight α is
    lower at the threads' flanks (0.7 at the edge, 1 on the crown) and varies ±5 % from thread to
    thread. β and μ are the `warp` and `weft` ``(β, μ)`` pairs (the warp a glossy filament
    silk, the weft a softer spun one), modulated ±20 % (β) and ±15 % (μ) by smooth random fields.

    **Arguments:** `height`, `width` in pixels; `dyes` ``(2, 61)`` reflectances of warp and weft
    (default: :data:`DEFAULT_DYES` from colour-science); `dye` ``"colour"`` (those dyes) or
    ``"white"``/``"grey"``: both threads spectrally flat at :data:`NEUTRAL_DYES` (no chroma, so the
    specular-free SUV projection has no signal); `seed` fixes everything random;
    `reflection` ``"paper"`` (the default, unchanged) or ``"anisotropic"``: then β, μ are replaced
    by the anisotropic model's ``(k, α, e)`` from `warp_sheen` and `weft_sheen` (modulated by the
    same smooth fields: ±20 % k, ±15 % α) and each pixel's fibre angle follows its thread.

    **Returns:** :class:`WovenSample`.
    """
    from silkjax import datasets

    if height < 8 or width < 8:
        raise ValueError(f"woven_sample: need at least 8x8 pixels, got {height}x{width}")
    if pitch < 3:
        raise ValueError(f"woven_sample: `pitch` must be >= 3 pixels, got {pitch}")
    if dye not in ("colour", *NEUTRAL_DYES):
        raise ValueError(
            f"woven_sample: `dye` must be 'colour' or one of {tuple(NEUTRAL_DYES)}, got {dye!r}"
        )
    if dye != "colour":
        dyes = np.full((2, 61), NEUTRAL_DYES[dye])
        dye_names = (dye, dye)
    if dyes is None:
        names, spectra = datasets.cie2017_samples()
        try:
            dyes = np.stack([spectra[names.index(n)] for n in dye_names])
        except ValueError:
            raise ValueError(
                f"woven_sample: dyes {dye_names} not among the CIE 2017 samples"
            ) from None
    if reflection not in REFLECTIONS:
        raise ValueError(
            f"woven_sample: `reflection` must be one of {REFLECTIONS}, got {reflection!r}"
        )
    dyes = np.asarray(dyes, np.float64)
    if dyes.shape != (2, 61):
        raise ValueError(f"woven_sample: `dyes` must have shape (2, 61), got {dyes.shape}")
    rng = np.random.default_rng(seed)
    yc = (np.arange(height) + 0.5) / pitch
    xc = (np.arange(width) + 0.5) / pitch
    wi = np.floor(xc).astype(int)[None, :]  # warp thread index (columns)
    pj = np.floor(yc).astype(int)[:, None]  # weft thread index (rows)
    u = (2 * (xc - np.floor(xc)) - 1)[None, :] * np.ones((height, 1))  # across the warp
    v = (2 * (yc - np.floor(yc)) - 1)[:, None] * np.ones((1, width))  # across the weft
    up = weave_pattern(weave, wi, pj)
    thread = np.where(up, 0, 1).astype(np.int8)
    # along-thread neighbours: is the same thread on top in the previous/next cell?
    warp_prev = weave_pattern(weave, wi, pj - 1)
    warp_next = weave_pattern(weave, wi, pj + 1)
    weft_prev = ~weave_pattern(weave, wi - 1, pj)
    weft_next = ~weave_pattern(weave, wi + 1, pj)
    ramp = lambda s: np.clip((s - 0.3) / 0.7, 0.0, 1.0) ** 1.5
    # warp on top: across = x (u), along = image down = −y (v grows downwards)
    across = np.where(up, u, v)
    along = np.where(up, v, u)
    nxt = np.where(up, warp_next, weft_next)
    prv = np.where(up, warp_prev, weft_prev)
    t_along = bend * (np.where(nxt, 0.0, ramp(along)) - np.where(prv, 0.0, ramp(-along)))
    t_across = max_tilt * across
    # tilt vector in image axes (x right, rows down), then to normal axes (y up)
    tx = np.where(up, t_across, t_along)
    trow = np.where(up, t_along, t_across)
    gx, gy = np.tan(tx), -np.tan(trow)
    n = np.stack([gx, gy, np.ones_like(gx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    per_thread = rng.uniform(-0.05, 0.05, (2, max(wi.max(), pj.max()) + 2))
    alpha = (0.7 + 0.3 * (1 - across**2)) * (1 + np.where(up, per_thread[0][wi], per_thread[1][pj]))
    fb = _smooth_field(rng, height, width, 4)
    fm = _smooth_field(rng, height, width, 4)
    extra = {}
    if reflection == "anisotropic":
        beta = np.where(up, warp_sheen[0], weft_sheen[0]) * (1 + 0.2 * fb)
        mu = np.where(up, warp_sheen[1], weft_sheen[1]) * (1 + 0.15 * fm)
        elong = np.where(up, warp_sheen[2], weft_sheen[2]) * np.ones((height, width))
        # thread axes in normal axes (y up): warp down the image, weft across (sign free, mod π)
        axis = np.where(up[..., None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
        extra = dict(elongation=elong, fibre_angle=fibre_angles(n, axis), reflection="anisotropic")
    else:
        beta = np.where(up, warp[0], weft[0]) * (1 + 0.2 * fb)
        mu = np.where(up, warp[1], weft[1]) * (1 + 0.15 * fm)
    return WovenSample(
        thread=thread,
        alpha=alpha.astype(np.float64),
        specular=beta,
        roughness=mu,
        refractive_index=np.full((height, width), float(refractive_index)),
        normals=n,
        dyes=dyes,
        dye_names=tuple(dye_names),
        **extra,
    )


def fibre_angles(normals: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle ψ ∈ [0, π) ``(...)`` of the direction `axis` ``(..., 3)`` projected into the
    tangent plane of unit `normals` ``(..., 3)``, from the reference tangent of
    :mod:`silkjax.models` (the x axis projected into that plane; ``b = n × t``)."""
    from silkjax.models._base import tangent_basis

    n = np.asarray(normals, np.float64)
    t, b = (np.asarray(x, np.float64) for x in tangent_basis(jnp.asarray(n)))
    a = np.asarray(axis, np.float64)
    a = a - np.sum(a * n, axis=-1, keepdims=True) * n
    return np.mod(np.arctan2(np.sum(a * b, -1), np.sum(a * t, -1)), np.pi)


def render_bands(
    sample: WovenSample,
    diffuse_bands: np.ndarray,
    light: np.ndarray,
    view: np.ndarray,
    *,
    distribution: str = "gaussian",
) -> np.ndarray:
    """White-normalised band values ``(H, W, B)`` of the sample lit from `light` and seen from
    `view` (unit vectors ``(3,)``, distant light and camera), with `diffuse_bands` ``(H, W, B)``
    from :meth:`WovenSample.diffuse_bands`. The highlight is neutral (same β in every band).
    An ``"anisotropic"`` sample is rendered with the anisotropic model's own ``evaluate``
    (:mod:`silkjax.models.anisotropic`)."""
    if sample.reflection == "anisotropic":
        theta = np.stack([sample.roughness, sample.elongation, sample.fibre_angle], axis=-1)
        T = np.asarray(
            _anisotropic_terms(
                jnp.asarray(sample.normals, jnp.float32).reshape(-1, 3),
                jnp.asarray(theta, jnp.float32).reshape(-1, 3),
                jnp.asarray(light, jnp.float32),
                jnp.asarray(view, jnp.float32),
            ),
            np.float64,
        ).reshape(sample.normals.shape[:-1] + (2,))
        return diffuse_bands * T[..., :1] + (sample.specular * T[..., 1])[..., None]
    g = geometry(jnp.asarray(sample.normals), jnp.asarray(light), jnp.asarray(view))
    rho = band_reflectance(
        g,
        jnp.asarray(diffuse_bands),
        jnp.asarray(sample.specular)[..., None],
        jnp.asarray(sample.roughness),
        jnp.asarray(sample.refractive_index),
        distribution=distribution,
    )
    return np.asarray(rho, np.float64)


@jax.jit
def _anisotropic_terms(n, theta, light, view):
    """The anisotropic model's terms ``(P, 2)`` of pixels ``n (P, 3)``, ``theta (P, 3)``."""
    from silkjax.models import MODELS, make_frame

    m = MODELS["anisotropic"]
    return jax.vmap(lambda n_, t_: m.evaluate(t_, make_frame(n_, light[None], view[None]))[0])(
        n, theta
    )


def mirror_ball(
    height: int,
    width: int,
    light: np.ndarray,
    *,
    radius: float | None = None,
    source_radius: float = 0.03,
    peak: float = 4.0,
    floor: float = 0.03,
) -> tuple[np.ndarray, np.ndarray]:
    """An image of a mirrored ball under a small distant light, seen from ``+z`` (orthographic).

    The ball (radius `radius` px, default 0.4·min(H, W), centred) reflects the light where its
    normal bisects `light` and the view: the highlight is a Gaussian spot of angular radius
    `source_radius` (radians) and height `peak` (saturates the sensor, as real ones do) on a dim
    `floor` reflection of the room. Each pixel is the mean over its area (``s × s`` sub-pixels,
    ``s`` such that the reflected direction moves by at most about half the spot's radius from
    one sub-pixel to the next), as a camera's pixel integrates: on a small ball the spot is
    smaller than a pixel, and sampling pixel centres would miss it.

    **Returns:** ``(image (H, W), mask (H, W) bool; a pixel is on the ball when its centre
    is)``.
    """
    r = radius or 0.4 * min(height, width)
    cy, cx = (height - 1) / 2, (width - 1) / 2
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    L = np.asarray(light, float)

    def shade(dx: float, dy: float) -> np.ndarray:
        nx, ny = (xs + dx - cx) / r, -(ys + dy - cy) / r
        s = nx * nx + ny * ny
        nz = np.sqrt(np.clip(1 - s, 0, 1))
        # reflection of the view v = +z about n: R = 2 nz n − v
        cosang = np.clip(2 * nz * (nx * L[0] + ny * L[1] + nz * L[2]) - L[2], -1, 1)
        ang = np.arccos(cosang)
        return np.where(s <= 1.0, floor + peak * np.exp(-((ang / source_radius) ** 2)), 0.01)

    # the reflected direction turns by about 2 / r rad per pixel near the centre
    sub = int(min(16, max(1, math.ceil(4.0 / (r * source_radius)))))
    offsets = (np.arange(sub) + 0.5) / sub - 0.5
    img = np.zeros((height, width))
    for dy in offsets:
        for dx in offsets:
            img += shade(dx, dy)
    mask = ((xs - cx) / r) ** 2 + ((ys - cy) / r) ** 2 <= 1.0
    return img / sub**2, mask


def chart_image(
    height: int,
    width: int,
    patch_bands: np.ndarray,
    rows: int,
    cols: int,
    *,
    background: float = 0.05,
    gap: float = 0.15,
) -> tuple[np.ndarray, np.ndarray]:
    """A matte colour chart: `patch_bands` ``(rows·cols, B)`` (white-normalised, row-major)
    drawn as square-ish patches on a grey `background`, filling the central 80 % × 70 % of the
    frame, with gaps of `gap` of a cell between patches.

    **Returns:** ``(image (H, W, B), corners (4, 2))`` with the grid's outer corners ``(x, y)``
    top-left, top-right, bottom-right, bottom-left (the convention of
    :func:`silkjax.chart.extract_patches`).
    """
    pb = np.asarray(patch_bands, np.float64)
    B = pb.shape[1]
    x0, x1 = 0.1 * width, 0.9 * width
    y0, y1 = 0.15 * height, 0.85 * height
    ys, xs = np.mgrid[0:height, 0:width]
    cu = (xs + 0.5 - x0) / (x1 - x0) * cols
    cv = (ys + 0.5 - y0) / (y1 - y0) * rows
    col, row = np.floor(cu).astype(int), np.floor(cv).astype(int)
    inside = (
        (col >= 0)
        & (col < cols)
        & (row >= 0)
        & (row < rows)
        & (np.abs(cu - col - 0.5) <= 0.5 - gap / 2)
        & (np.abs(cv - row - 0.5) <= 0.5 - gap / 2)
    )
    img = np.full((height, width, B), background)
    k = np.clip(row, 0, rows - 1) * cols + np.clip(col, 0, cols - 1)
    img[inside] = pb[k[inside]]
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) - 0.5
    return img, corners


def highlight_observed(
    normals: np.ndarray,
    roughness: np.ndarray,
    lights: np.ndarray,
    views: np.ndarray,
    *,
    usable: np.ndarray | None = None,
    grazing: float = 0.05,
    level: float = 0.5,
) -> np.ndarray:
    """Pixels whose specular peak was sampled: some usable configuration sees the Gaussian
    facet distribution at ``D ≥ level`` (``φ ≤ μ √(ln 1/level)``) with light and view above
    `grazing`. The criterion behind "β and μ recovered on pixels whose highlights were observed".

    **Arguments:** `normals` ``(P, 3)``; `roughness` ``(P,)``; `lights`, `views` ``(J, 3)``;
    `usable` optional ``(P, J)`` bool (e.g. not saturated).

    **Returns:** ``(P,)`` bool.
    """
    g = geometry(
        jnp.asarray(normals)[:, None, :], jnp.asarray(lights)[None], jnp.asarray(views)[None]
    )
    phi = np.asarray(g.phi)
    ok = np.array(g.lit(grazing))
    if usable is not None:
        ok &= np.asarray(usable, bool)
    lim = np.asarray(roughness)[:, None] * np.sqrt(np.log(1.0 / level))
    return np.any(ok & (phi <= lim), axis=1)
