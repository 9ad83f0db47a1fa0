"""The synthetic woven sample with the anisotropic sheen (issue 13 item 5): the paper's model
beside the richer models, held-out, on the same pixels and views in one run.

The sample (:func:`silkjax.synthetic.woven_sample`, ``reflection="anisotropic"``: warp and weft
fibre directions, the family's anisotropic GGX lobe) is observed per pixel through the
simulated six-band camera's band values at J configurations
(:func:`silkjax.synthetic.configurations`) with 1 % multiplicative noise; every 4th view is
held out (as ``silkjax fit``'s held-out check), the models are fitted on the rest with
:func:`silkjax.fit.fit_reflectance` at the true normals and predict the held-out views with
:func:`silkjax.fit.predict`. Metric (issue 13): ``logrms = sqrt(mean((log(1+ρ_pred) −
log(1+ρ_meas))²))`` over held-out rows and bands. The paper-model sample (the default) is the
control: there the paper's model is the truth.

Fibre angle: the anisotropic fit on all views, median |Δψ| (mod π) over pixels whose sheen is
seen (the true lobe reaches 0.02 in some view).

    .venv/bin/python benchmarks/bench_woven.py [--size 48] [--views 32]

Writes benchmarks/results/woven.json.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

MODELS = ("paper", "ggx", "sheen", "anisotropic", ("paper", "ggx", "anisotropic"))


def observations(size: int, views: int, reflection: str, noise: float, seed: int = 0):
    """``(y (P, J, B), L, V (J, 3), N (P, 3), sample)`` of a `size`² woven sample."""
    from silkjax import synthetic
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene

    scene = SyntheticScene(SimulationOptions(size, size, reflection=reflection, seed=seed))
    s, d = scene.sample, scene.diffuse
    L, V = synthetic.configurations(views, seed=seed)
    y = np.stack([synthetic.render_bands(s, d, L[j], V[j]) for j in range(views)], axis=2)
    P = size * size
    y = y.reshape(P, views, -1)
    rng = np.random.default_rng(seed + 7)
    y = y * (1 + noise * rng.standard_normal(y.shape))
    return y.astype(np.float32), L, V, s.normals.reshape(P, 3).astype(np.float32), s


def logrms(pred, meas, w):
    e = (np.log1p(np.maximum(pred, -0.99)) - np.log1p(np.maximum(meas, -0.99))) ** 2
    return float(np.sqrt(np.sum(e * w) / np.sum(w)))


def run_one(y, L, V, N, held, model):
    from silkjax import fit

    wf = np.where(held[None, :, None], 0.0, 1.0).astype(np.float32) * np.ones_like(y)
    t0 = time.perf_counter()
    r = fit.fit_reflectance(y, L, V, N, model=model, weights=wf, paper_fast_path=False)
    dt = time.perf_counter() - t0
    pred = fit.predict(r, L[held], V[held])
    meas = y[:, held]
    w = np.isfinite(meas) & (meas > -1)
    return r, logrms(pred, meas, w), dt


def fibre_error(size, views, y, L, V, N, s) -> dict:
    from silkjax import fit
    from silkjax.models import MODELS as REG
    from silkjax.models import make_frame

    r = fit.fit_reflectance(y, L, V, N, model="anisotropic", paper_fast_path=False)
    psi = np.asarray(r.params["anisotropic"]["fibre_angle"], np.float64)
    true = s.fibre_angle.reshape(-1)
    d = np.abs(np.mod(psi - true + np.pi / 2, np.pi) - np.pi / 2)
    # the true lobe's largest value over the views, per pixel
    m = REG["anisotropic"]
    theta = np.stack([s.roughness, s.elongation, s.fibre_angle], -1).reshape(-1, 3)
    import jax
    import jax.numpy as jnp

    lobe = jax.vmap(
        lambda n, t: m.evaluate(t, make_frame(n, jnp.asarray(L), jnp.asarray(V)))[:, 1]
    )(jnp.asarray(N), jnp.asarray(theta, jnp.float32))
    seen = (np.asarray(lobe).max(axis=1) * s.specular.reshape(-1)) > 0.02
    conv = np.asarray(r.converged)
    return {
        "fibre_err_median_deg": float(np.degrees(np.median(d[seen]))) if seen.any() else None,
        "fibre_err_p90_deg": float(np.degrees(np.percentile(d[seen], 90))) if seen.any() else None,
        "sheen_seen_fraction": float(seen.mean()),
        "converged_fraction": float(conv.mean()),
    }


def main(argv=None) -> int:
    from _results import write_results

    from silkjax.pipeline.reflection import held_out_views

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--views", type=int, default=32)
    ap.add_argument("--noise", type=float, default=0.01)
    a = ap.parse_args(argv)
    held = held_out_views(a.views)
    rows = []
    extra = {}
    for reflection in ("anisotropic", "paper"):
        y, L, V, N, s = observations(a.size, a.views, reflection, a.noise)
        for model in MODELS:
            r, e, dt = run_one(y, L, V, N, held, model)
            name = model if isinstance(model, str) else "choice(" + ",".join(model) + ")"
            chosen = {}
            if not isinstance(model, str):
                mdl = np.asarray(r.model)
                chosen = {c: float(np.mean(mdl == c)) for c in model}
            rows.append(
                {
                    "sample": reflection,
                    "model": name,
                    "heldout_logrms": e,
                    "fit_s": dt,
                    "chosen": chosen,
                }
            )
            print(f"{reflection:12s} {name:36s} held-out logrms {e:.4f}  ({dt:.1f} s)"
                  + (f"  chosen {chosen}" if chosen else ""), flush=True)  # fmt: skip
        if reflection == "anisotropic":
            extra = fibre_error(a.size, a.views, y, L, V, N, s)
            print(f"fibre angle (anisotropic fit, all views): {extra}", flush=True)
    base = {r["sample"]: r["heldout_logrms"] for r in rows if r["model"] == "paper"}
    print("\n| sample | model | held-out logrms | × paper's |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['sample']} | {r['model']} | {r['heldout_logrms']:.4f} | "
              f"{r['heldout_logrms'] / base[r['sample']]:.2f} |")  # fmt: skip
    path = write_results(
        "woven",
        {"size": a.size, "views": a.views, "noise": a.noise, "held_out": int(held.sum()),
         "rows": rows, "fibre": extra},
    )  # fmt: skip
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
