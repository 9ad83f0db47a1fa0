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


def ps_kernel(
    method: str, solver: str, echo=None, *, per_pixel_lights: bool = False
) -> tuple[str, str]:
    """The kernel the fit stage's photometric stereo takes, ``"native"`` or ``"jax"``, and why
    (one clause, for the run's log and ``summary.json``): the native robust kernel of
    :func:`silkjax.photometric.normals` for ``--ps-method robust`` unless ``--solver batched``,
    where ``kernel="auto"`` would take it (:func:`silkjax.photometric.native_problem`); JAX
    otherwise, and for `per_pixel_lights` (a perspective capture's near lamp: each pixel its
    own directions, which the native kernel does not take; :func:`ps_normals` runs those in
    JAX whatever its `kernel`). Loads the kernel, building it on a machine's first use: `echo`
    (if given) is told first."""
    from silkjax import photometric

    if method != "robust":
        return "jax", f"--ps-method {method} runs in JAX"
    if solver == "batched":
        return "jax", "--solver batched: the pure-JAX kernels"
    if per_pixel_lights:
        return "jax", "per-pixel lamp directions (a near lamp) run in JAX"
    if echo is not None:
        import jax

        from silkjax import native

        # (no build where JAX's device is not a CPU: native_problem says so before loading)
        if jax.default_backend() == "cpu" and native.ps_needs_build():
            echo(
                "building the native photometric-stereo kernel with the C++ compiler (once "
                f"per machine; cached in {native.cache_dir()})"
            )
    why = photometric.native_problem(method)
    if why is not None:
        return "jax", why
    return "native", "the native robust kernel covers it"


def ps_normals(
    Y: np.ndarray,
    Wt: np.ndarray,
    lights: np.ndarray,
    method: str,
    *,
    return_confidence: bool = False,
    kernel: str = "jax",
):
    """Normals from the photometric-stereo observations ``Y (P, K, 3)`` with usable mask
    ``Wt (P, K)`` and light directions `lights` ``(K, 3)`` shared by all pixels or ``(P, K, 3)``
    per pixel (a near lamp). ``"suv"``: least squares on the specular-free SUV shading,
    refitted without the lights in each pixel's attached shadow, and robust grey photometric
    stereo where a pixel is too grey (:data:`CHROMA_MIN`) — the ``"trimmed"`` solve, with which
    that threshold was chosen; ``"robust"``/``"irls"``/``"trimmed"``/``"lstsq"``: that method of
    :func:`silkjax.photometric.normals` on the grey signal.

    `kernel`: :func:`silkjax.photometric.normals`'s ``kernel`` for the ``"robust"`` solve
    with shared lights (``"auto"``: its native kernel where it covers the call, the run's
    ``--solver`` allowing it); per-pixel lights and the other methods always run in JAX.

    Returns ``(normals (P, 3), valid (P,), albedo (P,))``, and with `return_confidence` a fourth
    entry, the photometric-stereo confidence ``(P,)`` in [0, 1]
    (:attr:`silkjax.photometric.PSResult.confidence` of the solve each pixel's normal came
    from; 0 where not valid)."""
    import jax.numpy as jnp

    from silkjax import photometric

    L = jnp.asarray(lights, jnp.float32)
    shared = L.ndim == 2  # the native kernel takes lights shared by all pixels only
    grey = photometric.normals(
        jnp.asarray(Y.mean(axis=2)),
        L,
        weights=jnp.asarray(Wt),
        # the grey fallback is the trimmed solve CHROMA_MIN was chosen with
        method="trimmed" if method == "suv" else method,
        kernel=kernel if method == "robust" and shared else "jax",
    )
    if method != "suv":
        out = (np.asarray(grey.normals), np.asarray(grey.valid), np.asarray(grey.albedo))
        return out + (np.asarray(grey.confidence),) if return_confidence else out
    shade, chroma = photometric.specular_free(jnp.asarray(Y))
    suv = photometric.normals(shade, L, weights=jnp.asarray(Wt), method="lstsq")
    # attached shadows: drop the lights below 5 deg above each pixel's first-pass horizon, refit
    Ln = np.asarray(L)
    n1 = np.asarray(suv.normals)
    shading = n1 @ Ln.T if Ln.ndim == 2 else np.einsum("pc,pkc->pk", n1, Ln)
    lit = shading > np.sin(np.radians(5.0))
    suv = photometric.normals(shade, L, weights=jnp.asarray(Wt * lit), method="lstsq")
    use = np.asarray(chroma >= CHROMA_MIN) & np.asarray(suv.valid)
    N = np.where(use[:, None], np.asarray(suv.normals), np.asarray(grey.normals))
    out = (N.astype(np.float32), np.asarray(grey.valid) | use, np.asarray(grey.albedo))
    if not return_confidence:
        return out
    conf = np.where(use, np.asarray(suv.confidence), np.asarray(grey.confidence))
    return out + (conf.astype(np.float32),)
