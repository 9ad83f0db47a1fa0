"""`silkjax example NAME [DIR]`: a small, complete input for each command, to try it on.

Every example is simulated (silkjax's camera model: a Nikon D5100's sensitivities, the comb
filter, D65, noise), small enough to run in seconds, and written in the formats the command
reads from a real measurement:

- ``calibrate``: ``chart_rgb6.csv`` (white-normalised six-band responses of the 24 ColorChecker
  patches, noise 0.004) and ``chart_spectra.csv`` (their reference reflectances);
- ``spectra``: ``open.exr`` / ``comb.exr`` (corrected: white-normalised reflectance factors of a
  4 × 6 patch image), the same scene as raw 16-bit frames in ``raw/`` with a dark frame, white
  references and their exposures (``raw/exposures.txt``), ``patches.csv`` (responses of a few
  patches) and the ``calibrate`` example's chart files to make the calibration from;
- ``normals``: a photometric-stereo folder in DiLiGenT's layout (a matte sphere under 10 lights:
  16-bit PNGs, ``mask.png``, ``filenames.txt``, ``light_directions.txt``,
  ``light_intensities.txt``) and ``ball/``, a mirrored ball under the same lights;
- ``capture``: a capture plan for the simulated rig (``plan.toml`` and the files it names);
- ``fit``: a small synthetic capture dataset (``capture.toml``, ``frames.csv``, images);
- ``calibrate-camera``: 12 shots ``board_XX.png`` of a ChArUco board through the simulated
  rig's 50 mm lens (Brown–Conrady distortion, noise) at random poses, as the perspective simulator
  writes them into a capture's ``calibration/`` (the board's spec is in the printed command).
"""

from __future__ import annotations

import argparse
import os

from silkjax_cli.common import CLIError, busy, check_writable

EXAMPLES = ("calibrate", "spectra", "normals", "capture", "fit", "calibrate-camera")
BANDS = ("open.R", "open.G", "open.B", "comb.R", "comb.G", "comb.B")
NOISE = 0.004
EXPOSURE = {"open": 0.02, "comb": 0.05}  # seconds, frames and white references alike


def _system_matrix():
    import jax.numpy as jnp

    from silkjax import camera, datasets

    return camera.system_matrix(
        datasets.camera_sensitivities("nikon5100"),
        datasets.illuminant("D65"),
        jnp.stack([jnp.ones(61), camera.comb_filter()]),
    )


def _responses(spectra, rng):
    import numpy as np

    from silkjax import camera

    r = np.asarray(camera.responses(np.asarray(spectra, np.float32), _system_matrix()))
    return r + rng.normal(0.0, NOISE, r.shape)


def example_calibrate(d: str) -> list[str]:
    import numpy as np

    from silkjax import datasets
    from silkjax.io.spectra import write_responses_csv, write_spectra_csv

    names, cc = datasets.colorchecker()
    rng = np.random.default_rng(0)
    write_responses_csv(os.path.join(d, "chart_rgb6.csv"), names, _responses(cc, rng), BANDS)
    write_spectra_csv(os.path.join(d, "chart_spectra.csv"), names, cc)
    return [
        f"silkjax calibrate --responses {d}/chart_rgb6.csv --reference {d}/chart_spectra.csv "
        f"--bands {','.join(BANDS)} --noise-std {NOISE} --out cal.json"
    ]


def example_spectra(d: str) -> list[str]:
    import numpy as np

    from silkjax import datasets
    from silkjax.io.images import write_exr, write_image
    from silkjax.io.spectra import write_responses_csv

    rng = np.random.default_rng(1)
    names, cc = datasets.colorchecker()
    # the scene: the 24 patches in 4 rows of 6, 10 px each, with a little noise
    rows, cols, px = 4, 6, 10
    idx = np.arange(24).reshape(rows, cols).repeat(px, 0).repeat(px, 1)
    refl = _responses(cc, rng)[idx]  # (40, 60, 6) white-normalised reflectance factors
    refl = refl + rng.normal(0.0, NOISE, refl.shape)
    meta = {"silkjax:encoding": "white-normalised reflectance factors"}
    write_exr(os.path.join(d, "open.exr"), refl[..., :3].astype(np.float32), metadata=meta)
    write_exr(os.path.join(d, "comb.exr"), refl[..., 3:].astype(np.float32), metadata=meta)
    # the same scene as raw frames: dark level, vignetting, exposure, 16-bit quantisation
    H, W = idx.shape
    yy, xx = np.mgrid[0:H, 0:W]
    vignette = 1.0 - 0.25 * (((yy - H / 2) / H) ** 2 + ((xx - W / 2) / W) ** 2)
    os.makedirs(os.path.join(d, "raw"))
    dark = 0.02 + rng.normal(0.0, 0.0005, (H, W, 3))
    write_image(os.path.join(d, "raw", "dark.tif"), np.clip(dark, 0, 1), bits=16)
    for shot, sl in (("open", slice(0, 3)), ("comb", slice(3, 6))):
        t = EXPOSURE[shot]
        gain = (0.75 / t) * vignette[..., None] * (1.0 if shot == "open" else 1.3)  # per second
        white = dark + t * gain
        raw = dark + t * gain * refl[..., sl]
        write_image(os.path.join(d, "raw", f"white_{shot}.tif"), np.clip(white, 0, 1), bits=16)
        write_image(os.path.join(d, "raw", f"{shot}.tif"), np.clip(raw, 0, 1), bits=16)
    with open(os.path.join(d, "raw", "exposures.txt"), "w") as f:
        f.write(
            "# exposure in seconds of each raw frame (white references alike)\n"
            + "".join(f"{s} {t:g}\n" for s, t in EXPOSURE.items())
        )
    # a few patches to estimate (not chart patches) and a calibration to estimate them with
    pn, train = datasets.rawtoaces_training()
    pick = np.arange(0, 190, 19)
    write_responses_csv(
        os.path.join(d, "patches.csv"),
        [pn[i] for i in pick],
        _responses(train[pick], rng),
        BANDS,
    )
    calibrate = example_calibrate(d)  # the chart to calibrate on, written beside
    cal_ = "cal.json"
    return calibrate + [
        f"silkjax spectra --calibration {cal_} --responses {d}/patches.csv --out spectra.csv",
        f"silkjax spectra --calibration {cal_} --open {d}/open.exr --comb {d}/comb.exr "
        "--out spectra.exr",
        f"silkjax spectra --calibration {cal_} --open {d}/raw/open.tif --comb {d}/raw/comb.tif "
        f"--dark {d}/raw/dark.tif --white {d}/raw/white_open.tif,{d}/raw/white_comb.tif "
        f"--exposure {EXPOSURE['open']:g},{EXPOSURE['comb']:g} --out spectra-raw.exr",
    ]


def example_normals(d: str) -> list[str]:
    import numpy as np

    from silkjax import synthetic
    from silkjax.io.images import write_image

    rng = np.random.default_rng(2)
    H = W = 48
    K = 10
    az = np.radians(np.arange(K) * 360.0 / K)
    el = np.radians(np.where(np.arange(K) % 2 == 0, 40.0, 60.0))
    L = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    intens = 0.8 + 0.4 * rng.random(K)
    yy, xx = np.mgrid[0:H, 0:W]
    r = 0.42 * H
    nx, ny = (xx - (W - 1) / 2) / r, -(yy - (H - 1) / 2) / r
    mask = nx**2 + ny**2 < 1.0
    N = np.stack([nx, ny, np.sqrt(np.clip(1 - nx**2 - ny**2, 0, 1))], axis=-1)
    albedo = np.array([0.7, 0.5, 0.35])  # a warm matte sphere
    ball = os.path.join(d, "ball")
    os.makedirs(ball)
    names = []
    for k in range(K):
        shade = np.clip(N @ L[k], 0, None)[..., None] * albedo * intens[k] * 0.9
        img = np.where(mask[..., None], shade, 0.0) + rng.normal(0, 0.002, (H, W, 3))
        names.append(f"{k + 1:03d}.png")
        write_image(os.path.join(d, names[-1]), np.clip(img, 0, 1), bits=16)
        b, bmask = synthetic.mirror_ball(H, W, L[k])
        write_image(
            os.path.join(ball, names[-1]), np.clip(b, 0, 1)[..., None] * np.ones(3), bits=16
        )
    write_image(os.path.join(d, "mask.png"), mask.astype(float)[..., None] * np.ones(3), bits=8)
    write_image(os.path.join(ball, "mask.png"), bmask.astype(float)[..., None] * np.ones(3), bits=8)
    with open(os.path.join(d, "filenames.txt"), "w") as f:
        f.write("".join(n + "\n" for n in names))
    np.savetxt(os.path.join(d, "light_directions.txt"), L, fmt="%.6f")
    np.savetxt(os.path.join(d, "light_intensities.txt"), np.repeat(intens[:, None], 3, 1), "%.6f")
    with open(os.path.join(ball, "filenames.txt"), "w") as f:
        f.write("".join(n + "\n" for n in names))
    return [
        f"silkjax normals --images {d} --out {_beside(d, 'normals')}",
        f"silkjax normals --images {d} --ball {d}/ball --out {_beside(d, 'normals-from-ball')}",
    ]


def example_capture(d: str) -> list[str]:
    from silkjax_rig.plans import write_example_plan

    os.rmdir(d)  # write_example_plan makes it
    write_example_plan(d)  # 64x64 frames, as `silkjax capture --example`
    return [f"silkjax capture {d}/plan.toml --simulate --out {_beside(d, 'capture')}"]


def example_fit(d: str) -> list[str]:
    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    write_synthetic_capture(d, SimulationOptions(64, 64))  # a smaller ball misplaces the lights
    return [f"silkjax fit {d} --out {_beside(d, 'fit')}"]


def example_calibrate_camera(d: str) -> list[str]:
    import numpy as np

    from silkjax.io.images import write_image
    from silkjax.io.perspective import calibration_poses, render_board_shot, subpixel_rays
    from silkjax.io.perspective_sim import Rig
    from silkjax.io.synthetic import SimulationOptions

    rig = Rig(SimulationOptions(64, 64, projection="perspective"))
    n = int(rig.settings["calibration_shots"])
    rays = subpixel_rays(rig.camera, 3)
    for i, (R, t) in enumerate(calibration_poses(rig.board, rig.camera, n, seed=5)):
        img = render_board_shot(rig.board, rig.camera, R, t, noise=0.003, seed=i, rays=rays)
        write_image(os.path.join(d, f"board_{i:02d}.png"), img.astype(np.float32), bits=16)
    spec = rig.board.text()
    return [f"silkjax calibrate-camera {d} --board {spec} --out camera.json"]


def _beside(d: str, what: str) -> str:
    """An output folder named after the example's folder (``sphere`` -> ``sphere-normals``), so
    the printed lines do not collide with another example's outputs in the same folder."""
    return f"{os.path.normpath(d)}-{what}"


def cmd_example(args: argparse.Namespace) -> int:
    d = args.dir or f"example-{args.name}"
    if os.path.exists(d) and (not os.path.isdir(d) or os.listdir(d)):
        raise CLIError(f"{d}: exists and is not an empty folder; choose another folder")
    parent = os.path.dirname(os.path.abspath(d))
    if not os.path.isdir(parent):
        raise CLIError(f"{d}: folder {parent} does not exist")
    check_writable(d)
    make = globals()[f"example_{args.name.replace('-', '_')}"]
    os.makedirs(d, exist_ok=True)
    try:
        with busy(f"writing the {args.name} example into {d}"):
            commands = make(d)
    except BaseException:
        import shutil

        shutil.rmtree(d, ignore_errors=True)  # nothing half-written is left behind
        raise
    print(f"wrote an example input for `silkjax {args.name}` to {d}; try:")
    for c in commands:
        print(f"  {c}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `silkjax example` to the `silkjax` parser."""
    e = sub.add_parser(
        "example",
        help="write a small example input for a command (calibrate, spectra, normals, ...)",
        description="Write a small, complete, simulated input for a command into DIR (new or "
        "empty; default ./example-NAME) and print the command lines that use it. calibrate: "
        "chart responses and reference spectra; spectra: corrected open/comb images, the same "
        "as raw frames with dark and white frames, patch responses and a chart; normals: "
        "a photometric-stereo folder and a mirrored-ball folder; capture: a capture plan for "
        "the simulated rig; fit: a small capture dataset; calibrate-camera: ChArUco board "
        "shots through a simulated lens.",
    )
    e.add_argument("name", choices=EXAMPLES, help="the command to write an input for")
    e.add_argument("dir", nargs="?", help="new folder to write it into (default ./example-NAME)")
    e.set_defaults(func=cmd_example)
