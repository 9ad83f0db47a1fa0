"""A simulated GRBL 1.1 controller on a pseudo-terminal, so the real driver (:mod:`rig.grbl`)
can be tested and rehearsed without hardware.

It answers like GRBL: the banner after a soft reset (0x18), ``ok``/``error:N`` per line, ``$$``,
``$X``, ``$H``, ``$N=V``, G0/G1 (absolute or relative), G4 dwell (answered when the planner is
empty), M3/M5 (the PWM output), ``?`` status reports whose position moves at finite speed,
``!`` feed hold and ``~`` resume, soft limits (ALARM:2), reset during motion (ALARM:3), and
error codes for what it does not understand. Faults can be injected: a link dropped mid-move
(the pty closes and a new one appears at the same path, as a USB controller re-enumerates after a
reboot), garbage bytes, slow replies.

The port is a symbolic link (:attr:`SimulatedGrbl.port`) to the current pty's slave device.
"""

from __future__ import annotations

import os
import re
import select
import tempfile
import threading
import time

__all__ = ["SimulatedGrbl", "DEFAULT_SETTINGS"]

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
"""Settings of the simulated goniometer: arms X (light) and Y (camera), Z (turntable)."""

_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


class SimulatedGrbl:
    """The simulated controller (see the module docstring).

    **Arguments:** `axes` letters; `settings` (defaults :data:`DEFAULT_SETTINGS`); `origin`
    machine position of each axis's travel start: soft limits are ``origin ≤ pos ≤ origin +
    max travel`` (GRBL's are ``-travel ≤ pos ≤ 0`` after homing; an origin keeps them general);
    `speed_factor` scales simulated motion speed (tests run faster than real time).
    """

    def __init__(
        self,
        *,
        axes: str = "XYZ",
        settings: dict[int, float] | None = None,
        origin: dict[str, float] | None = None,
        speed_factor: float = 1.0,
        version: str = "1.1h",
    ):
        self.axes = axes
        self.settings = dict(DEFAULT_SETTINGS if settings is None else settings)
        if origin is None:  # arms from -90 to +90 deg, the turntable from -180 to +180
            origin = {a: (-180.0 if a == "Z" else -90.0) for a in axes}
        self.origin = dict(origin)
        self.speed_factor = speed_factor
        self.version = version
        self.pos = {a: 0.0 for a in axes}
        self.pwm = 0.0
        self.state = "Alarm" if self.settings.get(22, 0) else "Idle"
        self._moves: list[tuple[dict, dict, float, float]] = []  # (start, target, t0, duration)
        self._hold_at: float | None = None
        self._absolute = True
        self._waiting_dwell = False
        self._dwell_until = 0.0
        # fault injection
        self.drop_after_moves: int | None = None
        self.garbage_every: int | None = None
        self.reply_delay = 0.0
        self.moves_done = 0
        self.lines_received: list[str] = []
        self._replies = 0
        self._drop_pending = False
        self._homing = False
        self._dir = tempfile.mkdtemp(prefix="silkjax-grbl-")
        self.port = os.path.join(self._dir, "ttyGRBL")
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._open_pty()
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
        self._boot()

    def _boot(self) -> None:
        """Power-up: position lost (0), Alarm if homing is enabled, banner sent."""
        self.pos = {a: 0.0 for a in self.axes}
        self._moves.clear()
        self.state = "Alarm" if self.settings.get(22, 0) else "Idle"
        self._banner()

    def _banner(self) -> None:
        self._send(f"\r\nGrbl {self.version} ['$' for help]")
        if self.state == "Alarm":
            self._send("[MSG:'$H'|'$X' to unlock]")

    def drop_link(self) -> None:
        """Drop the link now: the pty disappears (the driver sees an I/O error or silence) and
        a new one appears at :attr:`port` with a freshly booted controller."""
        with self._lock:
            for fd in (self._master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._open_pty()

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

    # -- motion -------------------------------------------------------------------------------

    def _rate(self, axis: str) -> float:
        return self.settings.get(110 + self.axes.index(axis), 3600.0) / 60.0 * self.speed_factor

    def _update(self, now: float) -> None:
        """Advance the motion queue to time `now`."""
        if self._hold_at is not None:
            return
        while self._moves:
            start, target, t0, dur = self._moves[0]
            f = 1.0 if dur <= 0 else (now - t0) / dur
            if f < 1.0:
                for a in self.axes:
                    self.pos[a] = start[a] + (target[a] - start[a]) * max(f, 0.0)
                self.state = "Run" if self.state != "Home" else "Home"
                return
            self.pos.update(target)
            self._moves.pop(0)
            self.moves_done += 1
            if self._moves:
                s2, t2, _, d2 = self._moves[0]
                self._moves[0] = (dict(self.pos), t2, t0 + dur, d2)
        if self.state in ("Run", "Home"):
            self.state = "Idle"

    def _queue_move(self, target: dict[str, float], feed: float | None) -> None:
        start = dict(self._moves[-1][1]) if self._moves else dict(self.pos)
        full = {a: target.get(a, start[a]) for a in self.axes}
        if feed:
            dist = max(abs(full[a] - start[a]) for a in self.axes)
            dur = dist / (feed / 60.0 * self.speed_factor)
        else:
            dur = max(abs(full[a] - start[a]) / self._rate(a) for a in self.axes)
        t0 = time.monotonic() if not self._moves else 0.0
        if not self._moves:
            self._moves.append((start, full, t0, dur))
        else:
            self._moves.append((start, full, 0.0, dur))
        self.state = "Run"

    def _in_limits(self, target: dict[str, float]) -> bool:
        if not self.settings.get(20, 0):
            return True
        for a, v in target.items():
            lo = self.origin.get(a, 0.0)
            hi = lo + self.settings.get(130 + self.axes.index(a), 1e9)
            if not lo - 1e-9 <= v <= hi + 1e-9:
                return False
        return True

    def _status(self) -> str:
        state = self.state if self._hold_at is None else "Hold:0"
        mpos = ",".join(f"{self.pos[a]:.3f}" for a in self.axes)
        return f"<{state}|MPos:{mpos}|FS:0,{self.pwm:g}>"

    # -- protocol -----------------------------------------------------------------------------

    def _realtime(self, b: int, now: float) -> bool:
        if b == ord("?"):
            self._update(now)
            self._send(self._status())
        elif b == ord("!"):
            if self._moves and self._hold_at is None:
                self._update(now)
                self._hold_at = now
        elif b == ord("~"):
            if self._hold_at is not None:
                held = now - self._hold_at
                self._hold_at = None
                if self._moves:
                    s, t, t0, d = self._moves[0]
                    self._moves[0] = (s, t, t0 + held, d)
        elif b == 0x18:
            self._update(now)
            moving = bool(self._moves)
            self._moves.clear()
            self._hold_at = None
            self._waiting_dwell = False
            if moving:
                self.state = "Alarm"
                self._send("ALARM:3")
            self._banner()
        else:
            return False
        return True

    def _line(self, line: str, now: float) -> None:
        self.lines_received.append(line)
        text = line.strip().upper().replace(" ", "")
        if not text:
            self._send("ok")
            return
        if text.startswith("$"):
            return self._dollar(text, now)
        if self.state == "Alarm":
            self._send("error:9")
            return
        words = _WORD.findall(text)
        if "".join(f"{a}{b}" for a, b in words) != text:
            # something that is not letter+number pairs
            bad = re.sub(_WORD, "", text)
            self._send(
                "error:1" if bad and not bad[0].isdigit() and bad[0] not in "-+." else "error:2"
            )
            return
        letters = [a for a, _ in words]
        if len(set(letters) - {"G", "M"}) != len([x for x in letters if x not in "GM"]):
            self._send("error:25")
            return
        g = [float(v) for a, v in words if a == "G"]
        m = [float(v) for a, v in words if a == "M"]
        vals = {a: float(v) for a, v in words if a not in "GM"}
        for code in g:
            if code not in (0, 1, 4, 20, 21, 90, 91, 94):
                self._send("error:20")
                return
        for code in m:
            if code not in (3, 4, 5):
                self._send("error:20")
                return
        motion = next((c for c in g if c in (0, 1)), None)
        if 90 in g:
            self._absolute = True
        if 91 in g:
            self._absolute = False
        axes = {a: v for a, v in vals.items() if a in self.axes}
        unknown = [a for a in vals if a not in self.axes and a not in "FPS"]
        if unknown:
            self._send("error:20")
            return
        if 3 in m or 4 in m:
            self.pwm = vals.get("S", self.pwm)
        if 5 in m:
            self.pwm = 0.0
        if 4 in g:
            if "P" not in vals:
                self._send("error:28")
                return
            self._waiting_dwell = True
            self._dwell_until = vals["P"]
            return  # answered when the planner is empty
        if axes:
            if motion is None:
                motion = 0
            if motion == 1 and not vals.get("F"):
                self._send("error:22")
                return
            base = dict(self._moves[-1][1]) if self._moves else dict(self.pos)
            target = {a: (v if self._absolute else base[a] + v) for a, v in axes.items()}
            if not self._in_limits(target):
                self._moves.clear()
                self.state = "Alarm"
                self._send("ALARM:2")
                self._send("[MSG:Reset to continue]")
                return
            self._queue_move(target, vals.get("F") if motion == 1 else None)
            if (
                self.drop_after_moves is not None
                and self.moves_done + len(self._moves) > self.drop_after_moves
            ):
                self.drop_after_moves = None
                self._drop_pending = True
        elif motion is not None and not m:
            self._send("error:26")
            return
        self._send("ok")

    def _dollar(self, text: str, now: float) -> None:
        if text == "$$":
            for k in sorted(self.settings):
                self._send(
                    f"${k}={self.settings[k]:.3f}"
                    if self.settings[k] % 1
                    else f"${k}={int(self.settings[k])}"
                )
            self._send("ok")
        elif text == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._send("[MSG:Caution: Unlocked]")
            self._send("ok")
        elif text == "$H":
            if not self.settings.get(22, 0):
                self._send("error:5")
                return
            self.state = "Home"
            start = dict(self.pos)
            dur = max(abs(start[a]) / self._rate(a) for a in self.axes) if self.axes else 0
            self._moves = [(start, {a: 0.0 for a in self.axes}, now, dur)]
            self._homing = True
        elif re.fullmatch(r"\$\d+=[-+]?\d*\.?\d+", text):
            if self.state not in ("Idle", "Alarm"):
                self._send("error:8")
                return
            k, v = text[1:].split("=")
            self.settings[int(k)] = float(v)
            self._send("ok")
        else:
            self._send("error:3")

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
                if r:
                    try:
                        data = os.read(master, 1024)
                    except OSError:
                        data = b""
                    for b in data:
                        if self._realtime(b, now):
                            continue
                        if b in (10, 13):
                            line = self._inbuf.decode("ascii", "replace")
                            self._inbuf = b""
                            if b == 10 or line:
                                self._line(line, now)
                        else:
                            self._inbuf += bytes([b])
                self._update(now)
                if self._drop_pending and self._moves:
                    s, t, t0, d = self._moves[0]
                    if now - t0 > 0.3 * d:  # mid-move
                        self._drop_pending = False
                        self.drop_link()
                        continue
                if self._homing and not self._moves:
                    self._homing = False
                    self.state = "Idle"
                    self._send("ok")
                if self._waiting_dwell and not self._moves and self._hold_at is None:
                    self._waiting_dwell = False
                    self._send("ok")
