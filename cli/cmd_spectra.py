"""`silkjax calibrate` and `silkjax spectra`: chart calibration and spectral estimation."""

from __future__ import annotations

import argparse

from silkjax_cli.common import (
    CLIError,
    band_list,
    busy,
    check_out,
    nonneg_float,
    nonneg_floats,
    positive_int,
)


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
    if ref.scale != 1.0:
        print(f"{args.reference}: reflectances in percent (values above 2), divided by 100")
    noise = None
    if args.noise_std is not None:
        if len(args.noise_std) not in (1, len(resp.bands)):
            raise CLIError(
                f"--noise-std: give one value or {len(resp.bands)} (one per band), got "
                f"{len(args.noise_std)}"
            )
        noise = jnp.asarray(args.noise_std)
    with busy(f"calibrating on {len(names)} patches (leave-one-out choice of basis, ridge, order)"):
        cal = spectral.calibrate(
            jnp.asarray(C),
            jnp.asarray(R),
            noise_std=noise,
            n_basis=args.n_basis,
            ridge=args.ridge,
            degree=args.degree,
            bands=resp.bands,
        )
        cal.weights.block_until_ready()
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
    from silkjax.io.images import RowWriter, check_exr_compression
    from silkjax.io.spectra import check_responses, read_responses_csv, write_spectra_csv

    cal = load_calibration(args.calibration)
    if args.responses:
        images = [f"--{o.replace('_', '-')}" for o in ("open", "comb", "dark", "white",
                  "exposure", "white_exposure") if getattr(args, o) is not None]  # fmt: skip
        if images:
            raise CLIError(
                f"{' '.join(images)}: apply to images, not to --responses (give one or the other)"
            )
        if args.compression is not None:
            raise CLIError("--compression: applies to an EXR of images (--open), not a CSV")
        resp = read_responses_csv(args.responses, cal.bands)
        check_responses(resp, live_columns=False)
        S = np.asarray(spectral.estimate(cal, resp.values.astype(np.float32)))
        write_spectra_csv(args.out, resp.names, S, force=args.force)
        print(f"estimated {len(resp.names)} spectra -> {args.out}")
        return 0
    if not args.open:
        raise CLIError("give --responses CSV, or --open IMAGE (and --comb IMAGE for six bands)")
    if not args.out.lower().endswith(".exr"):
        raise CLIError(
            f"--out {args.out}: spectra of images are written as a 61-channel OpenEXR; give a "
            "name ending in .exr (a CSV is for --responses)"
        )
    try:
        compression = check_exr_compression(args.out, args.compression or "none")
    except ValueError as e:
        raise CLIError(f"--compression: {e}") from None
    shots = [("open", args.open)] + ([("comb", args.comb)] if args.comb else [])
    bands = tuple(f"{s}.{c}" for s, _ in shots for c in "RGB")
    if bands != tuple(cal.bands):
        raise CLIError(
            f"{args.calibration}: calibrated for bands {list(cal.bands)}, the images give "
            f"{list(bands)}" + ("; add --comb" if len(cal.bands) == 6 and not args.comb else "")
        )
    corr = _corrections(args, [s for s, _ in shots])
    _distinct_inputs(shots, corr)
    imgs = []
    for i, (_shot, path) in enumerate(shots):
        img, integer = _read_rgb(path, args.colorspace)
        if imgs and img.shape != imgs[0].shape:
            raise CLIError(
                f"{path}: size {img.shape[:2]} differs from {args.open} {imgs[0].shape[:2]}"
            )
        if corr is None:
            if integer:
                raise CLIError(
                    f"{path}: integer image (raw camera values?): give --dark, --white and "
                    "--exposure to correct it, or a float EXR of white-normalised reflectance "
                    "factors"
                )
            _check_reflectance(
                path, img, "give --dark, --white and --exposure to correct raw frames"
            )
        else:
            dark, white, t, t_white = (c[i] for c in corr)
            if integer:
                _warn_saturated(path, img, "their spectra are too low")
            img = _correct(
                img, dark, white, t, t_white, args.white_reflectance, path, args.colorspace
            )
            _check_reflectance(
                path, img, "after the dark/white correction: check --exposure and --white-exposure"
            )
        imgs.append(img)
    stack = np.concatenate(imgs, axis=2)
    del imgs
    H, W = stack.shape[:2]
    names = [f"S{int(w)}" for w in WAVELENGTHS]
    # bands of rows of about SPECTRA_CHUNK_PX pixels, each estimated and written straight to
    # the file: no (H, W, 61) array in memory (4 GiB at 4096^2), no copy out of JAX's result,
    # and one compiled shape (the last band padded to the same rows)
    step = max(1, min(H, SPECTRA_CHUNK_PX // W))
    with (
        RowWriter(
            args.out,
            W,
            H,
            names,
            metadata={"silkjax:wavelengths_nm": "400:700:5"},
            force=args.force,
            compression=compression,
        ) as out,
        busy(f"estimating spectra of {H}x{W} pixels and writing {args.out}"),
    ):
        for y in range(0, H, step):
            band = stack[y : y + step]
            n = band.shape[0]
            if n < step:
                band = np.concatenate([band, np.zeros((step - n,) + band.shape[1:], band.dtype)])
            out.write_rows(np.asarray(spectral.estimate(cal, band))[:n])
    print(f"estimated {H}x{W} pixels x 61 wavelengths -> {args.out}")
    return 0


SPECTRA_CHUNK_PX = 1 << 16
"""Pixels per `silkjax spectra` call of :func:`silkjax.spectral.estimate` (rounded to whole
rows): 65 536 is the fastest of 16 384 … 2^20 in benchmarks/bench_spectral.py on 2 cores, and
the band's 16 MiB of spectra stay in cache until they are written."""


_FLOAT_FORMATS = ("half", "float", "double")


def _read_rgb(path: str, colorspace: str):
    """(H, W, 3) float32 pixels of an RGB image and whether the file stores integers."""
    import numpy as np

    from silkjax.io.images import image_info, read_image, rgb_channels

    info = image_info(path)
    img = read_image(path, colorspace=colorspace, channels=rgb_channels(path, info.channels))
    bad = ~np.all(np.isfinite(img), axis=2)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        raise CLIError(
            f"{path}: {int(bad.sum())} non-finite pixel(s), the first at (row, col) ({r}, {c})"
        )
    return img, info.format not in _FLOAT_FORMATS


def _check_reflectance(path: str, img, hint: str) -> None:
    """A float image given without --white must hold white-normalised reflectance factors."""
    import numpy as np

    lo, hi = (float(v) for v in np.percentile(img, [0.1, 99.9]))
    if hi > 3.0 or lo < -0.1:
        raise CLIError(
            f"{path}: values {lo:.3g}..{hi:.3g} are not white-normalised reflectance factors "
            f"(about 0..1.5): {hint}"
        )


def _per_shot(text: str | None, n: int, option: str, kind):
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if len(parts) == 1:
        parts = parts * n
    if len(parts) != n:
        raise CLIError(f"{option}: give one value or {n} (one per shot), got {len(parts)}")
    return [kind(option, p) for p in parts]


def _seconds(option: str, text: str) -> float:
    import math

    try:
        t = float(text)
    except ValueError:
        raise CLIError(f"{option}: {text!r} is not a number of seconds") from None
    if not (math.isfinite(t) and 1e-7 <= t <= 1e5):
        raise CLIError(f"{option}: {text!r} is not a plausible exposure (1e-7 to 1e5 s)")
    return t


def _corrections(args, shots: list[str]):
    """Per shot (dark, white, exposure, white exposure) from the options, or None."""
    n = len(shots)
    given = [o for o in ("dark", "white", "exposure") if getattr(args, o) is not None]
    if not given and args.white_exposure is None:
        return None
    if len(given) < 3:
        missing = [f"--{o}" for o in ("dark", "white", "exposure") if o not in given]
        raise CLIError(
            f"correcting raw frames needs --dark, --white and --exposure; missing {', '.join(missing)}"
        )
    if not 0 < args.white_reflectance <= 1.2:
        raise CLIError(
            f"--white-reflectance {args.white_reflectance:g}: expected the white reference's "
            "reflectance factor, in (0, 1.2] (e.g. 0.99 for PTFE)"
        )
    dark = _per_shot(args.dark, n, "--dark", lambda o, p: p)
    white = _per_shot(args.white, n, "--white", lambda o, p: p)
    t = _per_shot(args.exposure, n, "--exposure", _seconds)
    tw = _per_shot(args.white_exposure, n, "--white-exposure", _seconds) or t
    return dark, white, t, tw


SATURATION = 1.0 - 0.5 / 65535
"""Fraction of full scale at or above which a pixel of an integer frame is taken as clipped:
the file's top code (65535 of a 16-bit frame, 255 of an 8-bit one, a RAW file's white level),
where the true value is unknown."""


def _saturated(img):
    """Per pixel, whether any channel of an integer frame (full scale 1) is clipped."""
    import numpy as np

    return np.any(img >= SATURATION, axis=2)


def _first(mask) -> str:
    import numpy as np

    r, c = (int(v) for v in np.argwhere(mask)[0])
    return f"{int(mask.sum())} pixel(s), the first at (row, col) ({r}, {c})"


def _warn_saturated(path: str, img, consequence: str) -> None:
    import sys

    sat = _saturated(img)
    if sat.any():
        print(
            f"warning: {path}: {_first(sat)} at full scale (clipped): {consequence}",
            file=sys.stderr,
        )


def _distinct_inputs(shots, corr) -> None:
    """The sample images are files of their own: the open image given as --comb (or as a
    dark or white frame) would give plausible, wrong spectra."""
    import os

    seen = {os.path.realpath(p): f"--{s}" for s, p in reversed(shots)}
    if len(seen) < len(shots):
        raise CLIError(f"{shots[1][1]}: given as --open and as --comb; each shot is its own frame")
    # (a dark given as the white is refused below: no brighter than the dark)
    others = (
        [] if corr is None else [("--dark", p) for p in corr[0]] + [("--white", p) for p in corr[1]]
    )
    for role, p in others:
        if os.path.realpath(p) in seen:
            raise CLIError(
                f"{p}: given as {seen[os.path.realpath(p)]} and as {role}; a sample image is "
                "not a reference frame"
            )


def _correct(img, dark_path, white_path, t, t_white, r_white, path, colorspace="auto"):
    """Dark-subtracted, white-normalised, exposure-scaled reflectance factors (silkjax.preprocess).

    The dark and white frames are decoded like the image (`colorspace`): an 8-bit frame taken
    as sRGB in one and as linear in another would give every pixel a wrong reflectance."""
    import sys

    import numpy as np

    from silkjax import preprocess

    dark, _ = _read_rgb(dark_path, colorspace)
    white, white_integer = _read_rgb(white_path, colorspace)
    for p, a in ((dark_path, dark), (white_path, white)):
        if a.shape != img.shape:
            raise CLIError(f"{p}: size {a.shape[:2]} differs from {path} {img.shape[:2]}")
    if white_integer:
        # a clipped white under-states the level: every pixel there would read too bright
        sat = _saturated(white)
        if float(np.mean(sat)) > 0.001:
            raise CLIError(
                f"{white_path}: {_first(sat)} are saturated (at full scale, "
                f"{100 * float(np.mean(sat)):.1f} % of the frame): shoot the white reference "
                "with a shorter exposure (--white-exposure)"
            )
    else:
        sat = np.zeros(white.shape[:2], bool)
    dim = np.any(white <= dark, axis=2)
    if dim.any():
        # a white frame no brighter than the dark: the wrong file, or a failed exposure
        frac = float(np.mean(dim))
        if frac > 0.001:
            raise CLIError(
                f"{white_path}: not brighter than the dark frame {dark_path} in {100 * frac:.1f} % "
                "of the pixels: the wrong file, or a failed white exposure"
            )
    if (dim | sat).any():
        print(
            f"warning: {white_path}: {_first(dim | sat)} give no white level (saturated, or not "
            f"brighter than {dark_path}): their reflectance is set to 0",
            file=sys.stderr,
        )
    level = preprocess.white_level(white, dark, t_white, 1.0, r_white)
    level = np.where(sat[..., None], 0.0, np.asarray(level))  # normalise: 0 where not positive
    out = np.asarray(preprocess.normalise(img, dark, t, level), np.float32)
    return out


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's subcommands to the `silkjax` parser."""
    c = sub.add_parser(
        "calibrate",
        help="calibrate spectral estimation on a colour chart",
        description="Fit the map from camera responses to reflectance spectra on a colour chart: "
        "pairs chart responses (CSV: patch, then one column per band, white-normalised) with "
        "reference spectra (CSV wavelength_nm + one column per patch, or CGATS) by patch name, "
        "chooses basis size, ridge and feature order by leave-one-out, prints the LOO table and "
        "writes calibration.json. Example inputs: `silkjax example calibrate DIR`.",
    )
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
        type=nonneg_floats,
        help="per-pixel noise std to regularise for: one value or one per band (>= 0)",
    )
    c.add_argument(
        "--n-basis", type=positive_int, help="PCA basis size (default: leave-one-out choice)"
    )
    c.add_argument(
        "--ridge", type=nonneg_float, help="ridge strength >= 0 (default: leave-one-out choice)"
    )
    c.add_argument(
        "--degree", type=int, choices=(1, 2), help="feature order (default: leave-one-out choice)"
    )
    c.add_argument("--out", required=True, help="calibration JSON to write")
    c.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    c.set_defaults(func=cmd_calibrate)

    s = sub.add_parser(
        "spectra",
        help="estimate reflectance spectra with a calibration",
        description="Apply a calibration to patch responses (-> spectra CSV) or to an open and a "
        "comb image (-> 61-channel float EXR, channels S400 … S700). Images must be white-"
        "normalised reflectance factors (float EXR), or raw frames corrected here with --dark, "
        "--white and --exposure. Example inputs: `silkjax example spectra DIR`.",
    )
    s.add_argument("--calibration", required=True, help="calibration JSON from `silkjax calibrate`")
    s.add_argument("--responses", help="patch responses CSV -> spectra CSV")
    s.add_argument("--open", help="open-shot RGB image (EXR, 16-bit TIFF, PNG)")
    s.add_argument("--comb", help="comb-filter-shot RGB image")
    s.add_argument(
        "--dark", help="raw frames: dark frame (lens capped), one for both shots or OPEN,COMB"
    )
    s.add_argument(
        "--white", help="raw frames: white-reference frame, one for both shots or OPEN,COMB"
    )
    s.add_argument("--exposure", help="raw frames: exposure in seconds, T or T_OPEN,T_COMB")
    s.add_argument(
        "--white-exposure", help="raw frames: the white's exposure (default: --exposure)"
    )
    s.add_argument(
        "--white-reflectance",
        type=nonneg_float,
        default=1.0,
        help="reflectance factor of the white reference (default 1; e.g. 0.99 for PTFE)",
    )
    s.add_argument(
        "--colorspace",
        choices=("auto", "linear", "srgb"),
        default="auto",
        help="how to read integer images (auto: 8-bit is sRGB, 16-bit linear)",
    )
    s.add_argument(
        "--out", required=True, help="spectra CSV (patches) or multichannel EXR (images)"
    )
    s.add_argument(
        "--compression",
        default=None,
        help="EXR compression of the spectra, lossless: none (default), piz, zip, zips, rle, "
        "zip:1 … zip:9. Spectra of camera data carry its noise in the low bits: there zip saves "
        "~7 %% for 10-15x the writing time, piz ~25-30 %% for ~8x (a 4096^2 image is 4 GiB)",
    )
    s.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    s.set_defaults(func=cmd_spectra)
