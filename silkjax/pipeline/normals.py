"""Photometric-stereo normals of the fit stage."""

from __future__ import annotations

import numpy as np

CHROMA_MIN = 0.125
"""Below this chroma (see :func:`silkjax.photometric.specular_free`) a pixel is too grey for
the specular-free projection and gets trimmed grey photometric stereo instead. Chosen on
synthetic data only (``benchmarks/choose_chroma_min.py``): spheres of random colours from grey
to saturated with neutral Torrance–Sparrow highlights (weak, DiLiGenT-like, and silk-strong),
16-bit/0.5 % and 8-bit/2 % noise, a 2 % white-balance error, 12 and 40 lights; 0.125 minimises
the mean normal error of this rule (1.49 deg, against 1.60 at 0.2 and 2.39 with SUV
everywhere). The real DiLiGenT ball and cat are the held-out check
(``tests/test_photometric.py``: 2.90 and 7.22 deg at 0.125; on them grey robust PS alone is
best, 2.28 and 7.05). The synthetic silk dyes are at 0.28-0.42, where SUV removes a 20 deg
bias."""


def ps_normals(Y: np.ndarray, Wt: np.ndarray, lights: np.ndarray, method: str):
    """Normals from the photometric-stereo observations ``Y (P, K, 3)`` with usable mask
    ``Wt (P, K)``. ``"suv"``: least squares on the specular-free SUV shading, refitted without
    the lights in each pixel's attached shadow, and robust grey photometric stereo where a pixel
    is too grey (:data:`CHROMA_MIN`) — the ``"trimmed"`` solve, with which that threshold was
    chosen; ``"robust"``/``"trimmed"``/``"lstsq"``: that method of
    :func:`silkjax.photometric.normals` on the grey signal."""
    import jax.numpy as jnp

    from silkjax import photometric

    L = jnp.asarray(lights, jnp.float32)
    grey = photometric.normals(
        jnp.asarray(Y.mean(axis=2)),
        L,
        weights=jnp.asarray(Wt),
        # the grey fallback is the trimmed solve CHROMA_MIN was chosen with; the IRLS "robust"
        # method is better on the ball and synthetic silk but worse on the real DiLiGenT cat
        # (7.83 against 7.22 deg in this rule), so the pipeline keeps the measured one
        method="trimmed" if method == "suv" else method,
    )
    if method != "suv":
        return np.asarray(grey.normals), np.asarray(grey.valid), np.asarray(grey.albedo)
    shade, chroma = photometric.specular_free(jnp.asarray(Y))
    suv = photometric.normals(shade, L, weights=jnp.asarray(Wt), method="lstsq")
    # attached shadows: drop the lights below 5 deg above each pixel's first-pass horizon, refit
    lit = (np.asarray(suv.normals) @ np.asarray(L).T) > np.sin(np.radians(5.0))
    suv = photometric.normals(shade, L, weights=jnp.asarray(Wt * lit), method="lstsq")
    use = np.asarray(chroma >= CHROMA_MIN) & np.asarray(suv.valid)
    N = np.where(use[:, None], np.asarray(suv.normals), np.asarray(grey.normals))
    return N.astype(np.float32), np.asarray(grey.valid) | use, np.asarray(grey.albedo)
