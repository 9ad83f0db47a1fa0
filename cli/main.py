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


def cmd_demo(args: argparse.Namespace) -> int:
    from cli import demo

    return demo.run(args.out, force=args.force, camera=args.camera, shot=args.noise)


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

    d = sub.add_parser(
        "demo", help="simulate the two-shot camera on reference charts and compare 3 vs 6 bands"
    )
    d.add_argument(
        "out", nargs="?", default="silkjax-demo", help="output folder (default: ./silkjax-demo)"
    )
    d.add_argument(
        "--camera",
        default="nikon5100",
        help="simulated camera: nikon5100, sigma_sdmerill, canon5dmk2",
    )
    d.add_argument(
        "--noise", type=float, default=0.005, help="shot noise relative to white (default 0.005)"
    )
    d.add_argument("--force", action="store_true", help="write into an existing output folder")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    from cli.xla import tune_xla

    tune_xla()  # before the command imports JAX
    try:
        return int(args.func(args) or 0)
    except CLIError as e:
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
