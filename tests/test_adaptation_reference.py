"""Chromatic adaptation and viewing conditions in the renderer against colour-science, on
coloured patches (a neutral grey adapts to the display white under any von Kries transform, so a
grey cannot tell Bradford from CAT02, nor either from an ignored option)."""

from __future__ import annotations

import colour
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import appearance, colorimetry, datasets, render

CMFS = datasets.cmfs()
UP = np.array([0.0, 0.0, 1.0])
SHAPE = colour.SpectralShape(400, 700, 5)
TRANSFORMS = {"bradford": "Bradford", "cat02": "CAT02"}
# ColorChecker patches: red, green, blue, yellow, magenta, cyan, orange (saturated colours,
# where the cone spaces of the two transforms differ most)
PATCHES = [14, 13, 12, 15, 16, 17, 6]


def _patches():
    _, cc = datasets.colorchecker()
    return cc[PATCHES]


def _maps(spectra):
    P = len(spectra)
    return render.RenderMaps(
        jnp.asarray(spectra, jnp.float32)[None],
        jnp.zeros((1, P), jnp.float32),
        jnp.full((1, P), 0.2, jnp.float32),
        jnp.full((1, P), 1.55, jnp.float32),
        jnp.tile(jnp.asarray(UP, jnp.float32), (1, P, 1)),
    )


def _colour_xyz(spectra, ill):
    """Scene XYZ (white diffuser Y = 1) and the scene white, by colour-science."""
    E = colour.SpectralDistribution(dict(zip(colorimetry.WAVELENGTHS, datasets.illuminant(ill))))
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(SHAPE)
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
    white = colour.sd_to_XYZ(colour.sd_ones(SHAPE), cmfs, E, method="Integration") / 100
    return xyz, white


@pytest.mark.parametrize("transform", ["bradford", "cat02"])
def test_adaptation_matrix_matches_colour_science(transform):
    for ill in ("A", "F11", "D50"):
        w = np.asarray(colorimetry.white_xyz(datasets.illuminant(ill), CMFS), np.float64)
        ref = colour.adaptation.matrix_chromatic_adaptation_VonKries(
            w, render.DISPLAY_WHITE, transform=TRANSFORMS[transform]
        )
        ours = np.asarray(
            colorimetry.chromatic_adaptation_matrix(
                jnp.asarray(w, jnp.float32), render.DISPLAY_WHITE, transform=transform
            )
        )
        np.testing.assert_allclose(ours, ref, atol=2e-5)


@pytest.mark.parametrize("ill", ["A", "F11"])
def test_render_adapts_coloured_patches_as_colour_science(ill):
    """Rendered sRGB of saturated patches under a non-D65 illuminant, for each transform, equals
    colour-science's spectra -> XYZ -> von Kries (that transform) to the display white -> sRGB;
    the two transforms differ on these patches by far more than the tolerance."""
    S = _patches()
    xyz, white = _colour_xyz(S, ill)
    srgb = colour.RGB_COLOURSPACES["sRGB"]
    got, want = {}, {}
    for ours_name, theirs_name in TRANSFORMS.items():
        adapted = colour.chromatic_adaptation(
            xyz, white, render.DISPLAY_WHITE, method="Von Kries", transform=theirs_name
        )
        rgb = colour.XYZ_to_RGB(adapted, srgb, chromatic_adaptation_transform=None)
        inside = np.all((rgb > 0.002) & (rgb < 0.998), axis=1)  # in gamut: no clipping
        assert inside.sum() >= 5, rgb
        want[ours_name] = srgb.cctf_encoding(np.clip(rgb, 0, 1))
        got[ours_name] = np.asarray(
            render.render(_maps(S), UP, UP, datasets.illuminant(ill), CMFS, adaptation=ours_name)
        )[0]
        np.testing.assert_allclose(got[ours_name][inside], want[ours_name][inside], atol=5e-4)
    gap = np.abs(want["bradford"] - want["cat02"])[inside].max()
    assert gap > 0.01, gap  # so an ignored option could not pass the 5e-4 tolerance above
    # GPU renderer: the same display transform (basis of one vector: the patch spectra as-is
    # cannot be a basis, so render each patch as the mean of a zero basis)
    from silkjax.viewer import GPURenderer

    for i in np.flatnonzero(inside)[:3]:
        s = S[i]
        g = GPURenderer(
            np.zeros((1, 1, 1)),
            s,
            np.zeros((61, 1)),
            np.zeros((1, 1)),
            np.full((1, 1), 0.2),
            np.full((1, 1), 1.55),
            UP[None, None],
        )
        try:
            for name in TRANSFORMS:
                out = g.render(UP, UP, datasets.illuminant(ill), CMFS, adaptation=name)[0, 0]
                np.testing.assert_allclose(out, want[name][i], atol=1e-3)
        finally:
            g.release()


@pytest.mark.parametrize("model", ["cam16", "ciecam02"])
def test_viewing_conditions_render_as_colour_science(model):
    """A bright gallery (L_A = 1000 cd/m², average) shown in a dim room (20 cd/m², dim): the
    rendered colours are colour-science's forward model under the scene's conditions, then its
    inverse under the display's, then sRGB."""
    S = _patches()
    xyz, white = _colour_xyz(S, "D65")
    scene, display = appearance.Viewing(1000, 20, "average"), appearance.Viewing(20, 20, "dim")
    if model == "cam16":
        fwd, inv, spec, conds = (
            colour.XYZ_to_CAM16,
            colour.CAM16_to_XYZ,
            colour.CAM_Specification_CAM16,
            colour.VIEWING_CONDITIONS_CAM16,
        )
    else:
        fwd, inv, spec, conds = (
            colour.XYZ_to_CIECAM02,
            colour.CIECAM02_to_XYZ,
            colour.CAM_Specification_CIECAM02,
            colour.VIEWING_CONDITIONS_CIECAM02,
        )
    a = fwd(xyz * 100, white * 100, 1000.0, 20.0, conds["Average"])
    back = inv(spec(J=a.J, C=a.C, h=a.h), render.DISPLAY_WHITE * 100, 20.0, 20.0, conds["Dim"])
    rgb = colour.XYZ_to_RGB(
        back / 100, colour.RGB_COLOURSPACES["sRGB"], chromatic_adaptation_transform=None
    )
    want = colour.RGB_COLOURSPACES["sRGB"].cctf_encoding(np.clip(rgb, 0, 1))
    got = np.asarray(
        render.render(
            _maps(S),
            UP,
            UP,
            datasets.illuminant("D65"),
            CMFS,
            viewing=(scene, display),
            appearance_model=model,
        )
    )[0]
    np.testing.assert_allclose(got, want, atol=1e-3)
    plain = np.asarray(render.render(_maps(S), UP, UP, datasets.illuminant("D65"), CMFS))[0]
    assert np.abs(want - plain).max() > 0.02  # the conditions matter at this tolerance
