"""The per-pixel Torrance–Sparrow fit: recovery on synthetic ground truth, degenerate pixels,
the batched kernel against optimistix pixel by pixel, chunking, sharding, bad input."""

import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from silkjax import fit
from silkjax import synthetic as syn
from silkjax.io import DataError
from silkjax.io.arrays import NpyRows

J = 32
LIGHTS, VIEWS = syn.configurations(J)


def _rel(a, b):
    return np.abs(a - b) / np.abs(b)


def assert_same_fit(a, b, max_z=0.5, where=slice(None)):
    """Two fits of the same data agree: no parameter moved by more than `max_z` of its standard
    error, and the typical pixel agrees to float32 rounding. (Pixels whose highlight barely
    shows have flat cost valleys: rounding differences between two compiled programs move their
    stopping point within the valley, by a fraction of the standard error.)"""
    for f in ("diffuse", "specular", "roughness"):
        pa, pb = getattr(a, f)[where], getattr(b, f)[where]
        z = np.abs(pa - pb) / getattr(a, f + "_std")[where]
        assert z.max() <= max_z, (f, z.max())
        assert np.median(_rel(pa, pb)) <= 1e-5, (f, np.median(_rel(pa, pb)))


@pytest.fixture(scope="module")
def recovery():
    """40 000 pixels (three chunks, the last one padded), 6 bands, 1 % noise, plus degenerate
    pixels at known places."""
    P, B = 40_000, 6
    truth = syn.draw_truth(P, B, seed=3)
    N = np.tile([0.0, 0.0, 1.0], (P, 1))
    y = syn.observations(truth, LIGHTS, VIEWS, N, noise=0.01, seed=4)
    bad = {
        "shadowed": np.arange(0, 40),  # normal facing away from every light
        "saturated": np.arange(40, 80),  # every observation at the saturation level
        "zero": np.arange(80, 120),  # no signal at all
        "nan": np.arange(120, 160),  # non-finite data
        "clipped": np.arange(160, 400),  # highlight clipped by the sensor (partly saturated)
    }
    N[bad["shadowed"]] = [0.0, 0.0, -1.0]
    y[bad["saturated"]] = 2.0
    y[bad["zero"]] = 0.0
    y[bad["nan"]] = np.nan
    c = y[bad["clipped"]]  # the sensor saturates on each pixel's brightest observations
    c[c >= 0.8 * c.max(axis=(1, 2), keepdims=True)] = 1.5
    y[bad["clipped"]] = c
    seen = []
    res = fit.fit_torrance_sparrow(
        y, LIGHTS, VIEWS, N, saturation=1.5, progress=lambda d, t: seen.append((d, t))
    )
    return truth, res, bad, seen, P


def test_recovery_at_one_percent_noise(recovery):
    truth, r, bad, _, P = recovery
    ok = np.ones(P, bool)
    ok[:400] = False
    assert np.median(_rel(r.diffuse[ok], truth.diffuse[ok])) <= 0.01
    assert np.median(_rel(r.specular[ok], truth.specular[ok])) <= 0.03
    assert np.median(_rel(r.roughness[ok], truth.roughness[ok])) <= 0.03
    assert r.converged[ok].mean() >= 0.99
    # the standard errors are honest: about 68 % of the errors lie within one of them
    z = np.abs(r.roughness[ok] - truth.roughness[ok]) / r.roughness_std[ok]
    assert 0.55 <= np.mean(z <= 1.0) <= 0.8, np.mean(z <= 1.0)


def test_degenerate_pixels_are_finite_and_flagged(recovery):
    truth, r, bad, seen, P = recovery
    for f in (
        "diffuse",
        "specular",
        "roughness",
        "refractive_index",
        "diffuse_std",
        "specular_std",
        "roughness_std",
        "rms",
    ):
        assert np.all(np.isfinite(getattr(r, f))), f
    for name in ("shadowed", "saturated", "nan"):
        idx = bad[name]
        assert np.all(r.result[idx] == fit.RESULTS.too_few_observations), name
        assert not r.converged[idx].any() and np.all(r.diffuse[idx] == 0)
    zero = bad["zero"]
    assert np.all(r.diffuse[zero] < 1e-4) and np.all(r.specular[zero] < 1e-4)
    assert np.all(r.result[zero] == fit.RESULTS.no_highlight)
    # a clipped highlight drops those observations and the fit still recovers the pixel
    c = bad["clipped"]
    assert np.all(r.num_used[c] < J * 6)
    assert np.median(_rel(r.roughness[c], truth.roughness[c])) <= 0.05
    assert "add configurations" in fit.RESULTS.message(fit.RESULTS.too_few_observations)
    assert seen[-1] == (P, P) and len(seen) == -(-P // 16384)


@pytest.fixture(scope="module")
def small():
    P, B = 512, 3
    truth = syn.draw_truth(P, B, seed=5)
    N = syn.tilted_normals(P, 0.1, seed=6)
    y = syn.observations(truth, LIGHTS, VIEWS, N, noise=0.01, seed=7)
    return truth, y, N


def _highlight_determined(r) -> np.ndarray:
    """Pixels whose data determine the highlight: μ and the largest β known to better than
    100 %. (Elsewhere the cost has a valley, e.g. a narrow spike fitted to one observation with
    β → ∞, μ → 0, along which two optimisers may legitimately stop far apart.)"""
    sp, ss = r.specular, r.specular_std
    if sp.ndim == 2:
        k = np.argmax(sp, axis=1)
        sp, ss = sp[np.arange(len(k)), k], ss[np.arange(len(k)), k]
    return (r.roughness_std < r.roughness) & (ss < sp)


@pytest.mark.parametrize("specular", ["shared", "per_band"])
def test_batched_matches_optimistix_pixel_by_pixel(small, specular):
    truth, y, N = small
    a = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, specular=specular)
    b = fit.fit_torrance_sparrow(
        y, LIGHTS, VIEWS, N, specular=specular, method="optimistix", max_steps=200
    )
    both = a.converged & b.converged & (a.result == 0) & (b.result == 0)
    assert both.mean() >= 0.95
    determined = both & _highlight_determined(a)
    assert determined.sum() >= 0.97 * both.sum()  # 504 of 511 (per band), measured
    both = determined
    for f in ("diffuse", "specular", "roughness"):
        pa, pb, sd = getattr(a, f)[both], getattr(b, f)[both], getattr(a, f + "_std")[both]
        # the two stopping rules agree to a small fraction of each parameter's standard error
        z = np.abs(pa - pb) / sd
        assert np.percentile(z, 99) <= 0.5 and np.median(z) <= 0.02, (f, np.percentile(z, 99))
        assert z.max() <= 1.0, (f, z.max())


def test_per_band_specular_recovers_coloured_sheen():
    P, B = 512, 3
    truth = syn.draw_truth(P, B, per_band=True, seed=8)
    N = syn.tilted_normals(P, 0.1, seed=6)
    y = syn.observations(truth, LIGHTS, VIEWS, N, noise=0.01, seed=9)
    r = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, specular="per_band")
    assert r.specular.shape == (P, B)
    assert np.median(_rel(r.specular, truth.specular)) <= 0.03
    assert np.median(_rel(r.roughness, truth.roughness)) <= 0.03
    # the neutral model cannot fit a coloured highlight: its residual is larger
    shared = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N)
    assert np.median(shared.rms) > 1.5 * np.median(r.rms)


def test_refractive_index_can_be_fitted(small):
    _, y, N = small
    P = len(y)
    truth = syn.draw_truth(P, 3, refractive_index=1.8, seed=5)
    y = syn.observations(truth, LIGHTS, VIEWS, N, noise=0.002, seed=7)
    r = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, fit_refractive_index=True)
    assert abs(np.median(r.refractive_index) - 1.8) <= 0.05
    assert np.all(r.refractive_index_std > 0) and np.all(np.isfinite(r.refractive_index_std))
    fixed = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N)  # wrong n = 1.55 fits worse
    assert np.median(fixed.rms) > np.median(r.rms)


def test_chunks_padding_single_compile_and_float64(small):
    truth, y, N = small
    whole = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, chunk_size=512)
    before = fit.fit_chunk._cache_size()
    parts = fit.fit_torrance_sparrow(y[:300], LIGHTS, VIEWS, N[:300], chunk_size=128)
    parts2 = fit.fit_torrance_sparrow(y[:200], LIGHTS, VIEWS, N[:200], chunk_size=128)
    assert fit.fit_chunk._cache_size() == before + 1  # 300 and 200 pixels: one (128-pixel) program
    assert_same_fit(parts, whole, where=slice(0, 300))
    assert_same_fit(parts2, whole, where=slice(0, 200))
    with jax.enable_x64(True):
        r64 = fit.fit_torrance_sparrow(y.astype(np.float64)[:128], LIGHTS, VIEWS, N[:128])
    assert r64.diffuse.dtype == np.float64
    np.testing.assert_allclose(r64.diffuse, whole.diffuse[:128], rtol=2e-3)
    assert np.median(_rel(r64.roughness, whole.roughness[:128])) < 1e-3


def test_memmap_streams_and_per_pixel_directions(small, tmp_path):
    truth, y, N = small
    mm = np.lib.format.open_memmap(tmp_path / "y.npy", "w+", np.float32, y.shape)
    mm[:] = y
    mm.flush()
    ro = np.load(tmp_path / "y.npy", mmap_mode="r")
    Lp = np.broadcast_to(LIGHTS, (len(y), J, 3))
    Vp = np.broadcast_to(VIEWS, (len(y), J, 3))
    a = fit.fit_torrance_sparrow(ro, Lp, Vp, N, chunk_size=128)
    b = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, chunk_size=128)
    assert_same_fit(a, b)
    rows = NpyRows(tmp_path / "y.npy")  # reads chunks with pread: RSS stays one chunk
    assert rows.shape == y.shape and np.array_equal(rows[500:600], y[500:])
    c = fit.fit_torrance_sparrow(rows, LIGHTS, VIEWS, N, chunk_size=128)
    np.testing.assert_array_equal(c.roughness, b.roughness)
    (tmp_path / "bad.npy").write_bytes(b"not an array")
    with pytest.raises(DataError, match="bad.npy.*not a readable .npy file"):
        NpyRows(tmp_path / "bad.npy")


SHARDED = r"""
import numpy as np, jax
from silkjax import fit, synthetic as syn
assert len(jax.devices()) == 4
L, V = syn.configurations(32)
t = syn.draw_truth(1000, 2, seed=1)
N = syn.tilted_normals(1000, 0.1, seed=2)
y = syn.observations(t, L, V, N, seed=3)
a = fit.fit_torrance_sparrow(y, L, V, N, chunk_size=256)
b = fit.fit_torrance_sparrow(y, L, V, N, chunk_size=256, devices=jax.devices()[:1])
assert_same_fit(a, b)
assert (a.result == b.result).mean() >= 0.99
print("ok")
"""


def test_sharded_over_four_host_devices_gives_single_device_answer():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()
    import inspect

    code = inspect.getsource(_rel) + inspect.getsource(assert_same_fit) + SHARDED
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]


def test_bad_input_raises_clear_errors(small):
    _, y, N = small
    with pytest.raises(ValueError, match=r"`lights` must have shape \(32, 3\)"):
        fit.fit_torrance_sparrow(y, LIGHTS[:5], VIEWS, N)
    with pytest.raises(ValueError, match=r"`intensities` must have shape \(P, J, B\)"):
        fit.fit_torrance_sparrow(y[..., 0], LIGHTS, VIEWS, N)
    with pytest.raises(ValueError, match=r"`normals`\[7\] has length 2"):
        N2 = N.copy()
        N2[7] *= 2
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N2)
    with pytest.raises(ValueError, match="`distribution` must be one of"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, distribution="phong")
    with pytest.raises(ValueError, match="`specular` must be"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, specular="coloured")
    with pytest.raises(ValueError, match="`refractive_index` must be > 1"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, refractive_index=0.9)


@pytest.mark.parametrize("fit_n", [False, True])
def test_normal_equations_gradient_is_the_cost_gradient(small, fit_n):
    """The kernel's gradient (shared β, from the residual's linear identities) and Gauss–Newton
    blocks equal autodiff of the cost, with per-band weights that differ (saturation)."""
    import jax.numpy as jnp

    truth, y, N = small
    y = np.asarray(y[:64], np.float32)
    opts = fit.FitOptions(fit_refractive_index=fit_n, roughness_grid=(0.1,))
    data, _ = fit.prepare(
        jnp.asarray(y), LIGHTS.astype(np.float32), VIEWS.astype(np.float32),
        N[:64].astype(np.float32), None, 1.55, np.float32(0.5), np.float32(0.05), "gaussian",
    )  # fmt: skip
    B = y.shape[2]
    assert not np.array_equal(np.asarray(data.w[0]), np.asarray(data.w[1]))  # saturation differs
    rng = np.random.default_rng(0)
    x = [jnp.asarray(np.log(v), jnp.float32) for v in rng.uniform(0.1, 0.6, (B + 2 + fit_n, 64))]
    cost, A, C, Dm, gl, gs = fit._normal_equations(x, data, opts)
    grad = jax.grad(lambda x: 0.5 * jnp.sum(fit._normal_equations(x, data, opts)[0]))(x)
    got = [gl[b][0] for b in range(B)] + list(gs)
    for g, a in zip(got, grad):
        np.testing.assert_allclose(g, a, rtol=2e-3, atol=2e-4 * float(jnp.max(jnp.abs(a))))

    # Gauss–Newton entries against JᵀJ of the residual Jacobian (log-parameter columns)
    def res(x):
        d, beta, mu = jnp.exp(jnp.stack(x[:B])), jnp.exp(x[B]), jnp.exp(x[B + 1])
        D, _ = fit._dist_eval(data.t, mu[:, None], "gaussian")
        s = data.s
        if fit_n:
            s = fit.fresnel(data.clh, 1.0 + jnp.exp(x[B + 2])[:, None]) * data.gf
        return [jnp.sqrt(data.w[b]) * (d[b][:, None] * data.ci + beta[:, None] * s * D - data.y[b]) for b in range(B)]  # fmt: skip

    # pixels are independent: the jvp along one parameter of every pixel is that column of
    # each pixel's Jacobian, (B, P, J)
    unit = lambda k: [jnp.ones_like(v) if i == k else jnp.zeros_like(v) for i, v in enumerate(x)]
    cols = [jnp.stack(jax.jvp(res, (x,), (unit(k),))[1]) for k in range(len(x))]
    shared = [B + i for i in range(len(Dm))]
    for i, ki in enumerate(shared):
        for j, kj in enumerate(shared):
            ref = jnp.sum(cols[ki] * cols[kj], axis=(0, 2))
            np.testing.assert_allclose(Dm[i][j], ref, rtol=2e-3, atol=1e-6 * float(jnp.max(ref)))
    for b in range(B):
        for j, kj in enumerate(shared):
            ref = jnp.sum(cols[b] * cols[kj], axis=(0, 2))
            np.testing.assert_allclose(C[b][0][j], ref, rtol=2e-3, atol=1e-6 * float(jnp.max(jnp.abs(ref))))  # fmt: skip
