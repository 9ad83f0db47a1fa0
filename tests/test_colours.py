"""The sample's colours (silkjax.pipeline.colours): clusters, CIELAB per illuminant and colour
inconstancy, against colour-science computed independently."""

import colour
import numpy as np
import pytest

from silkjax import datasets, render
from silkjax.colorimetry import WAVELENGTHS, white_xyz
from silkjax.pipeline import colours

SHAPE = colour.SpectralShape(400, 700, 5)


def _two_dyes(n=(600, 200), noise=0.01, seed=0):
    """Pixels of two measured dyes (CIE 2017 samples, not chart patches) with per-pixel noise."""
    names, R = datasets.cie2017_samples()
    rng = np.random.default_rng(seed)
    a, b = R[10], R[60]
    S = np.concatenate(
        [a + noise * rng.standard_normal((n[0], 61)), b + noise * rng.standard_normal((n[1], 61))]
    )
    return np.clip(S, 0, 1).astype(np.float32), a, b


def _cs_lab(S, illum):
    """CIELAB by colour-science: spectrum -> XYZ (integration on the 5 nm grid) -> Lab."""
    sd = colour.SpectralDistribution(dict(zip(WAVELENGTHS, S)))
    E = colour.SDS_ILLUMINANTS[datasets.ILLUMINANT_ALIASES.get(illum, illum)].copy().align(SHAPE)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(SHAPE)
    xyz = colour.sd_to_XYZ(sd, cmfs, E, method="Integration", shape=SHAPE) / 100
    w = (
        colour.sd_to_XYZ(
            colour.SpectralDistribution(dict(zip(WAVELENGTHS, np.ones(61)))),
            cmfs,
            E,
            method="Integration",
            shape=SHAPE,
        )
        / 100
    )
    return xyz, w


def test_two_dyes_are_found_with_their_fractions_and_colour_science_values():
    S, a, b = _two_dyes()
    valid = np.ones(S.shape[0], bool)
    valid[::50] = False  # a few failed pixels are left out, labelled -1
    out = colours.sample_colours(S, valid)
    assert len(out.clusters) == 2
    assert out.clusters[0].fraction == pytest.approx(588 / 784, abs=0.01)
    assert np.all(out.labels[~valid] == -1) and np.all(out.labels[valid] >= 0)
    # the largest cluster's mean spectrum is dye a's (noise averaged out)
    assert np.max(np.abs(out.clusters[0].mean - a)) < 0.01
    assert np.max(np.abs(out.clusters[1].mean - b)) < 0.01
    for c in out.clusters:
        xyz_ref, w_ref = _cs_lab(c.mean, "D65")
        lab_ref = colour.XYZ_to_Lab(xyz_ref, colour.XYZ_to_xy(w_ref))
        for name in ("D65", "A", "TL84", "LED-B3"):
            xyz, w = _cs_lab(c.mean, name)
            lab = colour.XYZ_to_Lab(xyz, colour.XYZ_to_xy(w))
            np.testing.assert_allclose(c.lab[name], lab, atol=0.05)  # float32 vs float64
            adapted = colour.chromatic_adaptation(
                xyz, w, w_ref, method="Von Kries", transform="CAT02"
            )
            dE = colour.delta_E(
                colour.XYZ_to_Lab(adapted, colour.XYZ_to_xy(w_ref)), lab_ref, "CIE 2000"
            )
            assert c.inconstancy[name] == pytest.approx(float(dE), abs=0.02)
    assert out.clusters[0].inconstancy["D65"] == pytest.approx(0.0, abs=1e-3)
    # a real dye is not colour constant under tungsten light
    assert max(c.inconstancy["A"] for c in out.clusters) > 0.5
    csv = colours.colours_csv(out).splitlines()
    assert len(csv) == 3 and csv[0].startswith("cluster,pixel_fraction,L_D65")
    assert csv[1].split(",")[1] == f"{out.clusters[0].fraction:.4f}"


def test_one_colour_stays_one_cluster_and_no_valid_pixel_is_an_error():
    S, a, _ = _two_dyes(n=(500, 0))
    out = colours.sample_colours(S, np.ones(len(S), bool))
    assert len(out.clusters) == 1
    assert out.clusters[0].fraction == 1.0
    with pytest.raises(ValueError, match="no valid pixel"):
        colours.sample_colours(S, np.zeros(len(S), bool))
    with pytest.raises(ValueError, match=r"\(\.\.\., 61\)"):
        colours.sample_colours(S[:, :60], np.ones(len(S), bool))


def test_kmeans_and_silhouette_on_separated_blobs():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.normal(0, 0.1, (50, 2)), rng.normal(5, 0.1, (30, 2))])
    c, lbl = colours.kmeans(x, 2, seed=0)
    assert sorted(np.bincount(lbl).tolist()) == [30, 50]
    assert colours.silhouette(x, lbl) > 0.9
    # a hand-checked silhouette: two points each in two clusters on a line
    x1 = np.array([[0.0], [1.0], [10.0], [11.0]])
    # point 0: a = 1, b = mean(10, 11) = 10.5 -> s = 1 - 1/10.5
    expect = np.mean([1 - 1 / 10.5, 1 - 1 / 9.5, 1 - 1 / 9.5, 1 - 1 / 10.5])
    assert colours.silhouette(x1, np.array([0, 0, 1, 1])) == pytest.approx(expect)


def test_illuminant_aliases_and_no_adaptation():
    np.testing.assert_array_equal(datasets.illuminant("TL84"), datasets.illuminant("FL11"))
    np.testing.assert_array_equal(datasets.illuminant("LED-3000K"), datasets.illuminant("LED-B2"))
    assert "TL84" in datasets.illuminant_names()
    E = datasets.illuminant("A")
    w = np.asarray(white_xyz(E, datasets.cmfs()))
    adapted = np.asarray(render.to_display(w, w, encode=False))
    kept = np.asarray(render.to_display(w, w, adaptation="none", encode=False))
    np.testing.assert_allclose(
        adapted, 1.0, atol=1e-3
    )  # the lamp's white is the display's (float32)
    # without adaptation tungsten's white stays orange: linear sRGB of XYZ(A) by colour-science
    ref = colour.XYZ_to_RGB(w, "sRGB", apply_cctf_encoding=False)
    np.testing.assert_allclose(kept, ref, atol=2e-3)
    assert kept[0] > kept[1] > kept[2]
