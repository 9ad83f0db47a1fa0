"""The rig: the real GRBL driver against the simulated controller on a pseudo-terminal, the
reply parser under garbage (hypothesis), cameras, and capture sessions with a dropped link and
--resume. No hardware needed."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rig.grbl import (
    ALARMS,
    ERRORS,
    Grbl,
    GrblAlarm,
    GrblConnectionError,
    GrblError,
    GrblSettingsError,
    GrblTimeout,
    LineBuffer,
    parse_line,
)
from rig.sim import SimulatedGrbl


@pytest.fixture
def sim():
    s = SimulatedGrbl(speed_factor=20).start()
    yield s
    s.stop()


def driver(sim, **kw) -> Grbl:
    return Grbl(sim.port, poll_interval=0.005, timeout=2.0, **kw)


def test_open_home_move_and_verify(sim):
    with driver(sim) as g:
        g.open(home=True, settings={22: 1, 100: 80})
        assert g.banner.startswith("Grbl 1.1")
        st0 = g.status()
        assert st0.idle and st0.mpos == (0.0, 0.0, 0.0)
        st1 = g.move_to({"X": 30.0, "Y": -42.5, "Z": 120.0})
        assert st1.idle and st1.mpos == pytest.approx((30.0, -42.5, 120.0), abs=1e-3)
        # the barrier: the move was reported Idle only after the simulated motion took its time
        assert any(line.startswith("G4 P0") for line in sim.lines_received)
        g.spindle(1000)
        assert g.status().fields["FS"].endswith(",1000")


def test_settings_mismatch_names_the_setting(sim):
    with driver(sim) as g:
        g.open(home=True)
        with pytest.raises(GrblSettingsError, match=r"\$100 is 80.*expects 100"):
            g.check_settings({100: 100.0})


def test_error_and_alarm_carry_grbl_meaning(sim):
    with driver(sim) as g:
        g.open(home=True)
        with pytest.raises(GrblError) as e:
            g.command("G7 X1")
        assert e.value.code == 20 and ERRORS[20] in str(e.value)
        with pytest.raises(GrblError, match="error:3"):
            g.command("$Q")
        with pytest.raises(GrblAlarm) as a:
            g.move_to({"X": 120.0})  # beyond the soft limit of +-90
        assert a.value.code == 2 and ALARMS[2] in str(a.value)
        with pytest.raises(GrblError) as e:
            g.command("G0 X10")
        assert e.value.code == 9  # locked until unlocked
        g.unlock()
        assert g.move_to({"X": 10.0}).mpos[0] == pytest.approx(10.0)


def test_feed_hold_on_abort(sim):
    sim.speed_factor = 0.5
    with driver(sim) as g:
        g.open(home=True)
        g.command("G90 G0 X80")
        time.sleep(0.2)
        g.abort()
        time.sleep(0.1)
        st = g.status()
        assert st.state.startswith("Hold") and 0 < st.mpos[0] < 80


def test_timeout_when_nothing_answers():
    g = Grbl("loop://", timeout=0.3)  # pyserial's loopback: our own bytes come back, no GRBL
    with pytest.raises(GrblTimeout, match="banner"):
        g.open()
    g.close()
    with pytest.raises(GrblConnectionError, match="cannot open"):
        Grbl("/nonexistent/ttyUSB9").open()


def test_garbage_and_slow_replies(sim):
    sim.garbage_every = 2
    sim.reply_delay = 0.01
    with driver(sim) as g:
        g.open(home=True)
        for x in (10.0, -20.0, 35.5):
            assert g.move_to({"X": x, "Z": -x}).mpos[0] == pytest.approx(x)


def test_link_dropped_mid_move_then_reconnect(sim):
    sim.speed_factor = 2
    with driver(sim) as g:
        g.open(home=True)
        sim.drop_after_moves = 0
        with pytest.raises(GrblConnectionError, match="link lost"):
            g.move_to({"X": 60.0})
        g.reconnect(home=True, wait=0.05)  # the controller rebooted: re-homed
        assert g.move_to({"X": 5.0}).mpos[0] == pytest.approx(5.0)


# --- the reply parser never crashes, whatever comes down the wire ---------------------------

VALID = st.one_of(
    st.just("ok"),
    st.integers(1, 38).map(lambda n: f"error:{n}"),
    st.integers(1, 9).map(lambda n: f"ALARM:{n}"),
    st.tuples(
        st.sampled_from(["Idle", "Run", "Hold:0", "Alarm", "Home"]),
        st.lists(
            st.floats(-999, 999, allow_nan=False).map(lambda v: round(v, 3)), min_size=3, max_size=3
        ),
    ).map(lambda t: f"<{t[0]}|MPos:{','.join(f'{v:.3f}' for v in t[1])}|FS:0,0>"),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400), st.lists(st.integers(1, 50), max_size=20))
def test_parser_survives_arbitrary_bytes(data, cuts):
    buf = LineBuffer()
    pos = 0
    for c in cuts + [len(data)]:
        for line in buf.feed(data[pos : pos + c]):
            m = parse_line(line)
            assert m.kind in ("ok", "error", "alarm", "status", "banner", "setting", "msg", "other")
        pos += c


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.tuples(VALID, st.binary(max_size=30)), min_size=1, max_size=15),
    st.lists(st.integers(1, 17), min_size=1, max_size=40),
)
def test_valid_lines_survive_interleaved_garbage_and_partial_reads(items, cuts):
    stream = b""
    expected = []
    for line, garbage in items:
        g = bytes(b for b in garbage if b not in (10, 13))
        printable = bytes(x for x in g if 32 <= x < 127).decode()
        assume(parse_line(printable).kind not in ("ok", "error", "alarm", "status"))
        # garbage is its own line: it may be lost, it must not eat or forge a valid one
        stream += g + b"\r\n" + line.encode() + b"\r\n"
        expected.append(line)
    buf = LineBuffer()
    got, pos, i = [], 0, 0
    while pos < len(stream):
        c = cuts[i % len(cuts)]
        i += 1
        for line in buf.feed(stream[pos : pos + c]):
            if parse_line(line).kind in ("ok", "error", "alarm", "status"):
                got.append(line)
        pos += c
    assert got == expected


# --- cameras -------------------------------------------------------------------------------


def test_gphoto2_camera_command_and_errors(tmp_path):
    from rig.camera import CameraError, Gphoto2Camera

    calls = []

    def run_ok(cmd, **kw):
        calls.append(cmd)
        open(cmd[cmd.index("--filename") + 1], "wb").write(b"raw")
        return subprocess.CompletedProcess(cmd, 0, "", "")

    cam = Gphoto2Camera(port="usb:001,004", run=run_ok)
    cam.capture(str(tmp_path / "a.nef"), exposure_s=0.02)
    assert calls[0][:3] == ["gphoto2", "--port", "usb:001,004"]
    assert "shutterspeed=1/50" in calls[0] and "--capture-image-and-download" in calls[0]

    def run_fail(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 1, "", "*** Error: No camera found. ***\n")

    with pytest.raises(CameraError, match="No camera found"):
        Gphoto2Camera(run=run_fail).capture(str(tmp_path / "b.nef"), exposure_s=2.0)
    with pytest.raises(CameraError, match="not found: install gphoto2"):
        Gphoto2Camera(executable="gphoto2-not-installed").capture(str(tmp_path / "c"), exposure_s=1)


def test_rig_imports_no_jax():
    code = (
        "import sys, rig.grbl, rig.sim, rig.session, rig.camera, rig.plans;"
        "print('jax' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --- capture sessions ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_plan(tmp_path_factory):
    from rig.plans import write_example_plan

    d = tmp_path_factory.mktemp("plan") / "p"
    return write_example_plan(str(d), size=32, half_vectors=(-12, 12), turntable=(0, 90))


def run_session(plan_path, out, *, drop_after=None, resume=False, messages=None):
    from rig.camera import SimulatedCamera
    from rig.session import Session, read_plan
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene

    plan = read_plan(plan_path)
    scene = SyntheticScene(SimulationOptions(32, 32))
    with SimulatedGrbl(speed_factor=50) as sim:
        if drop_after is not None:
            sim.drop_after_moves = drop_after
        g = Grbl(sim.port, poll_interval=0.002, timeout=2.0)
        s = Session(
            plan, out, g, None, echo=(messages.append if messages is not None else lambda m: None)
        )
        s.camera = SimulatedCamera(scene, s.camera_state)
        return s.run(resume=resume), s.camera.captures


def journal(out):
    with open(os.path.join(out, "capture-journal.jsonl")) as f:
        return [json.loads(x) for x in f.read().splitlines()[1:]]


def test_full_plan_then_dropped_link_and_resume_give_the_same_dataset(small_plan, tmp_path):
    from rig.session import SessionError
    from silkjax.io.capture import read_capture
    from silkjax.io.images import read_image

    a = str(tmp_path / "a")
    summary, taken = run_session(small_plan, a)
    cap = read_capture(a)
    assert summary["frames"] == len(cap.frames) == taken
    assert len(cap.sample_geometries()) == 4 and len(cap.of("ps")) == 12

    b = str(tmp_path / "b")
    with pytest.raises(SessionError, match="link to the controller lost.*--resume"):
        run_session(small_plan, b, drop_after=20)
    first = journal(b)
    assert 0 < len(first) < summary["frames"]
    assert not os.path.exists(os.path.join(b, "frames.csv"))  # unfinished, and looks it
    with pytest.raises(SessionError, match="pass --resume"):
        run_session(small_plan, b)
    s2, taken2 = run_session(small_plan, b, resume=True)
    assert taken2 == summary["frames"] - len(first)  # none retaken
    rec = journal(b)
    assert sorted(r["index"] for r in rec) == list(range(summary["frames"]))  # none lost, once each
    with open(os.path.join(a, "frames.csv")) as fa, open(os.path.join(b, "frames.csv")) as fb:
        assert list(csv.reader(fa)) == list(csv.reader(fb))
    for f in cap.frames:
        np.testing.assert_array_equal(
            read_image(f.path), read_image(os.path.join(b, f.file)), err_msg=f.file
        )


def test_alarm_stops_with_a_consistent_journal(small_plan, tmp_path):
    from rig.session import SessionError

    text = open(small_plan).read()
    bad = tmp_path / "plan" / "plan.toml"
    bad.parent.mkdir()
    for name in ("chart_reference.csv", "ball_mask.png"):
        (bad.parent / name).write_bytes(
            (open(os.path.join(os.path.dirname(small_plan), name), "rb")).read()
        )
    # a turntable angle beyond the controller's travel: GRBL raises ALARM:2 (soft limit)
    bad.write_text(text.replace("[[35, 0, -180]", "[[35, 0, -200]"))
    out = str(tmp_path / "c")
    with pytest.raises(SessionError, match="ALARM:2.*journalled"):
        run_session(str(bad), out)
    rec = journal(out)
    files = sorted(os.listdir(os.path.join(out, "images")))
    assert sorted(r["file"].split("/")[1] for r in rec) == [
        f for f in files if not f.startswith(".")
    ]
    assert not any(".tmp" in f for f in files)


def test_capture_simulate_then_fit_recovers_the_sample(tmp_path, capsys):
    from cli.main import main
    from silkjax.pipeline.recovery import THRESHOLDS, recovery

    plan_dir = tmp_path / "plan"
    assert main(["capture", "--example", str(plan_dir)]) == 0
    ds, fit = tmp_path / "ds", tmp_path / "fit"
    assert (
        main(["capture", str(plan_dir / "plan.toml"), "--simulate", "--out", str(ds), "--quiet"])
        == 0
    )
    assert "captured 144 frames" in capsys.readouterr().out
    assert main(["fit", str(ds), "--out", str(fit), "--quiet"]) == 0
    r = recovery(str(ds), str(fit))
    for k, limit in THRESHOLDS.items():
        assert r[k] <= limit, (k, r[k])


def test_filter_on_an_axis_and_camera_failure(small_plan, tmp_path):
    from rig.camera import CameraError, SimulatedCamera
    from rig.session import Session, SessionError, read_plan
    from silkjax.io.capture import read_capture
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene

    text = open(small_plan).read()
    text = text.replace('axes = "XYZ"', 'axes = "XYZA"').replace('filter = "servo"', 'filter = "A"')
    text = text.replace("filter_comb = 1000", "filter_comb = 30")
    p = tmp_path / "plan" / "plan.toml"
    p.parent.mkdir()
    for name in ("chart_reference.csv", "ball_mask.png"):
        (p.parent / name).write_bytes(
            open(os.path.join(os.path.dirname(small_plan), name), "rb").read()
        )
    p.write_text(text)
    plan = read_plan(p)
    scene = SyntheticScene(SimulationOptions(32, 32))

    class Flaky(SimulatedCamera):
        def capture(self, path, *, exposure_s):
            if self.captures == 7:
                raise CameraError("gphoto2 failed (exit 1): *** Error: I/O in progress ***")
            super().capture(path, exposure_s=exposure_s)

    out = str(tmp_path / "ds")
    with SimulatedGrbl(axes="XYZA", speed_factor=50) as sim:
        g = Grbl(sim.port, axes="XYZA", poll_interval=0.002, timeout=2.0)
        s = Session(plan, out, g, None, echo=lambda m: None)
        s.camera = Flaky(scene, s.camera_state)
        with pytest.raises(SessionError, match="I/O in progress.*7 frames are captured"):
            s.run()
        assert sim.pos["A"] in (0.0, 30.0)
    assert len(journal(out)) == 7
    with SimulatedGrbl(axes="XYZA", speed_factor=50) as sim:
        g = Grbl(sim.port, axes="XYZA", poll_interval=0.002, timeout=2.0)
        s = Session(plan, out, g, None, echo=lambda m: None)
        s.camera = SimulatedCamera(scene, s.camera_state)
        s.run(resume=True)
    cap = read_capture(out)
    comb = [r for r in journal(out) if r["shot"] == "comb"]
    assert comb and all(r["position"]["A"] == pytest.approx(30.0) for r in comb)
    assert len(cap.frames) == len(plan.frames)


def test_automatic_reconnect_finishes_the_plan(small_plan, tmp_path):
    from silkjax.io.capture import read_capture

    p = tmp_path / "plan" / "plan.toml"
    p.parent.mkdir()
    for name in ("chart_reference.csv", "ball_mask.png"):
        (p.parent / name).write_bytes(
            open(os.path.join(os.path.dirname(small_plan), name), "rb").read()
        )
    p.write_text(
        open(small_plan).read().replace("tolerance = 0.01", "tolerance = 0.01\nreconnects = 2")
    )
    out = str(tmp_path / "ds")
    messages: list[str] = []
    summary, taken = run_session(str(p), out, drop_after=15, messages=messages)
    assert any("link lost" in m and "reconnecting" in m for m in messages)
    assert taken == summary["frames"]  # one run: the link came back and nothing was lost
    rec = journal(out)
    assert sorted(r["index"] for r in rec) == list(range(summary["frames"]))
    assert len(read_capture(out).frames) == summary["frames"]
