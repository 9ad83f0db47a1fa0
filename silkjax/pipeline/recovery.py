"""Recovery of a synthetic dataset's ground truth by a `silkjax fit` output folder.

The criteria of the end-to-end check: spectra mean CIEDE2000 under D65 (estimated vs true
diffuse spectral reflectance α·S), normals mean angular error, and β and μ median relative
error on the pixels whose highlight was observed (:func:`silkjax.synthetic.highlight_observed`:
some unsaturated view sees the facet distribution at half its peak or more). For an
anisotropic sample (``truth/sheen.exr``) fitted with the anisotropic model (``fibre.exr``), also
the fibre direction's median angular error (modulo 180°) on those pixels where the anisotropic
model was chosen.
"""

from __future__ import annotations

import os

import numpy as np

THRESHOLDS = {
    "delta_e00_mean": 1.5,
    "normal_error_mean_deg": 2.0,
    "beta_rel_err_median": 0.05,
    "mu_rel_err_median": 0.05,
}
FIBRE_THRESHOLD_DEG = 3.0
"""Median fibre-direction error (degrees) where the sheen is seen (issue 13)."""


def recovery(dataset: str, fit_dir: str, *, band_rows: int = 128) -> dict:
    """Compare the maps in `fit_dir` with the ground truth in ``dataset/truth``, a band of
    `band_rows` rows at a time (memory stays bounded for large captures)."""
    import jax.numpy as jnp

    from silkjax import photometric, spectral, synthetic
    from silkjax.geometry import geometry
    from silkjax.io.capture import read_capture
    from silkjax.io.images import RowReader
    from silkjax.io.spectra import read_spectra_csv
    from silkjax.io.synthetic import TRUTH_CHANNELS
    from silkjax.reflectance import band_reflectance

    cap = read_capture(dataset)
    tdir = os.path.join(dataset, "truth")
    dyes = read_spectra_csv(os.path.join(tdir, "dyes.csv")).values.astype(np.float32)
    basis = np.loadtxt(os.path.join(fit_dir, "basis.csv"), delimiter=",", skiprows=1)
    mean, B = basis[:, 1].astype(np.float32), basis[:, 2:].astype(np.float32)
    nb = B.shape[1]
    rd = {
        "truth": RowReader(os.path.join(tdir, "truth.exr"), channels=TRUTH_CHANNELS),
        "coef": RowReader(
            os.path.join(fit_dir, "diffuse.exr"), channels=[f"c{i}" for i in range(nb)]
        ),
        "valid": RowReader(os.path.join(fit_dir, "valid.exr"), channels=["valid"]),
        "normals": RowReader(os.path.join(fit_dir, "normals.exr"), channels=["N.x", "N.y", "N.z"]),
        "beta": RowReader(os.path.join(fit_dir, "beta.exr")),
        "mu": RowReader(os.path.join(fit_dir, "mu.exr")),
    }
    L, V = (jnp.asarray(a) for a in cap.sample_directions())
    sheen = os.path.join(tdir, "sheen.exr")
    fibre = os.path.join(fit_dir, "fibre.exr")
    if os.path.exists(sheen) and os.path.exists(fibre):
        from silkjax.io.synthetic import SHEEN_CHANNELS

        rd["sheen"] = RowReader(sheen, channels=list(SHEEN_CHANNELS))
        rd["fibre"] = RowReader(fibre, channels=["fibre_angle"])
    keys = ("de", "nerr", "rb", "rm", "valid", "seen", "ferr")
    parts: dict[str, list] = {k: [] for k in keys}
    H = cap.height if cap.rig is None else cap.rig.grid[1]  # perspective: the rectified grid
    for y0 in range(0, H, band_rows):
        y1 = min(H, y0 + band_rows)
        t = rd["truth"].read(y0, y1).reshape(-1, len(TRUTH_CHANNELS))
        alpha, tb, tm = t[:, 0], t[:, 1], t[:, 2]
        tn = t[:, 4:7]
        true_S = alpha[:, None] * dyes[np.rint(t[:, 7]).astype(int)]
        S = mean + rd["coef"].read(y0, y1).reshape(-1, nb) @ B.T
        valid = rd["valid"].read(y0, y1).reshape(-1) > 0.5
        N = rd["normals"].read(y0, y1).reshape(-1, 3)
        beta = rd["beta"].read(y0, y1)
        beta = beta.mean(axis=2).reshape(-1)
        mu = rd["mu"].read(y0, y1).reshape(-1)
        parts["de"].append(np.asarray(spectral.delta_e00(jnp.asarray(S), jnp.asarray(true_S))))
        parts["nerr"].append(np.asarray(photometric.angular_error(jnp.asarray(N), jnp.asarray(tn))))
        # usable = the true signal stays below saturation (white fills 0.8 of full scale)
        g = geometry(jnp.asarray(tn)[:, None], L[None], V[None])
        spec = np.asarray(
            band_reflectance(
                g,
                jnp.zeros((tn.shape[0], 1, 1)),
                jnp.asarray(tb)[:, None, None],
                jnp.asarray(tm)[:, None],
                1.55,
            )
        )[..., 0]
        parts["seen"].append(
            synthetic.highlight_observed(tn, tm, np.asarray(L), np.asarray(V), usable=spec < 1.0)
        )
        parts["rb"].append(np.abs(beta - tb) / tb)
        parts["rm"].append(np.abs(mu - tm) / tm)
        parts["valid"].append(valid)
        if "fibre" in rd:
            tf = rd["sheen"].read(y0, y1)[..., 3].reshape(-1)
            f = rd["fibre"].read(y0, y1).reshape(-1)
            d = np.abs(np.mod(f - tf + np.pi / 2, np.pi) - np.pi / 2)  # directions: mod 180 deg
            parts["ferr"].append(np.where(f >= 0, np.degrees(d), np.nan))  # -1: another model
    for r in rd.values():
        r.close()
    de, nerr, rb, rm, v, seen = (np.concatenate(parts[k]) for k in keys[:-1])
    sel = v & seen
    out = {
        "pixels": int(v.size),
        "valid_fraction": float(v.mean()),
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
    if parts["ferr"]:
        ferr = np.concatenate(parts["ferr"])
        fs = sel & np.isfinite(ferr)
        out["fibre_pixels"] = int(fs.sum())
        out["fibre_error_median_deg"] = float(np.median(ferr[fs])) if fs.any() else float("nan")
        out["passed"]["fibre_error_median_deg"] = bool(
            out["fibre_error_median_deg"] <= FIBRE_THRESHOLD_DEG
        )
    return out


def recovery_table(r: dict) -> str:
    from silkjax.pipeline.tables import table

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
    if "fibre_error_median_deg" in r:
        rows.insert(
            6,
            [
                f"fibre angle: median error ({r['fibre_pixels']} px)",
                f"{r['fibre_error_median_deg']:.2f} deg",
                f"<= {FIBRE_THRESHOLD_DEG:g} deg",
                "yes" if r["passed"]["fibre_error_median_deg"] else "NO",
            ],
        )
    return table(["recovery against the ground truth", "value", "target", "met"], rows)
