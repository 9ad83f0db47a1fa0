"""Reflection-model family (silkjax.models): held-out error on measured textiles, synthetic
recovery per model, per-pixel model choice, and fit speed against a SciPy loop.

1. ``rgl_textiles.npz`` (SILKJAX_DATA, default ../shared/data): each material is one "pixel";
   fitted on the 32 goniometer-like configurations (``split == 0``), evaluated on the 3968
   held-out ones (``split == 1``) by ``logrms = sqrt(mean((log(1+ρ_pred) − log(1+ρ_meas))²))``
   over rows and channels. Rows: the paper's model (its own fast path, least squares in ρ), the
   single-lobe GGX + Smith per-band model (least squares in ρ, the issue's baseline), every
   candidate fitted alone, and ``auto``: the per-material choice among the candidates by
   cross-validation *within the 32 fitting configurations* (split == 1 is never looked at when
   choosing), and ``ggx_plane`` fitted alone (not a candidate: see benchmarks/README.md). The
   same is done for the 100 MERL materials of ``merl_dense.npz`` as a check of the choice rule
   on materials nobody tuned to.
2. Synthetic recovery per model: ``--pixels`` pixels (default 10^5), J = 32, 3 bands, 1 % noise:
   median relative error of each parameter (fibre angle in degrees), fraction converged, fits/s
   after compile; SciPy ``least_squares(method="lm")`` in a per-pixel loop on the same residual
   (JAX-jitted residual and Jacobian, the same start point) on ``--scipy-pixels`` pixels, same
   run.
3. ``auto`` on a synthetic mix (ggx, ggx_fresnel, sheen, ggx2 in equal parts): fraction of
   pixels whose chosen model is the true one.

    .venv/bin/python benchmarks/bench_models.py [--pixels 100000] [--scipy-pixels 200] [--only rgl|synthetic|auto] [--candidates a,b,...]

Writes benchmarks/results/models.json (models_PART.json with --only, ..._candidates.json with
--candidates).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from silkjax_cli.xla import tune_xla  # noqa: E402

tune_xla()

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from _results import write_results  # noqa: E402

DATA = Path(os.environ.get("SILKJAX_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
FIT_OPTIONS = dict(loss="log", cv="grazing", select_se=1.0, select_gain=0.1)
"""The settings of the `auto` row (documented in benchmarks/README.md with the measurement that
chose them)."""


def logrms(pred, meas):
    return np.sqrt(np.mean((np.log1p(np.maximum(pred, 0.0)) - np.log1p(meas)) ** 2, axis=(1, 2)))


def held_out(file: Path, candidates, options, extra=()) -> dict:
    """Held-out logrms per material of the paper's model, single-lobe GGX, every candidate,
    `auto` among `candidates`, and each model of `extra` fitted alone (same loss, not a
    candidate of `auto`)."""
    import equinox as eqx

    from silkjax.models import fit_reflectance, predict

    z = np.load(file)
    L, V, S, R = z["light"], z["view"], z["split"], z["rho"]
    tr, te = S == 0, S == 1
    M = R.shape[0]
    N = np.tile([0.0, 0.0, 1.0], (M, 1))
    y = R[:, tr].astype(np.float32)
    rows = {}
    t = time.perf_counter()
    paper = fit_reflectance(y, L[tr], V[tr], N, model="paper")
    rows["paper (fast path, linear)"] = logrms(predict(paper, L[te], V[te]), R[:, te])
    ggx = fit_reflectance(y, L[tr], V[tr], N, model="ggx")
    rows["ggx per-band (linear)"] = logrms(predict(ggx, L[te], V[te]), R[:, te])
    auto = fit_reflectance(y, L[tr], V[tr], N, model=candidates, **options)
    for m, name in enumerate(auto.candidates):
        one = eqx.tree_at(lambda r: r.model_index, auto, np.full(M, m, np.int8))
        rows[f"{name} ({options['loss']})"] = logrms(predict(one, L[te], V[te]), R[:, te])
    rows["auto"] = logrms(predict(auto, L[te], V[te]), R[:, te])
    for name in extra:
        one = fit_reflectance(y, L[tr], V[tr], N, model=name, loss=options["loss"])
        rows[f"{name} (alone)"] = logrms(predict(one, L[te], V[te]), R[:, te])
    return {
        "materials": [str(s) for s in z["materials"]],
        "rows": {k: [float(v) for v in a] for k, a in rows.items()},
        "chosen": [str(s) for s in auto.model],
        "seconds": time.perf_counter() - t,
    }


def print_table(res: dict, limit: int | None = None) -> None:
    mats = res["materials"][:limit]
    keys = list(res["rows"])
    print(f"{'material':26s}" + "".join(f"{k[:18]:>19s}" for k in keys) + "   chosen")
    for i, m in enumerate(mats):
        vals = "".join(f"{res['rows'][k][i]:19.3f}" for k in keys)
        print(f"{m[:26]:26s}{vals}   {res['chosen'][i]}")
    mean = "".join(f"{np.mean(res['rows'][k][: len(mats)]):19.4f}" for k in keys)
    print(f"{'mean':26s}{mean}")


def _scipy_loop(model, y, L, V, N):
    """SciPy ``least_squares(method="lm")`` pixel by pixel on the same residual (JAX-jitted
    residual and Jacobian), start point and tolerance as the batched fit. Returns (seconds,
    converged count)."""
    import jax
    import jax.numpy as jnp
    from scipy.optimize import least_squares

    from silkjax.models._solver import SolveOptions, _Problem, _residual_one, _start

    n, J, B = y.shape
    opts = SolveOptions()
    f32 = jnp.float32
    Lp = jnp.broadcast_to(jnp.asarray(L, f32), (n, J, 3))
    Vp = jnp.broadcast_to(jnp.asarray(V, f32), (n, J, 3))
    pb = _Problem(model, jnp.asarray(y), jnp.ones((n, J, B), f32), jnp.asarray(N, f32), Lp, Vp, jnp.zeros(n, f32), opts)  # fmt: skip
    x0 = np.asarray(_start(pb), np.float64)
    n0 = jnp.asarray([0.0, 0.0, 1.0], f32)
    args = lambda yy: (model, opts, yy, jnp.ones_like(yy), n0, jnp.asarray(L, f32), jnp.asarray(V, f32), 0.0, None)  # fmt: skip
    res = jax.jit(lambda x, yy: _residual_one(x, args(yy)))
    jac = jax.jit(jax.jacfwd(lambda x, yy: _residual_one(x, args(yy))))
    y0 = jnp.asarray(y[0])
    res(jnp.asarray(x0[0], f32), y0).block_until_ready()
    jac(jnp.asarray(x0[0], f32), y0).block_until_ready()
    t0 = time.perf_counter()
    ok = 0
    for i in range(n):
        yi = jnp.asarray(y[i])
        fun = lambda q, yi=yi: np.asarray(res(jnp.asarray(q, f32), yi), np.float64)
        jf = lambda q, yi=yi: np.asarray(jac(jnp.asarray(q, f32), yi), np.float64)
        s = least_squares(fun, x0[i], jac=jf, method="lm", xtol=1e-5)
        ok += bool(s.success)
    return time.perf_counter() - t0, ok


def synthetic(names, pixels: int, scipy_pixels: int) -> dict:
    from silkjax import synthetic as syn
    from silkjax.models import MODELS, fit_reflectance, simulate

    J, B = 32, 3
    L, V = syn.configurations(J)
    out = {}
    for name in names:
        model = MODELS[name]
        truth, x = simulate.draw(model, pixels, B, seed=0)
        N = np.tile([0.0, 0.0, 1.0], (pixels, 1))
        y = simulate.observe(model, x, L, V, N, noise=0.01, seed=1)
        warm = min(pixels, 4096)
        t0 = time.perf_counter()
        fit_reflectance(y[:warm], L, V, N[:warm], model=name, paper_fast_path=False)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = fit_reflectance(y, L, V, N, model=name, paper_fast_path=False)
        fit_s = time.perf_counter() - t0
        err = {}
        for k, v in truth.items():
            got = r.params[name][k]
            if k == "fibre_angle":
                d = np.abs((got - v + np.pi / 2) % np.pi - np.pi / 2)
                err[k + " (deg median)"] = float(np.degrees(np.median(d)))
            else:
                err[k] = float(np.median(np.abs(got - v) / v))
        n = min(scipy_pixels, pixels)
        scipy_s, ok = _scipy_loop(model, y[:n], L, V, N[:n])
        row = {
            "pixels": pixels,
            "converged": float(np.mean(r.converged)),
            "median_rel_err": err,
            "fits_per_s": pixels / fit_s,
            "compile_s": compile_s,
            "scipy_fits_per_s": n / scipy_s,
            "scipy_converged": ok / n,
        }
        row["speedup_vs_scipy"] = row["fits_per_s"] / row["scipy_fits_per_s"]
        if name == "paper":  # the paper's own fast path (fit_torrance_sparrow), same data
            fit_reflectance(y[:warm], L, V, N[:warm], model="paper")
            t0 = time.perf_counter()
            fit_reflectance(y, L, V, N, model="paper")
            row["fast_path_fits_per_s"] = pixels / (time.perf_counter() - t0)
            print(f"{'paper fast path':15s} {row['fast_path_fits_per_s']:9.0f} fits/s (fit_torrance_sparrow)")  # fmt: skip
        out[name] = row
        es = " ".join(f"{k}={v:.4f}" for k, v in err.items())
        print(f"{name:15s} conv={row['converged']:.4f} {row['fits_per_s']:9.0f} fits/s (scipy {row['scipy_fits_per_s']:6.1f}/s, x{row['speedup_vs_scipy']:.0f}) {es}", flush=True)  # fmt: skip
    return out


def auto_mix(pixels: int) -> dict:
    from silkjax import synthetic as syn
    from silkjax.models import MODELS, fit_reflectance, simulate

    J, B = 32, 3
    L, V = syn.configurations(J)
    names = ("ggx", "ggx_fresnel", "sheen", "ggx2")
    per = pixels // len(names)
    ys, true = [], []
    for i, name in enumerate(names):
        _, x = simulate.draw(MODELS[name], per, B, seed=20 + i)
        N = np.tile([0.0, 0.0, 1.0], (per, 1))
        ys.append(simulate.observe(MODELS[name], x, L, V, N, noise=0.01, seed=30 + i))
        true += [name] * per
    y = np.concatenate(ys)
    true = np.array(true)
    N = np.tile([0.0, 0.0, 1.0], (len(y), 1))
    t0 = time.perf_counter()
    r = fit_reflectance(y, L, V, N, model=("paper",) + names, loss="linear")
    secs = time.perf_counter() - t0
    frac = {n: float(np.mean(r.model[true == n] == n)) for n in names}
    allf = float(np.mean(r.model == true))
    print(f"auto on a synthetic mix of {names}: true model picked on {allf:.3f} of pixels {frac} ({secs:.0f} s)")  # fmt: skip
    return {"pixels": int(len(y)), "picked_true": allf, "per_model": frac, "seconds": secs}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pixels", type=int, default=100_000)
    ap.add_argument("--scipy-pixels", type=int, default=200)
    ap.add_argument("--auto-pixels", type=int, default=8192)
    ap.add_argument("--only", choices=("rgl", "synthetic", "auto"), default=None)
    ap.add_argument("--models", default=None, help="comma-separated models for part 2")
    ap.add_argument(
        "--candidates", default=None, help="comma-separated candidates of the auto row (part 1)"
    )
    args = ap.parse_args()
    from silkjax.models import MODELS

    result = {"note": "machine shared with other jobs while measured: compare ratios in one run"}
    cands = ("paper", "paper_per_band", "beckmann", "ggx", "ggx_ior", "gtr", "ggx_fresnel", "ggx2", "sheen")  # fmt: skip
    if args.candidates:
        cands = tuple(args.candidates.split(","))
    # fitted alone beside the candidates: measured not to help as a candidate (README)
    extra = tuple(n for n in ("ggx_plane",) if n not in cands)
    if args.only in (None, "rgl"):
        f = DATA / "measured" / "rgl_textiles.npz"
        if not f.is_file():
            print(f"{f} not found: set SILKJAX_DATA; skipping the measured part")
        else:
            res = held_out(f, cands, FIT_OPTIONS, extra)
            print_table(res)
            result["rgl_textiles"] = res
            m = DATA / "measured" / "merl_dense.npz"
            if m.is_file():
                rm = held_out(m, cands, FIT_OPTIONS, extra)
                rows = rm["rows"]
                worse = int(np.sum(np.array(rows["auto"]) > np.array(rows["paper (fast path, linear)"]) + 1e-4))  # fmt: skip
                print(f"MERL (100 materials): mean logrms paper {np.mean(rows['paper (fast path, linear)']):.4f}, ggx {np.mean(rows['ggx per-band (linear)']):.4f}, auto {np.mean(rows['auto']):.4f}; auto worse than paper on {worse}")  # fmt: skip
                for k in rows:
                    if k.endswith("(alone)") or k.startswith(("ggx_ior", "ggx_plane")):
                        d = np.array(rows[k]) - np.array(rows["ggx_ior (log)"]) if "ggx_ior (log)" in rows else None  # fmt: skip
                        cmp = "" if d is None or k.startswith("ggx_ior") else f"; against ggx_ior: lower on {int(np.sum(d < -1e-4))}, higher on {int(np.sum(d > 1e-4))}"  # fmt: skip
                        print(f"  {k}: mean {np.mean(rows[k]):.4f}{cmp}")
                result["merl_dense"] = rm
    if args.only in (None, "synthetic"):
        names = args.models.split(",") if args.models else list(MODELS)
        result["synthetic"] = synthetic(names, args.pixels, args.scipy_pixels)
    if args.only in (None, "auto"):
        result["auto_mix"] = auto_mix(args.auto_pixels)
    tag = ("models" if args.only is None else f"models_{args.only}") + ("_candidates" if args.candidates else "")  # fmt: skip
    print("wrote", write_results(tag, result))


if __name__ == "__main__":
    main()
