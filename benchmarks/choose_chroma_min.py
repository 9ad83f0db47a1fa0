"""Choose `silkjax.pipeline.normals.CHROMA_MIN` on synthetic data (not on the DiLiGenT objects
that test it): above which chroma does the specular-free SUV photometric stereo beat robust grey
photometric stereo?

Synthetic spheres (normals up to 60° from the view, P pixels) of random diffuse colours whose
saturation runs from grey to strongly coloured, with a neutral Torrance–Sparrow highlight
(Gaussian facets, β 0.05–0.6, μ 0.1–0.35 rad, n = 1.55, view along +z), shot and read noise as
the synthetic capture's (0.5 % shot, 5e-4 read), saturation at 0.98 masked, and a 2 % per-band white-balance error (the highlight's colour
is (1, 1, 1) only as well as the white reference normalises it). Two light sets: the
synthetic capture's 12 PS lights (35°/55° alternating around the azimuth) and 40 random lights
within 60°. Both methods are the pipeline's own code (:func:`silkjax.pipeline.ps_normals`'s
"suv" rule with the threshold at +inf, i.e. its grey fallback everywhere, and at 0, i.e. SUV
wherever it is valid). The
error is binned by the *measured* chroma of :func:`silkjax.photometric.specular_free` (what the
threshold sees). The chosen threshold is the lowest bin edge from which SUV's mean error stays at
or below robust PS's in every higher bin, for every light set and seed.

Run: ``.venv/bin/python benchmarks/choose_chroma_min.py`` (a minute on 2 cores); writes
``benchmarks/results/choose_chroma_min.json``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

BINS = np.arange(0.0, 0.5001, 0.025)


def lights_capture(K: int = 12) -> np.ndarray:
    out = []
    for i in range(K):
        th, ph = math.radians(35.0 if i % 2 == 0 else 55.0), math.radians(-180.0 + 360.0 * i / K)
        out.append([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    return np.asarray(out)


def lights_random(K: int, rng) -> np.ndarray:
    th = np.arccos(rng.uniform(np.cos(np.radians(60)), np.cos(np.radians(5)), K))
    ph = rng.uniform(-np.pi, np.pi, K)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)


def scene(L: np.ndarray, P: int, rng, beta_range=(0.05, 0.6), noise=(0.005, 5e-4, 0)):
    """Observations ``(P, K, 3)``, usable mask ``(P, K)``, true normals ``(P, 3)``."""
    import jax.numpy as jnp

    from silkjax import geometry, reflectance

    th = np.arccos(rng.uniform(np.cos(np.radians(60)), 1.0, P))
    ph = rng.uniform(-np.pi, np.pi, P)
    N = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)
    # diffuse colour: grey level g plus a saturation s along a random hue orthogonal to white
    e = np.ones(3) / np.sqrt(3)
    u = rng.normal(size=(P, 3))
    u -= (u @ e)[:, None] * e
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    g = rng.uniform(0.25, 0.7, P)
    s = rng.uniform(0.0, 0.8, P) * g
    c = np.clip(g[:, None] + s[:, None] * u, 0.02, 1.0)
    beta = np.exp(rng.uniform(*np.log(beta_range), P))  # log-uniform
    mu = rng.uniform(0.1, 0.35, P)
    V = np.array([0.0, 0.0, 1.0])
    white_error = 1.0 + rng.normal(0.0, 0.02, 3)
    geom = geometry.geometry(
        jnp.asarray(N, jnp.float32)[:, None], jnp.asarray(L, jnp.float32)[None], jnp.asarray(V)
    )
    rho = np.asarray(
        reflectance.band_reflectance(
            geom,
            jnp.asarray(c, jnp.float32)[:, None, :],
            # the highlight has the illuminant's colour, which white normalisation makes
            # (1, 1, 1) only up to a white-balance error: 2 % per band, fixed per scene
            jnp.asarray(beta[:, None, None] * white_error, jnp.float32),
            jnp.asarray(mu, jnp.float32)[:, None],
            1.55,
        )
    )  # (P, K, 3)
    shot, read, bits = noise
    y = rho + np.sqrt(shot**2 * np.maximum(rho, 0) + read**2) * rng.standard_normal(rho.shape)
    if bits:
        y = np.round(np.clip(y, 0, 1) * (2**bits - 1)) / (2**bits - 1)
    ok = np.all(y < 0.98, axis=2)
    return np.clip(y, 0, 1).astype(np.float32), ok.astype(np.float32), N


def measure(L, P, seed, beta_range, noise):
    """Per pixel: measured chroma, grey-fallback and SUV angular errors (degrees), both valid."""
    import jax.numpy as jnp

    import silkjax.pipeline.normals as pn
    from silkjax import photometric

    rng = np.random.default_rng(seed)
    Y, Wt, N = scene(L, P, rng, beta_range, noise)
    saved = pn.CHROMA_MIN
    try:
        pn.CHROMA_MIN = math.inf  # the rule's grey fallback everywhere
        robust, valid_r, _ = pn.ps_normals(Y, Wt, L, "suv")
        pn.CHROMA_MIN = 0.0  # SUV wherever it is valid
        suv, valid_s, _ = pn.ps_normals(Y, Wt, L, "suv")
    finally:
        pn.CHROMA_MIN = saved
    _, chroma = photometric.specular_free(jnp.asarray(Y))
    err = lambda A: np.degrees(np.arccos(np.clip(np.sum(A * N, axis=1), -1, 1)))  # noqa: E731
    ok = valid_r & valid_s
    return np.asarray(chroma)[ok], err(robust)[ok], err(suv)[ok]


def table(chroma, er, es):
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (chroma >= lo) & (chroma < hi)
        if m.sum() >= 50:
            rows.append((float(lo), int(m.sum()), float(er[m].mean()), float(es[m].mean())))
    return rows


REGIMES = {
    # DiLiGenT-like objects: weak, sparse highlights
    "weak highlights (beta 0.05-0.6)": (0.05, 0.6),
    # the synthetic silk's warp/weft beta are 12 and 6: broad, strong sheen
    "silk highlights (beta 2-15)": (2.0, 15.0),
}
NOISE = {
    # the synthetic capture's camera: 0.5 % shot noise, 5e-4 read noise, 16-bit
    "16-bit, 0.5 % shot noise": (0.005, 5e-4, 16),
    # a consumer camera's 8-bit JPEG-like output: 2 % shot noise, 8-bit quantisation
    "8-bit, 2 % shot noise": (0.02, 2e-3, 8),
}
THRESHOLDS = np.round(np.arange(0.0, 0.5001, 0.025), 3)


def main() -> None:
    from _results import write_results

    results = {}
    # mean error of the pipeline's rule (SUV at chroma >= t, robust below) per threshold t,
    # averaged with equal weight over regimes, light sets and seeds
    score = np.zeros(len(THRESHOLDS))
    runs = 0
    for (regime, br), (noise_name, noise) in itertools.product(REGIMES.items(), NOISE.items()):
        for seed in (0, 1):
            for name, L in (
                ("capture 12 lights", lights_capture()),
                ("40 random lights", lights_random(40, np.random.default_rng(100 + seed))),
            ):
                chroma, er, es = measure(L, 10000, seed, br, noise)
                rule = [float(np.where(chroma >= t, es, er).mean()) for t in THRESHOLDS]
                score += np.asarray(rule)
                runs += 1
                rows = table(chroma, er, es)
                key = f"{regime}, {noise_name}, {name}, seed {seed}"
                results[key] = {
                    "rule_mean_error_deg": dict(zip(map(str, THRESHOLDS), rule)),
                    "bins": rows,
                }
                if seed == 0:
                    print(f"\n{key}")
                    print(f"{'chroma':>8} {'pixels':>7} {'robust':>8} {'SUV':>8}")
                    for lo, n, r, s_ in rows:
                        print(f"{lo:8.3f} {n:7d} {r:8.2f} {s_:8.2f}")
    score /= runs
    best = float(THRESHOLDS[int(np.argmin(score))])
    print("\nmean error of the rule over all runs, by threshold:")
    for t, v in zip(THRESHOLDS, score):
        print(f"  {t:5.3f}  {v:6.3f} deg{'   <- chosen' if t == best else ''}")
    print(f"chosen CHROMA_MIN = {best:.3f}")
    out = {
        "chosen": best,
        "score_by_threshold": dict(zip(map(str, THRESHOLDS), score.tolist())),
        "runs": results,
    }
    print("written:", write_results("choose_chroma_min", out))


if __name__ == "__main__":
    main()
