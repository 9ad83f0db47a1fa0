"""`silkjax calibrate-camera`: intrinsics and lens distortion from ChArUco board images."""

from __future__ import annotations

import argparse
import os

from silkjax_cli.common import CLIError, check_out

# silkjax.io.camera_calibration's DEFAULT_MAX_RMS and DEFAULT_MIN_VIEWS (not imported here:
# importing silkjax loads JAX, and `silkjax --help` must stay instant; a test pins them equal)
DEFAULT_MAX_RMS = 1.0
DEFAULT_MIN_VIEWS = 6
IMAGE_EXTENSIONS = (".png", ".tif", ".tiff", ".exr", ".jpg", ".jpeg", ".dng")


def cmd_calibrate_camera(args: argparse.Namespace) -> int:
    from silkjax.io import camera_calibration as cc
    from silkjax.io.errors import DataError
    from silkjax.io.images import read_image

    try:
        spec = cc.parse_board(args.board)
    except ValueError as e:
        raise CLIError(f"--board: {e}") from None
    out = args.out
    check_out(out, args.force)  # a new file (or --force) in a folder this user can write
    if args.min_views < 3:
        raise CLIError(f"--min-views {args.min_views}: at least 3 views are needed")
    from silkjax.io.raw import RAW_EXTENSIONS

    extensions = tuple(dict.fromkeys(IMAGE_EXTENSIONS + RAW_EXTENSIONS))
    paths = []
    for p in args.images:  # a folder stands for the images in it
        if os.path.isdir(p):
            found = sorted(
                os.path.join(p, f)
                for f in os.listdir(p)
                if os.path.splitext(f)[1].lower() in extensions
            )
            if not found:
                raise CLIError(f"{p}: a folder with no board images ({', '.join(extensions)})")
            paths += found
        else:
            paths.append(p)
    # one image named twice (a folder and a file in it) would be two views of one pose
    unique = {}
    for p in paths:
        unique.setdefault(os.path.realpath(p), p)
    if len(unique) < len(paths):
        print(f"{len(paths) - len(unique)} image(s) given twice: each used once")
    paths = list(unique.values())
    images = []
    for p in paths:
        try:
            im = read_image(p, colorspace="linear")
        except (OSError, RuntimeError) as e:
            raise CLIError(f"{p}: cannot read image ({e})") from None
        images.append((p, cc.to_gray8(im)))
    try:
        cal = cc.calibrate(images, spec, min_views=args.min_views, max_rms=args.max_rms)
    except DataError as e:  # "calibrate-camera: ..." where no one file is to blame
        msg = str(e)
        raise CLIError(msg.removeprefix("calibrate-camera: ")) from None
    fx, fy = cal.matrix[0, 0], cal.matrix[1, 1]
    print(
        f"{len(cal.per_image_rms_px)} of {len(images)} views used, board {spec.text()}, "
        f"{cal.image_size[0]}x{cal.image_size[1]} px"
    )
    print(f"{'image':<40} {'RMS px':>8}")
    for name, e in cal.per_image_rms_px.items():
        print(f"{os.path.basename(name):<40} {e:8.3f}")
    for name, why in cal.rejected.items():
        print(f"{os.path.basename(name):<40} {'skipped':>8}  ({why})")
    print(f"RMS reprojection error {cal.rms_px:.3f} px (limit {args.max_rms:g} px)")
    print(
        f"fx = {fx:.2f} px, fy = {fy:.2f} px, principal point ({cal.matrix[0, 2]:.2f}, "
        f"{cal.matrix[1, 2]:.2f}); distortion k1 k2 p1 p2 k3 = "
        + " ".join(f"{d:.5g}" for d in cal.distortion)
    )
    cc.write_camera(out, cal, force=args.force)
    print(f"wrote {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `calibrate-camera` to the `silkjax` parser."""
    c = sub.add_parser(
        "calibrate-camera",
        help="camera intrinsics and lens distortion from ChArUco board images",
        description="Detect a ChArUco board in every image (OpenCV), calibrate a pinhole camera "
        "with Brown-Conrady distortion (k1 k2 p1 p2 k3), print the RMS and per-image "
        "reprojection errors, and write camera.json (schema silkjax.camera/1) for a capture's "
        "[camera] calibration. Refuses too few usable views or an RMS above --max-rms.",
    )
    c.add_argument(
        "images",
        nargs="+",
        help="board images (any format silkjax reads), or folders of them (their .png, .tif, "
        ".exr, .jpg files)",
    )
    c.add_argument(
        "--board",
        required=True,
        help="COLSxROWS,square=MM,marker=MM[,dict=DICT_5X5_100] (squares, not inner corners)",
    )
    c.add_argument("--out", required=True, help="camera.json to write")
    c.add_argument(
        "--max-rms",
        type=float,
        default=DEFAULT_MAX_RMS,
        help=f"refuse an RMS reprojection error above this (px, default {DEFAULT_MAX_RMS:g})",
    )
    c.add_argument(
        "--min-views",
        type=int,
        default=DEFAULT_MIN_VIEWS,
        help=f"usable board views required (default {DEFAULT_MIN_VIEWS})",
    )
    c.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    c.set_defaults(func=cmd_calibrate_camera)
