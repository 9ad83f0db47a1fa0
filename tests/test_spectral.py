"""Spectral calibration: the issue's accuracy targets, numerics, compile-once, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import camera, datasets, spectral

SHOT = 0.005  # 0.5 % shot noise relative to white (camera.add_noise)
DRAWS = 8  # noise realisations averaged by the noisy-test metrics


@pytest.fixture(scope="module")
def system():
    """Nikon D5100 (NPL curves) under D65, open shot + silkjax's default comb filter."""
    q = datasets.camera_sensitivities("nikon5100")
    filters = jnp.stack([jnp.ones(61), camera.comb_filter()])
    return camera.system_matrix(q, datasets.illuminant("D65"), filters)


@pytest.fixture(scope="module")
def rawtoaces_to_colorchecker(system):
    """Calibrate on the 190 rawtoaces spectra, test on the 24 ColorChecker (N Ohta) patches."""
    _, train = datasets.rawtoaces_training()
    _, cc = datasets.colorchecker()
    keys = jax.random.split(jax.random.PRNGKey(0), DRAWS)
    out = {}
    for bands, A in ((3, system[:3]), (6, system)):
        c_train = camera.responses(train, A)
        cal = spectral.calibrate(
            c_train, train, noise_std=SHOT * jnp.sqrt(jnp.mean(c_train, axis=0))
        )
        clean = camera.responses(cc, A)
        noisy = jax.vmap(lambda k, c=clean: camera.add_noise(k, c, shot=SHOT))(keys)
        est = spectral.estimate(cal, noisy)
        out[bands] = dict(
            cal=cal,
            rmse=float(jnp.mean(spectral.rmse(est, cc))),
            de=float(jnp.mean(spectral.delta_e00(est, cc))),
        )
    return out


def test_six_band_accuracy_on_held_out_colorchecker(rawtoaces_to_colorchecker):
    six = rawtoaces_to_colorchecker[6]
    assert six["de"] <= 0.9, six
    assert six["rmse"] <= 0.025, six


def test_six_band_beats_rgb_by_40_percent(rawtoaces_to_colorchecker):
    three, six = rawtoaces_to_colorchecker[3]["rmse"], rawtoaces_to_colorchecker[6]["rmse"]
    assert six <= 0.6 * three, (three, six)


def test_colorchecker_calibration_generalises_to_cie2017(system):
    _, cc = datasets.colorchecker()
    _, cie = datasets.cie2017_samples()
    cal = spectral.calibrate(camera.responses(cc, system), cc)
    est = spectral.estimate(cal, camera.responses(cie, system))
    assert float(jnp.mean(spectral.delta_e00(est, cie))) <= 1.0


def test_loo_metrics_are_recorded(rawtoaces_to_colorchecker):
    cal = rawtoaces_to_colorchecker[6]["cal"]
    assert 0 < float(cal.loo_rmse) <= float(cal.loo_rmse_noisy)
    assert 0.9 < float(cal.loo_gfc) <= 1.0
    assert float(cal.loo_delta_e) > 0
    assert cal.loo_table.shape[1] == cal.ridge_grid.shape[0]
    assert float(jnp.min(cal.loo_table)) == pytest.approx(float(cal.loo_rmse_noisy), rel=1e-5)


def test_noise_regularisation_helps_on_noisy_data(system):
    """A calibration regularised for the pixel noise does better on noisy pixels than one that
    ignores it (fixed basis size, so only the regularisation differs)."""
    _, train = datasets.rawtoaces_training()
    _, cc = datasets.colorchecker()
    c_train = camera.responses(train, system)
    noise = 0.02 * jnp.sqrt(jnp.mean(c_train, axis=0))
    naive = spectral.calibrate(c_train, train, n_basis=7, ridge=0.0, degree=1)
    aware = spectral.calibrate(c_train, train, n_basis=7, noise_std=noise, degree=1)
    keys = jax.random.split(jax.random.PRNGKey(3), DRAWS)
    noisy = jax.vmap(lambda k: camera.add_noise(k, camera.responses(cc, system), shot=0.02))(keys)
    e_naive = float(jnp.mean(spectral.rmse(spectral.estimate(naive, noisy), cc)))
    e_aware = float(jnp.mean(spectral.rmse(spectral.estimate(aware, noisy), cc)))
    assert e_aware < e_naive


def test_batched_equals_single_and_any_leading_shape(rawtoaces_to_colorchecker, system):
    cal = rawtoaces_to_colorchecker[6]["cal"]
    _, cc = datasets.colorchecker()
    c = camera.responses(jnp.asarray(cc, jnp.float32), system)
    batch = spectral.estimate(cal, c.reshape(4, 6, 6))
    for i in (0, 11, 23):
        np.testing.assert_allclose(
            batch.reshape(24, 61)[i], spectral.estimate(cal, c[i]), rtol=1e-5, atol=1e-6
        )


def test_estimate_compiles_once_per_shape(rawtoaces_to_colorchecker):
    cal = rawtoaces_to_colorchecker[6]["cal"]
    before = spectral.estimate._cache_size()
    for seed in range(4):
        x = jax.random.uniform(jax.random.PRNGKey(seed), (17, 6))
        spectral.estimate(cal, x)
    assert spectral.estimate._cache_size() - before <= 1


def test_float32_and_float64_agree(system):
    _, train = datasets.rawtoaces_training()
    _, cc = datasets.colorchecker()
    c32 = camera.responses(jnp.asarray(train, jnp.float32), system.astype(jnp.float32))
    cal32 = spectral.calibrate(
        c32, jnp.asarray(train, jnp.float32), noise_std=0.003, degree=1, n_basis=7
    )
    est32 = spectral.estimate(cal32, camera.responses(jnp.asarray(cc, jnp.float32), system))
    with jax.enable_x64(True):
        A = jnp.asarray(np.asarray(system), jnp.float64)
        c64 = camera.responses(jnp.asarray(train), A)
        cal64 = spectral.calibrate(c64, jnp.asarray(train), noise_std=0.003, degree=1, n_basis=7)
        est64 = spectral.estimate(cal64, camera.responses(jnp.asarray(cc), A))
        assert est64.dtype == jnp.float64
    assert est32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(est32), np.asarray(est64), atol=2e-3)


def test_wiener_with_known_sensitivities(system):
    _, train = datasets.rawtoaces_training()
    _, cc = datasets.colorchecker()
    mu, K = train.mean(axis=0), np.cov(train.T)
    rm = {}
    for bands, A in ((3, system[:3]), (6, system)):
        est = spectral.wiener(
            camera.responses(cc, A), A, prior_mean=mu, prior_cov=K, noise_std=1e-3
        )
        rm[bands] = float(jnp.mean(spectral.rmse(est, cc)))
    assert rm[6] < 0.8 * rm[3] and rm[6] < 0.04, rm
    # the smoothness prior alone also works, less well
    est = spectral.wiener(
        camera.responses(cc, system),
        system,
        prior_mean=np.full(61, 0.3),
        prior_cov=0.05 * spectral.markov_covariance(0.98),
        noise_std=1e-3,
    )
    assert float(jnp.mean(spectral.rmse(est, cc))) < 0.06


def test_metrics():
    """rmse and gfc against values worked by hand (delta_e00 is checked against colour-science
    in test_metrics_reference)."""
    a = jnp.linspace(0.1, 0.9, 61)
    # differences +0.03 on 20 samples, -0.01 on 41: sqrt((20*9e-4 + 41*1e-4)/61)
    d = jnp.where(jnp.arange(61) < 20, 0.03, -0.01)
    assert float(spectral.rmse(a + d, a)) == pytest.approx(
        ((20 * 9e-4 + 41e-4) / 61) ** 0.5, rel=1e-4
    )
    # per-row over the last axis: a batch (2, 61) gives two values
    assert spectral.rmse(jnp.stack([a, a + 0.02]), a).shape == (2,)
    assert float(spectral.rmse(jnp.stack([a, a + 0.02]), a)[1]) == pytest.approx(0.02, rel=1e-4)
    # gfc is scale-free, 0 for orthogonal spectra, cos of the angle otherwise
    assert float(spectral.gfc(a, 2 * a)) == pytest.approx(1.0, abs=1e-6)
    e0 = jnp.zeros(61).at[:30].set(1.0)
    e1 = jnp.zeros(61).at[30:].set(1.0)
    assert float(spectral.gfc(e0, e1)) == pytest.approx(0.0, abs=1e-7)
    half = jnp.zeros(61).at[15:45].set(1.0)  # overlaps e0 on 15 of its 30 samples
    assert float(spectral.gfc(e0, half)) == pytest.approx(15 / 30, rel=1e-5)
    assert float(spectral.delta_e00(a, a)) == 0.0
    assert float(spectral.delta_e00(a, 0.9 * a)) > 0.5  # a 10 % darker grey ramp is visible


def test_bad_input_errors(rawtoaces_to_colorchecker):
    cal = rawtoaces_to_colorchecker[6]["cal"]
    with pytest.raises(ValueError, match=r"estimate: `responses` must have 6 bands"):
        spectral.estimate(cal, jnp.ones((5, 3)))
    with pytest.raises(
        ValueError, match=r"calibrate: expected `responses` \(M, B\) and `reference` \(M, 61\)"
    ):
        spectral.calibrate(jnp.ones((10, 6)), jnp.ones((9, 61)))
    with pytest.raises(ValueError, match="must be finite"):
        spectral.calibrate(jnp.full((10, 6), jnp.nan), jnp.ones((10, 61)))
    with pytest.raises(ValueError, match="at least 4 chart patches"):
        spectral.calibrate(jnp.ones((3, 6)), jnp.ones((3, 61)))
