"""The fit recovers parameters from observations it did not make: noise-free band values
computed by the independent NumPy derivation of ``test_reflectance_reference.py`` (not by
:mod:`silkjax.reflectance`, which the fit shares with the synthetic data), at off-specular and
grazing configurations where the V-cavity G is well below 1. A bug in the model the fit
evaluates (dropped shadowing, a wrong facet distribution) no longer cancels."""

from __future__ import annotations

import numpy as np
import pytest
from test_reflectance_reference import d_vec, np_lobe, np_vcavity

from silkjax import fit


def _observations(kind, mu_scale):
    rng = np.random.default_rng(5)
    # 28 configurations around the mirror direction and off it, grazing ones included
    L = np.array([d_vec(t, p) for t, p in zip(rng.uniform(10, 80, 28), rng.uniform(-180, 180, 28))])
    V = np.array([d_vec(t, p) for t, p in zip(rng.uniform(5, 80, 28), rng.uniform(-180, 180, 28))])
    # make half of them near-specular so every pixel sees its highlight
    V[::2] = L[::2] * [-1, -1, 1] + rng.normal(0, 0.08, (14, 3))
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    P = 6
    tilt = rng.uniform(0, 15, P)
    N = np.array([d_vec(t, p) for t, p in zip(tilt, rng.uniform(-180, 180, P))])
    d = rng.uniform(0.05, 0.6, (P, 3))
    beta = rng.uniform(0.3, 1.5, P)
    mu = rng.uniform(0.15, 0.35, P) * mu_scale
    y = np.zeros((P, len(L), 3))
    G = np.zeros((P, len(L)))
    for p in range(P):
        for j in range(len(L)):
            ci, cr = N[p] @ L[j], N[p] @ V[j]
            lobe = np_lobe(N[p], L[j], V[j], mu[p], 1.55, kind)
            y[p, j] = (max(ci, 0) if (ci > 0 and cr > 0) else 0.0) * d[p] + beta[p] * lobe
            G[p, j] = np_vcavity(N[p], L[j], V[j]) if (ci > 0 and cr > 0) else 1.0
    return y, L, V, N, d, beta, mu, G


@pytest.mark.parametrize("kind, mu_scale", [("gaussian", 1.0), ("ggx", 0.8)])
def test_fit_recovers_parameters_from_independent_observations(kind, mu_scale):
    y, L, V, N, d, beta, mu, G = _observations(kind, mu_scale)
    lit = (N @ L.T > 0.05) & (N @ V.T > 0.05)
    assert (G[lit] < 0.9).sum() >= 12  # shadowing matters in the data
    r = fit.fit_torrance_sparrow(
        y.astype(np.float32), L, V, N, distribution=kind, refractive_index=1.55
    )
    assert np.all(r.converged)
    np.testing.assert_allclose(r.diffuse, d, rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(r.specular, beta, rtol=2e-3)
    np.testing.assert_allclose(r.roughness, mu, rtol=2e-3)
    assert np.all(r.rms < 1e-3), r.rms
