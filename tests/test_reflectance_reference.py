"""Independent references for every model term the fit and the renderer share
(:mod:`silkjax.reflectance`): the synthetic observations, the fit and both renderers go through
the same code, so a bug there cancels in every recovery test. Here each term is checked against
something that is *not* silkjax:

- F: the Fresnel equations through Snell's law (and Mitsuba's ``mi.fresnel`` when installed);
- D: hand-derived values at a configuration with rational cosines, for each distribution;
- G (V-cavity): hand-derived values at five configurations off the mirror direction;
- G (Smith): the exact Beckmann Λ with ``erfc`` and the exact GGX Λ (NumPy), and Mitsuba's
  ``MicrofacetDistribution.G`` when installed;
- the full band reflectance and spectral radiance at 13 configurations (12 off-specular, tilted
  normals, grazing, one back-facing) by a short NumPy derivation written here from eq. 1, for
  every distribution; the rendered XYZ by the same derivation integrated with the CMFs;
- the paper's Gaussian + V-cavity default: Mitsuba has neither a Gaussian D nor the V-cavity G,
  so its lobe is compared with Mitsuba per term where Mitsuba has one (F) and with the NumPy
  derivation for D and G; Beckmann/GGX + Smith lobes are compared with Mitsuba's rough-conductor
  BSDF evaluated directly (``k = 0``: the dielectric Fresnel factor).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erfc

from silkjax import datasets, render
from silkjax import geometry as geo
from silkjax import reflectance as ts

# ---------------------------------------------------------------------------------------------
# the independent NumPy derivation (float64, written from DESIGN.md §3 / the paper's eq. 1)


def d_vec(theta_deg: float, phi_deg: float) -> np.ndarray:
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def snell_fresnel(cos_t: float, n: float) -> float:
    """Unpolarised Fresnel reflectance from Snell's law and the s/p amplitudes."""
    ti = math.acos(min(max(cos_t, -1.0), 1.0))
    st = math.sin(ti) / n
    ct = math.sqrt(1 - st * st)
    ci = math.cos(ti)
    rs = ((ci - n * ct) / (ci + n * ct)) ** 2
    rp = ((ct - n * ci) / (ct + n * ci)) ** 2
    return 0.5 * (rs + rp)


def np_D(phi: float, mu: float, kind: str) -> float:
    """Facet distributions as functions of the facet angle φ (radians)."""
    if kind == "gaussian":
        return math.exp(-((phi / mu) ** 2))
    if kind == "beckmann":
        return math.exp(-(math.tan(phi) ** 2) / mu**2) / (math.pi * mu**2 * math.cos(phi) ** 4)
    # GGX (Trowbridge–Reitz) in Walter et al.'s form: α² / (π cos⁴φ (α² + tan²φ)²)
    return mu**2 / (math.pi * math.cos(phi) ** 4 * (mu**2 + math.tan(phi) ** 2) ** 2)


def np_lobe(N, L, V, mu, n, kind):
    """β = 1 specular lobe F D G / cosθr of eq. 1 with the V-cavity G; 0 behind the surface."""
    ci, cr = float(N @ L), float(N @ V)
    if ci <= 0 or cr <= 0:
        return 0.0
    H = (L + V) / np.linalg.norm(L + V)
    phi = math.acos(min(float(N @ H), 1.0))  # facet angle
    cos_h = float(L @ H)  # Fresnel angle θH = ∠(L, H)
    vh = float(V @ H)
    G = min(1.0, 2 * float(N @ H) * cr / vh, 2 * float(N @ H) * ci / vh)
    return snell_fresnel(cos_h, n) * np_D(phi, mu, kind) * G / cr


def np_vcavity(N, L, V) -> float:
    H = (L + V) / np.linalg.norm(L + V)
    nh, vh = float(N @ H), float(V @ H)
    return min(1.0, 2 * nh * float(N @ V) / vh, 2 * nh * float(N @ L) / vh)


# (θl, φl, θv, φv, θn, φn) degrees: light, view, normal. 12 off-specular (6 with G < 1: grazing,
# back-scattering, tilted normals) and one with the light behind a tilted normal.
CONFIGS = [
    (30, 0, 50, 150, 0, 0),
    (45, 0, 60, 200, 10, 30),
    (60, 20, 70, 180, 0, 0),
    (75, 0, 80, 170, 5, 90),
    (80, 0, 78, 30, 0, 0),
    (70, 0, 75, 60, 15, 180),
    (20, 90, 40, 300, 20, 0),
    (85, 45, 60, 225, 0, 0),
    (50, 0, 82, 0, 0, 0),
    (65, 0, 65, 90, 0, 0),
    (72, 10, 88, 200, 0, 0),
    (40, 0, 45, 170, 25, 200),
    (60, 0, 60, 180, -40, 0),  # light behind the tilted surface: exactly 0
]
ROUGH = {"gaussian": 0.4, "beckmann": 0.35, "ggx": 0.3}


def _config_vectors():
    L = np.array([d_vec(c[0], c[1]) for c in CONFIGS])
    V = np.array([d_vec(c[2], c[3]) for c in CONFIGS])
    N = np.array([d_vec(c[4], c[5]) for c in CONFIGS])
    return N, L, V


def _geom(N, L, V, dtype=jnp.float32):
    return geo.geometry(jnp.asarray(N, dtype), jnp.asarray(L, dtype), jnp.asarray(V, dtype))


def test_configurations_exercise_shadowing_and_the_off_specular_lobe():
    """Guards the table itself: it must leave the mirror direction and reach G < 1."""
    N, L, V = _config_vectors()
    G = [np_vcavity(*a) for a in zip(N, L, V)]
    off = [
        np.degrees(math.acos(min(1.0, float(n @ ((l + v) / np.linalg.norm(l + v))))))
        for n, l, v in zip(N, L, V)
    ]
    assert sum(g < 0.99 for g in G[:-1]) >= 5
    assert sum(o > 10 for o in off) >= 10  # facet angle above 10°: off the mirror direction


# ---------------------------------------------------------------------------------------------
# D: hand-derived golden values


def test_distribution_golden_values():
    """L = (60°, 0°), V = (60°, 90°), N = +z: L + V = (√3/2, √3/2, 1), |L + V| = √(5/2), so
    cos φ = N·H = √(2/5), cos²φ = 2/5, tan²φ = 3/2, φ = 0.886077 rad. With μ = 0.5:
    Gaussian e^(−(φ/μ)²) = e^(−3.140531) = 0.0432598; Beckmann e^(−6) / (π · 0.25 · 0.16)
    = 0.0197253; GGX 0.25 / (π (0.4 · (−0.75) + 1)²) = 0.25 / (0.49 π) = 0.1624030."""
    with jax.enable_x64(True):
        g = _geom([0.0, 0.0, 1.0], d_vec(60, 0), d_vec(60, 90), jnp.float64)
        assert float(g.cos_nh) == pytest.approx(math.sqrt(0.4), rel=1e-12)
        want = {"gaussian": 0.0432598, "beckmann": 0.0197253, "ggx": 0.1624030}
        for kind, value in want.items():
            assert float(ts.distribution(g.cos_nh, 0.5, kind)) == pytest.approx(value, rel=2e-6)
    # float32 default: same values to float32 precision
    g32 = _geom([0.0, 0.0, 1.0], d_vec(60, 0), d_vec(60, 90))
    for kind, value in want.items():
        assert float(ts.distribution(g32.cos_nh, 0.5, kind)) == pytest.approx(value, rel=1e-5)


@pytest.mark.parametrize("kind", ts.DISTRIBUTIONS)
def test_distribution_matches_numpy_over_facet_angles(kind):
    phi = np.linspace(0.0, 1.45, 30)
    for mu in (0.1, 0.3, 0.7):
        want = [np_D(p, mu, kind) for p in phi]
        with jax.enable_x64(True):
            got = np.asarray(ts.distribution(jnp.cos(jnp.asarray(phi)), mu, kind))
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-300)


# ---------------------------------------------------------------------------------------------
# G: the V-cavity term off the mirror direction, hand-derived

VCAVITY = [
    # L, V, N, G; the derivations:
    # mirror at 30°: H = N, G = 1
    (d_vec(30, 0), d_vec(30, 180), d_vec(0, 0), 1.0),
    # L = (60°, 0°), V = (60°, 90°): N·H = 1/√2.5, V·H = 1.25/√2.5, N·V = 1/2 -> 2·0.5/1.25 = 0.8
    (d_vec(60, 0), d_vec(60, 90), d_vec(0, 0), 0.8),
    # retro-reflection at 80°: H = L = V, G = 2 cos²80°
    (d_vec(80, 0), d_vec(80, 0), d_vec(0, 0), 2 * math.cos(math.radians(80)) ** 2),
    # light along N, view at 70°: N·H = V·H = cos35°, N·V = cos70° -> G = 2 cos70°
    (d_vec(0, 0), d_vec(70, 0), d_vec(0, 0), 2 * math.cos(math.radians(70))),
    # mirror pair at 70° about +z with N tilted 15° towards L: H = +z, N·H = cos15°,
    # V·H = cos70°, N·V = cos85° -> G = 2 cos15° cos85° / cos70°
    (
        d_vec(70, 0),
        d_vec(70, 180),
        d_vec(15, 0),
        2 * math.cos(math.radians(15)) * math.cos(math.radians(85)) / math.cos(math.radians(70)),
    ),
]


@pytest.mark.parametrize("L, V, N, G", VCAVITY)
def test_v_cavity_golden_values(L, V, N, G):
    g = _geom(N, L, V)
    assert float(ts.masking(g)) == pytest.approx(G, rel=1e-5)
    # the fit's factor F G / cosθr (times D's parameter-free factor): F by Snell, G by hand
    cos_h = float(L @ ((L + V) / np.linalg.norm(L + V)))
    cr = float(N @ V)
    for kind in ts.DISTRIBUTIONS:
        H = (L + V) / np.linalg.norm(L + V)
        factor = 1.0 / float(N @ H) ** 4 if kind == "beckmann" else 1.0
        want = snell_fresnel(cos_h, 1.55) * G / cr * factor
        got = float(ts.specular_geometry(g, 1.55, kind))
        assert got == pytest.approx(want, rel=2e-5), kind


# ---------------------------------------------------------------------------------------------
# G: Smith, against the exact Λ (NumPy) and Mitsuba


def smith_exact(cos_v: float, mu: float, kind: str) -> float:
    """Smith G1 = 1 / (1 + Λ) with the exact Λ of each distribution (Walter et al. 2007)."""
    tan = math.sqrt(max(1 - cos_v * cos_v, 0.0)) / cos_v
    if tan == 0:
        return 1.0
    a = 1.0 / (mu * tan)
    if kind == "beckmann":
        lam = (math.exp(-a * a) / (a * math.sqrt(math.pi)) - erfc(a)) / 2
    else:
        lam = (-1 + math.sqrt(1 + 1 / (a * a))) / 2
    return 1.0 / (1.0 + lam)


@pytest.mark.parametrize("kind, rtol", [("beckmann", 4e-3), ("ggx", 1e-5)])
def test_smith_g1_matches_the_exact_lambda(kind, rtol):
    """Beckmann: ours is Walter et al.'s rational approximation, exact to 0.35 %; GGX is exact."""
    th = np.radians(np.linspace(0, 88, 23))
    for mu in (0.1, 0.3, 0.6):
        want = [smith_exact(math.cos(t), mu, kind) for t in th]
        got = np.asarray(ts.smith_g1(np.cos(th), np.ones_like(th), mu, kind))
        np.testing.assert_allclose(got, want, rtol=rtol)
    # the back of the facet is never seen
    assert float(ts.smith_g1(0.5, -0.1, 0.3, kind)) == 0.0


# ---------------------------------------------------------------------------------------------
# the full band reflectance, spectral radiance and rendered XYZ against the NumPy derivation


@pytest.mark.parametrize("kind", ts.DISTRIBUTIONS)
def test_band_reflectance_matches_independent_derivation(kind):
    N, L, V = _config_vectors()
    mu, n = ROUGH[kind], 1.55
    d = np.array([0.3, 0.12, 0.05])  # three band diffuse values
    beta = 0.8
    lobe = np.array([np_lobe(*a, mu, n, kind) for a in zip(N, L, V)])
    ci, cr = np.einsum("jk,jk->j", N, L), np.einsum("jk,jk->j", N, V)
    want = np.where((ci > 0) & (cr > 0), ci, 0.0)[:, None] * d + beta * lobe[:, None]
    assert want[-1].max() == 0.0 and lobe[:-1].min() > 0
    with jax.enable_x64(True):
        got = np.asarray(
            ts.band_reflectance(
                _geom(N, L, V, jnp.float64),
                jnp.asarray(d),
                jnp.asarray([beta]),
                mu,
                n,
                distribution=kind,
            )
        )
        spec = np.asarray(
            ts.band_reflectance(
                _geom(N, L, V, jnp.float64),
                jnp.zeros(1),
                jnp.asarray([1.0]),
                mu,
                n,
                distribution=kind,
            )
        )[:, 0]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(
        spec, lobe, rtol=1e-9, atol=1e-300
    )  # the lobe alone, even where small
    # float32, the fit's default: same to float32 precision (grazing view at 88° included)
    got32 = np.asarray(
        ts.band_reflectance(
            _geom(N, L, V),
            jnp.asarray(d, jnp.float32),
            jnp.asarray([beta], jnp.float32),
            mu,
            n,
            distribution=kind,
        )
    )
    np.testing.assert_allclose(got32, want, rtol=2e-4, atol=1e-7)
    # a coloured highlight (per-band β) scales the lobe per band
    bb = np.array([0.5, 1.0, 2.0])
    with jax.enable_x64(True):
        col = np.asarray(
            ts.band_reflectance(
                _geom(N, L, V, jnp.float64),
                jnp.zeros(3),
                jnp.asarray(bb),
                mu,
                n,
                distribution=kind,
            )
        )
    np.testing.assert_allclose(col, lobe[:, None] * bb, rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize("kind", ts.DISTRIBUTIONS)
def test_spectral_radiance_and_rendered_xyz_match_independent_derivation(kind):
    """eq. 1 per wavelength, then XYZ = Σ C x̄ȳz̄ / Σ E ȳ, both by NumPy; the renderer's
    `render_xyz` (which the GPU renderer is pinned to) gives the same."""
    N, L, V = _config_vectors()
    mu, n, beta = ROUGH[kind], 1.5, 0.6
    _, cc = datasets.colorchecker()
    S = cc[14]  # a red patch: a coloured diffuse term next to the neutral highlight
    E = datasets.illuminant("A")
    cm = datasets.cmfs()
    for j in range(len(CONFIGS)):
        ci, cr = float(N[j] @ L[j]), float(N[j] @ V[j])
        lit = ci > 0 and cr > 0
        C = (ci * S if lit else 0 * S) * E + beta * np_lobe(N[j], L[j], V[j], mu, n, kind) * E
        xyz = C @ cm / np.sum(E * cm[:, 1])
        with jax.enable_x64(True):
            got = np.asarray(
                ts.spectral_radiance(
                    _geom(N[j], L[j], V[j], jnp.float64),
                    1.0,
                    jnp.asarray(S),
                    jnp.asarray(E),
                    beta,
                    mu,
                    n,
                    distribution=kind,
                )
            )
        np.testing.assert_allclose(got, C, rtol=1e-9, atol=1e-12)
        maps = render.RenderMaps(
            jnp.asarray(S, jnp.float32)[None, None],
            jnp.full((1, 1), beta, jnp.float32),
            jnp.full((1, 1), mu, jnp.float32),
            jnp.full((1, 1), n, jnp.float32),
            jnp.asarray(N[j], jnp.float32)[None, None],
            distribution=kind,
        )
        rx = np.asarray(render.render_xyz(maps, L[j], V[j], E, cm))[0, 0]
        np.testing.assert_allclose(rx, xyz, rtol=2e-4, atol=1e-6)


def test_smith_and_v_cavity_differ_at_grazing_angles():
    """Moved from the Mitsuba module (it needs no Mitsuba): the two shadowing terms differ by
    1.2-2x at grazing angles, and agree near the mirror direction at normal incidence."""

    def lobe(L, V, shadowing):
        g = _geom([0.0, 0.0, 1.0], L, V)
        return float(
            ts.spectral_radiance(
                g,
                0.0,
                jnp.zeros(1),
                jnp.ones(1),
                1.0,
                0.5,
                1.55,
                distribution="beckmann",
                shadowing=shadowing,
            )[0]
        )

    L, V = d_vec(78, 0), d_vec(76, 180)
    smith, vcav = lobe(L, V, "smith"), lobe(L, V, "v-cavity")
    assert 1.2 < max(smith, vcav) / min(smith, vcav) < 2.0
    L, V = d_vec(5, 0), d_vec(5, 180)
    assert lobe(L, V, "smith") == pytest.approx(lobe(L, V, "v-cavity"), rel=0.02)


# ---------------------------------------------------------------------------------------------
# Mitsuba 3, where it has the term (optional: the 'reference' extra)


@pytest.fixture(scope="module")
def mi():
    mitsuba = pytest.importorskip(
        "mitsuba",
        reason="Mitsuba 3 is in the optional 'reference' extra: pip install -e '.[reference]'",
    )
    mitsuba.set_variant("scalar_rgb")
    return mitsuba


def _local(mi, N, v):
    """`v` in the frame of the normal `N` (Mitsuba's BSDFs work in the local frame)."""
    t = np.cross(N, [0.0, 1.0, 0.0] if abs(N[1]) < 0.9 else [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    b = np.cross(N, t)
    return mi.Vector3f(float(v @ t), float(v @ b), float(v @ N))


def test_fresnel_matches_mitsuba(mi):
    for n in (1.33, 1.55, 2.0):
        for c in np.linspace(0.02, 1.0, 12):
            ref = float(mi.fresnel(float(c), n)[0])
            assert float(ts.fresnel(c, n)) == pytest.approx(ref, rel=2e-5, abs=1e-7)


@pytest.mark.parametrize("kind", ["beckmann", "ggx"])
def test_distribution_and_smith_match_mitsuba(mi, kind):
    mtype = mi.MicrofacetType.Beckmann if kind == "beckmann" else mi.MicrofacetType.GGX
    N, L, V = _config_vectors()
    for mu in (0.1, 0.35, 0.7):
        dist = mi.MicrofacetDistribution(mtype, mu, False)
        for j in range(len(CONFIGS) - 1):
            wi, wo = _local(mi, N[j], L[j]), _local(mi, N[j], V[j])
            m = _local(mi, N[j], (L[j] + V[j]) / np.linalg.norm(L[j] + V[j]))
            g = _geom(N[j], L[j], V[j])
            assert float(ts.distribution(g.cos_nh, mu, kind)) == pytest.approx(
                float(dist.eval(m)), rel=2e-4, abs=1e-30
            )
            ours_g = float(
                ts.smith_g1(g.cos_i, g.cos_lh, mu, kind) * ts.smith_g1(g.cos_r, g.cos_lh, mu, kind)
            )
            assert ours_g == pytest.approx(float(dist.G(wi, wo, m)), rel=2e-4, abs=1e-7)


@pytest.mark.parametrize("kind", ["beckmann", "ggx"])
def test_smith_lobe_matches_mitsuba_rough_conductor(mi, kind):
    """Mitsuba's ``roughconductor`` (``eta = n, k = 0``, reflectance s) evaluated directly:
    ``eval = s F D G / (4 cosθi cosθr) · cosθi``, so our ``β F D G / cosθr`` is ``4 β eval / s``."""
    N, L, V = _config_vectors()
    mu, n = 0.3, 1.55
    bsdf = mi.load_dict(
        {"type": "roughconductor", "distribution": kind, "alpha": mu, "eta": n, "k": 0.0}
    )
    for j in range(len(CONFIGS)):
        si = mi.SurfaceInteraction3f()
        si.wi = _local(mi, N[j], V[j])
        si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
        ref = 4 * float(bsdf.eval(mi.BSDFContext(), si, _local(mi, N[j], L[j]))[0])
        got = float(
            ts.spectral_radiance(
                _geom(N[j], L[j], V[j]),
                0.0,
                jnp.zeros(1),
                jnp.ones(1),
                1.0,
                mu,
                n,
                distribution=kind,
                shadowing="smith",
            )[0]
        )
        assert got == pytest.approx(ref, rel=5e-4, abs=1e-7), CONFIGS[j]


def test_paper_default_lobe_per_term_with_mitsuba(mi):
    """The paper's Gaussian + V-cavity lobe: F from Mitsuba, D (Gaussian) and G (V-cavity) from
    the NumPy derivation (Mitsuba has neither); and Beckmann + V-cavity with Mitsuba's F and D."""
    N, L, V = _config_vectors()
    n = 1.55
    for kind, mu in (("gaussian", 0.4), ("beckmann", 0.35)):
        dist = mi.MicrofacetDistribution(mi.MicrofacetType.Beckmann, mu, False)
        for j in range(len(CONFIGS) - 1):
            H = (L[j] + V[j]) / np.linalg.norm(L[j] + V[j])
            F = float(mi.fresnel(float(L[j] @ H), n)[0])
            if kind == "gaussian":
                D = np_D(math.acos(float(N[j] @ H)), mu, kind)
            else:
                D = float(dist.eval(_local(mi, N[j], H)))
            want = F * D * np_vcavity(N[j], L[j], V[j]) / float(N[j] @ V[j])
            got = float(
                ts.band_reflectance(
                    _geom(N[j], L[j], V[j]), jnp.zeros(1), jnp.ones(1), mu, n, distribution=kind
                )[0]
            )
            assert got == pytest.approx(want, rel=5e-4, abs=1e-9), (kind, CONFIGS[j])
