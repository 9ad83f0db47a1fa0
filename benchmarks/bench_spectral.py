"""Spectral estimation throughput: silkjax.spectral.estimate vs plain NumPy, same run.

A 4096×4096 six-band image (random reflectance factors) is turned into 61-sample spectra, in
chunks written into one preallocated (H·W, 61) float32 array (what `silkjax spectra` does), with
the default calibration of the demo (rawtoaces chart, Nikon D5100 + comb filter). The floor is
the bytes that must move (responses in, spectra out) at this machine's copy bandwidth, measured
in the same run. The kernel is compute-bound where that bandwidth is high (F × 61
multiply-adds a pixel, F = 28 features at degree 2), so a second floor is measured too: the
"GEMM floor", OpenBLAS's sgemm (NumPy's ``matmul``) of the same (P, F) · (F, 61) product on
features computed beforehand, written chunk by chunk into the same preallocated output, with
one OpenBLAS thread and with one per CPU (the faster counts). A third, the "arithmetic
floor", is the multiply-add rate of XLA's own dot on this shape with nothing else to do (one
65 536-pixel chunk of precomputed features kept in cache, multiplied P / 65 536 times); "x bound"
divides by the larger of the memory and arithmetic floors. Rows: silkjax copying each chunk
into the preallocated output (a caller filling one array), and silkjax with each 65 536-pixel
result used in place (what `silkjax spectra` does, handing it to the EXR writer). XLA's
default flags (no XLA_FLAGS are set). Prints a table; writes benchmarks/results/spectral.json.

    ./dev bench spectral [--size 4096] [--repeat 3] [--chunk 16384] [--big-chunk 65536]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI (cli/xla.py): fast small SVDs

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _results import write_results  # noqa: E402


def numpy_estimate(
    mtx: np.ndarray, mean: np.ndarray, pairs, c: np.ndarray, out: np.ndarray
) -> None:
    B = c.shape[1]
    np.matmul(c, mtx[:B], out=out)
    out += mtx[B] + mean
    if pairs is not None:
        i, j = pairs
        out += (c[:, i] * c[:, j]) @ mtx[B + 1 :]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=1 << 14)
    ap.add_argument(
        "--big-chunk",
        type=int,
        default=1 << 16,
        help="chunk of the second silkjax row (each result used in place, as silkjax spectra)",
    )
    args = ap.parse_args()

    import itertools

    import jax
    import jax.numpy as jnp

    from silkjax import camera, datasets, spectral

    q = datasets.camera_sensitivities("nikon5100")
    A = camera.system_matrix(
        q, datasets.illuminant("D65"), jnp.stack([jnp.ones(61), camera.comb_filter()])
    )
    _, train = datasets.rawtoaces_training()
    c_train = camera.responses(train, A)
    cal = spectral.calibrate(c_train, train, noise_std=0.005 * jnp.sqrt(jnp.mean(c_train, axis=0)))
    B = cal.n_bands
    P = args.size * args.size
    rng = np.random.default_rng(0)
    img = rng.uniform(0.02, 0.95, (P, B)).astype(np.float32)
    out = np.empty((P, 61), np.float32)
    chunk = min(args.chunk, P)

    t0 = time.perf_counter()
    spectral.estimate(cal, img[:chunk]).block_until_ready()
    compile_s = time.perf_counter() - t0

    big_chunk = min(args.big_chunk, P)
    spectral.estimate(cal, img[:big_chunk]).block_until_ready()

    def run_jax(chunk=chunk):
        # chunks small enough that each result is still in cache when it is copied out
        for s in range(0, P, chunk):
            out[s : s + chunk] = np.asarray(spectral.estimate(cal, img[s : s + chunk]))

    def run_jax_in_place(chunk=big_chunk):
        # as `silkjax spectra`: each result used where JAX wrote it (the EXR writer reads it)
        r = None
        for s in range(0, P, chunk):
            r = spectral.estimate(cal, img[s : s + chunk])
        r.block_until_ready()

    mtx = np.asarray(cal.weights @ cal.basis.T, np.float32)
    mean = np.asarray(cal.mean, np.float32)
    pairs = None
    if cal.degree == 2:
        idx = list(itertools.combinations_with_replacement(range(B), 2))
        pairs = (np.array([a for a, _ in idx]), np.array([b for _, b in idx]))
    ref = np.empty((chunk, 61), np.float32)

    def run_numpy():
        for s in range(0, P, chunk):
            part = img[s : s + chunk]
            numpy_estimate(mtx, mean, pairs, part, ref[: len(part)])
            out[s : s + chunk] = ref[: len(part)]

    feats = np.asarray(spectral.features(jnp.asarray(img), cal.degree))  # (P, F)
    fmtx = np.asarray(
        (cal.weights @ cal.basis.T).at[B].add(cal.mean), np.float32
    )  # estimate's (F, 61)
    from bench_ps import openblas_threads

    blas = openblas_threads()

    def run_gemm(n=None):
        def fn():
            default = None
            if blas is not None and n is not None:
                default = int(blas[0]())
                blas[1](n)
            try:
                for s in range(0, P, chunk):
                    np.matmul(feats[s : s + chunk], fmtx, out=out[s : s + chunk])
            finally:
                if default is not None:
                    blas[1](default)

        return fn

    # the arithmetic floor: XLA's own dot on features already computed, one chunk of them kept
    # in cache and multiplied P / chunk times (no feature work, no result leaving the cache):
    # the multiply-add rate of this (chunk, F) x (F, 61) product on this CPU
    arith_chunk = min(1 << 16, P)
    dot = jax.jit(lambda a, b: a @ b)
    f_chunk, m_dev = jnp.asarray(feats[:arith_chunk]), jnp.asarray(fmtx)
    dot(f_chunk, m_dev).block_until_ready()
    n_dots = -(-P // arith_chunk)

    def run_arith():
        r = None
        for _ in range(n_dots):
            r = dot(f_chunk, m_dev)
        r.block_until_ready()

    timings = {}
    big = np.ones((P, 61), np.float32)  # copy bandwidth on an array the size of the result
    bw_best = float("inf")
    for _ in range(args.repeat):
        t = time.perf_counter()
        np.copyto(out, big)
        bw_best = min(bw_best, time.perf_counter() - t)
    bandwidth = 2 * big.nbytes / bw_best  # read + write
    del big
    moved = P * B * 4 + P * 61 * 4  # responses in, spectra out
    floor_s = moved / bandwidth
    # one thread and one per CPU (this script starts OpenBLAS with one, as the CLI does)
    gemms = {"gemm floor (1 thread)": run_gemm(1)}
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if blas is not None and (cpus or 1) > 1:
        gemms[f"gemm floor ({cpus} threads)"] = run_gemm(cpus)
    paths = (
        (f"silkjax ({chunk} px chunks)", run_jax),
        (f"silkjax ({big_chunk} px, in place)", run_jax_in_place),
        ("numpy", run_numpy),
        *gemms.items(),
        ("arithmetic floor (XLA dot)", run_arith),
    )
    for name, fn in paths:
        best = float("inf")
        for _ in range(args.repeat):
            t = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t)
        timings[name] = best
    # both paths give the same numbers
    s0 = np.asarray(spectral.estimate(cal, img[:4096]))
    numpy_estimate(mtx, mean, pairs, img[:4096], ref[:4096])
    max_diff = float(np.max(np.abs(s0 - ref[:4096])))

    base = timings["numpy"]
    gemm_s = min(timings[k] for k in gemms)
    arith_s = timings["arithmetic floor (XLA dot)"] * P / (n_dots * arith_chunk)
    bound_s = max(floor_s, arith_s)  # neither the bytes nor the multiply-adds can go faster
    print(
        f"spectral estimation, {args.size}x{args.size} px x {B} bands -> 61 wavelengths, "
        f"degree {cal.degree}, {cal.n_basis} basis vectors, {jax.devices()[0].platform}"
    )
    print(
        f"{'path':<34}{'seconds':>9}{'Mpx/s':>8}{'vs numpy':>9}{'x floor':>8}{'x gemm':>7}"
        f"{'x bound':>8}"
    )
    for name, t in timings.items():
        print(
            f"{name:<34}{t:>9.3f}{P / t / 1e6:>8.1f}{base / t:>9.2f}{t / floor_s:>8.2f}"
            f"{t / gemm_s:>7.2f}{t / bound_s:>8.2f}"
        )
    print(
        f"memory floor {floor_s:.3f} s ({moved / 1e9:.2f} GB at {bandwidth / 1e9:.1f} GB/s copy "
        f"bandwidth); gemm floor {gemm_s:.3f} s ({P * fmtx.size / gemm_s / 1e9:.1f} G "
        f"multiply-adds/s); arithmetic floor {arith_s:.3f} s ({P * fmtx.size / arith_s / 1e9:.1f} "
        f"G multiply-adds/s in cache); bound = the larger floor, {bound_s:.3f} s; "
        f"compile {compile_s:.2f} s; max |silkjax - numpy| = {max_diff:.2e}"
    )
    res = {
        "benchmark": "spectral_estimate",
        "pixels": P,
        "bands": B,
        "degree": cal.degree,
        "n_basis": cal.n_basis,
        "chunk": chunk,
        "seconds": timings,
        "mpx_per_s": {k: P / v / 1e6 for k, v in timings.items()},
        "ratio_vs_numpy": {k: base / v for k, v in timings.items()},
        "floor_s": floor_s,
        "copy_bandwidth_Bps": bandwidth,
        "ratio_vs_floor": {k: v / floor_s for k, v in timings.items()},
        "gemm_floor_s": gemm_s,
        "ratio_vs_gemm_floor": {k: v / gemm_s for k, v in timings.items()},
        "arithmetic_floor_s": arith_s,
        "bound_s": bound_s,
        "ratio_vs_bound": {k: v / bound_s for k, v in timings.items()},
        "compile_s": compile_s,
        "max_abs_diff": max_diff,
    }
    path = write_results("spectral", res)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
