"""`silkjax fit --normals refine` and `--model NAME|auto` (issues 13 item 4, 17 item 2) on small
synthetic captures: recovery of the truth, the model maps, the held-out check, bad options."""

from __future__ import annotations

import contextlib
import json
import os

import numpy as np
import pytest

from silkjax.io.images import read_image
from silkjax.pipeline import FitSettings, PipelineError, fit_capture
from silkjax.pipeline.recovery import recovery
from silkjax_cli.main import main

SIZE = 32
TILE_ROWS = 16


@pytest.fixture(scope="module")
def dyed_captures(tmp_path_factory):
    """32x32 woven silk captures (32 views, 12 photometric-stereo lights), by dye."""
    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    root = tmp_path_factory.mktemp("dyed")
    out = {}
    for dye in ("white", "grey", "colour"):
        d = root / dye
        write_synthetic_capture(d, SimulationOptions(SIZE, SIZE, views=32, dye=dye))
        out[dye] = d
    return out


def _fit(cap, out, draw=True, **kw):
    """fit_capture, then recovery; ``draw=False``: the report's figures are built, not drawn
    (conftest.figures_not_drawn; its report.html and preview files are still written)."""
    from conftest import figures_not_drawn

    with contextlib.nullcontext() if draw else figures_not_drawn():
        fit_capture(cap, out, FitSettings(tile_rows=TILE_ROWS, **kw))
    return recovery(str(cap), str(out))


@pytest.fixture(scope="module")
def default_fit(dyed_captures, tmp_path_factory):
    """The default run (photometric-stereo normals, the paper's model) of a dyed capture, made
    once per dye on first use: ``default_fit(dye) -> (folder, recovery)``."""
    root = tmp_path_factory.mktemp("default")
    done = {}

    def get(dye):
        if dye not in done:
            # the paper's default run: its report is drawn in full by the suite's synthetic_fit
            done[dye] = (root / dye, _fit(dyed_captures[dye], root / dye, draw=False))
        return done[dye]

    return get


@pytest.mark.parametrize("dye", ["white", "grey", "colour"])
def test_refined_normals_recover_the_truth(dyed_captures, default_fit, tmp_path, dye):
    """Issue 17 must-show: on white and grey silk (no chroma for SUV) the sheen tilts robust
    grey photometric stereo by >= 10 deg; refined inside the reflection fit the normals are
    within 2 deg (mean); the coloured sample does not get worse; neither do beta and mu."""
    cap = dyed_captures[dye]
    ps = default_fit(dye)[1]
    # the refined run's report drawn in full once (white), built but not drawn for the others
    ref = _fit(cap, tmp_path / "refine", draw=dye == "white", normals="refine")
    print(f"\n{dye}: photometric {ps['normal_error_mean_deg']:.2f} deg, refine {ref['normal_error_mean_deg']:.2f} deg; beta {ps['beta_rel_err_median']:.4f} -> {ref['beta_rel_err_median']:.4f}; mu {ps['mu_rel_err_median']:.4f} -> {ref['mu_rel_err_median']:.4f}")  # fmt: skip
    # measured (32 px): photometric stereo 10.0 (white), 15.5 (grey), 11.8 deg (colour, SUV);
    # refined 0.05 deg on each; beta/mu median errors 34-45 % / 65-129 % -> 0.3-0.4 % / 0.2 %
    assert ref["normal_error_mean_deg"] <= 2.0
    assert ref["normal_error_mean_deg"] <= ps["normal_error_mean_deg"] + 0.05
    assert ref["normal_error_p95_deg"] <= ps["normal_error_p95_deg"] + 0.1
    for k in ("beta_rel_err_median", "mu_rel_err_median"):
        assert ref[k] <= 1.05 * ps[k] + 0.002, k
    assert ref["valid_fraction"] >= ps["valid_fraction"] - 0.01
    # the refined normals are unit vectors and the standard errors are in normal_std.exr
    N = read_image(os.path.join(tmp_path / "refine", "normals.exr"), channels=("N.x", "N.y", "N.z"))
    assert np.allclose(np.linalg.norm(N, axis=-1), 1.0, atol=1e-4)
    s = read_image(os.path.join(tmp_path / "refine", "normal_std.exr"), channels=("normal_std",))
    assert np.all(np.isfinite(s)) and np.all(s >= 0) and np.median(s) > 0
    # held-out views (every 4th, left out of a refit) are predicted to about the noise (0.5 %
    # of full scale, reflectance factors ~0.1..10 at the highlight), where photometric
    # stereo's normals alone predicted them (the paper's model refitted by the family) worse
    out = tmp_path / "refine"
    hch = json.loads((out / "maps.json").read_text())["maps"]["heldout.exr"]["channels"]
    ho = read_image(str(out / "heldout.exr"), channels=tuple(hch))[..., 0]
    valid = read_image(str(out / "valid.exr"), channels=("valid",))[..., 0] > 0.5
    print(f"{dye}: held-out RMS median {np.median(ho[valid]):.4f}")
    assert np.median(ho[valid]) < 0.02
    assert "held-out check" in (out / "report.html").read_text()


def test_model_maps_and_held_out_check(dyed_captures, tmp_path):
    """--model with two candidates: model.exr indexes maps.json's models, params.exr has every
    candidate's parameters, fibre.exr the anisotropic model's direction; the held-out check is in
    heldout.exr and report.html; the paper's default run writes none of them."""
    cap = dyed_captures["grey"]
    out = tmp_path / "aniso"
    fit_capture(cap, out, FitSettings(tile_rows=TILE_ROWS, model="paper,anisotropic"))
    meta = json.loads((out / "maps.json").read_text())
    assert meta["models"] == ["paper", "anisotropic"]
    for name in ("model.exr", "params.exr", "heldout.exr", "fibre.exr", "normal_std.exr"):
        assert name in meta["maps"], name
        ch = meta["maps"][name]["channels"]
        a = read_image(str(out / name), channels=tuple(ch))
        assert a.shape == (SIZE, SIZE, len(ch)) and np.all(np.isfinite(a)), name
    assert "anisotropic.fibre_angle" in meta["model_params"]
    idx = read_image(str(out / "model.exr"), channels=("model",))[..., 0]
    assert set(np.unique(idx)) <= {0.0, 1.0}
    ch = meta["maps"]["params.exr"]["channels"]
    assert "paper.roughness" in ch and "anisotropic.elongation" in ch
    P = read_image(str(out / "params.exr"), channels=tuple(ch))
    # the chosen model fills mu.exr: the paper's roughness where the paper was chosen
    mu = read_image(str(out / "mu.exr"))[..., 0]
    sel = idx == 0
    assert sel.any()
    assert np.allclose(mu[sel], P[..., ch.index("paper.roughness")][sel], rtol=1e-5)
    fib = read_image(str(out / "fibre.exr"), channels=("fibre_angle",))[..., 0]
    assert np.all(fib[idx == 0] == -1.0)
    assert np.all((fib[idx == 1] >= 0) & (fib[idx == 1] <= np.pi))
    hch = meta["maps"]["heldout.exr"]["channels"]
    assert hch[0] == "rms" and len(hch) == 1 + 32 // 4
    ho = read_image(str(out / "heldout.exr"), channels=tuple(hch))
    assert np.all(ho >= 0)
    html = (out / "report.html").read_text()
    assert "held-out check" in html and os.path.isfile(out / "previews" / "heldout.png")


def test_default_run_writes_no_model_maps(default_fit):
    out, _ = default_fit("white")
    meta = json.loads((out / "maps.json").read_text())
    assert meta["model"] == "paper" and "models" not in meta
    assert not any(os.path.exists(out / n) for n in ("model.exr", "params.exr", "heldout.exr"))


def test_bad_model_options_stop_before_writing(dyed_captures, tmp_path, capsys):
    cap = dyed_captures["white"]
    with pytest.raises(PipelineError, match="unknown model 'nope'"):
        fit_capture(cap, tmp_path / "a", FitSettings(model="ggx,nope"))
    assert not (tmp_path / "a").exists()
    with pytest.raises(PipelineError, match="--normals"):
        fit_capture(cap, tmp_path / "b", FitSettings(normals="guess"))
    with pytest.raises(PipelineError, match="ggx_ior"):
        fit_capture(cap, tmp_path / "c", FitSettings(model="ggx", fit_refractive_index=True))
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    rc = main(["fit", str(cap), "--out", str(tmp_path / "d"), "--model", "nope", "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "unknown model 'nope'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "d").exists()
