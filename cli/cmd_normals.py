"""`silkjax normals`: photometric-stereo normals, albedo and height."""

from __future__ import annotations

import argparse
import os

from silkjax_cli.common import CLIError, busy, check_out_dir

KERNELS = ("auto", "jax", "native")
"""``--kernel`` choices."""


def _kernel(choice: str, method: str) -> str:
    """The kernel that runs: ``"auto"`` resolved (the native robust kernel where the method is
    ``robust``, JAX runs on a CPU and the kernel builds here; else ``"jax"``); ``"native"``
    checked (the robust method only; a kernel that cannot be built is an error)."""
    if choice not in KERNELS:
        raise CLIError(f"--kernel {choice!r}: choose one of {', '.join(KERNELS)}")
    if choice == "jax" or (choice == "auto" and method != "robust"):
        return "jax"
    if method != "robust":
        raise CLIError(
            f"--kernel native: only --method robust has a native kernel, not {method!r}; "
            "use --kernel jax or auto"
        )
    from silkjax import native, photometric

    if choice == "auto":
        return "jax" if photometric.native_problem(method) else "native"
    try:
        native.ps_require()
    except native.NativeUnavailableError as e:
        raise CLIError(f"--kernel native: {e}; use --kernel jax or auto") from None
    return "native"


def cmd_normals(args: argparse.Namespace) -> int:
    check_out_dir(args.out, args.force)
    import time

    import jax.numpy as jnp
    import numpy as np

    from silkjax import photometric
    from silkjax.io.images import write_exr
    from silkjax.io.ps import read_ps_folder, write_normal_map
    from silkjax.native import NativeUnavailableError
    from silkjax.pipeline import plots

    methods = getattr(photometric, "METHODS", ("lstsq", "robust"))
    if args.method not in methods:
        raise CLIError(f"--method {args.method!r}: choose one of {', '.join(methods)}")
    kernel = _kernel(args.kernel, args.method)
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
        try:
            lights = photometric.lights_from_ball(ball.images.mean(axis=3), ball.mask)
        except photometric.NotAMirrorBall as e:
            path = os.path.join(args.ball, ball.names[e.index])
            raise CLIError(f"{path}: {e.reason}") from None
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
    with busy(f"photometric stereo ({args.method}, {kernel} kernel) on {idx.size} pixels"):
        try:
            res = photometric.normals(
                np.asarray(Y, np.float32),
                np.asarray(lights, np.float32),
                method=args.method,
                kernel=kernel,
            )
        except NativeUnavailableError as e:
            raise CLIError(f"--kernel native: {e}; use --kernel jax or auto") from None
        res.normals.block_until_ready()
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
        f"normals for {n_valid} of {idx.size} masked pixels ({args.method}, {kernel} kernel); "
        f"{idx.size - n_valid} not valid (fewer than 3 usable lights)"
    )
    print(
        f"wrote normals.exr/.png, albedo.exr, valid.exr, height.exr, lights.txt, needle_map.png to {args.out} "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's subcommands to the `silkjax` parser."""
    n = sub.add_parser(
        "normals",
        help="photometric-stereo normals, albedo and height from images under known lights",
        description="Photometric stereo on a folder with one image per light and a mask "
        "(DiLiGenT's filenames.txt / light_directions.txt / light_intensities.txt layout, or a "
        "UW-style listing), lights from a file or calibrated from a mirrored-ball folder. Writes "
        "normals.exr/.png (x right, y up, z towards the camera), albedo.exr, valid.exr, "
        "height.exr, lights.txt and needle_map.png. Example input: `silkjax example normals DIR`.",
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
        default="robust",
        help="a method of silkjax.photometric.normals: lstsq (least squares), robust to shadows "
        "and highlights (default), or another the library offers (listed on a wrong name)",
    )
    n.add_argument(
        "--kernel",
        default="auto",
        help="photometric-stereo kernel: auto (default: the optional native C++ kernel for "
        "--method robust where it builds here, else JAX), jax, or native",
    )
    n.add_argument("--out", required=True, help="output folder")
    n.add_argument("--force", action="store_true", help="write into an existing output folder")
    n.set_defaults(func=cmd_normals)
