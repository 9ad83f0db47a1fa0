"""Preprocessing kernels: dark/white/exposure normalisation, saturation masks, registration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import preprocess, synthetic


def test_white_normalisation_gives_reflectance_factors():
    rng = np.random.default_rng(0)
    dark = rng.uniform(0.002, 0.01, (5, 7, 3))
    gain = rng.uniform(10, 40, (5, 7, 3))  # vignetting x filter x illumination, per second
    t_w, t = 0.02, 0.05
    white = dark + t_w * gain * 0.99 * np.cos(0.3)
    level = preprocess.white_level(white, dark, t_w, np.cos(0.3), 0.99)
    rho = rng.uniform(0, 1, (5, 7, 3))
    raw = dark + t * gain * rho
    np.testing.assert_allclose(preprocess.normalise(raw, dark, t, level), rho, rtol=1e-5)
    # a dead white pixel gives 0, never inf/NaN
    level = np.asarray(level).copy()
    level[0, 0, 0] = 0.0
    out = np.asarray(preprocess.normalise(raw, dark, t, level))
    assert out[0, 0, 0] == 0 and np.all(np.isfinite(out))


def test_saturation_mask():
    raw = np.array([0.1, 0.979, 0.98, 1.0, np.nan, np.inf])
    np.testing.assert_array_equal(
        preprocess.saturation_mask(raw, 0.98), [True, True, False, False, False, False]
    )


@pytest.fixture(scope="module")
def texture():
    s = synthetic.woven_sample(96, 128, weave="twill", pitch=6.0)
    img = s.alpha * (1 + 0.5 * s.normals[..., 0])
    # band-limited, as a lens makes it: Gaussian blur, sigma 1.2 px
    k = np.exp(-0.5 * (np.arange(-4, 5) / 1.2) ** 2)
    k /= k.sum()
    img = np.apply_along_axis(lambda r: np.convolve(r, k, "same"), 1, img)
    img = np.apply_along_axis(lambda c: np.convolve(c, k, "same"), 0, img)
    return img.astype(np.float32)


@pytest.mark.parametrize("shift", [(0.0, 0.0), (0.6, -0.4), (-1.3, 2.25), (3.0, 0.5)])
def test_estimate_shift_recovers_sub_pixel_shifts(texture, shift):
    moved = preprocess.translate(texture, jnp.asarray(shift))
    est = np.asarray(preprocess.estimate_shift(texture, moved))
    np.testing.assert_allclose(est, shift, atol=0.05)  # 1/20 px grid


def test_translate_round_trip_and_float64(texture):
    back = preprocess.translate(
        preprocess.translate(texture, jnp.asarray([0.0, 2.0])), jnp.asarray([0.0, -2.0])
    )
    np.testing.assert_allclose(
        np.asarray(back)[:, 3:-3], texture[:, 3:-3], atol=1e-6
    )  # integer shifts are exact
    with jax.enable_x64(True):
        t64 = jnp.asarray(texture, jnp.float64)
        assert preprocess.translate(t64, jnp.asarray([0.5, 0.5])).dtype == jnp.float64
        assert preprocess.estimate_shift(t64, t64).dtype == jnp.float64


def test_estimate_shift_shape_error():
    with pytest.raises(ValueError, match="estimate_shift: expected two"):
        preprocess.estimate_shift(np.zeros((4, 5)), np.zeros((5, 4)))
