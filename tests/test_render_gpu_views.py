"""The GPU renderer (fragment shader) against the JAX reference renderer over views and lights
that leave the normal (tilted, off-plane, grazing) and every distribution the shader implements
(Gaussian, Beckmann, GGX; its one shadowing term, the V-cavity G the fit uses). The reference
itself is pinned to an independent NumPy derivation in ``test_reflectance_reference.py``.

The maps are small and synthetic: random tilted normals (up to 45°), a 3-vector spectral basis,
spatially varying β, μ and n, so every pixel is a different configuration.
"""

from __future__ import annotations

import numpy as np
import pytest

from silkjax import datasets, render

H, W = 24, 32
CMFS = datasets.cmfs()


def d_vec(theta_deg, phi_deg):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


# (light, view) as (θ, φ) degrees: the view moves in every case but the first
VIEWS = [
    ((30, 0), (0, 0)),  # view along the normal
    ((45, 0), (40, 180)),  # tilted view near the mirror direction: the highlight
    ((35, 90), (50, 300)),  # off the plane of incidence
    ((80, 0), (75, 180)),  # grazing light and view: V-cavity shadowing (G < 1)
    ((60, 200), (78, 20)),  # grazing view
    ((10, 0), (65, 90)),  # light near the normal, tilted view at right angles
]
ROUGHNESS = {"gaussian": (0.1, 0.5), "beckmann": (0.08, 0.5), "ggx": (0.05, 0.45)}


def _maps(kind: str) -> dict:
    rng = np.random.default_rng(3)
    _, cc = datasets.colorchecker()
    mean = cc.mean(axis=0)
    u, s, vt = np.linalg.svd(cc - mean, full_matrices=False)
    basis = vt[:3].T * s[:3] / np.sqrt(len(cc))  # (61, 3)
    tilt = np.radians(rng.uniform(0, 45, (H, W)))
    az = rng.uniform(-np.pi, np.pi, (H, W))
    normals = np.stack(
        [np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], axis=-1
    )
    lo, hi = ROUGHNESS[kind]
    return {
        "coefficients": rng.normal(0, 1, (H, W, 3)).astype(np.float32),
        "mean": mean,
        "basis": basis,
        "beta": rng.uniform(0.2, 1.5, (H, W)).astype(np.float32),
        "mu": rng.uniform(lo, hi, (H, W)).astype(np.float32),
        "n": rng.uniform(1.4, 1.7, (H, W)).astype(np.float32),
        "normals": normals.astype(np.float32),
        "distribution": kind,
    }


@pytest.mark.parametrize("kind", ["gaussian", "beckmann", "ggx"])
def test_gpu_render_equals_the_reference_over_views_and_lights(kind):
    from silkjax.viewer import GPURenderer

    m = _maps(kind)
    ref_maps = render.RenderMaps.from_maps(m)
    no_spec = render.RenderMaps.from_maps({**m, "beta": np.zeros((H, W), np.float32)})
    g = GPURenderer.from_maps(m)
    try:
        for (light, view), ill in zip(VIEWS, ["D65", "A", "F11", "D65", "A", "D65"]):
            L, V = d_vec(*light), d_vec(*view)
            E = datasets.illuminant(ill)
            ref = np.asarray(render.render(ref_maps, L, V, E, CMFS, encode=False))
            diffuse = np.asarray(render.render(no_spec, L, V, E, CMFS, encode=False))
            gpu = g.render(L, V, E, CMFS, encode=False)
            # linear RGB, float32 on both sides: 0.1 % of the value plus 1e-4 absolute (llvmpipe's
            # exp/acos differ from XLA's by a few ulps; a wrong term is off by far more)
            np.testing.assert_allclose(gpu, ref, rtol=1e-3, atol=1e-4, err_msg=f"{light} {view}")
            # the specular lobe is visible in this view, so a shader bug in it cannot hide
            spec = np.abs(ref - diffuse).max(axis=-1)
            assert (spec > 0.01).mean() > 0.05, (light, view, (spec > 0.01).mean())
            # and encoded, as displayed: at most 1 level of 255 anywhere
            enc = g.render(L, V, E, CMFS, space="display-p3")
            ref_enc = np.asarray(render.render(ref_maps, L, V, E, CMFS, space="display-p3"))
            assert np.abs(np.round(enc * 255) - np.round(ref_enc * 255)).max() <= 1
    finally:
        g.release()


def test_gpu_render_depends_on_the_view_as_the_reference_does():
    """Moving the view by 30° changes the image (the lobe follows V) by the reference's amount."""
    from silkjax.viewer import GPURenderer

    m = _maps("gaussian")
    ref_maps = render.RenderMaps.from_maps(m)
    g = GPURenderer.from_maps(m)
    E = datasets.illuminant("D65")
    L = d_vec(40, 0)
    try:
        a, b = (g.render(L, d_vec(t, 180), E, CMFS, encode=False) for t in (10, 40))
    finally:
        g.release()
    ra, rb = (
        np.asarray(render.render(ref_maps, L, d_vec(t, 180), E, CMFS, encode=False))
        for t in (10, 40)
    )
    np.testing.assert_allclose(b - a, rb - ra, rtol=1e-3, atol=2e-4)
    assert np.abs(rb - ra).max() > 0.1


@pytest.mark.parametrize("drape", [0.0, 0.1])
def test_cloth_mesh_centre_pixel_equals_the_reference(drape):
    """The perspective cloth: the ray through the image centre meets the cloth at the origin,
    where the view direction is exactly the camera's and (folds = 2) the drape tilts the normal
    about y by the fold's slope. Uniform maps, so the centre 2 x 2 pixels equal
    the JAX reference for that normal and view."""
    from silkjax.viewer import GPURenderer

    n = 32
    m = {
        "coefficients": np.full((n, n, 1), 0.4, np.float32),
        "mean": np.full(61, 0.3),
        "basis": np.linspace(0.0, 0.2, 61)[:, None],
        "beta": np.full((n, n), 0.8, np.float32),
        "mu": np.full((n, n), 0.3, np.float32),
        "n": np.full((n, n), 1.55, np.float32),
        "normals": np.tile(np.float32([0, 0, 1]), (n, n, 1)),
        "distribution": "gaussian",
    }
    L, V = d_vec(35, 20), d_vec(30, 200)
    E = datasets.illuminant("D65")
    g = GPURenderer.from_maps(m)
    try:
        img = g.render_mesh(L, V, E, CMFS, encode=False, drape=drape, folds=2.0)
    finally:
        g.release()
    # the centre pixels lie in the quad between the grid's vertices 15 and 16 of 32, at x = 0.5 ∓
    # 1/62: both have the fold slope 4π·drape·cos(4π/62) (aspect 1), the interpolated normal too
    slope = 4 * np.pi * drape * np.cos(4 * np.pi / (2 * (n - 1)))
    N = np.array([-slope, 0.0, 1.0]) / np.hypot(slope, 1.0)
    ref_maps = render.RenderMaps.from_maps({**m, "normals": np.tile(N, (n, n, 1))})
    ref = np.asarray(render.render(ref_maps, L, V, E, CMFS, encode=False))[0, 0]
    centre = img[n // 2 - 1 : n // 2 + 1, n // 2 - 1 : n // 2 + 1].reshape(-1, 3)
    np.testing.assert_allclose(centre, np.broadcast_to(ref, centre.shape), rtol=2e-3, atol=2e-4)


# ----------------------------------------------------------------------------------------------
# The model family (silkjax.models): every model's GLSL function against the model's own
# evaluate (through silkjax.render), on maps laid out as `silkjax fit --model` writes them.

FAMILY_RANGES = {  # (lower, upper) of each shared parameter, as the tests draw them
    "paper": [(0.1, 0.5)],
    "paper_per_band": [(0.1, 0.5)],
    "beckmann": [(0.08, 0.5)],
    "ggx": [(0.05, 0.45)],
    "ggx_ior": [(0.05, 0.45), (1.2, 2.2)],
    "gtr": [(0.05, 0.45), (1.5, 4.0)],
    "ggx_fresnel": [(0.05, 0.45), (2.0, 8.0)],
    "ggx2": [(0.05, 0.3), (1.5, 5.0)],
    "sheen": [(0.05, 0.45), (0.2, 0.9)],
    "anisotropic": [(0.05, 0.3), (1.5, 8.0), (0.0, np.pi)],
    "ggx_plane": [(0.05, 0.45), (0.6, 2.5), (1.2, 2.2)],
}
BANDS = ("b0", "b1", "b2")


def family_maps(models: tuple[str, ...], seed: int = 5) -> dict:
    """Maps of `_maps` plus ``model_maps`` for `models` (each pixel's model drawn among them),
    ``params.exr``'s channels as the fit stage names them."""
    from silkjax.models import MODELS
    from silkjax.pipeline.reflection import param_channels

    rng = np.random.default_rng(seed)
    m = _maps("gaussian")
    chans = param_channels(models, BANDS)
    cols = []
    for name in models:
        model = MODELS[name]
        for t in model.terms:
            lo, hi = (0.2, 0.8) if t.name == "diffuse" else (0.1, 0.9)
            cols.append(rng.uniform(lo, hi, (H, W, len(BANDS) if t.per_band else 1)))
        for lo, hi in FAMILY_RANGES[name]:
            cols.append(rng.uniform(lo, hi, (H, W, 1)))
    params = np.concatenate(cols, axis=-1).astype(np.float32)
    assert params.shape[-1] == len(chans)
    m["model_maps"] = {
        "models": list(models),
        "model": rng.integers(0, len(models), (H, W)).astype(np.int32),
        "channels": list(chans),
        "params": params,
    }
    return m


def test_every_registered_model_has_a_shader_and_test_ranges():
    from silkjax.models import MODELS
    from silkjax.viewer import FAMILY_IDS

    assert set(FAMILY_IDS) == set(MODELS) == set(FAMILY_RANGES)
    for name, model in MODELS.items():
        assert len(FAMILY_RANGES[name]) == len(model.params), name


@pytest.fixture(scope="module")
def family_renders():
    """One map, each pixel's model drawn among all ten (as ``--model`` with several candidates
    writes them), rendered by the GPU and the JAX reference in every view (one compiled
    reference for all models): ``(model index (H, W), names, [per-view dicts])``."""
    from silkjax.viewer import GPURenderer

    m = family_maps(tuple(FAMILY_RANGES), seed=9)
    ref_maps = render.RenderMaps.from_maps(m)
    no_spec = render.RenderMaps(
        ref_maps.diffuse, ref_maps.specular, ref_maps.roughness, ref_maps.refractive_index,
        ref_maps.normals, ref_maps.mean, ref_maps.basis, model=ref_maps.model,
        theta=ref_maps.theta, weights=0 * ref_maps.weights, models=ref_maps.models,
    )  # fmt: skip
    g = GPURenderer.from_maps(m)
    out = []
    try:
        for (light, view), ill in zip(VIEWS, ["D65", "A", "F11", "D65", "A", "D65"]):
            L, V = d_vec(*light), d_vec(*view)
            E = datasets.illuminant(ill)
            out.append(
                {
                    "what": (light, view),
                    "ref": np.asarray(render.render(ref_maps, L, V, E, CMFS, encode=False)),
                    "diffuse": np.asarray(render.render(no_spec, L, V, E, CMFS, encode=False)),
                    "gpu": g.render(L, V, E, CMFS, encode=False),
                    "enc": g.render(L, V, E, CMFS, space="display-p3"),
                    "ref_enc": np.asarray(
                        render.render(ref_maps, L, V, E, CMFS, space="display-p3")
                    ),
                }
            )
    finally:
        g.release()
    return m["model_maps"]["model"], list(FAMILY_RANGES), out


@pytest.mark.parametrize("name", list(FAMILY_RANGES))
def test_gpu_renders_each_model_as_its_evaluate_does(family_renders, name):
    """Each model's GLSL function against the model's own evaluate, on that model's pixels of
    the mixed map: linear RGB within 0.1 % + 1e-4, encoded within 1/255, the lobes seen."""
    index, names, views = family_renders
    sel = index == names.index(name)
    assert sel.sum() >= 40
    seen = []
    for v in views:
        ref, gpu = v["ref"][sel], v["gpu"][sel]
        assert np.all(np.isfinite(ref)) and np.all(np.isfinite(gpu))
        np.testing.assert_allclose(gpu, ref, rtol=1e-3, atol=1e-4, err_msg=f"{name} {v['what']}")
        q = lambda x: np.round(x[sel] * 255)  # noqa: E731
        assert np.abs(q(v["enc"]) - q(v["ref_enc"])).max() <= 1, (name, v["what"])
        seen.append((np.abs(ref - v["diffuse"][sel]).max(axis=-1) > 0.01).mean())
    # the model's lobes are visible in these views, so a shader bug in them cannot hide
    assert np.mean(seen) > 0.05, (name, seen)


def test_gpu_renders_a_per_pixel_choice_of_every_model(family_renders):
    """The whole mixed map (every model, chosen per pixel) as one image."""
    _, _, views = family_renders
    for v in views:
        np.testing.assert_allclose(v["gpu"], v["ref"], rtol=1e-3, atol=1e-4)
        assert np.abs(np.round(v["enc"] * 255) - np.round(v["ref_enc"] * 255)).max() <= 1


def test_family_paper_renders_as_the_paper_path():
    """The paper's model through the family (its evaluate) equals the renderer's own
    Torrance–Sparrow path (eq. 1) for the same β, μ and n = 1.55."""
    m = family_maps(("paper",))
    mm = m["model_maps"]
    theta, weights = render.pack_family(mm["models"], mm["channels"], mm["params"], mm["model"])
    legacy = {**m, "beta": weights[..., 0], "mu": theta[..., 0], "n": np.full((H, W), 1.55)}
    legacy.pop("model_maps")
    a = render.RenderMaps.from_maps(m)
    b = render.RenderMaps.from_maps(legacy)
    E = datasets.illuminant("D65")
    for light, view in VIEWS:
        L, V = d_vec(*light), d_vec(*view)
        np.testing.assert_allclose(
            np.asarray(render.render(a, L, V, E, CMFS, encode=False)),
            np.asarray(render.render(b, L, V, E, CMFS, encode=False)),
            rtol=1e-5,
            atol=1e-6,
        )


def _uniform_aniso(n: int, normal, psi: float) -> dict:
    from silkjax.pipeline.reflection import param_channels

    chans = param_channels(("anisotropic",), BANDS)
    vals = {"diffuse": 0.3, "specular": 0.6, "roughness": 0.1, "elongation": 4.0}
    row = [vals.get(c.split(".")[1], psi) for c in chans]
    return {
        "coefficients": np.full((n, n, 1), 0.4, np.float32),
        "mean": np.full(61, 0.05),
        "basis": np.linspace(0.0, 0.2, 61)[:, None],
        "beta": np.zeros((n, n), np.float32),
        "mu": np.full((n, n), 0.3, np.float32),
        "n": np.full((n, n), 1.55, np.float32),
        "normals": np.tile(np.float32(normal), (n, n, 1)),
        "distribution": "gaussian",
        "model_maps": {
            "models": ["anisotropic"],
            "model": np.zeros((n, n), np.int32),
            "channels": list(chans),
            "params": np.tile(np.float32(row), (n, n, 1)),
        },
    }


@pytest.mark.parametrize("drape", [0.0, 0.1])
def test_draped_cloth_anisotropic_sheen_follows_the_tangent_frame(drape):
    """The anisotropic model on the cloth: the map's normal (tilted) and fibre angle are in the
    cloth's tangent frame (T along the map's x axis, turned by the drape), so the centre pixels
    equal the JAX reference for the light and view turned into that frame; and the sheen is
    anisotropic: the fibre turned by 90° changes the draped image."""
    from silkjax.viewer import GPURenderer

    n = 32
    normal = np.array([0.2, -0.6, 1.0]) / np.linalg.norm([0.2, -0.6, 1.0])
    slope = 4 * np.pi * drape * np.cos(4 * np.pi / (2 * (n - 1)))
    T = np.array([1.0, 0.0, slope]) / np.hypot(1.0, slope)
    Ns = np.array([-slope, 0.0, 1.0]) / np.hypot(slope, 1.0)
    R = np.stack([T, np.cross(Ns, T), Ns])  # world -> cloth tangent frame at the centre
    # light and view near the mirror direction of the map's normal in that frame (the sheen
    # is seen), given to the renderer in world coordinates
    u = np.cross(normal, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    unit = lambda a: a / np.linalg.norm(a)  # noqa: E731
    L_loc, V_loc = unit(normal + 0.3 * u + 0.12 * w), unit(normal - 0.3 * u + 0.12 * w)
    L, V = R.T @ L_loc, R.T @ V_loc
    E = datasets.illuminant("D65")
    imgs = []
    for psi in (0.6, 0.6 + np.pi / 2):
        m = _uniform_aniso(n, normal, psi)
        g = GPURenderer.from_maps(m)
        try:
            imgs.append(g.render_mesh(L, V, E, CMFS, encode=False, drape=drape, folds=2.0))
        finally:
            g.release()
    ref_maps = render.RenderMaps.from_maps(_uniform_aniso(n, normal, 0.6))
    ref = np.asarray(render.render(ref_maps, L_loc, V_loc, E, CMFS, encode=False))[0, 0]
    # the four pixels about the image centre see the cloth at views 0.3° apart (the lobe is
    # sharp): their mean is the centre's value to second order
    centre = imgs[0][n // 2 - 1 : n // 2 + 1, n // 2 - 1 : n // 2 + 1].reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(centre, ref, rtol=2e-3, atol=2e-4)
    # the sheen is seen and depends on the fibre: the check above can fail
    turned = render.RenderMaps.from_maps(_uniform_aniso(n, normal, 0.6 + np.pi / 2))
    other = np.asarray(render.render(turned, L_loc, V_loc, E, CMFS, encode=False))[0, 0]
    assert np.abs(other - ref).max() > 0.05 * np.abs(ref).max(), (ref, other)
    on = [(img.sum(axis=2) > 0) for img in imgs]
    diff = np.abs(imgs[0] - imgs[1]).sum(axis=2)[on[0] & on[1]]
    assert np.all(np.isfinite(imgs[0])) and diff.mean() > 0.02, diff.mean()


def test_family_maps_with_failed_pixels_render_finite():
    """NaN or out-of-range parameters (a failed pixel) are clipped to the model's ranges: the
    JAX and GPU renders stay finite and agree."""
    from silkjax.models import MODELS
    from silkjax.viewer import GPURenderer

    m = family_maps(("anisotropic", "gtr"), seed=2)
    mm = m["model_maps"]
    p = mm["params"]
    p[0, :] = np.nan
    p[1, :] = 0.0  # roughness 0: a NaN lobe unless clipped
    p[2, :] = -5.0
    theta, _ = render.pack_family(mm["models"], mm["channels"], p, mm["model"])
    a = MODELS["anisotropic"].params
    sel = mm["model"][:3] == 0
    for j, q in enumerate(a):
        assert np.all((theta[:3][sel][:, j] >= q.lower) & (theta[:3][sel][:, j] <= q.upper))
    L, V = d_vec(45, 0), d_vec(40, 180)
    E = datasets.illuminant("D65")
    ref = np.asarray(render.render(render.RenderMaps.from_maps(m), L, V, E, CMFS, encode=False))
    g = GPURenderer.from_maps(m)
    try:
        gpu = g.render(L, V, E, CMFS, encode=False)
    finally:
        g.release()
    assert np.all(np.isfinite(ref)) and np.all(np.isfinite(gpu))
    np.testing.assert_allclose(gpu, ref, rtol=1e-3, atol=1e-4)


# ----------------------------------------------------------------------------------------------
# Coloured highlights: per-band weights tinted through the spectral calibration
# (silkjax.render.spectral_tints), GPU (the collapsed matrix of E / estimate of the white)
# against the JAX reference (61 wavelengths per pixel).

TINT_BANDS = tuple(f"b{i}" for i in range(6))


def tint_calibration(n_basis: int = 5):
    """A sensitivity-free calibration of six Gaussian bands (430–670 nm) on the ColorChecker
    under D65, responses relative to a perfect white, by least squares (the estimate of the
    white is not flat: the regression's error on an input outside the chart's colours).
    Returns ``(calibration, sensitivities (61, 6))``."""
    from silkjax.spectral import SpectralCalibration

    _, cc = datasets.colorchecker()
    E = datasets.illuminant("D65")
    wl = np.arange(400, 701, 5.0)
    sens = np.exp(-0.5 * ((wl[:, None] - np.linspace(430, 670, 6)) / 30.0) ** 2)
    resp = (cc * E) @ sens / (E @ sens)
    mean = cc.mean(axis=0)
    _, _, vt = np.linalg.svd(cc - mean, full_matrices=False)
    basis = vt[:n_basis].T  # (61, N) orthonormal
    X = np.concatenate([resp, np.ones((len(cc), 1))], axis=1)
    weights = np.linalg.lstsq(X, (cc - mean) @ basis, rcond=None)[0]  # (7, N)
    z = np.zeros(())
    cal = SpectralCalibration(
        mean, basis, weights, np.zeros(6), z, z, z, z, z, np.zeros((1, 1)), np.zeros(1),
        bands=TINT_BANDS, degree=1,
    )  # fmt: skip
    return cal, sens


def tinted_family_maps(models: tuple[str, ...], seed: int = 4) -> dict:
    """Maps of the model family over the six bands of :func:`tint_calibration` in its basis,
    every non-diffuse weight coloured (a random tint per pixel), with the calibration."""
    from silkjax.models import MODELS
    from silkjax.pipeline.reflection import param_channels

    cal, _ = tint_calibration()
    rng = np.random.default_rng(seed)
    m = _maps("gaussian")
    N = cal.basis.shape[1]
    chans = param_channels(models, TINT_BANDS)
    cols = []
    for name in models:
        for t in MODELS[name].terms:
            B = len(TINT_BANDS) if t.per_band else 1
            lo, hi = (0.2, 0.8) if t.name == "diffuse" else (0.05, 0.9)
            cols.append(rng.uniform(lo, hi, (H, W, B)))
        for lo, hi in FAMILY_RANGES[name]:
            cols.append(rng.uniform(lo, hi, (H, W, 1)))
    m.update(
        coefficients=rng.normal(0, 0.3, (H, W, N)).astype(np.float32),
        mean=np.asarray(cal.mean),
        basis=np.asarray(cal.basis),
        calibration=cal,
    )
    m["model_maps"] = {
        "models": list(models),
        "model": rng.integers(0, len(models), (H, W)).astype(np.int32),
        "channels": list(chans),
        "params": np.concatenate(cols, axis=-1).astype(np.float32),
    }
    return m


def test_gpu_renders_coloured_highlights_as_the_reference():
    """Coloured weights of the family (one- and two-term models: the shader's tint is the same
    for every model, each model's terms are pinned above) and a per-band β on the
    Torrance–Sparrow path: GPU within 0.1 % + 1e-4 (linear) and 1/255 (encoded) of the JAX
    reference, over views, and the tint changes the image against the neutral render."""
    from silkjax.viewer import GPURenderer

    fam = tinted_family_maps(("ggx", "ggx_fresnel"))
    rng = np.random.default_rng(8)
    bb = rng.uniform(0.05, 1.5, (H, W, 6)).astype(np.float32)
    ts = {**fam, "beta_bands": bb, "bands": TINT_BANDS, "beta": bb.mean(axis=-1)}
    ts.pop("model_maps")
    for m in (fam, ts):
        ref_maps = render.RenderMaps.from_maps(m)
        assert ref_maps.tint is not None and bool(ref_maps.coloured.all()), render.tint_note(m)
        neutral = render.RenderMaps.from_maps({**m, "calibration": None})
        assert neutral.tint is None and "neutral" in render.tint_note({**m, "calibration": None})
        g = GPURenderer.from_maps(m)
        try:
            moved = []
            for (light, view), ill in zip(VIEWS[:3], ["D65", "A", "F11"]):
                L, V = d_vec(*light), d_vec(*view)
                E = datasets.illuminant(ill)
                ref = np.asarray(render.render(ref_maps, L, V, E, CMFS, encode=False))
                gpu = g.render(L, V, E, CMFS, encode=False)
                np.testing.assert_allclose(gpu, ref, rtol=1e-3, atol=1e-4, err_msg=f"{light}")
                enc = g.render(L, V, E, CMFS, space="display-p3")
                ref_enc = np.asarray(render.render(ref_maps, L, V, E, CMFS, space="display-p3"))
                assert np.abs(np.round(enc * 255) - np.round(ref_enc * 255)).max() <= 1
                plain = np.asarray(render.render(neutral, L, V, E, CMFS, encode=False))
                moved.append(np.abs(ref - plain).max(axis=-1).mean())
        finally:
            g.release()
        assert max(moved) > 0.01, moved  # the tint is seen: the comparison above can fail
