"""The synthetic woven silk sample (silkjax.synthetic, DESIGN.md §7)."""

from __future__ import annotations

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
