"""`silkjax capture`: a capture plan run on the goniometer and camera."""

from __future__ import annotations

import argparse
import os
import sys

from silkjax_cli.common import CLIError, Interrupted, check_writable


def cmd_capture(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from silkjax_rig.grbl import Grbl, GrblAlarm, GrblConnectionError, GrblError, GrblTimeout
    from silkjax_rig.session import Session, SessionError, read_plan

    if args.example:
        from silkjax_rig.plans import write_example_plan

        try:
            path = write_example_plan(args.example, size=args.size)
        except FileExistsError as e:
            raise CLIError(str(e)) from None
        print(f"wrote {path} (with chart_reference.csv and ball_mask.png); try:")
        print(
            f"  silkjax capture {path} --simulate --out my-capture && silkjax fit my-capture --out my-fit"
        )
        return 0
    camera = args.camera or ("simulated" if args.simulate else "gphoto2")
    if not args.plan or (not args.out and camera != "none"):
        raise CLIError(
            "give PLAN.toml and --out DATASET (or --camera none for a motion-only dry run, or "
            "--example DIR for an example plan)"
        )
    if args.simulate and args.port:
        raise CLIError("give either --port (a real controller) or --simulate, not both")
    if not args.simulate and not args.port:
        raise CLIError("give --port (e.g. /dev/ttyUSB0 or socket://host:23), or --simulate")
    if args.out and camera != "none":
        if os.path.exists(args.out) and not os.path.isdir(args.out):
            raise CLIError(f"{args.out}: is a file; expected a folder for the dataset")
        check_writable(args.out)
    plan = read_plan(args.plan)
    sim = scene = None
    if camera == "simulated":
        from silkjax.io.synthetic import SimulationOptions, SyntheticScene

        conf = plan.doc.get("simulation", {})
        size = int(conf.get("size", 64))
        scene = SyntheticScene(
            SimulationOptions(
                size, size, weave=conf.get("weave", "satin"), seed=int(conf.get("seed", 0))
            )
        )
        fmt = str(plan.doc.get("camera", {}).get("format", "tif")).lower().lstrip(".")
        if fmt not in ("tif", "tiff", "png"):
            raise CLIError(
                f"{plan.path}: [camera] format = {fmt!r}: the simulated camera writes 16-bit TIFF "
                "frames; set format = 'tif' (or leave it out) to simulate this plan"
            )
        for s in scene.shots:
            want = plan.doc.get("camera", {}).get("exposure", {}).get(s)
            if want is None or abs(float(want) - scene.exposure[s]) > 1e-9:
                raise CLIError(
                    f"{plan.path}: [camera] exposure.{s} = {want}: the simulated camera exposes the "
                    f"{s} shot for {scene.exposure[s]} s"
                )
    if args.simulate:
        from silkjax_rig.sim import SimulatedGrbl

        sim = SimulatedGrbl(axes=plan.rig["axes"], speed_factor=args.sim_speed).start()
        port = sim.port
    else:
        port = args.port
    grbl = Grbl(
        port,
        axes=plan.rig["axes"],
        tolerance=float(plan.rig["tolerance"]),
        poll_interval=0.01 if sim else 0.1,
    )
    bar = None  # drawn from the first frame on: a plan or folder refused prints no bar

    def progress(done, total, eta):
        nonlocal bar
        if bar is None:
            bar = tqdm(
                total=len(plan.frames),
                desc="capture",
                unit="frame",
                file=sys.stderr,
                disable=args.quiet,
            )
        bar.n = done
        bar.refresh()

    def prompt(message, frame):
        if sim is None and not args.yes:
            if bar is not None:
                bar.clear()
            input(f"{message} (frame {frame.index + 1}: {frame.kind}), then press Enter ")

    from silkjax_rig.camera import Gphoto2Camera, SimulatedCamera

    session = Session(
        plan,
        args.out if camera != "none" else None,
        grbl,
        None,
        prompt=prompt,
        progress=progress,
        echo=lambda m: print(m, file=sys.stderr),
        confirm_position=args.unlock,
    )
    # the simulated camera renders what the session's arms and filter make it see
    if camera == "simulated":
        session.camera = SimulatedCamera(scene, session.camera_state)
    elif camera == "gphoto2":
        session.camera = Gphoto2Camera()
    try:
        summary = session.run(resume=args.resume)
    except (GrblConnectionError, GrblTimeout, GrblAlarm, GrblError) as e:
        tail = (
            "nothing was written"
            if camera == "none"
            else "nothing was lost: run again with --resume"
        )
        raise CLIError(f"{e}; {tail}") from None
    except SessionError as e:
        raise CLIError(str(e)) from None
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()  # before the line below, not after it
            bar = None
        if camera == "none":
            raise
        print(
            f"silkjax capture: interrupted; the frames taken are journalled in {args.out}: run "
            "the same command with --resume to continue",
            file=sys.stderr,
        )
        raise Interrupted from None
    finally:
        if bar is not None:
            bar.close()
        if sim is not None:
            sim.stop()
    if camera == "none":
        print(
            f"dry run: moved through {summary['moved']} of {summary['frames']} frames, each "
            "position verified; nothing written"
        )
        return 0
    if scene is not None and not os.path.exists(os.path.join(args.out, "truth")):
        scene.write_truth(args.out)
    print(
        f"captured {summary['taken']} frames ({summary['resumed']} already there) of "
        f"{summary['frames']} into {args.out} in {summary['seconds']:.0f} s; next: silkjax fit "
        f"{args.out} --out RESULTS"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's subcommands to the `silkjax` parser."""
    cp = sub.add_parser(
        "capture",
        help="run a capture plan on the goniometer (GRBL) and camera into a dataset",
        description="Execute a capture plan (TOML) into a capture dataset: moves the arms, "
        "switches the comb filter, takes and journals every frame; --resume continues an "
        "interrupted capture without retaking frames.",
    )
    cp.add_argument("plan", nargs="?", help="capture plan TOML")
    cp.add_argument("--out", help="dataset folder to write")
    cp.add_argument(
        "--port", help="GRBL serial port or pyserial URL (e.g. /dev/ttyUSB0, socket://host:23)"
    )
    cp.add_argument(
        "--camera",
        choices=("gphoto2", "simulated", "none"),
        help="camera: gphoto2 (default with --port), simulated (renders the synthetic sample; "
        "default with --simulate) or none (a motion-only dry run: every move made and "
        "verified, nothing written, no --out needed)",
    )
    cp.add_argument(
        "--unlock",
        action="store_true",
        help="unlock an alarmed controller without homing: you confirm the arms stand where "
        "GRBL's position says (docs/rig.md)",
    )
    cp.add_argument(
        "--simulate",
        action="store_true",
        help="simulated controller and camera (the synthetic silk sample)",
    )
    cp.add_argument("--sim-speed", type=float, default=50.0, help=argparse.SUPPRESS)
    cp.add_argument(
        "--resume", action="store_true", help="continue an interrupted capture in --out"
    )
    cp.add_argument("--yes", action="store_true", help="do not wait for Enter at target changes")
    cp.add_argument("--quiet", action="store_true", help="no progress bar")
    cp.add_argument(
        "--example", metavar="DIR", help="write an example plan (for --simulate) into DIR"
    )
    cp.add_argument(
        "--size", type=int, default=64, help="--example: simulated image size (default 64)"
    )
    cp.set_defaults(func=cmd_capture)
