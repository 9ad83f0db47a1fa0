"""The GRBL driver against the simulated controller: reply matching, the coordinate model,
alarms and resets, states, jogging. One test per defect of issue 15 (marked ``defect N``),
each failing on the driver before that issue. No hardware needed."""

from __future__ import annotations

import threading
import time

import pytest

from silkjax_rig.grbl import (
    ALARMS,
    Grbl,
    GrblAlarm,
    GrblConnectionError,
    GrblError,
    GrblPositionUnknown,
    GrblSettingsError,
    GrblStateError,
    GrblTimeout,
    GrblTravelError,
)
from silkjax_rig.sim import DEFAULT_SETTINGS, ZERO, SimulatedGrbl

FAST = dict(speed_factor=50, late_ok_delay=0.3, reset_pause=0.3)


@pytest.fixture
def sim():
    s = SimulatedGrbl(**FAST).start()
    yield s
    s.stop()


def driver(sim, **kw) -> Grbl:
    kw.setdefault("zero", {a: ZERO[a] for a in sim.axes})
    kw.setdefault("timeout", 1.0)
    return Grbl(sim.port, axes=sim.axes, poll_interval=0.005, reset_retry=0.1, **kw)


def test_open_home_move_and_verify(sim):
    with driver(sim) as g:
        g.open(home=True, settings={22: 1, 100: 80})
        assert g.banner.startswith("Grbl 1.1")
        st0 = g.status()
        # homed: GRBL leaves each axis the pull-off ($27) inside its travel [-$13x, 0]
        assert st0.idle and st0.mpos == (-1.0, -1.0, -1.0)
        assert g.rig_position(st0) == pytest.approx({"X": 89.0, "Y": 89.0, "Z": 179.0})
        st1 = g.move_to({"X": 30.0, "Y": -42.5, "Z": 120.0})
        assert st1.idle and st1.mpos == pytest.approx((-60.0, -132.5, -60.0), abs=1e-3)
        assert g.rig_position(st1) == pytest.approx({"X": 30.0, "Y": -42.5, "Z": 120.0}, abs=1e-3)
        assert any(line.startswith("G21 G90 G53 G0") for line in sim.lines_received)
        assert any(line.startswith("G4 P0") for line in sim.lines_received)
        g.spindle(1000)
        assert g.status().fields["FS"].endswith(",1000")
        assert all(known for _, known in sim.motions)


def test_errors_carry_grbl_meaning_and_alarm_10_is_known(sim):
    with driver(sim) as g:
        g.open(home=True)
        with pytest.raises(GrblError, match="error:20"):
            g.command("G7 X1")
        with pytest.raises(GrblError, match="error:3"):
            g.command("$Q")
    assert "dual axis" in ALARMS[10]
    assert "dual axis" in str(GrblAlarm(10)) and "home again" in str(GrblAlarm(10))


# --- defect 1: every reply is matched to its own command ------------------------------------


def test_defect1_late_ok_after_homing_alarm_is_not_taken_by_the_next_command(sim):
    with driver(sim) as g:
        g.open(home=True)
        sim.fail_homing = 8  # ALARM:8, then GRBL's 'ok' for $H 0.3 s later
        with pytest.raises(GrblAlarm, match="ALARM:8.*pull-off"):
            g.home()
        # the next G-code is rejected by GRBL (alarm lock) and the driver says so; the old
        # driver took the late 'ok' of $H as this line's answer
        with pytest.raises(GrblError) as e:
            g.command("G0 X-10")
        assert e.value.code == 9
        assert any("late answer to '$H'" in s for s in g.strays)
        assert ("G0 X-10", "error:9") in g.answers and ("G0 X-10", "error:9") in sim.answers
        assert g.command("$X") == ["[MSG:Caution: Unlocked]"]  # its own answer


def test_defect1_timeout_on_a_stalled_controller_then_resync(sim):
    with driver(sim, timeout=0.3) as g:
        g.open(home=True)
        sim.stall(0.6)
        with pytest.raises(GrblTimeout, match="M3 S500"):
            g.command("M3 S500")
        time.sleep(0.4)
        # the late 'ok' of M3 arrives now: it must not answer this line (GRBL rejects it)
        with pytest.raises(GrblError, match="error:20"):
            g.command("G7 X1")
        assert any("late answer to 'M3 S500'" in s for s in g.strays)


def test_defect1_feed_hold_during_a_move_raises_at_once_and_resume_continues(sim):
    sim.speed_factor = 2
    with driver(sim, move_timeout=20.0) as g:
        g.open(home=True)
        threading.Timer(0.15, sim.press_hold).start()
        t = time.monotonic()
        with pytest.raises(GrblStateError, match=r"feed hold \(Hold:0\).*resume\(\)"):
            g.move_to({"X": 0.0})
        assert time.monotonic() - t < 3.0  # not the move timeout
        g.resume()
        sim.speed_factor = 50
        st = g.move_to({"X": -20.0})  # the G4 of the held move answers itself first
        assert g.rig_position(st)["X"] == pytest.approx(-20.0)
        assert any("late answer to 'G4 P0'" in s for s in g.strays)
        with pytest.raises(GrblError, match="error:20"):
            g.command("G7 X1")


# --- defect 2: the driver owns the coordinates ----------------------------------------------


@pytest.mark.parametrize(
    "report, inches",
    [(1, 0), (0, 0), (2, 1), (1, 1)],
    ids=["MPos-mm", "WPos-mm", "WPos-inch", "MPos-inch"],
)
def test_defect2_moves_land_on_target_whatever_the_offsets_units_and_reports(report, inches):
    settings = {**DEFAULT_SETTINGS, 10: float(report), 13: float(inches)}
    with SimulatedGrbl(settings=settings, startup={0: "G20"}, **FAST) as sim:
        sim.g5x[54].update({"X": 5.0, "Y": -3.0})  # a G54 offset in the controller's EEPROM
        with driver(sim) as g:
            g.open(home=True)
            g.command("G92 X100")  # and a G92 offset, in the G20 the startup line set
            assert any(s.startswith(">G20:ok") for s in g.startup)
            st = g.move_to({"X": 30.0, "Y": -20.0})
            assert sim.pos["X"] == pytest.approx(-60.0) and sim.pos["Y"] == pytest.approx(-110.0)
            # inch reports have 4 decimals: 0.0001 in = 0.00254 deg
            want = {"X": 30.0, "Y": -20.0, "Z": 179.0}
            assert g.rig_position(st) == pytest.approx(want, abs=3e-3)
            if report & 1 == 0:
                assert "WPos" in st.fields and st.wpos[0] != pytest.approx(st.mpos[0])


def test_defect2_a_target_beyond_the_negative_travel_is_refused_before_sending(sim):
    with driver(sim) as g:
        g.open(home=True)
        n = len(sim.lines_received)
        with pytest.raises(GrblTravelError, match=r"machine position 5.*\[-180, 0\].*rig.zero"):
            g.move_to({"X": 95.0})
        assert len(sim.lines_received) == n and sim.alarms == []
        assert g.move_to({"X": -89.0}).mpos[0] == pytest.approx(-179.0)  # the far end


# --- defect 3: alarms and resets ------------------------------------------------------------


def test_defect3_soft_limit_alarm_takes_only_a_reset_then_unlocks_at_the_kept_position(sim):
    with driver(sim) as g:
        g.open(home=True)
        g.move_to({"X": 10.0})
        with pytest.raises(GrblAlarm, match="ALARM:2.*only a soft reset"):
            g.command("G53 G0 X10")  # past the travel, bypassing the driver's check
        n = len(sim.lines_received)
        with pytest.raises(GrblStateError, match=r"ignores everything but a soft reset.*'\$X'"):
            g.unlock()
        assert len(sim.lines_received) == n  # nothing was sent
        assert g.recover() == "unlocked"  # GRBL drops the first 0x18 (the post-alarm pause)
        assert sim.resets_ignored >= 1
        assert g.move_to({"X": 0.0}).mpos[0] == pytest.approx(-90.0)


def test_defect3_hard_limit_needs_homing_not_an_unlock(sim):
    with driver(sim) as g:
        g.open(home=True)
        sim.trigger_alarm(1)
        with pytest.raises(GrblStateError, match="locked after ALARM:1.*homed again"):
            g.status()
        with pytest.raises(GrblPositionUnknown, match="ALARM:1.*Home the axes.*--unlock"):
            g.recover()
        assert "$X" not in sim.lines_received[-3:]
        with pytest.raises(GrblPositionUnknown, match="ALARM:1"):
            g.move_to({"X": 0.0})
        assert g.recover(home=True) == "homed"
        g.move_to({"X": 0.0})
    assert all(known for _, known in sim.motions)


def test_defect3_a_stale_banner_on_the_wire_is_not_taken_for_the_reset(sim):
    with driver(sim, home_timeout=1.0) as g:
        g.open(home=True)
        sim.reset_delay = 0.2  # GRBL restarting: what it receives meanwhile is lost
        sim.inject("Grbl 1.1h ['$' for help]")  # a banner already on its way
        g.reset()
        g.home()  # the old driver sent $H into the restart and waited for the home timeout
        assert g.position_verified


def test_defect3_reset_during_a_move_reports_alarm3_and_forbids_motion(sim):
    sim.speed_factor = 2
    with driver(sim) as g:
        g.open(home=True)
        g.command("G21 G90 G53 G0 X-170")
        time.sleep(0.1)
        assert g.reset() == [3]
        assert not g.position_verified
        with pytest.raises(GrblPositionUnknown, match="ALARM:3"):
            g.move_to({"X": 0.0})
        with pytest.raises(GrblPositionUnknown, match="ALARM:3"):
            g.ready()  # no silent $X
        assert "$X" not in sim.lines_received


def test_defect3_open_without_homing_unlocks_only_on_confirmation(sim):
    g = driver(sim)
    with pytest.raises(GrblPositionUnknown, match="not known.*--unlock"):
        g.open(home=False)
    assert "$X" not in sim.lines_received
    g.close()
    with driver(sim) as g:
        g.open(home=False, confirm_position=True)
        assert g.position_verified and "$X" in sim.lines_received


# --- defect 4: settings before homing, reconnect honours home and re-verifies ---------------


def test_defect4_settings_are_checked_before_homing():
    settings = {**DEFAULT_SETTINGS, 20: 0.0, 22: 0.0}
    with SimulatedGrbl(settings=settings, **FAST) as sim, driver(sim) as g:
        with pytest.raises(GrblSettingsError, match=r"\$22 is 0"):
            g.open(home=True, settings={22: 1})
        assert "$H" not in sim.lines_received  # no error:5 instead of the clear message


def test_defect4_reconnect_without_homing_verifies_the_position():
    settings = {**DEFAULT_SETTINGS, 20: 0.0, 22: 0.0}
    with SimulatedGrbl(settings=settings, **FAST) as sim, driver(sim) as g:
        g.open(home=False)
        g.move_to({"X": 20.0})
        sim.drop_link(reboot=False)  # the link drops, the board keeps its position
        assert g.reconnect(home=False, settings={22: 0}, wait=0.05) == "verified"
        assert "$H" not in sim.lines_received
        g.move_to({"X": 25.0})
        sim.drop_link(reboot=True)  # the board restarts at 0: position lost
        with pytest.raises(GrblPositionUnknown, match="reports machine position X 0.*X -65"):
            g.reconnect(home=False, wait=0.05)


def test_defect4_reconnect_rechecks_settings(sim):
    with driver(sim) as g:
        g.open(home=True, settings={100: 80})
        sim.settings[100] = 100.0
        sim.drop_link()
        with pytest.raises(GrblSettingsError, match=r"\$100 is 100"):
            g.reconnect(home=True, settings={100: 80}, wait=0.05)


def test_reconnect_with_homing_after_a_reboot(sim):
    with driver(sim) as g:
        g.open(home=True)
        sim.drop_after_moves = 0
        sim.speed_factor = 2
        with pytest.raises(Exception, match="link lost"):
            g.move_to({"X": 60.0})
        sim.speed_factor = 50
        assert g.reconnect(home=True, wait=0.05) == "homed"
        assert g.rig_position(g.move_to({"X": 5.0}))["X"] == pytest.approx(5.0)


# --- defect 5: states, jogging --------------------------------------------------------------


def test_defect5_check_mode_and_door_raise_at_once(sim):
    with driver(sim, move_timeout=20.0) as g:
        g.open(home=True)
        g.command("$C")
        t = time.monotonic()
        with pytest.raises(GrblStateError, match=r"check mode.*'\$C'"):
            g.move_to({"X": 10.0})
        assert time.monotonic() - t < 2.0
    sim2 = SimulatedGrbl(**{**FAST, "speed_factor": 2}).start()
    try:
        with driver(sim2, move_timeout=20.0) as g:
            g.open(home=True)
            threading.Timer(0.15, sim2.open_door).start()
            t = time.monotonic()
            with pytest.raises(GrblStateError, match=r"safety door is open \(Door:1\)"):
                g.move_to({"X": 0.0})
            assert time.monotonic() - t < 3.0
            sim2.close_door()
            g.resume()
            sim2.speed_factor = 50
            assert g.rig_position(g.move_to({"X": 40.0}))["X"] == pytest.approx(40.0)
    finally:
        sim2.stop()


def test_defect5_jog_cancel_and_limits(sim):
    with driver(sim) as g:
        g.open(home=True)
        g.jog({"X": -10.0}, feed=6000)
        st = g.wait_idle(5)
        assert g.rig_position(st)["X"] == pytest.approx(79.0)
        sim.speed_factor = 1
        g.jog({"X": -60.0}, feed=600)
        time.sleep(0.2)
        assert g.status().state == "Jog"
        with pytest.raises(GrblStateError, match="jog is running"):
            g.move_to({"X": 0.0})
        g.jog_cancel()
        st = g.wait_idle(5)
        assert 19.0 < g.rig_position(st)["X"] < 79.0
        with pytest.raises(GrblTravelError):
            g.jog({"X": 30.0}, feed=600)
        with pytest.raises(GrblError) as e:
            g.command("$J=G21 G53 G90 X10 F600")  # GRBL's own check
        assert e.value.code == 15
        sim.speed_factor = 50
        g.move_to({"X": 0.0})


# --- the protocol layer, line by line (a scripted link, no timing) --------------------------


class ScriptedLink:
    """A fake serial port: `answer(line)` returns the lines GRBL sends back for each line
    written (realtime bytes are recorded, not answered)."""

    def __init__(self, answer):
        self.answer, self.sent, self._out = answer, [], bytearray()

    def push(self, *lines: str) -> None:
        for t in lines:
            self._out += t.encode() + b"\r\n"

    def write(self, data: bytes) -> None:
        for chunk in data.split(b"\n"):
            if chunk == b"?":
                self.push("<Idle|MPos:0.000,0.000,0.000|FS:0,0>")
            if chunk in (b"?", b"!", b"~", b"\x18", b"\x85") or not chunk:
                continue
            line = chunk.decode()
            self.sent.append(line)
            self.push(*self.answer(line))

    def read(self, n: int) -> bytes:
        if not self._out:
            time.sleep(0.001)
            return b""
        data, self._out = bytes(self._out[:n]), self._out[n:]
        return data

    @property
    def in_waiting(self) -> int:
        return len(self._out)

    def flush(self) -> None: ...

    def reset_input_buffer(self) -> None: ...

    def close(self) -> None: ...


def scripted(script: dict[str, list[str]]) -> tuple[Grbl, ScriptedLink]:
    """A driver on a link where each line gets the scripted answers (default: ok)."""
    link = ScriptedLink(lambda line: script.get(line, ["ok"]))
    g = Grbl("script://", timeout=0.2, serial_for_url=lambda port, **kw: link)
    g._connect()
    return g, link


def test_line_by_line_an_answer_after_an_alarm_is_accounted_not_reused():
    g, link = scripted({"$H": ["ALARM:8"], "M5": ["ok"], "$G": ["[GC:G0 G54]", "ok"]})
    with pytest.raises(GrblAlarm, match="ALARM:8"):
        g.command("$H")
    link.push("ok")  # GRBL's late answer to $H
    assert g.command("M5") == []
    assert link.sent == ["$H", "$G", "M5"]  # resynchronised by the marker first
    assert g.strays == ["ok: late answer to '$H'"]
    assert g.answers == [("M5", "ok")]


def test_line_by_line_a_lost_answer_is_closed_by_the_marker():
    g, link = scripted({"G4 P0": [], "G7": ["error:20"], "$G": ["[GC:G0 G54]", "ok"]})
    with pytest.raises(GrblTimeout, match="G4 P0"):
        g.command("G4 P0")
    with pytest.raises(GrblError, match="error:20"):
        g.command("G7")
    assert link.sent == ["G4 P0", "$G", "G7"]
    assert g.strays == ["(none): 'G4 P0' was never answered"]


def test_line_by_line_info_lines_belong_to_their_command_and_pushes_to_none():
    g, link = scripted({"$#": ["[G54:1.000,2.000,3.000]", "[MSG:Pgm End]", "ok"]})
    # already on the wire before the command: a push, a stray ok, a startup block's result
    link.push("[MSG:Caution: Unlocked]", "ok", ">G20:ok")
    assert g.command("$#") == ["[G54:1.000,2.000,3.000]", "[MSG:Pgm End]"]
    assert g.strays == ["ok: answers no command"] and g.startup == [">G20:ok"]


def test_line_by_line_a_banner_discards_what_waits_and_costs_the_position():
    g, link = scripted({"$H": []})
    g._verified = True
    link.push("Grbl 1.1h ['$' for help]")
    with pytest.raises(GrblTimeout):
        g.command("$H")  # the banner came before: the controller restarted
    assert not g.position_verified and "restarted unexpectedly" in g._lost
    g, link = scripted({"G0 X1": ["ALARM:2", "[MSG:Reset to continue]"]})
    with pytest.raises(GrblAlarm, match="ALARM:2"):
        g.command("G0 X1")
    with pytest.raises(GrblStateError, match="Reset to continue"):
        g.command("$X")
    assert link.sent == ["G0 X1"]


def test_parse_line_kinds():
    from silkjax_rig.grbl import parse_line

    m = parse_line("<Idle|WPos:1.000,2.000,3.000|FS:0,0|WCO:-1.000,0.000,5.500>")
    assert m.kind == "status" and m.status.wpos == (1, 2, 3) and m.status.wco == (-1, 0, 5.5)
    assert m.status.mpos == () and m.status.base == "Idle"
    assert parse_line("<Hold:0|MPos:0,0,0|FS:0,0>").status.base == "Hold"
    assert parse_line(">G20:ok").kind == "startup"
    assert parse_line(">G1X5:error:22").code == 22
    assert parse_line("[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]").kind == "msg"
    assert parse_line("ALARM:10").code == 10


def test_a_tty_gone_under_flush_is_a_lost_link_not_a_termios_traceback():
    """A USB serial unplugged (or a pty closed) while pyserial flushes raises termios.error
    (EIO) from tcdrain, which is not an OSError: it escaped the driver as a traceback (seen
    once in CI, where the simulator's link dropped mid-write). Now it is a lost link, as the
    other serial failures are, which the capture session turns into its resumable stop."""
    termios = pytest.importorskip("termios")
    g, link = scripted({})

    def gone() -> None:
        raise termios.error(5, "Input/output error")

    link.flush = gone
    with pytest.raises(GrblConnectionError, match=r"link lost while writing .*Input/output"):
        g.command("M5")
    assert g._ser is None  # closed: a reconnect opens it anew
