import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import camera, datasets
from silkjax.colorimetry import WAVELENGTHS


def _system():
    q = datasets.camera_sensitivities("nikon5100")
    return camera.system_matrix(
        q, datasets.illuminant("D65"), jnp.stack([jnp.ones(61), camera.comb_filter()])
    )


def test_comb_filter_is_periodic_and_bounded():
    lam = jnp.linspace(300, 900, 601)
    t = camera.comb_filter(lam, period=100.0, phase=450.0, sharpness=2.0, t_min=0.05, t_max=0.9)
    assert float(t.min()) >= 0.05 - 1e-6 and float(t.max()) <= 0.9 + 1e-6
    np.testing.assert_allclose(t[:-100], t[100:], atol=1e-5)  # 1 nm steps: period of 100 samples
    assert float(
        camera.comb_filter(jnp.array([450.0]), period=100.0, phase=450.0)[0]
    ) == pytest.approx(0.95)


def test_white_normalised_and_band_order():
    A = _system()
    assert A.shape == (6, 61)
    np.testing.assert_allclose(camera.responses(jnp.ones(61), A), np.ones(6), rtol=1e-6)
    # The open shot's rows are the bare channel curves times the illuminant.
    q = datasets.camera_sensitivities("nikon5100")
    np.testing.assert_allclose(A[1], q[:, 1] * datasets.illuminant("D65"), rtol=1e-6)
    assert camera.band_names() == ("open.R", "open.G", "open.B", "comb.R", "comb.G", "comb.B")


def test_comb_shot_differs_from_open_shot():
    _, cc = datasets.colorchecker()
    r = np.asarray(camera.responses(jnp.asarray(cc, jnp.float32), _system()))
    # The comb shot must carry information the open shot lacks: its responses are not a
    # per-band rescaling of the open ones.
    ratio = r[:, 3:] / r[:, :3]
    assert np.all(np.std(ratio, axis=0) > 0.02)


def test_noise_model_statistics():
    c = jnp.full((200_000, 2), jnp.array([0.04, 0.81]))
    noisy = camera.add_noise(jax.random.PRNGKey(1), c, shot=0.01, read=0.001)
    expected = np.sqrt(0.01**2 * np.array([0.04, 0.81]) + 0.001**2)
    np.testing.assert_allclose(np.std(np.asarray(noisy), axis=0), expected, rtol=0.02)
    np.testing.assert_allclose(np.mean(np.asarray(noisy), axis=0), [0.04, 0.81], atol=1e-4)


def test_all_cameras_load_on_grid():
    for name in datasets.CAMERAS:
        q = datasets.camera_sensitivities(name)
        assert q.shape == (61, 3) and np.all(np.isfinite(q)) and np.allclose(q.max(axis=0), 1.0)
    assert WAVELENGTHS.shape == (61,)


def test_bad_shapes_raise():
    with pytest.raises(
        ValueError, match=r"system_matrix: `sensitivities` must have shape \(61, C\)"
    ):
        camera.system_matrix(jnp.ones((31, 3)), jnp.ones(61))
    with pytest.raises(ValueError, match="responses: expected reflectance"):
        camera.responses(jnp.ones((4, 60)), _system())
