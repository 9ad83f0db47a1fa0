"""The optional native (C++ / XLA FFI) fit kernel against the JAX batched kernel: same codes,
same parameters to a small fraction of their standard errors (float32) and to rounding
(float64, where both run the same arithmetic), under jit and vmap; unsupported options and a
missing compiler give clear errors."""

import dataclasses
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from silkjax import fit, native
from silkjax import synthetic as syn

J = 32
LIGHTS, VIEWS = syn.configurations(J)

pytestmark = pytest.mark.skipif(
    native.compiler() is None,
    reason="no C++ compiler (set CXX or install g++; ./dev installs it): the optional native "
    "kernel cannot be built here",
)


def _data(B, P=384, seed=5):
    """P pixels with tilted normals and 1 % noise, plus degenerate pixels at known places:
    shadowed (0-7), saturated (8-15), NaN (16-23), too few usable observations (24-31),
    no signal (32-39), highlight clipped by the sensor (40-79)."""
    truth = syn.draw_truth(P, B, seed=seed)
    N = syn.tilted_normals(P, 0.1, seed=seed + 1)
    y = syn.observations(truth, LIGHTS, VIEWS, N, noise=0.01, seed=seed + 2)
    N[0:8] = [0.0, 0.0, -1.0]
    y[8:16] = 2.0
    y[16:24] = np.nan
    y[24:32, 1:] = np.nan  # one observation per band left
    y[32:40] = 0.0
    c = y[40:80]
    c[c >= 0.8 * c.max(axis=(1, 2), keepdims=True)] = 1.5
    y[40:80] = c
    return y, N


def _assert_agree(a, b, p99, worst, median_rel):
    np.testing.assert_array_equal(a.result, b.result)
    np.testing.assert_array_equal(a.num_used, b.num_used)
    det = (a.result == 0) & (a.roughness_std < a.roughness) & (a.specular_std < a.specular)
    assert det.mean() >= 0.75, det.mean()
    for f in ("diffuse", "specular", "roughness"):
        pa, pb = getattr(a, f), getattr(b, f)
        assert np.all(np.isfinite(pb)) and np.all(np.isfinite(getattr(b, f + "_std")))
        z = np.abs(pa[det] - pb[det]) / getattr(a, f + "_std")[det]
        assert np.percentile(z, 99) <= p99 and z.max() <= worst, (f, np.percentile(z, 99), z.max())
        rel = np.abs(pa[det] - pb[det]) / np.abs(pa[det])
        assert np.median(rel) <= median_rel, (f, np.median(rel))
        sa, sb = getattr(a, f + "_std")[det], getattr(b, f + "_std")[det]
        assert np.median(np.abs(sa - sb) / sa) <= 100 * median_rel, f
    np.testing.assert_allclose(a.rms, b.rms, rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("B", [1, 6])
def test_native_matches_batched(B):
    y, N = _data(B)
    a = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, saturation=1.5)
    b = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, saturation=1.5, method="native")
    codes = set(np.unique(b.result).tolist())
    assert {fit.RESULTS.successful, fit.RESULTS.too_few_observations} <= codes
    assert np.all(b.result[0:32] == fit.RESULTS.too_few_observations)
    assert np.all(b.diffuse[0:32] == 0) and np.all(b.specular[0:32] == 0)
    # measured: 99th percentile 0.002-0.015 standard errors, worst 0.1
    _assert_agree(a, b, p99=0.1, worst=0.5, median_rel=1e-5)
    assert abs(a.num_steps.mean() - b.num_steps.mean()) <= 0.05


def test_native_float64_is_the_batched_arithmetic():
    y, N = _data(6, P=256, seed=11)
    with jax.enable_x64(True):
        y64 = y.astype(np.float64)
        a = fit.fit_torrance_sparrow(y64, LIGHTS, VIEWS, N, saturation=1.5)
        b = fit.fit_torrance_sparrow(y64, LIGHTS, VIEWS, N, saturation=1.5, method="native")
    assert b.diffuse.dtype == np.float64 and b.roughness_std.dtype == np.float64
    # the same algorithm in double precision: same steps, parameters to ~1e-11 std errors
    np.testing.assert_array_equal(a.num_steps, b.num_steps)
    _assert_agree(a, b, p99=1e-6, worst=1e-5, median_rel=1e-12)


@pytest.mark.parametrize("distribution", ["beckmann", "ggx"])
def test_native_other_distributions(distribution):
    y, N = _data(1, P=256, seed=21)
    kw = dict(saturation=1.5, distribution=distribution)
    a = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, **kw)
    b = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method="native", **kw)
    np.testing.assert_array_equal(a.result, b.result)
    ok = a.result == 0
    for f in ("diffuse", "specular", "roughness"):
        z = np.abs(getattr(a, f)[ok] - getattr(b, f)[ok]) / getattr(a, f + "_std")[ok]
        assert np.median(z) <= 1e-3, (f, np.median(z))


def test_native_under_jit_and_vmap():
    y, N = _data(1, P=128, seed=31)
    y = y.astype(np.float32)
    opts = fit.FitOptions(method="native", roughness_grid=fit.default_roughness_grid())
    one = lambda yy: fit.fit_chunk(yy, LIGHTS, VIEWS, N, saturation=1.5, options=opts)
    stacked = np.stack([y, y[::-1]])
    both = jax.jit(jax.vmap(one))(stacked)
    for i in range(2):
        single = one(stacked[i])
        np.testing.assert_array_equal(np.asarray(both.result[i]), np.asarray(single.result))
        # (the vmapped geometry is another compiled program: rounding moves pixels in flat
        # valleys, by a small fraction of their standard error)
        mu, mu1 = np.asarray(both.roughness[i]), np.asarray(single.roughness)
        ok = np.asarray(single.result) == 0
        z = np.abs(mu - mu1)[ok] / np.asarray(single.roughness_std)[ok]
        assert z.max() <= 0.05 and np.median(np.abs(mu - mu1)[ok] / mu1[ok]) <= 1e-5


def test_native_rejects_unsupported_options():
    y, N = _data(3, P=16)
    with pytest.raises(ValueError, match="specular"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method="native", specular="per_band")
    with pytest.raises(ValueError, match="fit_refractive_index"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method="native", fit_refractive_index=True)
    with pytest.raises(ValueError, match="method"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method="natve")


def test_missing_compiler_or_failed_build_is_a_clear_error(tmp_path):
    code = (
        "import os\n"
        "from silkjax import native, fit, synthetic as syn\n"
        "import numpy as np\n"
        "L, V = syn.configurations(8)\n"
        "for cxx in (os.environ['NO_CXX'], 'false'):\n"
        "    os.environ['CXX'] = cxx\n"
        "    native._load.cache_clear()\n"
        "    assert not native.available()\n"
        "    try:\n"
        "        fit.fit_torrance_sparrow(np.zeros((2, 8, 1)), L, V, np.tile([0., 0, 1], (2, 1)),"
        " method='native')\n"
        "    except native.NativeUnavailableError as e:\n"
        "        print(e)\n"
    )
    env = {**os.environ, "NO_CXX": str(tmp_path / "no-such-c++"), "XDG_CACHE_HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    missing, failed = out.stdout.strip().splitlines()
    assert "no C++ compiler" in missing and "g++" in missing, missing
    assert "building the kernel with false failed" in failed and "full log" in failed, failed


def test_native_weights_per_pixel_directions_and_index():
    """The native geometry and masks: per-pixel directions, (P, J) and (P, J, B) weights with
    zeros, NaN and negative entries, a per-pixel refractive index."""
    y, N = _data(3, P=192, seed=41)
    P = len(y)
    rng = np.random.default_rng(0)
    Lp = np.broadcast_to(LIGHTS, (P, J, 3)).copy()
    Vp = np.broadcast_to(VIEWS, (P, J, 3)).copy()
    w2 = rng.uniform(0.5, 2.0, (P, J))
    w2[:, :4] = 0.0
    w3 = rng.uniform(0.5, 2.0, (P, J, 3))
    w3[::7, 5, 1] = np.nan
    w3[::5, 6, 2] = -1.0
    n = rng.uniform(1.4, 1.8, P)
    kw = dict(refractive_index=n, saturation=1.5, grazing=0.1)
    a = fit.fit_torrance_sparrow(y, Lp, Vp, N, weights=w3, **kw)
    b = fit.fit_torrance_sparrow(y, Lp, Vp, N, weights=w3, method="native", **kw)
    _assert_agree(a, b, p99=0.1, worst=0.5, median_rel=1e-5)
    np.testing.assert_allclose(b.refractive_index, n.astype(np.float32))
    # (P, J) weights are those weights for every band; shared directions the same per pixel
    c = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, weights=w2, method="native", **kw)
    d = fit.fit_torrance_sparrow(
        y, Lp, Vp, N, weights=np.repeat(w2[:, :, None], 3, axis=2), method="native", **kw
    )
    for f in ("diffuse", "specular", "roughness", "roughness_std", "result", "num_used"):
        np.testing.assert_array_equal(getattr(c, f), getattr(d, f))
    assert np.all(c.num_used <= 3 * (J - 4))


def test_native_direct_call_matches_the_xla_handler_whatever_the_chunks(tmp_path):
    """fit_torrance_sparrow(method="native") calls the kernel directly on the host arrays: the
    same codes, steps and used observations as the kernel under XLA (fit_chunk), the floats to
    a few ulp (exp in C++ against XLA's), and bit for bit the same per pixel whatever the
    chunking (P not a multiple of chunk_size, one pixel per call, P = 1) and whatever the input
    layout (float64 rounded as read, rows of a strided array, a memmap), with progress after
    each call."""
    y, N = _data(3, P=200, seed=51)
    kw = dict(saturation=1.5, method="native")
    opts = fit.FitOptions(method="native", roughness_grid=fit.default_roughness_grid())
    xla = fit.fit_chunk(y, LIGHTS, VIEWS, N, saturation=1.5, options=opts)
    one = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, **kw)
    names = [f.name for f in dataclasses.fields(one)]
    for f in names:
        a, b = np.asarray(getattr(xla, f)), getattr(one, f)
        assert a.dtype == b.dtype and a.shape == b.shape, f
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(b, a, rtol=5e-7, atol=0, err_msg=f)
        else:
            np.testing.assert_array_equal(b, a, err_msg=f)

    def same(r, sl=slice(None)):
        for f in names:
            np.testing.assert_array_equal(getattr(r, f), getattr(one, f)[sl], err_msg=f)

    for chunk in (64, 7, 1):
        seen: list[tuple[int, int]] = []
        progress = lambda d, t, seen=seen: seen.append((d, t))
        r = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, chunk_size=chunk, progress=progress, **kw)
        same(r)
        ends = list(range(chunk, 200, chunk)) + [200]
        assert seen == [(d, 200) for d in ends], (chunk, seen[:5])
    same(fit.fit_torrance_sparrow(y[41:42], LIGHTS, VIEWS, N[41:42], **kw), slice(41, 42))
    same(fit.fit_torrance_sparrow(y.astype(np.float64), LIGHTS, VIEWS, N, chunk_size=64, **kw))
    strided = np.repeat(y, 2, axis=0)[::2]  # not C-contiguous
    assert not strided.flags.c_contiguous
    same(fit.fit_torrance_sparrow(strided, LIGHTS, VIEWS, N, chunk_size=64, **kw))
    np.save(tmp_path / "y.npy", y)  # memory-mapped: read in place, chunk by chunk
    mm = np.load(tmp_path / "y.npy", mmap_mode="r")
    same(fit.fit_torrance_sparrow(mm, LIGHTS, VIEWS, N, chunk_size=64, **kw))


def test_native_rejects_a_normal_that_is_not_unit():
    y, N = _data(1, P=100)
    N = N.copy()
    N[73] *= 1.1
    with pytest.raises(ValueError, match=r"`normals`\[73\] has length 1\.1"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method="native", chunk_size=32)
    N[73] = np.nan
    with pytest.raises(ValueError, match=r"`normals`\[73\] has length nan"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method="native")
