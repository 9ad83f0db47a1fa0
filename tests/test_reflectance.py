"""Geometry and the Torrance–Sparrow model: golden values, normalisation, finiteness at
back-facing and grazing geometry, float64 finite-difference gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import geometry as geo
from silkjax import reflectance as ts


def _fresnel_snell(theta, n):
    """Independent reference: Fresnel equations through Snell's law."""
    st = np.sin(theta) / n
    ct = np.sqrt(1 - st**2)
    ci = np.cos(theta)
    rs = ((ci - n * ct) / (ci + n * ct)) ** 2
    rp = ((ct - n * ci) / (ct + n * ci)) ** 2
    return 0.5 * (rs + rp)


def test_direction_angles_round_trip_and_half_vector():
    th = np.array([0.0, 0.3, 1.2, 1.5])
    ph = np.array([0.0, -2.0, 1.0, 3.0])
    v = geo.direction(th, ph)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1, atol=1e-6)
    t2, p2 = geo.angles(v)
    np.testing.assert_allclose(t2, th, atol=1e-6)
    np.testing.assert_allclose(p2[1:], ph[1:], atol=1e-6)  # azimuth undefined at the pole
    L, V = geo.direction(0.5, 0.0), geo.direction(0.5, np.pi)
    np.testing.assert_allclose(geo.half_vector(L, V), [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(geo.half_vector(L, -L), [0, 0, 1])  # opposite: defined, finite


def test_fresnel_matches_snell_and_limits():
    th = np.linspace(0, 1.5, 16)
    for n in (1.33, 1.55, 2.0):
        np.testing.assert_allclose(ts.fresnel(np.cos(th), n), _fresnel_snell(th, n), rtol=1e-5)
        assert float(ts.fresnel(1.0, n)) == pytest.approx(((n - 1) / (n + 1)) ** 2, rel=1e-6)
        assert float(ts.fresnel(0.0, n)) == pytest.approx(1.0, rel=1e-6)


def test_distributions():
    assert float(ts.distribution(np.cos(0.2), 0.2)) == pytest.approx(np.exp(-1), rel=1e-5)
    # Beckmann and GGX are normalised: ∫ D(h) (n·h) dω_h = 1 over the hemisphere.
    phi = np.linspace(0, np.pi / 2, 200001)
    for kind in ("beckmann", "ggx"):
        for mu in (0.1, 0.3, 0.7):
            with jax.enable_x64(True):
                D = np.asarray(ts.distribution(jnp.asarray(np.cos(phi)), mu, kind))
            integral = np.trapezoid(D * np.cos(phi) * np.sin(phi) * 2 * np.pi, phi)
            assert integral == pytest.approx(1.0, abs=2e-3), (kind, mu, integral)
    with pytest.raises(ValueError, match="distribution"):
        ts.distribution(0.5, 0.1, "phong")


def _geom(li, lv, normal=(0.0, 0.0, 1.0)):
    return geo.geometry(jnp.asarray(normal), jnp.asarray(li), jnp.asarray(lv))


def test_band_form_golden_and_back_facing():
    # Mirror configuration at 30°: cosθi = cosθr = cos30°, φ = 0 (D = 1), θH = 30°, G = 1.
    L, V = geo.direction(np.radians(30), 0.0), geo.direction(np.radians(30), np.pi)
    g = _geom(L, V)
    rho = ts.band_reflectance(g, jnp.array([0.5, 0.2]), jnp.array([0.3]), 0.1, 1.55)
    spec = 0.3 * _fresnel_snell(np.radians(30), 1.55) / np.cos(np.radians(30))
    c = np.cos(np.radians(30))
    np.testing.assert_allclose(rho, [0.5 * c + spec, 0.2 * c + spec], rtol=1e-5)
    assert float(ts.masking(g)) == pytest.approx(1.0)
    # behind the surface: exactly zero, finite
    for Lb, Vb in ((geo.direction(2.0, 0.0), V), (L, geo.direction(1.8, 0.0))):
        r = ts.band_reflectance(_geom(Lb, Vb), jnp.array([0.5]), jnp.array([0.3]), 0.1)
        assert float(r[0]) == 0.0


def test_grazing_view_is_finite_and_bounded():
    th = np.linspace(1.3, np.pi / 2, 50)
    L = geo.direction(np.radians(40), 0.0)
    V = geo.direction(th, np.pi)
    g = _geom(jnp.broadcast_to(L, V.shape), V)
    for kind in ts.DISTRIBUTIONS:
        r = np.asarray(
            ts.band_reflectance(g, jnp.array([0.4]), jnp.array([1.0]), 0.3, distribution=kind)
        )
        assert np.all(np.isfinite(r)) and np.all(r >= 0) and r.max() < 100


def test_spectral_form_equals_band_form_for_flat_spectra():
    L, V = geo.direction(0.4, 0.3), geo.direction(0.6, 2.9)
    g = _geom(L, V)
    S = jnp.full((61,), 0.6)
    E = jnp.linspace(0.5, 1.0, 61)
    C = ts.spectral_radiance(g, 0.8, S, E, 0.2, 0.15, 1.5)
    rho = ts.band_reflectance(g, jnp.array([0.8 * 0.6]), jnp.array([0.2]), 0.15, 1.5)
    np.testing.assert_allclose(C, rho[0] * E, rtol=1e-5)


@pytest.mark.parametrize("kind", ts.DISTRIBUTIONS)
def test_gradients_match_finite_differences_float64(kind):
    with jax.enable_x64(True):
        L = geo.direction(jnp.array([0.3, 0.7, 1.1]), jnp.array([0.0, 1.0, 2.5]))
        V = geo.direction(jnp.array([0.4, 0.5, 0.9]), jnp.array([3.0, 4.0, 5.0]))
        N = jnp.array([0.1, -0.05, 1.0]) / jnp.linalg.norm(jnp.array([0.1, -0.05, 1.0]))
        g = geo.geometry(N, L, V)

        def f(p):
            return jnp.sum(
                ts.band_reflectance(g, p[0:2], p[2:3], p[3], p[4], distribution=kind) ** 2
            )

        p = jnp.array([0.4, 0.7, 0.5, 0.25, 1.6])
        grad = jax.grad(f)(p)
        eps = 1e-6
        fd = jnp.array([(f(p.at[i].add(eps)) - f(p.at[i].add(-eps))) / (2 * eps) for i in range(5)])
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9)
        assert np.all(np.abs(np.asarray(grad)) > 0)
