"""A simulated GRBL 1.1 controller on a pseudo-terminal, so the real driver (:mod:`silkjax_rig.grbl`)
can be tested and rehearsed without hardware.

It behaves like a stock GRBL 1.1h (``gnea/grbl``, ``doc/markdown/interface.md``,
``commands.md``, ``jogging.md``, ``settings.md``) in the ways the driver depends on:

- **Streaming.** Lines are executed one after another, each answered ``ok``/``error:N``; a line
  that waits (``G4`` until the planner is empty, ``$H`` until homing ends) holds back the lines
  after it, exactly as GRBL's serial buffer does. Realtime bytes (``?``, ``!``, ``~``, 0x18,
  0x85) act at once.
- **Coordinates.** Machine travel with soft limits on is ``[-$13x, 0]``; homing (``$H``, towards
  +, or − for axes set in ``$23``) leaves each axis at ``-$27`` (or ``-$13x + $27``). G20/G21,
  G90/G91, G53, G54–G59 (``G10 L2``/``L20``, kept across resets), G92/G92.1 (cleared by a reset).
  Reports give ``MPos`` or ``WPos`` by ``$10`` bit 0, in inches with ``$13=1``, with ``WCO`` in
  the first report after a reset, when it changes and every 10th report; ``$#`` and ``$G``.
- **Startup lines** ``$N0``/``$N1`` run after a reset when not in alarm and after homing,
  reported as ``>line:ok``.
- **Alarms.** A soft limit (ALARM:2) or hard limit (ALARM:1) stops everything and prints
  ``[MSG:Reset to continue]``: until a soft reset nothing else is read and ``?`` is not answered,
  and a 0x18 arriving within :attr:`reset_pause` seconds of the alarm is lost (GRBL clears
  pending resets when it enters that lock). A reset during motion gives ALARM:3, during homing
  ALARM:6; after an alarm-state reset GRBL stays in Alarm. A homing failure (injected with
  :attr:`fail_homing`) prints its alarm and the ``ok`` of ``$H`` :attr:`late_ok_delay` seconds
  later.
- **States.** ``Hold:0`` after ``!`` (or :meth:`press_hold`), resumed by ``~``; ``Door:1``/
  ``Door:0`` with :meth:`open_door`/:meth:`close_door`; ``Check`` mode (``$C``, left with a
  reset); ``Jog`` (``$J=``, cancelled by 0x85, beyond travel ``error:15``).

Fault injection: a link dropped mid-move (the pty closes and a new one appears at the same path,
as a USB controller re-enumerates; with ``reboot=True`` the controller also restarts), garbage
bytes, slow replies, a stalled controller (:meth:`stall`), a hard limit mid-move
(:attr:`hard_limit_after_moves`). For tests it records every executed motion with whether the
controller's position was known then (:attr:`motions`).

The port is a symbolic link (:attr:`SimulatedGrbl.port`) to the current pty's slave device.
"""

from __future__ import annotations

import os
import re
import select
import tempfile
import threading
import time
from collections import deque

__all__ = ["SimulatedGrbl", "DEFAULT_SETTINGS", "ZERO"]

DEFAULT_SETTINGS = {
    0: 10.0,
    1: 25.0,
    2: 0.0,
    3: 0.0,
    4: 0.0,
    5: 0.0,
    6: 0.0,
    10: 1.0,
    11: 0.010,
    12: 0.002,
    13: 0.0,
    20: 1.0,
    21: 0.0,
    22: 1.0,
    23: 0.0,
    24: 25.0,
    25: 500.0,
    26: 250.0,
    27: 1.0,
    30: 1000.0,
    31: 0.0,
    32: 0.0,
    100: 80.0,
    101: 80.0,
    102: 80.0,  # steps per degree
    110: 3600.0,
    111: 3600.0,
    112: 3600.0,  # max rate, degrees per minute
    120: 360.0,
    121: 360.0,
    122: 360.0,  # acceleration (not simulated)
    130: 180.0,
    131: 180.0,
    132: 360.0,  # max travel, degrees
}
"""Settings of the simulated goniometer: arms X (light) and Y (camera), Z (turntable), homing
and soft limits on (stock GRBL 1.1h otherwise: ``$10=1`` MPos reports, ``$13=0`` millimetres)."""

ZERO = {"X": -90.0, "Y": -90.0, "Z": -180.0, "A": 0.0}
"""Machine position of each simulated axis at rig angle 0 (the arms home at +90°, the turntable
at +180°): the ``[rig.zero]`` a plan for this rig gives (docs/rig.md)."""

_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")
_LOST = {1, 3, 6, 7, 8, 9, 10}
_JOG_CANCEL = 0x85


class SimulatedGrbl:
    """The simulated controller (see the module docstring).

    **Arguments:** `axes` letters; `settings` (defaults :data:`DEFAULT_SETTINGS`);
    `speed_factor` scales simulated motion speed (tests run faster than real time);
    `late_ok_delay` seconds between a homing alarm and the ``ok`` of ``$H``; `reset_pause`
    seconds after ALARM:1/2 during which a soft reset is lost; `startup` startup lines
    (``{0: "G20"}``, as ``$N0=G20`` stores).
    """

    def __init__(
        self,
        *,
        axes: str = "XYZ",
        settings: dict[int, float] | None = None,
        speed_factor: float = 1.0,
        version: str = "1.1h",
        late_ok_delay: float = 0.5,
        reset_pause: float = 0.5,
        startup: dict[int, str] | None = None,
    ):
        self.axes = axes
        self.settings = dict(DEFAULT_SETTINGS if settings is None else settings)
        self.speed_factor = speed_factor
        self.version = version
        self.late_ok_delay, self.reset_pause = late_ok_delay, reset_pause
        self.reset_delay = 0.02  # a soft reset's restart: bytes arriving meanwhile are lost
        self.startup = dict(startup or {})
        self.g5x = {n: {a: 0.0 for a in axes} for n in range(54, 60)}  # "EEPROM"
        # fault injection
        self.drop_after_moves: int | None = None
        self.drop_reboots = True
        self.hard_limit_after_moves: int | None = None
        self.fail_homing: int | None = None
        self.garbage_every: int | None = None
        self.reply_delay = 0.0
        # records
        self.moves_done = 0
        self.lines_received: list[str] = []
        self.motions: list[tuple[str, bool]] = []
        self.alarms: list[int] = []
        self.answers: list[tuple[str, str]] = []
        self._current = ""
        self._restart_at: float | None = None
        self.resets = 0
        self.resets_ignored = 0
        self._replies = 0
        self._drop_pending = False
        self._hard_pending = False
        self._dir = tempfile.mkdtemp(prefix="silkjax-grbl-")
        self.port = os.path.join(self._dir, "ttyGRBL")
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._open_pty()
        self._boot()
        self._thread = threading.Thread(target=self._run, name="SimulatedGrbl", daemon=True)

    # -- pty ----------------------------------------------------------------------------------

    def _open_pty(self) -> None:
        import tty

        self._master, slave = os.openpty()
        tty.setraw(slave)
        self._slave_name = os.ttyname(slave)
        self._slave = slave  # kept open so the pty survives between the driver's connections
        tmp = self.port + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(self._slave_name, tmp)
        os.replace(tmp, self.port)
        self._inbuf = b""

    def _boot(self) -> None:
        """Power-up: position 0 and unknown, Alarm if homing is enabled, banner sent."""
        self.pos = {a: 0.0 for a in self.axes}
        self.pwm = 0.0
        self.state = "Alarm" if self.settings.get(22, 0) else "Idle"
        self.position_known = not self.settings.get(22, 0)
        self._clear_motion()
        self._door: str | None = None
        self._locked = False
        self._reset_ignore_until = 0.0
        self._stall_until = 0.0
        self._parser_reset()
        self._banner(time.monotonic())

    def _clear_motion(self) -> None:
        self._moves: list[dict] = []
        self._hold = False
        self._rxq: deque[str] = deque()
        self._block: tuple | None = None

    def _parser_reset(self) -> None:
        self.g92 = {a: 0.0 for a in self.axes}
        self.wcs, self.mm, self.absolute, self.motion, self.feed = 54, True, True, 0, 0.0
        self._wco_count = 0
        self._last_wco: tuple | None = None

    def _banner(self, now: float) -> None:
        self._send(f"\r\nGrbl {self.version} ['$' for help]")
        if self.state == "Alarm":
            self._send("[MSG:'$H'|'$X' to unlock]")
        else:
            self._run_startup(now)

    def _run_startup(self, now: float) -> None:
        for n in sorted(self.startup):
            line = self.startup[n]
            if line:
                code = self._gcode(line.upper().replace(" ", ""), now, startup=True)
                self._send(f">{line}:" + ("ok" if not code else f"error:{code}"))

    def drop_link(self, *, reboot: bool | None = None) -> None:
        """Drop the link now: the pty disappears (the driver sees an I/O error or silence) and
        a new one appears at :attr:`port`. With `reboot` (default :attr:`drop_reboots`) the
        controller restarts (position lost); without it, it carries on (a link that drops
        without resetting the board)."""
        with self._lock:
            for fd in (self._master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._open_pty()
            if self.drop_reboots if reboot is None else reboot:
                self._boot()
            else:
                self._rxq.clear()

    def start(self) -> SimulatedGrbl:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            os.unlink(self.port)
            os.rmdir(self._dir)
        except OSError:
            pass

    def __enter__(self) -> SimulatedGrbl:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _send(self, text: str) -> None:
        if text == "ok" or text.startswith("error:"):
            self.answers.append((self._current, text))
        data = (text + "\r\n").encode("ascii")
        self._replies += 1
        if self.garbage_every and self._replies % self.garbage_every == 0:
            data = bytes([0xFF, 0x00, 0x13]) + b"%$#\x07garbage" + b"\r\n" + data
        if self.reply_delay:
            time.sleep(self.reply_delay)
        try:
            os.write(self._master, data)
        except OSError:
            pass

    # -- operator and fault actions -----------------------------------------------------------

    def press_hold(self) -> None:
        """The controller's feed-hold button (as ``!``)."""
        with self._lock:
            self._realtime(ord("!"), time.monotonic())

    def open_door(self) -> None:
        """Open the safety door: motion stops (``Door:1``) until it is closed and resumed."""
        with self._lock:
            now = time.monotonic()
            self._pause(now)
            self._door = "open"

    def close_door(self) -> None:
        """Close the safety door (``Door:0``): a cycle start (``~``) resumes."""
        with self._lock:
            if self._door:
                self._door = "closed"

    def stall(self, seconds: float) -> None:
        """The controller stops answering for `seconds` (lines wait; nothing is lost)."""
        with self._lock:
            self._stall_until = time.monotonic() + seconds

    def inject(self, text: str) -> None:
        """Put a line on the wire now (e.g. a stale banner)."""
        with self._lock:
            self._send(text)

    def reset_now(self) -> None:
        """A reset now, as the reset button, a brown-out or a watchdog would (0x18's effect:
        motion cleared, ALARM:3 if it moved, a banner)."""
        with self._lock:
            self._soft_reset(time.monotonic())

    def trigger_alarm(self, code: int = 1) -> None:
        """Raise an alarm now (1: a hard limit switch closes; as GRBL's limit interrupt, only
        outside the Alarm state)."""
        with self._lock:
            if code == 1 and self.state == "Alarm":
                return
            self._alarm(code, time.monotonic())

    # -- motion -------------------------------------------------------------------------------

    def _rate(self, axis: str) -> float:
        return self.settings.get(110 + self.axes.index(axis), 3600.0) / 60.0 * self.speed_factor

    def _planned_end(self) -> dict[str, float]:
        return dict(self._moves[-1]["target"]) if self._moves else dict(self.pos)

    def _held(self) -> bool:
        return self._hold or self._door is not None

    def _update(self, now: float) -> None:
        """Advance the motion queue to time `now`."""
        if self._held():
            return
        while self._moves:
            s = self._moves[0]
            if s["t0"] is None:
                s["t0"], s["start"] = now, dict(self.pos)
            f = 1.0 if s["dur"] <= 0 else (now - s["t0"]) / s["dur"]
            if s["kind"] == "home" and s["fail"] and f >= 0.5:
                line = self._block[-1] if self._block else "$H"
                self._moves.clear()
                self._alarm(s["fail"], now)
                self._block = ("late", now + self.late_ok_delay, line)
                return
            if f < 1.0:
                for a in self.axes:
                    self.pos[a] = s["start"][a] + (s["target"][a] - s["start"][a]) * max(f, 0.0)
                return
            self.pos.update(s["target"])
            end = s["t0"] + s["dur"]
            self._moves.pop(0)
            if s["kind"] == "home":
                self._homed(now)
            else:
                self.moves_done += 1
            if self._moves:
                self._moves[0]["t0"], self._moves[0]["start"] = end, dict(self.pos)
        if self.state in ("Run", "Jog"):
            self.state = "Idle"

    def _pause(self, now: float) -> None:
        self._update(now)
        if self._moves and self._moves[0]["t0"] is not None:
            s = self._moves[0]
            f = 1.0 if s["dur"] <= 0 else min(max((now - s["t0"]) / s["dur"], 0.0), 1.0)
            s["dur"] *= 1.0 - f
            s["t0"] = None

    def _queue(self, target: dict[str, float], feed: float | None, kind: str) -> None:
        start = self._planned_end()
        full = {a: target.get(a, start[a]) for a in self.axes}
        if feed:
            dist = max(abs(full[a] - start[a]) for a in self.axes)
            dur = dist / (feed / 60.0 * self.speed_factor)
        else:
            dur = max(abs(full[a] - start[a]) / self._rate(a) for a in self.axes)
        self._moves.append(
            {"start": start, "target": full, "t0": None, "dur": dur, "kind": kind, "fail": None}
        )

    def _travel(self, target: dict[str, float]) -> bool:
        """GRBL's soft-limit test: machine positions within [-max travel, 0]."""
        if not self.settings.get(20, 0):
            return True
        for a, v in target.items():
            travel = self.settings.get(130 + self.axes.index(a), 1e9)
            if not -travel - 1e-6 <= v <= 1e-6:
                return False
        return True

    def _home_position(self) -> dict[str, float]:
        mask = int(self.settings.get(23, 0))
        pull = self.settings.get(27, 1.0)
        out = {}
        for i, a in enumerate(self.axes):
            travel = self.settings.get(130 + i, 0.0)
            out[a] = -travel + pull if mask & (1 << i) else -pull
        return out

    def _homed(self, now: float) -> None:
        self.state = "Idle"
        self.position_known = True
        line = self._block[-1] if self._block else "$H"
        self._block = None
        self._run_startup(now)
        self._current = line
        self._send("ok")

    def _alarm(self, code: int, now: float) -> None:
        self._update(now)
        self._moves.clear()
        self._hold = False
        self._block = None
        self.state = "Alarm"
        self.alarms.append(code)
        if code in _LOST:
            self.position_known = False
        self._send(f"ALARM:{code}")
        if code in (1, 2):
            self._send("[MSG:Reset to continue]")
            self._locked = True
            self._reset_ignore_until = now + self.reset_pause

    def _wco(self) -> dict[str, float]:
        return {a: self.g5x[self.wcs][a] + self.g92[a] for a in self.axes}

    def _status(self) -> str:
        if self._door:
            state = "Door:1" if self._door == "open" else "Door:0"
        elif self._hold:
            state = "Hold:0"
        else:
            state = self.state
        inch = bool(self.settings.get(13, 0))
        u, nd = (25.4, 4) if inch else (1.0, 3)
        wco = self._wco()
        if int(self.settings.get(10, 1)) & 1:
            kind, p = "MPos", self.pos
        else:
            kind, p = "WPos", {a: self.pos[a] - wco[a] for a in self.axes}
        xyz = ",".join(f"{p[a] / u:.{nd}f}" for a in self.axes)
        out = f"<{state}|{kind}:{xyz}|FS:0,{self.pwm:g}"
        key = tuple(round(wco[a], 6) for a in self.axes)
        if self._wco_count <= 0 or key != self._last_wco:
            out += "|WCO:" + ",".join(f"{wco[a] / u:.{nd}f}" for a in self.axes)
            self._wco_count, self._last_wco = 10, key
        else:
            self._wco_count -= 1
        return out + ">"

    # -- protocol -----------------------------------------------------------------------------

    def _realtime(self, b: int, now: float) -> bool:
        if b == ord("?"):
            if not self._locked and now >= self._stall_until:
                self._update(now)
                self._send(self._status())
        elif b == ord("!"):
            if self.state not in ("Alarm", "Check", "Home") and not self._hold:
                self._pause(now)
                self._hold = True
        elif b == ord("~"):
            if self._door == "open":
                pass
            elif self._hold or self._door:
                self._hold, self._door = False, None
        elif b == 0x18:
            if now < self._reset_ignore_until:
                self.resets_ignored += 1  # lost in the pause after a critical alarm
            elif self._restart_at is None:
                self._restart_at = now + self.reset_delay  # restarts, then the banner
        elif b == _JOG_CANCEL:
            if self.state == "Jog":
                self._update(now)
                self._moves.clear()
                self._hold = False
                self.state = "Idle"
        else:
            return False
        return True

    def _soft_reset(self, now: float) -> None:
        self.resets += 1
        self._update(now)
        moving = bool(self._moves) and (self.state in ("Run", "Jog", "Home") or self._hold)
        homing = self.state == "Home"
        self._clear_motion()
        self._inbuf = b""
        self._locked = False
        self._door = None
        if homing:
            self._alarm(6, now)
        elif moving:
            self._alarm(3, now)
        elif self.state == "Check":
            self.state = "Idle"
        self._parser_reset()
        self._banner(now)

    def _line(self, line: str, now: float) -> None:
        self.lines_received.append(line)
        self._current = line
        text = re.sub(r"\(.*?\)|;.*$", "", line).strip().upper().replace(" ", "")
        if not text:
            self._send("ok")
            return
        if text.startswith("$"):
            return self._dollar(text, now)
        if self.state == "Alarm":
            self._send("error:9")
            return
        code = self._gcode(text, now)
        if code is None:
            return  # answered later (G4), or an alarm
        self._send("ok" if code == 0 else f"error:{code}")

    def _words(self, text: str):
        words = _WORD.findall(text)
        if "".join(f"{a}{b}" for a, b in words) != text:
            bad = re.sub(_WORD, "", text)
            return 1 if bad and not bad[0].isdigit() and bad[0] not in "-+." else 2
        letters = [a for a, _ in words if a not in "GM"]
        if len(set(letters)) != len(letters):
            return 25
        return words

    def _gcode(self, text: str, now: float, *, startup: bool = False) -> int | None:
        words = self._words(text)
        if isinstance(words, int):
            return words
        g = [float(v) for a, v in words if a == "G"]
        m = [float(v) for a, v in words if a == "M"]
        vals = {a: float(v) for a, v in words if a not in "GM"}
        ok_g = (0, 1, 4, 10, 17, 20, 21, 53, 54, 55, 56, 57, 58, 59, 90, 91, 92, 92.1, 94)
        if any(c not in ok_g for c in g) or any(c not in (3, 4, 5) for c in m):
            return 20
        if any(a not in self.axes and a not in "FPSL" for a in vals):
            return 20
        if 20 in g:
            self.mm = False
        if 21 in g:
            self.mm = True
        if 90 in g:
            self.absolute = True
        if 91 in g:
            self.absolute = False
        for c in g:
            if 54 <= c <= 59:
                self.wcs = int(c)
        u = 1.0 if self.mm else 25.4
        if "F" in vals:
            self.feed = vals["F"] * u
        axes = {a: v * u for a, v in vals.items() if a in self.axes}
        if 3 in m or 4 in m:
            self.pwm = vals.get("S", self.pwm)
        if 5 in m:
            self.pwm = 0.0
        if 4 in g:
            if "P" not in vals:
                return 28
            if self.state == "Check" or startup:
                return 0
            self._block = ("dwell", now + vals["P"], self._current)
            return None
        if 10 in g:
            if vals.get("L") not in (2.0, 20.0) or "P" not in vals:
                return 28
            n = int(vals["P"]) + 53 if vals["P"] else self.wcs
            if n not in self.g5x:
                return 29
            for a, v in axes.items():
                if vals["L"] == 2.0:
                    self.g5x[n][a] = v
                else:  # the current position becomes v in that system
                    self.g5x[n][a] = self._planned_end()[a] - self.g92[a] - v
            return 0
        if 92.1 in g:
            self.g92 = {a: 0.0 for a in self.axes}
            return 0
        if 92 in g:
            end = self._planned_end()
            for a, v in axes.items():
                self.g92[a] = end[a] - self.g5x[self.wcs][a] - v
            return 0
        motion = next((int(c) for c in g if c in (0, 1)), None)
        if motion is not None:
            self.motion = motion
        if not axes:
            return 0
        if startup:
            return 20  # no motion from a startup line in this simulation
        base = self._planned_end()
        wco = self._wco()
        target = {}
        for a, v in axes.items():
            if 53 in g:
                target[a] = v
            elif self.absolute:
                target[a] = v + wco[a]
            else:
                target[a] = base[a] + v
        if self.motion == 1 and not self.feed:
            return 22
        if self.state == "Check":
            return 0
        if not self._travel(target):
            self._alarm(2, now)
            return None
        self._queue(target, self.feed if self.motion == 1 else None, "line")
        self.state = "Run"
        self.motions.append((text, self.position_known))
        self._inject_after_move()
        return 0

    def _inject_after_move(self) -> None:
        n = self.moves_done + len(self._moves)
        if self.drop_after_moves is not None and n > self.drop_after_moves:
            self.drop_after_moves = None
            self._drop_pending = True
        if self.hard_limit_after_moves is not None and n > self.hard_limit_after_moves:
            self.hard_limit_after_moves = None
            self._hard_pending = True

    def _jog(self, body: str, now: float) -> None:
        if self.state not in ("Idle", "Jog") or self._held():
            return self._send("error:8")
        words = self._words(body)
        if isinstance(words, int):
            return self._send(f"error:{words}")
        g = [float(v) for a, v in words if a == "G"]
        vals = {a: float(v) for a, v in words if a not in "G"}
        if any(c not in (20, 21, 53, 90, 91) for c in g) or any(
            a not in self.axes and a != "F" for a in vals
        ):
            return self._send("error:16")
        if not vals.get("F"):
            return self._send("error:22")
        u = 25.4 if 20 in g or (not self.mm and 21 not in g) else 1.0
        absolute = 90 in g or (self.absolute and 91 not in g)
        base, wco = self._planned_end(), self._wco()
        target = {}
        for a, v in vals.items():
            if a == "F":
                continue
            if 53 in g:
                target[a] = v * u
            elif absolute:
                target[a] = v * u + wco[a]
            else:
                target[a] = base[a] + v * u
        if not self._travel({**base, **target}):
            return self._send("error:15")
        self._queue(target, vals["F"] * u, "jog")
        self.state = "Jog"
        self.motions.append(("$J=" + body, self.position_known))
        self._send("ok")

    def _dollar(self, text: str, now: float) -> None:
        if text == "$$":
            if self.state in ("Run", "Jog", "Home") or self._hold:
                return self._send("error:8")
            for k in sorted(self.settings):
                v = self.settings[k]
                self._send(f"${k}={v:.3f}" if v % 1 else f"${k}={int(v)}")
            self._send("ok")
        elif text == "$#":
            u, nd = (25.4, 4) if self.settings.get(13, 0) else (1.0, 3)

            def fmt(d):
                return ",".join(f"{d[a] / u:.{nd}f}" for a in self.axes)

            for n in range(54, 60):
                self._send(f"[G{n}:{fmt(self.g5x[n])}]")
            zero = {a: 0.0 for a in self.axes}
            self._send(f"[G28:{fmt(zero)}]")
            self._send(f"[G30:{fmt(zero)}]")
            self._send(f"[G92:{fmt(self.g92)}]")
            self._send(f"[TLO:{0:.{nd}f}]")
            self._send(f"[PRB:{fmt(zero)}:0]")
            self._send("ok")
        elif text == "$G":
            mode = (
                f"G{self.motion} G{self.wcs} G17 G{21 if self.mm else 20} "
                f"G{90 if self.absolute else 91} G94 M{3 if self.pwm else 5} M9 T0 "
                f"F{self.feed:g} S{self.pwm:g}"
            )
            self._send(f"[GC:{mode}]")
            self._send("ok")
        elif text == "$I":
            self._send(f"[VER:{self.version}.20190830:]")
            self._send("[OPT:V,15,128]")
            self._send("ok")
        elif text == "$N":
            for n in (0, 1):
                self._send(f"$N{n}={self.startup.get(n, '')}")
            self._send("ok")
        elif re.fullmatch(r"\$N[01]=.*", text):
            if self.state not in ("Idle", "Alarm"):
                return self._send("error:8")
            self.startup[int(text[2])] = text[4:]
            self._send("ok")
        elif text == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._send("[MSG:Caution: Unlocked]")
            self._send("ok")
        elif text == "$H":
            if not self.settings.get(22, 0):
                return self._send("error:5")
            if self._door:
                return self._send("error:13")
            if self.state not in ("Idle", "Alarm"):
                return self._send("error:8")
            self.state = "Home"
            target = self._home_position()
            dur = max(abs(self.pos[a] - target[a]) / self._rate(a) for a in self.axes)
            self._moves = [
                {
                    "start": dict(self.pos),
                    "target": target,
                    "t0": now,
                    "dur": max(dur, 0.01),
                    "kind": "home",
                    "fail": self.fail_homing,
                }
            ]
            self.fail_homing = None
            self._block = ("home", self._current)
        elif text == "$C":
            if self.state == "Check":
                self._send("[MSG:Disabled]")
                self._send("ok")
                self._soft_reset(now)
            elif self.state != "Idle":
                self._send("error:8")
            else:
                self.state = "Check"
                self._send("[MSG:Enabled]")
                self._send("ok")
        elif text.startswith("$J="):
            self._jog(text[3:], now)
        elif re.fullmatch(r"\$\d+=[-+]?\d*\.?\d+", text):
            if self.state not in ("Idle", "Alarm"):
                return self._send("error:8")
            k, v = text[1:].split("=")
            if int(k) == 20 and float(v) and not self.settings.get(22, 0):
                return self._send("error:10")
            self.settings[int(k)] = float(v)
            self._send("ok")
        else:
            self._send("error:3")

    def _process(self, now: float) -> None:
        """Unblock a waiting line, then execute queued lines until one waits."""
        if self._block is not None:
            kind = self._block[0]
            if kind == "dwell" and not self._moves and not self._held() and now >= self._block[1]:
                self._current = self._block[-1]
                self._block = None
                self._send("ok")
            elif kind == "late" and now >= self._block[1]:
                self._current = self._block[-1]
                self._block = None
                self._send("ok")  # the $H that failed is answered after its alarm
        while self._rxq and self._block is None and not self._locked and now >= self._stall_until:
            if self.state == "Jog" and not self._rxq[0].upper().startswith("$J="):
                break  # GRBL finishes a jog before it reads a non-jog line
            self._line(self._rxq.popleft(), now)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                master = self._master
            try:
                r, _, _ = select.select([master], [], [], 0.005)
            except (OSError, ValueError):
                time.sleep(0.01)
                continue
            now = time.monotonic()
            with self._lock:
                if master != self._master:
                    continue
                if r:
                    try:
                        data = os.read(master, 1024)
                    except OSError:
                        data = b""
                    for b in data:
                        if self._restart_at is not None:
                            continue  # restarting: GRBL flushes what arrives
                        if self._realtime(b, now):
                            continue
                        if b in (10, 13):
                            line = self._inbuf.decode("ascii", "replace")
                            self._inbuf = b""
                            if b == 10 or line:
                                self._rxq.append(line)
                        else:
                            self._inbuf += bytes([b])
                if self._restart_at is not None and now >= self._restart_at:
                    self._restart_at = None
                    self._soft_reset(now)
                self._update(now)
                if (self._drop_pending or self._hard_pending) and self._moves:
                    s = self._moves[0]
                    if s["t0"] is not None and now - s["t0"] > 0.3 * s["dur"]:  # mid-move
                        if self._hard_pending:
                            self._hard_pending = False
                            self._alarm(1, now)
                        else:
                            self._drop_pending = False
                            self.drop_link()
                            continue
                self._process(now)
