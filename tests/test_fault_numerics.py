"""Fault injection on the numerical kernels: edge inputs that used to crash, leak non-finite
values or give silently wrong results (one test per fixed bug)."""

import numpy as np
import pytest

from silkjax import fit
from silkjax import synthetic as syn

J, B, P = 8, 3, 4
LIGHTS, VIEWS = syn.configurations(J)
METHODS = ["batched", "native"]


def _native_or_skip(method):
    if method == "native":
        from silkjax import native

        try:
            native.require()
        except Exception as e:  # no C++ compiler here
            pytest.skip(f"native kernel unavailable: {e}")


@pytest.fixture(scope="module")
def data():
    truth = syn.draw_truth(P, B, seed=1)
    N = np.tile([0.0, 0.0, 1.0], (P, 1))
    y = syn.observations(truth, LIGHTS, VIEWS, N, noise=0.01, seed=2).astype(np.float32)
    return y, N


def _fields_finite(r):
    for f in ("diffuse", "specular", "roughness", "diffuse_std", "specular_std", "rms"):
        assert np.all(np.isfinite(getattr(r, f))), f


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("scale", [1e30, 1e-30])
def test_fit_is_scale_equivariant_far_from_one(data, method, scale):
    """Intensities 1e30 overflowed the float32 cost (rms inf reported as converged) and 1e-30
    underflowed the normal equations (fitted as no signal); the fit is linear in (d, β), so a
    scaled pixel must give the scaled diffuse/specular and the same roughness."""
    _native_or_skip(method)
    y, N = data
    ref = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method=method)
    r = fit.fit_torrance_sparrow(y * np.float32(scale), LIGHTS, VIEWS, N, method=method)
    _fields_finite(r)
    np.testing.assert_array_equal(r.result, ref.result)
    np.testing.assert_allclose(r.roughness, ref.roughness, rtol=1e-3)
    np.testing.assert_allclose(r.diffuse / scale, ref.diffuse, rtol=1e-3)
    np.testing.assert_allclose(r.specular / scale, ref.specular, rtol=1e-3)
    np.testing.assert_allclose(r.rms / scale, ref.rms, rtol=1e-2)
    np.testing.assert_allclose(r.roughness_std, ref.roughness_std, rtol=1e-2)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("w", [1e30, 1e-30])
def test_weights_only_count_relative_to_each_other(data, method, w):
    """Uniform weights of 1e-30 gave μ at the grid's edge and a wrong β (every normal-equation
    block underflowed to "singular"), 1e30 gave finfo.max standard errors, both "converged"."""
    _native_or_skip(method)
    y, N = data
    ref = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method=method)
    r = fit.fit_torrance_sparrow(
        y, LIGHTS, VIEWS, N, method=method, weights=np.full((P, J), w, np.float32)
    )
    _fields_finite(r)
    np.testing.assert_allclose(r.roughness, ref.roughness, rtol=1e-3)
    np.testing.assert_allclose(r.specular, ref.specular, rtol=1e-3)
    np.testing.assert_allclose(r.roughness_std, ref.roughness_std, rtol=1e-2)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("scale", [1e30, 1e-30])
def test_ordinary_pixels_are_bit_identical_to_unscaled(data, method, scale):
    """The scaling is per pixel and leaves pixels in range exactly as they were: a 1e30 or
    1e-30 pixel next to ordinary ones is fitted scaled and does not change theirs."""
    _native_or_skip(method)
    y, N = data
    ref = fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, method=method)
    y2 = y.copy()
    y2[0] *= np.float32(scale)
    r = fit.fit_torrance_sparrow(y2, LIGHTS, VIEWS, N, method=method)
    for f in ("diffuse", "specular", "roughness", "roughness_std", "rms"):
        np.testing.assert_array_equal(getattr(r, f)[1:], getattr(ref, f)[1:])
    assert r.result[0] == ref.result[0]
    np.testing.assert_allclose(r.diffuse[0] / scale, ref.diffuse[0], rtol=1e-3)
    np.testing.assert_allclose(r.roughness[0], ref.roughness[0], rtol=1e-3)


@pytest.mark.parametrize("method", METHODS)
def test_no_pixels_gives_empty_result(data, method):
    """P = 0 raised a TypeError (FitResult built from no chunks) on the batched path."""
    _native_or_skip(method)
    y, N = data
    r = fit.fit_torrance_sparrow(y[:0], LIGHTS, VIEWS, N[:0], method=method)
    assert r.diffuse.shape == (0, B) and r.specular.shape == (0,) and r.result.shape == (0,)
    assert r.result.dtype == np.int8 and r.diffuse.dtype == np.float32


@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(saturation=np.nan), "saturation"),
        (dict(saturation=0.0), "saturation"),
        (dict(grazing=np.nan), "grazing"),
        (dict(grazing=-1.0), "grazing"),
        (dict(grazing=1.0), "grazing"),
    ],
)
def test_nan_or_out_of_range_thresholds_are_refused(data, kw, name):
    """saturation=NaN or grazing=NaN dropped every observation: every pixel "too few
    observations", silently."""
    y, N = data
    with pytest.raises(ValueError, match=f"`{name}`"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, **kw)


@pytest.mark.parametrize("method", METHODS)
def test_scaled_pixel_keeps_its_saturation_test(data, method):
    """The scaling of a pixel far from 1 happens after its saturated readings are dropped."""
    _native_or_skip(method)
    y, N = data
    r = fit.fit_torrance_sparrow(
        y * np.float32(1e30), LIGHTS, VIEWS, N, method=method, saturation=1.5
    )
    assert np.all(r.result == fit.RESULTS.too_few_observations)
    assert np.all(r.num_used == 0)


@pytest.mark.parametrize("scale", [1e30, 1e-30])
def test_model_family_fit_is_scale_equivariant(data, scale):
    """The generic solver (model="ggx"): 1e30 gave an infinite rms and diffuse 0.001 reported
    as converged, 1e-30 "no highlight"; a scaled pixel must give the scaled band weights, the
    same roughness and the same relative standard errors."""
    from silkjax.models import fit_reflectance

    y, N = data
    ref = fit_reflectance(y, LIGHTS, VIEWS, N, model="ggx")
    r = fit_reflectance(y * np.float32(scale), LIGHTS, VIEWS, N, model="ggx")
    np.testing.assert_array_equal(r.result, ref.result)
    p, p0 = r.params["ggx"], ref.params["ggx"]
    s, s0 = r.std["ggx"], ref.std["ggx"]
    # the scaled data round differently (1e30 is no power of two): the fits agree to a small
    # fraction of their standard errors
    assert np.all(np.abs(p["roughness"] - p0["roughness"]) <= 0.05 * s0["roughness"])
    for name in ("diffuse", "specular"):
        assert np.all(np.abs(p[name] / scale - p0[name]) <= 0.05 * s0[name]), name
        np.testing.assert_allclose(s[name] / scale, s0[name], rtol=2e-2)
    np.testing.assert_allclose(r.rms / scale, ref.rms, rtol=1e-2)
    assert all(np.all(np.isfinite(v)) for v in s.values())


@pytest.mark.parametrize("model", ["paper", "ggx"])
def test_model_family_no_pixels_and_nan_thresholds(data, model):
    """P = 0 raised KeyError 'x' (generic solver); NaN saturation/grazing dropped every
    observation silently."""
    from silkjax.models import fit_reflectance

    y, N = data
    r = fit_reflectance(y[:0], LIGHTS, VIEWS, N[:0], model=model)
    assert r.result.shape == (0,) and r.rms.shape == (0,) and r.normals.shape == (0, 3)
    assert r.params[model]["diffuse"].shape == (0, B)
    for kw, name in ((dict(saturation=np.nan), "saturation"), (dict(grazing=np.nan), "grazing")):
        with pytest.raises(ValueError, match=f"`{name}`"):
            fit_reflectance(y, LIGHTS, VIEWS, N, model=model, **kw)
    with pytest.raises(ValueError, match="no bands"):  # was a NumPy reduction error
        fit_reflectance(y[:, :, :0], LIGHTS, VIEWS, N, model=model)


# ---------------------------------------------------------------------------------------------
# silkjax render on hand-made maps folders (4x4, no fit needed)


def _maps_folder(path, **over):
    """A minimal fit output folder of 4x4 maps (grey diffuse, a gloss, flat normals); `over`
    replaces maps by name (coefficients, beta, mu, n, normals, valid)."""
    import json

    from silkjax import datasets
    from silkjax.io.images import write_exr

    H = W = 4
    maps = dict(
        coefficients=np.zeros((H, W, 1), np.float32),
        beta=np.full((H, W, 1), 0.3, np.float32),
        mu=np.full((H, W, 1), 0.2, np.float32),
        n=np.full((H, W, 1), 1.55, np.float32),
        normals=np.tile(np.float32([0, 0, 1]), (H, W, 1)),
        valid=np.ones((H, W, 1), np.float32),
    )
    maps.update(over)
    files = dict(
        coefficients=("diffuse.exr", ["c0"]),
        beta=("beta.exr", ["beta"]),
        mu=("mu.exr", ["mu"]),
        n=("n.exr", ["n"]),
        normals=("normals.exr", ["N.x", "N.y", "N.z"]),
        valid=("valid.exr", ["valid"]),
    )
    path.mkdir()
    for key, (name, ch) in files.items():
        write_exr(path / name, maps[key], ch)
    wl = np.asarray(
        datasets.WAVELENGTHS if hasattr(datasets, "WAVELENGTHS") else range(400, 701, 5)
    )
    rows = np.stack([wl, np.full(61, 0.5), np.full(61, 0.1)], axis=1)
    np.savetxt(
        path / "basis.csv", rows, delimiter=",", header="wavelength_nm,mean,basis0", comments=""
    )
    doc = {"schema": "silkjax.maps/1", "distribution": "gaussian", "illuminant": "D65"}
    doc["maps"] = {name: {"channels": ch} for name, ch in files.values()}
    (path / "maps.json").write_text(json.dumps(doc))
    return path


def _render(folder, out, *extra):
    from silkjax_cli.main import main

    return main(["render", str(folder), "--light", "30,0", "--out", str(out), *extra])


def test_render_draws_invalid_pixels_black_and_never_writes_nan(tmp_path, capsys):
    """NaN maps at pixels valid.exr marks invalid rendered a NaN EXR (a black PNG silently)."""
    from silkjax.io.images import read_image

    mu = np.full((4, 4, 1), 0.2, np.float32)
    mu[1, 2] = np.nan
    valid = np.ones((4, 4, 1), np.float32)
    valid[1, 2] = 0.0
    f = _maps_folder(tmp_path / "m", mu=mu, valid=valid)
    assert _render(f, tmp_path / "r.exr") == 0
    img = read_image(tmp_path / "r.exr", channels=["R", "G", "B"])
    assert np.all(np.isfinite(img))
    assert np.all(img[1, 2] == 0) and np.all(img[0, 0] > 0)
    assert "1 invalid pixel(s) (valid.exr) drawn black" in capsys.readouterr().out


@pytest.mark.parametrize(
    "over, file, what",
    [
        (dict(mu=np.zeros((4, 4, 1), np.float32)), "mu.exr", "mu > 0"),
        (dict(beta=np.full((4, 4, 1), np.nan, np.float32)), "beta.exr", "beta >= 0"),
        (dict(normals=np.zeros((4, 4, 3), np.float32)), "normals.exr", "unit vectors"),
        (dict(n=np.full((4, 4, 1), 0.5, np.float32)), "n.exr", "n >= 1"),
        (dict(mu=np.full((2, 4, 1), 0.2, np.float32)), "mu.exr", "expected 4x4"),
    ],
)
def test_render_refuses_bad_maps_at_valid_pixels(tmp_path, capsys, over, file, what):
    """μ = 0, NaN β, zero normals or n < 1 where valid.exr says valid rendered NaN images; a
    map of another size broadcast or raised a traceback."""
    f = _maps_folder(tmp_path / "m", **over)
    assert _render(f, tmp_path / "r.exr") == 1
    err = capsys.readouterr().err
    assert file in err and what in err
    assert not (tmp_path / "r.exr").exists()


@pytest.mark.parametrize("scale, what", [(0.0, "no power"), (-1.0, "negative or non-finite")])
def test_render_refuses_a_black_or_negative_illuminant(tmp_path, capsys, scale, what):
    """An all-zero illuminant CSV rendered a NaN image (the white normalised to Y = 1)."""
    from silkjax import datasets

    f = _maps_folder(tmp_path / "m")
    ill = tmp_path / "lamp.csv"
    E = np.asarray(datasets.illuminant("D65")) * scale
    rows = np.stack([np.arange(400, 701, 5), E], axis=1)
    np.savetxt(ill, rows, delimiter=",", header="wavelength_nm,lamp", comments="")
    assert _render(f, tmp_path / "r.png", "--illuminant", str(ill)) == 1
    err = capsys.readouterr().err
    assert str(ill) in err and what in err
    assert not (tmp_path / "r.png").exists()


def test_delta_e00_gradient_is_finite_for_identical_and_neutral_colours():
    """jax.grad of delta_e00 was NaN where the colours are identical (sqrt at 0) or one is
    neutral (hypot and atan2 at a* = b* = 0), so no optimisation could use it there."""
    import jax
    import jax.numpy as jnp

    from silkjax.colorimetry import delta_e00

    grad = jax.grad(lambda a, b: delta_e00(a, b))
    same = jnp.asarray([50.0, 10.0, -10.0])
    grey, grey2 = jnp.asarray([50.0, 0.0, 0.0]), jnp.asarray([52.0, 0.0, 0.0])
    np.testing.assert_array_equal(grad(same, same), 0.0)
    g = np.asarray(grad(grey, grey2))
    assert np.all(np.isfinite(g)) and g[0] < 0  # darker than its partner: lighter lowers dE
    h = 1e-2  # the L* derivative by central differences (a*, b* are at a kink for greys)
    fd = (
        delta_e00(grey + jnp.asarray([h, 0, 0]), grey2)
        - delta_e00(grey - jnp.asarray([h, 0, 0]), grey2)
    ) / (2 * h)
    np.testing.assert_allclose(g[0], float(fd), rtol=1e-3)
    g = np.asarray(grad(grey + jnp.asarray([0.0, 1e-3, 0.0]), grey))
    assert np.all(np.isfinite(g))


def test_gaussian_distribution_gradient_at_the_mirror_direction():
    """d D/d cos φ of the paper's Gaussian D was NaN at N·H = 1 (arccos' infinite slope times
    φ = 0): the exact mirror configuration broke any gradient through the reflectance."""
    import jax
    import jax.numpy as jnp

    from silkjax import reflectance

    mu = 0.2
    g = float(jax.grad(lambda c: reflectance.distribution(c, mu))(jnp.float32(1.0)))
    assert np.isfinite(g)
    np.testing.assert_allclose(g, 2.0 / mu**2, rtol=1e-3)  # D = exp(-φ²/μ²), φ² ≈ 2(1 - c)
    # Beckmann and GGX at N·H = 1: the full one-sided slope (clip's tie halved it)
    m2 = mu * mu
    slopes = {"ggx": 4 * (1 - m2) / (np.pi * m2 * m2), "beckmann": (2 / m2 - 4) / (np.pi * m2)}
    for kind, want in slopes.items():
        g = float(jax.grad(lambda c, k=kind: reflectance.distribution(c, mu, k))(jnp.float32(1.0)))
        np.testing.assert_allclose(g, want, rtol=1e-3)
    # Smith's G1 seen along the normal: finite (zero) slope, was NaN (sqrt at 0)
    for kind in ("ggx", "beckmann"):
        g = jax.grad(lambda c, k=kind: reflectance.smith_g1(c, 1.0, mu, k))(jnp.float32(1.0))
        assert np.isfinite(float(g)), kind
    c = np.float32([0.5, 0.9, 0.999, 1.0])  # values as before: exp(-arccos(c)²/μ²)
    np.testing.assert_allclose(
        reflectance.distribution(c, mu),
        np.exp(-(np.arccos(c.astype(np.float64)) ** 2) / mu**2),
        rtol=1e-5,
    )


def test_render_appearance_options_are_applied(tmp_path, capsys):
    """--appearance, --scene-luminance, --display-luminance and --surround were parsed and
    ignored: the image was the plain one whatever they said."""
    from silkjax.io.images import read_image

    f = _maps_folder(tmp_path / "m")
    assert _render(f, tmp_path / "plain.exr") == 0
    argv = ["--appearance", "cam16", "--scene-luminance", "2000", "--surround", "dark"]
    assert _render(f, tmp_path / "cam.exr", *argv) == 0
    assert "cam16 viewing conditions" in capsys.readouterr().out
    a = read_image(tmp_path / "plain.exr", channels=["R", "G", "B"])
    b = read_image(tmp_path / "cam.exr", channels=["R", "G", "B"])
    assert np.all(np.isfinite(b)) and np.abs(a - b).max() > 1e-3
    assert _render(f, tmp_path / "x.png", "--appearance", "cam16", "--scene-luminance", "0") == 1
    assert "--scene-luminance 0: expected an adapting luminance > 0" in capsys.readouterr().err


def test_render_says_how_many_pixels_it_clipped(tmp_path, capsys):
    """An encoded image clips what the display cannot show (a highlight above white, colours
    outside its gamut) silently; the summary line now counts them."""
    from silkjax.io.images import read_image

    f = _maps_folder(tmp_path / "m", beta=np.full((4, 4, 1), 50.0, np.float32))
    assert _render(f, tmp_path / "r.png", "--view", "30,180") == 0  # the mirror direction
    out = capsys.readouterr().out
    assert "16 pixel(s) (100.0 %) outside the display's gamut or above its white, clipped" in out
    assert read_image(tmp_path / "r.png").max() == 1.0
    f2 = _maps_folder(tmp_path / "m2", beta=np.zeros((4, 4, 1), np.float32))
    assert _render(f2, tmp_path / "r2.png") == 0
    assert "clipped" not in capsys.readouterr().out  # a mid grey fits


@pytest.mark.parametrize("method", METHODS)
def test_per_pixel_directions_must_be_unit_vectors(data, method):
    """Per-pixel lights/views (P, J, 3) were never checked: a length-2 light halved the diffuse
    silently, NaN ones made every pixel "too few observations"; a band-less input was an
    IndexError."""
    _native_or_skip(method)
    y, N = data
    Lp = np.broadcast_to(LIGHTS, (P, J, 3)).copy()
    Vp = np.broadcast_to(VIEWS, (P, J, 3)).copy()
    fit.fit_torrance_sparrow(y, Lp, Vp, N, method=method)  # unit: fine
    Lp[2, 5] *= 2.0
    with pytest.raises(ValueError, match=r"`lights`\[2, 5\] has length 2"):
        fit.fit_torrance_sparrow(y, Lp, Vp, N, method=method)
    Vp[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"`views`\[1, 0\] has length nan"):
        fit.fit_torrance_sparrow(y, LIGHTS, Vp, N, method=method)
    with pytest.raises(ValueError, match="no bands"):
        fit.fit_torrance_sparrow(y[:, :, :0], LIGHTS, VIEWS, N, method=method)


def _family_folder(path, roughness, valid):
    """_maps_folder plus a model-family fit's model.exr/params.exr (one candidate, ggx)."""
    import json

    from silkjax.io.images import write_exr

    f = _maps_folder(path, valid=valid)
    chans = ["ggx.diffuse.b0", "ggx.specular.b0", "ggx.roughness"]
    params = np.concatenate(
        [np.full((4, 4, 1), 0.4, np.float32), np.full((4, 4, 1), 0.2, np.float32), roughness],
        axis=2,
    )
    write_exr(f / "model.exr", np.zeros((4, 4, 1), np.float32), ["model"])
    write_exr(f / "params.exr", params, chans)
    doc = json.loads((f / "maps.json").read_text())
    doc["models"] = ["ggx"]
    doc["maps"]["model.exr"] = {"channels": ["model"]}
    doc["maps"]["params.exr"] = {"channels": chans}
    (f / "maps.json").write_text(json.dumps(doc))
    return f


def test_render_refuses_nan_family_parameters_at_valid_pixels(tmp_path, capsys):
    """A NaN in a --model fit's params.exr at a valid pixel was replaced silently by the
    parameter's lower bound (a mirror-sharp GGX lobe); at an invalid pixel it is drawn black."""
    from silkjax.io.images import read_image

    r = np.full((4, 4, 1), 0.3, np.float32)
    r[3, 1] = np.nan
    ok = np.ones((4, 4, 1), np.float32)
    f = _family_folder(tmp_path / "m", r, ok)
    assert _render(f, tmp_path / "r.exr") == 1
    err = capsys.readouterr().err
    assert "params.exr" in err and "ggx.roughness" in err and "x=1, y=3" in err
    ok[3, 1] = 0.0
    f = _family_folder(tmp_path / "m2", r, ok)
    assert _render(f, tmp_path / "r.exr") == 0
    img = read_image(tmp_path / "r.exr", channels=["R", "G", "B"])
    assert np.all(np.isfinite(img)) and np.all(img[3, 1] == 0) and np.all(img[0, 0] > 0)


@pytest.mark.parametrize(
    "kw, what",
    [
        (dict(roughness_grid=[np.inf]), "roughness_grid"),
        (dict(roughness_grid=[0.1, np.nan]), "roughness_grid"),
        (dict(refractive_index=np.inf), "refractive_index"),
        (dict(refractive_index=1e30), "refractive_index"),
    ],
)
def test_non_finite_grid_or_index_is_refused(data, kw, what):
    """An infinite or NaN roughness_grid value gave inf/NaN roughness maps reported as
    converged; n = inf or 1e30 an infinite rms (Fresnel overflow)."""
    y, N = data
    with pytest.raises(ValueError, match=f"`{what}` must"):
        fit.fit_torrance_sparrow(y, LIGHTS, VIEWS, N, **kw)


def test_predict_refuses_non_unit_directions(data):
    """predict took NaN directions (predicting 0) and length-2 ones silently."""
    from silkjax.models import fit_reflectance, predict

    y, N = data
    r = fit_reflectance(y, LIGHTS, VIEWS, N, model="ggx")
    assert np.all(np.isfinite(predict(r, LIGHTS, VIEWS)))
    with pytest.raises(ValueError, match=r"predict: `lights`\[0\] has length nan"):
        predict(r, LIGHTS * np.nan, VIEWS)
    with pytest.raises(ValueError, match=r"predict: `views`\[3\] has length 2"):
        predict(r, LIGHTS, np.concatenate([VIEWS[:3], 2 * VIEWS[3:]]))


@pytest.mark.parametrize(
    "argv, words",
    [
        (["simulate", "sim", "--views", "0"], ["--views", ">= 2"]),  # left a half-written dataset
        (["simulate", "sim", "--noise", "nan"], ["--noise", "finite noise level"]),  # NaN images
        (["simulate", "sim", "--noise", "-1"], ["--noise", "finite noise level"]),
        (["fit", "ds", "--out", "o", "--max-steps", "0"], ["--max-steps", ">= 1"]),
        (["fit", "ds", "--out", "o", "--tile-rows", "-5"], ["--tile-rows", ">= 1"]),
    ],
)
def test_fit_and_simulate_refuse_meaningless_numbers(tmp_path, monkeypatch, capsys, argv, words):
    """Such numbers were accepted: --views 0 failed after writing part of the dataset, --noise
    nan or -1 wrote a dataset silently, --max-steps 0 failed inside the fit."""
    from silkjax_cli.main import main

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(adapting_luminance=0.0), "adapting_luminance"),
        (dict(adapting_luminance=-5.0), "adapting_luminance"),
        (dict(background=0.0), "background"),
    ],
)
def test_viewing_conditions_that_make_nan_are_refused(kw, name):
    """L_A <= 0 or a background of 0 made every colour NaN through the appearance model."""
    import jax.numpy as jnp

    from silkjax import appearance

    white = jnp.asarray([0.9505, 1.0, 1.089])
    xyz = jnp.asarray([[0.2, 0.3, 0.1]])
    assert np.all(
        np.isfinite(appearance.match(xyz, white, appearance.Viewing(), white, appearance.Viewing()))
    )
    with pytest.raises(ValueError, match=f"`{name}` must be finite and > 0"):
        appearance.match(xyz, white, appearance.Viewing(**kw), white, appearance.Viewing())
