"""Fault injection on the native kernels (robust photometric stereo; the fit kernel's thread
start) and their build: a damaged cached library, dtypes the kernel does not take, byte orders,
the reasons ``kernel="auto"`` gives for running JAX."""

import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from silkjax import native
from silkjax import photometric as ps

needs_cxx = pytest.mark.skipif(
    native.compiler() is None,
    reason="no C++ compiler (set CXX or install g++; ./dev installs it): the optional native "
    "kernel cannot be built here",
)


def _scene(P=40, K=12, seed=0):
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(K, 3))
    L[:, 2] = np.abs(L[:, 2]) + 0.4
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    N = rng.normal(size=(P, 3)) * 0.4
    N[:, 2] = 1.0
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    Y = rng.uniform(0.2, 0.9, (P, 1)) * np.maximum(N @ L.T, 0.0)
    Y *= 1 + 0.01 * rng.standard_normal(Y.shape)
    return Y.astype(np.float32), L.astype(np.float32)


@needs_cxx
def test_damaged_cached_library_is_rebuilt_not_loaded(tmp_path):
    """A truncated library in the cache (a crash before the data reached the disk, a full disk,
    a partial copy of ~/.cache) kept its ELF header: dlopen mapped it and the process died of
    SIGBUS on `ps_available()` (so `silkjax normals` and `silkjax fit`, whose default
    kernel="auto" asks it, died too). Now a cached build is used only while its bytes match the
    digest in its name; a damaged one is removed and built anew, and `ps_needs_build` says so."""
    native.ps_require()
    import jax.ffi

    cxx = native.compiler()
    good = native._library(
        cxx, jax.ffi.include_dir(), native.PS_SOURCE, native.PS_LIBRARY, native.PS_EXTRA_FLAGS
    )
    key = good.parent.name  # the cache key does not depend on where the cache is
    folder = tmp_path / "silkjax" / "native" / key
    folder.mkdir(parents=True)
    data = good.read_bytes()
    # damaged files under the names a build gets: this silkjax's (digest in the name) and the
    # plain name the previous one used
    for name in (good.name, native.PS_LIBRARY):
        (folder / name).write_bytes(data[: len(data) // 3])
    code = (
        "from silkjax import native, photometric as ps\n"
        "import numpy as np\n"
        "print(native.ps_needs_build())\n"
        "print(native.ps_available(), native._load_ps())\n"
        "L = np.array([[0, 0, 1.0], [0.6, 0, 0.8], [0, 0.6, 0.8], [-0.6, 0, 0.8]])\n"
        "r = ps.normals(np.ones((5, 4)), L, method='robust', kernel='native')\n"
        "print(bool(r.valid.all()), native.ps_needs_build())\n"
    )
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}
    env.pop("SILKJAX_NATIVE_CACHE", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    assert out.stdout.split() == ["True", "True", "True", "False"], out.stdout
    built = [p for p in folder.iterdir() if p.suffix == ".so" and p.name != native.PS_LIBRARY]
    assert len(built) == 1 and built[0].read_bytes() == data, [p.name for p in built]


@needs_cxx
def test_cached_library_name_carries_its_digest(tmp_path, monkeypatch):
    """The build lands under a name with its bytes' digest; a file whose bytes no longer match
    is removed by the lookup, one without a digest is ignored (not loaded, not removed)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    folder = tmp_path / "f"
    folder.mkdir()
    lib = "silkjax_ps_robust.so"
    ok = folder / native._named(lib, "0" * native.DIGEST_HEX)
    ok.write_bytes(b"x")
    ok = ok.rename(folder / native._named(lib, native._file_digest(ok)))
    bad = folder / native._named(lib, "f" * native.DIGEST_HEX)
    bad.write_bytes(b"y")
    (folder / lib).write_bytes(b"z")
    (folder / "silkjax_ts_fit.0123456789abcdef.so").write_bytes(b"w")  # another kernel's
    assert native._verified(folder, lib) == ok
    ok.unlink()
    assert native._verified(folder, lib) is None
    assert sorted(p.name for p in folder.iterdir()) == [
        lib,
        "silkjax_ts_fit.0123456789abcdef.so",
    ]


@needs_cxx
def test_auto_leaves_dtypes_the_kernel_does_not_take_to_jax():
    """float16 / bfloat16 intensities: kernel="auto" raised the kernel's own "dtype must be
    float32 or float64" (float16) or ran it in float32 (bfloat16: another output dtype than
    the JAX path's). Now "auto" runs JAX there, the same result as kernel="jax", and
    kernel="native" refuses in one line naming the dtype; integer intensities run natively in
    float32 as the JAX path computes them."""
    Y, L = _scene()
    for dt in (np.float16, jax.numpy.bfloat16):
        a = ps.normals(Y.astype(dt), L, method="robust", kernel="jax")
        b = ps.normals(Y.astype(dt), L, method="robust", kernel="auto")
        assert b.normals.dtype == a.normals.dtype == dt
        np.testing.assert_array_equal(np.asarray(a.normals), np.asarray(b.normals))
        name = np.dtype(dt).name
        with pytest.raises(
            ValueError, match=rf"normals\(kernel='native'\): {name} intensities are not supported"
        ):
            ps.normals(Y.astype(dt), L, method="robust", kernel="native")
    Yi = (Y * 4000).astype(np.uint16)
    c = ps.normals(Yi, L, method="robust", kernel="native")
    d = ps.normals(Yi.astype(np.float32), L, method="robust", kernel="native")
    assert c.normals.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(c.normals), np.asarray(d.normals))


@needs_cxx
def test_ps_robust_arrays_checks_the_shapes_it_reads():
    """`native.ps_robust_arrays` (public) passed its arrays' pointers to the kernel without
    checking their shapes against `grey`'s: lights of fewer rows, weights or bands of fewer
    pixels were read out of bounds (garbage, or a crash). Now a ValueError names the argument."""
    native.ps_require()
    g = np.ones((10, 12), np.float32)
    L = np.tile(np.float32([0, 0, 1]), (12, 1))
    kw = dict(
        threshold=2.5, shadow=0.05, iterations=4, curve=0.5, curve_from=1, curve_min=8.0,
        min_observations=3, kappa=1.0, outlier_cut=3.0, confidence_scale=1.0, threads=1,
    )  # fmt: skip
    for args, what in (
        ((g, L[:3], None, None), r"`lights` must have shape \(12, 3\)"),
        ((g, L, np.ones((10, 11), np.float32), None), r"`weights` must have shape \(10, 12\)"),
        ((g, L, None, np.ones((9, 12, 3), np.float32)), r"`bands` must have shape \(P, K, B\)"),
        ((g, L, None, np.ones((10, 12), np.float32)), r"`bands` must have shape"),
        ((g[:, :2], L[:2], None, None), r"`grey` must have shape \(P, K >= 3\)"),
    ):
        with pytest.raises(ValueError, match=r"ps_robust_arrays: " + what):
            native.ps_robust_arrays(*args, **kw)
    out = native.ps_robust_arrays(g, L, None, np.ones((10, 12, 3), np.float32), **kw)
    assert out["albedo"].shape == (10, 3)


@needs_cxx
def test_fit_tile_with_per_pixel_lamp_directions_runs_jax_not_a_crash(monkeypatch):
    """A perspective capture with a near lamp gives each tile per-pixel photometric-stereo
    directions ``(P, K, 3)`` (rectification.load_tile_directions). The tile asked
    `ps_kernel`, which says "native" for --ps-method robust with --solver auto, and passed
    kernel="native" to `photometric.normals`, which refuses per-pixel lights: the fit stopped
    with a ValueError. Now `ps_normals` runs those in JAX (the results of kernel="jax"), and
    `ps_kernel(per_pixel_lights=True)` says so."""
    from types import SimpleNamespace

    from silkjax.pipeline import FitSettings, tiles
    from silkjax.pipeline.normals import ps_kernel, ps_normals

    Y, L = _scene(P=24, K=12, seed=3)
    P, J = Y.shape[0], 5
    Lp = np.broadcast_to(L, (P, 12, 3)).copy()
    Y3 = np.repeat(Y[:, :, None], 3, axis=2)
    Wt = np.ones((P, 12), np.float32)
    calls = []
    real = native.ps_robust_arrays
    monkeypatch.setattr(
        native, "ps_robust_arrays", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    a = ps_normals(Y3, Wt, Lp, "robust", kernel="native")
    b = ps_normals(Y3, Wt, Lp, "robust", kernel="jax")
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert calls == []
    assert ps_kernel("robust", "auto", per_pixel_lights=True) == (
        "jax",
        "per-pixel lamp directions (a near lamp) run in JAX",
    )

    class Stop(Exception):
        pass

    def stop(*a, **k):
        raise Stop

    monkeypatch.setattr(tiles, "fit_tile_models", stop)
    inp = SimpleNamespace(
        y0=0, y1=1, y=np.ones((P, J, 3), np.float32), w=np.ones((P, J, 3), np.float32),
        Y=Y3, Wt=Wt, normals=None,
    )  # fmt: skip
    cap = SimpleNamespace(width=P, fit_refractive_index=False, refractive_index=1.5)
    ctx = SimpleNamespace(tile_pixels=P, lights=Lp, L=np.zeros((J, 3)), V=np.zeros((J, 3)))
    settings = FitSettings(normals="refine", ps_method="robust", solver="auto")
    with pytest.raises(Stop):  # past the photometric stereo, to the reflection fit
        tiles.solve_tile(cap, ctx, inp, settings)
    assert calls == []


@needs_cxx
@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_AS is enforced on Linux")
def test_kernel_survives_threads_and_memory_it_cannot_get():
    """Under an address-space limit (``ulimit -v``, common on shared clusters) the kernel's
    std::thread could not start and threw std::system_error out of the C entry: the Python
    process aborted (SIGABRT). Now the threads it gets do the work (the same results: threads
    do not change them), and where no scratch memory can be had a MemoryError says so."""
    code = (
        "import resource, numpy as np\n"
        "from silkjax import native\n"
        "native.ps_require()\n"
        "rng = np.random.default_rng(0)\n"
        "L = rng.normal(size=(12, 3)); L[:, 2] = abs(L[:, 2]) + 0.4\n"
        "L = (L / np.linalg.norm(L, axis=1, keepdims=True)).astype(np.float32)\n"
        "g = rng.uniform(0.1, 1.0, (100_000, 12)).astype(np.float32)\n"
        "kw = dict(threshold=2.5, shadow=0.05, iterations=4, curve=0.5, curve_from=1,\n"
        "          curve_min=8.0, min_observations=3, kappa=1.0, outlier_cut=3.0,\n"
        "          confidence_scale=1.0)\n"
        "ref = native.ps_robust_arrays(g, L, None, None, threads=1, **kw)\n"
        "big = np.ones((4, 200_000), np.float32)\n"
        "Lb = np.tile(np.float32([0, 0, 1]), (200_000, 1))\n"
        "def limit(extra):\n"
        "    resource.setrlimit(resource.RLIMIT_AS, (-1, -1))\n"
        "    vm = int(open('/proc/self/status').read().split('VmSize:')[1].split()[0]) << 10\n"
        "    resource.setrlimit(resource.RLIMIT_AS, (vm + extra, -1))\n"
        "limit(8 << 20)  # no room for a thread's 25 MB of scratch (200 000 lights)\n"
        "try:\n"
        "    native.ps_robust_arrays(big, Lb, None, None, threads=4, **kw)\n"
        "except MemoryError as e:\n"
        "    print(e)\n"
        "limit(200 << 20)  # room for a few of 64 threads' 8 MB stacks\n"
        "out = native.ps_robust_arrays(g, L, None, None, threads=64, **kw)\n"
        "print(all(np.array_equal(ref[k], out[k]) for k in ref))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    err, same = out.stdout.strip().splitlines()
    assert same == "True", out.stdout
    assert "photometric-stereo kernel ran out of memory (P=4, K=200000" in err, err


def test_float64_outlier_fraction_is_not_rounded_to_float32():
    """float64: the JAX path's outlier fraction (and so the confidence) outside the
    light-major robust path was the ratio of two int32 counts, which JAX divides in float32:
    2/11 came out 0.18181818723678589 (found against the native kernel, exact in float64).
    Now every fraction is a ratio of counts to float64 rounding."""
    Y, L = _scene(P=60, K=12, seed=5)
    Y[np.random.default_rng(0).random(Y.shape) < 0.15] *= 3.0  # outliers to count
    b = np.arange(1, 13)[:, None]
    with jax.enable_x64(True):
        Y64, L64 = np.float64(Y), np.float64(L)
        for method, y in (
            ("irls", Y64),
            ("trimmed", Y64),
            ("robust", np.stack([Y64, 0.5 * Y64], -1)),  # two bands: not the light-major path
        ):
            r = ps.normals(y, L64, method=method)
            f = np.asarray(r.outlier_fraction)
            assert f.dtype == np.float64 and f.max() > 0, method
            # each a / b with b <= K lights: the nearest such ratio, to float64 rounding
            err = np.min(np.abs(f * b - np.round(f * b)) / b, axis=0)
            assert err.max() < 1e-15, (method, err.max())


@needs_cxx
def test_fit_kernel_survives_threads_it_cannot_start():
    """The fit kernel (ts_fit.cc) started its threads as the robust kernel once did: under an
    address-space limit (``ulimit -v``) std::thread threw std::system_error out of the C entry
    and the Python process aborted ("terminate called after throwing ..."). Now the threads it
    gets fit every pixel, with the results of one thread."""
    code = (
        "import os, resource, numpy as np\n"
        "from silkjax import fit, native\n"
        "native.require()\n"
        "th = np.linspace(0.2, 1.0, 8)\n"
        "L = np.stack([np.sin(th), 0 * th, np.cos(th)], 1).astype(np.float32)\n"
        "V = np.stack([-np.sin(th[::-1]), 0 * th, np.cos(th[::-1])], 1).astype(np.float32)\n"
        "N = np.tile(np.float32([0, 0, 1]), (5000, 1))\n"
        "y = np.random.default_rng(0).uniform(0.05, 0.5, (5000, 8, 3)).astype(np.float32)\n"
        "os.environ['SILKJAX_NATIVE_THREADS'] = '1'\n"
        "ref = fit.fit_torrance_sparrow(y, L, V, N, method='native')\n"
        "vm = int(open('/proc/self/status').read().split('VmSize:')[1].split()[0]) << 10\n"
        "resource.setrlimit(resource.RLIMIT_AS, (vm + (200 << 20), -1))  # < 64 x 8 MB stacks\n"
        "os.environ['SILKJAX_NATIVE_THREADS'] = '64'\n"
        "out = fit.fit_torrance_sparrow(y, L, V, N, method='native')\n"
        "keys = ('diffuse', 'specular', 'roughness', 'rms', 'num_steps', 'result')\n"
        "same = [np.array_equal(getattr(ref, k), getattr(out, k)) for k in keys]\n"
        "print(all(same), int(np.asarray(out.result == 0).sum()) > 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    assert out.stdout.split() == ["True", "True"], out.stdout
