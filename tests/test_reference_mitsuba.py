"""An independent renderer agrees: Mitsuba 3 (``scalar_spectral``) on a flat sample lit by a
directional light. Our Beckmann specular term (with Smith shadowing, as Mitsuba's
``roughconductor`` with ``eta = n, k = 0``) and our diffuse term agree within 1 % in XYZ, grazing
geometry included. Needs the ``reference`` extra (``pip install -e '.[reference]'``; ``./dev
test`` installs it).

Mapping: Mitsuba's microfacet BRDF is ``s F D G / (4 cosθi cosθo)`` with a normalised Beckmann D;
its radiance under irradiance E is ``f E cosθi``. Our eq. 1 term is ``β F D G / cosθr · E`` with
the white diffuser at normal incidence (radiance ``E/π`` in Mitsuba) as the unit: so
``s = 4 β / π``. Mitsuba's diffuse BSDF ``ρ/π`` matches ``α S cosθi`` the same way.
"""

from __future__ import annotations

import numpy as np
import pytest

mi = pytest.importorskip(
    "mitsuba",
    reason="Mitsuba 3 is in the optional 'reference' extra: pip install -e '.[reference]'",
)

import jax.numpy as jnp  # noqa: E402

from silkjax import datasets, render  # noqa: E402

E = datasets.illuminant("D65")
CMFS = datasets.cmfs()


@pytest.fixture(scope="module", autouse=True)
def variant():
    mi.set_variant("scalar_spectral")


def spectrum(v):
    return {
        "type": "regular",
        "wavelength_min": 400.0,
        "wavelength_max": 700.0,
        "values": ", ".join(f"{x:.8g}" for x in v),
    }


def direction(theta, phi):
    t, p = np.radians(theta), np.radians(phi)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def mitsuba_xyz(bsdf, L, V, spp=512):
    up = [0, 0, 1] if abs(V[2]) < 0.99 else [0, 1, 0]
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "direct"},
            "sensor": {
                "type": "orthographic",
                # far enough that no film ray starts below the sample at grazing views
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=(V * 50).tolist(), target=[0, 0, 0], up=up
                ),
                "film": {
                    "type": "hdrfilm",
                    "width": 8,
                    "height": 8,
                    "pixel_format": "xyz",
                    "rfilter": {"type": "box"},
                },
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "emitter": {
                "type": "directional",
                "direction": (-L).tolist(),
                "irradiance": spectrum(E),
            },
            "shape": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f().scale([30, 30, 1]),
                "bsdf": bsdf,
            },
        }
    )
    img = np.array(mi.render(scene))
    return img.reshape(-1, img.shape[-1])[:, :3].mean(axis=0)


@pytest.fixture(scope="module")
def white_y():
    """Mitsuba's Y of the white diffuser at normal incidence: the unit of our XYZ."""
    up = direction(0, 0)
    return mitsuba_xyz({"type": "diffuse", "reflectance": spectrum(np.ones(61))}, up, up)[1]


def ours(spectra, beta, mu, L, V, **kw):
    m = render.RenderMaps(
        jnp.asarray(spectra, jnp.float32)[None, None],
        jnp.full((1, 1), beta, jnp.float32),
        jnp.full((1, 1), mu, jnp.float32),
        jnp.full((1, 1), 1.55, jnp.float32),
        jnp.asarray([[[0.0, 0.0, 1.0]]], jnp.float32),
        **kw,
    )
    return np.asarray(render.render_xyz(m, L, V, E, CMFS))[0, 0]


GEOMETRIES = [
    (30, 0, 20, 180),
    (45, 0, 45, 165),
    (60, 30, 50, 200),
    (75, 0, 78, 180),
    (80, 0, 76, 175),
]


@pytest.mark.parametrize("tl, pl, tv, pv", GEOMETRIES)
def test_diffuse_term_matches_mitsuba(white_y, tl, pl, tv, pv):
    _, cc = datasets.colorchecker()
    L, V = direction(tl, pl), direction(tv, pv)
    for patch in (cc[14], cc[5]):  # red, bluish green
        ref = mitsuba_xyz({"type": "diffuse", "reflectance": spectrum(patch)}, L, V) / white_y
        got = ours(patch, 0.0, 0.3, L, V)
        np.testing.assert_allclose(got, ref, rtol=0.01)


@pytest.mark.parametrize("tl, pl, tv, pv", GEOMETRIES)
@pytest.mark.parametrize("mu", [0.15, 0.5])
def test_beckmann_specular_term_matches_mitsuba(white_y, tl, pl, tv, pv, mu):
    L, V = direction(tl, pl), direction(tv, pv)
    beta = 0.8
    bsdf = {
        "type": "roughconductor",
        "distribution": "beckmann",
        "alpha": mu,
        "eta": 1.55,
        "k": 0.0,
        "specular_reflectance": 4 * beta / np.pi,
    }
    ref = mitsuba_xyz(bsdf, L, V) / white_y
    got = ours(np.zeros(61), beta, mu, L, V, distribution="beckmann", shadowing="smith")
    assert ref[1] > 1e-4  # a visible lobe
    np.testing.assert_allclose(got, ref, rtol=0.01)


# test_smith_and_v_cavity_differ_at_grazing_angles needs no Mitsuba: it is in
# tests/test_reflectance_reference.py, with the per-term Mitsuba comparisons of the paper's default.
