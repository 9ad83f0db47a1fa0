"""The whole run of :func:`fit_capture`."""

from __future__ import annotations

import errno
import math
import os
import shutil
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import asdict

import numpy as np

from silkjax.pipeline import state as _state
from silkjax.pipeline.calibrate import calibrate_chart
from silkjax.pipeline.errors import PipelineError
from silkjax.pipeline.frames import FrameReader
from silkjax.pipeline.lights import calibrate_lights
from silkjax.pipeline.normals import ps_kernel as _ps_kernel
from silkjax.pipeline.progress import ProgressFn, StageProgress
from silkjax.pipeline.register import register
from silkjax.pipeline.scan import frame_hash_kind, plausibility, scan
from silkjax.pipeline.settings import (
    ALIGN_AUTO_PX,
    FitSettings,
    aligns,
    check_solver,
    resolve_solver,
)
from silkjax.pipeline.tiles import (
    PREFETCH_TILES,
    FitContext,
    load_tile,
    solve_tile,
    tile_rows_for,
)


def _quiet(*_args) -> None:
    return None


def fit_capture(
    dataset: str | os.PathLike,
    out: str | os.PathLike,
    settings: FitSettings | None = None,
    *,
    force: bool = False,
    progress: ProgressFn | None = None,
    echo: Callable[[str], None] | None = None,
    accept: Iterable[str] = (),
    checkpoint: Callable[[str], None] | None = None,
    stop_after_tiles: int | None = None,
) -> dict:
    """Run the whole `silkjax fit` pipeline on a capture dataset.

    Stages: validate (:func:`silkjax.io.capture.read_capture`), scan, calibrate (chart), lights
    (mirrored ball), register (comb on open), fit (tile by tile; finished tiles are kept in
    ``out/.partial`` and a killed run resumes when called again with the same arguments), maps,
    report. The dataset is only read.

    **Arguments:**

    - `dataset`: the capture folder (``capture.toml``, ``frames.csv``, images;
      docs/capture-format.md).
    - `out`: the output folder, outside the dataset; new, empty, or a resumable run's.
    - `settings`: a :class:`FitSettings` (``None``: the defaults).
    - `force`: overwrite a finished or foreign output folder.
    - `progress`: ``progress(stage, done, total, unit)`` callback (:data:`ProgressFn`), or
      ``None``.
    - `echo`: called with each line of information for a person (``print`` on the command
      line), or ``None``.
    - `accept`: names of plausibility checks to accept instead of stopping
      (:data:`silkjax.pipeline.checks.ACCEPTABLE`: ``"no-signal"``, ``"negative"``,
      ``"white-level"``, ``"encoding"``, ``"exposure"``, ``"chart"``).
    - `checkpoint`: called with a name at every point where a kill must leave a resumable
      folder (``"state"``, ``"scan:FILE"``, ``"calibrate"``, ``"lights"``, ``"register"``,
      ``"fit:I"``, ``"maps:I"``, ``"report:previews"``, ``"report:figures"``, ``"summary"``): for
      tests that interrupt the run there.
    - `stop_after_tiles`: raise ``KeyboardInterrupt`` after that many newly fitted tiles, as a
      kill would (for tests of resuming).

    Resuming: the run's state is written before the first stage and keys on the content of
    every input (the small files' bytes, the frames' file bytes, hashed while the scan reads
    them: :data:`silkjax.pipeline.scan.FRAME_HASH`; a run started before keeps its own kind) and
    on `settings`; a changed input stops the run naming it. A finished tile is reused only
    where it is whole and this run's (:func:`silkjax.pipeline.state.tile_problem`: its pixel
    count and run key); any other is named and fitted again. A state this silkjax cannot read
    is refused, the folder kept. One run at a time writes into a folder
    (:class:`silkjax.pipeline.state.OutputLock`). An error before any tile is fitted removes
    what the run created; after, the folder stays resumable.

    **Returns:**

    The summary (also written to ``out/summary.json``): sizes, valid pixels, result-code
    counts, medians, lights, registration, stage timings (``"timings_s"``) and ``"total_s"``.

    **Raises:**

    :class:`silkjax.pipeline.PipelineError` or :class:`silkjax.io.DataError` with one sentence
    naming the file and what to fix.
    """
    from silkjax.io.capture import read_capture
    from silkjax.pipeline.checks import check_accept, preflight
    from silkjax.pipeline.reflection import check_settings

    dataset, out = os.fspath(dataset), os.fspath(out)
    settings = settings or FitSettings()
    accepted = check_accept(accept)
    t0 = time.perf_counter()
    cap = read_capture(dataset)
    try:
        aligns(settings.align, (0.0, 0.0))  # a bad value stops before anything is written
    except ValueError as e:
        raise PipelineError(str(e)) from None
    fit_n = cap.fit_refractive_index if settings.fit_refractive_index is None else settings.fit_refractive_index  # fmt: skip
    check_settings(settings, cap.refractive_index, fit_n)
    check_solver(settings, fit_n, echo)
    was = None if force or not os.path.isdir(out) else _state.read_state(out, strict=False)
    resumed = ((was or {}).get("settings") or {}).get("solver")
    settings, solver_why = resolve_solver(settings, fit_n, resumed, echo)
    pre = preflight(cap, accepted)  # everything that needs no pixels, before `out` exists
    sdict = asdict(settings)
    _state.check_out_path(out, cap.root)
    # one run at a time into a folder: a second one would remove the first one's files
    lock = _state.OutputLock(out).claim()
    created = lock.created
    try:
        state = _state.prepare_out(out, cap.root, pre.inputs, sdict, force)
    except BaseException:
        lock.release()
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    before = set() if created else set(os.listdir(out))
    try:
        return _run(
            cap,
            pre,
            out,
            settings,
            state,
            t0,
            echo=echo or _quiet,
            progress=progress,
            accept=accepted,
            checkpoint=checkpoint or _quiet,
            stop_after_tiles=stop_after_tiles,
            solver_why=solver_why,
        )
    except _state.InputChanged:
        raise
    except Exception as e:
        fitted = os.path.isdir(_state.tiles_dir(out)) and any(
            n.endswith(".npz") and n.startswith("tile_") for n in os.listdir(_state.tiles_dir(out))
        )
        if os.path.isdir(out):
            _state.clean_debris(out)
            if not fitted:  # nothing worth resuming: leave the folder as it was
                if created:
                    shutil.rmtree(out, ignore_errors=True)
                else:
                    for n in set(os.listdir(out)) - before:
                        p = os.path.join(out, n)
                        if os.path.isdir(p) and not os.path.islink(p):
                            shutil.rmtree(p, ignore_errors=True)
                        else:
                            os.unlink(p)
        if isinstance(e, OSError) and (e.errno == errno.ENOSPC or "No space left" in str(e)):
            need = _space_needed(cap, settings)
            try:
                free = shutil.disk_usage(
                    out if os.path.isdir(out) else os.path.dirname(os.path.abspath(out))
                ).free
            except OSError:
                free = 0
            keep = "the fitted tiles are kept: " if fitted else ""
            raise PipelineError(
                f"{out}: no space left on the device ({free / 2**20:.0f} MB free); this fit needs "
                f"about {need / 2**20:.0f} MB there; {keep}free space and run the same command "
                "again"
            ) from None
        raise
    finally:
        lock.release()


def _fit_stage_stats(solve_s, wait_s, tile_px, fit_s, pixels) -> dict:
    """How close the fit stage runs to the speed of its kernel: per-tile solve time (the first
    tile, which compiles, left out where there are more) against the stage's wall time."""
    warm = solve_s[1:] if len(solve_s) > 1 else solve_s
    kernel = tile_px / float(np.median(warm)) if warm else float("nan")
    if len(solve_s) > 1:  # the first tile's compile left out of the stage too
        stage = (pixels - tile_px) / max(fit_s - solve_s[0] - wait_s[0], 1e-9)
    else:
        stage = pixels / fit_s if fit_s > 0 and solve_s else float("nan")
    return {
        "tiles_fitted": len(solve_s),
        "tile_pixels": tile_px,
        "solve_s": float(np.sum(solve_s)),
        "first_tile_solve_s": float(solve_s[0]) if solve_s else 0.0,
        "reader_wait_s": float(np.sum(wait_s)),
        "kernel_px_per_s": kernel,
        "stage_px_per_s": stage,
        "stage_over_kernel": stage / kernel if solve_s else float("nan"),
    }


def _space_needed(cap, settings) -> int:
    """Bytes a fit writes: its tiles, its maps and previews (an estimate). The model family's
    maps (:func:`silkjax.pipeline.reflection.map_files`) count twice, as tiles and as maps."""
    from silkjax.pipeline.reflection import map_files

    B = len(cap.bands)
    family = sum(len(channels) for channels, _ in map_files(cap, settings).values())
    per_px = 4 * ((3 * B + 22) + (2 * B + 22) + (61 if settings.full_spectra else 0) + 2 * family)
    return cap.height * cap.width * per_px + 20 * 2**20


def _run(
    cap,
    pre,
    out,
    settings,
    state,
    t_start,
    *,
    echo,
    progress,
    accept,
    checkpoint,
    stop_after_tiles,
    solver_why="",
) -> dict:
    import jax.numpy as jnp

    from silkjax import datasets
    from silkjax.io.calibration import save_calibration
    from silkjax.pipeline import maps as _maps
    from silkjax.pipeline import report as _report

    timings: dict[str, float] = {}
    bars = StageProgress(progress)

    def stage(name, t0):
        timings[name] = time.perf_counter() - t0
        return time.perf_counter()

    t = t_start
    wall0 = time.time()
    sdict = asdict(settings)
    geoms = cap.sample_geometries()
    H, W = cap.height, cap.width
    echo(
        f"{cap.name}: {W}x{H} px, {len(geoms)} views x {len(cap.shots)} shots, "
        f"{len(cap.of('ps', 'open'))} photometric-stereo lights, {len(cap.frames)} frames"
    )
    from silkjax.pipeline.reflection import uses_family

    if not uses_family(settings):
        echo(f"fit kernel: {settings.solver}" + (f" ({solver_why})" if solver_why else ""))
    ps_kernel = None
    if cap.normals == "photometric":
        # a perspective capture's near lamp gives each pixel its own directions (JAX only)
        near_lamp = cap.rig is not None and not getattr(settings, "distant", False)
        ps_kernel = _ps_kernel(
            settings.ps_method, settings.solver, echo, per_pixel_lights=near_lamp
        )
        echo(f"photometric-stereo kernel: {ps_kernel[0]} ({ps_kernel[1]})")
    t = stage("validate", t)
    tiles_dir = _state.tiles_dir(out)
    os.makedirs(tiles_dir, exist_ok=True)
    gone = _state.clean_debris(out)
    if state is not None:
        echo(
            f"resuming the interrupted fit in {out}"
            + (f" (removed {len(gone)} temporary file(s) it left)" if gone else "")
        )
    doc = state or {
        "schema": _state.STATE_SCHEMA,
        "dataset": cap.root,
        "settings": sdict,
        "inputs": pre.inputs,
        "frames": None,
    }
    frame_hash = frame_hash_kind(out, doc)  # a resumed run checks its frames its own way
    _state.atomic_json(_state.state_path(out), doc)
    checkpoint("state")
    reader = FrameReader(cap)
    sc = scan(
        cap,
        reader,
        bars,
        accept=accept,
        checkpoint=checkpoint,
        plausible=False,
        ball_mask=pre.ball_mask,
        frame_hash=frame_hash,
    )
    if doc.get("frames") is None:
        doc["frames"], doc["frame_hash"] = sc.hashes, sc.frame_hash
        _state.atomic_json(_state.state_path(out), doc)
    else:
        _state.check_frames(out, doc, sc.hashes)  # a changed frame first: it explains the rest
    plausibility(cap, sc.frames, accept)
    t = stage("scan", t)
    rect = None
    if cap.rig is not None:  # a perspective capture: register and rectify before any fitting
        from silkjax.pipeline.rectification import rectify_stage

        rect = rectify_stage(cap, out, settings, bars, echo=echo, checkpoint=checkpoint)
        cap, reader = rect.cap, rect.reader  # from here on: the rectified grid
        H, W = cap.height, cap.width
        t = stage("rectify", t)
        checkpoint("rectify")

    with bars.bar(1, "calibrate", "stage") as cbar:  # one step: the bar shows its elapsed time
        chart = calibrate_chart(cap, reader, reference=pre.reference, accept=accept)
        cbar.update(1)
    cal = chart.calibration
    save_calibration(os.path.join(out, "calibration.json"), cal, force=True)
    echo(
        f"spectral calibration: {cal.n_basis} basis vectors, LOO mean dE00 "
        f"{float(cal.loo_delta_e):.2f} on the chart ({cap.chart.source})"
    )
    t = stage("calibrate", t)
    checkpoint("calibrate")
    lights = calibrate_lights(cap, reader, mask=pre.ball_mask, accept=accept)
    if lights.source == "mirrored ball":
        echo(
            f"lights from the mirrored ball: {len(lights.lights)} directions, "
            f"{np.mean(lights.deviation_deg):.2f} deg mean from the nominal angles"
        )
    t = stage("lights", t)
    checkpoint("lights")
    reg = register(cap, sc.crops)
    med = reg.median
    # perspective: both shots of a view are rectified with the same measured pose, so the comb
    # shot is not translated on the grid (its camera-pixel offset is reported)
    reg.aligned = "comb" in cap.shots and aligns(settings.align, med) and rect is None
    reg_note = ""
    if "comb" in cap.shots:
        reg_note = f"comb shot offset from open: dy={med[0]:+.2f}, dx={med[1]:+.2f} px (median of {len(geoms)} views)"
        if reg.aligned:
            reg_note += (
                f"; aligned (above {ALIGN_AUTO_PX} px)" if settings.align == "auto" else "; aligned"
            )
        elif np.abs(med).max() > ALIGN_AUTO_PX:
            reg_note += "; pass --align on to correct it"
        echo(reg_note)
    t = stage("register", t)
    checkpoint("register")

    L, V = cap.sample_directions()
    if rect is not None and not rect.distant:
        from silkjax.pipeline.rectification import mean_directions

        L, V = mean_directions(rect, geoms)  # the per-pixel ones go to each tile
    tile_rows = settings.tile_rows or tile_rows_for(W, H, len(geoms), len(cap.bands))
    if state is not None and not settings.tile_rows and isinstance(doc.get("tile_rows"), int):
        tile_rows = doc["tile_rows"] if doc["tile_rows"] > 0 else tile_rows  # its own tiles
    tile_rows = min(tile_rows, H)
    n_tiles = math.ceil(H / tile_rows)
    sample_pixels = [(int(H * fy), int(W * fx)) for fy in (0.3, 0.7) for fx in (0.23, 0.5, 0.77)]
    ctx = FitContext(
        tile_pixels=tile_rows * W,
        shift=np.asarray(med, np.float32) if reg.aligned else None,
        geometries=geoms,
        L=L,
        V=V,
        lights=lights.lights,
        calibration=cal,
        illuminant=jnp.asarray(cap.illuminant_spectrum, jnp.float32),
        cmfs=jnp.asarray(datasets.cmfs(), jnp.float32),
        sample_pixels=sample_pixels,
        settings=settings,
    )
    rows_of = lambda i: (i * tile_rows, min(H, (i + 1) * tile_rows))  # noqa: E731
    tile_path = lambda i: os.path.join(tiles_dir, f"tile_{i:05d}.npz")  # noqa: E731
    key = _state.tile_key(doc, tile_rows, W)
    present = [i for i in range(n_tiles) if os.path.isfile(tile_path(i))]
    # a run started before its tiles carried a key: its unmarked tiles are its own
    legacy = state is not None and "tile_key" not in doc and bool(present)
    done = set()
    for i in present:  # a tile is reused only where it is this run's, whole
        y0, y1 = rows_of(i)
        why = _state.tile_problem(tile_path(i), (y1 - y0) * W, None if legacy else key)
        if why is None:
            done.add(i)
        else:
            echo(f"{tile_path(i)}: {why}; fitting that tile again")
            os.unlink(tile_path(i))
    if state is not None and present:
        echo(f"resuming: {len(done)} of {n_tiles} tiles already fitted in {out}")
    if (doc.get("tiles"), doc.get("tile_rows")) != (n_tiles, tile_rows) or (
        not legacy and doc.get("tile_key") != key
    ):
        doc.update(tile_rows=tile_rows, tiles=n_tiles)
        if not legacy:
            doc["tile_key"] = key
        _state.atomic_json(_state.state_path(out), doc)
    new = 0
    solve_s: list[float] = []  # per tile: normals, fit, spectra (the reads overlap them)
    wait_s: list[float] = []  # per tile: waiting for the reader thread
    todo = [i for i in range(n_tiles) if i not in done]
    with (
        bars.bar(H * W, "fit", "px") as bar,
        ThreadPoolExecutor(1) as pool,
        ThreadPoolExecutor(1) as writer,
    ):
        bar.update(sum(min(tile_rows, H - i * tile_rows) * W for i in done))
        # the writer thread saves a fitted tile while the next one is fitted; its checkpoint
        # comes once the file is there, before the next tile's save starts
        saving = None

        def saved() -> None:
            j, job = saving
            job.result()
            y0, y1 = rows_of(j)
            bar.update((y1 - y0) * W)
            checkpoint(f"fit:{j}")

        # the reader thread reads and corrects the next tile while this one is fitted
        if rect is None:
            load = lambda i: pool.submit(load_tile, cap, reader, ctx, *rows_of(i), settings)  # noqa: E731
        else:
            from silkjax.pipeline.rectification import load_tile_directions

            load = lambda i: pool.submit(  # noqa: E731
                load_tile_directions, rect, cap, ctx, *rows_of(i), settings
            )
        ahead = [load(j) for j in todo[:PREFETCH_TILES]]  # the reader's queue, in order
        try:
            for k, i in enumerate(todo):
                tw = time.perf_counter()
                inp = ahead.pop(0).result()
                tw = time.perf_counter() - tw
                if k + PREFETCH_TILES < len(todo):
                    ahead.append(load(todo[k + PREFETCH_TILES]))
                ts = time.perf_counter()
                if rect is None:
                    res = solve_tile(cap, ctx, inp, settings)
                else:  # the tile's own (P, J, 3) directions
                    inp, tctx = inp
                    res = solve_tile(cap, tctx, inp, settings)
                solve_s.append(time.perf_counter() - ts)
                wait_s.append(tw)
                if saving is not None:
                    saved()
                res[_state.TILE_KEY] = np.asarray(key)
                saving = (i, writer.submit(_state.save_npz, tile_path(i), **res))
                new += 1
                if stop_after_tiles is not None and new >= stop_after_tiles and i < n_tiles - 1:
                    saved()
                    saving = None
                    raise KeyboardInterrupt
            if saving is not None:
                saved()
                saving = None
        finally:
            for job in ahead:
                job.cancel()
            if saving is not None:  # an error elsewhere: the tile in hand is finished first
                wait([saving[1]])
    reader.close()
    t = stage("fit", t)

    maps = _maps.write_maps(
        out, cap, cal, tiles_dir, n_tiles, tile_rows, settings, bars, checkpoint
    )
    t = stage("write maps", t)
    summary = _maps.summarise(cap, maps, lights, reg, timings, settings)
    summary["registration_note"] = reg_note
    summary["solver"] = {"kernel": settings.solver, "why": solver_why}
    if ps_kernel is not None:
        summary["normals_kernel"] = {
            "method": settings.ps_method,
            "kernel": ps_kernel[0],
            "why": ps_kernel[1],
        }
    if rect is not None:
        summary["rectification"] = rect.summary()
    with bars.bar(3, "report", "step") as rbar:  # previews, figures, the page

        def report_step(name: str) -> None:
            rbar.update(1)
            checkpoint(name)

        _report.write_report(
            out, cap, cal, chart.chart, maps, lights, reg, sc, summary, ctx, report_step, rect=rect
        )
        rbar.update(1)
    t = stage("report", t)
    summary["timings_s"] = timings
    summary["fit_stage"] = _fit_stage_stats(solve_s, wait_s, tile_rows * W, timings["fit"], H * W)
    summary["total_s"] = time.perf_counter() - t_start
    # every file this run wrote (whatever the report adds): what --force removes next time
    summary["written"] = sorted(
        n
        for n in os.listdir(out)
        if n != _state.PARTIAL
        and (n in _state.OUTPUTS or os.path.getmtime(os.path.join(out, n)) >= wall0 - 0.05)
    ) + ["summary.json"]
    checkpoint("summary")
    _state.atomic_json(os.path.join(out, "summary.json"), summary)
    shutil.rmtree(os.path.join(out, _state.PARTIAL), ignore_errors=True)
    return summary
