"""`silkjax bench spectral`: the two-shot six-band camera against plain RGB, on built-in data.

A camera with real measured sensitivities (default Nikon D5100) under D65 is simulated with and
without silkjax's comb filter. Both cameras are calibrated on the 190 rawtoaces training spectra
(regularised for the pixel noise) and tested on the held-out 24 ColorChecker patches with shot
noise, then calibrated on the 24 ColorChecker patches alone and tested on the 99 CIE 2017 colour
evaluation samples. Prints the accuracy table and writes, into the output folder, the six-band
calibration, the figures (estimated vs reference spectra, as the source paper's Fig. 6a) and a
machine-readable ``results.json``.
"""

from __future__ import annotations

import json
import os
import time

SHOWN_PATCHES = ("red", "green", "blue", "yellow", "magenta", "cyan")


def experiment(
    camera: str = "nikon5100", shot: float = 0.005, draws: int = 8, seed: int = 0
) -> dict:
    """Run the 3- vs 6-band comparison; returns arrays and metrics (no I/O)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from silkjax import camera as cam
    from silkjax import datasets, spectral

    q = datasets.camera_sensitivities(camera)
    E = datasets.illuminant("D65")
    _, train = datasets.rawtoaces_training()
    cc_names, cc = datasets.colorchecker()
    _, cie = datasets.cie2017_samples()
    A6 = cam.system_matrix(q, E, np.stack([np.ones(61), np.asarray(cam.comb_filter())]))
    keys = jax.random.split(jax.random.PRNGKey(seed), draws)
    out: dict = {"camera": camera, "shot_noise": shot, "draws": draws, "patches": cc_names}
    for name, A, bands in (
        ("3-band", A6[:3], cam.band_names(("open",))),
        ("6-band", A6, cam.band_names()),
    ):
        c_train = cam.responses(train, A)
        noise = shot * jnp.sqrt(jnp.mean(c_train, axis=0))
        cal = spectral.calibrate(c_train, jnp.asarray(train), noise_std=noise, bands=bands)
        clean = cam.responses(cc, A)
        noisy = jax.vmap(lambda k, c=clean: cam.add_noise(k, c, shot=shot))(keys)
        est = spectral.estimate(cal, noisy)  # (draws, 24, 61)
        de = spectral.delta_e00(est, cc)
        cal24 = spectral.calibrate(clean, jnp.asarray(cc), bands=bands)
        est_cie = spectral.estimate(cal24, cam.responses(cie, A))
        out[name] = {
            "calibration": cal,
            "estimates": np.asarray(est[0]),
            "rmse": float(jnp.mean(spectral.rmse(est, cc))),
            "gfc": float(jnp.mean(spectral.gfc(est, cc))),
            "delta_e00_mean": float(jnp.mean(de)),
            "delta_e00_max": float(jnp.max(jnp.mean(de, axis=0))),
            "cie2017_delta_e00_mean": float(jnp.mean(spectral.delta_e00(est_cie, cie))),
            "cie2017_rmse": float(jnp.mean(spectral.rmse(est_cie, cie))),
        }
    out["reference"] = np.asarray(cc)
    out["rmse_reduction"] = 1.0 - out["6-band"]["rmse"] / out["3-band"]["rmse"]
    return out


def plot(result: dict, path: str) -> None:
    """Estimated vs reference spectra for a few ColorChecker patches (Fig. 6a style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from silkjax.colorimetry import WAVELENGTHS

    names = list(result["patches"])
    fig, axes = plt.subplots(2, 3, figsize=(11, 6), sharex=True, sharey=True)
    for ax, patch in zip(axes.ravel(), SHOWN_PATCHES):
        i = names.index(patch)
        ax.plot(WAVELENGTHS, result["reference"][i], "k-", lw=2, label="reference")
        ax.plot(
            WAVELENGTHS,
            result["3-band"]["estimates"][i],
            "--",
            color="tab:orange",
            label="3-band (RGB)",
        )
        ax.plot(
            WAVELENGTHS,
            result["6-band"]["estimates"][i],
            "-",
            color="tab:blue",
            label="6-band (two-shot)",
        )
        ax.set_title(patch)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("wavelength (nm)")
    for ax in axes[:, 0]:
        ax.set_ylabel("reflectance")
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.suptitle(
        f"{result['camera']}, D65, {result['shot_noise'] * 100:g} % shot noise: estimated vs reference "
        "spectra (ColorChecker, held out)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


OUTPUTS = ("calibration_6band.json", "spectra_estimated_vs_reference.png", "results.json")
"""What :func:`run` writes into its folder."""


def run(
    out_dir: str, *, force: bool = False, camera: str = "nikon5100", shot: float = 0.005
) -> int:
    from silkjax.io.calibration import save_calibration
    from silkjax.pipeline.tables import table
    from silkjax_cli.main import check_out_dir

    # a folder holding only what an earlier run wrote is silkjax's own: a second run replaces it
    own = os.path.isdir(out_dir) and set(os.listdir(out_dir)) <= set(OUTPUTS)
    check_out_dir(out_dir, force or own)
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.perf_counter()
    print(
        f"simulating the two-shot camera ({camera}, comb filter, D65, {shot * 100:g} % shot noise) …"
    )
    r = experiment(camera, shot)
    rows = []
    for name in ("3-band", "6-band"):
        m = r[name]
        rows.append(
            [
                name,
                f"{m['rmse']:.4f}",
                f"{m['gfc']:.4f}",
                f"{m['delta_e00_mean']:.3f}",
                f"{m['delta_e00_max']:.3f}",
                f"{m['cie2017_delta_e00_mean']:.3f}",
            ]
        )
    print()
    print(
        "trained on 190 rawtoaces spectra, tested on the 24 ColorChecker patches (8 noise draws);"
    )
    print("last column: trained on the 24 ColorChecker patches, tested on the 99 CIE 2017 samples")
    print(table(["camera", "RMSE", "GFC", "mean dE00", "max dE00", "CIE2017 dE00"], rows))
    print(f"\n6-band spectral RMSE is {r['rmse_reduction'] * 100:.0f} % below 3-band.")
    save_calibration(os.path.join(out_dir, OUTPUTS[0]), r["6-band"]["calibration"], force=True)
    fig = os.path.join(out_dir, OUTPUTS[1])
    plot(r, fig)
    summary = {
        k: v for k, v in r.items() if k in ("camera", "shot_noise", "draws", "rmse_reduction")
    }
    for name in ("3-band", "6-band"):
        summary[name] = {k: v for k, v in r[name].items() if k not in ("calibration", "estimates")}
        summary[name]["n_basis"] = r[name]["calibration"].n_basis
        summary[name]["degree"] = r[name]["calibration"].degree
    with open(os.path.join(out_dir, OUTPUTS[2]), "w") as f:
        json.dump(summary, f, indent=2)
    print(
        "wrote "
        + ", ".join(os.path.join(out_dir, n) for n in OUTPUTS)
        + f" ({time.perf_counter() - t0:.0f} s)"
    )
    return 0
