"""Rendering speed: the GPU renderer (moderngl, headless EGL) in frames per second at 1024² and
4096² maps, and the JAX reference renderer's milliseconds per frame, in one run.

Maps: the woven sample's truth (normals, β, μ) with a 7-vector spectral basis and random
coefficients, Gaussian facets; light and view change every frame (so nothing is cached). The
GPU figure includes the draw and ``ctx.finish()``; it does not include reading the frame back
(a viewer shows it) — a separate column gives draw + read-back. On a machine without a GPU the
"GPU" is Mesa's llvmpipe on the CPU cores.

Each size is measured twice in the same run: the paper's maps (β, μ, n) and maps of the model
family (each pixel's model drawn among all ten of :mod:`silkjax.models`, parameters in their
test ranges, the anisotropic sample's fibre angles), rendered through the per-model shader
functions and, for the reference, the models' own ``evaluate``.

    ./dev bench render [--sizes 1024,4096] [--frames 20]

Writes benchmarks/results/render.json.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from silkjax_cli.xla import tune_xla  # noqa: E402

tune_xla()

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def maps(size: int, k: int = 7):
    from silkjax import datasets, synthetic

    s = synthetic.woven_sample(size, size, pitch=max(4.0, size / 64))
    _, train = datasets.rawtoaces_training()
    mean = train.mean(axis=0)
    u, _, _ = np.linalg.svd((train - mean).T, full_matrices=False)
    basis = u[:, :k]
    rng = np.random.default_rng(0)
    coef = rng.normal(0, 0.3, (size, size, k)).astype(np.float32)
    return (
        coef,
        mean,
        basis,
        s.specular.astype(np.float32),
        s.roughness.astype(np.float32),
        s.refractive_index.astype(np.float32),
        s.normals.astype(np.float32),
    )


def family(size: int, N: np.ndarray):
    """(models, index, theta, weights) of a family map: every model, drawn per pixel."""
    from silkjax import synthetic
    from silkjax.models import MODELS
    from silkjax.render import FAMILY_THETA, FAMILY_WEIGHTS

    ranges = {
        "paper": [(0.1, 0.5)], "paper_per_band": [(0.1, 0.5)], "beckmann": [(0.08, 0.5)],
        "ggx": [(0.05, 0.45)], "ggx_ior": [(0.05, 0.45), (1.2, 2.2)],
        "gtr": [(0.05, 0.45), (1.5, 4.0)], "ggx_fresnel": [(0.05, 0.45), (2.0, 8.0)],
        "ggx2": [(0.05, 0.3), (1.5, 5.0)], "sheen": [(0.05, 0.45), (0.2, 0.9)],
        "anisotropic": [(0.05, 0.3), (1.5, 8.0), (0.0, np.pi)],
    }  # fmt: skip
    models = tuple(MODELS)
    rng = np.random.default_rng(1)
    idx = rng.integers(0, len(models), (size, size)).astype(np.int32)
    theta = np.zeros((size, size, FAMILY_THETA), np.float32)
    for k, name in enumerate(models):
        sel = idx == k
        for j, (lo, hi) in enumerate(ranges[name]):
            theta[..., j][sel] = rng.uniform(lo, hi, sel.sum())
    s = synthetic.woven_sample(size, size, pitch=max(4.0, size / 64), reflection="anisotropic")
    aniso = idx == models.index("anisotropic")
    theta[..., 2][aniso] = s.fibre_angle[aniso]
    weights = rng.uniform(0.1, 0.6, (size, size, FAMILY_WEIGHTS)).astype(np.float32)
    return models, idx, theta, weights


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1024,4096")
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp

    from silkjax import datasets, render
    from silkjax.viewer import GPURenderer

    E, cm = datasets.illuminant("D65"), datasets.cmfs()
    rows = []
    for size in (int(x) for x in args.sizes.split(",")):
        coef, mean, basis, beta, mu, n, N = maps(size)
        fam = family(size, N)
        for variant in ("paper", "family"):
            kw = {"family": fam} if variant == "family" else {}
            g = GPURenderer(coef, mean, basis, beta, mu, n, N, **kw)
            dirs = []
            for i in range(args.frames + 1):
                a = 2 * np.pi * i / args.frames
                dirs.append(np.array([0.5 * np.cos(a), 0.5 * np.sin(a), np.sqrt(0.75)]))
            up = np.array([0.0, 0.0, 1.0])
            g.set_view(dirs[0], up, E, cm)
            g.draw()
            g.ctx.finish()
            t = time.perf_counter()
            for d in dirs[1:]:
                g.set_view(d, up, E, cm)
                g.draw()
                g.ctx.finish()
            gpu = (time.perf_counter() - t) / args.frames
            t = time.perf_counter()
            for d in dirs[1:4]:
                g.set_view(d, up, E, cm)
                g.draw()
                g.read()
            gpu_read = (time.perf_counter() - t) / 3
            gl_renderer = g.ctx.info["GL_RENDERER"]
            g.release()
            extra = {}
            if variant == "family":
                models, idx, theta, weights = fam
                extra = dict(
                    model=jnp.asarray(idx), theta=jnp.asarray(theta),
                    weights=jnp.asarray(weights), models=models,
                )  # fmt: skip
            rm = render.RenderMaps(
                jnp.asarray(coef),
                jnp.asarray(beta),
                jnp.asarray(mu),
                jnp.asarray(n),
                jnp.asarray(N),
                jnp.asarray(mean, jnp.float32),
                jnp.asarray(basis, jnp.float32),
                **extra,
            )
            Ej, cj = jnp.asarray(E, jnp.float32), jnp.asarray(cm, jnp.float32)
            jax.block_until_ready(render.render(rm, dirs[0], up, Ej, cj))
            reps = 3 if size <= 1024 else 1
            t = time.perf_counter()
            for d in dirs[1 : 1 + reps]:
                jax.block_until_ready(render.render(rm, d, up, Ej, cj))
            ref = (time.perf_counter() - t) / reps
            rows.append(
                {
                    "size": size,
                    "maps": variant,
                    "gpu_fps": 1 / gpu,
                    "gpu_ms": 1e3 * gpu,
                    "gpu_read_ms": 1e3 * gpu_read,
                    "jax_ms": 1e3 * ref,
                    "ratio": ref / gpu,
                }
            )
            print(
                f"{size}x{size} {variant:6s}: GPU {1 / gpu:7.1f} fps ({1e3 * gpu:7.1f} ms; with "
                f"read-back {1e3 * gpu_read:7.1f} ms)  JAX reference {1e3 * ref:8.1f} ms/frame  "
                f"({ref / gpu:5.1f}x)",
                flush=True,
            )
    renderer = gl_renderer
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _results import write_results

    print(f"GL renderer: {renderer}")
    print(
        f"wrote {write_results('render', {'gl_renderer': renderer, 'frames': args.frames, 'rows': rows})}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
