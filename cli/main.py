"""The `silkjax` command.

Every command imports JAX and the kernels lazily, inside the command, so ``silkjax --help``
answers at once. Errors in users' data end the command with one sentence naming the file and
what to fix, and a non-zero exit status (2 for usage, 1 for data).
"""

from __future__ import annotations

import argparse
import os
import sys


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 1."""


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def _bands(text: str) -> list[str]:
    b = [x.strip() for x in text.split(",") if x.strip()]
    if not b:
        raise argparse.ArgumentTypeError("expected comma-separated band names, e.g. open.R,open.G")
    return b


def _check_out(path: str, force: bool) -> None:
    if os.path.exists(path) and not force:
        raise CLIError(f"{path}: already exists; pass --force to overwrite it")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise CLIError(f"{path}: folder {parent} does not exist")


def check_out_dir(path: str, force: bool) -> None:
    """An output folder must be new or empty unless --force: a run never mixes its files with
    another run's."""
    if os.path.exists(path) and os.listdir(path) and not force:
        raise CLIError(
            f"{path}: folder exists and is not empty; pass --force or choose another folder"
        )


def cmd_calibrate(args: argparse.Namespace) -> int:
    _check_out(args.out, args.force)
    import jax.numpy as jnp

    from cli import report
    from silkjax import spectral
    from silkjax.io.calibration import save_calibration
    from silkjax.io.spectra import match_patches, read_responses_csv, read_spectra

    resp = read_responses_csv(args.responses, args.bands)
    ref = read_spectra(args.reference)
    names, C, R = match_patches(resp, ref)
    noise = None
    if args.noise_std is not None:
        if len(args.noise_std) not in (1, len(resp.bands)):
            raise CLIError(
                f"--noise-std: give one value or {len(resp.bands)} (one per band), got "
                f"{len(args.noise_std)}"
            )
        noise = jnp.asarray(args.noise_std)
    cal = spectral.calibrate(
        jnp.asarray(C),
        jnp.asarray(R),
        noise_std=noise,
        n_basis=args.n_basis,
        ridge=args.ridge,
        degree=args.degree,
        bands=resp.bands,
    )
    save_calibration(args.out, cal, force=args.force)
    print(f"calibrated {len(names)} patches, {len(resp.bands)} bands ({', '.join(resp.bands)})")
    print(report.calibration_table(cal))
    print(f"wrote {args.out}")
    return 0


def cmd_spectra(args: argparse.Namespace) -> int:
    _check_out(args.out, args.force)
    import numpy as np

    from silkjax import spectral
    from silkjax.colorimetry import WAVELENGTHS
    from silkjax.io.calibration import load_calibration
    from silkjax.io.images import image_info, read_image, write_exr
    from silkjax.io.spectra import read_responses_csv, write_spectra_csv

    cal = load_calibration(args.calibration)
    if args.responses:
        resp = read_responses_csv(args.responses, cal.bands)
        S = np.asarray(spectral.estimate(cal, resp.values.astype(np.float32)))
        write_spectra_csv(args.out, resp.names, S, force=args.force)
        print(f"estimated {len(resp.names)} spectra -> {args.out}")
        return 0
    if not args.open:
        raise CLIError("give --responses CSV, or --open IMAGE (and --comb IMAGE for six bands)")
    shots = [("open", args.open)] + ([("comb", args.comb)] if args.comb else [])
    imgs = []
    for _shot, path in shots:
        info = image_info(path)
        if len(info.channels) < 3:
            raise CLIError(f"{path}: expected an RGB image, got channels {list(info.channels)}")
        rgb = ("R", "G", "B") if {"R", "G", "B"} <= set(info.channels) else info.channels[:3]
        imgs.append(read_image(path, colorspace=args.colorspace, channels=rgb))
    if len(imgs) == 2 and imgs[0].shape != imgs[1].shape:
        raise CLIError(
            f"{args.comb}: size {imgs[1].shape[:2]} differs from {args.open} {imgs[0].shape[:2]}"
        )
    bands = tuple(f"{s}.{c}" for s, _ in shots for c in "RGB")
    if bands != tuple(cal.bands):
        raise CLIError(
            f"{args.calibration}: calibrated for bands {list(cal.bands)}, the images give "
            f"{list(bands)}" + ("; add --comb" if len(cal.bands) == 6 and not args.comb else "")
        )
    stack = np.concatenate(imgs, axis=2)
    if not np.all(np.isfinite(stack)):
        bad = np.argwhere(~np.all(np.isfinite(stack), axis=2))
        raise CLIError(
            f"non-finite pixels in the input images, first at (row, col) {tuple(bad[0])}"
        )
    H = stack.shape[0]
    out = np.empty(stack.shape[:2] + (61,), np.float32)
    step = max(1, (1 << 20) // stack.shape[1])  # about a megapixel per call: bounded memory
    for y in range(0, H, step):
        out[y : y + step] = np.asarray(spectral.estimate(cal, stack[y : y + step]))
    names = [f"S{int(w)}" for w in WAVELENGTHS]
    write_exr(
        args.out, out, names, metadata={"silkjax:wavelengths_nm": "400:700:5"}, force=args.force
    )
    print(f"estimated {out.shape[0]}x{out.shape[1]} pixels x 61 wavelengths -> {args.out}")
    return 0


def cmd_normals(args: argparse.Namespace) -> int:
    check_out_dir(args.out, args.force)
    import time

    import jax.numpy as jnp
    import numpy as np

    from cli import plots
    from silkjax import photometric
    from silkjax.io.images import write_exr
    from silkjax.io.ps import read_ps_folder, write_normal_map

    t0 = time.perf_counter()
    data = read_ps_folder(args.images, lights=args.lights)
    K, H, W, C = data.images.shape
    print(
        f"read {K} images {W}x{H}x{C} from {args.images} ({int(data.mask.sum())} pixels in the mask)"
    )
    if args.ball:
        ball = read_ps_folder(args.ball)
        if ball.images.shape[0] != K:
            raise CLIError(
                f"{args.ball}: {ball.images.shape[0]} ball images for {K} object images (one per light, same order)"
            )
        if not ball.mask.any() or ball.mask.all():
            raise CLIError(
                f"{args.ball}: needs a mask image marking the ball (e.g. chrome.mask.tga)"
            )
        lights = photometric.lights_from_ball(ball.images.mean(axis=3), ball.mask)
        print(f"calibrated {K} light directions from the mirrored ball in {args.ball}")
    elif data.lights is not None:
        lights = data.lights
    else:
        raise CLIError(
            f"{args.images}: no light_directions.txt; give --lights FILE or --ball FOLDER"
        )
    grey = data.images @ (np.array([0.2989, 0.5870, 0.1140]) if C == 3 else np.full(C, 1 / C))
    idx = np.flatnonzero(data.mask.ravel())
    Y = grey.reshape(K, -1)[:, idx].T
    res = photometric.normals(
        jnp.asarray(Y, jnp.float32), jnp.asarray(lights, jnp.float32), method=args.method
    )
    nmap = np.zeros((H * W, 3), np.float32)
    nmap[:, 2] = 1.0
    nmap[idx] = np.asarray(res.normals)
    nmap = nmap.reshape(H, W, 3)
    albedo = np.zeros(H * W, np.float32)
    albedo[idx] = np.asarray(res.albedo)
    valid = np.zeros(H * W, bool)
    valid[idx] = np.asarray(res.valid)
    height = np.asarray(photometric.height_from_normals(jnp.asarray(nmap), jnp.asarray(data.mask)))
    os.makedirs(args.out, exist_ok=True)
    write_normal_map(os.path.join(args.out, "normals"), nmap, force=args.force)
    write_exr(os.path.join(args.out, "albedo.exr"), albedo.reshape(H, W), ["Y"], force=args.force)
    write_exr(
        os.path.join(args.out, "valid.exr"),
        valid.reshape(H, W).astype(np.float32),
        ["valid"],
        force=args.force,
    )
    write_exr(os.path.join(args.out, "height.exr"), height, ["Z"], force=args.force)
    np.savetxt(
        os.path.join(args.out, "lights.txt"),
        lights,
        fmt="%.6f",
        header="light directions used: x right, y up, z towards the camera",
    )
    plots.needle_map(os.path.join(args.out, "needle_map.png"), nmap, data.mask)
    n_valid = int(valid.sum())
    print(
        f"normals for {n_valid} of {idx.size} masked pixels ({args.method}); "
        f"{idx.size - n_valid} not valid (fewer than 3 usable lights)"
    )
    print(
        f"wrote normals.exr/.png, albedo.exr, valid.exr, height.exr, lights.txt, needle_map.png to {args.out} "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    return 0


def _settings(args: argparse.Namespace):
    from cli.pipeline import FitSettings

    return FitSettings(
        distribution=args.distribution,
        specular=args.specular,
        fit_refractive_index=args.fit_refractive_index,
        align=args.align,
        ps_method=args.ps_method,
        max_steps=args.max_steps,
        tile_rows=args.tile_rows,
        full_spectra=args.full_spectra,
    )


def cmd_fit(args: argparse.Namespace) -> int:
    from cli.fit_report import summary_table
    from cli.pipeline import PARTIAL, run_fit

    try:
        summary = run_fit(
            args.dataset,
            args.out,
            settings=_settings(args),
            force=args.force,
            show_progress=not args.quiet,
        )
    except KeyboardInterrupt:
        if os.path.isdir(os.path.join(args.out, PARTIAL)):
            print(
                f"silkjax fit: interrupted; finished tiles are kept in {args.out}/{PARTIAL}: run "
                "the same command again to resume",
                file=sys.stderr,
            )
        raise
    print()
    print(summary_table(summary))
    if summary.get("registration_note"):
        print(summary["registration_note"])
    print(f"\nwrote the maps, previews and report to {args.out} (open {args.out}/report.html)")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from cli import demo

    if os.path.exists(args.out) and os.listdir(args.out):
        raise CLIError(f"{args.out}: exists and is not empty; a dataset is never overwritten")
    s = demo.simulate(args.out, args)
    print(
        f"wrote a synthetic {args.weave} capture: {s['frames']} frames "
        f"({args.size[1]}x{args.size[0]} px, {args.views} views) to {args.out}; ground truth in "
        f"{args.out}/truth"
    )
    return 0


def cmd_capture(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rig.grbl import Grbl, GrblAlarm, GrblConnectionError, GrblError, GrblTimeout
    from rig.session import Session, SessionError, read_plan

    if args.example:
        from rig.plans import write_example_plan

        try:
            path = write_example_plan(args.example, size=args.size)
        except FileExistsError as e:
            raise CLIError(str(e)) from None
        print(f"wrote {path} (with chart_reference.csv and ball_mask.png); try:")
        print(
            f"  silkjax capture {path} --simulate --out my-capture && silkjax fit my-capture --out my-fit"
        )
        return 0
    if not args.plan or not args.out:
        raise CLIError("give PLAN.toml and --out DATASET (or --example DIR for an example plan)")
    plan = read_plan(args.plan)
    sim = None
    if args.simulate:
        from rig.sim import SimulatedGrbl
        from silkjax.io.synthetic import SimulationOptions, SyntheticScene

        conf = plan.doc.get("simulation", {})
        size = int(conf.get("size", 64))
        scene = SyntheticScene(
            SimulationOptions(
                size, size, weave=conf.get("weave", "satin"), seed=int(conf.get("seed", 0))
            )
        )
        for s in scene.shots:
            want = plan.doc.get("camera", {}).get("exposure", {}).get(s)
            if want is None or abs(float(want) - scene.exposure[s]) > 1e-9:
                raise CLIError(
                    f"{plan.path}: [camera] exposure.{s} = {want}: the simulated camera exposes the "
                    f"{s} shot for {scene.exposure[s]} s"
                )
        sim = SimulatedGrbl(axes=plan.rig["axes"], speed_factor=args.sim_speed).start()
        port = sim.port
    else:
        if not args.port:
            raise CLIError("give --port (e.g. /dev/ttyUSB0), or --simulate")
        port = args.port
    grbl = Grbl(
        port,
        axes=plan.rig["axes"],
        tolerance=float(plan.rig["tolerance"]),
        poll_interval=0.01 if sim else 0.1,
    )
    bar = tqdm(
        total=len(plan.frames), desc="capture", unit="frame", file=sys.stderr, disable=args.quiet
    )

    def progress(done, total, eta):
        bar.n = done
        bar.refresh()

    def prompt(message, frame):
        if sim is None and not args.yes:
            bar.clear()
            input(f"{message} (frame {frame.index + 1}: {frame.kind}), then press Enter ")

    from rig.camera import Gphoto2Camera, SimulatedCamera

    session = Session(
        plan,
        args.out,
        grbl,
        None,
        prompt=prompt,
        progress=progress,
        echo=lambda m: print(m, file=sys.stderr),
    )
    # the simulated camera renders what the session's arms and filter make it see
    session.camera = SimulatedCamera(scene, session.camera_state) if sim else Gphoto2Camera()
    try:
        summary = session.run(resume=args.resume)
    except (GrblConnectionError, GrblTimeout, GrblAlarm, GrblError) as e:
        raise CLIError(f"{e}; nothing was lost: run again with --resume") from None
    except SessionError as e:
        raise CLIError(str(e)) from None
    except KeyboardInterrupt:
        print(
            f"silkjax capture: interrupted; the frames taken are journalled in {args.out}: run "
            "the same command with --resume to continue",
            file=sys.stderr,
        )
        raise
    finally:
        bar.close()
        if sim is not None:
            sim.stop()
    if sim is not None and not os.path.exists(os.path.join(args.out, "truth")):
        scene.write_truth(args.out)
    print(
        f"captured {summary['taken']} frames ({summary['resumed']} already there) of "
        f"{summary['frames']} into {args.out} in {summary['seconds']:.0f} s; next: silkjax fit "
        f"{args.out} --out RESULTS"
    )
    return 0


def _direction_arg(text: str) -> tuple[float, float]:
    v = _floats(text)
    if len(v) != 2 or not 0 <= v[0] <= 90:
        raise argparse.ArgumentTypeError(
            f"expected theta,phi in degrees (theta from the normal, 0..90), got {text!r}"
        )
    return (v[0], v[1])


def cmd_render(args: argparse.Namespace) -> int:
    _check_out(args.out, args.force)

    import jax.numpy as jnp
    import numpy as np

    from silkjax import datasets, render
    from silkjax.geometry import direction
    from silkjax.io.images import write_exr, write_image
    from silkjax.io.maps import read_maps
    from silkjax.io.spectra import read_spectra

    m = read_maps(args.maps)
    if os.path.isfile(args.illuminant):
        t = read_spectra(args.illuminant)
        if t.values.shape[0] != 1:
            raise CLIError(
                f"{args.illuminant}: expected one spectrum column, got {t.values.shape[0]}"
            )
        E = np.asarray(t.values[0], np.float64)
    else:
        try:
            E = datasets.illuminant(args.illuminant)
        except ValueError:
            raise CLIError(
                f"--illuminant {args.illuminant!r}: not a file and not one of "
                f"{', '.join(datasets.illuminant_names())}"
            ) from None
    L, V = (np.asarray(direction(*np.radians(a))) for a in (args.light, args.view))
    cm = datasets.cmfs()
    linear = args.space == "linear" or args.out.lower().endswith(".exr")
    space = "srgb" if args.space == "linear" else args.space
    if args.gpu and args.appearance != "none":
        raise CLIError("--appearance runs in the JAX reference renderer; drop --gpu")
    if args.gpu:
        from silkjax.viewer import GPURenderer

        g = GPURenderer.from_maps(m)
        img = g.render(L, V, E, cm, space=space, adaptation=args.adaptation, encode=not linear)
    else:
        maps = render.RenderMaps.from_maps(m)
        img = np.asarray(
            render.render(
                maps,
                L,
                V,
                jnp.asarray(E, jnp.float32),
                jnp.asarray(cm, jnp.float32),
                space=space,
                adaptation=args.adaptation,
                encode=not linear,
            )
        )
    meta = {
        "silkjax:illuminant": args.illuminant,
        "silkjax:light_deg": f"{args.light}",
        "silkjax:view_deg": f"{args.view}",
        "silkjax:space": space,
    }
    if linear:
        write_exr(
            args.out,
            img,
            ["R", "G", "B"],
            metadata={**meta, "silkjax:encoding": "linear"},
            force=args.force,
        )
    else:
        write_image(
            args.out,
            img,
            bits=16 if args.out.lower().endswith((".tif", ".tiff")) else 8,
            metadata=meta,
            force=args.force,
        )
    print(
        f"rendered {img.shape[1]}x{img.shape[0]} under {args.illuminant} ({space}, "
        f"{'linear' if linear else 'encoded'}, {'GPU' if args.gpu else 'JAX reference'}) -> {args.out}"
    )
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from cli import view

    return view.run(
        args.maps, width=args.width, frames=args.frames, screenshot=args.screenshot, keys=args.keys
    )


def cmd_demo(args: argparse.Namespace) -> int:
    from cli import demo

    return demo.run(args.out, args)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "spectral":
        from cli import spectral_demo

        check_out_dir(args.out, args.force)
        return spectral_demo.run(args.out, force=args.force, camera=args.camera, shot=args.noise)
    import json
    import tempfile

    from cli import demo
    from cli.pipeline import FitSettings, run_fit
    from cli.recovery import recovery, recovery_table

    weaves = ("satin", "twill") if args.weave == "all" else (args.weave,)
    cases = [(w, 6) for w in weaves] + [(weaves[0], 3)]  # plain RGB for comparison
    results = {}
    for weave, bands in cases:
        args.weave, args.bands = weave, bands
        with tempfile.TemporaryDirectory() as tmp:
            ds, fd = os.path.join(tmp, "dataset"), os.path.join(tmp, "fit")
            demo.simulate(ds, args, quiet=True)
            run_fit(ds, fd, settings=FitSettings(), show_progress=False, echo=lambda *a: None)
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


def _size(text: str) -> tuple[int, int]:
    try:
        parts = [int(x) for x in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 16 or max(parts) > 16384:
        raise argparse.ArgumentTypeError(
            f"expected a size N or WxH between 16 and 16384 pixels, got {text!r}"
        )
    return (parts[1], parts[0])  # (height, width)


def _pair(text: str) -> tuple[float, float]:
    v = _floats(text)
    if len(v) != 2:
        raise argparse.ArgumentTypeError(f"expected two numbers dy,dx, got {text!r}")
    return (v[0], v[1])


def _simulation_options(p: argparse.ArgumentParser, size: str = "256") -> None:
    p.add_argument(
        "--size", type=_size, default=_size(size), help=f"N or WxH pixels (default {size})"
    )
    p.add_argument(
        "--weave", choices=("satin", "twill"), default="satin", help="weave (default satin)"
    )
    p.add_argument(
        "--views", type=int, default=32, help="goniometric views (default 32), 2 shots each"
    )
    p.add_argument(
        "--ps-lights", type=int, default=12, help="photometric-stereo lights (default 12)"
    )
    p.add_argument(
        "--noise", type=float, default=0.005, help="shot noise at full scale (default 0.005)"
    )
    p.add_argument(
        "--camera", default="nikon5100", help="sensitivities: nikon5100, sigma_sdmerill, canon5dmk2"
    )
    p.add_argument("--illuminant", default="D65", help="light source (default D65)")
    p.add_argument(
        "--comb-shift",
        type=_pair,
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


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    try:
        __version__ = version("silkjax")
    except PackageNotFoundError:
        __version__ = "unknown"
    p = argparse.ArgumentParser(
        prog="silkjax",
        description="Measure and reproduce the appearance of silk: spectral calibration of a "
        "two-shot six-band camera, reflection-model fitting, photometric stereo.",
    )
    p.add_argument("--version", action="version", version=f"silkjax {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    c = sub.add_parser("calibrate", help="calibrate spectral estimation on a colour chart")
    c.add_argument(
        "--responses", required=True, help="chart responses CSV: patch, then one column per band"
    )
    c.add_argument(
        "--reference", required=True, help="reference spectra: CSV (wavelength_nm, …) or CGATS"
    )
    c.add_argument(
        "--bands", type=_bands, help="expected bands, comma-separated (default: the CSV's columns)"
    )
    c.add_argument(
        "--noise-std",
        type=_floats,
        help="per-pixel noise std to regularise for: one value or one per band",
    )
    c.add_argument("--n-basis", type=int, help="PCA basis size (default: leave-one-out choice)")
    c.add_argument("--ridge", type=float, help="ridge strength (default: leave-one-out choice)")
    c.add_argument(
        "--degree", type=int, choices=(1, 2), help="feature order (default: leave-one-out choice)"
    )
    c.add_argument("--out", required=True, help="calibration JSON to write")
    c.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    c.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("spectra", help="estimate reflectance spectra with a calibration")
    s.add_argument("--calibration", required=True, help="calibration JSON from `silkjax calibrate`")
    s.add_argument("--responses", help="patch responses CSV -> spectra CSV")
    s.add_argument("--open", help="open-shot RGB image (EXR, 16-bit TIFF, PNG)")
    s.add_argument("--comb", help="comb-filter-shot RGB image")
    s.add_argument(
        "--colorspace",
        choices=("auto", "linear", "srgb"),
        default="auto",
        help="how to read integer images (auto: 8-bit is sRGB, 16-bit linear)",
    )
    s.add_argument(
        "--out", required=True, help="spectra CSV (patches) or multichannel EXR (images)"
    )
    s.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    s.set_defaults(func=cmd_spectra)

    n = sub.add_parser(
        "normals",
        help="photometric-stereo normals, albedo and height from images under known lights",
    )
    n.add_argument("--images", required=True, help="folder with one image per light (and a mask)")
    g = n.add_mutually_exclusive_group()
    g.add_argument(
        "--lights",
        help="light directions file (K rows x y z); default: the folder's light_directions.txt",
    )
    g.add_argument(
        "--ball",
        help="folder of mirrored-ball images under the same lights, with a mask: calibrates the lights",
    )
    n.add_argument(
        "--method",
        choices=("lstsq", "robust"),
        default="robust",
        help="least squares, or robust to shadows and highlights (default)",
    )
    n.add_argument("--out", required=True, help="output folder")
    n.add_argument("--force", action="store_true", help="write into an existing output folder")
    n.set_defaults(func=cmd_normals)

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
        "--force", action="store_true", help="overwrite a finished or foreign output folder"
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
        action="store_true",
        help="translate the comb shots onto the open shots by the measured shift",
    )
    f.add_argument(
        "--ps-method",
        choices=("suv", "robust", "lstsq"),
        default="suv",
        help="photometric stereo: specular-free SUV (default), robust or plain grey",
    )
    f.add_argument(
        "--max-steps", type=int, default=50, help="Levenberg-Marquardt iteration limit (default 50)"
    )
    f.add_argument("--tile-rows", type=int, help="rows per tile (default: about 16k pixels a tile)")
    f.add_argument(
        "--full-spectra", action="store_true", help="also write spectra.exr with 61 channels"
    )
    f.add_argument("--quiet", action="store_true", help="no progress bars")
    f.set_defaults(func=cmd_fit)

    sm = sub.add_parser(
        "simulate", help="write a synthetic woven-silk capture dataset with its ground truth"
    )
    sm.add_argument("out", help="new dataset folder")
    _simulation_options(sm)
    sm.set_defaults(func=cmd_simulate)

    d = sub.add_parser(
        "demo", help="simulate a woven silk capture, fit it, and print recovery of the ground truth"
    )
    d.add_argument(
        "out", nargs="?", default="silkjax-demo", help="output folder (default: ./silkjax-demo)"
    )
    d.add_argument("--force", action="store_true", help="write into an existing output folder")
    _simulation_options(d, "512")
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("render", help="render fitted maps under a light, illuminant and display")
    r.add_argument("maps", help="output folder of silkjax fit")
    r.add_argument(
        "--illuminant",
        default="D65",
        help="illuminant name (A, D50, D65, F2, F11, LED-B1, ...) or spectrum CSV",
    )
    r.add_argument(
        "--light",
        type=_direction_arg,
        default=(30.0, 0.0),
        help="light direction theta,phi in degrees (default 30,0)",
    )
    r.add_argument(
        "--view",
        type=_direction_arg,
        default=(0.0, 0.0),
        help="view direction theta,phi in degrees (default 0,0)",
    )
    r.add_argument(
        "--space",
        choices=("srgb", "display-p3", "linear"),
        default="srgb",
        help="display space (linear: linear sRGB EXR)",
    )
    r.add_argument(
        "--adaptation",
        choices=("cat02", "bradford"),
        default="cat02",
        help="chromatic adaptation to the display white",
    )
    r.add_argument(
        "--appearance",
        choices=("none", "cam16", "ciecam02"),
        default="none",
        help="map the scene's viewing conditions to the display's through a colour appearance model",
    )
    r.add_argument(
        "--scene-luminance",
        type=float,
        default=318.3,
        help="scene adapting luminance, cd/m^2 (default 318.3: 1000 lx)",
    )
    r.add_argument(
        "--display-luminance",
        type=float,
        default=64.0,
        help="display adapting luminance, cd/m^2 (default 64)",
    )
    r.add_argument(
        "--surround",
        choices=("average", "dim", "dark"),
        default="dim",
        help="the display's surround (default dim)",
    )
    r.add_argument("--gpu", action="store_true", help="render with the GPU (moderngl) renderer")
    r.add_argument("--out", required=True, help="image to write (.png, .tif, or .exr for linear)")
    r.add_argument("--force", action="store_true", help="overwrite --out")
    r.set_defaults(func=cmd_render)

    v = sub.add_parser("view", help="interactive real-time viewer of fitted maps (a window)")
    v.add_argument("maps", help="output folder of silkjax fit")
    v.add_argument("--width", type=int, help="window size in pixels (default: up to 1024)")
    v.add_argument("--frames", type=int, help="quit after this many frames")
    v.add_argument("--screenshot", help="with --frames: write the last frame to this PNG")
    v.add_argument(
        "--keys", default="", help="keys pressed at start, e.g. CI (cloth, next illuminant)"
    )
    v.set_defaults(func=cmd_view)

    cp = sub.add_parser(
        "capture",
        help="run a capture plan on the goniometer (GRBL) and camera into a dataset",
        description="Execute a capture plan (TOML) into a capture dataset: moves the arms, "
        "switches the comb filter, takes and journals every frame; --resume continues an "
        "interrupted capture without retaking frames.",
    )
    cp.add_argument("plan", nargs="?", help="capture plan TOML")
    cp.add_argument("--out", help="dataset folder to write")
    cp.add_argument("--port", help="GRBL serial port or pyserial URL (e.g. /dev/ttyUSB0)")
    cp.add_argument("--camera", choices=("gphoto2",), default="gphoto2", help="camera backend")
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

    b = sub.add_parser(
        "bench",
        help="recovery of the synthetic sample's truth, or the 3- vs 6-band spectral comparison",
    )
    b.add_argument("what", choices=("recovery", "spectral"))
    b.add_argument("--out", default="silkjax-bench-spectral", help="spectral: output folder")
    b.add_argument("--force", action="store_true", help="spectral: write into an existing folder")
    b.add_argument("--json", help="recovery: write the results to this JSON file")
    _simulation_options(b)
    b.set_defaults(func=cmd_bench, weave="all")
    for a_ in b._actions:
        if a_.dest == "weave":
            a_.choices = ("satin", "twill", "all")
            a_.default = "all"
            a_.help = "weave, or all (default)"
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    from cli.xla import tune_xla

    tune_xla()  # before the command imports JAX
    from cli.pipeline import PipelineError

    try:
        return int(args.func(args) or 0)
    except CLIError as e:
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except RuntimeError as e:  # rig errors (SessionError, GrblError, …) carry their sentence
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except PipelineError as e:
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except FileExistsError as e:
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except ValueError as e:  # DataError and kernel argument errors name the file or argument
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"silkjax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
