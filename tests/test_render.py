"""The reference renderer and the GPU renderer (DESIGN.md §3, "Rendering")."""

from __future__ import annotations

import colour
import jax.numpy as jnp
import numpy as np
import pytest

from silkjax import datasets, render
from silkjax.io.maps import read_maps

E65 = datasets.illuminant("D65")
CMFS = datasets.cmfs()
UP = np.array([0.0, 0.0, 1.0])


def flat(spectra: np.ndarray, beta: float = 0.0) -> render.RenderMaps:
    """Maps of flat patches ``(1, P, 61)`` seen and lit along the normal."""
    P = spectra.shape[1]
    return render.RenderMaps(
        jnp.asarray(spectra, jnp.float32),
        jnp.full((1, P), beta, jnp.float32),
        jnp.full((1, P), 0.2, jnp.float32),
        jnp.full((1, P), 1.55, jnp.float32),
        jnp.tile(jnp.asarray(UP, jnp.float32), (1, P, 1)),
    )


@pytest.mark.parametrize("ill", ["D65", "A", "F11"])
@pytest.mark.parametrize("space", ["srgb", "display-p3"])
def test_white_diffuser_is_display_white(ill, space):
    maps = flat(np.ones((1, 3, 61)))
    rgb = np.asarray(render.render(maps, UP, UP, datasets.illuminant(ill), CMFS, space=space))
    np.testing.assert_allclose(np.round(rgb * 255), 255, atol=1)  # (255, 255, 255) +- 1
    xyz = np.asarray(render.render_xyz(maps, UP, UP, datasets.illuminant(ill), CMFS))
    np.testing.assert_allclose(xyz[..., 1], 1.0, atol=1e-5)  # Y = 1 for the white diffuser


def test_colorchecker_matches_colour_science():
    names, cc = datasets.colorchecker()
    ours = np.asarray(render.render(flat(cc[None]), UP, UP, E65, CMFS))[0]
    shape = colour.SpectralShape(400, 700, 5)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    illum = colour.SDS_ILLUMINANTS["D65"].copy().align(shape)
    # colour-science's colour-managed path: the scene white (the perfect diffuser under D65 on
    # this grid) adapted to sRGB's D65 white with CAT02, as silkjax does
    white = colour.sd_to_XYZ(colour.sd_ones(shape), cmfs, illum, method="Integration") / 100
    theirs = []
    for s in cc:
        sd = colour.SpectralDistribution(dict(zip(range(400, 701, 5), s)))
        xyz = colour.sd_to_XYZ(sd, cmfs, illum, method="Integration") / 100
        theirs.append(
            colour.XYZ_to_sRGB(
                xyz, illuminant=colour.XYZ_to_xy(white), chromatic_adaptation_transform="CAT02"
            )
        )
    theirs = np.clip(np.asarray(theirs), 0, 1)
    lab = lambda rgb: colour.XYZ_to_Lab(colour.sRGB_to_XYZ(rgb))
    de = colour.delta_E(lab(ours), lab(theirs), method="CIE 2000")
    inside = np.all((theirs > 0.001) & (theirs < 0.999), axis=1)  # in gamut: no clipping either way
    assert inside.sum() >= 20
    assert de[inside].max() < 0.1, dict(zip(np.asarray(names)[inside], de[inside]))


def test_chromatic_adaptation_options_and_float64():
    maps = flat(np.full((1, 2, 61), 0.5))
    a = np.asarray(
        render.render(maps, UP, UP, datasets.illuminant("A"), CMFS, adaptation="bradford")
    )
    b = np.asarray(render.render(maps, UP, UP, datasets.illuminant("A"), CMFS, adaptation="cat02"))
    np.testing.assert_allclose(a, b, atol=1e-4)  # a grey stays grey under either transform
    # (coloured patches, where the transforms differ, are compared with colour-science's Bradford
    # and CAT02 in tests/test_adaptation_reference.py)
    # float64 in a fresh process with x64 on from the start: inside the suite a jax.enable_x64
    # block can be handed render's float32 executable (RuntimeProgramInputMismatch)
    code = (
        "import jax; jax.config.update('jax_enable_x64', True)\n"
        "import numpy as np, jax.numpy as jnp\n"
        "from silkjax import datasets, render\n"
        "P = 2; up = np.array([0.0, 0.0, 1.0])\n"
        "m = render.RenderMaps(jnp.full((1, P, 61), 0.5), jnp.zeros((1, P)), jnp.full((1, P), 0.2),"
        " jnp.full((1, P), 1.55), jnp.tile(jnp.asarray(up), (1, P, 1)))\n"
        "rgb = render.render(m, up, up, datasets.illuminant('D65'), datasets.cmfs())\n"
        "print(rgb.dtype, float(rgb.min()), float(rgb.max()))\n"
        # the model family's path (the anisotropic model's evaluate) in float64 too
        "f = render.RenderMaps(m.diffuse, m.specular, m.roughness, m.refractive_index, m.normals,"
        " model=jnp.zeros((1, P), jnp.int32), theta=jnp.tile(jnp.asarray([0.2, 3.0, 0.5]), (1, P, 1)),"
        " weights=jnp.full((1, P, 2), 0.3), models=('anisotropic',))\n"
        "l = np.array([0.3, 0.0, 0.954]); v = np.array([-0.3, 0.1, 0.949])\n"
        "x = render.render(f, l / np.linalg.norm(l), v / np.linalg.norm(v), datasets.illuminant('D65'),"
        " datasets.cmfs(), encode=False)\n"
        "print(x.dtype, bool(np.all(np.isfinite(np.asarray(x)))), float(x.max()))\n"
    )
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    dtype, lo, hi, fdtype, finite, fmax = out.stdout.split()
    assert dtype == "float64" and 0.0 < float(lo) <= float(hi) < 1.0  # a mid grey, encoded
    assert fdtype == "float64" and finite == "True" and float(fmax) > 0.1
    with pytest.raises(ValueError, match="`space` must be one of"):
        render.display_matrix(jnp.ones(3), space="rec2020")


def test_highlight_adds_the_illuminant_colour():
    maps = flat(np.full((1, 1, 61), 0.2), beta=5.0)
    L = np.array([np.sin(0.3), 0.0, np.cos(0.3)])
    V = np.array([-np.sin(0.3), 0.0, np.cos(0.3)])  # mirror direction
    xyz = np.asarray(render.render_xyz(maps, L, V, E65, CMFS))[0, 0]
    white = E65 @ CMFS / np.sum(E65 * CMFS[:, 1])
    diffuse = 0.2 * np.cos(0.3) * white
    extra = xyz - diffuse
    np.testing.assert_allclose(extra / extra[1], white / white[1], rtol=1e-4)  # neutral sheen


def _render_maps(m) -> render.RenderMaps:
    return render.RenderMaps.from_maps(m)


@pytest.mark.parametrize(
    "light, ill, space", [((30, 0), "D65", "srgb"), ((50, 120), "A", "display-p3")]
)
def test_gpu_render_equals_the_reference_on_the_demo_maps(synthetic_fit, light, ill, space):
    from silkjax.viewer import GPURenderer

    m = read_maps(synthetic_fit[0])
    t, p = np.radians(light)
    L = np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
    E = datasets.illuminant(ill)
    ref = np.asarray(render.render(_render_maps(m), L, UP, E, CMFS, space=space))
    g = GPURenderer.from_maps(m)
    gpu = g.render(L, UP, E, CMFS, space=space)
    g.release()
    q = lambda x: np.round(np.clip(x, 0, 1) * 255)
    diff = np.abs(q(gpu) - q(ref))
    assert diff.mean(axis=(0, 1)).max() <= 1.0 and diff.max() <= 3, (
        diff.mean(axis=(0, 1)),
        diff.max(),
    )
    assert ref.std() > 0.02  # a real image, not a flat one


def test_cli_render(synthetic_fit, tmp_path, capsys):
    from silkjax.io.images import read_image
    from silkjax_cli.main import main

    out = tmp_path / "r.png"
    assert (
        main(
            [
                "render",
                str(synthetic_fit[0]),
                "--illuminant",
                "F11",
                "--light",
                "40,30",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert read_image(out).shape == (64, 64, 3)
    exr = tmp_path / "r.exr"
    assert (
        main(["render", str(synthetic_fit[0]), "--gpu", "--space", "linear", "--out", str(exr)])
        == 0
    )
    assert read_image(exr, channels=["R", "G", "B"]).shape == (64, 64, 3)
    assert (
        main(
            [
                "render",
                str(synthetic_fit[0]),
                "--illuminant",
                "Z99",
                "--out",
                str(tmp_path / "x.png"),
            ]
        )
        == 1
    )
    assert "not a file and not one of" in capsys.readouterr().err


@pytest.mark.parametrize("model", ["cam16", "ciecam02"])
@pytest.mark.parametrize("surround", ["average", "dim", "dark"])
def test_appearance_models_match_colour_science(model, surround):
    from silkjax import appearance

    names, cc = datasets.colorchecker()
    w = E65 @ CMFS / np.sum(E65 * CMFS[:, 1])
    xyz = cc @ (E65[:, None] * CMFS) / np.sum(E65 * CMFS[:, 1])
    v = appearance.Viewing(318.31, 20.0, surround)
    J, C, h = (np.asarray(a) for a in appearance.forward(jnp.asarray(xyz), w, v, model=model))
    conds = (
        colour.VIEWING_CONDITIONS_CAM16 if model == "cam16" else colour.VIEWING_CONDITIONS_CIECAM02
    )
    fn = colour.XYZ_to_CAM16 if model == "cam16" else colour.XYZ_to_CIECAM02
    ref = fn(xyz * 100, w * 100, 318.31, 20.0, conds[surround.capitalize()])
    np.testing.assert_allclose(J, ref.J, atol=1e-3)
    np.testing.assert_allclose(C, ref.C, atol=1e-3)
    chromatic = ref.C > 2  # hue is meaningless for the greys
    np.testing.assert_allclose(h[chromatic], ref.h[chromatic], atol=1e-2)
    back = np.asarray(appearance.inverse(J, C, h, w, v, model=model))
    np.testing.assert_allclose(back, xyz, atol=1e-5)


def test_viewing_conditions_change_the_rendering():
    from silkjax import appearance

    _, cc = datasets.colorchecker()
    maps = flat(cc[None])
    same = (appearance.Viewing(64, 20, "average"), appearance.Viewing(64, 20, "average"))
    plain = np.asarray(render.render(maps, UP, UP, E65, CMFS, adaptation="cat02"))
    matched = np.asarray(render.render(maps, UP, UP, E65, CMFS, viewing=same))
    np.testing.assert_allclose(matched, plain, atol=2e-3)  # identical conditions: nothing to do
    # different conditions: compared with colour-science's CAM16/CIECAM02 forward and inverse
    # models in tests/test_adaptation_reference.py


def test_cloth_mesh_render(synthetic_fit):
    from silkjax import photometric
    from silkjax.viewer import GPURenderer

    m = read_maps(synthetic_fit[0])
    h = np.asarray(photometric.height_from_normals(jnp.asarray(m["normals"])))
    g = GPURenderer.from_maps(m, height=(h - h.min()) / 64)
    V = np.array([0.0, -np.sin(0.6), np.cos(0.6)])
    L = np.array([np.sin(0.7), 0.0, np.cos(0.7)])
    flat_img = g.render_mesh(L, V, E65, CMFS, drape=0.0)
    draped = g.render_mesh(L, V, E65, CMFS, drape=0.1, folds=2.0)
    g.release()
    for img in (flat_img, draped):
        assert np.all(np.isfinite(img)) and 0.3 < (img.sum(axis=2) > 0).mean() < 1.0
    # the shading itself is compared with the reference renderer at the image centre in
    # tests/test_render_gpu_views.py (flat and draped)


def test_viewer_state():
    from silkjax_cli.view import ILLUMINANTS, SPACES, ViewerState

    s = ViewerState()
    s.drag(40, 20)
    assert s.light == [pytest.approx(41.0), pytest.approx(20.0)]
    s.drag(0, 1000)
    assert s.light[0] == 85.0  # never below the horizon
    s.drag(30, 0, right=True)
    assert s.view[1] == pytest.approx(-75.0)
    for k in "IISC+":
        s.key(k)
    assert ILLUMINANTS[s.illuminant] == ILLUMINANTS[2] and SPACES[s.space] == "display-p3"
    assert s.cloth and s.drape == pytest.approx(0.08)
    assert "fps" in s.title(30.0) and s.running
    s.key("ESCAPE")
    assert not s.running


def test_viewer_window_under_a_virtual_display(synthetic_fit, tmp_path):
    import shutil
    import subprocess
    import sys

    if shutil.which("xvfb-run") is None:
        pytest.skip("xvfb-run not installed (./dev installs it when run as root)")
    shot = tmp_path / "view.png"
    code = (
        "import sys; from silkjax_cli.main import main; "
        f"sys.exit(main(['view', {str(synthetic_fit[0])!r}, '--frames', '5', '--screenshot', "
        f"{str(shot)!r}, '--keys', 'CI']))"
    )
    r = subprocess.run(
        ["xvfb-run", "-a", "-s", "-screen 0 640x480x24", sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "5 frames" in r.stdout and "cloth" in r.stdout
    from silkjax.io.images import read_image

    img = read_image(shot, colorspace="linear")
    assert img.shape[2] == 3 and img.max() > 0.05


def _with_model_maps(src, dst, models, *, bad_index=False):
    """A copy of the fit folder `src` with the model maps a ``--model`` fit writes
    (``model.exr``, ``params.exr``, maps.json's ``models``), every pixel's model drawn among
    `models` and its parameters within the test ranges of test_render_gpu_views."""
    import json
    import shutil

    from test_render_gpu_views import FAMILY_RANGES

    from silkjax.io.images import write_exr
    from silkjax.models import MODELS
    from silkjax.pipeline.reflection import param_channels

    shutil.copytree(src, dst)
    doc = json.loads((dst / "maps.json").read_text())
    H, W = read_maps(src)["mu"].shape
    bands = ("b0", "b1", "b2")
    rng = np.random.default_rng(1)
    cols = []
    for name in models:
        for t in MODELS[name].terms:
            cols.append(rng.uniform(0.1, 0.6, (H, W, len(bands) if t.per_band else 1)))
        cols += [rng.uniform(lo, hi, (H, W, 1)) for lo, hi in FAMILY_RANGES[name]]
    chans = param_channels(models, bands)
    idx = rng.integers(0, len(models), (H, W)).astype(np.float32)
    if bad_index:
        idx[3, 5] = len(models)
    write_exr(dst / "model.exr", idx[..., None], ["model"])
    write_exr(dst / "params.exr", np.concatenate(cols, axis=-1).astype(np.float32), list(chans))
    doc["maps"]["model.exr"] = {"channels": ["model"], "content": "model index"}
    doc["maps"]["params.exr"] = {"channels": list(chans), "content": "parameters"}
    doc["models"] = list(models)
    (dst / "maps.json").write_text(json.dumps(doc))
    return dst


def test_cli_render_of_model_family_maps(synthetic_fit, tmp_path, capsys):
    """`silkjax render` of a ``--model`` fit's maps: JAX reference and --gpu agree to 1/255,
    the models' lobes change the image against the paper's maps, a bad model.exr is one line."""
    from silkjax.io.images import read_image
    from silkjax_cli.main import main

    models = ("paper", "ggx_fresnel", "sheen", "anisotropic")
    fam = _with_model_maps(synthetic_fit[0], tmp_path / "fam", models)
    m = read_maps(fam)
    assert m["model_maps"]["models"] == list(models)
    imgs = {}
    for gpu in (False, True):
        out = tmp_path / f"r{int(gpu)}.exr"
        args = ["render", str(fam), "--light", "40,30", "--view", "35,200", "--out", str(out)]
        assert main(args + ["--space", "linear"] + (["--gpu"] if gpu else [])) == 0
        imgs[gpu] = read_image(out, channels=["R", "G", "B"])
    np.testing.assert_allclose(imgs[True], imgs[False], rtol=1e-3, atol=1e-4)
    paper = tmp_path / "paper.exr"
    args = ["render", str(synthetic_fit[0]), "--light", "40,30", "--view", "35,200"]
    assert main(args + ["--space", "linear", "--out", str(paper)]) == 0
    assert np.abs(read_image(paper, channels=["R", "G", "B"]) - imgs[False]).mean() > 0.01
    bad = _with_model_maps(synthetic_fit[0], tmp_path / "bad", models, bad_index=True)
    capsys.readouterr()
    assert main(["render", str(bad), "--out", str(tmp_path / "x.png")]) == 1
    err = capsys.readouterr().err
    assert "model.exr" in err and "outside 0..3" in err and not (tmp_path / "x.png").exists()


# ----------------------------------------------------------------------------------------------
# Coloured highlights (per-band weights through the spectral calibration)

WL = np.arange(400, 701, 5.0)
RED = 0.1 + 0.8 / (1 + np.exp(-(WL - 590) / 15))  # a red tint, reflectance factor
L30 = np.array([np.sin(0.3), 0.0, np.cos(0.3)])
V30 = np.array([-np.sin(0.3), 0.0, np.cos(0.3)])  # mirror direction: the highlight


def _xy(xyz):
    return xyz[..., :2] / xyz.sum(axis=-1, keepdims=True)


def _tint_maps(path: str, spec: np.ndarray, *, model: str = "paper_per_band") -> dict:
    """Flat maps ``(1, P)`` in the basis of the six-band calibration of test_render_gpu_views,
    a grey diffuse (band values 0.3) and non-diffuse weights `spec` ``(P, 6)``: through the
    model family (`path` ``"family"``, `model`) or as a per-band β (``"ts"``)."""
    from test_render_gpu_views import TINT_BANDS, tint_calibration

    from silkjax.models import MODELS
    from silkjax.pipeline.reflection import param_channels

    cal, _ = tint_calibration()
    P = spec.shape[0]
    d = np.full((P, 6), 0.3)
    coef = np.concatenate([d, np.ones((P, 1))], axis=1) @ cal.weights
    m = {
        "coefficients": coef[None].astype(np.float32),
        "mean": np.asarray(cal.mean),
        "basis": np.asarray(cal.basis),
        "beta": spec.mean(axis=-1)[None].astype(np.float32),
        "mu": np.full((1, P), 0.15, np.float32),
        "n": np.full((1, P), 1.55, np.float32),
        "normals": np.tile(np.float32(UP), (1, P, 1)),
        "distribution": "gaussian",
        "calibration": cal,
    }
    if path == "ts":
        m.update(beta_bands=spec[None].astype(np.float32), bands=TINT_BANDS)
        return m
    row = []
    for c in param_channels((model,), TINT_BANDS):
        term, band = (c.split(".") + [""])[1:3]
        if term == "diffuse":
            row.append(np.full(P, 0.3))
        elif any(t.name == term for t in MODELS[model].terms):
            row.append(spec[:, TINT_BANDS.index(band)] if band else spec.mean(axis=-1))
        else:
            row.append(np.full(P, 0.15))  # roughness
    m["model_maps"] = {
        "models": [model],
        "model": np.zeros((1, P), np.int32),
        "channels": list(param_channels((model,), TINT_BANDS)),
        "params": np.stack(row, axis=-1)[None].astype(np.float32),
    }
    return m


@pytest.mark.parametrize("path", ["family", "ts"])
def test_coloured_highlight_takes_the_colour_of_its_band_weights(path):
    """A highlight whose six band weights are what the camera reads on a red tint (β 0.6 ×
    the red reflectance): rendered with its spectral tint, the highlight's chromaticity lands
    near the tint's own (the red under D65), far from the neutral render's (the illuminant's);
    with the calibration taken away it is the neutral render, with a note saying why."""
    from test_render_gpu_views import tint_calibration

    _, sens = tint_calibration()
    w = 0.6 * (RED * E65) @ sens / (E65 @ sens)  # (6,) reflectance factors relative to white
    m = _tint_maps(path, np.stack([w, w]))
    tinted = render.RenderMaps.from_maps(m)
    assert render.tint_note(m).startswith("coloured highlights") and bool(tinted.coloured.all())
    neutral = render.RenderMaps.from_maps({**m, "calibration": None})
    assert neutral.tint is None
    assert "no spectral calibration" in render.tint_note({**m, "calibration": None})
    dark = render.RenderMaps.from_maps(
        {**_tint_maps(path, 0 * np.stack([w, w])), "calibration": None}
    )
    base = np.asarray(render.render_xyz(dark, L30, V30, E65, CMFS))[0, 0]
    hi_t, hi_n = (
        np.asarray(render.render_xyz(r, L30, V30, E65, CMFS))[0, 0] - base
        for r in (tinted, neutral)
    )
    truth = _xy(RED @ (E65[:, None] * CMFS))
    white = _xy(E65 @ CMFS)
    np.testing.assert_allclose(_xy(hi_n), white, atol=1e-4)  # today's rule: neutral
    assert np.linalg.norm(_xy(hi_n) - truth) > 0.1
    assert np.linalg.norm(_xy(hi_t) - truth) < 0.01, (_xy(hi_t), truth)
    assert hi_t[1] > 0.2 * hi_n[1]  # a highlight still (its luminance of the same order)


def test_shared_weights_render_bit_for_bit_as_before():
    """Shared (one-β) or equal band weights: nothing is tinted, the render is the neutral one
    bit for bit, with or without a calibration; in a map with coloured pixels the other pixels
    are unchanged bit for bit too."""
    w = np.array([[0.4] * 6, [0.1, 0.2, 0.3, 0.5, 0.7, 0.9]])
    for path, model in (("family", "paper"), ("family", "ggx"), ("ts", None)):
        m = _tint_maps(path, w[[0, 0]], model=model or "paper")
        a, b = (render.RenderMaps.from_maps(x) for x in (m, {**m, "calibration": None}))
        assert a.tint is None and b.tint is None and render.tint_note(m) == ""
        np.testing.assert_array_equal(
            np.asarray(render.render(a, L30, V30, E65, CMFS)),
            np.asarray(render.render(b, L30, V30, E65, CMFS)),
        )
        if model == "paper":
            continue  # one β: nothing can be coloured
        m = _tint_maps(path, w, model=model or "paper")
        a, b = (render.RenderMaps.from_maps(x) for x in (m, {**m, "calibration": None}))
        assert np.asarray(a.coloured).tolist() == [[False, True]]
        x, y = (np.asarray(render.render(r, L30, V30, E65, CMFS)) for r in (a, b))
        np.testing.assert_array_equal(x[0, 0], y[0, 0])
        assert np.abs(x[0, 1] - y[0, 1]).max() > 0.005  # and the coloured one changes


def test_spectral_tints_neutral_is_exact_and_never_negative():
    from test_render_gpu_views import TINT_BANDS, tint_calibration

    cal, _ = tint_calibration()
    s_w = render.white_estimate(cal, cal.mean, cal.basis)
    assert np.ptp(s_w) > 0.05  # the estimate of the white is not flat: the division matters
    vecs = np.concatenate([np.asarray(cal.mean)[:, None], np.asarray(cal.basis)], axis=1)
    w = np.array(
        [
            [[0.1, 0.3, 0.2, 0.6, 0.9, 0.4], [0.5] * 6],  # coloured term, equal one
            [[2.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0] * 6],  # saturated violet: estimate < 0
            [[0.3] * 6, [0.2] * 6],  # all equal: not coloured
        ]
    )
    tint, coloured = render.spectral_tints(w, cal, TINT_BANDS)
    assert tint.shape == (3, 2, 6) and coloured.tolist() == [True, True, False]
    spec = tint @ vecs.T / s_w  # (3, 2, 61) the terms' spectral weights
    np.testing.assert_allclose(spec[0, 1], 0.5, rtol=1e-5)  # equal weights: exactly the value
    np.testing.assert_allclose(spec[2], np.broadcast_to([[0.3], [0.2]], (2, 61)), rtol=1e-5)
    assert spec.min() >= -1e-6 and spec[1, 0].min() < 1e-3  # desaturated just enough
    raw = 2.0 * (np.asarray(cal.mean) + vecs[:, 1:] @ (np.eye(7)[0] @ cal.weights)) / s_w
    assert raw.min() < 0  # the raw estimate does dip below 0 (the check above can fail)
    # band order follows the names: the same weights listed in reverse give the same tint
    back, _ = render.spectral_tints(w[..., ::-1], cal, TINT_BANDS[::-1])
    np.testing.assert_allclose(back, tint, rtol=1e-6, atol=1e-7)
    # the tints take silkjax.spectral's features on the host: NumPy in float64, the same
    # columns as the JAX path a calibration is fitted with
    import jax.numpy as jnp

    from silkjax.spectral import features

    x = np.random.default_rng(0).uniform(0, 1, (4, 6))
    f = features(x, 2)
    assert isinstance(f, np.ndarray) and f.dtype == np.float64 and f.shape == (4, 6 + 1 + 21)
    np.testing.assert_allclose(f, np.asarray(features(jnp.asarray(x), 2)), rtol=1e-6, atol=1e-7)


def test_tint_falls_back_to_neutral_with_a_note():
    from test_render_gpu_views import tint_calibration

    w = np.array([[0.1, 0.2, 0.3, 0.5, 0.7, 0.9]] * 2)
    m = _tint_maps("family", w, model="ggx")
    cal = m["calibration"]
    cases = {
        "no spectral calibration": {**m, "calibration": None},
        "calibration bands": {**m, "calibration": cal.__class__(
            *[getattr(cal, f) for f in ("mean", "basis", "weights", "noise_std", "ridge",
              "loo_rmse", "loo_gfc", "loo_delta_e", "loo_rmse_noisy", "loo_table",
              "ridge_grid")], bands=tuple("rgbcmy"), degree=1)},
        "basis is not the maps'": {**m, "calibration": tint_calibration(4)[0]},
        "calibration.json: schema": {**m, "calibration_note": "calibration.json: schema"},
    }  # fmt: skip
    for why, maps in cases.items():
        r, note = render.RenderMaps.from_maps(maps), render.tint_note(maps)
        assert r.tint is None and note.startswith("highlights neutral") and why in note, note


def test_cli_render_of_a_per_band_beta_fit(synthetic_fit, tmp_path, capsys):
    """`silkjax render` of a per-band β fit (the demo fit's β given a reddish tint over the
    open/comb R, G, B bands): the calibration.json of the fit folder tints the highlight (the
    printed line says so), reddening it against the neutral band-mean render; JAX and --gpu
    within 1/255; without calibration.json it renders neutral and says why."""
    import json
    import shutil

    from silkjax.io.images import read_image, write_exr
    from silkjax_cli.main import main

    src = synthetic_fit[0]
    fam = tmp_path / "pb"
    shutil.copytree(src, fam)
    doc = json.loads((fam / "maps.json").read_text())
    bands = doc["bands"]
    beta = read_image(fam / "beta.exr", channels=["beta"])
    tint = np.array([{"R": 1.5, "G": 0.8, "B": 0.5}[b[-1]] for b in bands])
    chans = [f"beta.{b}" for b in bands]
    write_exr(fam / "beta.exr", (beta * tint / tint.mean()).astype(np.float32), chans, force=True)
    doc["maps"]["beta.exr"]["channels"] = chans
    doc["specular"] = "per_band"
    (fam / "maps.json").write_text(json.dumps(doc))
    view = ["--light", "30,0", "--view", "30,180"]  # the mirror direction: the highlight

    def run(folder, name, *extra):
        capsys.readouterr()
        out = tmp_path / name
        assert main(["render", str(folder), *view, "--out", str(out), *extra]) == 0
        # as stored: the PNG's 8-bit codes, the EXR's linear values
        return read_image(out, colorspace="linear"), capsys.readouterr().out

    jax_img, said = run(fam, "t.png")
    assert "coloured highlights" in said, said
    gpu_img, said_gpu = run(fam, "g.png", "--gpu")
    assert "coloured highlights" in said_gpu
    assert np.abs(np.round(gpu_img * 255) - np.round(jax_img * 255)).max() <= 1
    tinted, _ = run(fam, "t.exr", "--space", "linear")
    plain, said_plain = run(src, "p.exr", "--space", "linear")
    assert "highlights" not in said_plain  # a shared β: nothing to say
    hi = plain.sum(axis=-1) > np.quantile(plain.sum(axis=-1), 0.9)  # the highlight's pixels
    redder = (tinted[..., 0] - tinted[..., 2]) - (plain[..., 0] - plain[..., 2])
    assert redder[hi].mean() > 0.02, redder[hi].mean()
    (fam / "calibration.json").unlink()
    neutral, said_n = run(fam, "n.exr", "--space", "linear")
    assert "highlights neutral" in said_n and "no calibration.json" in said_n, said_n
    np.testing.assert_allclose(neutral, plain, rtol=1e-4, atol=1e-5)  # the band mean: β
