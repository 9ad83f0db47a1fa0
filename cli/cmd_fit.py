"""`silkjax fit`, `simulate`, `demo` and `bench`: the pipeline on capture datasets."""

from __future__ import annotations

import argparse
import os
import sys

from silkjax_cli.common import (
    CLIError,
    Interrupted,
    busy,
    check_out,
    check_writable,
    pair_arg,
    size_arg,
)


class TqdmProgress:
    """A :data:`silkjax.pipeline.ProgressFn` drawing one tqdm bar per stage on stderr."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.stage: str | None = None
        self.bar = None

    def __call__(self, stage: str, done: int, total: int, unit: str) -> None:
        if not self.enabled:
            return
        if stage != self.stage or self.bar is None:
            self.close()
            from tqdm import tqdm

            self.stage = stage
            self.bar = tqdm(
                total=total,
                desc=f"{stage:<12}",
                unit=unit,
                unit_scale=unit == "px",
                file=sys.stderr,
                leave=True,
                dynamic_ncols=True,
                mininterval=0.1 if sys.stderr.isatty() else 2.0,
            )
        self.bar.total = total
        self.bar.update(done - self.bar.n)
        if done >= total:
            self.close()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.bar = None
        self.stage = None


ACCEPTABLE = ("no-signal", "negative", "white-level", "encoding", "exposure", "chart")
"""silkjax.pipeline.checks.ACCEPTABLE (repeated here: --help must not import the library)."""


def _accept_arg(text: str) -> tuple[str, ...]:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [n for n in names if n not in ACCEPTABLE]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown check(s) {bad or [text]}; the checks are {', '.join(ACCEPTABLE)}"
        )
    return names


def _int_at_least(low: int):
    """argparse type: a whole number >= `low` (0 or negative views, steps or tile rows were
    accepted and failed later, after work, or left a half-written dataset)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or v < low:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {low}, got {text!r}")
        return v

    return parse


def _noise_arg(text: str) -> float:
    """argparse type: a finite noise level >= 0 (NaN or negative noise was accepted and made a
    NaN or noiseless dataset silently)."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (0.0 <= v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite noise level >= 0, got {text!r}")
    return v


def _settings(args: argparse.Namespace):
    from silkjax.pipeline import FitSettings

    return FitSettings(
        distribution=args.distribution,
        specular=args.specular,
        fit_refractive_index=args.fit_refractive_index,
        align={"on": True, "off": False}.get(args.align, args.align),
        ps_method=args.ps_method,
        max_steps=args.max_steps,
        tile_rows=args.tile_rows,
        full_spectra=args.full_spectra,
        model=args.model,
        normals=args.normals,
        distant=getattr(args, "distant", False),
        solver=getattr(args, "solver", "auto"),
    )


def cmd_fit(args: argparse.Namespace) -> int:
    from silkjax.pipeline import PARTIAL, fit_capture
    from silkjax.pipeline.tables import summary_table

    if not os.path.exists(args.out) or os.path.isdir(args.out):
        check_writable(args.out)  # before the dataset's validation, not at the first write
    bars = TqdmProgress(not args.quiet)
    try:
        summary = fit_capture(
            args.dataset,
            args.out,
            _settings(args),
            force=args.force,
            progress=bars,
            echo=print,
            accept=args.accept,
        )
    except KeyboardInterrupt:
        bars.close()
        if os.path.isdir(os.path.join(args.out, PARTIAL)):
            print(
                f"silkjax fit: interrupted; finished tiles are kept in {args.out}/{PARTIAL}: run "
                "the same command again to resume",
                file=sys.stderr,
            )
            raise Interrupted from None
        raise
    print()
    print(summary_table(summary))
    if "--align" in summary.get("registration_note", ""):  # advice: repeated below the table
        print(summary["registration_note"])
    print(f"\nwrote the maps, previews and report to {args.out} (open {args.out}/report.html)")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from silkjax_cli import demo

    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise CLIError(f"{args.out}: is a file; expected a new folder for the dataset")
    if os.path.exists(args.out) and os.listdir(args.out):
        raise CLIError(f"{args.out}: exists and is not empty; a dataset is never overwritten")
    check_writable(args.out)
    s = demo.simulate(args.out, args)
    print(
        f"wrote a synthetic {args.weave} capture: {s['frames']} frames "
        f"({args.size[1]}x{args.size[0]} px, {args.views} views) to {args.out}; ground truth in "
        f"{args.out}/truth"
    )
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from silkjax_cli import demo

    return demo.run(args.out, args)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "spectral":
        from silkjax_cli import spectral_demo

        return spectral_demo.run(  # checks its folder first (and replaces its own earlier run)
            args.out, force=args.force, camera=args.camera, shot=args.noise
        )
    import json
    import tempfile

    from silkjax.pipeline import FitSettings, fit_capture
    from silkjax.pipeline.recovery import recovery, recovery_table
    from silkjax_cli import demo

    if args.bands is not None:
        raise CLIError(
            f"--bands {args.bands}: bench recovery fits both, six bands and plain RGB (3)"
        )
    if args.json:
        check_out(args.json, args.force)  # before minutes of work, not after
    weaves = ("satin", "twill") if args.weave == "all" else (args.weave,)
    cases = [(w, 6) for w in weaves] + [(weaves[0], 3)]  # plain RGB for comparison
    results = {}
    for i, (weave, bands) in enumerate(cases):
        args.weave, args.bands = weave, bands
        with (
            tempfile.TemporaryDirectory() as tmp,
            busy(f"[{i + 1}/{len(cases)}] simulating and fitting {weave}, {bands} bands"),
        ):
            ds, fd = os.path.join(tmp, "dataset"), os.path.join(tmp, "fit")
            demo.simulate(ds, args, quiet=True)
            fit_capture(ds, fd, FitSettings())
            r = recovery(ds, fd)
        results[f"{weave}, {bands} bands"] = r
        print(
            f"\n{weave}, {bands} bands ({'two-shot camera' if bands == 6 else 'plain RGB, no comb shot'}), "
            f"{args.size[1]}x{args.size[0]} px, {args.views} views, seed {args.seed}:"
        )
        print(recovery_table(r))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
        print(f"\nwrote {args.json}")
    return 0


def simulation_options(p: argparse.ArgumentParser, size: str = "256") -> None:
    p.add_argument(
        "--projection",
        choices=("rectified", "perspective"),
        default="rectified",
        help="rectified frames (default), or perspective: every frame through a 50 mm camera "
        "with lens distortion on the arm, ArUco markers around the sample, a point lamp at "
        "110 mm, ChArUco calibration shots and camera.json (see silkjax.io.perspective_sim); "
        "4 camera pixels per grid cell, so frames are ~11x the grid's width (2880x1920 at "
        "256): slow on a laptop, try --size 64 --views 12 first",
    )
    p.add_argument(
        "--size", type=size_arg, default=size_arg(size), help=f"N or WxH pixels (default {size})"
    )
    p.add_argument(
        "--weave", choices=("satin", "twill"), default="satin", help="weave (default satin)"
    )
    p.add_argument(
        "--views",
        type=_int_at_least(2),
        default=32,
        help="goniometric views (default 32), 2 shots each",
    )
    p.add_argument(
        "--ps-lights",
        type=_int_at_least(3),
        default=12,
        help="photometric-stereo lights (default 12)",
    )
    p.add_argument(
        "--noise", type=_noise_arg, default=0.005, help="shot noise at full scale (default 0.005)"
    )
    p.add_argument(
        "--camera", default="nikon5100", help="sensitivities: nikon5100, sigma_sdmerill, canon5dmk2"
    )
    p.add_argument("--illuminant", default="D65", help="light source (default D65)")
    p.add_argument(
        "--comb-shift",
        type=pair_arg,
        default=(0.0, 0.0),
        help="misregistration of the comb shot dy,dx in pixels",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--bands",
        type=int,
        choices=(3, 6),
        default=6,
        help="6 (open + comb shots, default) or 3 (plain RGB)",
    )
    p.add_argument(
        "--reflection",
        choices=("paper", "anisotropic"),
        default="paper",
        help="the sample's reflection: the paper's Torrance-Sparrow (default, reproducible) or "
        "an anisotropic sheen along the warp and weft fibres (fit it with --model anisotropic; "
        "truth/sheen.exr holds the fibre angles)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's subcommands to the `silkjax` parser."""
    f = sub.add_parser(
        "fit",
        help="spectra, normals and Torrance-Sparrow maps from a capture dataset",
        description="Run the whole pipeline on a capture dataset (docs/capture-format.md): chart "
        "calibration, spectra, lights from the ball, normals, the Torrance-Sparrow fit; writes EXR "
        "maps, previews and report.html. A killed run resumes when the same command is run again.",
    )
    f.add_argument("dataset", help="capture dataset folder (capture.toml, frames.csv, images)")
    f.add_argument("--out", required=True, help="output folder (never inside the dataset)")
    f.add_argument(
        "--force",
        action="store_true",
        help="start over: remove what an earlier fit wrote in the output folder (other files stay)",
    )
    f.add_argument(
        "--distribution",
        choices=("gaussian", "beckmann", "ggx"),
        default="gaussian",
        help="facet distribution (default: the paper's Gaussian)",
    )
    f.add_argument(
        "--specular",
        choices=("shared", "per_band"),
        default="shared",
        help="one neutral beta (default) or one per band",
    )
    g = f.add_mutually_exclusive_group()
    g.add_argument(
        "--fit-refractive-index",
        dest="fit_refractive_index",
        action="store_true",
        default=None,
        help="fit n per pixel",
    )
    g.add_argument(
        "--fixed-refractive-index",
        dest="fit_refractive_index",
        action="store_false",
        help="keep n fixed at the dataset's value",
    )
    f.add_argument(
        "--align",
        nargs="?",
        const="on",
        default="auto",
        choices=("auto", "on", "off"),
        help="translate the comb shots onto the open shots by the measured shift: auto (default) "
        "when it exceeds 0.25 px, on (also a bare --align) or off",
    )
    f.add_argument(
        "--ps-method",
        choices=("suv", "robust", "irls", "trimmed", "lstsq"),
        default="suv",
        help="photometric stereo: specular-free SUV with a trimmed grey fallback (default), or on "
        "the grey signal: robust (IRLS with a per-pixel shading curve), irls (without it), trimmed "
        "or plain least squares",
    )
    f.add_argument(
        "--max-steps",
        type=_int_at_least(1),
        default=50,
        help="Levenberg-Marquardt iteration limit (default 50)",
    )
    f.add_argument(
        "--tile-rows",
        type=_int_at_least(1),
        help="rows per tile (default: sized by memory, ~512 MiB a tile)",
    )
    f.add_argument(
        "--full-spectra", action="store_true", help="also write spectra.exr with 61 channels"
    )
    f.add_argument(
        "--model",
        default="paper",
        metavar="paper|NAME[,NAME]|auto",
        help="reflection model: the paper's Torrance-Sparrow (default, reproducible), a model of "
        "silkjax.models (ggx, sheen, anisotropic, ...), several chosen per pixel, or auto",
    )
    f.add_argument(
        "--normals",
        choices=("photometric", "refine"),
        default="photometric",
        help="photometric-stereo normals as they are (default), or refined inside the "
        "reflection fit from the highlights across the views",
    )
    f.add_argument(
        "--accept",
        type=_accept_arg,
        default=(),
        metavar="CHECK[,CHECK]",
        help="go on despite these plausibility checks: " + ", ".join(ACCEPTABLE),
    )
    f.add_argument(
        "--distant",
        action="store_true",
        help="perspective captures: one light and view direction per frame and no irradiance "
        "correction (the distant-light / orthographic approximation; default: each rectified "
        "pixel's own directions, 1/r^2 and the lamp's measured profile)",
    )
    f.add_argument(
        "--solver",
        choices=("auto", "batched", "native"),
        default="auto",
        help="Torrance-Sparrow fit kernel: auto (default: native where it covers the fit, else "
        "batched), batched (pure JAX, the reference) or native (the optional C++ kernel, built "
        "on first use; the paper's model, shared beta, fixed n, CPU)",
    )
    f.add_argument("--quiet", action="store_true", help="no progress bars")
    f.set_defaults(func=cmd_fit)

    sm = sub.add_parser(
        "simulate",
        help="write a synthetic woven-silk capture dataset with its ground truth",
        description="Simulate a capture of the woven silk sample (satin or twill, thread-shaped "
        "normals, varying beta and mu) through the two-shot camera, with chart, white, dark, "
        "ball and photometric-stereo frames, into a new dataset folder for `silkjax fit`; the "
        "ground truth goes to OUT/truth/ (which fit never reads).",
    )
    sm.add_argument("out", help="new dataset folder")
    simulation_options(sm)
    sm.set_defaults(func=cmd_simulate)

    d = sub.add_parser(
        "demo",
        help="simulate a woven silk capture, fit it, and print recovery of the ground truth",
        description="The whole pipeline on the built-in synthetic silk sample: simulate a "
        "capture into OUT/dataset, run `silkjax fit` into OUT/fit, print how well it recovers "
        "the ground truth (OUT/recovery.json). Running it again into the same folder replaces "
        "that folder's earlier demo.",
    )
    d.add_argument(
        "out", nargs="?", default="silkjax-demo", help="output folder (default: ./silkjax-demo)"
    )
    d.add_argument("--force", action="store_true", help="write into an existing output folder")
    simulation_options(d, "512")
    d.set_defaults(func=cmd_demo)


def register_bench(sub: argparse._SubParsersAction) -> None:
    """Add this module's later subcommands to the `silkjax` parser."""
    b = sub.add_parser(
        "bench",
        help="recovery of the synthetic sample's truth, or the 3- vs 6-band spectral comparison",
        description="recovery: simulate and fit satin, twill and a plain-RGB capture and print "
        "how well each recovers the ground truth; spectral: the chart-only comparison of six "
        "against three bands on held-out ColorChecker patches (of the options below it takes "
        "--out, --force, --camera and --noise; the others are recovery's).",
    )
    b.add_argument("what", choices=("recovery", "spectral"))
    b.add_argument(
        "--out",
        default="silkjax-bench-spectral",
        help="spectral: output folder (default ./silkjax-bench-spectral; a second run replaces "
        "what the first wrote there)",
    )
    b.add_argument(
        "--force",
        action="store_true",
        help="spectral: write into an existing folder; recovery: overwrite --json",
    )
    b.add_argument("--json", help="recovery: write the results to this JSON file")
    simulation_options(b)
    b.set_defaults(func=cmd_bench, weave="all")
    for a_ in b._actions:
        if a_.dest == "weave":
            a_.choices = ("satin", "twill", "all")
            a_.default = "all"
            a_.help = "weave, or all (default)"
        if a_.dest == "bands":  # recovery runs 6 bands and 3; a --bands would be ignored
            a_.default = None
            a_.help = argparse.SUPPRESS
