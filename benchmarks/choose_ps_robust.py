"""Choose the hyper-parameters of ``silkjax.photometric.normals(method="robust")`` on SYNTHETIC
scenes only (issue 17): the number of reweighting steps ``iterations`` and the step
``curve_from`` from which the joint solve fits the shading curve and the fewest readings
``curve_min`` with which a pixel fits it (``method="robust"``), and,
for the curve-dividing IRLS it replaced (``method="irls_curve"``), the shading-curve bound
``curve`` and ``curve_from`` (the biweight cut, shadow cut and the IRLS step count were chosen
earlier on the same kind of scenes, see ``silkjax/photometric.py``).

24 scenes: spheres (3000 normals up to 75 deg from the view), 12 and 96 lights up to 65 deg;
grey observations with, per scene, Lambertian plus noise, Gaussian and GGX specular lobes of
several widths and strengths, cast shadows, a diffuse darker than Lambert at grazing incidence,
a silk-strong lobe, and "mixed" scenes with Wolff (Fresnel transmission) diffuse, soft
terminators, ambient light, mesoscale self-shadowing (Smith G1) and 8-bit quantisation; 1 %
multiplicative and 0.2 % additive noise. The real DiLiGenT objects are NOT used here; the
choice is the grid point with the lowest mean error over the scenes.

    .venv/bin/python benchmarks/choose_ps_robust.py [--pixels 3000] [--quick]

``--quick`` scores only the baselines and the joint solve's grid.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def lights(K, rng, max_theta):
    u = rng.uniform(np.cos(max_theta), np.cos(np.radians(5)), K)
    th, ph = np.arccos(u), rng.uniform(0, 2 * np.pi, K)
    return np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def sphere_normals(P, rng, max_tilt=1.309):  # 75 deg
    u = rng.uniform(np.cos(max_tilt), 1, P)
    th, ph = np.arccos(u), rng.uniform(0, 2 * np.pi, P)
    return np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def _lobe(N, L, rng, beta, mu, lobe):
    V = np.array([0, 0, 1.0])
    H = L + V
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    nh = np.clip(N @ H.T, -1, 1)
    P = N.shape[0]
    b = beta * rng.uniform(0.5, 1.5, (P, 1))
    m = mu * rng.uniform(0.7, 1.3, (P, 1))
    if lobe == "gaussian":
        D = np.exp(-((np.arccos(nh) / m) ** 2))
    else:  # GGX, peak 1
        a2 = m**2
        D = a2 / (nh**2 * (a2 - 1) + 1) ** 2 * a2
    return b * D / np.maximum(N[:, 2:3], 0.05) * ((N @ L.T) > 0)


def _cast(y, L, rng, floor, cast):
    P = y.shape[0]
    az = rng.uniform(0, 2 * np.pi, P)
    occ = np.column_stack([np.cos(az), np.sin(az), np.full(P, 0.3)])
    occ /= np.linalg.norm(occ, axis=1, keepdims=True)
    blocked = ((occ @ L.T) > np.cos(cast)) & (rng.uniform(size=(P, 1)) < 0.5)
    return np.where(blocked, floor + 0.1 * y, y)


def render(N, L, rng, *, beta=0.5, mu=0.2, lobe="gaussian", cast=0.0, rough_diffuse=0.0):
    rho = rng.uniform(0.2, 0.9, N.shape[0])
    nl = N @ L.T
    diff = np.maximum(nl, 0)
    if rough_diffuse:
        diff = diff * (1 - rough_diffuse * (1 - diff))
    y = rho[:, None] * diff + _lobe(N, L, rng, beta, mu, lobe)
    if cast:
        y = _cast(y, L, rng, 0.0, cast)
    y = y * (1 + 0.01 * rng.standard_normal(y.shape)) + 0.002 * rng.standard_normal(y.shape)
    return np.maximum(y, 0)


def render_mixed(N, L, rng, *, beta=0.4, mu=0.2, lobe="gaussian", cast=0.5, bits=None, meso=0.0):
    P = N.shape[0]
    rho = rng.uniform(0.2, 0.9, P)
    nl = N @ L.T
    e = 0.15  # soft terminator (extended source, interreflection)
    soft = np.where(nl > e, nl, np.where(nl < -e, 0.0, (nl + e) ** 2 / (4 * e)))
    F = 0.04 + 0.96 * (1 - np.clip(nl, 0, 1)) ** 5  # Wolff: Fresnel transmission
    soft = soft * (1 - F) / 0.96
    if meso:
        m_ = meso * rng.uniform(0.5, 1.5, (P, 1))
        c_ = np.clip(nl, 1e-4, 1)
        a_ = c_ / (m_ * np.sqrt(1 - c_**2) + 1e-9)
        g1 = np.where(a_ < 1.6, (3.535 * a_ + 2.181 * a_**2) / (1 + 2.276 * a_ + 2.577 * a_**2), 1)
        soft = soft * np.where(nl > 0, g1, 1.0)
    ambient = 0.02
    y = rho[:, None] * (soft + ambient) + _lobe(N, L, rng, beta, mu, lobe)
    if cast:
        y = _cast(y, L, rng, rho[:, None] * ambient, cast)
    y = y * (1 + 0.01 * rng.standard_normal(y.shape)) + 0.002 * rng.standard_normal(y.shape)
    y = np.maximum(y, 0)
    if bits:
        q = (2**bits - 1) / np.percentile(y, 99.5)
        y = np.minimum(np.round(y * q), 2**bits - 1) / q
    return y


SCENES = {
    "lambert": dict(beta=0.0),
    "gauss_shiny": dict(beta=0.8, mu=0.12),
    "gauss_broad": dict(beta=0.3, mu=0.3),
    "ggx_tail": dict(beta=0.4, mu=0.25, lobe="ggx"),
    "cast": dict(beta=0.3, mu=0.15, cast=0.6),
    "rough_diffuse": dict(beta=0.3, mu=0.2, rough_diffuse=0.3),
    "silkish": dict(beta=1.2, mu=0.3),
}
MIXED = {
    "mix": dict(),
    "mix_meso": dict(meso=0.4),
    "shiny_meso": dict(beta=0.8, mu=0.12, meso=0.3),
    "8bit_meso": dict(bits=8, meso=0.4),
    "silk_meso": dict(beta=1.2, mu=0.3, cast=0.0, meso=0.3),
}


def scenes(pixels, seed=1):
    rng = np.random.default_rng(seed)
    out = []
    for K in (12, 96):
        L = lights(K, rng, np.radians(65))
        for name, kw in MIXED.items():
            N = sphere_normals(pixels, rng)
            out.append((f"{name}/{K}", render_mixed(N, L, rng, **kw), L, N))
        for name, kw in SCENES.items():
            N = sphere_normals(pixels, rng)
            out.append((f"{name}/{K}", render(N, L, rng, **kw), L, N))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pixels", type=int, default=3000)
    ap.add_argument("--quick", action="store_true", help="skip the irls_curve grid")
    args = ap.parse_args()
    import jax.numpy as jnp

    from silkjax import photometric as ps

    data = [
        (n, jnp.asarray(Y, jnp.float32), jnp.asarray(L, jnp.float32), N)
        for n, Y, L, N in scenes(args.pixels)
    ]

    def score(**kw):
        e = [
            float(jnp.mean(ps.angular_error(ps.normals(Y, L, **kw).normals, N)))
            for _, Y, L, N in data
        ]
        return float(np.mean(e)), e

    rows = {}
    for label, kw in [("lstsq", dict(method="lstsq")), ("trimmed", dict(method="trimmed"))] + [
        ("irls (curve 0)", dict(method="irls"))
    ]:
        rows[label] = score(**kw)
    rows["irls_curve (8 steps, curve 1 from 2)"] = score(method="irls_curve")
    for start in (0, 1, 2):
        for steps in (3, 4, 5, 6) if start == 1 else (3, 4, 5) if start == 0 else (4, 5):
            rows[f"robust from={start} iterations={steps}"] = score(
                method="robust", curve_from=start, iterations=steps
            )
    # the fewest readings in use for which a step fits the curve (ROBUST_CURVE_MIN), at the
    # chosen steps; its own rule: the lowest mean
    for cmin in (0, 5, 6, 7, 8, 9, 10, 12):
        rows[f"robust curve_min={cmin}"] = score(method="robust", curve_min=cmin)
    if not args.quick:
        for curve in (0.25, 0.5, 1.0):
            for start in (1, 2, 3, 4):
                rows[f"irls_curve curve={curve} from={start}"] = score(
                    method="irls_curve", curve=curve, curve_from=start
                )
    names = [n for n, *_ in data]
    print(f"{'configuration':<32}{'mean deg':>9}  per scene ({', '.join(names)})")
    for k, (m, e) in rows.items():
        print(f"{k:<32}{m:>9.3f}  " + " ".join(f"{x:.2f}" for x in e))
    # the joint solve's rule: the fewest steps (each costs ~0.6 of a least-squares solve) whose
    # mean is below the curve-dividing IRLS's, from the best curve_from at that step count
    ref = rows["irls_curve (8 steps, curve 1 from 2)"][0]
    fit = [k for k in rows if "iterations=" in k and rows[k][0] < ref]
    if fit:
        steps = min(int(k.split("iterations=")[1]) for k in fit)
        pick = min((k for k in fit if k.endswith(f"={steps}")), key=lambda k: rows[k][0])
        print(f"chosen (fewest steps below irls_curve's {ref:.3f}): {pick} ({rows[pick][0]:.3f})")
    cm = [k for k in rows if "curve_min=" in k]
    pick = min(cm, key=lambda k: rows[k][0])
    print(f"curve_min (lowest mean): {pick} ({rows[pick][0]:.3f})")
    for prefix in ("robust", "irls_curve"):
        keys = [k for k in rows if k.startswith(prefix)]
        best = min(keys, key=lambda k: rows[k][0])
        print(f"lowest mean of {prefix}: {best} ({rows[best][0]:.3f} deg)")
    print(json.dumps({k: v[0] for k, v in rows.items()}))


if __name__ == "__main__":
    main()
