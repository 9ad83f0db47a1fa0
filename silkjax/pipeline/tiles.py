"""The fit stage's tile kernel: correction, normals, Torrance–Sparrow fit and spectra for a band
of rows."""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from silkjax.pipeline.errors import PipelineError
from silkjax.pipeline.normals import ps_kernel, ps_normals
from silkjax.pipeline.reflection import fit_tile_models, uses_family
from silkjax.pipeline.settings import FitSettings, resolve_solver

BOUNDS = {"beta": (0.0, 1e3), "mu": (1e-3, 1.5), "diffuse": (-0.02, 1.5), "n": (1.0, 4.0)}
"""Physical limits of the fitted parameters: specular weight β, roughness μ (radians for the
Gaussian distribution, slope RMS for Beckmann/GGX), diffuse band values d (reflectance factors)
and refractive index n. A converged pixel outside them is not valid (:data:`OUT_OF_BOUNDS`); the
maps hold every pixel's parameters clipped to them (:func:`clip_to_bounds`)."""
OUT_OF_BOUNDS = 4
"""Result code of a pixel whose fit converged outside :data:`BOUNDS` (after the codes of
:class:`silkjax.fit.RESULTS`)."""
OUT_OF_BOUNDS_MESSAGE = (
    "converged outside the physical bounds (beta 0..1e3, mu 1e-3..1.5, diffuse -0.02..1.5, "
    "n 1..4): an unobserved highlight, a bad frame or a wrong exposure_s; not valid"
)


def in_bounds(diffuse, beta, mu, n, result) -> np.ndarray:
    """Pixels ``(P,)`` whose parameters lie within :data:`BOUNDS` (μ is not checked where the fit
    saw no highlight: it is undetermined there and β ≈ 0)."""
    from silkjax.fit import RESULTS

    def within(a, key):
        lo, hi = BOUNDS[key]
        a = np.asarray(a).reshape(len(result), -1)
        return np.all(np.isfinite(a) & (a >= lo) & (a <= hi), axis=1)

    mu_ok = within(mu, "mu") | (np.asarray(result) == RESULTS.no_highlight)
    return within(diffuse, "diffuse") & within(beta, "beta") & mu_ok & within(n, "n")


def clip_to_bounds(a, key: str) -> np.ndarray:
    """`a` clipped to ``BOUNDS[key]``, non-finite values replaced by the bound they lie
    towards (NaN by the lower one). The maps keep every pixel within :data:`BOUNDS`: a failed
    pixel's raw parameters (β up to ~1e19 where a fit ran off an unobserved highlight) would
    wreck tools that read the maps without ``valid.exr``, whose ``result`` says why the pixel
    is not valid. Pixels within the bounds are unchanged."""
    lo, hi = BOUNDS[key]
    a = np.asarray(a)
    return np.clip(np.nan_to_num(a, nan=lo, posinf=hi, neginf=lo), lo, hi).astype(a.dtype)


@dataclass
class FitContext:
    """What every tile of a run shares.

    **Fields:** `tile_pixels` (padded pixels a tile, fixed: one compiled program), `shift` the comb
    shots are translated by ``(2,)`` (None: not aligned), the sample view `geometries`, light and view directions `L`, `V`
    ``(J, 3)``, the photometric-stereo `lights` ``(K, 3)``, the spectral `calibration`, the
    `illuminant` spectrum ``(W,)`` and `cmfs` ``(W, 3)``, the report's `sample_pixels`
    (row, column) and the `settings`; `scratch` holds the buffers :func:`load_tile` reuses from
    one tile to the next (filled by the run's tiles, not part of its inputs).
    """

    tile_pixels: int
    shift: np.ndarray | None
    geometries: list
    L: np.ndarray
    V: np.ndarray
    lights: np.ndarray
    calibration: object
    illuminant: object
    cmfs: object
    sample_pixels: list[tuple[int, int]]
    settings: FitSettings
    scratch: dict = field(default_factory=dict, repr=False, compare=False)


@dataclass
class TileInput:
    """What :func:`load_tile` read for rows ``y0:y1`` (padded to the run's tile size
    ``P_pad``): sample observations `y` and their weights `w` ``(P_pad, J, B)``,
    photometric-stereo observations `Y` ``(P_pad, K, 3)`` and usable masks `Wt` ``(P_pad, K)``
    (``None`` unless the normals are photometric), or given `normals` ``(P_pad, 3)``."""

    y0: int
    y1: int
    y: np.ndarray
    w: np.ndarray
    Y: np.ndarray | None
    Wt: np.ndarray | None
    normals: np.ndarray | None


def load_tile(cap, reader, ctx: FitContext, y0: int, y1: int, settings: FitSettings) -> TileInput:
    """Read and correct the rows ``y0:y1`` of every frame the fit uses (dark, white, exposure;
    the comb shot translated with ``align``). Only I/O and one compiled program per run
    (:func:`_tile_program`): :func:`fit_capture` runs it in a reader thread, one tile ahead of
    the fit. A reader other than :class:`~silkjax.pipeline.frames.FrameReader` (the rectified
    frames of a perspective capture) is read frame by frame (:func:`load_tile_frames`)."""
    from silkjax.pipeline.frames import FrameReader

    if not isinstance(reader, FrameReader):
        return load_tile_frames(cap, reader, ctx, y0, y1, settings)
    H, W = cap.height, cap.width
    P_pad = ctx.tile_pixels
    rows = P_pad // W
    lay, frames, dark_frames = _layout(cap, ctx)
    r0 = y0 - lay.halo
    RH = rows + 2 * lay.halo
    a, b = max(0, r0), min(H, r0 + RH)

    def put(dst, px):  # rows a:b of the window r0:r0+RH; edge rows repeated beyond the image
        dst[a - r0 : b - r0] = px
        dst[: a - r0] = px[:1]
        dst[b - r0 :] = px[-1:]

    shapes = ((len(frames), RH, W, 3), (len(dark_frames), RH, W, 3))
    # the raw rows go into buffers kept from the last tile (a fresh ~60 MB array a tile costs its
    # page faults and the kernel's zeroing of every page), aligned so that the compiled program
    # reads them in place instead of copying them; a second reader at once gets its own
    bufs = ctx.scratch.pop("raw", None)
    if bufs is None or tuple(x.shape for x in bufs) != shapes:
        bufs = tuple(_aligned_empty(sh) for sh in shapes)
    R, D = bufs
    try:
        with ThreadPoolExecutor(READ_THREADS) as pool:  # decoding releases the GIL
            list(pool.map(lambda k: put(R[k], reader.raw(frames[k], a, b)), range(len(frames))))
        for k, f in enumerate(dark_frames):
            put(D[k], reader.dark(f, a, b))
        y, w, Y, Wt = _run_tile_program(
            R,
            D,
            np.asarray([f.exposure_s for f in frames], np.float32),
            np.asarray([math.cos(math.radians(f.theta_l)) for f in frames], np.float32),
            np.float32(cap.white_reflectance),
            np.float32(cap.saturation),
            np.int32((y1 - y0) * W),
            None if ctx.shift is None else np.asarray(-ctx.shift, np.float32),
            lay,
        )
    finally:
        ctx.scratch["raw"] = bufs
    y, w = np.asarray(y), np.asarray(w)
    N = None
    if cap.normals == "photometric":
        Y, Wt = np.asarray(Y), np.asarray(Wt)
    else:
        Y = Wt = None
        N = None if cap.normals == "flat" else _given_normals(cap, y0, y1, P_pad)
    return TileInput(y0, y1, y, w, Y, Wt, N)


@dataclass(frozen=True)
class _Layout:
    """The fixed structure of a run's tile program (:func:`_tile_program`; hashable: one
    compile per run).

    **Fields:** `J` views, `S` shots, `K` photometric-stereo frames (after the ``J · S`` sample
    frames, view-major, in the stacked raw frames), `whites` per shot the indices of its white
    frames, `dark_of` and `shot_of` per frame the index of its dark (averaged group) and shot,
    `comb` the indices of the comb shots (translated when shifted), `halo` rows read above and
    below the tile (the translation's reach) and the tile's `rows` and `width`."""

    J: int
    S: int
    K: int
    whites: tuple[tuple[int, ...], ...]
    dark_of: tuple[int, ...]
    shot_of: tuple[int, ...]
    comb: tuple[int, ...]
    halo: int
    rows: int
    width: int


def _layout(cap, ctx: FitContext) -> tuple[_Layout, list, list]:
    """The :class:`_Layout` of `cap`'s tiles, the frames stacked for a tile (the sample views'
    shots, the photometric-stereo frames, the white frames) and one frame per dark group (its
    shot and exposure: :meth:`~silkjax.pipeline.frames.FrameReader.dark` averages the group)."""
    geoms, shots = ctx.geometries, list(cap.shots)
    frames = [g[s] for g in geoms for s in shots]
    ps = cap.of("ps", "open") if cap.normals == "photometric" else []
    frames += ps
    whites = []
    for s in shots:
        ws = cap.of("white", s)
        whites.append(tuple(range(len(frames), len(frames) + len(ws))))
        frames += ws
    groups: dict[tuple, int] = {}
    dark_frames, dark_of = [], []
    for f in frames:
        key = (f.shot, round(f.exposure_s, 9))
        if key not in groups:
            groups[key] = len(dark_frames)
            dark_frames.append(f)
        dark_of.append(groups[key])
    shift = ctx.shift
    halo = int(math.ceil(abs(shift).max())) + 1 if shift is not None else 0
    comb = tuple(j * len(shots) + shots.index("comb") for j in range(len(geoms))) if shift is not None and "comb" in shots else ()  # fmt: skip
    lay = _Layout(
        J=len(geoms),
        S=len(shots),
        K=len(ps),
        whites=tuple(whites),
        dark_of=tuple(dark_of),
        shot_of=tuple(shots.index(f.shot) for f in frames),
        comb=comb,
        halo=halo,
        rows=ctx.tile_pixels // cap.width,
        width=cap.width,
    )
    return lay, frames, dark_frames


def _correct_tile(R, D, exposure, cos_l, white_reflectance, saturation, n_px, shift, lay):
    """A tile's correction in one program: the white level of each shot (mean over its white
    frames of ``(white − dark) / (t · cos θl · r_white)``, 0 where any is saturated or not
    positive), every frame's reflectance factors and usable mask
    (:func:`silkjax.preprocess.correct`), the comb shots translated by `shift` (bilinear, a
    pixel usable where its interpolation weights all come from usable ones), and the layout the
    fit takes.

    **Arguments:** raw frames `R` ``(F, RH, W, 3)`` (the tile's rows and `lay.halo` rows above
    and below, edge rows repeated beyond the image) in :func:`_layout`'s order, dark means `D`
    ``(G, RH, W, 3)``, per frame `exposure` (s) and `cos_l` ``(F,)``, the white's reflectance,
    the saturation level, the tile's real pixels `n_px` (the rest are padding: zero), `shift`
    ``(2,)`` or ``None`` and the :class:`_Layout` `lay`.

    **Returns:** ``y``, ``w`` ``(P_pad, J, B)`` (B = 3 · S, shot-major), ``Y`` ``(P_pad, K,
    3)``, ``Wt`` ``(P_pad, K)``.
    """
    import jax
    import jax.numpy as jnp

    from silkjax import preprocess

    levels = []
    for ws in lay.whites:
        lv = jnp.stack(
            [
                jnp.where(
                    R[i] >= saturation,
                    0.0,
                    preprocess.white_level(R[i], D[lay.dark_of[i]], exposure[i], cos_l[i], white_reflectance),
                )
                for i in ws
            ]
        )  # fmt: skip
        levels.append(jnp.where(jnp.all(lv > 0, axis=0), lv.mean(axis=0), 0.0))
    level = jnp.stack(levels)
    n = lay.J * lay.S + lay.K
    v, ok = preprocess.correct(
        R[:n],
        D[np.asarray(lay.dark_of[:n])],
        exposure[:n, None, None, None],
        level[np.asarray(lay.shot_of[:n])],
        saturation,
    )
    if shift is not None and lay.comb:
        c = np.asarray(lay.comb)
        move = jax.vmap(lambda im: preprocess.translate(im, shift))
        v = v.at[c].set(move(v[c]))
        ok = ok.at[c].set(move(ok[c].astype(v.dtype)) > 0.999)
    h, P = lay.halo, lay.rows * lay.width
    v = v[:, h : h + lay.rows].reshape(n, P, 3)
    ok = ok[:, h : h + lay.rows].reshape(n, P, 3)
    real = (jnp.arange(P) < n_px)[:, None, None]
    JS = lay.J * lay.S
    to_fit = lambda a: a[:JS].reshape(lay.J, lay.S, P, 3).transpose(2, 0, 1, 3).reshape(P, lay.J, 3 * lay.S)  # noqa: E731 # fmt: skip
    y = jnp.where(real, to_fit(v), 0.0)
    w = jnp.where(real, to_fit(ok), False).astype(v.dtype)
    Y = jnp.where(real, v[JS:].transpose(1, 0, 2), 0.0)
    Wt = jnp.where(real[:, :, 0], ok[JS:].all(axis=2).T, False).astype(v.dtype)
    return y, w, Y, Wt


@functools.cache
def _tile_program():
    """:func:`_correct_tile` compiled (the layout static)."""
    import jax

    return jax.jit(_correct_tile, static_argnames=("lay",))


ALIGN = 64
"""Byte alignment of :func:`load_tile`'s raw buffers (what JAX's CPU client needs to read a
NumPy array in place)."""


def _aligned_empty(shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
    """An uninitialised C-contiguous array whose data start at a multiple of :data:`ALIGN`
    bytes."""
    n = math.prod(shape) * np.dtype(dtype).itemsize
    raw = np.empty(n + ALIGN, np.uint8)
    off = -raw.ctypes.data % ALIGN
    return raw[off : off + n].view(dtype).reshape(shape)


def _run_tile_program(R, D, *args):
    """:func:`_tile_program` on the raw rows `R` and darks `D` read in place (no copy into
    JAX's buffers: they are aliased, so they must not change until this returns), finished:
    returns ``(y, w, Y, Wt)`` as NumPy arrays, none of which shares memory with `R` or `D`."""
    import jax

    Rj, Dj = (jax.device_put(a, may_alias=True) for a in (R, D))
    out = jax.block_until_ready(_tile_program()(Rj, Dj, *args))
    del Rj, Dj
    return tuple(np.asarray(o) for o in out)


def _given_normals(cap, y0: int, y1: int, P_pad: int) -> np.ndarray:
    """Rows ``y0:y1`` of the dataset's normal map ``(P_pad, 3)`` (+z in the padding)."""
    from silkjax.io.images import read_image

    W = cap.width
    P = (y1 - y0) * W
    N = np.tile(np.array([0, 0, 1], np.float32), (P_pad, 1))
    n = read_image(cap.normals, rows=(y0, y1), channels=("N.x", "N.y", "N.z")).reshape(P, 3)
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(np.abs(nn - 1) > 1e-2):
        bad = np.flatnonzero(~np.isfinite(nn[:, 0]) | (np.abs(nn[:, 0] - 1) > 1e-2))[0]
        raise PipelineError(
            f"{cap.normals}: not a unit normal at row {y0 + bad // W}, column {bad % W}"
        )
    N[:P] = n / nn
    return N


def load_tile_frames(
    cap, reader, ctx: FitContext, y0: int, y1: int, settings: FitSettings
) -> TileInput:
    """:func:`load_tile` frame by frame through ``reader.corrected`` and ``reader.white_level``
    (any reader with that interface: the rectified frames)."""
    import jax.numpy as jnp

    from silkjax import preprocess

    H, W = cap.height, cap.width
    P_pad = ctx.tile_pixels
    shift = ctx.shift
    halo = int(math.ceil(abs(shift).max())) + 1 if shift is not None else 0
    r0, r1 = max(0, y0 - halo), min(H, y1 + halo)
    inner = slice(y0 - r0, y0 - r0 + (y1 - y0))
    P = (y1 - y0) * W
    levels = {s: reader.white_level(s, r0, r1) for s in cap.shots}
    geoms = ctx.geometries
    J, B = len(geoms), len(cap.bands)
    y = np.zeros((P_pad, J, B), np.float32)
    w = np.zeros((P_pad, J, B), np.float32)
    for j, g in enumerate(geoms):
        for si, s in enumerate(cap.shots):
            v, ok = reader.corrected(g[s], r0, r1, levels[s])
            if s == "comb" and shift is not None:
                v = np.asarray(preprocess.translate(jnp.asarray(v), jnp.asarray(-shift)))
                ok = (
                    np.asarray(
                        preprocess.translate(jnp.asarray(ok, jnp.float32), jnp.asarray(-shift))
                    )
                    > 0.999
                )
            y[:P, j, 3 * si : 3 * si + 3] = v[inner].reshape(P, 3)
            w[:P, j, 3 * si : 3 * si + 3] = ok[inner].reshape(P, 3)
    Y = Wt = N = None
    if cap.normals == "photometric":
        ps = cap.of("ps", "open")
        Y = np.zeros((P_pad, len(ps), 3), np.float32)
        Wt = np.zeros((P_pad, len(ps)), np.float32)
        for k, f in enumerate(ps):
            v, ok = reader.corrected(f, y0, y1, levels["open"][inner])
            Y[:P, k] = v.reshape(P, 3)
            Wt[:P, k] = ok.all(axis=2).reshape(P)
    elif cap.normals != "flat":
        N = _given_normals(cap, y0, y1, P_pad)
    return TileInput(y0, y1, y, w, Y, Wt, N)


def _spectra(cal, d, illuminant, cmfs):
    """Basis coefficients ``(P, N)`` and CIE Y ``(P,)`` of the diffuse band values `d`
    ``(P, B)``: one compiled program (:func:`_spectra_jit`)."""
    import jax.numpy as jnp

    from silkjax import spectral
    from silkjax.colorimetry import spectra_to_xyz

    coef = spectral.features(d, cal.degree) @ cal.weights.astype(jnp.float32)
    S = spectral.estimate(cal, d)
    return coef, spectra_to_xyz(S, illuminant, cmfs)[..., 1]


@functools.cache
def _spectra_jit():
    import equinox as eqx

    return eqx.filter_jit(_spectra)


def solve_tile(cap, ctx: FitContext, inp: TileInput, settings: FitSettings) -> dict:
    """Normals, the Torrance–Sparrow fit, the bounds check and spectra of a loaded tile; returns
    flat per-pixel arrays (NumPy) of its ``(y1 − y0) · W`` pixels."""
    import jax.numpy as jnp

    from silkjax import fit

    W = cap.width
    P_pad = ctx.tile_pixels
    y0, y1, y, w = inp.y0, inp.y1, inp.y, inp.w
    P = (y1 - y0) * W
    fit_n = (
        cap.fit_refractive_index
        if settings.fit_refractive_index is None
        else settings.fit_refractive_index
    )
    ps_valid = np.ones(P_pad, bool)
    albedo = np.zeros(P_pad, np.float32)
    confidence = None  # photometric-stereo confidence: the refine prior's per-pixel weight
    if inp.Y is not None:
        N, ps_valid, albedo, confidence = ps_normals(
            inp.Y,
            inp.Wt,
            ctx.lights,
            settings.ps_method,
            return_confidence=True,
            # the native robust solve where the run's --solver allows a native kernel
            kernel=ps_kernel(settings.ps_method, settings.solver)[0],
        )
    elif inp.normals is not None:
        N = inp.normals
    else:
        N = np.tile(np.array([0, 0, 1], np.float32), (P_pad, 1))
    if uses_family(settings):  # --model NAME|auto or --normals refine: silkjax.models
        r = fit_tile_models(y, w, ctx.L, ctx.V, N, settings, cap.refractive_index, confidence)
        N = r.normals
    else:
        r = fit.fit_torrance_sparrow(
            y,
            ctx.L,
            ctx.V,
            N,
            weights=w,
            refractive_index=cap.refractive_index,
            fit_refractive_index=fit_n,
            distribution=settings.distribution,
            specular=settings.specular,
            method=resolve_solver(settings, fit_n)[0].solver,  # fit_capture resolved "auto"
            max_steps=settings.max_steps,
            chunk_size=P_pad,
        )
    valid = ps_valid & np.asarray(r.converged)
    result = np.asarray(r.result)
    ok = in_bounds(r.diffuse, r.specular, r.roughness, r.refractive_index, result)
    result = np.where(valid & ~ok, OUT_OF_BOUNDS, result).astype(result.dtype)
    valid = valid & ok
    diffuse, beta, mu, n = (
        clip_to_bounds(a, key)
        for a, key in (
            (r.diffuse, "diffuse"),
            (r.specular, "beta"),
            (r.roughness, "mu"),
            (r.refractive_index, "n"),
        )
    )
    d = jnp.asarray(diffuse, jnp.float32)
    coef, alpha = (
        np.asarray(a) for a in _spectra_jit()(ctx.calibration, d, ctx.illuminant, ctx.cmfs)
    )
    out = {
        "diffuse": diffuse,
        "coefficients": coef,
        "alpha": alpha,
        "beta": beta,
        "mu": mu,
        "n": n,
        "diffuse_std": r.diffuse_std,
        "beta_std": r.specular_std,
        "mu_std": r.roughness_std,
        "n_std": r.refractive_index_std,
        "rms": r.rms,
        "result": result,
        "num_used": r.num_used,
        "valid": valid,
        "normals": N,
        "ps_valid": ps_valid,
        "albedo": albedo,
        **getattr(r, "extra", {}),
    }
    out = {k: np.asarray(v)[:P] for k, v in out.items()}
    # observations of the report's sample pixels that fall in this tile
    picks = [(i, yy, xx) for i, (yy, xx) in enumerate(ctx.sample_pixels) if y0 <= yy < y1]
    for i, yy, xx in picks:
        p = (yy - y0) * W + xx
        out[f"obs{i}_y"], out[f"obs{i}_w"] = y[p], w[p]
    return out


def fit_tile(cap, reader, ctx: FitContext, y0: int, y1: int, settings: FitSettings) -> dict:
    """Fit the rows ``y0:y1``: :func:`load_tile` then :func:`solve_tile`."""
    return solve_tile(cap, ctx, load_tile(cap, reader, ctx, y0, y1, settings), settings)


READ_THREADS = 2
"""Frames :func:`load_tile` decodes at once (threads of the reader thread: with a fast fit
kernel, decoding one frame after the other is what the fit stage waits for)."""

PREFETCH_TILES = 2
"""Tiles the fit stage's reader thread loads ahead of the one being fitted (one more tile's
observations in memory, ~100 MB at 24 views: a tile that reads slower than the others, or a
burst of other load on the reader's cores, is absorbed instead of stalling the fit)."""

TILE_MEMORY = 512 * 2**20
"""Bytes a tile may take in the fit (observations, weights and the solver's Jacobians)."""


def tile_rows_for(
    width: int, height: int, views: int, bands: int, budget: int = TILE_MEMORY
) -> int:
    """Rows per tile so that a tile's fit stays within `budget` bytes: about
    ``views · bands · 4 · 12`` bytes a pixel (observations and weights, the Jacobian and its
    normal equations over the ~8 parameters), between 4096 and 262144 pixels a tile."""
    per_px = views * bands * 4 * 12
    px = min(262144, max(4096, budget // max(per_px, 1)))
    return max(1, min(height, px // width))
