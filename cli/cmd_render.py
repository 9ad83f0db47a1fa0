"""`silkjax render` and `silkjax view`: the fitted maps rendered, offline or in a window."""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from silkjax_cli.common import CLIError, check_out, direction_arg


def read_render_maps(folder: str) -> dict:
    """:func:`silkjax.io.maps.read_maps` of a fit folder plus what coloured highlights need
    (:func:`silkjax.render.tint_maps`): ``calibration`` (the folder's ``calibration.json``, or
    None with ``calibration_note`` saying why it cannot be used) and, for a per-band β
    (``beta.exr`` with a channel per band), ``beta_bands`` ``(H, W, B)`` and ``bands``."""
    from silkjax.io.calibration import load_calibration
    from silkjax.io.errors import DataError
    from silkjax.io.images import read_image
    from silkjax.io.maps import read_maps

    m = read_maps(folder)
    check_render_maps(m, folder)
    with open(os.path.join(folder, "maps.json")) as f:
        doc = json.load(f)
    beta = doc["maps"].get("beta.exr", {}).get("channels", [])
    if len(beta) > 1 and all(c.startswith("beta.") for c in beta):
        m["beta_bands"] = read_image(os.path.join(folder, "beta.exr"), channels=beta)
        m["bands"] = tuple(c[len("beta.") :] for c in beta)
    path = os.path.join(folder, str(doc.get("calibration", "calibration.json")))
    m["calibration"] = None
    if not os.path.isfile(path):
        m["calibration_note"] = f"no {os.path.basename(path)} in {folder}"
    else:
        try:
            m["calibration"] = load_calibration(path)
        except DataError as e:
            m["calibration_note"] = str(e)
    return m


# (key of read_maps, file, what a valid pixel must hold, its test)
_MAP_RULES = (
    ("coefficients", "diffuse.exr", "finite values", lambda a: np.all(np.isfinite(a), axis=-1)),
    ("beta", "beta.exr", "beta >= 0", lambda a: a >= 0),
    ("mu", "mu.exr", "mu > 0", lambda a: a > 0),
    ("n", "n.exr", "n >= 1", lambda a: a >= 1),
    (
        "normals",
        "normals.exr",
        "unit vectors",
        lambda a: np.abs(np.linalg.norm(a, axis=-1) - 1.0) <= 1e-2,
    ),
)
# what an invalid pixel is given before rendering (it is then drawn black)
_BLANK = {"coefficients": 0.0, "beta": 0.0, "mu": 1.0, "n": 1.5}


def check_render_maps(m: dict, folder: str) -> None:
    """Check the maps of :func:`silkjax.io.maps.read_maps` for rendering, in place: every map
    the size of ``valid.exr``; at valid pixels finite, β >= 0, μ > 0, n >= 1 and unit
    normals, else a one-line error naming the file and the first pixel (x right, y down);
    invalid pixels (``valid.exr`` 0: not fitted, or outside the physical bounds) are given
    blank finite values and listed in ``m["invalid"]`` ``(H, W)`` bool, to be drawn black.
    NaN maps rendered to NaN (EXR) or silently black (PNG) images."""
    valid = np.asarray(m["valid"], bool)
    H, W = valid.shape
    for key, name, _, _ in _MAP_RULES:
        if np.shape(m[key])[:2] != (H, W):
            raise CLIError(
                f"{os.path.join(folder, name)}: {np.shape(m[key])[1]}x{np.shape(m[key])[0]} "
                f"pixels, expected {W}x{H} as valid.exr"
            )
    if "beta_bands" in m and np.shape(m["beta_bands"])[:2] != (H, W):
        raise CLIError(f"{os.path.join(folder, 'beta.exr')}: size differs from valid.exr")
    for key, name, what, ok in _MAP_RULES:
        with np.errstate(invalid="ignore"):
            bad = valid & ~ok(np.asarray(m[key], np.float64))
        if np.any(bad):
            y, x = np.argwhere(bad)[0]
            raise CLIError(
                f"{os.path.join(folder, name)}: {int(bad.sum())} valid pixel(s) without "
                f"{what}, the first at x={x}, y={y} (mark them 0 in valid.exr, or refit)"
            )
    mm = m.get("model_maps")
    if mm is not None:  # the model family: each valid pixel's chosen model's params.exr channels
        p, idx = np.asarray(mm["params"]), np.asarray(mm["model"])
        for k, model in enumerate(mm["models"]):
            for c, ch in enumerate(mm["channels"]):
                if not ch.startswith(model + "."):
                    continue
                bad = valid & (idx == k) & ~np.isfinite(p[..., c])
                if np.any(bad):  # was replaced silently by the parameter's lower bound
                    y, x = np.argwhere(bad)[0]
                    raise CLIError(
                        f"{os.path.join(folder, 'params.exr')}: channel {ch} is not finite at "
                        f"{int(bad.sum())} valid pixel(s) of model {model}, the first at x={x}, "
                        f"y={y} (mark them 0 in valid.exr, or refit)"
                    )
    inv = ~valid
    m["invalid"] = inv
    if np.any(inv):
        for key, v in _BLANK.items():
            m[key] = np.where(inv[..., None] if m[key].ndim == 3 else inv, v, m[key])
        m["normals"] = np.where(inv[..., None], np.float32([0, 0, 1]), m["normals"])
        if "beta_bands" in m:
            m["beta_bands"] = np.where(inv[..., None], 0.0, m["beta_bands"]).astype(np.float32)
        for key in ("coefficients", "beta", "mu", "n", "normals"):
            m[key] = np.asarray(m[key], np.float32)


def check_illuminant(E, cmfs, name: str) -> None:
    """An illuminant spectrum must be finite, non-negative and not black (an all-zero one
    rendered a NaN image: the white is normalised to Y = 1)."""
    E = np.asarray(E, np.float64)
    if not np.all(np.isfinite(E)) or np.any(E < 0):
        raise CLIError(f"{name}: the illuminant has negative or non-finite values, expected >= 0")
    if not np.sum(E * np.asarray(cmfs, np.float64)[:, 1]) > 0:
        raise CLIError(f"{name}: the illuminant has no power in the visible (Y = 0)")


def check_image_out(path: str) -> None:
    """Refuse, before rendering, an output name no image writer takes (no extension, .txt):
    the write failed after the work, naming a temporary file."""
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(path)
    if out is None:
        oiio.geterror()  # clear it
        ext = os.path.splitext(path)[1]
        raise CLIError(
            f"{path}: {'no file extension' if not ext else f'no image writer for {ext} files'}; "
            "expected .png or .tif (display), or .exr (linear)"
        )


def gl_context():
    """A headless OpenGL context for ``--gpu`` (EGL, else an X display, as
    :class:`silkjax.viewer.GPURenderer` tries them), or a one-line error saying what is missing
    (moderngl raised a bare ``Exception`` with a traceback)."""
    import moderngl

    try:
        return moderngl.create_standalone_context(backend="egl")
    except Exception as egl:
        try:
            return moderngl.create_standalone_context()
        except Exception as x11:
            raise CLIError(
                f"--gpu: no OpenGL context (EGL: {egl}; X11: {x11}): install Mesa's EGL "
                "(Debian: libegl1 libgl1-mesa-dri; ./dev does it when run as root), or drop "
                "--gpu for the JAX renderer"
            ) from None


def cmd_render(args: argparse.Namespace) -> int:
    check_out(args.out, args.force)
    check_image_out(args.out)
    if args.gpu and args.appearance != "none":
        raise CLIError("--appearance runs in the JAX reference renderer; drop --gpu")
    for opt, v in (("--scene-luminance", args.scene_luminance), ("--display-luminance", args.display_luminance)):  # fmt: skip
        if not (np.isfinite(v) and v > 0):  # 0 gave a NaN image through the appearance model
            raise CLIError(f"{opt} {v:g}: expected an adapting luminance > 0 (cd/m^2)")
    ctx = gl_context() if args.gpu else None  # before the maps are read

    import jax.numpy as jnp

    from silkjax import datasets, render
    from silkjax.geometry import direction
    from silkjax.io.images import write_exr, write_image
    from silkjax.io.spectra import read_spectra

    m = read_render_maps(args.maps)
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
    note = render.tint_note(m)
    L, V = (np.asarray(direction(*np.radians(a))) for a in (args.light, args.view))
    cm = datasets.cmfs()
    check_illuminant(E, cm, args.illuminant)
    linear = args.space == "linear" or args.out.lower().endswith(".exr")
    space = "srgb" if args.space == "linear" else args.space
    if args.gpu:
        from silkjax.viewer import GPURenderer

        g = GPURenderer.from_maps(m, ctx=ctx)
        img = g.render(L, V, E, cm, space=space, adaptation=args.adaptation, encode=not linear)
    else:
        maps = render.RenderMaps.from_maps(m)
        viewing, model = None, "cam16"
        if args.appearance != "none":  # the options were parsed and ignored: no mapping at all
            from silkjax.appearance import Viewing

            viewing = (
                Viewing(adapting_luminance=float(args.scene_luminance)),
                Viewing(adapting_luminance=float(args.display_luminance), surround=args.surround),
            )
            model = args.appearance
        img = np.asarray(
            render.render(
                maps,
                L,
                V,
                jnp.asarray(E, jnp.float32),
                jnp.asarray(cm, jnp.float32),
                space=space,
                adaptation=args.adaptation,
                encode=False,  # encoded below, once the clipped pixels are counted
                viewing=viewing,
                appearance_model=model,
            )
        )
        if not linear:
            from silkjax.colorimetry import srgb_encode

            out = np.any((img < 0.0) | (img > 1.0), axis=-1) & ~m["invalid"]
            img = np.asarray(srgb_encode(img))
            if np.any(out):  # the display cannot show them: said, not clipped silently
                clip = f"{int(out.sum())} pixel(s) ({100.0 * out.mean():.1f} %) outside the display's gamut or above its white, clipped"
                note = f"{note}; {clip}" if note else clip
    inv = m["invalid"]
    if np.any(inv):  # not fitted (valid.exr 0): black, never the blank values' colour
        img = np.where(inv[..., None], 0.0, img).astype(img.dtype)
        note = "; ".join(
            v for v in (note, f"{int(inv.sum())} invalid pixel(s) (valid.exr) drawn black") if v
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
    mm = m.get("model_maps")
    models = f", models {'/'.join(mm['models'])}" if mm else ""
    print(
        f"rendered {img.shape[1]}x{img.shape[0]} under {args.illuminant} ({space}{models}, "
        f"{'linear' if linear else 'encoded'}, {'GPU' if args.gpu else 'JAX reference'}"
        f"{'' if args.appearance == 'none' else ', ' + args.appearance + ' viewing conditions'}) -> {args.out}"
        + (f"; {note}" if note else "")
    )
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    if args.screenshot is not None:
        if args.frames is None:
            raise CLIError("--screenshot needs --frames N: the frame to record, then quit")
        check_out(args.screenshot, args.force)
        check_image_out(args.screenshot)
    if args.frames is not None and args.frames < 1:
        raise CLIError(f"--frames {args.frames}: expected a whole number >= 1")
    from silkjax_cli import view

    return view.run(
        args.maps, width=args.width, frames=args.frames, screenshot=args.screenshot, keys=args.keys
    )


def register(sub: argparse._SubParsersAction) -> None:
    """Add this module's subcommands to the `silkjax` parser."""
    r = sub.add_parser(
        "render",
        help="render fitted maps under a light, illuminant and display",
        description="Render the maps of `silkjax fit` (eq. 1 -> CIE XYZ -> chromatic adaptation -> "
        "display RGB) under an illuminant (by name or a spectrum CSV) for a light and a view "
        "direction in degrees; PNG for a display, EXR for linear sRGB. Maps of `silkjax fit "
        "--model` render each pixel's model (model.exr, params.exr). --gpu uses the moderngl "
        "renderer (headless EGL).",
    )
    r.add_argument("maps", help="output folder of silkjax fit")
    r.add_argument(
        "--illuminant",
        default="D65",
        help="illuminant name (A, D50, D65, F2, F11, LED-B1, ...) or spectrum CSV",
    )
    r.add_argument(
        "--light",
        type=direction_arg,
        default=(30.0, 0.0),
        help="light direction theta,phi in degrees (default 30,0)",
    )
    r.add_argument(
        "--view",
        type=direction_arg,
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
        choices=("cat02", "bradford", "none"),
        default="cat02",
        help="chromatic adaptation to the display white (none: the lamp's colour is kept)",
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

    v = sub.add_parser(
        "view",
        help="interactive real-time viewer of fitted maps (a window)",
        description="Open a window rendering the maps of `silkjax fit` in real time: drag to move "
        "the light (right button: orbit the camera), I next illuminant, S sRGB / Display P3, C "
        "flat sample / draped cloth, +/- drape, Q quit. --frames N --screenshot out.png records "
        "a frame and quits.",
    )
    v.add_argument("maps", help="output folder of silkjax fit")
    v.add_argument("--width", type=int, help="window size in pixels (default: up to 1024)")
    v.add_argument("--frames", type=int, help="quit after this many frames")
    v.add_argument("--screenshot", help="with --frames: write the last frame to this PNG")
    v.add_argument("--force", action="store_true", help="overwrite --screenshot")
    v.add_argument(
        "--keys", default="", help="keys pressed at start, e.g. CI (cloth, next illuminant)"
    )
    v.set_defaults(func=cmd_view)
