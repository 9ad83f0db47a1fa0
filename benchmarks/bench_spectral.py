"""Spectral estimation throughput: silkjax.spectral.estimate vs plain NumPy, same run.

A 4096×4096 six-band image (random reflectance factors) is turned into 61-sample spectra, in
chunks written into one preallocated (H·W, 61) float32 array (what `silkjax spectra` does), with
the default calibration of the demo (rawtoaces chart, Nikon D5100 + comb filter). The floor is
the bytes that must move (responses in, spectra out) at this machine's copy bandwidth, measured
in the same run. The kernel is compute-bound where that bandwidth is high (F × 61
multiply-adds a pixel, F = 28 features at degree 2), so a second floor is measured too: the
"GEMM floor", OpenBLAS's sgemm (NumPy's ``matmul``) of the same (P, F) · (F, 61) product on
features computed beforehand, written chunk by chunk into the same preallocated output, with
one OpenBLAS thread and with one per CPU (the faster counts). XLA's default flags (no
XLA_FLAGS are set). Prints a table; writes benchmarks/results/spectral.json.

    ./dev bench spectral [--size 4096] [--repeat 3] [--chunk 16384]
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
    ap.add_argument("--big-chunk", type=int, default=1 << 20, help="second silkjax row")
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
        (f"silkjax ({big_chunk} px chunks)", lambda: run_jax(big_chunk)),
        ("numpy", run_numpy),
        *gemms.items(),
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
    print(
        f"spectral estimation, {args.size}x{args.size} px x {B} bands -> 61 wavelengths, "
        f"degree {cal.degree}, {cal.n_basis} basis vectors, {jax.devices()[0].platform}"
    )
    print(f"{'path':<32}{'seconds':>10}{'Mpx/s':>10}{'vs numpy':>10}{'x floor':>9}{'x gemm':>8}")
    for name, t in timings.items():
        print(
            f"{name:<32}{t:>10.3f}{P / t / 1e6:>10.1f}{base / t:>10.2f}{t / floor_s:>9.2f}"
            f"{t / gemm_s:>8.2f}"
        )
    print(
        f"memory floor {floor_s:.3f} s ({moved / 1e9:.2f} GB at {bandwidth / 1e9:.1f} GB/s copy "
        f"bandwidth); gemm floor {gemm_s:.3f} s ({P * fmtx.size / gemm_s / 1e9:.1f} G "
        f"multiply-adds/s); compile {compile_s:.2f} s; max |silkjax - numpy| = {max_diff:.2e}"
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
        "compile_s": compile_s,
        "max_abs_diff": max_diff,
    }
    path = write_results("spectral", res)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
