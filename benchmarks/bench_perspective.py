"""Perspective captures: poses, rectification cost and what per-pixel directions buy in the fit.

1. Simulates a perspective capture (``SimulationOptions(projection="perspective")``: 50 mm lens
   on 36×24 mm at 150 mm, k1 = −0.08, lamp at 110 mm, sample 38.4 mm, ArUco frame) of
   ``--size`` grid pixels and ``--views`` views (θv up to ~60°).
2. Registers every sample frame from its markers: marker corner reprojection (median per frame)
   and the pose error against ``truth/rig.json``.
3. Rectifies every sample frame (open and comb shots) to reflectance factors with per-pixel
   directions, and again with the distant-light/orthographic setting; times one rectification
   against reading and dark/flat-correcting the same frame (the scan's work per frame), both
   measured in this run.
4. Fits the Torrance–Sparrow model to both (``silkjax.fit.fit_torrance_sparrow`` with the true
   normals, so the comparison isolates the directions; photometric stereo is not involved):
   median relative error of β and μ, per-pixel vs distant; per-pixel also with the earlier
   bilinear resampling kernel (``silkjax.rectify.rectify(kernel="bilinear")``) against the
   default area kernel, on the same frames.

Writes benchmarks/results/perspective.json.

    .venv/bin/python benchmarks/bench_perspective.py [--size 128] [--views 24]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np
from _results import write_results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--oversample", type=float, default=2.0)
    ap.add_argument("--keep", help="simulate into this folder (kept) instead of a temporary one")
    a = ap.parse_args()

    from silkjax.fit import fit_torrance_sparrow
    from silkjax.io.capture import read_capture
    from silkjax.io.rectify_capture import Rectifier, measure_lamp_profile
    from silkjax.io.synthetic import SimulationOptions, read_truth, write_synthetic_capture
    from silkjax.rectify import rotation_angle_deg

    tmp = tempfile.TemporaryDirectory()
    ds = a.keep or os.path.join(tmp.name, "capture")
    o = SimulationOptions(
        a.size,
        a.size,
        views=a.views,
        ps_lights=4,
        projection="perspective",
        rig={"oversample": a.oversample},
    )
    t0 = time.perf_counter()
    sim = write_synthetic_capture(ds, o)
    t_sim = time.perf_counter() - t0
    cap = read_capture(ds)
    truth = read_truth(ds)
    poses = {
        (p["theta_v"], p["phi_v"]): (np.array(p["R"]), np.array(p["t"]))
        for p in json.load(open(os.path.join(ds, "truth", "rig.json")))["poses"]
    }
    geoms = cap.sample_geometries()
    H, W = cap.rig.grid[1], cap.rig.grid[0]
    P, J = H * W, len(geoms)
    import functools

    import silkjax.rectify as rc

    default_rectify = rc.rectify
    res = {}
    for distant, kernel in ((False, "area"), (True, "area"), (False, "bilinear")):
        # the Rectifier calls silkjax.rectify.rectify with its default kernel
        rc.rectify = functools.partial(default_rectify, kernel=kernel)
        rec = Rectifier(cap, distant=distant)
        if not distant:  # the capture does not state the lamp's profile: measure it
            rec.profile = measure_lamp_profile(rec) or rec.profile
        Y = np.zeros((P, J, 3 * len(cap.shots)), np.float32)
        Wt = np.zeros((P, J), np.float32)
        L = np.zeros((P, J, 3), np.float32)
        V = np.zeros((P, J, 3), np.float32)
        reproj, rot_err, t_rect = [], [], []
        for j, g in enumerate(geoms):
            ok = np.ones((H, W), bool)
            for k, shot in enumerate(cap.shots):
                f = g[shot]
                t1 = time.perf_counter()
                v = rec.view(f)
                t_rect.append(time.perf_counter() - t1)
                Y[:, j, 3 * k : 3 * k + 3] = v.rho.reshape(P, 3)
                ok &= v.usable
                if shot == "open":
                    L[:, j], V[:, j] = v.light.reshape(P, 3), v.view.reshape(P, 3)
                    if not distant and kernel == "area":
                        reproj.append(v.reprojection_px)
                        Rt, _ = poses[(f.theta_v, f.phi_v)]
                        rot_err.append(
                            rotation_angle_deg(rec._poses[(f.theta_v, f.phi_v)].rotation, Rt)
                        )
            Wt[:, j] = ok.reshape(P)
        # the scan's work per frame: read it and dark/flat-correct it
        f = geoms[0]["open"]
        t1 = time.perf_counter()
        raw = rec._read(f)
        _ = (raw - rec.dark(f)) / (f.exposure_s * np.maximum(rec.flat(f.shot), 1e-6))
        t_read = time.perf_counter() - t1
        N = truth["normals"].reshape(P, 3).astype(np.float32)
        beta_t = truth["beta"].reshape(P)
        mu_t = truth["mu"].reshape(P)
        t1 = time.perf_counter()
        r = fit_torrance_sparrow(
            Y,
            L[0] if distant else L,  # distant: one (J, 3) direction set for all pixels
            V[0] if distant else V,
            N,
            weights=Wt,
        )
        t_fit = time.perf_counter() - t1
        from silkjax.synthetic import highlight_observed

        if not distant:  # β and μ are judged where a highlight was observed (same pixels for both)
            seen = highlight_observed(N, mu_t, L[0], V[0], usable=Wt > 0)
        valid = np.asarray(r.converged).reshape(P) & (Wt.sum(1) >= 8) & seen
        rel = lambda x, t, m=valid: float(
            np.median(np.abs(np.asarray(x).reshape(P)[m] - t[m]) / t[m])
        )
        name = "distant" if distant else "per-pixel" + ("" if kernel == "area" else " bilinear")
        res[name] = {
            "beta_median_rel_err": rel(r.specular, beta_t),
            "mu_median_rel_err": rel(r.roughness, mu_t),
            "valid_fraction": float(valid.mean()),
            "fit_s": t_fit,
            "rectify_s_per_frame": float(np.median(t_rect)),
            "read_correct_s_per_frame": t_read,
        }
        if not distant and kernel == "area":
            res[name]["marker_reprojection_median_px"] = float(np.median(reproj))
            res[name]["marker_reprojection_max_frame_px"] = float(np.max(reproj))
            res[name]["pose_rotation_err_deg_max"] = float(np.max(rot_err))
    rc.rectify = default_rectify
    out = {
        "size": a.size,
        "views": J,
        "frame_px": sim["camera"]["frame_px"],
        "calibration_rms_px": sim["camera"]["calibration_rms_px"],
        "focal_rel_err": sim["camera"]["calibrated_fx_px"] / sim["camera"]["fx_px"] - 1,
        "simulate_s": t_sim,
        "results": res,
    }
    print(
        f"perspective capture {a.size}^2 grid, {J} views, frames {out['frame_px']}, simulated in "
        f"{t_sim:.0f} s (machine shared with other jobs: times are indicative)"
    )
    print(
        f"camera calibration: RMS {out['calibration_rms_px']:.3f} px, focal {100 * out['focal_rel_err']:+.2f} %"
    )
    pp = res["per-pixel"]
    print(
        f"marker poses: corner reprojection median {pp['marker_reprojection_median_px']:.3f} px "
        f"(worst frame {pp['marker_reprojection_max_frame_px']:.3f}), rotation vs truth max "
        f"{pp['pose_rotation_err_deg_max']:.3f} deg"
    )
    ratio = pp["rectify_s_per_frame"] / pp["read_correct_s_per_frame"]
    print(
        f"rectification {pp['rectify_s_per_frame']:.2f} s/frame = {ratio:.1f}x reading and "
        f"correcting the frame ({pp['read_correct_s_per_frame']:.2f} s)"
    )
    print(f"{'directions':<20} {'beta med rel':>13} {'mu med rel':>11} {'valid':>7}")
    for k, v in res.items():
        print(
            f"{k:<20} {v['beta_median_rel_err']:13.3f} {v['mu_median_rel_err']:11.3f} "
            f"{v['valid_fraction']:7.3f}"
        )
    out["rectify_x_read"] = ratio
    print("wrote", write_results("perspective", out))


if __name__ == "__main__":
    main()
