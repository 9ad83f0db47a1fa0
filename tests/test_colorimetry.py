import colour
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import colorimetry, datasets

# Sharma, Wu & Dalal (2005), Table 1: pairs 1, 7, 13, 17, 25, 33 (incl. hue wrap and a zero chroma)
SHARMA = [
    ((50.0, 2.6772, -79.7751), (50.0, 0.0, -82.7485), 2.0425),
    ((50.0, 0.0, 0.0), (50.0, -1.0, 2.0), 2.3669),
    ((50.0, 2.49, -0.001), (50.0, -2.49, 0.0011), 7.2195),
    ((50.0, 2.5, 0.0), (73.0, 25.0, -18.0), 27.1492),
    ((60.2574, -34.0099, 36.2677), (60.4626, -34.1751, 39.4387), 1.2644),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0),
]


@pytest.mark.parametrize("lab1,lab2,expected", SHARMA)
def test_delta_e00_golden(lab1, lab2, expected):
    assert float(colorimetry.delta_e00(jnp.array(lab1), jnp.array(lab2))) == pytest.approx(
        expected, abs=1e-4
    )


def test_delta_e00_matches_colour_science():
    rng = np.random.default_rng(0)
    lab1 = np.column_stack(
        [rng.uniform(0, 100, 2000), rng.uniform(-100, 100, 2000), rng.uniform(-100, 100, 2000)]
    )
    lab2 = lab1 + rng.normal(0, 3, lab1.shape)
    ref = colour.delta_E(lab1, lab2, method="CIE 2000")
    with jax.enable_x64(True):
        ours = np.asarray(colorimetry.delta_e00(jnp.asarray(lab1), jnp.asarray(lab2)))
    np.testing.assert_allclose(ours, ref, atol=1e-4)
    ours32 = np.asarray(
        colorimetry.delta_e00(jnp.asarray(lab1, jnp.float32), jnp.asarray(lab2, jnp.float32))
    )
    np.testing.assert_allclose(
        ours32, ref, atol=5e-3
    )  # float32: a few ulps through the cos/atan chain


def test_xyz_and_lab_match_colour_science():
    _, cc = datasets.colorchecker()
    e = datasets.illuminant("D65")
    cm = datasets.cmfs()
    shape = colour.SpectralShape(400, 700, 5)
    with jax.enable_x64(True):
        ours = np.asarray(colorimetry.spectra_to_xyz(jnp.asarray(cc), e, cm))
        white = colorimetry.white_xyz(jnp.asarray(e), cm)
        lab = np.asarray(colorimetry.xyz_to_lab(ours, white))
    sd_e = colour.SpectralDistribution(dict(zip(colorimetry.WAVELENGTHS, e)))
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    for i in (0, 5, 13, 18, 23):
        sd = colour.SpectralDistribution(dict(zip(colorimetry.WAVELENGTHS, cc[i])))
        ref = colour.sd_to_XYZ(sd, cmfs, sd_e, method="Integration") / 100
        np.testing.assert_allclose(ours[i], ref, rtol=1e-10, atol=1e-12)
        ref_lab = colour.XYZ_to_Lab(ref, colour.XYZ_to_xy(np.asarray(white)))
        np.testing.assert_allclose(lab[i], ref_lab, atol=1e-8)


def test_white_has_y_one_and_batch_equals_single():
    e = datasets.illuminant("A")
    cm = datasets.cmfs()
    w = colorimetry.white_xyz(e, cm)
    assert float(w[1]) == pytest.approx(1.0, abs=1e-6)
    _, cc = datasets.colorchecker()
    batch = colorimetry.spectra_to_xyz(jnp.asarray(cc, jnp.float32).reshape(4, 6, 61), e, cm)
    single = colorimetry.spectra_to_xyz(jnp.asarray(cc[7], jnp.float32), e, cm)
    np.testing.assert_allclose(batch[1, 1], single, rtol=1e-6)


def test_xyz_to_srgb_matches_colour_science():
    xyz = np.array([[0.2, 0.3, 0.4], [0.9505, 1.0, 1.089], [0.05, 0.04, 0.02]])
    ref = colour.XYZ_to_sRGB(xyz)
    ours = np.asarray(colorimetry.xyz_to_srgb(jnp.asarray(xyz, jnp.float32)))
    np.testing.assert_allclose(ours, np.clip(ref, 0, 1), atol=2e-4)


def test_bad_grid_names_function_and_shape():
    with pytest.raises(
        ValueError, match=r"spectra_to_xyz: `spectra` must have 61 .* got shape \(3, 31\)"
    ):
        colorimetry.spectra_to_xyz(jnp.ones((3, 31)), datasets.illuminant("D65"), datasets.cmfs())


def test_unknown_illuminant_lists_names():
    with pytest.raises(ValueError, match="unknown name 'D66'.*D65"):
        datasets.illuminant("D66")
    np.testing.assert_allclose(datasets.illuminant("F2"), datasets.illuminant("FL2"))
