"""Reference values for the spectral metrics (instead of ``rmse(a, a) == 0``): CIEDE2000 between
reflectance spectra against colour-science's spectra -> XYZ -> Lab -> CIEDE2000 chain, RMSE and
GFC against hand values and NumPy, and the calibration's leave-one-out metrics against an
explicit leave-one-out loop (M separate calibrations, each scored by colour-science)."""

from __future__ import annotations

import colour
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import camera, colorimetry, datasets, spectral

SHAPE = colour.SpectralShape(400, 700, 5)


def _random_spectra(rng, n):
    """Smooth random reflectances: three Gaussian bumps on a floor, in (0.02, 0.95)."""
    wl = colorimetry.WAVELENGTHS
    s = np.full((n, 61), 0.05) + rng.uniform(0, 0.2, (n, 1))
    for _ in range(3):
        c = rng.uniform(380, 720, (n, 1))
        w = rng.uniform(20, 80, (n, 1))
        s += rng.uniform(0, 0.5, (n, 1)) * np.exp(-0.5 * ((wl - c) / w) ** 2)
    return np.clip(s, 0.02, 0.95)


def _colour_lab(spectra, ill="D65"):
    E = colour.SpectralDistribution(dict(zip(colorimetry.WAVELENGTHS, datasets.illuminant(ill))))
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(SHAPE)
    white = colour.sd_to_XYZ(colour.sd_ones(SHAPE), cmfs, E, method="Integration") / 100
    xyz = np.array(
        [
            colour.sd_to_XYZ(
                colour.SpectralDistribution(dict(zip(colorimetry.WAVELENGTHS, s))),
                cmfs,
                E,
                method="Integration",
            )
            / 100
            for s in spectra
        ]
    )
    return colour.XYZ_to_Lab(xyz, colour.XYZ_to_xy(white))


_F64 = """
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
from silkjax import datasets, spectral
a, others, out = np.load(sys.argv[1]), np.load(sys.argv[2]), sys.argv[3]
res = {}
for ill in sys.argv[4:]:
    E = jnp.asarray(datasets.illuminant(ill))
    res[ill] = np.stack([np.asarray(spectral.delta_e00(jnp.asarray(a), jnp.asarray(o), E)) for o in others])
np.savez(out, **res)
"""
ILLUMINANTS = ("D65", "A")


def _delta_e00_float64(tmp_path, a, others, illuminants):
    """spectral.delta_e00 in float64 under each illuminant, computed in one fresh process with
    x64 on from the start: {illuminant: (len(others), n)}. Inside this process a
    `jax.enable_x64` block can be handed programs traced in float32 by earlier tests
    (measured: 2e-6 off after a spectral.calibrate, exact before), and clearing JAX's caches
    to avoid that broke later float32 renders (RuntimeProgramInputMismatch)."""
    import subprocess
    import sys

    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "o.npy", np.stack(others))
    out = tmp_path / "de.npz"
    argv = [sys.executable, "-c", _F64, tmp_path / "a.npy", tmp_path / "o.npy", out]
    subprocess.run([*argv, *illuminants], check=True)
    with np.load(out) as f:
        return {ill: f[ill] for ill in illuminants}


@pytest.fixture(scope="module")
def random_pairs(tmp_path_factory):
    """Random spectra a, nearby b, unrelated c, and the float64 delta_e00(a, b | c) under each
    of ILLUMINANTS (one subprocess for both)."""
    rng = np.random.default_rng(11)
    a = _random_spectra(rng, 60)
    b = np.clip(a + rng.normal(0, 0.03, a.shape), 0.0, 1.0)  # nearby spectra
    c = _random_spectra(rng, 60)  # unrelated spectra: large differences
    d = tmp_path_factory.mktemp("de64")
    return a, b, c, _delta_e00_float64(d, a, (b, c), ILLUMINANTS)


@pytest.mark.parametrize("ill", ILLUMINANTS)
def test_spectral_delta_e00_matches_colour_science_on_random_spectra(ill, random_pairs):
    a, b, c, de64 = random_pairs
    E = datasets.illuminant(ill)
    ours64 = de64[ill]
    lab_a = _colour_lab(a, ill)
    for other, ours in zip((b, c), ours64):
        ref = colour.delta_E(lab_a, _colour_lab(other, ill), method="CIE 2000")
        np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)
        ours32 = np.asarray(
            spectral.delta_e00(jnp.asarray(a, jnp.float32), jnp.asarray(other, jnp.float32), E)
        )
        np.testing.assert_allclose(ours32, ref, atol=5e-3)  # float32
        assert ref.min() > 0.05  # every pair differs: no free zeros


def test_rmse_and_gfc_reference_values():
    # hand values: RMS of (1, -1, 1, -1) is 1; of (3, 4) is √12.5; orthogonal spectra GFC 0,
    # proportional ones 1, and (1, 1) against (1, 0) is 1/√2
    assert float(spectral.rmse(jnp.zeros(4), jnp.array([1.0, -1, 1, -1]))) == pytest.approx(1.0)
    assert float(spectral.rmse(jnp.array([3.0, 4.0]), jnp.zeros(2))) == pytest.approx(
        np.sqrt(12.5), rel=1e-6
    )
    assert float(spectral.gfc(jnp.array([1.0, 0]), jnp.array([0.0, 2]))) == pytest.approx(0.0)
    assert float(spectral.gfc(jnp.array([1.0, 1]), jnp.array([1.0, 0]))) == pytest.approx(
        1 / np.sqrt(2), rel=1e-6
    )
    rng = np.random.default_rng(2)
    a, b = _random_spectra(rng, 40), _random_spectra(rng, 40)
    with jax.enable_x64(True):
        r = np.asarray(spectral.rmse(jnp.asarray(a), jnp.asarray(b)))
        g = np.asarray(spectral.gfc(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(r, np.sqrt(((a - b) ** 2).mean(axis=1)), rtol=1e-12)
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    np.testing.assert_allclose(g, cos, rtol=1e-12)


def test_loo_metrics_equal_an_explicit_leave_one_out_loop():
    """`calibrate`'s LOO metrics (computed by one vectorised kernel) equal M separate
    calibrations on M − 1 patches with the chosen N, ridge and degree, each predicting the
    patch it left out; ΔE00 of those predictions by colour-science."""
    q = datasets.camera_sensitivities("nikon5100")
    system = camera.system_matrix(
        q, datasets.illuminant("D65"), jnp.stack([jnp.ones(61), camera.comb_filter()])
    )
    _, cc = datasets.colorchecker()
    with jax.enable_x64(True):
        C = np.asarray(camera.responses(jnp.asarray(cc), jnp.asarray(system, jnp.float64)))
        cal = spectral.calibrate(jnp.asarray(C), jnp.asarray(cc))
        k, lam, deg = cal.n_basis, float(cal.ridge), cal.degree
        preds = []
        for i in range(len(cc)):
            keep = np.arange(len(cc)) != i
            sub = spectral.calibrate(
                jnp.asarray(C[keep]), jnp.asarray(cc[keep]), n_basis=k, ridge=lam, degree=deg
            )
            preds.append(np.asarray(spectral.estimate(sub, jnp.asarray(C[i : i + 1])))[0])
        preds = np.asarray(preds)
        loo_de, loo_rmse, loo_gfc = (
            float(cal.loo_delta_e),
            float(cal.loo_rmse),
            float(cal.loo_gfc),
        )
    de = colour.delta_E(_colour_lab(preds), _colour_lab(cc), method="CIE 2000")
    assert loo_de == pytest.approx(de.mean(), rel=1e-6)
    assert loo_rmse == pytest.approx(np.sqrt(((preds - cc) ** 2).mean(axis=1)).mean(), rel=1e-6)
    cos = (preds * cc).sum(1) / np.linalg.norm(preds, axis=1) / np.linalg.norm(cc, axis=1)
    assert loo_gfc == pytest.approx(cos.mean(), rel=1e-9)
    assert 0.2 < loo_de < 5  # a real held-out error, neither zero nor a failed fit
