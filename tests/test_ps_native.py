"""The optional native (C++) kernel of ``photometric.normals(method="robust")`` against the JAX
path it reproduces: the same normals to float rounding (float64: the same arithmetic up to the
order of the sums; float32: both paths as far from each other as from the float64 result),
the same valid flags and readings used except where a reading tips at a cut, the same
DiLiGenT accuracy; NaN readings, weights, bands, invalid pixels; threads; refusals."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import native
from silkjax import photometric as ps

pytestmark = pytest.mark.skipif(
    native.compiler() is None,
    reason="no C++ compiler (set CXX or install g++; ./dev installs it): the optional native "
    "kernel cannot be built here",
)

FIELDS = ("albedo", "residual", "outlier_fraction", "std_error", "confidence")


def _scene(P, K, seed, dtype=np.float32):
    """Normals over a hemisphere (up to 60 deg), albedo 0.2-0.9, a Gaussian highlight lobe
    (view +z), attached shadows, cast shadows (a random 10 % of the lit readings at 5 %), a
    shading curve of random strength, 1 % noise; a few NaN readings."""
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(K, 3))
    L[:, 2] = np.abs(L[:, 2]) + 0.4
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    N = rng.normal(size=(P, 3)) * 0.5
    N[:, 2] = 1.0
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    rho = rng.uniform(0.2, 0.9, (P, 1))
    s = N @ L.T
    H = L + [0.0, 0.0, 1.0]
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    phi = np.arccos(np.clip(N @ H.T, -1, 1))
    spec = 0.5 * np.exp(-((phi / 0.15) ** 2)) * (s > 0)
    a = rng.uniform(-0.5, 0.5, (P, 1))
    sc = np.maximum(s, 0)
    Y = rho * sc * (1 + a * (sc - 1)) + spec
    cast = rng.random((P, K)) < 0.1
    Y = np.where(cast, 0.05 * Y, Y)
    Y *= 1 + 0.01 * rng.standard_normal(Y.shape)
    Y[rng.random((P, K)) < 0.005] = np.nan
    return Y.astype(dtype), L.astype(dtype), N


def _angle(a, b):
    """Angle in degrees between unit normals, computed in float64 (float32's arccos near 1
    resolves only ~0.02 deg)."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return np.degrees(np.linalg.norm(d, axis=-1))


@pytest.fixture(scope="module")
def built():
    native.ps_require()


def _compare(a, b, p99, median, strict=None):
    """Native `b` against JAX `a`: valid flags and readings used equal on nearly all pixels
    (a reading can tip at the biweight or shadow cut, or rounding decide a near-singular solve:
    measured 1 of 4000 pixels at 12 lights, none at 96, 4 of 1200 in the weights test, whose
    pixels 20-40 are left with 2-3 readings on purpose); on the others the normals within `p99` deg for 99 % of pixels and `median` at
    the median, and (`strict`) every normal within that; other outputs to float rounding."""
    same = (np.asarray(a.num_used) == np.asarray(b.num_used)) & (
        np.asarray(a.valid) == np.asarray(b.valid)
    )
    assert same.mean() >= 0.99, same.mean()
    ok = same & np.asarray(a.valid)
    d = _angle(a.normals, b.normals)[ok]
    assert np.percentile(d, 99) <= p99 and np.median(d) <= median, np.percentile(d, [50, 99])
    if strict is not None:  # every pixel with twice the joint solve's 4 unknowns in readings
        # (with 4-7 readings the solve is near-singular and rounding alone can move a normal:
        # measured 1 of 1500 pixels at 12 lights, 5 readings, float64)
        well = np.asarray(a.num_used)[ok] >= 8
        assert d[well].max() <= strict, d[well].max()
    for f in FIELDS:
        x, z = np.asarray(getattr(a, f))[ok], np.asarray(getattr(b, f))[ok]
        assert np.all(np.isfinite(np.asarray(getattr(b, f))))
        err = np.abs(x - z) / (np.abs(x).mean() + 1e-30)
        lim = 1e-3 if strict is None else 1e-9
        if f in ("outlier_fraction", "confidence"):  # a reading counted or not: 1/K steps
            assert np.mean(err <= lim) >= 0.99, (f, np.mean(err <= lim))
        else:
            assert np.percentile(err, 99) <= lim, (f, np.percentile(err, 99))
    return d


@pytest.mark.parametrize("K, P", [(12, 4000), (96, 1500)])
def test_native_matches_jax_float32(built, K, P):
    """Measured (float64 angles between the float32 normals): 12 lights median 6e-5, p99
    2.6e-3 deg; 96 lights median ~1e-4, p99 1.7e-4 deg, max 3e-4. Both float32 paths are
    that far from the float64 result too (DiLiGenT: JAX p99 2.5e-3, native 1.3e-3 deg)."""
    Y, L, N = _scene(P, K, seed=K)
    a = ps.normals(jnp.asarray(Y), jnp.asarray(L), method="robust")
    b = ps.normals(Y, L, method="robust", kernel="native")
    for f in ("normals", "albedo", "valid", "num_used", "confidence"):
        assert (
            getattr(b, f).dtype == getattr(a, f).dtype
            and getattr(b, f).shape == getattr(a, f).shape
        )
    _compare(a, b, p99=5e-3, median=5e-4)
    # the method's accuracy on this scene is the same (median: one pixel tipping at a cut,
    # here 1 of 4000 at 12 lights, moves the mean by ~0.004 deg)
    v = np.asarray(b.valid)
    ea, eb = (np.median(_angle(r.normals, N)[v]) for r in (a, b))
    assert abs(ea - eb) < 1e-3, (ea, eb)


def test_native_float64_is_the_jax_arithmetic(built):
    """float64: the same arithmetic up to the order of the sums: the normals of every pixel
    with 8 or more readings used agree to ~1e-11 deg (measured 6e-11 at most here, 5e-11 on
    DiLiGenT, where every pixel used the same readings)."""
    with jax.enable_x64(True):
        for K, P in ((12, 1500), (96, 600)):
            Y, L, _ = _scene(P, K, seed=K + 1, dtype=np.float64)
            W = np.random.default_rng(K).uniform(0.2, 1.0, Y.shape)
            for w in (None, W):
                a = ps.normals(jnp.asarray(Y), jnp.asarray(L), weights=w, method="robust")
                b = ps.normals(Y, L, weights=w, method="robust", kernel="native")
                assert b.normals.dtype == jnp.float64
                _compare(a, b, p99=1e-8, median=1e-9, strict=1e-7)


def test_native_fits_the_curve_with_enough_readings_as_jax_does(built):
    """float64, 12 lights, each pixel keeping 6-10 of its readings (the others NaN): the
    curve gate (:data:`ps.ROBUST_CURVE_MIN` readings in use) is the JAX path's, so the
    Lambertian fallback of the pixels below it agrees too."""
    with jax.enable_x64(True):
        Y, L, _ = _scene(1500, 12, seed=5, dtype=np.float64)
        rng = np.random.default_rng(5)
        keep = rng.integers(6, 11, Y.shape[0])
        for p in range(Y.shape[0]):
            Y[p, rng.permutation(12)[keep[p] :]] = np.nan
        a = ps.normals(jnp.asarray(Y), jnp.asarray(L), method="robust")
        b = ps.normals(Y, L, method="robust", kernel="native")
        assert np.mean(np.asarray(a.num_used) < ps.ROBUST_CURVE_MIN) > 0.3
        _compare(a, b, p99=1e-8, median=1e-9, strict=1e-7)


def test_native_weights_bands_nan_and_invalid_pixels(built):
    """Weights (fractional, zero, negative and NaN ones left out), NaN readings, pixels with
    too few usable readings, pixels with no signal; several bands (the grey solve natively,
    the per-band albedo from its shading and curve). Invalid pixels: normal (0, 0, 1), albedo
    and confidence 0, every output finite."""
    K, P = 12, 1200
    Y, L, _ = _scene(P, K, seed=3)
    rng = np.random.default_rng(4)
    W = rng.uniform(0.3, 1.0, (P, K)).astype(np.float32)
    W[rng.random((P, K)) < 0.05] = 0.0
    W[0:10, 0] = -1.0
    W[10:20, 1] = np.nan
    Y[20:30, 2:] = np.nan  # 2 readings left: not valid
    W[30:40, 3:] = 0.0  # 3 weighted readings: the joint solve has 4 unknowns
    Y[40:50] = 0.0  # no signal
    for w in (None, W):
        a = ps.normals(jnp.asarray(Y), jnp.asarray(L), weights=w, method="robust")
        b = ps.normals(Y, L, weights=w, method="robust", kernel="native")
        _compare(a, b, p99=5e-3, median=5e-4)
        bad = ~np.asarray(b.valid)
        assert bad[20:30].all() and bad[40:50].all()
        np.testing.assert_array_equal(
            np.asarray(b.normals)[bad], np.tile([0.0, 0.0, 1.0], (bad.sum(), 1))
        )
        assert not np.any(np.asarray(b.albedo)[bad]) and not np.any(np.asarray(b.confidence)[bad])
        for f in ("normals",) + FIELDS:
            assert np.all(np.isfinite(np.asarray(getattr(b, f)))), f
        if w is not None:  # readings left out by their weight are not counted
            assert np.all(np.asarray(b.num_used) <= np.sum(np.isfinite(Y) & (W > 0), axis=1))
    # three bands, a band weighting: the same grey solve, per-band albedo
    Y3 = np.stack([Y, 0.7 * Y, 1.2 * Y], -1)
    Y3[50:60, :, 1] = np.nan
    bw = np.array([0.3, 0.5, 0.2], np.float32)
    a = ps.normals(jnp.asarray(Y3), jnp.asarray(L), weights=W, band_weights=bw, method="robust")
    b = ps.normals(Y3, L, weights=W, band_weights=bw, method="robust", kernel="native")
    assert b.albedo.shape == (P, 3)
    _compare(a, b, p99=5e-3, median=5e-4)
    # pixels with 8 readings or more (with 3, as pixels 30-39, the joint solve is
    # undetermined and both paths' albedo is whatever rounding makes it, even negative)
    used = np.asarray(a.num_used)
    ok = np.asarray(a.valid) & np.asarray(b.valid) & (used == np.asarray(b.num_used)) & (used >= 8)
    np.testing.assert_allclose(
        np.asarray(b.albedo)[ok], np.asarray(a.albedo)[ok], rtol=2e-3, atol=1e-5
    )


def test_native_threads_give_identical_results(built, monkeypatch):
    Y, L, _ = _scene(3001, 12, seed=9)  # several scheduling blocks, a partial last vector
    one = ps.normals(Y, L, method="robust", kernel="native", threads=1)
    for n in (2, 3):
        many = ps.normals(Y, L, method="robust", kernel="native", threads=n)
        for f in ("normals", "valid", "num_used") + FIELDS:
            np.testing.assert_array_equal(np.asarray(getattr(one, f)), np.asarray(getattr(many, f)))
    monkeypatch.setenv("SILKJAX_NATIVE_THREADS", "2")
    env = ps.normals(Y, L, method="robust", kernel="native")
    np.testing.assert_array_equal(np.asarray(one.normals), np.asarray(env.normals))
    # a pixel alone gives what it gives in the batch
    single = ps.normals(Y[1234:1235], L, method="robust", kernel="native")
    np.testing.assert_array_equal(np.asarray(single.normals)[0], np.asarray(one.normals)[1234])


def test_native_refuses_what_it_does_not_cover(built):
    Y, L, _ = _scene(64, 12, seed=1)
    with pytest.raises(
        ValueError, match=r"normals\(kernel='native'\): only method='robust'.*'lstsq'"
    ):
        ps.normals(Y, L, method="lstsq", kernel="native")
    Lp = np.broadcast_to(L, (64, 12, 3))
    with pytest.raises(ValueError, match="per-pixel lights"):
        ps.normals(Y, Lp, method="robust", kernel="native")
    with pytest.raises(ValueError, match="traced input"):
        jax.jit(lambda y: ps.normals(y, L, method="robust", kernel="native").normals)(Y)
    with pytest.raises(ValueError, match="`threads` must be a positive integer"):
        ps.normals(Y, L, method="robust", kernel="native", threads=0)
    with pytest.raises(ValueError, match="`kernel` must be one of"):
        ps.normals(Y, L, method="robust", kernel="c++")
    # "auto" runs JAX where the native kernel does not cover the call, the kernel where it does
    a = ps.normals(Y, Lp, method="robust", kernel="auto")
    b = ps.normals(Y, Lp, method="robust")
    np.testing.assert_array_equal(np.asarray(a.normals), np.asarray(b.normals))
    c = ps.normals(Y, L, method="robust", kernel="auto")
    d = ps.normals(Y, L, method="robust", kernel="native")
    np.testing.assert_array_equal(np.asarray(c.normals), np.asarray(d.normals))


def test_native_unavailable_is_a_clear_error(tmp_path):
    """No compiler: kernel='native' raises NativeUnavailableError saying so; 'auto' runs JAX."""
    code = (
        "import numpy as np\n"
        "from silkjax import native, photometric as ps\n"
        "L = np.array([[0, 0, 1.0], [0.6, 0, 0.8], [0, 0.6, 0.8], [-0.6, 0, 0.8]])\n"
        "Y = np.ones((5, 4))\n"
        "assert not native.ps_available() and native.available() is False\n"
        "r = ps.normals(Y, L, method='robust', kernel='auto')\n"
        "assert bool(r.valid.all())\n"
        "try:\n"
        "    ps.normals(Y, L, method='robust', kernel='native')\n"
        "except native.NativeUnavailableError as e:\n"
        "    print(e)\n"
        "print(ps.native_problem())\n"
    )
    env = {**os.environ, "CXX": str(tmp_path / "no-such-c++"), "XDG_CACHE_HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    msg, why = out.stdout.strip().splitlines()
    assert "no C++ compiler" in msg and "normals(kernel='native')" in msg, msg
    # the CXX that is not there is named; 'auto' (the fit's summary.json) says why it ran JAX
    assert f"CXX={env['CXX']!r} is not a command on PATH" in msg, msg
    assert why.startswith("the native kernel is not available: no C++ compiler found"), why


def _diligent(data_dir, name):
    scipy_io = pytest.importorskip("scipy.io")
    from silkjax.io.ps import read_ps_folder

    folder = data_dir / "ps" / name
    d = read_ps_folder(folder)
    gt = scipy_io.loadmat(folder / "Normal_gt.mat")["Normal_gt"]
    m = d.mask & (np.linalg.norm(gt, axis=-1) > 0.5)
    Y = (d.images @ np.array([0.2989, 0.5870, 0.1140]))[:, m].T
    return Y.astype(np.float32), d.lights.astype(np.float32), gt[m]


@pytest.mark.parametrize(
    "name, expected", [("DiLiGenT_ballPNG_16bit", 1.94), ("DiLiGenT_crop8bit_catPNG", 5.39)]
)
def test_native_diligent_accuracy_is_the_jax_paths(built, data_dir, name, expected):
    """Measured: ball 1.9407 (JAX) / 1.9406 (native) deg, cat 5.3938 / 5.3939."""
    Y, L, gt = _diligent(data_dir, name)
    a = ps.normals(jnp.asarray(Y), jnp.asarray(L), method="robust")
    b = ps.normals(Y, L, method="robust", kernel="native")
    # the error as the JAX path's tests and benchmark measure it (ps.angular_error, float32)
    ea, eb = (float(jnp.mean(ps.angular_error(r.normals, gt))) for r in (a, b))
    assert abs(ea - expected) < 0.01 and abs(eb - ea) < 0.01, (ea, eb)
    _compare(a, b, p99=5e-3, median=5e-4)


def test_cli_normals_kernel(built, tmp_path, capsys):
    """`silkjax normals --kernel`: auto takes the native robust kernel, jax the reference (the
    same maps to float rounding); native with another method, or an unknown kernel, stops
    with one line and writes nothing."""
    from silkjax.io.images import read_image
    from silkjax_cli.cmd_example import example_normals
    from silkjax_cli.main import main

    d = tmp_path / "ps"
    example_normals(str(d))
    maps = {}
    for k in ("auto", "jax"):
        out = tmp_path / k
        assert main(["normals", "--images", str(d), "--kernel", k, "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert ("native kernel" if k == "auto" else "jax kernel") in printed, printed
        maps[k] = read_image(out / "normals.exr")
    d_deg = _angle(maps["auto"].reshape(-1, 3), maps["jax"].reshape(-1, 3))
    assert np.percentile(d_deg, 99) < 5e-3, np.percentile(d_deg, [50, 99, 100])
    for args, msg in (
        (["--kernel", "native", "--method", "lstsq"], "--kernel native: only --method robust"),
        (["--kernel", "cuda"], "--kernel 'cuda': choose one of auto, jax, native"),
    ):
        out = tmp_path / "bad"
        assert main(["normals", "--images", str(d), *args, "--out", str(out)]) == 1
        err = capsys.readouterr().err
        assert msg in err, err
        assert not out.exists()


def test_fit_pipeline_takes_the_native_kernel_unless_solver_batched(built, monkeypatch):
    """`silkjax fit --ps-method robust`: the tile's photometric stereo runs natively with
    `--solver auto` (or native), in JAX with `--solver batched`."""
    from types import SimpleNamespace

    from silkjax.pipeline import FitSettings, tiles

    Y, L, _ = _scene(64, 12, seed=2)
    calls = []
    real = native.ps_robust_arrays
    monkeypatch.setattr(
        native, "ps_robust_arrays", lambda *a, **k: calls.append(1) or real(*a, **k)
    )

    class Stop(Exception):
        pass

    def stop(*a, **k):
        raise Stop

    monkeypatch.setattr(tiles, "fit_tile_models", stop)
    P, J = Y.shape[0], 5
    inp = SimpleNamespace(
        y0=0, y1=1, y=np.ones((P, J, 3), np.float32), w=np.ones((P, J, 3), np.float32),
        Y=np.repeat(np.nan_to_num(Y)[:, :, None], 3, axis=2), Wt=np.ones((P, 12), np.float32),
        normals=None,
    )  # fmt: skip
    cap = SimpleNamespace(width=P, fit_refractive_index=False, refractive_index=1.5)
    ctx = SimpleNamespace(tile_pixels=P, lights=L, L=np.zeros((J, 3)), V=np.zeros((J, 3)))
    from silkjax.pipeline.normals import ps_kernel

    assert ps_kernel("robust", "auto") == ("native", "the native robust kernel covers it")
    assert ps_kernel("robust", "batched")[0] == ps_kernel("suv", "auto")[0] == "jax"
    with monkeypatch.context() as m:
        m.setattr(jax, "default_backend", lambda: "gpu")
        assert ps_kernel("robust", "native") == ("jax", "JAX's default device is a gpu")
        m.setattr(native, "ps_needs_build", lambda: True)
        said = []
        # no build where JAX's device is not a CPU: none announced
        assert ps_kernel("robust", "auto", echo=said.append)[0] == "jax" and said == []
        # a first-use build is announced before the pause, as the fit kernel's
        m.setattr(jax, "default_backend", lambda: "cpu")
        ps_kernel("robust", "auto", echo=said.append)
        assert len(said) == 1 and "building the native photometric-stereo kernel" in said[0]
        assert ps_kernel("suv", "auto", echo=said.append)[0] == "jax" and len(said) == 1
    for solver, expect in (("auto", 1), ("native", 1), ("batched", 0)):
        calls.clear()
        settings = FitSettings(normals="refine", ps_method="robust", solver=solver)
        with pytest.raises(Stop):
            tiles.solve_tile(cap, ctx, inp, settings)
        assert len(calls) == expect, solver
