"""The anisotropic sample through the perspective camera (silkjax simulate --projection
perspective --reflection anisotropic): its rectified frames against the model, a per-pixel fit.

Its own capture, so a file of its own: xdist's ``--dist loadfile`` can run it beside
test_perspective_capture.py (which shares one isotropic capture and two fits)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

from silkjax.io.capture import read_capture  # noqa: E402

ANISO_RIG = {"calibration_shots": 8, "frame_px": (360, 240), "marker_mm": 9.0}
"""The test rig's camera over a 32x32 grid (cells of 1.2 mm, ~3.3 camera px per cell at the
nadir), for the anisotropic sample's own capture: its frames are rectified and fitted per
pixel here, not run through the whole `silkjax fit` (82 s on this capture with 16 views)."""
ANISO_VIEWS = 12


@pytest.fixture(scope="session")
def aniso_capture(tmp_path_factory):
    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    out = tmp_path_factory.mktemp("perspective_aniso") / "capture"
    o = SimulationOptions(
        32, 32, views=ANISO_VIEWS, ps_lights=3, projection="perspective", rig=ANISO_RIG,
        reflection="anisotropic", seed=1,
    )  # fmt: skip
    return out, write_synthetic_capture(out, o)


def test_anisotropic_perspective_capture_renders_the_models_sheen(aniso_capture):
    """The anisotropic sample through the perspective camera: truth/sheen.exr as the rectified
    simulator writes it; the rectified frames match the anisotropic model (its own evaluate)
    at each pixel's own light and view direction, with each cell's fibre angle in the tangent
    frame the fit uses (the fibre turned by 90 deg does not match); and a per-pixel fit of the
    rectified views with the anisotropic model recovers the fibre angle."""
    import jax
    import jax.numpy as jnp

    from silkjax import fit, synthetic
    from silkjax.io.rectify_capture import Rectifier, measure_lamp_profile
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene, read_truth
    from silkjax.models import MODELS, make_frame
    from silkjax.pipeline import FitSettings
    from silkjax.pipeline.reflection import held_out_check, held_out_views

    out, summary = aniso_capture
    assert summary["reflection"] == "anisotropic"
    assert summary["truth"]["sheen"]["maps"] == "truth/sheen.exr"
    truth = read_truth(out)
    s = synthetic.woven_sample(32, 32, seed=1, reflection="anisotropic")
    np.testing.assert_allclose(truth["fibre_angle"], s.fibre_angle, atol=1e-6)
    assert "anisotropic sheen" in (out / "capture.toml").read_text()
    cap = read_capture(out)
    diffuse = SyntheticScene(SimulationOptions(32, 32, seed=1)).diffuse[..., :3]
    near = Rectifier(cap)
    near.profile = measure_lamp_profile(near)
    m = MODELS["anisotropic"]
    one = lambda n, t, l, v: m.evaluate(t, make_frame(n, l[None], v[None]))[0]  # noqa: E731
    terms = jax.jit(jax.vmap(one))
    N = truth["normals"].reshape(-1, 3).astype(np.float32)

    def model(fibre, L, V):
        th = np.stack([truth["roughness"], truth["elongation"], fibre], -1).reshape(-1, 3)
        T = np.asarray(terms(N, jnp.asarray(th, jnp.float32), L.reshape(-1, 3), V.reshape(-1, 3)))
        T = T.reshape(32, 32, 2)
        return diffuse * T[..., :1] + (truth["specular"] * T[..., 1])[..., None]

    ys, ws, Ls, Vs, spec, e_true, e_lobe, e_turned = ([] for _ in range(8))
    for g in cap.sample_geometries():
        v = near.view(g["open"])
        assert v.source == "markers" and v.usable.mean() > 0.9
        L, V = v.light.astype(np.float32), v.view.astype(np.float32)
        ref = model(truth["fibre_angle"], L, V)
        turned = model(truth["fibre_angle"] + np.pi / 2, L, V)
        k = v.usable & (ref.mean(-1) > 0.02)
        e_true.append(np.median(np.abs(v.rho - ref)[k] / ref[k]))
        # where the sheen is a good part of the signal, turning the fibre changes it
        lobe = k & (np.abs(turned - ref).mean(-1) > 0.2 * ref.mean(-1))
        if lobe.sum() > 20:
            e_lobe.append(np.median(np.abs(v.rho - ref)[lobe] / ref[lobe]))
            e_turned.append(np.median(np.abs(v.rho - turned)[lobe] / turned[lobe]))
        ys.append(v.rho), ws.append(v.usable), Ls.append(L), Vs.append(V)
        spec.append(np.where(v.usable, (ref - diffuse * np.clip(L[..., 2:], 0, 1)).mean(-1), 0))
    # measured: median relative error 0.6-1.5 % in every view, 0.5-2.3 % on the sheen pixels,
    # where the fibre turned by 90 deg is off by 29-72 %
    assert np.median(e_true) < 0.03, e_true
    assert len(e_turned) >= 6 and np.median(e_turned) > 10 * np.median(e_lobe), (e_lobe, e_turned)
    # per pixel, the anisotropic model fitted to the rectified views (per-pixel directions,
    # the true normals) recovers the fibre angle where the sheen was seen
    stack = lambda a: np.stack([x.reshape(32 * 32, *x.shape[2:]) for x in a], 1)  # noqa: E731
    y, w, L, V = stack(ys), stack(ws), stack(Ls), stack(Vs)
    seen = (stack(spec).max(1) > 0.1) & (w.sum(1) >= ANISO_VIEWS - 2)
    sel = np.random.default_rng(0).permutation(np.flatnonzero(seen))[:64]
    assert sel.size == 64
    wb = np.repeat(w[sel, :, None], 3, axis=2).astype(np.float32)
    y, L, V, N = y[sel].astype(np.float32), L[sel], V[sel], N[sel]
    # the pipeline's call (silkjax.pipeline.reflection), so that its held-out check below
    # reuses the compiled fit
    kw = dict(max_steps=100, chunk_size=64, paper_fast_path=False)
    r = fit.fit_reflectance(y, L, V, N, model="anisotropic", weights=wb, **kw)
    psi = np.asarray(r.params["anisotropic"]["fibre_angle"], np.float64)
    d = np.abs(np.mod(psi - truth["fibre_angle"].reshape(-1)[sel] + np.pi / 2, np.pi) - np.pi / 2)
    # measured: 0.43 deg median (75th percentile 1.15 deg) over 64 of the 432 pixels whose sheen
    # reaches 0.1 in some view; recovery's target (FIBRE_THRESHOLD_DEG) is 3 deg
    assert np.degrees(np.median(d)) <= 1.5, np.degrees(np.median(d))
    # `silkjax fit --model` predicts held-out views with the per-pixel directions (P, J, 3)
    # of a perspective capture (every 4th view left out of a refit)
    ho = held_out_check(y, wb, L, V, N, FitSettings(model="anisotropic"))["heldout_view"]
    assert ho.shape == (64, ANISO_VIEWS // 4) and np.all(np.isfinite(ho))
    held = held_out_views(ANISO_VIEWS)
    level = np.sqrt(np.mean(y[:, held] ** 2, axis=2))
    # measured: the RMS error 0.8 % of the held-out views' level (median; 9.3 % at the 90th
    # percentile)
    assert np.median(ho / level) < 0.03, np.median(ho / level)
