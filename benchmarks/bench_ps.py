"""Photometric-stereo throughput: silkjax.photometric.normals vs NumPy lstsq, and the memory floor.

2048×2048 pixels × 12 lights (synthetic Lambertian data, float32). Paths: silkjax's shared
pseudo-inverse (no weights), silkjax's per-pixel weighted closed-form 3×3 solves (weights given),
silkjax robust (per-pixel ranking + weighted solve), and NumPy's ``lstsq`` with all pixels as right-hand
sides. The floor is the bytes that must move (intensities in; normals, albedo, residual, valid
out) divided by the measured copy bandwidth of this machine. Writes benchmarks/results/ps.json.

    ./dev bench ps [--size 2048] [--lights 12] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _results import write_results


def best_of(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=2048)
    ap.add_argument("--lights", type=int, default=12)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from silkjax import photometric as ps

    P, K = args.size * args.size, args.lights
    rng = np.random.default_rng(0)
    th, ph = rng.uniform(0.2, 1.0, K), rng.uniform(0, 2 * np.pi, K)
    L = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)]).astype(
        np.float32
    )
    n = rng.normal(size=(P, 3)).astype(np.float32)
    n[:, 2] = np.abs(n[:, 2]) + 1
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    Y = (np.maximum(n @ L.T, 0) * rng.uniform(0.2, 0.9, (P, 1))).astype(np.float32)
    W = (Y > 0).astype(np.float32)
    Yj, Lj, Wj = jnp.asarray(Y), jnp.asarray(L), jnp.asarray(W)

    compile_s = {}
    paths = {
        "silkjax lstsq (shared pinv)": lambda: ps.normals(Yj, Lj),
        "silkjax weighted 3x3": lambda: ps.normals(Yj, Lj, weights=Wj),
        "silkjax robust": lambda: ps.normals(Yj, Lj, method="robust"),
    }
    timings = {}
    for name, fn in paths.items():
        t = time.perf_counter()
        jax.block_until_ready(fn())
        compile_s[name] = time.perf_counter() - t
        timings[name] = best_of(lambda fn=fn: jax.block_until_ready(fn()), args.repeat)

    def numpy_lstsq():
        x, *_ = np.linalg.lstsq(L, Y.T, rcond=None)
        rho = np.linalg.norm(x, axis=0)
        return x / np.maximum(rho, 1e-12), rho

    timings["numpy lstsq"] = best_of(numpy_lstsq, args.repeat)

    big = np.empty(64 << 20, np.uint8)
    dst = np.empty_like(big)
    copy_s = best_of(lambda: np.copyto(dst, big), 5)
    bandwidth = 2 * big.nbytes / copy_s  # read + write
    moved = (
        P * K * 4 + P * (3 + 1 + 1) * 4 + P
    )  # intensities in; normals, albedo, residual, valid out
    floor_s = moved / bandwidth

    base = timings["numpy lstsq"]
    print(
        f"photometric stereo, {args.size}x{args.size} px x {K} lights, float32, {jax.devices()[0].platform}"
    )
    print(f"{'path':<30}{'seconds':>9}{'Mpx/s':>9}{'vs numpy':>10}{'x floor':>9}")
    for name, t in timings.items():
        print(f"{name:<30}{t:>9.3f}{P / t / 1e6:>9.1f}{base / t:>10.2f}{t / floor_s:>9.1f}")
    print(
        f"memory floor {floor_s * 1e3:.1f} ms ({moved / 1e6:.0f} MB at {bandwidth / 1e9:.1f} GB/s copy bandwidth)"
    )
    print("compile: " + ", ".join(f"{k} {v:.2f} s" for k, v in compile_s.items()))
    res = {
        "benchmark": "photometric_normals",
        "pixels": P,
        "lights": K,
        "seconds": timings,
        "mpx_per_s": {k: P / v / 1e6 for k, v in timings.items()},
        "ratio_vs_numpy": {k: base / v for k, v in timings.items()},
        "floor_s": floor_s,
        "bytes_moved": moved,
        "copy_bandwidth_Bps": bandwidth,
        "compile_s": compile_s,
    }
    path = write_results("ps", res)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
