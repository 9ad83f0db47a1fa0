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

Fitting plans of part 1 (``--plan``): ``paper32`` (default) fits on the 32 ``split == 0`` rows;
``offplane`` adds the k = 12 rows a goniometer operator would add to see the lobe's width
across the plane of incidence, chosen by geometry alone before any error was looked at
(:func:`offplane_rows`): in Rusinkiewicz's coordinates the targets are θh ∈ {4, 8, 12}° × θd ∈
{15, 30, 45, 60}° at φd = 90° (the plane of l and v perpendicular to the plane of n and h: the
half vector tilted *across* the plane of incidence), and for each target the nearest unused
``split == 1`` row (distance :func:`config_distance`, up to a rotation about the normal and
l ↔ v). ``--plan both`` runs the two in one process and judges *both* on the same rows: the
3968 held-out ones minus those 12 (3956). The rows ``ggx_plane (alone)`` and
``auto + ggx_plane`` (the same candidates plus ``ggx_plane``, which the choice admits only where
the fitting rows determine its width ratio, :func:`silkjax.models.plane.width_determined`) are
printed beside ``auto`` in every plan.

    .venv/bin/python benchmarks/bench_models.py [--pixels 100000] [--scipy-pixels 200] [--only rgl|synthetic|auto] [--candidates a,b,...] [--plan paper32|offplane|both] [--materials N]

Writes benchmarks/results/models.json (models_PART.json with --only, ..._candidates.json with
--candidates, models_rgl_offplane.json with ``--only rgl --plan offplane|both``).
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

DATA = Path(os.environ.get("SILKJAX_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
FIT_OPTIONS = dict(loss="log", cv="grazing", select_se=1.0, select_gain=0.1)
"""The settings of the `auto` row (documented in benchmarks/README.md with the measurement that
chose them)."""


def logrms(pred, meas):
    return np.sqrt(np.mean((np.log1p(np.maximum(pred, 0.0)) - np.log1p(meas)) ** 2, axis=(1, 2)))


OFFPLANE_THETA_H = (4.0, 8.0, 12.0)
"""Degrees: θh of the targets of the ``offplane`` plan (:func:`offplane_rows`)."""
OFFPLANE_THETA_D = (15.0, 30.0, 45.0, 60.0)
"""Degrees: θd of the targets of the ``offplane`` plan (the goniometer's incidence angles)."""


def rusinkiewicz_config(theta_h, theta_d, phi_d):
    """Light and view ``(3,)`` (normal +z, half vector at azimuth 0) of Rusinkiewicz's
    ``(θh, θd, φd)`` (radians)."""
    h = np.array([np.sin(theta_h), 0.0, np.cos(theta_h)])
    t = np.array([np.cos(theta_h), 0.0, -np.sin(theta_h)])
    b = np.array([0.0, 1.0, 0.0])
    sd = np.sin(theta_d)
    l = sd * np.cos(phi_d) * t + sd * np.sin(phi_d) * b + np.cos(theta_d) * h
    return l, 2.0 * (l @ h) * h - l


def config_distance(L, V, lt, vt):
    """``(J,)`` distance of configurations ``(J, 3)`` to one target (normal +z): each row turned
    about the normal so its half vector is at azimuth 0 (the target's), then
    ``|l − l_t| + |v − v_t|``, the smaller of the row and its reciprocal (l ↔ v)."""
    h = L + V
    a = np.arctan2(h[:, 1], h[:, 0])
    c, s = np.cos(-a)[:, None], np.sin(-a)[:, None]
    rot = lambda d: np.stack([c[:, 0] * d[:, 0] - s[:, 0] * d[:, 1], s[:, 0] * d[:, 0] + c[:, 0] * d[:, 1], d[:, 2]], 1)  # fmt: skip
    Lr, Vr = rot(L), rot(V)
    d = lambda a, b: np.linalg.norm(a - b, axis=1)
    return np.minimum(d(Lr, lt) + d(Vr, vt), d(Vr, lt) + d(Lr, vt))


def offplane_rows(L, V, split) -> np.ndarray:
    """Indices (k = 12) of the ``split == 1`` rows the ``offplane`` plan adds to the fit: for each
    target ``(θh, θd, φd = 90°)``, θh in :data:`OFFPLANE_THETA_H`, θd in
    :data:`OFFPLANE_THETA_D`, the nearest row not taken yet (:func:`config_distance`)."""
    free = np.asarray(split) == 1
    out = []
    for td in OFFPLANE_THETA_D:
        for th in OFFPLANE_THETA_H:
            lt, vt = rusinkiewicz_config(np.radians(th), np.radians(td), np.pi / 2)
            dist = np.where(free, config_distance(L, V, lt, vt), np.inf)
            j = int(np.argmin(dist))
            free[j] = False
            out.append(j)
    return np.array(out)


def plan_rows(L, V, split, plan: str) -> np.ndarray:
    """Fitting rows of a plan (``paper32`` or ``offplane``)."""
    base = np.nonzero(np.asarray(split) == 0)[0]
    if plan == "paper32":
        return base
    if plan == "offplane":
        return np.concatenate([base, offplane_rows(L, V, split)])
    raise ValueError(f"bench_models: unknown plan {plan!r}; expected paper32 or offplane")


def plan_geometry(L, V, rows) -> list[dict]:
    """θi, θr, θh, θd, |φd| (degrees) of `rows` (for the record)."""
    out = []
    for j in rows:
        l, v = L[j], V[j]
        h = (l + v) / np.linalg.norm(l + v)
        n = np.array([0.0, 0.0, 1.0])
        t, lp = n - h[2] * h, l - (l @ h) * h
        cpd = abs(t @ lp) / max(np.linalg.norm(t) * np.linalg.norm(lp), 1e-12)
        deg = lambda c: float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
        out.append(dict(row=int(j), theta_i=deg(l[2]), theta_r=deg(v[2]), theta_h=deg(h[2]), theta_d=deg(l @ h), phi_d=deg(cpd)))  # fmt: skip
    return out


def held_out(file: Path, candidates, options, extra=(), fit_rows=None, test_rows=None, limit=None) -> dict:  # fmt: skip
    """Held-out logrms per material of the paper's model, single-lobe GGX, every candidate,
    `auto` among `candidates`, each model of `extra` fitted alone (same loss, not a candidate of
    `auto`), and ``auto + NAME`` (`candidates` plus each of `extra`). Fitted on `fit_rows`
    (default ``split == 0``), judged on `test_rows` (default ``split == 1``); the first `limit`
    materials."""
    import equinox as eqx

    from silkjax.models import fit_reflectance, predict

    z = np.load(file)
    L, V, S, R = z["light"], z["view"], z["split"], z["rho"][:limit]
    tr = np.nonzero(S == 0)[0] if fit_rows is None else np.asarray(fit_rows)
    te = np.nonzero(S == 1)[0] if test_rows is None else np.asarray(test_rows)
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
    chosen = {"auto": [str(s) for s in auto.model]}
    for name in extra:
        one = fit_reflectance(y, L[tr], V[tr], N, model=name, loss=options["loss"])
        rows[f"{name} (alone)"] = logrms(predict(one, L[te], V[te]), R[:, te])
        more = fit_reflectance(y, L[tr], V[tr], N, model=tuple(candidates) + (name,), **options)
        rows[f"auto + {name}"] = logrms(predict(more, L[te], V[te]), R[:, te])
        chosen[f"auto + {name}"] = [str(s) for s in more.model]
    return {
        "materials": [str(s) for s in z["materials"][:limit]],
        "fit_rows": len(tr),
        "test_rows": len(te),
        "rows": {k: [float(v) for v in a] for k, a in rows.items()},
        "chosen": chosen["auto"],
        "chosen_by": chosen,
        "seconds": time.perf_counter() - t,
    }


def print_table(res: dict, limit: int | None = None) -> None:
    mats = res["materials"][:limit]
    keys = list(res["rows"])
    by = res.get("chosen_by", {"auto": res["chosen"]})
    print(f"{'material':26s}" + "".join(f"{k[:18]:>19s}" for k in keys) + "   chosen (" + ", ".join(by) + ")")  # fmt: skip
    for i, m in enumerate(mats):
        vals = "".join(f"{res['rows'][k][i]:19.3f}" for k in keys)
        print(f"{m[:26]:26s}{vals}   " + ", ".join(c[i] for c in by.values()))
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
    ap.add_argument(
        "--plan", choices=("paper32", "offplane", "both"), default="paper32",
        help="fitting rows of part 1 (see the module docstring)",
    )  # fmt: skip
    ap.add_argument("--materials", type=int, default=None, help="first N materials of each file")
    ap.add_argument("--no-merl", action="store_true", help="part 1 on rgl_textiles.npz only")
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
            z = np.load(f)
            L, V, S = z["light"], z["view"], z["split"]
            plans = ("paper32", "offplane") if args.plan == "both" else (args.plan,)
            test = np.nonzero(S == 1)[0]
            if args.plan != "paper32":  # every plan judged on the same rows
                added = offplane_rows(L, V, S)
                test = np.setdiff1d(test, added)
                result["offplane_rows"] = plan_geometry(L, V, added)
                print("offplane plan adds rows (theta_i, theta_r, theta_h, theta_d, |phi_d|, deg):")  # fmt: skip
                for g in result["offplane_rows"]:
                    print("  " + " ".join(f"{k}={v:.1f}" if k != "row" else f"row={v}" for k, v in g.items()))  # fmt: skip
            for plan in plans:
                fit_rows = plan_rows(L, V, S, plan)
                print(f"\n== plan {plan}: fitted on {len(fit_rows)} rows, judged on {len(test)}")
                part = {}
                res = held_out(f, cands, FIT_OPTIONS, extra, fit_rows, test, args.materials)
                print_table(res)
                part["rgl_textiles"] = res
                m = DATA / "measured" / "merl_dense.npz"
                if m.is_file() and not args.no_merl:
                    rm = held_out(m, cands, FIT_OPTIONS, extra, fit_rows, test, args.materials)
                    rows = rm["rows"]
                    worse = int(np.sum(np.array(rows["auto"]) > np.array(rows["paper (fast path, linear)"]) + 1e-4))  # fmt: skip
                    print(f"MERL ({len(rm['materials'])} materials): mean logrms paper {np.mean(rows['paper (fast path, linear)']):.4f}, ggx {np.mean(rows['ggx per-band (linear)']):.4f}, auto {np.mean(rows['auto']):.4f}; auto worse than paper on {worse}")  # fmt: skip
                    for k in rows:
                        if k.endswith("(alone)") or k.startswith(("ggx_ior", "ggx_plane", "auto +")):  # fmt: skip
                            ref = "auto" if k.startswith("auto +") else "ggx_ior (log)"
                            d = np.array(rows[k]) - np.array(rows[ref]) if ref in rows else None
                            cmp = "" if d is None or k.startswith("ggx_ior") else f"; against {ref}: lower on {int(np.sum(d < -1e-4))}, higher on {int(np.sum(d > 1e-4))}"  # fmt: skip
                            print(f"  {k}: mean {np.mean(rows[k]):.4f}{cmp}")
                    part["merl_dense"] = rm
                if args.plan == "paper32":
                    result.update(part)
                else:
                    result.setdefault("plans", {})[plan] = part
    if args.only in (None, "synthetic"):
        names = args.models.split(",") if args.models else list(MODELS)
        result["synthetic"] = synthetic(names, args.pixels, args.scipy_pixels)
    if args.only in (None, "auto"):
        result["auto_mix"] = auto_mix(args.auto_pixels)
    tag = ("models" if args.only is None else f"models_{args.only}") + ("_candidates" if args.candidates else "")  # fmt: skip
    if args.plan != "paper32":
        tag += "_offplane"
    from _results import write_results  # benchmarks/ (imported here: tests import this file)

    print("wrote", write_results(tag, result))


if __name__ == "__main__":
    main()
