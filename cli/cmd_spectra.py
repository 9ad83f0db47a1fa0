"""`silkjax calibrate` and `silkjax spectra`: chart calibration and spectral estimation."""

from __future__ import annotations

import argparse

from cli.common import CLIError, band_list, check_out, floats


def cmd_calibrate(args: argparse.Namespace) -> int:
    check_out(args.out, args.force)
    import jax.numpy as jnp

    from silkjax import spectral
    from silkjax.io.calibration import save_calibration
    from silkjax.io.spectra import match_patches, read_responses_csv, read_spectra
    from silkjax.pipeline import tables as report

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
    check_out(args.out, args.force)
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


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's subcommands to the `silkjax` parser."""
    c = sub.add_parser("calibrate", help="calibrate spectral estimation on a colour chart")
    c.add_argument(
        "--responses", required=True, help="chart responses CSV: patch, then one column per band"
    )
    c.add_argument(
        "--reference", required=True, help="reference spectra: CSV (wavelength_nm, …) or CGATS"
    )
    c.add_argument(
        "--bands",
        type=band_list,
        help="expected bands, comma-separated (default: the CSV's columns)",
    )
    c.add_argument(
        "--noise-std",
        type=floats,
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
