"""Recovery of a synthetic dataset's ground truth by a `silkjax fit` output folder.

The criteria of the end-to-end check: spectra mean CIEDE2000 under D65 (estimated vs true
diffuse spectral reflectance α·S), normals mean angular error, and β and μ median relative
error on the pixels whose highlight was observed (:func:`silkjax.synthetic.highlight_observed`:
some unsaturated view sees the facet distribution at half its peak or more).
"""

from __future__ import annotations

import math
import os

import numpy as np

THRESHOLDS = {
    "delta_e00_mean": 1.5,
    "normal_error_mean_deg": 2.0,
    "beta_rel_err_median": 0.05,
    "mu_rel_err_median": 0.05,
}


def recovery(dataset: str, fit_dir: str) -> dict:
    """Compare the maps in `fit_dir` with the ground truth in ``dataset/truth``."""
    import jax.numpy as jnp

    from silkjax import photometric, spectral, synthetic
    from silkjax.geometry import geometry
    from silkjax.io.capture import read_capture
    from silkjax.io.images import read_image
    from silkjax.io.synthetic import read_truth
    from silkjax.reflectance import band_reflectance

    truth = read_truth(dataset)
    cap = read_capture(dataset)
    basis = np.loadtxt(os.path.join(fit_dir, "basis.csv"), delimiter=",", skiprows=1)
    mean, B = basis[:, 1], basis[:, 2:]
    nb = B.shape[1]
    coef = read_image(os.path.join(fit_dir, "diffuse.exr"), channels=[f"c{i}" for i in range(nb)])
    S = mean + coef @ B.T
    valid = read_image(os.path.join(fit_dir, "valid.exr"), channels=["valid"])[..., 0] > 0.5
    N = read_image(os.path.join(fit_dir, "normals.exr"), channels=["N.x", "N.y", "N.z"])
    beta = read_image(os.path.join(fit_dir, "beta.exr"))
    beta = beta.mean(axis=2) if beta.shape[2] > 1 else beta[..., 0]
    mu = read_image(os.path.join(fit_dir, "mu.exr"))[..., 0]

    de = np.asarray(
        spectral.delta_e00(jnp.asarray(S, jnp.float32), jnp.asarray(truth["diffuse"], jnp.float32))
    )
    nerr = np.asarray(photometric.angular_error(jnp.asarray(N), jnp.asarray(truth["normals"])))
    geoms = cap.sample_geometries()
    d = lambda t, p: [
        math.sin(math.radians(t)) * math.cos(math.radians(p)),
        math.sin(math.radians(t)) * math.sin(math.radians(p)),
        math.cos(math.radians(t)),
    ]
    L = np.array([d(g["open"].theta_l, g["open"].phi_l) for g in geoms])
    V = np.array([d(g["open"].theta_v, g["open"].phi_v) for g in geoms])
    Pn = truth["normals"].reshape(-1, 3)
    # usable = the true signal stays below saturation (white fills 0.8 of full scale)
    g = geometry(jnp.asarray(Pn)[:, None], jnp.asarray(L)[None], jnp.asarray(V)[None])
    spec = np.asarray(
        band_reflectance(
            g,
            jnp.zeros((Pn.shape[0], 1, 1)),
            jnp.asarray(truth["beta"].reshape(-1))[:, None, None],
            jnp.asarray(truth["mu"].reshape(-1))[:, None],
            1.55,
        )
    )[..., 0]
    usable = spec < 1.0
    seen = synthetic.highlight_observed(Pn, truth["mu"].reshape(-1), L, V, usable=usable).reshape(
        valid.shape
    )
    sel = valid & seen
    rb = np.abs(beta - truth["beta"]) / truth["beta"]
    rm = np.abs(mu - truth["mu"]) / truth["mu"]
    v = valid
    out = {
        "pixels": int(valid.size),
        "valid_fraction": float(valid.mean()),
        "delta_e00_mean": float(de[v].mean()),
        "delta_e00_p95": float(np.percentile(de[v], 95)),
        "normal_error_mean_deg": float(nerr[v].mean()),
        "normal_error_p95_deg": float(np.percentile(nerr[v], 95)),
        "highlight_observed_fraction": float(seen.mean()),
        "beta_rel_err_median": float(np.median(rb[sel])) if sel.any() else float("nan"),
        "mu_rel_err_median": float(np.median(rm[sel])) if sel.any() else float("nan"),
        "beta_rel_err_median_all_valid": float(np.median(rb[v])),
        "mu_rel_err_median_all_valid": float(np.median(rm[v])),
    }
    out["passed"] = {k: bool(out[k] <= t) for k, t in THRESHOLDS.items()}
    return out


def recovery_table(r: dict) -> str:
    from cli.report import table

    rows = [
        [
            "spectra: mean dE00 (D65)",
            f"{r['delta_e00_mean']:.3f}",
            "<= 1.5",
            "yes" if r["passed"]["delta_e00_mean"] else "NO",
        ],
        ["spectra: 95th pct dE00", f"{r['delta_e00_p95']:.3f}", "", ""],
        [
            "normals: mean error (deg)",
            f"{r['normal_error_mean_deg']:.3f}",
            "<= 2",
            "yes" if r["passed"]["normal_error_mean_deg"] else "NO",
        ],
        ["normals: 95th pct (deg)", f"{r['normal_error_p95_deg']:.3f}", "", ""],
        [
            "beta: median rel. error",
            f"{100 * r['beta_rel_err_median']:.2f} %",
            "<= 5 %",
            "yes" if r["passed"]["beta_rel_err_median"] else "NO",
        ],
        [
            "mu: median rel. error",
            f"{100 * r['mu_rel_err_median']:.2f} %",
            "<= 5 %",
            "yes" if r["passed"]["mu_rel_err_median"] else "NO",
        ],
        ["pixels with highlight seen", f"{100 * r['highlight_observed_fraction']:.1f} %", "", ""],
        [
            "beta/mu error, all valid",
            f"{100 * r['beta_rel_err_median_all_valid']:.1f} / {100 * r['mu_rel_err_median_all_valid']:.1f} %",
            "",
            "",
        ],
        ["valid pixels", f"{100 * r['valid_fraction']:.1f} %", "", ""],
    ]
    return table(["recovery against the ground truth", "value", "target", "met"], rows)
