"""`silkjax demo [DIR]`: the whole pipeline on the built-in synthetic silk sample.

Simulates a capture of a woven silk sample (:mod:`silkjax.io.synthetic`: satin by default, a
crimson warp and a gold weft from measured reflectances, a Nikon D5100's sensitivities with
silkjax's comb filter under D65, noise, saturation, chart, white, dark, mirrored-ball and
photometric-stereo frames) into ``DIR/dataset``, runs ``silkjax fit`` on it into ``DIR/fit``,
and prints how well the fit recovers the ground truth (``DIR/recovery.json``). With
``--projection perspective`` the frames are camera images of a simulated rig
(:mod:`silkjax.io.perspective_sim`), which the fit registers and rectifies first.
"""

from __future__ import annotations

import json
import os
import sys
import time


def simulate(out: str, args, *, quiet: bool = False) -> dict:
    from tqdm import tqdm

    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    o = SimulationOptions(
        args.size[0],
        args.size[1],
        weave=args.weave,
        views=args.views,
        ps_lights=args.ps_lights,
        noise=args.noise,
        camera=args.camera,
        illuminant=args.illuminant,
        comb_shift=tuple(args.comb_shift),
        bands=getattr(args, "bands", 6),
        projection=getattr(args, "projection", "rectified"),
        reflection=getattr(args, "reflection", "paper"),
        seed=args.seed,
    )
    with tqdm(
        total=1, desc=f"{'simulate':<12}", unit="frame", disable=quiet, file=sys.stderr
    ) as bar:

        def progress(done, total):
            bar.total = total
            bar.n = done
            bar.refresh()

        return write_synthetic_capture(out, o, progress=progress)


def run(out_dir: str, args) -> int:
    from silkjax.pipeline import FitSettings, fit_capture
    from silkjax.pipeline.recovery import recovery, recovery_table
    from silkjax.pipeline.tables import summary_table
    from silkjax_cli.cmd_fit import TqdmProgress
    from silkjax_cli.common import check_out_dir

    # a folder an earlier demo wrote (a synthetic dataset/, fit/, recovery.json, nothing else)
    # is silkjax's own output: a second run replaces it
    marker = os.path.join(out_dir, "dataset", "truth", "simulation.json")
    own = os.path.isfile(marker) and set(os.listdir(out_dir)) <= {"dataset", "fit", "recovery.json"}
    check_out_dir(out_dir, args.force or own)
    t0 = time.perf_counter()
    ds = os.path.join(out_dir, "dataset")
    fit_dir = os.path.join(out_dir, "fit")
    if args.force or own:
        import shutil

        for d in (ds, fit_dir):
            shutil.rmtree(d, ignore_errors=True)
    os.makedirs(out_dir, exist_ok=True)
    print(
        f"simulating a {args.size[1]}x{args.size[0]} {args.weave} silk sample: {args.views} views "
        f"x 2 shots ({args.camera}, comb filter, {args.illuminant}), {args.ps_lights} "
        "photometric-stereo lights, chart, white, dark and "
        + (
            "mirrored-ball frames ..."
            if getattr(args, "projection", "rectified") != "perspective"
            else "ChArUco calibration frames, through a 50 mm lens on the arm (perspective) ..."
        )
    )
    sim = simulate(ds, args)
    t_sim = time.perf_counter() - t0
    print(f"wrote {sim['frames']} frames to {ds} ({t_sim:.0f} s)\n")
    # the anisotropic sample is fitted with its model (the paper's default otherwise)
    aniso = getattr(args, "reflection", "paper") == "anisotropic"
    settings = FitSettings(model="anisotropic") if aniso else FitSettings()
    bars = TqdmProgress()
    try:
        summary = fit_capture(ds, fit_dir, settings, force=True, progress=bars, echo=print)
    except KeyboardInterrupt:
        bars.close()  # the bar ends before main's "interrupted" line, not after it
        raise
    print()
    print(summary_table(summary))
    r = recovery(ds, fit_dir)
    print()
    print(recovery_table(r))
    r["simulation_s"] = t_sim
    r["fit_s"] = summary["total_s"]
    with open(os.path.join(out_dir, "recovery.json"), "w") as f:
        json.dump(r, f, indent=1)
    print(
        f"\nmaps, previews and report: {fit_dir}/report.html; recovery: {out_dir}/recovery.json "
        f"({time.perf_counter() - t0:.0f} s in all)"
    )
    if not all(r["passed"].values()):
        print("some recovery targets were NOT met (see the table above)")
    return 0
