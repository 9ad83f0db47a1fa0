"""The rig: the reply parser under garbage and the driver under random interleavings of
commands, alarms, resets, link drops and late replies (hypothesis), cameras, capture sessions
(a full plan with homing and soft limits on, a dropped link, --resume, reconnection without
homing, alarms mid-plan) and `silkjax capture --port` dry runs. No hardware needed; the
driver's own tests are in test_rig_grbl.py."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from silkjax_rig.grbl import (
    Grbl,
    GrblAlarm,
    GrblConnectionError,
    GrblError,
    GrblStateError,
    GrblTimeout,
    GrblTravelError,
    LineBuffer,
    parse_line,
)
from silkjax_rig.sim import DEFAULT_SETTINGS, ZERO, SimulatedGrbl

FAST = dict(speed_factor=50, late_ok_delay=0.2, reset_pause=0.2)
ZERO3 = {a: ZERO[a] for a in "XYZ"}


def test_timeout_when_nothing_answers():
    g = Grbl("loop://", timeout=0.3, reset_retry=0.1)  # pyserial's loopback: no GRBL
    with pytest.raises(GrblTimeout, match="no banner|status"):
        g.open()
    g.close()
    with pytest.raises(GrblConnectionError, match="cannot open"):
        Grbl("/nonexistent/ttyUSB9").open()


def test_garbage_and_slow_replies():
    with SimulatedGrbl(**FAST) as sim:
        sim.garbage_every = 2
        sim.reply_delay = 0.005
        with Grbl(sim.port, poll_interval=0.005, timeout=2.0, reset_retry=0.2, zero=ZERO3) as g:
            g.open(home=True)
            for x in (10.0, -20.0, 35.5):
                st = g.move_to({"X": x, "Z": -x})
                assert g.rig_position(st)["X"] == pytest.approx(x)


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
    from silkjax_rig.camera import CameraError, Gphoto2Camera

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
        "import sys, silkjax_rig.grbl, silkjax_rig.sim, silkjax_rig.session, silkjax_rig.camera, silkjax_rig.plans;"
        "print('jax' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --- capture sessions ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_plan(tmp_path_factory):
    from silkjax_rig.plans import write_example_plan

    d = tmp_path_factory.mktemp("plan") / "p"
    return write_example_plan(str(d), size=32, half_vectors=(-12, 12), turntable=(0, 90))


def run_session(
    plan_path, out, *, drop_after=None, resume=False, messages=None, sim_kw=None, setup=None
):
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene
    from silkjax_rig.camera import SimulatedCamera
    from silkjax_rig.session import Session, read_plan

    plan = read_plan(plan_path)
    scene = SyntheticScene(SimulationOptions(32, 32))
    with SimulatedGrbl(**{**FAST, **(sim_kw or {})}) as sim:
        if drop_after is not None:
            sim.drop_after_moves = drop_after
        if setup:
            setup(sim)
        g = Grbl(sim.port, poll_interval=0.002, timeout=2.0, reset_retry=0.2)
        s = Session(
            plan, out, g, None, echo=(messages.append if messages is not None else lambda m: None)
        )
        s.camera = SimulatedCamera(scene, s.camera_state)
        try:
            return s.run(resume=resume), s.camera.captures
        finally:
            run_session.sim = sim


def copy_plan(small_plan, tmp_path, edit) -> str:
    p = tmp_path / "plan" / "plan.toml"
    p.parent.mkdir()
    for name in ("chart_reference.csv", "ball_mask.png"):
        (p.parent / name).write_bytes(
            open(os.path.join(os.path.dirname(small_plan), name), "rb").read()
        )
    p.write_text(edit(open(small_plan).read()))
    return str(p)


def test_plan_camera_format_raw_markers_and_calibration_reach_the_dataset(
    small_plan, tmp_path, capsys
):
    """``[camera] format`` names the frames as the camera writes them (a RAW type too), and
    ``[raw]``, ``[markers]`` and ``[camera] calibration`` (copied) reach the dataset's
    capture.toml; a type the fit cannot read, ``[raw]`` without RAW frames, and RAW frames from the
    simulated camera are refused with the plan or file named."""
    from silkjax.io.raw import RAW_EXTENSIONS as READ
    from silkjax_rig.camera import CameraError, SimulatedCamera
    from silkjax_rig.session import COPIED, RAW_EXTENSIONS, PlanError, Session, read_plan

    assert RAW_EXTENSIONS == READ  # the rig's copy of the reader's list
    extra = (
        '\n[raw]\ndemosaic = "half"\n\n[markers]\nlayout = "frame"\ndictionary = "DICT_4X4_50"\n'
        "size_mm = 6.0\nwindow_mm = [38.4, 38.4]\n"
    )

    def edit(fmt, tail=extra):
        def f(text):
            text = text.replace(
                "saturation = 0.98\n",
                f'saturation = 0.98\nformat = "{fmt}"\ncalibration = "camera.json"\n',
                1,
            )
            return text.replace("[[frames]]", tail + "\n[[frames]]", 1)

        return f

    path = copy_plan(small_plan, tmp_path, edit("CR2"))
    open(os.path.join(os.path.dirname(path), "camera.json"), "w").write("{}")
    plan = read_plan(path)
    assert all(f.file.endswith(".cr2") for f in plan.frames)
    m = plan.manifest
    assert m["raw"] == {"demosaic": "half"} and m["markers"]["size_mm"] == 6.0
    assert m["camera"]["calibration"] == "camera.json" and "format" not in m["camera"]
    assert "calibration" in COPIED["camera"]
    out = tmp_path / "ds"
    s = Session(plan, str(out), None, None, echo=lambda m: None)
    s._prepare()
    assert (out / "camera.json").read_text() == "{}"
    cam = SimulatedCamera(None, lambda: None)
    with pytest.raises(CameraError, match=r"\.cr2: the simulated camera writes 16-bit TIFF"):
        cam.capture(str(out / "images" / plan.frames[0].file), exposure_s=0.02)
    from silkjax_cli.main import main

    sim_out = tmp_path / "sim"
    assert main(["capture", path, "--simulate", "--out", str(sim_out), "--quiet"]) == 1
    assert "format = 'cr2': the simulated camera writes 16-bit TIFF" in capsys.readouterr().err
    assert not sim_out.exists()
    for fmt, tail, msg in (
        ("jpg", "", r"\[camera\] format = 'jpg': the file type the camera writes, one of tif"),
        ("tif", extra, r"\[raw\] is for camera RAW frames, but \[camera\] format = 'tif'"),
    ):
        (tmp_path / fmt).mkdir()
        bad = copy_plan(small_plan, tmp_path / fmt, edit(fmt, tail))
        with pytest.raises(PlanError, match=msg) as e:
            read_plan(bad)
        assert bad in str(e.value)


def journal(out):
    with open(os.path.join(out, "capture-journal.jsonl")) as f:
        return [json.loads(x) for x in f.read().splitlines()[1:]]


def test_full_plan_then_dropped_link_and_resume_give_the_same_dataset(small_plan, tmp_path):
    from silkjax.io.capture import read_capture
    from silkjax.io.images import read_image
    from silkjax_rig.session import SessionError

    a = str(tmp_path / "a")
    summary, taken = run_session(small_plan, a)
    sim = run_session.sim  # homing and soft limits on, travel [-$13x, 0] as stock GRBL 1.1h
    assert sim.settings[20] == sim.settings[22] == 1 and sim.alarms == []
    assert all(known for _, known in sim.motions) and "$H" in sim.lines_received
    machine = [float(v) for line, _ in sim.motions for v in re.findall(r"[XYZ](-?[\d.]+)", line)]
    assert min(machine) <= -300 and max(machine) <= 0  # the turntable at -180 deg: machine -360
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
    # --resume on the finished capture: nothing moves or is taken, and its frames.csv (here
    # saved again by a spreadsheet, with CRLF line ends) is not rewritten from the journal
    fpath = os.path.join(a, "frames.csv")
    edited = open(fpath, newline="").read().replace("\n", "\r\n")
    open(fpath, "w", newline="").write(edited)
    said: list[str] = []
    s3, taken3 = run_session(small_plan, a, resume=True, messages=said)
    assert taken3 == 0 and s3["taken"] == 0 and run_session.sim.motions == []
    assert any("the capture is complete" in m and "nothing rewritten" in m for m in said), said
    assert open(fpath, newline="").read() == edited


def test_a_plan_beyond_the_travel_is_refused_before_anything_moves(small_plan, tmp_path):
    from silkjax_rig.session import SessionError

    # a turntable angle beyond the controller's travel [-360, 0] (zero -180)
    bad = copy_plan(small_plan, tmp_path, lambda t: t.replace("[[35, 0, -180]", "[[35, 0, -200]"))
    out = str(tmp_path / "c")
    with pytest.raises(SessionError, match=r"frame \d+ .*ball.*\[-360, 0\].*Nothing was moved"):
        run_session(bad, out)
    assert not os.path.exists(out)
    assert run_session.sim.motions == [] and "$H" not in run_session.sim.lines_received


def test_hard_limit_mid_plan_stops_with_a_consistent_journal_then_resume(small_plan, tmp_path):
    from silkjax_rig.session import SessionError

    out = str(tmp_path / "c")
    with pytest.raises(SessionError, match="ALARM:1.*homed again.*10 frames are captured"):
        run_session(small_plan, out, setup=lambda sim: setattr(sim, "hard_limit_after_moves", 10))
    rec = journal(out)
    files = sorted(os.listdir(os.path.join(out, "images")))
    assert sorted(r["file"].split("/")[1] for r in rec) == [
        f for f in files if not f.startswith(".")
    ]
    assert not any(".tmp" in f for f in files)
    summary, taken = run_session(small_plan, out, resume=True)  # homes at the start
    assert taken == summary["frames"] - 10


def test_reconnect_honours_home_false(small_plan, tmp_path):
    """Defect 4 through a session: a rig without homing reconnects by re-verifying the
    position (the old session always re-homed: error:5)."""
    p = copy_plan(
        small_plan,
        tmp_path,
        lambda t: (
            t.replace("home = true", "home = false\nreconnects = 1")
            .replace('"22" = 1  # homing enabled', '"22" = 0')
            .replace('"20" = 1  # soft limits', '"20" = 0')
        ),
    )
    messages: list[str] = []
    out = str(tmp_path / "ds")
    settings = {**DEFAULT_SETTINGS, 20: 0.0, 22: 0.0}

    def setup(sim):
        sim.drop_reboots = False
        sim.drop_after_moves = 12

    summary, taken = run_session(
        p, out, messages=messages, sim_kw={"settings": settings}, setup=setup
    )
    assert taken == summary["frames"]
    assert any("the position is the one expected" in m for m in messages)
    sim = run_session.sim
    assert "$H" not in sim.lines_received and not any(r[1] == "error:5" for r in sim.answers)


def test_capture_simulate_then_fit_recovers_the_sample(tmp_path, capsys, no_figure_drawing):
    from silkjax.pipeline.recovery import THRESHOLDS, recovery
    from silkjax_cli.main import main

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
    from silkjax.io.capture import read_capture
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene
    from silkjax_rig.camera import CameraError, SimulatedCamera
    from silkjax_rig.session import Session, SessionError, read_plan

    text = open(small_plan).read()
    text = text.replace('axes = "XYZ"', 'axes = "XYZA"').replace('filter = "servo"', 'filter = "A"')
    text = text.replace("filter_comb = 1000", "filter_comb = -30")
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
    with SimulatedGrbl(axes="XYZA", **FAST) as sim:
        g = Grbl(sim.port, axes="XYZA", poll_interval=0.002, timeout=2.0, reset_retry=0.2)
        s = Session(plan, out, g, None, echo=lambda m: None)
        s.camera = Flaky(scene, s.camera_state)
        with pytest.raises(SessionError, match="I/O in progress.*7 frames are captured"):
            s.run()
        assert sim.pos["A"] in (0.0, -30.0)
    assert len(journal(out)) == 7
    with SimulatedGrbl(axes="XYZA", **FAST) as sim:
        g = Grbl(sim.port, axes="XYZA", poll_interval=0.002, timeout=2.0, reset_retry=0.2)
        s = Session(plan, out, g, None, echo=lambda m: None)
        s.camera = SimulatedCamera(scene, s.camera_state)
        s.run(resume=True)
    cap = read_capture(out)
    comb = [r for r in journal(out) if r["shot"] == "comb"]
    assert comb and all(r["position"]["A"] == pytest.approx(-30.0) for r in comb)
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


# --- silkjax capture --port: motion-only dry runs, nothing created on a failed connect ------


def test_capture_port_dry_run_and_failed_connect(small_plan, tmp_path, capsys):
    """Defect 6: a real port with no (or a simulated) camera; a port that does not open
    leaves no output folder."""
    from silkjax.io.capture import read_capture
    from silkjax_cli.main import main

    with SimulatedGrbl(**FAST) as sim:
        argv = ["capture", small_plan, "--port", sim.port, "--yes", "--quiet"]
        assert main([*argv, "--camera", "none"]) == 0
        assert "dry run: moved through" in capsys.readouterr().out
        assert len(sim.motions) > 20 and all(known for _, known in sim.motions)
        out = tmp_path / "ds"
        assert main([*argv, "--camera", "simulated", "--out", str(out)]) == 0
        assert len(read_capture(str(out)).frames) == len(journal(str(out)))
    bad = tmp_path / "never"
    code = main(["capture", small_plan, "--port", str(tmp_path / "ttyNONE"), "--out", str(bad)])
    assert code == 1 and "cannot open the serial port" in capsys.readouterr().err
    assert not bad.exists()


# --- random interleavings: replies never paired wrongly, no motion without a position ------

OPS = st.lists(
    st.one_of(
        st.tuples(st.just("move"), st.floats(-80, 80).map(lambda v: round(v, 2))),
        st.tuples(st.just("bad"), st.integers(0, 9999)),
        st.tuples(st.just("softlimit"), st.just(0)),
        st.tuples(st.just("hardlimit"), st.just(0)),
        st.tuples(st.just("homefail"), st.sampled_from([8, 9, 10])),
        st.tuples(st.just("reset"), st.just(0)),
        st.tuples(st.just("drop"), st.booleans()),
        st.tuples(st.just("stall"), st.just(0)),
        st.tuples(st.just("hold"), st.just(0)),
        st.tuples(st.just("recover"), st.booleans()),
    ),
    min_size=2,
    max_size=7,
)

RIG_ERRORS = (
    GrblAlarm,
    GrblError,
    GrblTimeout,
    GrblConnectionError,
    GrblStateError,
    GrblTravelError,
)


def _subsequence(small, big) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


@settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck))
@given(OPS)
@example([("hardlimit", 0), ("recover", False), ("drop", True), ("recover", True)])
@example([("homefail", 9), ("recover", False), ("softlimit", 0), ("recover", False)])
@example([("stall", 0), ("hold", 0), ("bad", 1), ("reset", 0)])
@example([("softlimit", 0), ("hardlimit", 0), ("drop", False)])  # found by this test
def test_random_interleavings_never_mispair_a_reply_nor_move_blind(ops):
    """After every operation the driver is also asked to move: it must refuse where GRBL's
    position is unknown, and every answer it takes must be GRBL's answer to that line."""
    import threading

    with SimulatedGrbl(speed_factor=20, late_ok_delay=0.1, reset_pause=0.15) as sim:
        g = Grbl(
            sim.port, poll_interval=0.005, timeout=0.4, reset_retry=0.1, move_timeout=5, zero=ZERO3
        )
        g.open(home=True)
        for op, arg in ops:
            try:
                if op == "move":
                    g.move_to({"X": arg, "Y": -arg / 2})
                elif op == "bad":
                    g.command(f"G7 X1 ({arg})")
                elif op == "softlimit":
                    g.command("G53 G0 X5")
                elif op == "hardlimit":
                    sim.trigger_alarm(1)
                    g.status()
                elif op == "homefail":
                    sim.fail_homing = arg
                    g.home()
                elif op == "reset":
                    g.reset()
                elif op == "drop":
                    sim.drop_link(reboot=arg)
                    g.reconnect(home=False, attempts=2, wait=0.05)
                elif op == "stall":
                    sim.stall(0.6)
                    g.command("M3 S1")
                elif op == "hold":
                    threading.Timer(0.02, sim.press_hold).start()
                    g.move_to({"X": -80.0, "Y": 80.0})
                    g.resume()
                elif op == "recover":
                    if g._ser is None:
                        g.reconnect(home=arg, attempts=2, wait=0.05)
                    else:
                        g.recover(home=arg)
            except RIG_ERRORS:
                pass
            if op == "hold":
                g.resume()
            try:
                g.move_to({"Z": float(len(sim.motions) % 7)})  # unique enough: moves interleave
            except RIG_ERRORS:
                pass
            # every answer the driver took is the answer GRBL gave that very line, in order
            assert _subsequence(g.answers, sim.answers), (g.answers, sim.answers)
            # the arm never moved while the controller's position was unknown
            assert all(known for _, known in sim.motions), sim.motions
        g.close()


def test_home_false_on_an_alarmed_controller_needs_confirmation(small_plan, tmp_path):
    """A dry run (no camera) of a plan without homing on a controller that starts in alarm:
    refused with what to do, nothing written; with the user's confirmation it runs."""
    from silkjax_rig.session import Session, SessionError, read_plan

    p = copy_plan(small_plan, tmp_path, lambda t: t.replace("home = true", "home = false"))
    plan = read_plan(p)
    with SimulatedGrbl(**FAST) as sim:
        g = Grbl(sim.port, poll_interval=0.002, timeout=2.0, reset_retry=0.2)
        with pytest.raises(SessionError, match="not known.*--unlock.*Nothing was moved"):
            Session(plan, None, g, None, echo=lambda m: None).run()
        assert sim.motions == [] and "$X" not in sim.lines_received
        s = Session(plan, None, g, None, echo=lambda m: None, confirm_position=True)
        summary = s.run()
        assert summary["moved"] == summary["frames"] and summary["taken"] == 0
        assert "$X" in sim.lines_received and "$H" not in sim.lines_received


def test_damaged_journal_is_one_clear_error(small_plan, tmp_path):
    """Issue 18 item 6: a malformed journal record or a garbage header stops a resume with the
    journal's file and line named (no KeyError, no bare JSON decoder message); a last line cut
    by a crash is still retaken silently."""
    from silkjax_rig.session import JOURNAL, Session, SessionError, read_plan

    plan = read_plan(small_plan)
    out = tmp_path / "cap"
    out.mkdir()
    s = Session(plan, str(out), None, None, echo=lambda m: None)
    head = json.dumps({"plan": plan.digest})
    good = json.dumps({"index": 0, "file": "images/a.tif", "sha256": "0" * 64})
    cases = {
        "{not json": r"capture-journal\.jsonl:1: the journal's header is not JSON",
        "[1, 2]": r":1: the journal's header has no 'plan' digest",
        f'{head}\n{{"index": 3, "sha256": "x"}}': r":2: journal record without file",
        f'{head}\n{good}\n{{"index": "7", "file": "f", "sha256": "x"}}': r":3: .*integer index",
    }
    for text, message in cases.items():
        (out / JOURNAL).write_text(text + "\n")
        with pytest.raises(SessionError, match=message):
            s._journal()
    (out / JOURNAL).write_text(f'{head}\n{good}\n{{"index": 1, "fi')  # cut by a crash
    assert list(s._journal()) == [0]


def test_a_journal_line_cut_by_a_crash_does_not_swallow_the_next_record(small_plan, tmp_path):
    """A crash in the middle of a journal append leaves a last line without its newline; the
    resume retakes that frame and appends its record. Appended straight after the cut line,
    the record was merged into it (one line that is not JSON), so the next resume lost it and
    retook that frame again. Now the cut line is removed first: each frame taken once more at
    most, every journal line a record."""
    from silkjax_rig.session import JOURNAL, SessionError

    out = str(tmp_path / "c")
    with pytest.raises(SessionError, match="link to the controller lost"):
        run_session(small_plan, out, drop_after=8)
    jp = os.path.join(out, JOURNAL)
    text = open(jp).read()
    n0 = len(journal(out))
    cut = text[: text.rindex("\n", 0, len(text) - 1) + 1]  # the last record ...
    open(jp, "w").write(cut + text[len(cut) : len(cut) + 20])  # ... cut by a crash
    lost = json.loads(text[len(cut) :])["file"]
    said: list[str] = []
    with pytest.raises(SessionError, match="link to the controller lost"):
        run_session(small_plan, out, drop_after=8, resume=True, messages=said)
    assert any("written but not journalled" in m and lost in m for m in said), said
    lines = open(jp).read().splitlines()
    for ln in lines:
        json.loads(ln)  # every line whole
    n1 = len(lines) - 1
    assert n1 > n0
    summary, taken = run_session(small_plan, out, resume=True)
    assert taken == summary["frames"] - n1  # no journalled frame retaken
    assert sorted(r["index"] for r in journal(out)) == list(range(summary["frames"]))


@pytest.mark.parametrize("fault", ["alarm", "reset"])
def test_an_alarm_or_reset_during_an_exposure_discards_that_frame(small_plan, tmp_path, fault):
    """A hard limit (ALARM:1) or a controller reset while the camera exposes: the arm may not
    have been where the journal would say. The position is read again after each exposure;
    the frame is not kept nor journalled, the stop names it, and the resume takes it (with
    the position re-verified by homing)."""
    from silkjax_rig.camera import SimulatedCamera
    from silkjax_rig.session import SessionError

    real = SimulatedCamera.capture
    n = {"k": 0}

    def capture(self, path, *, exposure_s):
        n["k"] += 1
        if n["k"] == 5:
            sim = run_session.sim_now
            if fault == "alarm":
                sim.trigger_alarm(1)
            else:
                sim.reset_now()
        real(self, path, exposure_s=exposure_s)

    out = str(tmp_path / "c")
    mp = pytest.MonkeyPatch()
    mp.setattr(SimulatedCamera, "capture", capture)
    try:
        with pytest.raises(SessionError, match=r"at frame 5/") as e:
            run_session(small_plan, out, setup=lambda sim: setattr(run_session, "sim_now", sim))
    finally:
        mp.undo()
    assert "4 frames are captured" in str(e.value), e.value
    rec = journal(out)
    assert [r["index"] for r in rec] == [0, 1, 2, 3]
    files = [f for f in os.listdir(os.path.join(out, "images"))]
    assert sorted(files) == sorted(r["file"].split("/")[1] for r in rec), files
    summary, taken = run_session(small_plan, out, resume=True)
    assert taken == summary["frames"] - 4


def test_a_plan_file_edited_before_the_resume_reaches_the_dataset(small_plan, tmp_path):
    """The files a plan names are copied into the dataset when the capture starts; one edited
    next to the plan before a resume (a corrected chart reference) replaced the copy only in
    a new capture: the resumed dataset kept the old one silently. Now the copy is updated and
    the resume says so; an edit of the plan itself is still refused."""
    from silkjax_rig.session import SessionError

    plan = copy_plan(small_plan, tmp_path, lambda t: t)
    out = str(tmp_path / "c")
    with pytest.raises(SessionError, match="link to the controller lost"):
        run_session(plan, out, drop_after=6)
    ref = os.path.join(os.path.dirname(plan), "chart_reference.csv")
    copy = os.path.join(out, "chart_reference.csv")
    assert open(copy).read() == open(ref).read()
    lines = open(ref).read().splitlines()
    cells = lines[3].split(",")
    cells[5] = "0.4321"
    open(ref, "w").write("\n".join(lines[:3] + [",".join(cells)] + lines[4:]) + "\n")
    said: list[str] = []
    run_session(plan, out, resume=True, messages=said)
    assert open(copy).read() == open(ref).read()
    assert any("chart_reference.csv: updated from" in m for m in said), said
    with open(plan, "a") as f:
        f.write("\n# edited\n")
    with pytest.raises(SessionError, match="another plan"):
        run_session(plan, out, resume=True)


@pytest.mark.parametrize("writes", ["nothing", "empty"])
def test_a_camera_that_returns_without_an_image(small_plan, tmp_path, writes):
    """A camera that reports success but wrote no file (a FileNotFoundError traceback before)
    or an empty one (journalled as a frame before): a stop naming the frame, the frames before
    it kept, nothing of it left; the resume takes it."""
    from silkjax_rig.camera import SimulatedCamera
    from silkjax_rig.session import SessionError

    real = SimulatedCamera.capture
    n = {"k": 0}

    def capture(self, path, *, exposure_s):
        n["k"] += 1
        if n["k"] != 3:
            return real(self, path, exposure_s=exposure_s)
        if writes == "empty":
            open(path, "wb").close()

    out = str(tmp_path / "c")
    mp = pytest.MonkeyPatch()
    mp.setattr(SimulatedCamera, "capture", capture)
    try:
        with pytest.raises(SessionError, match=r"frame 3/.*without an image.*2 frames are") as e:
            run_session(small_plan, out)
    finally:
        mp.undo()
    assert ("an empty file" if writes == "empty" else "no file") in str(e.value)
    assert len(journal(out)) == 2 and len(os.listdir(os.path.join(out, "images"))) == 2
    summary, taken = run_session(small_plan, out, resume=True)
    assert taken == summary["frames"] - 2


def test_a_full_disk_while_a_frame_is_written(small_plan, tmp_path):
    """The camera's write fails (ENOSPC): the stop says at which frame and how many are kept
    (an OSError traceback before, without either); the resume goes on from there."""
    import errno

    from silkjax_rig.camera import SimulatedCamera
    from silkjax_rig.session import SessionError

    real = SimulatedCamera.capture
    n = {"k": 0}

    def capture(self, path, *, exposure_s):
        n["k"] += 1
        if n["k"] == 4:
            open(path, "wb").write(b"II*\0" + b"\0" * 100)  # half a frame, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device", path)
        return real(self, path, exposure_s=exposure_s)

    out = str(tmp_path / "c")
    mp = pytest.MonkeyPatch()
    mp.setattr(SimulatedCamera, "capture", capture)
    try:
        with pytest.raises(SessionError, match=r"frame 4/.*No space left.*3 frames are captured"):
            run_session(small_plan, out)
    finally:
        mp.undo()
    assert len(os.listdir(os.path.join(out, "images"))) == 3  # no half frame left
    summary, taken = run_session(small_plan, out, resume=True)
    assert taken == summary["frames"] - 3


def test_a_second_capture_into_the_same_folder_is_refused(small_plan, tmp_path):
    """Two captures into one folder (a second --resume, another rig with a copied --out) took
    frames into the same journal. A capture now holds a flock on its folder: the second is
    refused, naming it, and nothing of the first's is touched."""
    import fcntl

    from silkjax_rig.session import JOURNAL, SessionError

    out = str(tmp_path / "c")
    with pytest.raises(SessionError, match="link to the controller lost"):
        run_session(small_plan, out, drop_after=8)
    before = open(os.path.join(out, JOURNAL)).read()
    fd = os.open(out, os.O_RDONLY)  # the first capture, still running
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(SessionError, match="another silkjax capture is writing into this"):
            run_session(small_plan, out, resume=True)
        assert run_session.sim.motions == []
    finally:
        os.close(fd)
    assert open(os.path.join(out, JOURNAL)).read() == before
    summary, _ = run_session(small_plan, out, resume=True)  # once the first is gone
    assert summary["taken"] > 0
