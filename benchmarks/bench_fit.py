"""Torrance–Sparrow fit throughput and accuracy: silkjax against what a user would otherwise use.

Same synthetic data (J configurations, B = 1 band, 1 % noise, truths d ∈ [0.05, 0.9],
β ∈ [0.01, 1], μ ∈ [0.05, 0.5], flat normals), same log-parameter residual, same relative step
tolerance (1e-4), float32 (SciPy runs in float64, as it does), all 2 CPU cores:

  (a) SciPy ``least_squares(method="lm")`` with an analytic Jacobian, in a per-pixel loop;
  (b) jaxopt ``LevenbergMarquardt`` vmapped;
  (c) plain vmapped optimistix ``LevenbergMarquardt``, without silkjax's start point;
  (d) silkjax ``fit_torrance_sparrow`` (variable-projection start + pixel-batched LM);
  (e) the same with ``method="native"``: the optional C++ / XLA FFI kernel (silkjax.native),
      same algorithm; (d) and (e) are timed interleaved in the same process (A/B), wall and
      process CPU time per pixel, and every scaling row has both.

Baselines (a)-(c) start every pixel at d = 0.5, β = 0.3, μ = 0.2, as a user without a start
strategy would. Reported: pixel fits per second after compile (best of `--repeat`), compile
time apart, the fraction converged, and the median relative errors against the truth.
Then a scaling table of silkjax over P and J, and with ``--memory N`` a streamed N×N-pixel,
32-configuration, 6-band fit read from disk chunk by chunk (``silkjax.io.arrays.NpyRows``) in a
process of its own, with that process's peak RSS (``--memory-only`` runs just this part and
writes fit_memory.json).

    ./dev bench fit [--pixels 100000] [--repeat 3] [--memory 4096] [--memory-only]

Writes benchmarks/results/fit.json.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from _results import write_results  # noqa: E402

BEST_FLAGS = "--xla_cpu_experimental_ynn_fusion_type="
"""XLA:CPU without its experimental YNNPACK fusions: the fastest setting measured for the earlier
kernels. Every row runs twice, with XLA's defaults (this process) and with these flags (a child
process: XLA reads its flags once, before JAX starts)."""

X0 = np.log([0.5, 0.3, 0.2])  # baselines' start: d, β, μ
NATIVE = "(e) silkjax method='native' (C++ FFI)"


def problem(P, J, B=1, seed=0):
    from silkjax import synthetic as syn

    L, V = syn.configurations(J)
    truth = syn.draw_truth(P, B, seed=seed)
    N = np.tile([0.0, 0.0, 1.0], (P, 1))
    y = syn.observations(truth, L, V, N, noise=0.01, seed=seed + 1)
    return L, V, N, y, truth


def geometry_terms(L, V, N, y):
    """The parameter-free per-observation terms every method gets precomputed: cos θi,
    F·G/cos θr and φ² (Gaussian D), plus weights (0 at grazing)."""
    import jax.numpy as jnp

    from silkjax import fit

    d, _ = fit.prepare(
        jnp.asarray(y), L.astype(np.float32), V.astype(np.float32), N.astype(np.float32),
        None, 1.55, np.inf, 0.05, "gaussian",
    )  # fmt: skip
    return [np.asarray(a) for a in (d.y[0], d.w[0], d.ci, d.t, d.s)]


def accuracy(d, b, mu, truth, ok):
    rel = lambda a, t: float(np.median(np.abs(a - t) / t))
    return {
        "converged": float(np.mean(ok)),
        "median_rel_err_d": rel(d, truth.diffuse[:, 0]),
        "median_rel_err_beta": rel(b, truth.specular),
        "median_rel_err_mu": rel(mu, truth.roughness),
    }


def run_scipy(terms, truth, n):
    from scipy.optimize import least_squares

    y, w, ci, t, s = (a[:n].astype(np.float64) for a in terms)
    out = np.empty((n, 3))
    ok = np.empty(n, bool)
    t0 = time.perf_counter()
    for p in range(n):
        sw = np.sqrt(w[p])

        def res(x, p=p, sw=sw):
            D = np.exp(-t[p] / np.exp(2 * x[2]))
            return sw * (np.exp(x[0]) * ci[p] + np.exp(x[1]) * s[p] * D - y[p])

        def jac(x, p=p, sw=sw):
            m2 = np.exp(2 * x[2])
            D = np.exp(-t[p] / m2)
            q = s[p] * D
            return np.stack(
                [sw * np.exp(x[0]) * ci[p], sw * np.exp(x[1]) * q, sw * np.exp(x[1]) * q * 2 * t[p] / m2],
                axis=1,
            )  # fmt: skip

        r = least_squares(res, X0, jac=jac, method="lm", xtol=1e-4, ftol=1e-8, gtol=1e-8)
        out[p], ok[p] = r.x, r.success
    dt = time.perf_counter() - t0
    e = np.exp(out)
    sub = type(truth)(truth.diffuse[:n], truth.specular[:n], truth.roughness[:n], truth.refractive_index[:n])  # fmt: skip
    return n / dt, 0.0, accuracy(e[:, 0], e[:, 1], e[:, 2], sub, ok)


def residual_fn():
    import jax.numpy as jnp

    def res(x, y, w, ci, t, s):
        D = jnp.exp(-t / jnp.exp(2 * x[2]))
        return jnp.sqrt(w) * (jnp.exp(x[0]) * ci + jnp.exp(x[1]) * s * D - y)

    return res


def timed(fn, args, repeat):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return out, best, max(first - best, 0.0)


def run_jaxopt(terms, truth, n, repeat):
    import jax
    import jax.numpy as jnp
    import jaxopt

    res = residual_fn()
    lm = jaxopt.LevenbergMarquardt(
        res, maxiter=50, stop_criterion="madsen-nielsen", xtol=1e-4, gtol=1e-8, tol=1e-8,
        solver="cholesky", implicit_diff=False,
    )  # fmt: skip

    @jax.jit
    def go(*a):
        def one(*a):
            r = lm.run(jnp.asarray(X0, jnp.float32), *a)
            return r.params, r.state.iter_num < 50

        return jax.vmap(one)(*a)

    args = [jnp.asarray(a[:n]) for a in terms]
    (x, ok), best, comp = timed(go, args, repeat)
    e = np.exp(np.asarray(x))
    sub = _sub(truth, n)
    return n / best, comp, accuracy(e[:, 0], e[:, 1], e[:, 2], sub, np.asarray(ok))


def _sub(truth, n):
    return type(truth)(truth.diffuse[:n], truth.specular[:n], truth.roughness[:n], truth.refractive_index[:n])  # fmt: skip


def run_optimistix(terms, truth, n, repeat):
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    res = residual_fn()
    solver = optx.LevenbergMarquardt(rtol=1e-4, atol=1e-8)

    @jax.jit
    def go(*a):
        def one(*a):
            sol = optx.least_squares(
                lambda x, a: res(x, *a), solver, jnp.asarray(X0, jnp.float32), a,
                max_steps=50, throw=False,
            )  # fmt: skip
            return sol.value, sol.result == optx.RESULTS.successful

        return jax.vmap(one)(*a)

    args = [jnp.asarray(a[:n]) for a in terms]
    (x, ok), best, comp = timed(go, args, repeat)
    e = np.exp(np.asarray(x))
    return n / best, comp, accuracy(e[:, 0], e[:, 1], e[:, 2], _sub(truth, n), np.asarray(ok))


def run_ab(L, V, N, y, truth, repeat, chunk):
    """(d) batched and (e) native, interleaved call by call (best of `repeat` each): wall rate,
    compile time, CPU µs per pixel (process time, less sensitive to other load) and accuracy."""
    from silkjax import fit, native

    methods = ["batched"] + (["native"] if native.available() else [])
    out = {}
    for m in methods:
        t0 = time.perf_counter()
        fit.fit_torrance_sparrow(y[:chunk], L, V, N[:chunk], chunk_size=chunk, method=m)
        out[m] = {"first": time.perf_counter() - t0, "best": float("inf"), "cpu": float("inf")}
    kernel = native_kernel(L, V, N, y) if "native" in methods else None
    kbest = kcpu = float("inf")
    for _ in range(repeat):
        if kernel is not None:
            t0, c0 = time.perf_counter(), time.process_time()
            kernel()
            kbest = min(kbest, time.perf_counter() - t0)
            kcpu = min(kcpu, time.process_time() - c0)
        for m in methods:
            t0, c0 = time.perf_counter(), time.process_time()
            r = fit.fit_torrance_sparrow(y, L, V, N, chunk_size=chunk, method=m)
            o = out[m]
            o["best"] = min(o["best"], time.perf_counter() - t0)
            o["cpu"] = min(o["cpu"], time.process_time() - c0)
            o["acc"] = accuracy(r.diffuse[:, 0], r.specular, r.roughness, truth, r.converged)
            o["steps"] = float(np.mean(r.num_steps))
    res = {}
    for m, o in out.items():
        per_chunk = o["best"] * min(chunk, len(y)) / len(y)
        res[m] = (
            len(y) / o["best"],
            max(o["first"] - per_chunk, 0.0),
            {**o["acc"], "cpu_us_per_px": o["cpu"] / len(y) * 1e6, "mean_steps": o["steps"]},
        )
    if kernel is not None:
        res["native"][2]["kernel_fits_per_s"] = len(y) / kbest
        res["native"][2]["kernel_cpu_us_per_px"] = kcpu / len(y) * 1e6
    return res


def native_kernel(L, V, N, y):
    """The native kernel alone, for the (e) rows' "kernel" figures: one jitted XLA FFI call
    (``silkjax.native.fit_raw``: prepare, start, LM, covariance) on all pixels already on the
    device, no result assembly, no host copies; returns a callable that runs it once (warm)."""
    import jax

    from silkjax import fit, native

    opts = fit.FitOptions(method="native", roughness_grid=fit.default_roughness_grid())
    raw = jax.jit(lambda *a: native.fit_raw(*a, None, 1.55, np.inf, 0.05, opts))
    dev = [jax.device_put(np.asarray(a, np.float32)) for a in (y, L, V, N)]
    run = lambda: jax.block_until_ready(raw(*dev))
    run()
    return run


def run_silkjax(L, V, N, y, truth, repeat, **kw):
    from silkjax import fit

    chunk = kw.pop("chunk_size", 16384)
    t0 = time.perf_counter()
    fit.fit_torrance_sparrow(y[:chunk], L, V, N[:chunk], chunk_size=chunk, **kw)
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = fit.fit_torrance_sparrow(y, L, V, N, chunk_size=chunk, **kw)
        best = min(best, time.perf_counter() - t0)
    per_chunk = best * min(chunk, len(y)) / len(y)
    return (
        len(y) / best,
        max(first - per_chunk, 0.0),
        accuracy(r.diffuse[:, 0], r.specular, r.roughness, truth, r.converged),
    )


def memory_generate(path, size, J=32, B=6):
    """Write a size×size×J×B capture (and its true μ) to ``path``, slice by slice."""
    from silkjax import synthetic as syn

    P = size * size
    L, V = syn.configurations(J)
    mm = np.lib.format.open_memmap(path + "/y.npy", "w+", np.float32, (P, J, B))
    mu = np.lib.format.open_memmap(path + "/mu.npy", "w+", np.float32, (P,))
    step = 1 << 18
    for lo in range(0, P, step):
        hi = min(lo + step, P)
        t = syn.draw_truth(hi - lo, B, seed=lo)
        mu[lo:hi] = t.roughness
        flat = np.tile([0.0, 0.0, 1.0], (hi - lo, 1))
        mm[lo:hi] = syn.observations(t, L, V, flat, seed=lo + 1)
    mm.flush()
    mu.flush()
    np.save(path + "/n.npy", np.tile(np.float32([0.0, 0.0, 1.0]), (P, 1)))


def memory_fit(path, J=32):
    """Fit the capture at ``path`` reading it chunk by chunk (NpyRows); print one JSON line."""
    from silkjax import fit
    from silkjax import synthetic as syn
    from silkjax.io.arrays import NpyRows

    L, V = syn.configurations(J)
    y, normals = NpyRows(path + "/y.npy"), NpyRows(path + "/n.npy")
    P = y.shape[0]
    done = [0]

    def progress(d, total):
        if d - done[0] >= total // 10 or d == total:
            done[0] = d
            print(f"  memory run: {d}/{total} pixels", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    r = fit.fit_torrance_sparrow(y, L, V, normals, progress=progress)
    dt = time.perf_counter() - t0
    mu = np.load(path + "/mu.npy", mmap_mode="r")
    err = float(np.median(np.abs(r.roughness - mu) / mu))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    out = {"pixels": P, "seconds": dt, "fits_per_s": P / dt, "peak_rss_gib": rss,
           "converged": float(r.converged.mean()), "median_rel_err_mu": err}  # fmt: skip
    print(json.dumps(out))


def memory_run(size):
    """Generate in one child process, fit in another; the fit's peak RSS is its own."""
    me = os.path.abspath(__file__)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, me, "--_generate", tmp, "--memory", str(size)], check=True)
        out = subprocess.run(
            [sys.executable, me, "--_fit", tmp], check=True, capture_output=True, text=True
        )
        sys.stderr.write(out.stderr[-2000:])
        return json.loads(out.stdout.strip().splitlines()[-1])


def measure(args) -> dict:
    """The method rows and the scaling table under this process's XLA flags."""
    J = 32
    L, V, N, y, truth = problem(args.pixels, J)
    terms = geometry_terms(L, V, N, y)
    rows = {}
    rows["(a) scipy least_squares lm loop"] = run_scipy(terms, truth, args.scipy_pixels)
    nb = min(args.baseline_pixels, args.pixels)
    rows["(b) jaxopt LM vmapped"] = run_jaxopt(terms, truth, nb, args.repeat)
    rows["(c) optimistix LM vmapped"] = run_optimistix(terms, truth, nb, args.repeat)
    ab = run_ab(L, V, N, y, truth, args.repeat, args.chunk)
    rows["(d) silkjax fit_torrance_sparrow"] = ab["batched"]
    if "native" in ab:
        rows[NATIVE] = ab["native"]
    scaling = []
    if not args.no_scaling:
        cases = [(10_000, 32, 1), (100_000, 32, 1), (1_000_000, 32, 1), (100_000, 16, 1),
                 (100_000, 64, 1), (100_000, 16, 6), (100_000, 32, 6), (100_000, 64, 6)]  # fmt: skip
        for P, Jn, B in cases:
            P = min(P, args.max_scaling_pixels)
            L2, V2, N2, y2, t2 = problem(P, Jn, B=B, seed=10 + B)
            ab = run_ab(L2, V2, N2, y2, t2, 1 if P >= 10**6 else args.repeat, args.chunk)
            rate, comp, acc = ab["batched"]
            row = {"P": P, "J": Jn, "B": B, "fits_per_s": rate, "compile_s": comp, **acc}
            if "native" in ab:
                nrate, ncomp, nacc = ab["native"]
                row["native"] = {"fits_per_s": nrate, "compile_s": ncomp, **nacc}
            scaling.append(row)
    return {
        "methods": {k: {"fits_per_s": r, "compile_s": c, **a} for k, (r, c, a) in rows.items()},
        "scaling": scaling,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pixels", type=int, default=100_000)
    ap.add_argument("--scipy-pixels", type=int, default=2000)
    ap.add_argument("--baseline-pixels", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--memory", type=int, default=0, help="also run an N×N streamed fit")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--max-scaling-pixels", type=int, default=1_000_000)
    ap.add_argument("--chunk", type=int, default=16384, help="silkjax chunk_size (pixels)")
    ap.add_argument("--memory-only", action="store_true")
    ap.add_argument("--_generate", help=argparse.SUPPRESS)
    ap.add_argument("--_fit", help=argparse.SUPPRESS)
    ap.add_argument("--_rows", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._generate:
        return memory_generate(args._generate, args.memory)
    if args._fit:
        return memory_fit(args._fit)
    if args.memory_only:
        m = memory_run(args.memory or 4096)
        print(f"  {m['seconds']:.0f} s, {m['fits_per_s']:.0f} fits/s, peak RSS {m['peak_rss_gib']:.2f} GiB")  # fmt: skip
        write_results("fit_memory", m)
        return

    if args._rows:
        print(json.dumps(measure(args)))
        return
    import jax

    default = measure(args)
    child = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--_rows", *sys.argv[1:]],
        env={**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " " + BEST_FLAGS).strip()},
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    flagged = json.loads(child.stdout.strip().splitlines()[-1])

    J = 32
    print(f"\nJ = {J}, B = 1, float32, {os.cpu_count()} CPUs, {jax.devices()[0]}")
    print(f"fits/s with XLA's default flags and with {BEST_FLAGS} (best flags), same run")
    print(f"{'method':36s} {'default XLA flags':>17s} {'best flags':>10s} {'ratio':>6s} {'compile s':>9s} {'conv':>6s} {'d err':>7s} {'β err':>7s} {'μ err':>7s}")  # fmt: skip
    for name, row in default["methods"].items():
        rate, acc = row["fits_per_s"], row
        best = flagged["methods"][name]["fits_per_s"]
        print(
            f"{name:36s} {rate:17.0f} {best:10.0f} {best / rate:6.2f} {row['compile_s']:9.2f} {acc['converged']:6.3f} "
            f"{acc['median_rel_err_d']:7.4f} {acc['median_rel_err_beta']:7.4f} {acc['median_rel_err_mu']:7.4f}"
        )
    m = default["methods"]
    ours = m["(d) silkjax fit_torrance_sparrow"]["fits_per_s"]
    best_jax = max(
        m["(b) jaxopt LM vmapped"]["fits_per_s"], m["(c) optimistix LM vmapped"]["fits_per_s"]
    )
    ratios = {
        "vs_scipy": ours / m["(a) scipy least_squares lm loop"]["fits_per_s"],
        "vs_best_other_jax": ours / best_jax,
        "best_flags_over_default": flagged["methods"]["(d) silkjax fit_torrance_sparrow"][
            "fits_per_s"
        ]
        / ours,
    }
    print(f"silkjax / scipy loop: {ratios['vs_scipy']:.0f}x;  silkjax / best other JAX: {ratios['vs_best_other_jax']:.1f}x (default flags)")  # fmt: skip
    if NATIVE in m:
        nat = m[NATIVE]["fits_per_s"]
        bat = m["(d) silkjax fit_torrance_sparrow"]
        ratios["native_vs_scipy"] = nat / m["(a) scipy least_squares lm loop"]["fits_per_s"]
        ratios["native_vs_jaxopt"] = nat / m["(b) jaxopt LM vmapped"]["fits_per_s"]
        ratios["native_vs_batched"] = nat / ours
        ratios["native_vs_batched_cpu"] = bat["cpu_us_per_px"] / m[NATIVE]["cpu_us_per_px"]
        ratios["native_vs_kernel_alone"] = nat / m[NATIVE]["kernel_fits_per_s"]
        print(
            f"native / scipy loop: {ratios['native_vs_scipy']:.0f}x;  native / jaxopt: {ratios['native_vs_jaxopt']:.1f}x;  "
            f"native / batched: {ratios['native_vs_batched']:.2f}x wall, {ratios['native_vs_batched_cpu']:.2f}x CPU per pixel "
            f"({bat['cpu_us_per_px']:.2f} -> {m[NATIVE]['cpu_us_per_px']:.2f} µs; interleaved, same process, default flags)"
        )  # fmt: skip
        print(
            f"native fit_torrance_sparrow / the kernel alone (one FFI call on device-resident arrays): "
            f"{ratios['native_vs_kernel_alone']:.2f}x wall ({m[NATIVE]['kernel_fits_per_s']:.0f} fits/s), "
            f"CPU µs/px {m[NATIVE]['cpu_us_per_px']:.2f} against {m[NATIVE]['kernel_cpu_us_per_px']:.2f}"
        )  # fmt: skip
    else:
        print("native kernel unavailable (no C++ compiler?): rows (e) skipped")
    if default["scaling"]:
        print(f"\nsilkjax scaling (float32; batched and native interleaved per row)\n{'P':>8s} {'J':>4s} {'B':>2s} {'default XLA flags':>17s} {'best flags':>10s} {'ratio':>6s} {'conv':>6s} {'μ err':>7s} {'native':>9s} {'native best':>11s} {'×batched':>8s} {'CPU µs/px b→n':>15s} {'n conv':>6s} {'n μ err':>7s} {'kernel':>9s} {'n/kern':>6s}")  # fmt: skip
        for row, frow in zip(default["scaling"], flagged["scaling"]):
            line = (
                f"{row['P']:8d} {row['J']:4d} {row['B']:2d} {row['fits_per_s']:17.0f} {frow['fits_per_s']:10.0f} "
                f"{frow['fits_per_s'] / row['fits_per_s']:6.2f} {row['converged']:6.3f} {row['median_rel_err_mu']:7.4f}"
            )  # fmt: skip
            if "native" in row:
                n, fn = row["native"], frow.get("native", {"fits_per_s": float("nan")})
                line += (
                    f" {n['fits_per_s']:9.0f} {fn['fits_per_s']:11.0f} {n['fits_per_s'] / row['fits_per_s']:8.2f} "
                    f"{row['cpu_us_per_px']:6.2f} → {n['cpu_us_per_px']:6.2f} {n['converged']:6.3f} {n['median_rel_err_mu']:7.4f}"
                    f" {n['kernel_fits_per_s']:9.0f} {n['fits_per_s'] / n['kernel_fits_per_s']:6.2f}"
                )  # fmt: skip
            print(line)
    scaling = [
        {**r, "best_flags_fits_per_s": f["fits_per_s"]}
        for r, f in zip(default["scaling"], flagged["scaling"])
    ]
    for r, f in zip(scaling, flagged["scaling"]):
        if "native" in r and "native" in f:
            r["native"] = {**r["native"], "best_flags_fits_per_s": f["native"]["fits_per_s"]}
    methods = {
        k: {**v, "best_flags_fits_per_s": flagged["methods"][k]["fits_per_s"]} for k, v in m.items()
    }

    memory = None
    if args.memory:
        print(f"\nstreamed {args.memory}x{args.memory} x 32 x 6 fit from a memmap ...")
        memory = memory_run(args.memory)
        print(f"  {memory['seconds']:.0f} s, {memory['fits_per_s']:.0f} fits/s, peak RSS {memory['peak_rss_gib']:.2f} GiB")  # fmt: skip

    path = write_results(
        "fit",
        {
            "J": J,
            "B": 1,
            "dtype": "float32",
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "best_flags": BEST_FLAGS,
            "methods": methods,
            "ratios": ratios,
            "scaling": scaling,
            "memory": memory,
        },
    )
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
