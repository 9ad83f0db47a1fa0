"""The sign of the comb-shot registration, checked against shifts that do not come from
:func:`silkjax.preprocess.translate`: ``scipy.ndimage.shift`` (``out(y) = in(y − s)``), a
Fourier shift (``scipy.ndimage.fourier_shift``), and an image rendered at a known offset. The
synthetic capture's comb shift is checked against SciPy too, so ``--comb-shift dy,dx`` means the
same thing as ``estimate_shift``'s ``(dy, dx)`` and the pipeline's correction undoes it."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from silkjax import preprocess, synthetic


@pytest.fixture(scope="module")
def texture():
    s = synthetic.woven_sample(96, 128, weave="twill", pitch=6.0)
    img = s.alpha * (1 + 0.5 * s.normals[..., 0])
    return ndimage.gaussian_filter(img, 1.2).astype(np.float32)  # band-limited, as a lens


SHIFTS = [(0.6, -0.4), (-1.3, 2.25), (3.0, 0.5), (-2.5, -1.75)]


@pytest.mark.parametrize("shift", SHIFTS)
def test_translate_equals_scipy_shift(texture, shift):
    """Bilinear with clamped edges = SciPy's order-1 shift with nearest-edge extension."""
    ours = np.asarray(preprocess.translate(jnp.asarray(texture), jnp.asarray(shift)))
    ref = ndimage.shift(texture.astype(np.float64), shift, order=1, mode="nearest")
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    # channels last: each channel the same
    rgb = np.stack([texture, 2 * texture, texture**2], axis=-1)
    ours3 = np.asarray(preprocess.translate(jnp.asarray(rgb), jnp.asarray(shift)))
    ref3 = ndimage.shift(rgb.astype(np.float64), (*shift, 0), order=1, mode="nearest")
    np.testing.assert_allclose(ours3, ref3, atol=2e-5)


@pytest.mark.parametrize("shift", SHIFTS)
def test_estimate_shift_recovers_independent_shifts(texture, shift):
    """Images moved by a cubic-spline shift and by an exact Fourier shift (not by `translate`):
    `estimate_shift` returns the shift with its sign, and `translate` by its negative registers."""
    spline = ndimage.shift(texture.astype(np.float64), shift, order=3, mode="nearest")
    est = np.asarray(preprocess.estimate_shift(texture, spline.astype(np.float32)))
    np.testing.assert_allclose(est, shift, atol=0.06)
    fourier = np.real(np.fft.ifft2(ndimage.fourier_shift(np.fft.fft2(texture), shift)))
    est_f = np.asarray(preprocess.estimate_shift(texture, fourier.astype(np.float32)))
    np.testing.assert_allclose(est_f, shift, atol=0.06)
    back = np.asarray(preprocess.translate(jnp.asarray(spline, jnp.float32), jnp.asarray(-est)))
    m = 6  # away from the clamped edges
    inner = (slice(m, -m), slice(m, -m))
    err = np.abs(back - texture)[inner].mean()
    wrong = np.asarray(preprocess.translate(jnp.asarray(spline, jnp.float32), jnp.asarray(est)))
    assert err < 0.3 * np.abs(wrong - texture)[inner].mean(), err


def test_estimate_shift_of_a_rendered_offset():
    """A texture of 16 random sinusoids rendered analytically at an offset (dy, dx). (With
    only low frequencies, below 0.5 rad/px, the Hann window biases the estimate towards 0 by
    about 5 % of the shift; a lens-limited texture has more.)"""
    rng = np.random.default_rng(4)
    k = rng.uniform(-1.5, 1.5, (16, 2))  # radians per pixel: below Nyquist (π)
    ph = rng.uniform(0, 2 * np.pi, 16)
    yy, xx = np.mgrid[0:64, 0:80].astype(np.float64)

    def render(dy, dx):  # the texture moved by (dy, dx): f(y - dy, x - dx)
        arg = k[:, 0, None, None] * (yy - dy) + k[:, 1, None, None] * (xx - dx) + ph[:, None, None]
        return np.cos(arg).sum(axis=0)

    a = render(0.0, 0.0)
    for dy, dx in [(1.35, -0.8), (-2.0, 2.6)]:
        est = np.asarray(preprocess.estimate_shift(a, render(dy, dx)))
        np.testing.assert_allclose(est, [dy, dx], atol=0.06)


def test_synthetic_comb_shift_moves_the_comb_frame_as_scipy_does():
    """``SimulationOptions(comb_shift=(dy, dx))`` moves the comb shot's signal by (dy, dx) in
    SciPy's convention (checked on a noise-free scene against SciPy's shift of the unshifted
    frame), and `estimate_shift(open, comb)` reports (dy, dx)."""
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene

    shift = (1.4, -0.7)
    kw = dict(views=4, noise=0.0, read_noise=0.0)
    plain = SyntheticScene(SimulationOptions(48, 64, **kw))
    moved = SyntheticScene(SimulationOptions(48, 64, comb_shift=shift, **kw))
    L, V = np.array([0.3, 0.1, 0.95]), np.array([-0.2, 0.0, 0.98])
    L, V = L / np.linalg.norm(L), V / np.linalg.norm(V)
    dark = plain.dark_level(plain.exposure["comb"])
    a = plain.frame("sample", "comb", L, V, "k") - dark
    b = moved.frame("sample", "comb", L, V, "k") - dark
    ref = ndimage.shift(a, (*shift, 0), order=1, mode="nearest")
    inner = (slice(4, -4), slice(4, -4))
    np.testing.assert_allclose(b[inner], ref[inner], atol=1e-4)  # 16-bit-free raw floats
    # the open shot is not moved; the measured comb-vs-open shift has the simulated sign
    o = moved.frame("sample", "open", L, V, "k")
    np.testing.assert_allclose(o, plain.frame("sample", "open", L, V, "k"))
    est = np.asarray(preprocess.estimate_shift(o.mean(axis=2), b.mean(axis=2)))
    np.testing.assert_allclose(est, shift, atol=0.1)


def test_pipeline_align_undoes_an_independent_comb_shift(
    synthetic_capture, synthetic_fit, tmp_path, no_figure_drawing
):
    """End to end: the shared synthetic capture with its comb sample frames moved by SciPy (not
    by `translate`) by (dy, dx) = (1.5, −1.0) px. `fit_capture` reports that offset with its
    sign, and with ``align=True`` its maps come back to the unshifted capture's; a correction
    of the wrong sign would double the misregistration instead (worse than not aligning)."""
    import csv
    import shutil

    from silkjax.io.images import read_image, write_image
    from silkjax.io.maps import read_maps
    from silkjax.pipeline import FitSettings, fit_capture

    shift = (1.5, -1.0)
    d = tmp_path / "shifted"
    shutil.copytree(synthetic_capture, d)
    with open(d / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    moved = 0
    for r in rows:
        if r["kind"] == "sample" and r["shot"] == "comb":
            raw = read_image(d / r["file"])
            out = ndimage.shift(raw.astype(np.float64), (*shift, 0), order=1, mode="nearest")
            write_image(d / r["file"], np.clip(out, 0, 1), bits=16, force=True)
            moved += 1
    assert moved >= 8
    fits, summary = {}, {}
    for align in (True, False):
        out = tmp_path / f"fit_{align}"
        # tile rows as synthetic_fit's: the same compiled program
        summary[align] = fit_capture(d, out, FitSettings(tile_rows=16, align=align))
        fits[align] = read_maps(out)
    np.testing.assert_allclose(summary[True]["registration"]["median_shift_px"], shift, atol=0.1)

    def spectra(m):
        return m["mean"] + m["coefficients"] @ m["basis"].T

    ref = spectra(read_maps(synthetic_fit[0]))
    inner = (slice(4, -4), slice(4, -4))
    err = {a: np.sqrt(((spectra(m) - ref)[inner] ** 2).mean()) for a, m in fits.items()}
    assert err[True] < 0.5 * err[False], err
