"""Rendering speed: the GPU renderer (moderngl, headless EGL) in frames per second at 1024² and
4096² maps, and the JAX reference renderer's milliseconds per frame, in one run.

Maps: the woven sample's truth (normals, β, μ) with a 7-vector spectral basis and random
coefficients, Gaussian facets; light and view change every frame (so nothing is cached). The
GPU figure includes the draw and ``ctx.finish()``; it does not include reading the frame back
(a viewer shows it) — a separate column gives draw + read-back. On a machine without a GPU the
"GPU" is Mesa's llvmpipe on the CPU cores.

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
        g = GPURenderer(coef, mean, basis, beta, mu, n, N)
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
        rm = render.RenderMaps(
            jnp.asarray(coef),
            jnp.asarray(beta),
            jnp.asarray(mu),
            jnp.asarray(n),
            jnp.asarray(N),
            jnp.asarray(mean, jnp.float32),
            jnp.asarray(basis, jnp.float32),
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
                "gpu_fps": 1 / gpu,
                "gpu_ms": 1e3 * gpu,
                "gpu_read_ms": 1e3 * gpu_read,
                "jax_ms": 1e3 * ref,
                "ratio": ref / gpu,
            }
        )
        print(
            f"{size}x{size}: GPU {1 / gpu:7.1f} fps ({1e3 * gpu:7.1f} ms; with read-back "
            f"{1e3 * gpu_read:7.1f} ms)  JAX reference {1e3 * ref:8.1f} ms/frame  ({ref / gpu:5.1f}x)",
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
