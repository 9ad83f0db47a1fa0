"""Photometric stereo: accuracy on real objects and throughput, silkjax vs NumPy lstsq.

1. Accuracy and speed per real object (DiLiGenT ball 16-bit and cat 8-bit crop in
   ``$SILKJAX_DATA/ps``, lights and intensities as published, grey = MATLAB rgb2gray): mean and
   median angular error against ``Normal_gt.mat`` for silkjax ``lstsq``, ``trimmed`` (the robust
   method before issue 17), ``irls`` (biweight IRLS), ``irls_curve`` (IRLS dividing out the
   shading curve, ``robust`` until the joint solve), ``robust`` (IRLS whose solves fit the
   normal and the shading curve jointly, issue 17), the same ``robust`` through the optional
   native C++ kernel (``kernel="native"``, with its default threads and with one) and NumPy
   ``lstsq``, with wall and CPU times,
   the speed ratio against NumPy lstsq and the time ÷ silkjax lstsq, measured in the same run
   (calls interleaved, best of `--repeat` rounds). Skipped when the data are absent.
2. Throughput on 2048×2048 pixels × 12 lights (synthetic Lambertian data, float32): silkjax's
   shared pseudo-inverse (no weights), per-pixel weighted closed-form 3×3 solves (weights
   given), trimmed, irls, robust (JAX and native), and NumPy's ``lstsq`` with all pixels as
   right-hand sides; the
   floor is the bytes that must move divided by the measured copy bandwidth.

Threads (the comparison is between each library's defaults, and NumPy's best): XLA:CPU runs with
its default thread pool (one thread per core; no XLA flags are set); NumPy's ``lstsq`` (LAPACK
``gelsd`` in NumPy's bundled OpenBLAS) is timed both with one OpenBLAS thread and with
OpenBLAS's default count (``OPENBLAS_NUM_THREADS`` if set, else one per core), switched at run
time through OpenBLAS's own ``set_num_threads``, interleaved with the other calls; the baseline
"numpy lstsq" of the ratios is the faster of the two in that run (on the loaded 2-core machine
one thread is usually faster: OpenBLAS's second thread waits on a busy core). silkjax's
``normals`` splits a large concrete input into pixel groups computed in threads (one per CPU,
``SILKJAX_PS_THREADS``); lstsq and robust are also timed with
``threads=1`` (one program) and ``threads=N`` (N the CPUs, bitwise the same results) in the
same interleaved rounds.

Writes benchmarks/results/ps.json.

    ./dev bench ps [--size 2048] [--lights 12] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from _results import write_results

GREY = np.array([0.2989, 0.5870, 0.1140])
OBJECTS = ("DiLiGenT_ballPNG_16bit", "DiLiGenT_crop8bit_catPNG")
METHODS = ("lstsq", "trimmed", "irls", "irls_curve", "robust")


def with_numpy_best(times):
    """`times` with "numpy lstsq": the fastest of the NumPy thread settings timed."""
    out = dict(times)
    out["numpy lstsq"] = min(v for k, v in times.items() if k.startswith("numpy lstsq ("))
    return out


def best_of(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def interleaved(fns, repeat):
    """Best wall and CPU seconds of each function, the calls interleaved round by round (the
    machine is shared: a slow spell hits every function alike)."""
    wall = {k: float("inf") for k in fns}
    cpu = dict(wall)
    for _ in range(repeat):
        for k, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            fn()
            wall[k] = min(wall[k], time.perf_counter() - t)
            cpu[k] = min(cpu[k], time.process_time() - c)
    return wall, cpu


def openblas_threads():
    """``(get, set)`` of the thread count of the OpenBLAS that NumPy is linked with (found in
    the process's loaded libraries, called through ctypes), or None where it cannot be
    found (another BLAS, another platform): then NumPy is timed with its default only."""
    import ctypes

    import numpy.linalg  # noqa: F401  (loads the BLAS)

    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower() and "/" in ln})
    except OSError:
        return None
    names = [
        ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
        ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
        ("openblas_get_num_threads", "openblas_set_num_threads"),
    ]
    for path in paths:
        if "numpy" not in path:
            continue
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, set_ in names:
            if hasattr(lib, get) and hasattr(lib, set_):
                getter, setter = getattr(lib, get), getattr(lib, set_)
                getter.restype = ctypes.c_int
                setter.argtypes = [ctypes.c_int]
                return getter, setter
    return None


def numpy_variants(Y, L):
    """The NumPy lstsq calls to time: ``{label: fn}`` with one OpenBLAS thread and with the
    default count (one entry when the count cannot be switched or the default is 1)."""
    blas = openblas_threads()
    if blas is None:
        return {"numpy lstsq (default threads)": lambda: numpy_normals(Y, L)}
    get, set_ = blas
    default = int(get())

    def with_threads(n):
        def fn():
            set_(n)
            try:
                return numpy_normals(Y, L)
            finally:
                set_(default)

        return fn

    out = {"numpy lstsq (1 thread)": with_threads(1)}
    if default > 1:
        out[f"numpy lstsq ({default} threads)"] = with_threads(default)
    return out


def native_variants(Y, L):
    """The native robust kernel's calls to time (``normals(method="robust",
    kernel="native")`` on the NumPy arrays): ``{label: fn}`` with its default thread count and,
    where that is above 1, with one thread; empty (and said) where it cannot be built."""
    import jax

    from silkjax import native
    from silkjax import photometric as ps

    if not native.ps_available():
        print("native photometric-stereo kernel not available: its rows are skipped")
        return {}
    run = lambda t=None: jax.block_until_ready(  # noqa: E731
        ps.normals(Y, L, method="robust", kernel="native", threads=t)
    )
    out = {"silkjax robust (native)": run}
    n = native.threads()
    if n > 1:
        out["silkjax robust (native, threads=1)"] = lambda: run(1)
        out[f"silkjax robust (native, threads={n})"] = lambda: run(n)
    return out


def numpy_normals(Y, L):
    x, *_ = np.linalg.lstsq(L, Y.T, rcond=None)
    rho = np.linalg.norm(x, axis=0)
    return (x / np.maximum(rho, 1e-12)).T, rho


def angular(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def real_objects(repeat):
    import jax
    import jax.numpy as jnp

    from silkjax import photometric as ps
    from silkjax.io.ps import read_ps_folder

    root = Path(
        os.environ.get("SILKJAX_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
    )
    out = {}
    for name in OBJECTS:
        folder = root / "ps" / name
        if not folder.is_dir():
            print(f"{folder} not found: skipping the real-object table")
            continue
        import scipy.io

        d = read_ps_folder(folder)
        gt = scipy.io.loadmat(folder / "Normal_gt.mat")["Normal_gt"]
        m = d.mask & (np.linalg.norm(gt, axis=-1) > 0.5)
        Y = np.ascontiguousarray((d.images @ GREY)[:, m].T.astype(np.float32))
        L = d.lights.astype(np.float32)
        Yj, Lj = jnp.asarray(Y), jnp.asarray(L)
        fns, rows = {}, {}
        for meth in METHODS:
            fn = lambda meth=meth, Yj=Yj, Lj=Lj: jax.block_until_ready(
                ps.normals(Yj, Lj, method=meth)
            )
            r = fn()
            e = angular(np.asarray(r.normals), gt[m])
            fns[f"silkjax {meth}"] = fn
            rows[f"silkjax {meth}"] = dict(mean=float(e.mean()), median=float(np.median(e)))
            if meth in ("lstsq", "robust"):  # 1 and N pixel groups (bitwise the same results)
                for t in sorted({1, ps.ps_threads()}):
                    one = lambda meth=meth, Yj=Yj, Lj=Lj, t=t: jax.block_until_ready(
                        ps.normals(Yj, Lj, method=meth, threads=t)
                    )
                    one()
                    fns[f"silkjax {meth} (threads={t})"] = one
                    rows[f"silkjax {meth} (threads={t})"] = dict(rows[f"silkjax {meth}"])
            if meth == "robust":
                for k, fn in native_variants(Y, L).items():  # the optional C++ kernel
                    r = fn()
                    e = angular(np.asarray(r.normals), gt[m])
                    fns[k] = fn
                    rows[k] = dict(mean=float(e.mean()), median=float(np.median(e)))
        n_np, _ = numpy_normals(Y, L)
        e = angular(n_np, gt[m])
        for k, fn in numpy_variants(Y, L).items():
            fns[k] = fn
            rows[k] = dict(mean=float(e.mean()), median=float(np.median(e)))
        wall, cpu = interleaved(fns, repeat)
        wall, cpu = with_numpy_best(wall), with_numpy_best(cpu)
        rows["numpy lstsq"] = dict(mean=float(e.mean()), median=float(np.median(e)))
        base, lst = wall["numpy lstsq"], wall["silkjax lstsq"]
        groups = {m: max(1, len(ps._groups(Y.shape, m, False, False, None))) for m in METHODS}
        print(f"\n{name}: {Y.shape[0]} px x {Y.shape[1]} lights, pixel groups {groups}")
        print(
            f"{'method':<36}{'mean deg':>9}{'median':>8}{'ms':>8}{'cpu ms':>8}{'ns/px':>7}"
            f"{'vs numpy':>9}{'x lstsq':>8}"
        )
        for k, v in rows.items():
            v.update(seconds=wall[k], cpu_seconds=cpu[k], ratio_vs_numpy=base / wall[k])
            v["ratio_vs_silkjax_lstsq"] = wall[k] / lst
            print(
                f"{k:<36}{v['mean']:>9.2f}{v['median']:>8.2f}{wall[k] * 1e3:>8.1f}"
                f"{cpu[k] * 1e3:>8.1f}{cpu[k] / Y.shape[0] * 1e9:>7.0f}"
                f"{v['ratio_vs_numpy']:>9.2f}{v['ratio_vs_silkjax_lstsq']:>8.2f}"
            )
        out[name] = dict(pixels=int(Y.shape[0]), lights=int(Y.shape[1]), groups=groups, rows=rows)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=2048)
    ap.add_argument("--lights", type=int, default=12)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from silkjax import native
    from silkjax import photometric as ps

    load_start = os.getloadavg()
    print(f"load average at start: {load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f}")
    blas = openblas_threads()
    threads = dict(
        xla="XLA:CPU default thread pool",
        openblas_default=int(blas[0]()) if blas else None,
        OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS"),
        cpu_count=os.cpu_count(),
        silkjax_ps_threads=ps.ps_threads(),
        silkjax_native_threads=native.threads(),
    )
    print(f"threads: {threads}")
    objects = real_objects(args.repeat)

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
        "silkjax trimmed": lambda: ps.normals(Yj, Lj, method="trimmed"),
        "silkjax irls": lambda: ps.normals(Yj, Lj, method="irls"),
        "silkjax irls_curve": lambda: ps.normals(Yj, Lj, method="irls_curve"),
        "silkjax robust": lambda: ps.normals(Yj, Lj, method="robust"),
    }
    for t in sorted({1, ps.ps_threads()}):
        paths[f"silkjax lstsq (threads={t})"] = lambda t=t: ps.normals(Yj, Lj, threads=t)
        paths[f"silkjax robust (threads={t})"] = lambda t=t: ps.normals(
            Yj, Lj, method="robust", threads=t
        )
    paths.update(native_variants(Y, L))
    for name, fn in paths.items():
        t = time.perf_counter()
        jax.block_until_ready(fn())
        compile_s[name] = time.perf_counter() - t
    fns = {k: (lambda fn=fn: jax.block_until_ready(fn())) for k, fn in paths.items()}
    fns.update(numpy_variants(Y, L))
    timings, cpu = interleaved(fns, args.repeat)
    timings, cpu = with_numpy_best(timings), with_numpy_best(cpu)

    big = np.empty(64 << 20, np.uint8)
    dst = np.empty_like(big)
    copy_s = best_of(lambda: np.copyto(dst, big), 5)
    bandwidth = 2 * big.nbytes / copy_s  # read + write
    # intensities in; normals, albedo, residual, outlier fraction, std error, confidence, valid out
    moved = P * K * 4 + P * (3 + 1 + 1 + 3) * 4 + P
    floor_s = moved / bandwidth

    base = timings["numpy lstsq"]
    lst = timings["silkjax lstsq (shared pinv)"]
    print(
        f"\nphotometric stereo, {args.size}x{args.size} px x {K} lights, float32, {jax.devices()[0].platform}"
    )
    print(
        f"{'path':<36}{'seconds':>9}{'cpu s':>8}{'ns/px':>7}{'Mpx/s':>7}{'vs numpy':>9}"
        f"{'x lstsq':>8}{'x floor':>8}"
    )
    for name, t in timings.items():
        print(
            f"{name:<36}{t:>9.3f}{cpu[name]:>8.2f}{cpu[name] / P * 1e9:>7.0f}{P / t / 1e6:>7.1f}"
            f"{base / t:>9.2f}{t / lst:>8.2f}{t / floor_s:>8.1f}"
        )
    print(
        f"memory floor {floor_s * 1e3:.1f} ms ({moved / 1e6:.0f} MB at {bandwidth / 1e9:.1f} GB/s copy bandwidth)"
    )
    print("compile: " + ", ".join(f"{k} {v:.2f} s" for k, v in compile_s.items()))
    load_end = os.getloadavg()
    print(f"load average at end: {load_end[0]:.2f} {load_end[1]:.2f} {load_end[2]:.2f}")
    res = {
        "benchmark": "photometric_normals",
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "objects": objects,
        "pixels": P,
        "lights": K,
        "seconds": timings,
        "cpu_seconds": cpu,
        "mpx_per_s": {k: P / v / 1e6 for k, v in timings.items()},
        "ratio_vs_numpy": {k: base / v for k, v in timings.items()},
        "ratio_vs_silkjax_lstsq": {k: v / lst for k, v in timings.items()},
        "floor_s": floor_s,
        "bytes_moved": moved,
        "copy_bandwidth_Bps": bandwidth,
        "compile_s": compile_s,
        "load_average": {"start": list(load_start), "end": list(load_end)},
        "threads": threads,
    }
    path = write_results("ps", res)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
