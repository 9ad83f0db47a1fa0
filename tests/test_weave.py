"""The synthetic woven silk sample (silkjax.synthetic, DESIGN.md §7)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import photometric, synthetic


@pytest.mark.parametrize("weave, warp_share", [("satin", 0.8), ("twill", 0.75)])
def test_weave_structure(weave, warp_share):
    s = synthetic.woven_sample(160, 160, weave=weave, pitch=8.0, seed=3)
    assert abs((s.thread == 0).mean() - warp_share) < 1e-9  # 20 threads: whole repeats of 4 and 5
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=-1), 1.0, atol=1e-12)
    tilt = np.degrees(np.arccos(s.normals[..., 2]))
    assert 20 < tilt.max() < 40 and np.median(tilt) < 20
    # warp threads run down the image: on a warp cell the normal tilts across it (x), not along
    warp = s.thread == 0
    assert np.abs(s.normals[..., 0][warp]).mean() > 2 * np.abs(s.normals[..., 1][warp]).mean()
    # glossier warp than weft
    assert s.roughness[warp].mean() < s.roughness[~warp].mean()
    assert s.specular[warp].mean() > s.specular[~warp].mean()
    again = synthetic.woven_sample(160, 160, weave=weave, pitch=8.0, seed=3)
    np.testing.assert_array_equal(again.alpha, s.alpha)


def test_weave_errors():
    with pytest.raises(ValueError, match="weave_pattern: `weave` must be one of"):
        synthetic.woven_sample(16, 16, weave="plain")
    with pytest.raises(ValueError, match="not among the CIE 2017 samples"):
        synthetic.woven_sample(16, 16, dye_names=("nope", "nope"))


def test_specular_free_shading_removes_a_neutral_highlight():
    rng = np.random.default_rng(0)
    c = np.array([0.5, 0.12, 0.08])  # a crimson dye
    a = rng.uniform(0.1, 1, (20, 8))
    s = rng.uniform(0, 2, (20, 8))
    y = a[..., None] * c + s[..., None] * np.ones(3)
    shade, chroma = photometric.specular_free(jnp.asarray(y))
    cperp = c - c.mean()
    np.testing.assert_allclose(shade, a * np.linalg.norm(cperp), rtol=1e-5)
    assert np.all((np.asarray(chroma) > 0) & (np.asarray(chroma) < 1))
    _, grey = photometric.specular_free(jnp.ones((3, 8, 3)))
    np.testing.assert_allclose(grey, 0.0, atol=1e-7)


def test_highlight_observed():
    N = np.array([[0.0, 0.0, 1.0], [np.sin(0.6), 0.0, np.cos(0.6)]])
    L = np.array([[np.sin(0.3), 0.0, np.cos(0.3)]])
    V = np.array([[-np.sin(0.3), 0.0, np.cos(0.3)]])  # mirror configuration for N = +z
    seen = synthetic.highlight_observed(N, np.array([0.2, 0.2]), L, V)
    np.testing.assert_array_equal(seen, [True, False])
    seen = synthetic.highlight_observed(
        N, np.array([0.2, 0.2]), L, V, usable=np.zeros((2, 1), bool)
    )
    np.testing.assert_array_equal(seen, [False, False])


# ----------------------------------------------------------------------------------------------
# The anisotropic woven sample (issue 13 item 5)


def _unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def test_anisotropic_sample_fibres_follow_the_threads():
    paper = synthetic.woven_sample(40, 40, seed=4)
    s = synthetic.woven_sample(40, 40, seed=4, reflection="anisotropic")
    assert paper.reflection == "paper" and paper.fibre_angle is None
    # the same cloth: only the reflection differs
    for k in ("thread", "alpha", "normals"):
        np.testing.assert_array_equal(getattr(s, k), getattr(paper, k))
    assert s.reflection == "anisotropic" and s.elongation.shape == (40, 40)
    psi = s.fibre_angle
    assert np.all((psi >= 0) & (psi < np.pi))
    # the fibre direction cos ψ t + sin ψ b of the models' frame is tangent to the surface
    # and along the thread's axis (warp down the image, weft across) projected into that plane
    from silkjax.models._base import tangent_basis

    n = s.normals
    t, b = (np.asarray(x, np.float64) for x in tangent_basis(jnp.asarray(n)))
    f = np.cos(psi)[..., None] * t + np.sin(psi)[..., None] * b
    axis = np.where((s.thread == 0)[..., None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    ap = _unit(axis - np.sum(axis * n, -1, keepdims=True) * n)
    # (the frame in float32, as the models compute it)
    np.testing.assert_allclose(np.sum(f * n, -1), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.sum(f * ap, -1)), 1.0, atol=1e-6)
    warp = s.thread == 0
    assert abs(np.degrees(np.median(psi[warp])) - 90) < 1
    weft_dev = np.abs(np.mod(psi[~warp] + np.pi / 2, np.pi) - np.pi / 2)
    assert np.degrees(np.median(weft_dev)) < 1
    # glossier, narrower, more elongated warp
    assert s.specular[warp].mean() > s.specular[~warp].mean()
    assert s.roughness[warp].mean() < s.roughness[~warp].mean()
    assert s.elongation[warp].mean() > s.elongation[~warp].mean()
    with pytest.raises(ValueError, match="`reflection` must be one of"):
        synthetic.woven_sample(16, 16, reflection="velvet")


def test_anisotropic_sample_renders_as_the_model_evaluates():
    """render_bands of the anisotropic sample equals the model's reflectance (its own
    interface, per pixel), and the sheen is anisotropic: the same half-vector tilt along and
    across a warp fibre gives different values."""
    from silkjax.models import MODELS, make_frame

    s = synthetic.woven_sample(24, 24, seed=1, reflection="anisotropic")
    d = np.random.default_rng(0).uniform(0.1, 0.5, (24, 24, 3))
    L, V = _unit(np.array([0.35, 0.1, 0.93])), _unit(np.array([-0.3, -0.05, 0.95]))
    rho = synthetic.render_bands(s, d, L, V)
    m = MODELS["anisotropic"]
    ij = ([0, 3, 11, 20], [0, 7, 2, 19])
    theta = np.stack([s.roughness[ij], s.elongation[ij], s.fibre_angle[ij]], -1)
    w = np.stack([d[ij], np.repeat(s.specular[ij][:, None], 3, 1)], axis=2)  # (4, B, K)
    one = lambda w_, t_, n_: m.reflectance(w_, t_, make_frame(n_, L[None], V[None]))[0]  # noqa: E731
    ref = jax.jit(jax.vmap(one))(w, theta, s.normals[ij])
    np.testing.assert_allclose(rho[ij], np.asarray(ref), rtol=1e-5, atol=1e-6)
    flat = synthetic.WovenSample(
        thread=np.zeros((1, 1), np.int8), alpha=np.ones((1, 1)), specular=np.full((1, 1), 0.4),
        roughness=np.full((1, 1), 0.08), refractive_index=np.full((1, 1), 1.55),
        normals=np.array([[[0.0, 0.0, 1.0]]]), dyes=s.dyes, elongation=np.full((1, 1), 5.0),
        fibre_angle=np.full((1, 1), np.pi / 2), reflection="anisotropic",
    )  # fmt: skip
    z = np.zeros((1, 1, 3))
    tilt = 0.15  # half vector tilted along x (across the fibre) and along y (along it)
    vals = []
    for h in (np.array([tilt, 0.0, 1.0]), np.array([0.0, tilt, 1.0])):
        h = _unit(h)
        u = _unit(np.cross(h, [0.0, 0.0, 1.0]) + 1e-9)
        Lh, Vh = _unit(h + 0.3 * u), _unit(h - 0.3 * u)
        vals.append(float(synthetic.render_bands(flat, z, Lh, Vh)[0, 0, 0]))
    assert vals[0] > 2 * vals[1], vals  # the lobe is wide across the fibre, narrow along it


def test_anisotropic_capture_writes_the_fibre_truth(tmp_path):
    from silkjax.io.synthetic import SimulationOptions, read_truth, write_synthetic_capture

    o = SimulationOptions(16, 16, views=4, ps_lights=4, reflection="anisotropic", seed=2)
    summary = write_synthetic_capture(tmp_path / "d", o)
    assert summary["reflection"] == "anisotropic"
    assert summary["truth"]["sheen"]["maps"] == "truth/sheen.exr"
    t = read_truth(tmp_path / "d")
    s = synthetic.woven_sample(16, 16, seed=2, reflection="anisotropic")
    assert t["reflection"] == "anisotropic"
    np.testing.assert_allclose(t["fibre_angle"], s.fibre_angle, atol=1e-6)
    np.testing.assert_allclose(t["elongation"], s.elongation, rtol=1e-6)
    np.testing.assert_allclose(t["beta"], s.specular, rtol=1e-6)  # k in truth.exr's beta
    # the perspective projection renders it too (tests/test_perspective_capture.py)
    assert SimulationOptions(16, 16, reflection="anisotropic", projection="perspective").rig == {}
    with pytest.raises(ValueError, match="`reflection` must be one of"):
        SimulationOptions(16, 16, reflection="velvet")
    assert SimulationOptions().reflection == "paper"  # the reproducible default


def test_anisotropic_sample_needs_the_anisotropic_model():
    """Per pixel, 32 views, 1 % noise, every 4th view held out: the paper's model mispredicts
    the anisotropic sheen, the anisotropic model predicts it and recovers the fibre angle
    (the comparison row of benchmarks/bench_woven.py, on 64 pixels)."""
    from silkjax import fit
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene
    from silkjax.pipeline.reflection import held_out_views

    scene = SyntheticScene(SimulationOptions(16, 16, reflection="anisotropic", seed=3))
    s = scene.sample
    J = 32
    L, V = synthetic.configurations(J, seed=3)
    y = np.stack([synthetic.render_bands(s, scene.diffuse, L[j], V[j]) for j in range(J)], 2)
    sel = np.random.default_rng(0).choice(256, 64, replace=False)
    y = y.reshape(256, J, -1)[sel]
    y = (y * (1 + 0.01 * np.random.default_rng(1).standard_normal(y.shape))).astype(np.float32)
    N = s.normals.reshape(256, 3)[sel].astype(np.float32)
    held = held_out_views(J)
    w = np.where(held[None, :, None], 0.0, 1.0).astype(np.float32) * np.ones_like(y)
    err = {}
    for name in ("paper", "anisotropic"):
        r = fit.fit_reflectance(y, L, V, N, model=name, weights=w, chunk_size=64)
        p = fit.predict(r, L[held], V[held], chunk_size=64)
        err[name] = float(np.sqrt(np.mean((np.log1p(p) - np.log1p(y[:, held])) ** 2)))
        if name == "anisotropic":
            assert np.mean(np.asarray(r.converged)) >= 0.95
            psi = np.asarray(r.params["anisotropic"]["fibre_angle"], np.float64)
            d = np.abs(np.mod(psi - s.fibre_angle.reshape(-1)[sel] + np.pi / 2, np.pi) - np.pi / 2)
            assert np.degrees(np.median(d)) <= 3.0, np.degrees(np.median(d))
    # measured: paper 0.04, anisotropic 0.002 (the noise floor)
    assert err["anisotropic"] < 0.25 * err["paper"], err


def test_cli_simulate_anisotropic(tmp_path):
    from silkjax.io.synthetic import read_truth
    from silkjax_cli.main import main

    out = tmp_path / "d"
    args = ["simulate", str(out), "--size", "16", "--views", "4", "--ps-lights", "4"]
    assert main(args + ["--reflection", "anisotropic"]) == 0
    assert read_truth(out)["fibre_angle"].shape == (16, 16)
    assert "anisotropic sheen" in (out / "capture.toml").read_text()
