"""The maps stage: the fitted tiles streamed into EXR maps, ``basis.csv``, ``maps.json``, and the
run's summary."""

from __future__ import annotations

import json
import math
import os
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass

import numpy as np

from silkjax.io.images import RowWriter
from silkjax.pipeline import reflection as _reflection

NORMAL_AXES = "x right, y up, z out of the sample (towards a camera on its normal)"
PREVIEW_MAX = 1024
MAP_THREADS = 2
"""Map files written at once (each tile's rows of the EXR maps, in threads)."""
UNCOMPRESSED = frozenset(
    {
        "diffuse.exr",
        "diffuse_bands.exr",
        "spectra.exr",
        "alpha.exr",
        "beta.exr",
        "mu.exr",
        "normals.exr",
        "rms.exr",
    }
)
"""Maps written without compression: per-pixel fitted floats whose noisy low mantissa bits
leave OpenEXR's zip (lossless) 0.3-6 % of the bytes to save at 5-30x the CPU time of writing
them uncompressed (benchmarks/README.md, bench_pipeline, 2026-12-16 night); so is n.exr when
the refractive index is fitted. The rule: zip where it saves >= 10 % of the bytes, else none."""
ZIP_LEVEL = {"std.exr": "zip:1"}
"""Maps kept in zip at a zlib level other than OpenEXR's default (4): std.exr's level 1 takes
16 % less CPU for 0.4 % more bytes; on the near-constant maps (valid.exr, a fixed n.exr) level
1 is slower than the default."""


def map_compression(name: str, fit_n: bool) -> str:
    """The OpenEXR compression of output map `name` (:data:`UNCOMPRESSED`, :data:`ZIP_LEVEL`;
    `fit_n`: whether the refractive index is fitted, making n.exr noisy). Lossless either
    way: the values read back are the same bits."""
    if name in UNCOMPRESSED or (name == "n.exr" and fit_n):
        return "none"
    return ZIP_LEVEL.get(name, "zip")


SAMPLES_MAX = 1_000_000
"""Valid pixels kept (a uniform sample over the tiles) for the summary medians and histograms."""
RESULT_NAMES = (
    "successful",
    "max_steps_reached",
    "too_few_observations",
    "no_highlight",
    "out_of_bounds",
)
"""Names of the result codes in valid.exr: silkjax.fit.RESULTS, then the pipeline's
:data:`silkjax.pipeline.tiles.OUT_OF_BOUNDS`."""


def result_message(code: int) -> str:
    """What result `code` of valid.exr means and what to do."""
    from silkjax.fit import RESULTS
    from silkjax.pipeline.tiles import OUT_OF_BOUNDS, OUT_OF_BOUNDS_MESSAGE

    return OUT_OF_BOUNDS_MESSAGE if code == OUT_OF_BOUNDS else RESULTS.message(code)


def _map_files(cap, cal, settings) -> dict[str, tuple[tuple[str, ...], str]]:
    """Each output map: channel names and what it holds."""
    beta = ("beta",) if settings.specular == "shared" else tuple(f"beta.{b}" for b in cap.bands)
    files = {
        "diffuse.exr": (
            tuple(f"c{i}" for i in range(cal.n_basis)),
            "diffuse spectral reflectance alpha*S as coefficients of the basis in basis.csv: "
            "S(lambda) = mean + sum_i c_i basis_i",
        ),
        "diffuse_bands.exr": (
            tuple(cap.bands),
            "fitted diffuse band values d_b (reflectance factors)",
        ),
        "alpha.exr": (
            ("alpha",),
            "diffuse weight: CIE Y of alpha*S under the dataset's illuminant",
        ),
        "beta.exr": (beta, "specular weight beta"),
        "mu.exr": (("mu",), f"roughness mu ({settings.distribution} facet distribution)"),
        "n.exr": (("n",), "refractive index (fitted or the dataset's fixed value)"),
        "normals.exr": (("N.x", "N.y", "N.z"), f"unit normals, {NORMAL_AXES}"),
        "rms.exr": (("rms",), "RMS residual of the fit (reflectance factor)"),
        "valid.exr": (
            ("valid", "result"),
            "valid 1/0; result code of silkjax.fit.RESULTS, 4 = outside the physical bounds",
        ),
        "std.exr": (
            tuple(f"diffuse.{b}" for b in cap.bands)
            + tuple(f"std.{c}" for c in beta)
            + ("mu", "n"),
            "standard errors of the fitted parameters",
        ),
    }
    if settings.full_spectra:
        from silkjax.colorimetry import WAVELENGTHS

        files["spectra.exr"] = (
            tuple(f"S{int(w)}" for w in WAVELENGTHS),
            "diffuse spectral reflectance alpha*S at 400..700 nm, 5 nm",
        )
    files.update(_reflection.map_files(cap, settings))  # --model / --normals refine maps
    return files


def _tile_channels(name: str, t: dict, cal) -> np.ndarray:
    P = t["alpha"].shape[0]
    col = lambda a: np.asarray(a, np.float32).reshape(P, -1)
    if name in _reflection.MAP_NAMES:
        return _reflection.tile_channels(name, t)
    if name == "diffuse.exr":
        return col(t["coefficients"])
    if name == "diffuse_bands.exr":
        return col(t["diffuse"])
    if name == "spectra.exr":
        c = col(t["coefficients"])
        return np.asarray(cal.mean, np.float32) + c @ np.asarray(cal.basis, np.float32).T
    if name == "valid.exr":
        return np.concatenate([col(t["valid"]), col(t["result"])], axis=1)
    if name == "std.exr":
        big = np.finfo(np.float32).max
        parts = [col(t["diffuse_std"]), col(t["beta_std"]), col(t["mu_std"]), col(t["n_std"])]
        return np.minimum(np.concatenate(parts, axis=1), big)
    key = {
        "alpha.exr": "alpha",
        "beta.exr": "beta",
        "mu.exr": "mu",
        "n.exr": "n",
        "normals.exr": "normals",
        "rms.exr": "rms",
    }[name]
    return col(t[key])


def _load_tile(tiles_dir: str, i: int) -> dict[str, np.ndarray]:
    """Tile `i`'s arrays (its run key left out). A damaged tile (a bad checksum, a truncated
    member) is removed and named: the run stops, and run again it fits that tile again."""
    import zipfile

    from silkjax.pipeline.errors import PipelineError

    path = os.path.join(tiles_dir, f"tile_{i:05d}.npz")
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files if not k.startswith("_")}
    except (ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        os.unlink(path)
        raise PipelineError(
            f"{path}: damaged ({type(e).__name__}: {e}); it is removed: run the same command "
            "again to fit that tile again"
        ) from None


def _write_tile_rows(wr, channels, name, t, cal, h, W) -> None:
    """A tile's rows of one map: its channels from the tile's arrays, appended to writer `wr`."""
    wr.write_rows(channels(name, t, cal).reshape(h, W, -1))


@dataclass
class MapsResult:
    """What :func:`write_maps` keeps for the summary and the report.

    **Fields:** `preview` (each map decimated by `step` to at most PREVIEW_MAX pixels a side),
    `samples` (valid pixels' rms, beta, mu, alpha: a uniform sample of at most SAMPLES_MAX),
    `counts` per result code, numbers of `valid` and `ps_invalid` pixels, `pixels` in all, the
    report's sample pixels' observations `obs`, and the map `files` written.
    """

    preview: dict[str, np.ndarray]
    step: int
    samples: dict[str, np.ndarray]
    counts: np.ndarray
    valid: int
    ps_invalid: int
    pixels: int
    obs: dict
    files: list[str]


def write_maps(
    out, cap, cal, tiles_dir, n_tiles, tile_rows, settings, progress, checkpoint=None
) -> MapsResult:
    """Stream the tiles into the EXR maps; returns decimated previews and statistics."""
    H, W = cap.height, cap.width
    step = max(1, math.ceil(max(H, W) / PREVIEW_MAX))
    files = _map_files(cap, cal, settings)
    meta = {"silkjax:normal_axes": NORMAL_AXES, "silkjax:dataset": cap.name}
    fit_n = settings.fit_refractive_index
    fit_n = bool(cap.fit_refractive_index if fit_n is None else fit_n)
    writers = {
        n: RowWriter(
            os.path.join(out, n),
            W,
            H,
            ch,
            metadata={**meta, "silkjax:content": desc},
            force=True,
            compression=map_compression(n, fit_n),
        )
        for n, (ch, desc) in files.items()
    }
    prev: dict[str, list] = {
        k: []
        for k in (
            "alpha",
            "beta",
            "mu",
            "n",
            "normals",
            "rms",
            "valid",
            "result",
            "coefficients",
            "diffuse",
        )
    }
    rng = np.random.default_rng(0)
    samples = {k: [] for k in ("rms", "beta", "mu", "alpha")}
    counts = np.zeros(len(RESULT_NAMES), np.int64)
    n_valid = n_ps_invalid = 0
    obs = {}
    try:
        with (
            progress.bar(n_tiles, "write maps", "tile") as bar,
            ThreadPoolExecutor(MAP_THREADS) as pool,
        ):
            load = lambda i: _load_tile(tiles_dir, i)  # noqa: E731
            nxt = load(0) if n_tiles else None
            for i in range(n_tiles):
                y0 = i * tile_rows
                h = min(tile_rows, H - y0)
                t = nxt
                # the maps are written in MAP_THREADS threads (EXR compression releases the GIL;
                # a file's rows still go in order: one task per file per tile, a tile's tasks
                # all finished before the next tile's start); meanwhile this thread takes the
                # tile's previews and statistics and loads the next tile
                jobs = [
                    pool.submit(_write_tile_rows, wr, _tile_channels, name, t, cal, h, W)
                    for name, wr in writers.items()
                ]
                try:
                    rows = [r for r in range(h) if (y0 + r) % step == 0]
                    for k in prev:
                        a = t[k].reshape((h, W) + t[k].shape[1:])
                        prev[k].append(a[rows, ::step])
                    v = t["valid"].astype(bool)
                    n_valid += int(v.sum())
                    n_ps_invalid += int((~t["ps_valid"].astype(bool)).sum())
                    counts += np.bincount(t["result"].astype(int), minlength=len(RESULT_NAMES))[
                        : len(RESULT_NAMES)
                    ]
                    keep = np.flatnonzero(v)
                    limit = max(64, SAMPLES_MAX // n_tiles)  # bounded whatever the number of tiles
                    if keep.size > limit:
                        keep = rng.choice(keep, limit, replace=False)
                    for k in samples:
                        a = t[k] if k != "beta" or t[k].ndim == 1 else t[k].mean(axis=1)
                        samples[k].append(a[keep])
                    for k in t:
                        if k.startswith("obs") and k.endswith("_y"):
                            j = int(k[3:-2])
                            obs[j] = {"y": t[k], "w": t[f"obs{j}_w"]}
                    nxt = load(i + 1) if i + 1 < n_tiles else None
                finally:
                    wait(jobs)  # all finished before an error aborts the writers
                for j in jobs:
                    j.result()
                bar.update(1)
                if checkpoint is not None:
                    checkpoint(f"maps:{i}")
        for wr in writers.values():
            wr.close()
    except BaseException:
        for wr in writers.values():
            wr.abort()
        raise
    _write_basis(os.path.join(out, "basis.csv"), cal)
    with open(os.path.join(out, "maps.json"), "w") as f:
        json.dump(
            {
                "schema": "silkjax.maps/1",
                "width": W,
                "height": H,
                "bands": list(cap.bands),
                "distribution": settings.distribution,
                "specular": settings.specular,
                "illuminant": cap.illuminant,
                "normal_axes": NORMAL_AXES,
                "maps": {n: {"channels": list(ch), "content": d} for n, (ch, d) in files.items()},
                "basis": "basis.csv (wavelength_nm, mean, basis vectors)",
                "calibration": "calibration.json",
                **_reflection.maps_json(settings),
            },
            f,
            indent=1,
        )
    P = {k: np.concatenate(v, axis=0) for k, v in prev.items()}
    return MapsResult(
        preview=P,
        step=step,
        samples={k: np.concatenate(v) if v else np.zeros(0) for k, v in samples.items()},
        counts=counts,
        valid=n_valid,
        ps_invalid=n_ps_invalid,
        pixels=H * W,
        obs=obs,
        files=list(files),
    )


def _write_basis(path: str, cal) -> None:
    from silkjax.colorimetry import WAVELENGTHS

    mean = np.asarray(cal.mean)
    basis = np.asarray(cal.basis)
    with open(path, "w") as f:
        f.write("wavelength_nm,mean," + ",".join(f"basis{i}" for i in range(basis.shape[1])) + "\n")
        for k, wl in enumerate(WAVELENGTHS):
            f.write(f"{wl:g},{mean[k]:.8g}," + ",".join(f"{x:.8g}" for x in basis[k]) + "\n")


def summarise(cap, maps, lights, reg, timings, settings) -> dict:
    s = maps.samples
    med = lambda a: float(np.median(a)) if a.size else float("nan")

    return {
        "schema": "silkjax.fit-summary/1",
        "dataset": cap.root,
        "sample": cap.name,
        "size": [cap.height, cap.width],
        "views": len(cap.sample_geometries()),
        "bands": list(cap.bands),
        "settings": {k: v for k, v in vars(settings).items()}
        if hasattr(settings, "__dict__")
        else {},
        "pixels": maps.pixels,
        "valid_pixels": maps.valid,
        "valid_fraction": maps.valid / maps.pixels,
        "normals_not_valid": maps.ps_invalid,
        "results": {name: int(c) for name, c in zip(RESULT_NAMES, maps.counts)},
        "result_messages": {name: result_message(i) for i, name in enumerate(RESULT_NAMES)},
        "median": {
            "alpha": med(s["alpha"]),
            "beta": med(s["beta"]),
            "mu": med(s["mu"]),
            "rms": med(s["rms"]),
        },
        "lights": {
            "source": lights.source,
            "deviation_from_nominal_deg": lights.deviation_deg,
            "ball_precision_deg": lights.precision_deg,
        },
        "registration": {
            "median_shift_px": np.asarray(reg.median).tolist(),
            "aligned": bool(reg.aligned),
            "align_setting": settings.align,
        },
        "outputs": maps.files
        + ["basis.csv", "maps.json", "calibration.json", "report.html", "previews/"],
    }
