"""The reflection-model family (silkjax.models): each model's terms (finite, zero behind the
surface, reciprocal, energy <= 1, float64 gradients, batch == single), the one generic fit
(against the paper's fast path and the optimistix reference), synthetic recovery per model,
per-pixel model choice and normal refinement.

Fits share one pixel count (P = 256, J = 32, B = 3) so each model compiles once for the file.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import synthetic as syn
from silkjax.models import MODELS, fit_reflectance, make_frame, predict, simulate
from silkjax.models._solver import natural, refined_normal, terms_at, transformed

NAMES = tuple(MODELS)
PHYSICAL = tuple(n for n, m in MODELS.items() if m.physical)
P, J, B = 256, 32, 3


def _directions(num, seed, lower=-1.0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(lower, 1.0, num)
    a = rng.uniform(0, 2 * np.pi, num)
    s = np.sqrt(1 - z * z)
    return np.stack([s * np.cos(a), s * np.sin(a), z], -1)


def _theta(model, where=0.5):
    """Parameters at a fraction `where` of each grid's span (natural units)."""
    return np.array([p.grid[0] + where * (p.grid[-1] - p.grid[0]) for p in model.params])


@pytest.mark.parametrize("name", NAMES)
def test_terms_finite_and_zero_behind_the_surface(name):
    model = MODELS[name]
    n = np.array([0.0, 0.0, 1.0])
    l = _directions(400, 0)
    v = _directions(400, 1)
    mirror = np.array([[0.3, 0.2, math.sqrt(1 - 0.13)]])
    l = np.concatenate([l, mirror, n[None], [[1.0, 0.0, 0.0]]])  # exact mirror, normal, grazing
    v = np.concatenate([v, mirror * [-1, -1, 1], n[None], [[-1.0, 0.0, 0.0]]])
    for where in (0.0, 0.5, 1.0):
        for lo_hi in (None, "lower", "upper"):
            th = _theta(model, where)
            if lo_hi is not None:  # the ends of the ranges (not only the grid)
                th = np.array([getattr(p, lo_hi) * (1.0001 if lo_hi == "lower" else 0.9999) for p in model.params])  # fmt: skip
            T = np.asarray(model.evaluate(jnp.asarray(th, jnp.float32), make_frame(jnp.asarray(n, jnp.float32), jnp.asarray(l, jnp.float32), jnp.asarray(v, jnp.float32))))  # fmt: skip
            assert np.all(np.isfinite(T)), (name, th)
            assert np.all(T >= 0)
            behind = (l[:, 2] <= 0) | (v[:, 2] <= 0)
            assert np.all(T[behind] == 0.0)
            assert np.any(T[~behind] > 0)


@pytest.mark.parametrize("name", NAMES)
def test_reciprocity(name):
    """f = ρ / cos θi is symmetric in light and view (tilted normal, off-plane directions)."""
    model = MODELS[name]
    with jax.enable_x64(True):
        n = jnp.asarray([0.2, -0.1, 1.0]) / jnp.sqrt(1.05)
        l = jnp.asarray(_directions(200, 2, lower=0.2))
        v = jnp.asarray(_directions(200, 3, lower=0.2))
        th = jnp.asarray(_theta(model, 0.4))
        T1 = model.evaluate(th, make_frame(n, l, v))
        T2 = model.evaluate(th, make_frame(n, v, l))
        ci, cr = l @ n, v @ n
        ok = (ci > 0.05) & (cr > 0.05)
        f1 = np.asarray(T1 / ci[:, None])[ok]
        f2 = np.asarray(T2 / cr[:, None])[ok]
        np.testing.assert_allclose(f1, f2, rtol=1e-9, atol=1e-12)


def _albedo(model, th, theta_i, k):
    """Directional albedo ``∫ f cos θr dω`` of term `k` by midpoint quadrature in
    ``(cos θr, φ)`` (float64)."""
    nu, nphi = 400, 256
    mu = (np.arange(nu) + 0.5) / nu
    phi = (np.arange(nphi) + 0.5) / nphi * 2 * np.pi
    M, Ph = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - M * M)
    v = np.stack([s * np.cos(Ph), s * np.sin(Ph), M], -1).reshape(-1, 3)
    l = np.array([math.sin(theta_i), 0.0, math.cos(theta_i)])
    T = model.evaluate(jnp.asarray(th), make_frame(jnp.asarray([0.0, 0.0, 1.0]), jnp.broadcast_to(jnp.asarray(l), v.shape), jnp.asarray(v)))  # fmt: skip
    rho = np.asarray(T)[:, k]
    f = rho / (math.pi * l[2])
    return float(np.sum(f * v[:, 2]) * (1.0 / nu) * (2 * np.pi / nphi))


@pytest.mark.parametrize("name", PHYSICAL)
def test_energy_at_most_one(name):
    """Each albedo term with weight 1 reflects at most the incident energy (so weights summing to
    <= 1 conserve energy); roughness from moderately sharp (0.1, resolved by the quadrature) to
    the rough end of the range."""
    model = MODELS[name]
    ks = [i for i, t in enumerate(model.terms) if t.name in model.albedo_terms]
    assert ks
    with jax.enable_x64(True):
        lambert_albedo = _albedo(model, _theta(model, 0.5), 0.3, 0)
        assert abs(lambert_albedo - 1.0) < 2e-3  # the quadrature itself
        for rough in (0.1, 0.4, 0.9):
            th = _theta(model, 0.5)
            th[0] = rough
            for ti in (0.0, 0.8, 1.3):
                for k in ks:
                    a = _albedo(model, th, ti, k)
                    assert 0.0 <= a <= 1.0 + 5e-3, (name, rough, ti, model.terms[k].name, a)


@pytest.mark.parametrize("name", NAMES)
def test_float64_gradients_match_finite_differences(name):
    """Terms' derivatives with respect to the transformed parameters and the normal's angles
    (what the solver differentiates) against central differences."""
    from jax.test_util import check_grads

    model = MODELS[name]
    with jax.enable_x64(True):
        n0 = jnp.asarray([0.1, 0.05, 1.0]) / jnp.sqrt(1.0125)
        l = jnp.asarray(_directions(24, 4, lower=0.25))
        v = jnp.asarray(_directions(24, 5, lower=0.25))
        wts = jnp.asarray(np.random.default_rng(6).uniform(0.5, 1.0, len(model.terms)))
        xt = jnp.asarray(transformed(model, _theta(model, 0.37)[None])[0])
        z = jnp.concatenate([xt, jnp.asarray([0.03, -0.02])])
        f = lambda z: jnp.sum(terms_at(model, z, n0, l, v, True) @ wts)
        check_grads(f, (z,), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_batch_equals_single(name):
    if True:
        model = MODELS[name]
        rng = np.random.default_rng(7)
        n = jnp.asarray(syn.tilted_normals(4, 0.3, seed=8), jnp.float32)
        l = jnp.asarray(np.stack([_directions(16, 9 + i, 0.1) for i in range(4)]), jnp.float32)
        v = jnp.asarray(np.stack([_directions(16, 19 + i, 0.1) for i in range(4)]), jnp.float32)
        th = jnp.asarray(
            np.stack([_theta(model, w) for w in rng.uniform(0.1, 0.9, 4)]), jnp.float32
        )
        ev = lambda t, n, l, v: model.evaluate(t, make_frame(n, l, v))
        batch = np.asarray(jax.vmap(ev)(th, n, l, v))
        for i in range(4):
            np.testing.assert_allclose(batch[i], np.asarray(ev(th[i], n[i], l[i], v[i])), rtol=1e-5, atol=1e-7)  # fmt: skip


def test_parameters_state_ranges_and_units():
    for m in MODELS.values():
        assert m.description and m.references
        for p in m.params:
            assert p.lower < p.upper and p.unit and p.description
            assert all(p.lower <= g <= p.upper for g in p.grid)
        for t in m.terms:
            assert t.lower < t.upper and t.unit and t.description
        if m.physical:
            assert set(m.albedo_terms) <= {t.name for t in m.terms}


# ----------------------------------------------------------------------------------------------
# Fits (P = 256 pixels, J = 32 configurations, 3 bands, 1 % noise).


@pytest.fixture(scope="module")
def configs():
    return syn.configurations(J)


def _problem(name, configs, seed=0, normals=None):
    model = MODELS[name]
    L, V = configs
    N = np.tile([0.0, 0.0, 1.0], (P, 1)) if normals is None else normals
    truth, x = simulate.draw(model, P, B, seed=seed)
    y = simulate.observe(model, x, L, V, N, noise=0.01, seed=seed + 1)
    return truth, x, y, L, V, N


def _rel(a, b):
    return float(np.median(np.abs(np.asarray(a) - b) / np.abs(b)))


def _angle_err(a, b):
    return np.abs((a - b + np.pi / 2) % np.pi - np.pi / 2)


@pytest.mark.parametrize("name", NAMES)
def test_synthetic_recovery(name, configs):
    """1 % noise, J = 32: every parameter within 5 % median relative error (the fibre angle
    within 3 degrees), >= 99 % converged."""
    truth, _, y, L, V, N = _problem(name, configs)
    r = fit_reflectance(y, L, V, N, model=name, paper_fast_path=False)
    assert np.mean(r.converged) >= 0.99
    for k, v in truth.items():
        got = r.params[name][k]
        assert np.all(np.isfinite(got)) and np.all(np.isfinite(r.std[name][k]))
        if k == "fibre_angle":
            assert np.degrees(np.median(_angle_err(got, v))) <= 3.0
        else:
            assert _rel(got, v) <= 0.05, (name, k, _rel(got, v))
    # predict reproduces the noise-free observations at the fitted configurations
    clean = simulate.observe(MODELS[name], _problem(name, configs)[1], L, V, N, noise=0.0)
    pred = predict(r, L, V)
    assert pred.shape == (P, J, B)
    assert np.median(np.abs(pred - clean) / np.maximum(clean, 1e-3)) < 0.01


def test_generic_solver_matches_the_papers_fast_path(configs):
    L, V = configs
    truth = syn.draw_truth(P, B, seed=3)
    N = np.tile([0.0, 0.0, 1.0], (P, 1))
    y = syn.observations(truth, L, V, N, noise=0.01, seed=4)
    fast = fit_reflectance(y, L, V, N, model="paper")
    gen = fit_reflectance(y, L, V, N, model="paper", paper_fast_path=False)
    assert fast.converged.mean() == 1.0 and gen.converged.mean() == 1.0
    for k in ("diffuse", "specular", "roughness"):
        a, b = fast.params["paper"][k], gen.params["paper"][k]
        assert np.median(np.abs(a - b) / np.abs(a)) < 1e-3, k
        # pixel by pixel within a tenth of the standard error
        s = np.maximum(fast.std["paper"][k], 1e-6)
        assert np.quantile(np.abs(a - b) / s, 0.99) < 0.1, k


def test_batched_matches_optimistix_reference(configs):
    name = "ggx_fresnel"
    _, _, y, L, V, N = _problem(name, configs, seed=5)
    y, N = y[:32], N[:32]
    a = fit_reflectance(y, L, V, N, model=name, chunk_size=32)
    b = fit_reflectance(y, L, V, N, model=name, chunk_size=32, method="optimistix")
    for k in ("diffuse", "roughness", "specular_f0"):
        np.testing.assert_allclose(a.params[name][k], b.params[name][k], rtol=2e-2, atol=1e-4)


def test_a_pixels_fit_does_not_depend_on_its_batch(configs):
    _, _, y, L, V, N = _problem("ggx", configs, seed=9)
    perm = np.random.default_rng(0).permutation(P)
    a = fit_reflectance(y, L, V, N, model="ggx")
    b = fit_reflectance(y[perm], L, V, N[perm], model="ggx")
    # float32: reduction order may differ with the batch layout (rounding only)
    np.testing.assert_allclose(a.params["ggx"]["roughness"][perm], b.params["ggx"]["roughness"], rtol=2e-4)  # fmt: skip


def test_auto_picks_the_true_model_and_never_a_richer_one_without_data(configs):
    """Half the pixels are single-lobe GGX, half GGX + Charlie sheen: the choice by
    cross-validation picks the true model on >= 90 % of them; with only 6 usable views, or no
    highlight, the simpler model is kept."""
    L, V = configs
    _, _, y1, *_ = _problem("ggx", configs, seed=11)
    _, _, y2, _, _, N = _problem("sheen", configs, seed=12)
    y = np.concatenate([y1[: P // 2], y2[P // 2 :]])
    true = np.array(["ggx"] * (P // 2) + ["sheen"] * (P // 2))
    r = fit_reflectance(y, L, V, N, model=("ggx", "sheen"))
    assert np.mean(r.model == true) >= 0.9
    assert r.chosen("specular").shape == (P, B) and r.chosen("sheen").shape == (P, B)
    assert np.all(r.chosen("sheen")[r.model == "ggx"] == 0)
    # few views: 6 of 32 configurations usable
    w = np.zeros((P, J))
    w[:, ::6] = 1.0
    few = fit_reflectance(y, L, V, N, model=("ggx", "sheen"), weights=w)
    assert np.mean(few.model == "ggx") >= 0.95
    # no highlight: diffuse only
    flat = np.repeat(np.maximum(L[:, 2], 0)[None, :, None], P, 0) * np.linspace(0.1, 0.8, B)
    flat = flat * (1 + 0.01 * np.random.default_rng(1).standard_normal(flat.shape))
    r0 = fit_reflectance(flat.astype(np.float32), L, V, N, model=("ggx", "sheen"))
    assert np.mean(r0.model == "ggx") >= 0.95


@pytest.mark.parametrize("name", ["paper", "ggx"])
def test_refined_normals_are_corrected(name, configs):
    """Given normals perturbed by 10-20 degrees are refined to <= 2 degrees mean error with 32
    views, with roughness and specular weight still within 5 % median error; with the true
    normals given, refining them keeps that recovery within 15 % of the fixed-normal fit."""
    rng = np.random.default_rng(13)
    true_n = syn.tilted_normals(P, 0.3, seed=14)
    truth, x, y, L, V, N = _problem(name, configs, seed=15, normals=true_n)
    tilt = np.radians(rng.uniform(10, 20, P))
    az = rng.uniform(0, 2 * np.pi, P)
    given = np.asarray(refined_normal(jnp.asarray(true_n), jnp.asarray(np.stack([np.tan(tilt) * np.cos(az), np.tan(tilt) * np.sin(az)], -1))))  # fmt: skip
    fixed = fit_reflectance(y, L, V, true_n, model=name, paper_fast_path=False)
    ref = fit_reflectance(y, L, V, given, model=name, refine_normals=True, normal_weight=1e-4)
    err = np.degrees(np.arccos(np.clip(np.sum(ref.normals * true_n, -1), -1, 1)))
    assert np.mean(err) <= 2.0, np.mean(err)
    assert np.mean(ref.converged) >= 0.99
    same = fit_reflectance(y, L, V, true_n, model=name, refine_normals=True, normal_weight=1e-4)
    for k in ("roughness", "specular"):
        assert _rel(ref.params[name][k], truth[k]) <= 0.05
        e_fixed = _rel(fixed.params[name][k], truth[k])
        e_same = _rel(same.params[name][k], truth[k])
        assert e_same <= e_fixed * 1.15 + 0.002, (k, e_same, e_fixed)


def test_bad_input_raises_clear_errors(configs):
    L, V = configs
    y = np.ones((4, J, B), np.float32)
    N = np.tile([0.0, 0.0, 1.0], (4, 1))
    with pytest.raises(ValueError, match="unknown `model` 'nope'"):
        fit_reflectance(y, L, V, N, model="nope")
    with pytest.raises(ValueError, match=r"`intensities` must have shape \(P, J, B\)"):
        fit_reflectance(y[0], L, V, N)
    with pytest.raises(ValueError, match=r"`lights` must have shape \(32, 3\)"):
        fit_reflectance(y, L[:5], V, N)
    with pytest.raises(ValueError, match=r"`normals`\[0\] has length 2"):
        fit_reflectance(y, L, V, 2 * N)
    with pytest.raises(ValueError, match="`loss` must be"):
        fit_reflectance(y, L, V, N, loss="l1")
    with pytest.raises(ValueError, match="`folds` must be within"):
        fit_reflectance(y, L, V, N, model=("ggx", "sheen"), folds=1)
    with pytest.raises(ValueError, match="`select_se` and `select_gain` must be >= 0"):
        fit_reflectance(y, L, V, N, model=("ggx", "sheen"), select_gain=-0.1)
    with pytest.raises(ValueError, match="`normal_weight` must be >= 0"):
        fit_reflectance(y, L, V, N, refine_normals=True, normal_weight=-1.0)


def test_natural_parameters_stay_in_range():
    for m in MODELS.values():
        th = np.asarray(natural(m, jnp.asarray(np.array([[-50.0] * len(m.params), [50.0] * len(m.params)]))))  # fmt: skip
        for i, p in enumerate(m.params):
            if p.transform != "angle":
                assert p.lower <= th[0, i] <= p.upper and p.lower <= th[1, i] <= p.upper


def test_selection_rule_is_float64_and_paired_by_configuration():
    """`_select` (the per-pixel choice from cross-validated errors): float32 errors near the
    float32 maximum, inf and NaN give no overflow warning and no NaN; a richer candidate
    better on every configuration wins, one better only by noise does not; an inactive one is
    never chosen; equal sizes go to the lower error."""
    import warnings

    from silkjax.models._fit import _select

    rng = np.random.default_rng(0)
    Pp, Jj, Bb = 6, 24, 3
    base = rng.uniform(0.5, 1.5, (Pp, 1, Jj, Bb))
    e2 = np.repeat(base, 3, axis=1).astype(np.float32)  # candidates 0 (small), 1, 2 (rich)
    e2[0, 2] *= 0.5  # pixel 0: the rich one is better everywhere
    e2[1, 2] *= 1.0 + 0.3 * rng.standard_normal((Jj, Bb))  # pixel 1: noise only
    e2[1, 2] -= 0.02 * e2[1, 0]  # ... slightly lower on average
    e2[2, 0] = np.finfo(np.float32).max  # pixel 2: the small one blew up; 1 is better than 2
    e2[2, 1, 0, 0], e2[2, 2] = np.inf, 0.5 * e2[2, 2]
    e2[3, 1, :, 0] = np.nan
    e2[4, 2] *= 0.1  # pixel 4: the rich one is best but inactive
    e2[5, 1] *= 0.9  # pixel 5: candidates 1 and 2 have the same size: the lower error wins
    e2[5, 2] *= 0.8
    held = np.ones((Pp, Jj, Bb), bool)
    active = np.ones((Pp, 3), bool)
    active[4, 2] = False
    size = np.array([5, 7, 7])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        choice, score = _select(e2, held, active, size, 1.0)
    assert choice.tolist() == [2, 0, 2, 0, 0, 2]
    assert np.all(~np.isnan(score)) and np.isinf(score[4, 2])
    # a gain below `min_gain` does not count: pixel 5's 0.8x goes back to the simplest, pixel
    # 0's 0.5x stays
    c10, _ = _select(e2, held, active, size, 1.0, min_gain=0.3)
    assert c10.tolist() == [2, 0, 2, 0, 0, 0]
    # nothing scored (all held out observations missing): the simplest, scores inf
    c0, s0 = _select(e2, np.zeros_like(held), active, size, 1.0)
    assert np.all(c0 == 0) and np.all(np.isinf(s0))


def test_ggx_plane_is_ggx_ior_at_e_1_wider_across_the_plane_and_continuous_at_retro():
    """`ggx_plane`: e = 1 is `ggx_ior` (away from retro-reflection); with e > 1 a half vector
    tilted across the plane of incidence reflects more than one tilted as far in it (at the
    same θh and θd); the lobe is continuous as the view approaches the light's direction."""
    plane, ior = MODELS["ggx_plane"], MODELS["ggx_ior"]
    with jax.enable_x64(True):
        n = jnp.asarray([0.0, 0.0, 1.0])
        l, v = jnp.asarray(_directions(64, 11, 0.2)), jnp.asarray(_directions(64, 12, 0.2))
        fr = make_frame(n, l, v)
        a = np.asarray(plane.evaluate(jnp.asarray([0.3, 1.0, 1.7]), fr))
        b = np.asarray(ior.evaluate(jnp.asarray([0.3, 1.7]), fr))
        far = np.linalg.norm(np.asarray(l - v)[:, :2], axis=1) > 0.1
        np.testing.assert_allclose(a[far], b[far], rtol=1e-9)

        def lobe(h):  # light and view mirrored about half vector h, θd = 30°
            h = h / np.linalg.norm(h)
            u = np.cross(h, [0.0, 1.0, 0.0] if abs(h[1]) < 0.9 else [1.0, 0.0, 0.0])
            u /= np.linalg.norm(u)
            w = np.cos(np.pi / 6) * h + np.sin(np.pi / 6) * u
            r = 2 * (w @ h) * h - w
            return w, r

        t = np.tan(np.radians(8))
        w0, r0 = lobe(np.array([t, 0.0, 1.0]))  # h tilted along x, l and v in the x-z plane
        w1, r1 = lobe(np.array([0.0, t, 1.0]))  # h tilted along y, l - v along x: across
        L, V = jnp.asarray(np.stack([w0, w1])), jnp.asarray(np.stack([r0, r1]))
        th = jnp.asarray([0.1, 2.0, 1.5])
        spec = np.asarray(plane.evaluate(th, make_frame(n, L, V)))[:, 1]
        iso = np.asarray(plane.evaluate(th.at[1].set(1.0), make_frame(n, L, V)))[:, 1]
        assert spec[1] > 2.0 * spec[0]
        assert spec[1] / spec[0] > 2.0 * iso[1] / iso[0]
        # retro-reflection: the view closing in on the light gives the value at l = v
        lr = jnp.asarray([[0.5, 0.2, np.sqrt(1 - 0.29)]])
        eps = np.array([1e-1, 1e-2, 1e-3, 1e-5, 0.0])
        vs = np.asarray(lr) + eps[:, None] * np.array([[0.0, 1.0, 0.0]])
        vs /= np.linalg.norm(vs, axis=1, keepdims=True)
        r = np.asarray(plane.evaluate(th, make_frame(n, jnp.repeat(lr, 5, 0), jnp.asarray(vs))))
        assert np.all(np.isfinite(r))
        assert abs(r[-2, 1] - r[-1, 1]) <= 1e-3 * r[-1, 1] + 1e-12


def _goniometer_32():
    """The 32 goniometer-like configurations of ``rgl_textiles.npz``'s ``split == 0`` (as its
    SOURCES.md states them): light at φ = 0, θ ∈ {15, 30, 45, 60}°, view at φ = 180°, θ ∈ {0, 15,
    30, 45, 60}° (20 in the plane of incidence), and light θ ∈ {30, 45, 60}°, view θ ∈ {30, 60}°
    at φ = 180° − t, t ∈ {45, 90}° (12 out of it)."""

    def d(th, ph):
        th, ph = np.radians(th), np.radians(ph)
        return [np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)]

    pairs = [(d(ti, 0), d(tr, 180)) for ti in (15, 30, 45, 60) for tr in (0, 15, 30, 45, 60)]
    pairs += [(d(ti, 0), d(tr, 180 - t)) for t in (45, 90) for ti in (30, 45, 60) for tr in (30, 60)]  # fmt: skip
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def _bench_models():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_models.py"
    spec = importlib.util.spec_from_file_location("bench_models", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_across_plane_rows_and_the_width_gate():
    """`across_plane_rows`: near the mirror direction with the half vector tilted across the
    plane of incidence (φd = 90°) yes; in the plane (φd = 0), beyond 15° from the normal, at the
    exact mirror direction or behind the surface no. The 32 goniometer-like rows have one such
    row (not enough: `width_determined` is False); three more make it True, unless one is
    unused or, given the lobe's roughness, outside the lobe."""
    from silkjax.models.plane import MIN_ACROSS_ROWS, across_plane_rows, width_determined

    cfg = _bench_models().rusinkiewicz_config
    r = np.radians
    cases = [((8, 30, 90), True), ((12, 60, -90), True), ((8, 30, 70), True), ((8, 30, 50), False),
             ((8, 30, 0), False), ((8, 30, 180), False), ((20, 30, 90), False), ((0, 30, 90), False)]  # fmt: skip
    L, V = (np.array(a) for a in zip(*[cfg(r(h), r(d), r(p)) for (h, d, p), _ in cases]))
    got = np.asarray(across_plane_rows(L, V, np.array([0.0, 0.0, 1.0])))
    assert got.tolist() == [want for _, want in cases]
    back = np.asarray(across_plane_rows(L * [1, 1, -1], V, np.array([0.0, 0.0, 1.0])))
    assert not back.any()
    Lg, Vg = _goniometer_32()
    n = np.array([[0.0, 0.0, 1.0]])
    assert int(np.sum(across_plane_rows(Lg, Vg, n[0]))) == 1 < MIN_ACROSS_ROWS
    assert not bool(width_determined(Lg[None], Vg[None], n, np.ones((1, 32), bool))[0])
    extra = [cfg(r(h), r(d), r(90)) for h, d in ((4, 15), (8, 45), (12, 60))]
    L2 = np.concatenate([Lg, [e[0] for e in extra]])[None]
    V2 = np.concatenate([Vg, [e[1] for e in extra]])[None]
    assert bool(width_determined(L2, V2, n, np.ones((1, 35), bool))[0])
    # within the fitted lobe only: tan θh <= 2 α (θh of these four rows: 12.5, 4, 8, 12°)
    assert bool(width_determined(L2, V2, n, np.ones((1, 35), bool), np.array([0.12]))[0])
    assert not bool(width_determined(L2, V2, n, np.ones((1, 35), bool), np.array([0.1]))[0])
    assert not bool(width_determined(L2, V2, n, np.ones((1, 35), bool), np.array([0.03]))[0])
    used = np.ones((1, 35), bool)
    used[0, -1] = False
    assert not bool(width_determined(L2, V2, n, used)[0])


def test_offplane_plan_rows_are_geometric_and_held_out():
    """The ``offplane`` plan of bench_models adds 12 distinct ``split == 1`` rows, each the
    nearest to its target (θh, θd, φd = 90°): on a grid containing the exact targets it finds
    them (up to a rotation about the normal and l ↔ v); `plan_rows("paper32")` is split == 0."""
    bm = _bench_models()
    r = np.radians
    rng = np.random.default_rng(3)
    targets = [bm.rusinkiewicz_config(r(h), r(d), r(90)) for d in bm.OFFPLANE_THETA_D for h in bm.OFFPLANE_THETA_H]  # fmt: skip
    Lg, Vg = _goniometer_32()
    rows_l, rows_v = [*Lg], [*Vg]
    for lt, vt in targets:  # each target turned about the normal, some swapped l <-> v
        a = rng.uniform(0, 2 * np.pi)
        c, s = np.cos(a), np.sin(a)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        lt, vt = (rot @ vt, rot @ lt) if rng.uniform() < 0.5 else (rot @ lt, rot @ vt)
        rows_l.append(lt)
        rows_v.append(vt)
    Lr, Vr = np.array(rows_l), np.array(rows_v)
    noise = [bm.rusinkiewicz_config(*rng.uniform([0.3, 0.2, 0], [1.0, 1.2, 3.0])) for _ in range(40)]  # fmt: skip
    L = np.concatenate([Lr, [a for a, _ in noise]])
    V = np.concatenate([Vr, [b for _, b in noise]])
    split = np.r_[np.zeros(32, np.int8), np.ones(len(L) - 32, np.int8)]
    got = bm.offplane_rows(L, V, split)
    assert got.tolist() == list(range(32, 44))
    np.testing.assert_array_equal(bm.plan_rows(L, V, split, "paper32"), np.arange(32))
    assert len(set(bm.plan_rows(L, V, split, "offplane").tolist())) == 44
    geo = bm.plan_geometry(L, V, got)
    assert all(abs(g["phi_d"] - 90) < 1e-6 for g in geo)


def test_auto_admits_ggx_plane_only_where_the_rows_determine_its_width():
    """With `ggx_plane` among the candidates, a fit on the 32 goniometer-like rows (one row near
    the mirror direction across the plane) chooses and predicts exactly as without it (it is
    inactive; its CV error is finfo.max); on configurations that do see the across-plane width
    it is admitted, and picked on most pixels whose truth is `ggx_plane`."""
    m = MODELS["ggx_plane"]
    _, x = simulate.draw(m, P, B, seed=5)
    N = np.tile([0.0, 0.0, 1.0], (P, 1))
    Lg, Vg = _goniometer_32()
    y = simulate.observe(m, x, Lg, Vg, N, noise=0.01, seed=6)
    a = fit_reflectance(y, Lg, Vg, N, model=("ggx", "sheen"))
    b = fit_reflectance(y, Lg, Vg, N, model=("ggx", "sheen", "ggx_plane"))
    np.testing.assert_array_equal(a.model, b.model)
    np.testing.assert_array_equal(predict(a, Lg, Vg), predict(b, Lg, Vg))
    k = b.candidates.index("ggx_plane")  # candidates are ordered by size
    np.testing.assert_array_equal(a.cv_error, np.delete(b.cv_error, k, axis=1))
    assert np.all(b.cv_error[:, k] == np.finfo(np.float32).max)
    # the 20 in-plane rows and 12 across the plane within the lobes (θh 2-5°, α >= 0.05)
    cfg = _bench_models().rusinkiewicz_config
    r = np.radians
    across = [cfg(r(h), r(d), r(90)) for h in (2, 3.5, 5) for d in (15, 30, 45, 60)]
    L = np.concatenate([Lg[:20], [a for a, _ in across]])
    V = np.concatenate([Vg[:20], [b for _, b in across]])
    y = simulate.observe(m, x, L, V, N, noise=0.01, seed=6)
    c = fit_reflectance(y, L, V, N, model=("ggx", "sheen", "ggx_plane"))
    assert np.all(c.cv_error[:, k] < np.finfo(np.float32).max)
    assert np.mean(c.model == "ggx_plane") >= 0.9
