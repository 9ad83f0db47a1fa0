"""The perspective simulator (silkjax simulate --projection perspective) and the capture.toml
keys of a perspective rig (silkjax.io.rig)."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

pytest.importorskip("cv2")

from silkjax.io.capture import read_capture  # noqa: E402
from silkjax.io.errors import DataError  # noqa: E402
from silkjax.io.rig import read_rig  # noqa: E402

RIG = {"calibration_shots": 8, "oversample": 2.0, "marker_mm": 9.0}
"""A small rig (2 camera px per grid cell: a 360x240 frame, half the default's resolution, so
9 mm markers, ~22 px at the nadir, for the corner precision the default's 6 mm give at full
resolution; views up to the rig's 60 deg camera cap) so the whole file shares one simulation and two
fits."""
VIEWS, PS = 12, 6


@pytest.fixture(scope="session")
def capture(tmp_path_factory):
    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    out = tmp_path_factory.mktemp("perspective") / "capture"
    o = SimulationOptions(64, 64, views=VIEWS, ps_lights=PS, projection="perspective", rig=RIG)
    summary = write_synthetic_capture(out, o)
    return out, summary


def test_perspective_views_are_capped_at_the_rig_limit(capture):
    """The rig's camera arm stays within `max_view_deg` (60 deg) of the normal; the lamp does
    not share the cap (the rectified simulator's range, to ~81 deg)."""
    from silkjax.io.perspective_sim import Rig, view_configurations
    from silkjax.io.synthetic import SimulationOptions

    out, _ = capture
    cap = read_capture(out)
    tv = [f.theta_v for f in cap.frames if f.kind == "sample"]
    assert len(tv) == 2 * VIEWS and max(tv) <= 60.0 and max(tv) > 40.0
    rig = Rig(SimulationOptions(64, 64, projection="perspective", rig={"max_view_deg": 45.0}))
    L, V = view_configurations(24, rig)
    tl, tv = (np.degrees(np.arccos(a[:, 2])) for a in (L, V))
    assert tv.max() <= 45.0 + 1e-9
    assert tl.max() > 50.0 and tl.max() <= np.degrees(np.arccos(0.15)) + 1e-9
    # the view-only cap of silkjax.synthetic.configurations: the default is unchanged
    from silkjax import synthetic

    L0, V0 = synthetic.configurations(24, seed=3)
    L1, V1 = synthetic.configurations(24, seed=3, max_view=np.pi / 2)
    np.testing.assert_array_equal(L0, L1), np.testing.assert_array_equal(V0, V1)
    L2, V2 = synthetic.configurations(24, seed=3, max_view=np.radians(30.0))
    assert np.degrees(np.arccos(V2[:, 2])).max() <= 30.0 + 1e-9
    assert np.degrees(np.arccos(L2[:, 2])).max() > 30.0
    with pytest.raises(ValueError, match="`max_view` must be in"):
        synthetic.configurations(4, max_view=2.0)
    with pytest.raises(ValueError, match="max_view_deg"):
        view_configurations(4, Rig(SimulationOptions(64, 64, rig={"max_view_deg": 89.0})))


def test_perspective_capture_reads_and_matches_its_rig(capture):
    out, summary = capture
    cap = read_capture(out)
    rig = cap.rig
    assert rig is not None and rig.grid == (64, 64)
    assert rig.mm_per_px == pytest.approx(0.6) and rig.camera_distance_mm == 150
    assert rig.lamp_distance_mm == 110 and rig.markers["per_side"] == 3
    # frames are camera images, bigger than the grid, the sample ≥ 1/3 of the frame's width
    assert (cap.width, cap.height) == (360, 240)
    assert 64 * 0.6 / (36.0 * 150 / 50) >= 1 / 3
    # the calibration the simulator made from its board shots is the true camera within 0.5 %
    true = json.loads((out / "truth" / "camera_true.json").read_text())
    K = np.asarray(rig.camera.matrix)
    assert K[0, 0] == pytest.approx(true["camera_matrix"][0][0], rel=5e-3)
    assert summary["camera"]["calibration_rms_px"] < 0.5
    assert len(list((out / "calibration").glob("board_*.png"))) == 8
    assert not (out / "ball_mask.png").exists() and not cap.of("ball")
    poses = json.loads((out / "truth" / "rig.json").read_text())["poses"]
    assert len(poses) == 1 + VIEWS  # the nadir (white, chart, ps) and the views


def test_perspective_frames_show_perspective_and_falloff(capture):
    """The white card under the lamp at 110 mm is brighter under the lamp than at the frame's
    edge by more than the vignetting alone; an oblique view sees the window foreshortened."""
    from silkjax.io.images import read_image

    out, _ = capture
    w = read_image(out / "images" / "white_open.tif").mean(-1)
    d = read_image(out / "images" / "dark_open_0.tif").mean(-1)
    s = w - d
    Hc, Wc = s.shape
    centre = s[Hc // 2 - 5 : Hc // 2 + 5, Wc // 2 - 5 : Wc // 2 + 5].mean()
    edge = s[Hc // 2 - 5 : Hc // 2 + 5, 2:12].mean()
    # vignetting alone at the left edge: 1 − 0.25 · (W/2)² / ((W/2)² + (H/2)²) = 0.827
    assert edge / centre < 0.8
    assert np.all(np.isfinite(s))


@pytest.fixture()
def doc(capture):
    out, _ = capture
    import tomllib

    with open(out / "capture.toml", "rb") as f:
        return tomllib.load(f)


def _edit(doc, table, key, value):
    d = {k: dict(v) if isinstance(v, dict) else v for k, v in doc.items()}
    if value is _DEL:
        d[table].pop(key, None)
    else:
        d.setdefault(table, {})[key] = value
    return d


_DEL = object()


@pytest.mark.parametrize(
    "table, key, value, msg",
    [
        ("camera", "calibration", _DEL, r"\[camera\] calibration: missing"),
        ("camera", "calibration", "nope.json", "camera calibration file not found"),
        ("camera", "calibration", "../camera.json", "leads outside the dataset"),
        ("geometry", "projection", "fisheye", "projection = 'fisheye'"),
        ("geometry", "grid", [64], r"\[geometry\] grid = \[64\]"),
        ("geometry", "mm_per_px", -1.0, r"mm_per_px = -1.0: expected a number > 0"),
        ("geometry", "camera_distance_mm", _DEL, "camera_distance_mm: missing"),
        ("geometry", "lamp_distance_mm", _DEL, "lamp_distance_mm: missing"),
        ("geometry", "lamp_distance_mm", "far", r"lamp_distance_mm = 'far'"),
        ("geometry", "grid", [80, 80], "larger than the marker frame's window"),
        ("markers", "dictionary", "DICT_9X9_1", "unknown ArUco dictionary"),
        ("markers", "size_mm", 0, "size_mm = 0"),
        ("markers", "window_mm", [10], "window_mm"),
        ("markers", "layout", "grid", "the one layout is 'frame'"),
        ("markers", "colour", "red", r"\[markers\] colour: unknown key"),
    ],
)
def test_rig_key_errors(capture, doc, table, key, value, msg):
    out, _ = capture
    src = str(out / "capture.toml")
    with pytest.raises(DataError, match=msg) as e:
        read_rig(_edit(doc, table, key, value), str(out), src, (360, 240))
    assert "\n" not in str(e.value)


def test_rig_distant_lamp_and_rectified_refusals(capture, doc):
    out, _ = capture
    src = str(out / "capture.toml")
    r = read_rig(_edit(doc, "geometry", "lamp_distance_mm", "distant"), str(out), src, (360, 240))
    assert math.isinf(r.lamp_distance_mm)
    with pytest.raises(DataError, match=r"image_size = \[360, 240\], but the frames are 720x480"):
        read_rig(doc, str(out), src, (720, 480))
    # perspective keys on rectified frames are a mistake, not ignored
    rect = _edit(doc, "geometry", "projection", "rectified")
    with pytest.raises(DataError, match="given, but the frames are rectified"):
        read_rig(rect, str(out), src, (360, 240))
    assert read_rig({"geometry": {}}, str(out), src, (64, 64)) is None


def test_bad_camera_json_in_a_capture(capture, tmp_path):
    out, _ = capture
    ds = tmp_path / "ds"
    shutil.copytree(out, ds)
    (ds / "camera.json").write_text("{garbage")
    with pytest.raises(DataError, match=r"camera\.json: not valid JSON"):
        read_capture(ds)


def _truth_rho(truth: dict, diffuse: np.ndarray, v) -> np.ndarray:
    """The true sample's open-shot band reflectance ``(H, W, 3)`` at a rectified view's
    per-pixel light and view directions (`diffuse` the scene's open-shot band values)."""
    import jax.numpy as jnp

    from silkjax.geometry import geometry
    from silkjax.reflectance import band_reflectance

    geo = geometry(
        jnp.asarray(truth["normals"], jnp.float32), jnp.asarray(v.light), jnp.asarray(v.view)
    )
    return np.asarray(
        band_reflectance(
            geo,
            jnp.asarray(diffuse, jnp.float32),
            jnp.asarray(truth["beta"])[..., None],
            jnp.asarray(truth["mu"]),
            jnp.asarray(truth["n"]),
        )
    )


def test_rectified_views_match_the_truth_and_per_pixel_directions_matter(capture):
    """Perspective frames rectified to reflectance factors on the grid (flat field in camera
    coordinates, marker poses, per-pixel lamp irradiance) match the model evaluated on the
    truth with each pixel's own light and view directions; the distant-light / orthographic
    approximation of the same frames is measurably worse."""

    from silkjax.io.rectify_capture import Rectifier, measure_lamp_profile
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene, read_truth

    out, _ = capture
    cap = read_capture(out)
    truth = read_truth(out)
    diffuse = SyntheticScene(SimulationOptions(64, 64)).diffuse[..., :3]
    near, far = Rectifier(cap), Rectifier(cap, distant=True)
    near.profile = measure_lamp_profile(near)
    e_near, e_far = [], []
    for g in cap.sample_geometries()[:6]:
        f = g["open"]
        v, d = near.view(f), far.view(f)
        assert v.source == "markers" and v.usable.mean() > 0.95
        assert np.all(np.isfinite(v.rho)) and np.all(np.isfinite(d.rho))
        # the same pixel sees the lamp several degrees apart across the sample
        spread = np.degrees(np.ptp(np.arccos(np.clip(v.light[..., 2], -1, 1))))
        assert spread > 3.0
        ref = _truth_rho(truth, diffuse, v)
        m = v.usable & d.usable & (ref.mean(-1) > 0.02)
        e_near.append(np.median(np.abs(v.rho - ref)[m] / ref[m]))
        e_far.append(np.median(np.abs(d.rho - ref)[m] / ref[m]))
    assert np.median(e_near) < 0.1, e_near
    assert np.median(e_near) < 0.75 * np.median(e_far), (e_near, e_far)


def test_a_rig_without_markers_takes_each_pose_from_its_arm_angles(capture, tmp_path):
    """Without a ``[markers]`` table (a rig without a marker frame) each frame's pose is the arm's
    (frames.csv angles, camera distance): the views rectify, at the right level; the markers,
    where present, measure the arm's pose errors (0.15 deg and 0.3 mm per axis in the
    simulator) and rectify pixel for pixel closer to the truth."""
    import re

    from silkjax.io.rectify_capture import Rectifier
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene, read_truth

    out, _ = capture

    def no_markers(ds):
        toml = (ds / "capture.toml").read_text()
        (ds / "capture.toml").write_text(
            re.sub(r"\n\[markers\]\n(?:[^\[\n][^\n]*\n?)*", "\n", toml)
        )

    ds = _broken(capture, tmp_path, no_markers)
    bare, marked = read_capture(ds), read_capture(out)
    assert bare.rig.markers is None and marked.rig.markers is not None
    truth = read_truth(out)
    diffuse = SyntheticScene(SimulationOptions(64, 64)).diffuse[..., :3]
    errors, levels = {}, {}
    for name, cap in (("arm", bare), ("markers", marked)):
        r, e, lvl = Rectifier(cap), [], []
        for g in cap.sample_geometries()[:4]:
            v = r.view(g["open"])
            assert v.source == name and v.usable.mean() > 0.9
            ref = _truth_rho(truth, diffuse, v)
            m = v.usable & (ref.mean(-1) > 0.02)
            e.append(np.median(np.abs(v.rho - ref)[m] / ref[m]))
            lvl.append(abs(v.rho[m].mean() / ref[m].mean() - 1))
            assert np.all(np.isfinite(v.rho[v.usable]))
        errors[name], levels[name] = float(np.median(e)), float(np.max(lvl))
    # measured: the arm's poses lie 0.1-0.5 deg from the markers' (about 2 grid px on the
    # sample), which costs the pixel-wise match (median error 51 % against 5 %) but keeps every
    # view's level (12 % against 1 %)
    assert levels["arm"] < 0.25 and levels["markers"] < 0.05, levels
    assert errors["markers"] < 0.1 and errors["markers"] < 0.5 * errors["arm"], errors


def test_lamp_profile_is_measured_from_the_white_frames(capture):
    """capture.toml does not state the lamp's profile (the simulator's is cos^1, in
    truth/rig.json): the ratio of the white frames under two lamp positions measures it."""
    import tomllib

    from silkjax.io.rectify_capture import Rectifier, measure_lamp_profile

    out, _ = capture
    with open(out / "capture.toml", "rb") as f:
        assert "lamp_profile_exponent" not in tomllib.load(f)["geometry"]
    m = json.loads((out / "truth" / "rig.json").read_text())["settings"]["lamp_profile_exponent"]
    assert m == 1.0
    p = measure_lamp_profile(Rectifier(read_capture(out)))
    assert p is not None and p.source == "measured" and len(p.frames) == 2
    psi = np.radians(np.arange(0.0, 31.0, 5.0))
    np.testing.assert_allclose(p(psi), np.cos(psi) ** m, atol=0.01)
    assert abs(float(p(np.radians(25.0))) - 1.0) > 0.05  # an isotropic lamp would fail this


def _fit(capture, tmp_path_factory, **kw):
    from silkjax.pipeline import FitSettings, fit_capture
    from silkjax.pipeline.recovery import recovery

    out, _ = capture
    fit_dir = tmp_path_factory.mktemp("pfit") / "fit"
    summary = fit_capture(out, fit_dir, FitSettings(**kw))
    return fit_dir, summary, recovery(str(out), str(fit_dir))


@pytest.fixture(scope="session")
def fitted(capture, tmp_path_factory):
    return _fit(capture, tmp_path_factory)


@pytest.fixture(scope="session")
def fitted_distant(capture, tmp_path_factory, fitted):
    from conftest import figures_not_drawn

    with figures_not_drawn():  # its report is `fitted`'s, drawn in full; only maps checked here
        return _fit(capture, tmp_path_factory, distant=True)


def test_fit_recovers_the_truth_with_per_pixel_directions(capture, fitted, fitted_distant):
    """`silkjax fit` on the perspective capture: registration, rectification, per-pixel
    directions and irradiance, then the fit; maps against the truth grid. Measured (64x64, 12
    views with theta_v <= 60 deg and the lamp to ~81 deg, 360x240 frames): per-pixel
    directions with per-pixel photometric-stereo lights dE00 2.14, normals 1.71 deg, beta
    7.4 %, mu 4.1 %; the distant setting 6.3, 14.0 deg, 23 %, 34 % (with the lamp capped at
    60 deg too: 1.88, 1.74 deg, 7.5 %, 4.3 % against 7.0, 14.1 deg, 21 %, 37 %; before any
    cap, both arms to ~80 deg: 2.1, 1.7 deg, 7.4 %, 4.1 % against 6.7, 14.2 deg, 24 %, 35 %). The tolerances sit between per-pixel and distant; the absolute figures
    are limited by the 2 camera px per grid cell (neighbouring threads mix)."""
    fit_dir, summary, r = fitted
    _, _, d = fitted_distant
    rs = summary["rectification"]
    assert rs["frames_registered"] == 2 + PS + 2 * VIEWS and not rs["distant"]
    assert rs["reprojection_median_px"] <= 0.2
    assert rs["theta_i_spread_deg_max"] > 5 and rs["theta_r_spread_deg_max"] > 5
    assert rs["lamp_profile"]["source"] == "measured"
    assert r["pixels"] == 64 * 64 and r["valid_fraction"] > 0.85
    tol = {"normal_error_mean_deg": 2.5, "mu_rel_err_median": 0.07}
    tol |= {"beta_rel_err_median": 0.12, "delta_e00_mean": 3.0}
    for k, t in tol.items():
        assert r[k] <= t, (k, r[k], t)
    # the distant / orthographic setting fails the same tolerances
    for k in ("normal_error_mean_deg", "mu_rel_err_median", "delta_e00_mean"):
        assert d[k] > tol[k], (k, d[k], tol[k])
    assert d["beta_rel_err_median"] > r["beta_rel_err_median"]
    report = (fit_dir / "report.html").read_text()
    assert "Perspective capture: registration and rectification" in report
    for png in ("markers.png", "reprojection.png"):
        assert (fit_dir / "previews" / png).is_file() and png in report
    assert not (fit_dir / ".partial").exists()


def test_near_lamp_photometric_stereo_says_it_runs_in_jax(capture, tmp_path):
    """--ps-method robust on a perspective capture: each pixel has its own lamp directions,
    which the native robust kernel does not take; the run says JAX (and the tiles run JAX:
    tests/test_fault_review.py), not the native kernel it would take for a distant lamp."""
    from silkjax.pipeline import FitSettings, fit_capture

    out, _ = capture

    class Stop(Exception):
        pass

    def at_state(name):
        if name == "state":
            raise Stop

    said: list[str] = []
    with pytest.raises(Stop):
        fit_capture(
            out,
            tmp_path / "fit",
            FitSettings(ps_method="robust"),
            checkpoint=at_state,
            echo=said.append,
        )
    assert (
        "photometric-stereo kernel: jax (per-pixel lamp directions (a near lamp) run in JAX)"
        in said
    ), said


def _broken(capture, tmp_path, edit):
    out, _ = capture
    ds = tmp_path / "ds"
    shutil.copytree(out, ds, ignore=shutil.ignore_patterns("calibration", "truth"))
    edit(ds)
    return ds


def _fit_fails(ds, tmp_path, capsys):
    from silkjax_cli.main import main

    fit_dir = tmp_path / "fit"
    assert main(["fit", str(ds), "--out", str(fit_dir), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert not fit_dir.exists()
    return err


def test_a_frame_without_its_markers_stops_the_run_naming_it(capture, tmp_path, capsys):
    from silkjax.io.images import read_image, write_image

    def hide(ds):
        p = ds / "images" / "view_003_open.tif"
        img = read_image(p)
        img[:] = np.median(img)  # a frame where the holder's markers cannot be seen
        write_image(p, img.astype(np.float32), bits=16, force=True)

    err = _fit_fails(_broken(capture, tmp_path, hide), tmp_path, capsys)
    assert "view_003_open.tif" in err and "holder markers" in err, err
    assert len(err.splitlines()) == 1


def test_a_wrong_arm_angle_stops_the_run_naming_the_frame(capture, tmp_path, capsys):
    def wrong(ds):
        rows = (ds / "frames.csv").read_text().splitlines()
        for k, line in enumerate(rows):
            if line.startswith("images/view_002_"):  # both shots: the arm position
                f = line.split(",")
                f[5] = f"{float(f[5]) + 6:g}"  # theta_v off by 6 deg
                rows[k] = ",".join(f)
        (ds / "frames.csv").write_text("\n".join(rows) + "\n")

    err = _fit_fails(_broken(capture, tmp_path, wrong), tmp_path, capsys)
    assert "view_002_open.tif" in err and "differs from the arm's" in err, err
    assert len(err.splitlines()) == 1


def test_camera_json_is_a_hashed_input_a_changed_one_stops_the_resume(capture, tmp_path):
    """camera.json is among the capture's hashed inputs (Capture.inputs): a fit interrupted in
    its rectify stage does not resume on another calibration, and names the file."""
    from silkjax.pipeline import fit_capture
    from silkjax.pipeline.state import InputChanged

    class Kill(BaseException):
        pass

    def kill(point: str) -> None:
        if point == "rectify:register":
            raise Kill(point)

    ds = _broken(capture, tmp_path, lambda ds: None)
    assert str((ds / "camera.json").resolve()) in read_capture(ds).inputs
    out = tmp_path / "fit"
    with pytest.raises(Kill):
        fit_capture(ds, out, checkpoint=kill)
    cam = json.loads((ds / "camera.json").read_text())
    cam["distortion"][0] *= 1.01  # a recalibrated lens: still a valid camera.json
    (ds / "camera.json").write_text(json.dumps(cam))
    with pytest.raises(InputChanged, match="camera.json changed since the interrupted run"):
        fit_capture(ds, out, checkpoint=kill)


def test_a_damaged_rectified_frame_is_rectified_again_on_resume(capture, tmp_path):
    """The rectify stage caches each rectified frame in .partial/rectified; one truncated by a
    crash or a full disk was a BadZipFile traceback on every resume. Now the cache is dropped,
    said so, and the frames rectified again."""
    from silkjax.pipeline import fit_capture

    class Kill(BaseException):
        pass

    def kill(point: str) -> None:
        if point == "rectify":
            raise Kill(point)

    out, _ = capture
    fit_dir = tmp_path / "fit"
    with pytest.raises(Kill):
        fit_capture(out, fit_dir, checkpoint=kill)
    cache = sorted((fit_dir / ".partial" / "rectified").glob("*.npz"))
    good = {k: v for k, v in np.load(cache[3]).items()}
    cache[3].write_bytes(cache[3].read_bytes()[:100])
    said: list[str] = []
    with pytest.raises(Kill):
        fit_capture(out, fit_dir, checkpoint=kill, echo=said.append)
    assert any("are unreadable (BadZipFile" in m and "rectifying them again" in m for m in said)
    again = np.load(cache[3])
    assert set(again.files) == set(good) and all(np.array_equal(again[k], good[k]) for k in good)


# --- The anisotropic sample through the perspective camera ------------------------------------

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
