"""Independent references for the terms of every model in :mod:`silkjax.models` (the family of
issue 13): each model's ``evaluate`` at the 13 configurations of
``test_reflectance_reference.py`` (12 off-specular with tilted normals and grazing angles, one
back-facing) against a NumPy derivation written here from each model's published formula —
in angle/slope forms that differ from the code's cosine forms where one exists — and against
Mitsuba 3's rough-conductor BSDF (isotropic and anisotropic GGX, Beckmann) when it is installed.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erfc
from test_reflectance_reference import CONFIGS, _config_vectors, np_vcavity, snell_fresnel

from silkjax.models import MODELS, make_frame

N_IOR = 1.55


def _h(L, V):
    return (L + V) / np.linalg.norm(L + V)


def _tb(N):
    """The models' reference tangent: the x axis projected into the tangent plane."""
    ref = np.array([1.0, 0, 0]) if abs(N[0]) < 0.9 else np.array([0, 1.0, 0])
    t = ref - (ref @ N) * N
    t /= np.linalg.norm(t)
    return t, np.cross(N, t)


def ggx_d_slope(theta_h, ax, ay=None, phi_h=0.0):
    """GGX in Walter/Heitz slope form: 1/(π αx αy cos⁴θ (1 + tan²θ (cos²φ/αx² + sin²φ/αy²))²)."""
    ay = ax if ay is None else ay
    t2 = math.tan(theta_h) ** 2
    k = math.cos(phi_h) ** 2 / ax**2 + math.sin(phi_h) ** 2 / ay**2
    return 1.0 / (math.pi * ax * ay * math.cos(theta_h) ** 4 * (1 + t2 * k) ** 2)


def beckmann_d_slope(theta_h, a):
    return math.exp(-(math.tan(theta_h) ** 2) / a**2) / (math.pi * a**2 * math.cos(theta_h) ** 4)


def smith_g1_exact(theta, a, kind, phi=0.0, ay=None):
    """1/(1 + Λ) with the exact Λ; anisotropic GGX through the projected roughness."""
    if theta <= 0:
        return 1.0
    if ay is not None:
        a = math.sqrt(math.cos(phi) ** 2 * a**2 + math.sin(phi) ** 2 * ay**2)
    nu = 1.0 / (a * math.tan(theta))
    if kind == "beckmann":
        lam = (math.exp(-nu * nu) / (nu * math.sqrt(math.pi)) - erfc(nu)) / 2
    else:
        lam = (-1 + math.sqrt(1 + 1 / (nu * nu))) / 2
    return 1 / (1 + lam)


def _angles(N, t, b, w):
    """Polar angle and azimuth of `w` in the frame (t, b, N)."""
    return math.acos(min(1.0, float(w @ N))), math.atan2(float(w @ b), float(w @ t))


def reference_terms(name, theta, N, L, V):
    """The model's terms (J=1) by the NumPy derivation."""
    ci, cr = float(N @ L), float(N @ V)
    if ci <= 0 or cr <= 0:
        return None  # all terms 0
    H = _h(L, V)
    th_h = math.acos(min(1.0, float(N @ H)))
    th_i, th_r = math.acos(ci), math.acos(cr)
    cos_d = float(L @ H)
    F = snell_fresnel(cos_d, N_IOR)

    def ggx_lobe(a, n=N_IOR, fres=True):
        g = smith_g1_exact(th_i, a, "ggx") * smith_g1_exact(th_r, a, "ggx")
        Fv = snell_fresnel(cos_d, n) if fres else 1.0
        return math.pi * Fv * ggx_d_slope(th_h, a) * g / (4 * cr)

    if name in ("paper", "paper_per_band"):
        mu = theta[0]
        return [ci, F * math.exp(-((th_h / mu) ** 2)) * np_vcavity(N, L, V) / cr]
    if name == "beckmann":
        a = theta[0]
        g = smith_g1_exact(th_i, a, "beckmann") * smith_g1_exact(th_r, a, "beckmann")
        return [ci, math.pi * F * beckmann_d_slope(th_h, a) * g / (4 * cr)]
    if name == "ggx":
        return [ci, ggx_lobe(theta[0])]
    if name == "ggx_ior":
        return [ci, ggx_lobe(theta[0], theta[1])]
    if name == "gtr":
        a, gam = theta
        # D ∝ (α² cos²θ + sin²θ)^−γ, normalised numerically: ∫ D cosθ dω = 1
        x = np.linspace(0, math.pi / 2, 200001)
        shape = lambda th: (a * a * np.cos(th) ** 2 + np.sin(th) ** 2) ** -gam  # noqa: E731
        norm = np.trapezoid(shape(x) * np.cos(x) * np.sin(x) * 2 * math.pi, x)
        D = float(shape(th_h)) / norm
        g = smith_g1_exact(th_i, a, "ggx") * smith_g1_exact(th_r, a, "ggx")
        return [ci, math.pi * F * D * g / (4 * cr)]
    if name == "ggx_fresnel":
        a, p = theta
        lobe = ggx_lobe(a, fres=False)
        s = (1 - cos_d) ** p
        return [ci, (1 - s) * lobe, s * lobe]
    if name == "ggx2":
        a, r = theta
        return [ci, ggx_lobe(a), ggx_lobe(a * r)]
    if name == "sheen":
        a, r = theta
        D = (2 + 1 / r) * math.sin(th_h) ** (1 / r) / (2 * math.pi)
        vis = 1 / (4 * (ci + cr - ci * cr))
        return [ci, ggx_lobe(a), math.pi * D * vis * ci]
    if name == "anisotropic":
        a, e, psi = theta
        t, b = _tb(N)
        tf, bf = math.cos(psi) * t + math.sin(psi) * b, math.cos(psi) * b - math.sin(psi) * t
        _, ph_h = _angles(N, tf, bf, H)
        _, ph_i = _angles(N, tf, bf, L)
        _, ph_r = _angles(N, tf, bf, V)
        D = ggx_d_slope(th_h, a, a * e, ph_h)
        g = smith_g1_exact(th_i, a, "ggx", ph_i, a * e) * smith_g1_exact(
            th_r, a, "ggx", ph_r, a * e
        )
        return [ci, math.pi * F * D * g / (4 * cr)]
    if name == "ggx_plane":
        # anisotropic GGX in the frame of the plane of incidence: x along the tangential part of
        # L - V (width 1/sqrt(A)), y across it (1/sqrt(B)); A, B blend to the isotropic width
        # α sqrt(e) as |d|² -> 0 (weight q / (q + 1e-4))
        a, e, n = theta
        d = (L - V) - float((L - V) @ N) * N
        q = float(d @ d)
        s = q / (q + 1e-4)
        A = s / a**2 + (1 - s) / (a * a * e)
        B = s / (a * e) ** 2 + (1 - s) / (a * a * e)
        ax, ay = 1 / math.sqrt(A), 1 / math.sqrt(B)
        tx = d / math.sqrt(q)
        ty = np.cross(N, tx)
        _, ph_h = _angles(N, tx, ty, H)
        _, ph_i = _angles(N, tx, ty, L)
        _, ph_r = _angles(N, tx, ty, V)
        D = ggx_d_slope(th_h, ax, ay, ph_h)
        g = smith_g1_exact(th_i, ax, "ggx", ph_i, ay) * smith_g1_exact(th_r, ax, "ggx", ph_r, ay)
        return [ci, math.pi * snell_fresnel(cos_d, n) * D * g / (4 * cr)]
    raise KeyError(name)


THETAS = {
    "paper": (0.4,),
    "paper_per_band": (0.3,),
    "beckmann": (0.35,),
    "ggx": (0.3,),
    "ggx_ior": (0.25, 1.8),
    "gtr": (0.3, 3.0),
    "ggx_fresnel": (0.3, 4.0),
    "ggx2": (0.15, 4.0),
    "sheen": (0.3, 0.5),
    "anisotropic": (0.12, 4.0, 0.7),
    "ggx_plane": (0.2, 1.7, 1.8),
}
RTOL = {"beckmann": 8e-3}  # Walter et al.'s rational Smith G1 (0.35 % each, G2 twice) vs erfc


def test_every_model_has_a_reference():
    assert set(MODELS) == set(THETAS), "add the new model's formula to reference_terms"


@pytest.mark.parametrize("name", sorted(THETAS))
def test_model_terms_match_independent_derivation(name):
    model = MODELS[name]
    N, L, V = _config_vectors()
    theta = THETAS[name]
    with jax.enable_x64(True):
        got = [
            np.asarray(
                model.evaluate(
                    jnp.asarray(theta, jnp.float64),
                    make_frame(
                        jnp.asarray(N[j]), jnp.asarray(L[j : j + 1]), jnp.asarray(V[j : j + 1])
                    ),
                )
            )[0]
            for j in range(len(CONFIGS))
        ]
    K = len(model.terms)
    specular_seen = 0
    for j, g in enumerate(got):
        want = reference_terms(name, theta, N[j], L[j], V[j])
        if want is None:
            np.testing.assert_array_equal(g, np.zeros(K), err_msg=f"{name} {CONFIGS[j]}")
            continue
        assert len(want) == K
        np.testing.assert_allclose(
            g, want, rtol=RTOL.get(name, 1e-6), atol=1e-12, err_msg=f"{name} {CONFIGS[j]}"
        )
        specular_seen += max(want[1:]) > 1e-3
    assert specular_seen >= 6, specular_seen  # the lobes are visible, not just their tails


@pytest.fixture(scope="module")
def mi():
    mitsuba = pytest.importorskip(
        "mitsuba",
        reason="Mitsuba 3 is in the optional 'reference' extra: pip install -e '.[reference]'",
    )
    mitsuba.set_variant("scalar_rgb")
    return mitsuba


@pytest.mark.parametrize("name", ["beckmann", "ggx", "ggx_ior", "anisotropic"])
def test_microfacet_models_match_mitsuba(mi, name):
    """ρ = π f cos θi; Mitsuba's ``eval`` returns f cos θo with ``wo`` the light: ρ = π eval."""
    model = MODELS[name]
    theta = THETAS[name]
    N, L, V = _config_vectors()
    a = theta[0]
    d = {"type": "roughconductor", "eta": N_IOR, "k": 0.0}
    if name == "beckmann":
        d |= {"distribution": "beckmann", "alpha": a}
    elif name == "ggx":
        d |= {"distribution": "ggx", "alpha": a}
    elif name == "ggx_ior":
        d |= {"distribution": "ggx", "alpha": a, "eta": theta[1]}
    else:
        d |= {"distribution": "ggx", "alpha_u": a, "alpha_v": a * theta[1]}
    bsdf = mi.load_dict(d)
    for j in range(len(CONFIGS) - 1):
        t, b = _tb(N[j])
        if name == "anisotropic":
            psi = theta[2]
            t, b = math.cos(psi) * t + math.sin(psi) * b, math.cos(psi) * b - math.sin(psi) * t

        def loc(w, t=t, b=b, n=N[j]):
            return mi.Vector3f(float(w @ t), float(w @ b), float(w @ n))

        si = mi.SurfaceInteraction3f()
        si.wi = loc(V[j])
        si.sh_frame = mi.Frame3f(mi.Vector3f(0.0, 0.0, 1.0))
        ref = math.pi * float(bsdf.eval(mi.BSDFContext(), si, loc(L[j]))[0])
        got = float(
            model.evaluate(
                jnp.asarray(theta, jnp.float32),
                make_frame(
                    jnp.asarray(N[j], jnp.float32),
                    jnp.asarray(L[j : j + 1], jnp.float32),
                    jnp.asarray(V[j : j + 1], jnp.float32),
                ),
            )[0, 1]
        )
        assert got == pytest.approx(ref, rel=1e-3, abs=1e-7), (name, CONFIGS[j])
