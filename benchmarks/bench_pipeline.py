"""`silkjax fit` end to end: wall time per stage and peak RSS on a synthetic capture.

A synthetic woven-silk capture (default 1024×1024 pixels, 24 views × 2 shots = 48 sample frames,
plus 12 photometric-stereo, 12 ball, 2 chart, 2 white and 4 dark frames, 16-bit TIFF) is written
by one process; `silkjax fit` runs on it in a second process, whose peak RSS is reported. The
baseline measured in the same run is the I/O floor: the *scan* stage reads every frame once,
so ``total / scan`` says how many read passes the whole fit costs; and the fit kernel's own speed
(per-tile solve time of a loaded tile, warm), so ``fit stage / kernel`` says how close the stage
runs to it (the reader thread loads the next tile while one is fitted). Recovery of the ground truth
is printed too (the numbers must stay within the dataset issue's targets at this size as well).

    ./dev bench pipeline [--size 1024] [--views 24] [--solver auto|batched|native]
    ./dev bench pipeline --dataset DIR [--solver batched]   # fit an existing simulated capture
    ./dev bench pipeline --perspective [--size 128] [--views 24]   # the perspective row
    ./dev bench pipeline --exr FIT_DIR   # the maps' EXR compression options, per map

``--exr FIT_DIR`` measures OpenEXR's lossless compressions on the maps of a finished fit
folder instead (each map written whole, one thread: CPU seconds, bytes as % of the raw floats,
values read back bit for bit), with the option the rule of
:func:`silkjax.pipeline.maps.map_compression` picks (zip where it saves >= 10 %, else none)
beside the one the fit used; writes benchmarks/results/pipeline_exr.json.

``--dataset DIR`` fits a capture written earlier (``silkjax simulate`` or
:func:`silkjax.io.synthetic.write_synthetic_capture`: a 4096² one takes ~20 minutes to
simulate) instead of simulating one; the dataset is only read, the fit goes to a temporary
folder. ``--solver`` is the fit's ``--solver`` (``auto``, the default: the native kernel where it
can run, else ``batched``; or either of them); the kernel that ran is printed.

Writes benchmarks/results/pipeline.json.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from silkjax_cli.xla import tune_xla  # noqa: E402

tune_xla()

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402


def child_generate(path: str, size: int, views: int, rig: dict | None = None) -> None:
    """Simulate the capture: rectified, or through the perspective rig when `rig` is a dict."""
    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    t = time.perf_counter()
    if rig is None:
        o = SimulationOptions(size, size, views=views)
    else:
        o = SimulationOptions(size, size, views=views, projection="perspective", rig=rig)
    s = write_synthetic_capture(path, o)
    print(json.dumps({"frames": s["frames"], "seconds": time.perf_counter() - t}))


def child_fit(dataset: str, out: str, *, perspective: bool = False, solver: str = "auto") -> None:
    from silkjax.pipeline import FitSettings, fit_capture
    from silkjax.pipeline.recovery import recovery

    marks: list[tuple[str, float, float]] = []  # (checkpoint, CPU s of the process, VmHWM GiB)
    cpu0 = time.process_time()
    s = fit_capture(
        dataset,
        out,
        FitSettings(solver=solver),
        checkpoint=lambda name: marks.append((name, time.process_time(), _vmhwm_gib())),
    )
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    cpu_s, hwm = _stage_cpu(marks, cpu0, list(s["timings_s"]))
    has_truth = os.path.isdir(os.path.join(dataset, "truth"))
    r = recovery(dataset, out) if has_truth else None
    stage = {"rectification": s["rectification"]} if perspective else {"fit_stage": s["fit_stage"]}
    print(
        json.dumps(
            {
                "timings_s": s["timings_s"],
                "cpu_s": cpu_s,
                "peak_rss_gib_by_stage": hwm,
                **stage,
                "total_s": s["total_s"],
                "peak_rss_gib": rss,
                "valid_fraction": s["valid_fraction"],
                "pixels": s["pixels"],
                "solver": s.get("solver"),
                "recovery": r,
            }
        )
    )


def _vmhwm_gib() -> float:
    """The process's peak resident memory so far (``VmHWM``), GiB (0 where unreadable)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return 0.0


_STAGE_END = {
    "scan": "scan:",
    "rectify": "rectify",
    "calibrate": "calibrate",
    "lights": "lights",
    "register": "register",
    "fit": "fit:",
    "write maps": "maps:",
    "report": "summary",
}
"""The checkpoint that ends each stage (its last one where a name ends in ':')."""


def _stage_cpu(marks, cpu0: float, stages: list[str]) -> tuple[dict, dict]:
    """CPU seconds of the fit process (all threads) and its peak RSS (GiB) at the end of each
    stage, from the checkpoints' marks: load-robust where wall times are not."""
    cpu, hwm, prev = {}, {}, cpu0
    for stage in stages:
        key = _STAGE_END.get(stage, "state" if stage == "validate" else None)
        hits = [
            m
            for m in marks
            if key and (m[0] == key or (key.endswith(":") and m[0].startswith(key)))
        ]
        if not hits:
            continue
        cpu[stage], hwm[stage] = hits[-1][1] - prev, hits[-1][2]
        prev = hits[-1][1]
    return cpu, hwm


def print_stages(timings: dict, total: float, scan: float, cpu: dict | None = None) -> None:
    """The stage table: seconds and x the scan per stage (and the CPU seconds of all threads
    where `cpu` is given), then the total."""
    cpu = cpu or {}
    print(f"{'stage':<12} {'seconds':>8} {'x scan':>8} {'CPU s':>8}")
    for k, v in timings.items():
        c = f"{cpu[k]:8.1f}" if k in cpu else f"{'':>8}"
        print(f"{k:<12} {v:8.1f} {v / scan:8.1f} {c}")
    c = f"{sum(cpu.values()):8.1f}" if cpu else ""
    print(f"{'total':<12} {total:8.1f} {total / scan:8.1f} {c}")


def print_recovery(r: dict | None) -> None:
    if r is None:
        print("recovery: the dataset has no truth/ folder (not a simulated capture)")
        return
    print(
        f"recovery: dE00 {r['delta_e00_mean']:.3f}, normals {r['normal_error_mean_deg']:.3f} deg, "
        f"beta {100 * r['beta_rel_err_median']:.2f} %, mu {100 * r['mu_rel_err_median']:.2f} %"
    )


# --- the perspective row: a camera-image capture, rectification cost as x the scan -----------


def perspective_row(size: int, views: int, rig: dict | None = None) -> int:
    """Simulate a perspective capture (``--perspective``: 50 mm lens, lamp at 110 mm, ArUco
    frame) and fit it; prints the rectify stage (registration of every frame, the lamp profile,
    resampling) as x the scan of the same run, and writes results/pipeline_perspective.json."""
    me = os.path.abspath(__file__)
    with tempfile.TemporaryDirectory() as tmp:
        ds, out = os.path.join(tmp, "dataset"), os.path.join(tmp, "fit")
        common = ["--size", str(size), "--views", str(views), "--perspective"]
        gen = subprocess.run(
            [sys.executable, me, "--_generate", ds, "x", *common, "--rig", json.dumps(rig or {})],
            check=True,
            capture_output=True,
            text=True,
        )
        g = json.loads(gen.stdout.strip().splitlines()[-1])
        fit = subprocess.run(
            [sys.executable, me, "--_fit", ds, out, *common],
            check=True,
            capture_output=True,
            text=True,
        )
        f = json.loads(fit.stdout.strip().splitlines()[-1])
    t, rs = f["timings_s"], f["rectification"]
    scan = t["scan"]
    print(
        f"perspective: {size}x{size} grid, {views} views x 2 shots, {g['frames']} camera "
        f"frames; simulated in {g['seconds']:.0f} s"
    )
    print_stages(t, f["total_s"], scan)
    sub = rs["seconds"]
    print(
        "rectify stage: "
        + ", ".join(f"{k} {v:.1f} s ({v / scan:.1f} x scan)" for k, v in sub.items())
        + f"; {rs['frames_registered']} frames, marker reprojection median "
        f"{rs['reprojection_median_px']:.3f} px, theta_i spread up to "
        f"{rs['theta_i_spread_deg_max']:.1f} deg"
    )
    print_recovery(f["recovery"])
    sys.path.insert(0, os.path.dirname(me))
    from _results import write_results

    path = write_results(
        "pipeline_perspective",
        {
            "size": size,
            "views": views,
            "rig": rig or {},
            "frames": g["frames"],
            "timings_s": t,
            "rectify_over_scan": t["rectify"] / scan,
            "rectification": rs,
            "total_s": f["total_s"],
            "peak_rss_gib": f["peak_rss_gib"],
            "recovery": f["recovery"],
        },
    )
    print(f"wrote {path}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument(
        "--dataset",
        default=None,
        help="fit this existing (simulated) capture instead of simulating one; --size and "
        "--views are then taken from it",
    )
    ap.add_argument(
        "--solver",
        choices=("auto", "batched", "native"),
        default="auto",
        help="the fit's Torrance-Sparrow kernel (silkjax fit --solver; default auto)",
    )
    ap.add_argument(
        "--exr",
        default=None,
        metavar="FIT_DIR",
        help="measure OpenEXR's lossless compressions on the maps of this finished fit folder",
    )
    ap.add_argument("--_generate", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--_fit", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument(
        "--perspective",
        action="store_true",
        help="the perspective row: a camera-image capture (rectification cost as x the scan)",
    )
    ap.add_argument(
        "--rig",
        default=None,
        help="perspective row: JSON overrides of the simulated rig (RIG_DEFAULTS), e.g. "
        "'{\"supersample\": 1}'",
    )
    args = ap.parse_args()
    if args.exr is not None:
        return exr_options(args.exr)
    if args.perspective:  # the perspective row (perspective_row)
        if args._generate:
            child_generate(args._generate[0], args.size, args.views, json.loads(args.rig or "{}"))
            return 0
        if args._fit:
            child_fit(*args._fit, perspective=True)
            return 0
        return perspective_row(args.size, args.views, json.loads(args.rig or "{}"))
    if args._generate:
        child_generate(args._generate[0], args.size, args.views)
        return 0
    if args._fit:
        child_fit(*args._fit, solver=args.solver)
        return 0

    me = os.path.abspath(__file__)
    with tempfile.TemporaryDirectory() as tmp:
        ds, out = os.path.join(tmp, "dataset"), os.path.join(tmp, "fit")
        if args.dataset is not None:
            ds = os.path.abspath(args.dataset)
            from silkjax.io.capture import read_capture

            cap = read_capture(ds)  # a clear error for a folder that is not a capture
            args.size = cap.width if cap.width == cap.height else [cap.width, cap.height]
            size_label = f"{cap.width}x{cap.height}"
            args.views = len(cap.sample_geometries())
            g = {"frames": len(cap.frames), "seconds": None}
        else:
            g = _generate(me, ds, args)
            size_label = f"{args.size}x{args.size}"
        size_gb = (
            sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(ds) for f in fs) / 1e9
        )
        fit = subprocess.run(
            [sys.executable, me, "--_fit", ds, out, "--solver", args.solver],
            capture_output=True,
            text=True,
        )
        if fit.returncode != 0:  # the fit's own error (one line) and what led to it
            print(f"the fit failed (exit {fit.returncode}):\n{fit.stderr[-3000:]}", file=sys.stderr)
            return 1
        f = json.loads(fit.stdout.strip().splitlines()[-1])
    t = f["timings_s"]
    scan = t["scan"]
    made = "existing dataset" if g["seconds"] is None else f"simulated in {g['seconds']:.0f} s"
    print(
        f"{size_label} px, {args.views} views x 2 shots, {g['frames']} frames, "
        f"{size_gb:.2f} GB on disk ({ds if args.dataset else 'simulated'}); {made}; "
        f"solver {args.solver} ({(f.get('solver') or {}).get('kernel', '?')} ran)"
    )
    return _report(args, g, size_gb, f, t, scan)


EXR_OPTIONS = ("zip", "zip:1", "zips", "rle", "none", "piz")
"""The lossless compressions :func:`exr_options` compares ("zip": OpenEXR's default level)."""


def exr_options(folder: str, repeats: int = 2) -> int:
    """Per map of fit folder `folder`: CPU seconds (best of `repeats`) and size of writing it
    whole with each of :data:`EXR_OPTIONS`, the values read back bit for bit; the rule's pick
    (zip, at its faster level, where zip saves >= 10 % of the bytes against none, else none)
    and the compression the fit wrote."""
    import OpenImageIO as oiio

    from silkjax.io.images import read_image, write_exr

    with open(os.path.join(folder, "maps.json")) as f:
        maps = json.load(f)["maps"]
    rows = {}
    print(f"OpenEXR compression per map of {folder}: CPU s of one write, size as % of raw floats")
    print(f"| map | {' | '.join(EXR_OPTIONS)} | rule | the fit's |")
    print("|---|" + "---|" * (len(EXR_OPTIONS) + 2))
    with tempfile.TemporaryDirectory() as tmp:
        for name, spec in maps.items():
            px = read_image(os.path.join(folder, name), channels=spec["channels"])
            inp = oiio.ImageInput.open(os.path.join(folder, name))
            used = inp.spec().get_string_attribute("compression")
            inp.close()
            r = {}
            for opt in EXR_OPTIONS:
                p = os.path.join(tmp, opt.replace(":", "_") + "_" + name)
                best = float("inf")
                for _ in range(repeats):
                    if os.path.exists(p):
                        os.unlink(p)
                    c = time.process_time()
                    write_exr(p, px, spec["channels"], compression=opt)
                    best = min(best, time.process_time() - c)
                back = read_image(p, channels=spec["channels"])
                if back.tobytes() != px.tobytes():
                    raise AssertionError(f"{name}: {opt} did not read back bit for bit")
                r[opt] = {"cpu_s": best, "bytes": os.path.getsize(p), "raw_bytes": px.nbytes}
            saves = 1 - r["zip"]["bytes"] / r["none"]["bytes"]
            zip_ = min(("zip", "zip:1"), key=lambda o: r[o]["cpu_s"])
            rule = zip_ if saves >= 0.10 else "none"
            rows[name] = {"options": r, "zip_saves": saves, "rule": rule, "written_as": used}
            cells = " | ".join(
                f"{r[o]['cpu_s']:.2f} s, {100 * r[o]['bytes'] / px.nbytes:.1f} %"
                for o in EXR_OPTIONS
            )
            print(f"| {name} ({px.shape[2]}) | {cells} | {rule} | {used} |")
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _results import write_results

    path = write_results("pipeline_exr", {"folder": os.path.abspath(folder), "maps": rows})
    print(f"wrote {path}")
    return 0


def _generate(me: str, ds: str, args) -> dict:
    """Simulate the capture in a process of its own; returns its frames and seconds."""
    gen = subprocess.run(
        [
            sys.executable,
            me,
            "--_generate",
            ds,
            "x",
            "--size",
            str(args.size),
            "--views",
            str(args.views),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(gen.stdout.strip().splitlines()[-1])


def _report(args, g: dict, size_gb: float, f: dict, t: dict, scan: float) -> int:
    """Print the stage table and the fit stage's speed; write results/pipeline.json."""
    print_stages(t, f["total_s"], scan, f.get("cpu_s"))
    at = max((f.get("peak_rss_gib_by_stage") or {"?": 0}).items(), key=lambda kv: kv[1])[0]
    print(f"peak RSS of the fit process: {f['peak_rss_gib']:.2f} GiB (reached by the end of {at})")
    fs = f["fit_stage"]
    print(
        f"fit stage: {fs['tiles_fitted']} tiles of {fs['tile_pixels']} px; kernel (normals, TS "
        f"fit, spectra of a loaded tile, warm) {fs['kernel_px_per_s']:.0f} px/s, stage "
        f"{fs['stage_px_per_s']:.0f} px/s = {fs['stage_over_kernel']:.2f} x kernel; waited "
        f"{fs['reader_wait_s']:.1f} s for the reader thread"
    )
    print_recovery(f["recovery"])
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _results import write_results

    path = write_results(
        "pipeline",
        {
            "size": args.size,
            "views": args.views,
            "solver": args.solver,
            "solver_ran": (f.get("solver") or {}).get("kernel"),
            "dataset": args.dataset,
            "frames": g["frames"],
            "dataset_gb": size_gb,
            "simulate_s": g["seconds"],
            "timings_s": t,
            "cpu_s": f.get("cpu_s"),
            "peak_rss_gib_by_stage": f.get("peak_rss_gib_by_stage"),
            "total_s": f["total_s"],
            "total_over_scan": f["total_s"] / scan,
            "peak_rss_gib": f["peak_rss_gib"],
            "pixels_per_s_fit_stage": f["pixels"] / t["fit"],
            "fit_stage": f["fit_stage"],
            "recovery": f["recovery"],
        },
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
