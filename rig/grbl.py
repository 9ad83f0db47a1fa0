"""A GRBL 1.1 driver for the goniometer's arms, over any port pyserial opens (DESIGN.md §6).

The arms are GRBL axes whose units are degrees (set steps per "mm" to steps per degree).
How the driver talks to GRBL, and what it does when something goes wrong, is documented in
``docs/rig.md``; in short:

- **Replies.** Every line sent is queued until its ``ok``/``error:N`` arrives, so a reply is
  always paired with its own command: a reply that arrives after its command was given up
  (after an alarm, a timeout or a stall) is accounted for (:attr:`Grbl.strays`) and never taken
  as the answer to a later line. After a timeout or an alarm the driver resynchronises with a
  marker (``$G``, recognised by its ``[GC:…]`` report) before it sends anything else.
- **Coordinates.** Moves are sent in machine coordinates (``G21 G90 G53 G0 …``), so GRBL's work
  offsets (G54–G59, G92), a ``G20`` startup line and distance modes cannot move the arm
  elsewhere; rig angles are machine positions minus :attr:`Grbl.zero` (the machine position of
  angle 0, a homing-relative frame). Reports are converted by ``$10`` (MPos or WPos, with the
  last ``WCO``) and ``$13`` (inches) into machine millimetres (degrees) before any check, and a
  target outside GRBL's soft-limit travel ``[-$13x, 0]`` is refused before it is sent.
- **Alarms and resets.** A soft reset (0x18) is repeated until a banner arrives that was not
  already on the wire, then proved by a marker. After ALARM:1/2 (``[MSG:Reset to continue]``)
  nothing is sent but a reset. A lost-position alarm (1, 3, 6–10) or an unexplained restart
  forbids motion until the axes are homed or the position is confirmed explicitly; an
  unlock (``$X``) without homing happens only where the reported position is the one the
  driver expects.
- **States.** Hold, Door, Check, Jog and Alarm raise at once with what to do;
  :meth:`Grbl.resume`, :meth:`Grbl.jog`, :meth:`Grbl.jog_cancel`.

Every wait has a timeout; :meth:`Grbl.abort` sends a feed hold; :meth:`Grbl.reconnect`
reopens a dropped link and re-verifies the position. No JAX here.

References: the GRBL v1.1 interface, commands, jogging and error/alarm code tables
(github.com/gnea/grbl, ``doc/markdown/interface.md``, ``commands.md``, ``jogging.md``,
``doc/csv/error_codes_en_US.csv``, ``alarm_codes_en_US.csv``).
"""

from __future__ import annotations

import re
import time
from collections import deque
from dataclasses import dataclass

try:  # a pty or USB serial gone under pyserial's flush/tcdrain raises termios.error (EIO),
    import termios  # which is not an OSError

    _TTY_ERRORS: tuple[type[Exception], ...] = (termios.error,)
except ImportError:  # Windows
    _TTY_ERRORS = ()

__all__ = [
    "ERRORS",
    "ALARMS",
    "ALARM_ACTIONS",
    "LOST_POSITION",
    "RESET_ONLY",
    "GrblError",
    "GrblAlarm",
    "GrblTimeout",
    "GrblConnectionError",
    "GrblPositionError",
    "GrblPositionUnknown",
    "GrblSettingsError",
    "GrblStateError",
    "GrblTravelError",
    "Status",
    "Message",
    "LineBuffer",
    "parse_line",
    "Grbl",
]

ERRORS = {
    1: "expected a command letter: a G-code word is a letter and a value, no letter was found",
    2: "bad number format: a word's value is missing or not a valid number",
    3: "invalid statement: the '$' system command is not recognised or supported",
    4: "negative value where a positive one is expected",
    5: "homing is not enabled in the settings ($22)",
    6: "minimum step pulse time must be greater than 3 us",
    7: "EEPROM read failed; the affected settings were restored to defaults",
    8: "'$' command not allowed unless GRBL is Idle",
    9: "G-code locked out during an alarm or jog: unlock ($X) or home ($H) first",
    10: "soft limits cannot be enabled without homing",
    11: "line too long: the command was not executed",
    12: "setting would make the step rate exceed the maximum supported",
    13: "safety door opened",
    14: "build info or startup line too long for EEPROM; not stored",
    15: "jog target exceeds machine travel; jog ignored",
    16: "invalid jog command ('=' missing or prohibited G-code)",
    17: "laser mode requires PWM output",
    20: "unsupported or invalid G-code command in the block",
    21: "more than one G-code command of the same modal group in the block",
    22: "feed rate not set (G1 needs F)",
    23: "G-code command requires an integer value",
    24: "more than one G-code command that needs axis words in the block",
    25: "repeated G-code word in the block",
    26: "no axis words for a command that needs them",
    27: "invalid line number",
    28: "G-code command is missing a required value word",
    29: "G59.x work coordinate systems are not supported",
    30: "G53 is only allowed with G0 and G1",
    31: "axis words found where no command uses them",
    32: "G2/G3 arcs need at least one in-plane axis word",
    33: "motion command target is invalid",
    34: "arc radius value is invalid",
    35: "G2/G3 arcs need at least one in-plane offset word",
    36: "unused value words in the block",
    37: "G43.1 tool length offset is not on the configured tool length axis",
    38: "tool number greater than the maximum supported",
}
"""GRBL 1.1 ``error:N`` codes and their documented meaning."""

ALARMS = {
    1: "hard limit: a limit switch closed; the machine position is likely lost",
    2: "soft limit: a motion target exceeds the machine travel; the machine position is kept",
    3: "reset while in motion: the machine position is likely lost",
    4: "probe fail: the probe is not in the expected initial state",
    5: "probe fail: the probe did not make contact within the programmed travel",
    6: "homing fail: the homing cycle was reset",
    7: "homing fail: the safety door was opened during homing",
    8: "homing fail: the pull-off did not clear the limit switch",
    9: "homing fail: no limit switch found within the search distance",
    10: "homing fail: the second limit switch of a dual axis did not trigger",
}
"""GRBL 1.1 ``ALARM:N`` codes and their documented meaning."""

ALARM_ACTIONS = {
    1: "free the limit switch and check why the arm got there; GRBL now accepts only a soft "
    "reset, after which the axes must be homed again ([rig] home = true, Grbl.recover(home=True))",
    2: "correct the target (check [rig.zero] and the plan's angles against the travel "
    "[-$130, 0]); GRBL now accepts only a soft reset, after which the position is kept and it "
    "may be unlocked (Grbl.recover())",
    3: "home the axes again ([rig] home = true, Grbl.recover(home=True)), or confirm the "
    "position explicitly if you know it",
    4: "check the probe and its wiring, then reset and unlock (Grbl.recover())",
    5: "check the probe and the programmed travel, then reset and unlock (Grbl.recover())",
    6: "home again (Grbl.recover(home=True)); do not reset GRBL while it homes",
    7: "close the safety door and home again (Grbl.recover(home=True))",
    8: "increase the homing pull-off ($27) or check the switch wiring, then home again",
    9: "check the search travel ($130..), the homing directions ($23) and the switch wiring, "
    "then home again",
    10: "check the second switch's wiring and the dual-axis fail distance, then home again",
}
"""What the user must do after each alarm."""

LOST_POSITION = frozenset({1, 3, 6, 7, 8, 9, 10})
"""Alarms after which GRBL's machine position cannot be trusted: home (or confirm) first."""

RESET_ONLY = frozenset({1, 2})
"""Alarms after which GRBL ignores everything but a soft reset (``[MSG:Reset to continue]``)."""


class GrblError(RuntimeError):
    """GRBL answered ``error:N`` to a command."""

    def __init__(self, code: int, command: str):
        self.code, self.command = code, command
        meaning = ERRORS.get(code, "unknown error code")
        super().__init__(f"GRBL error:{code} for {command!r}: {meaning}")


class GrblAlarm(RuntimeError):
    """GRBL entered an alarm state (``ALARM:N``); the message says what to do."""

    def __init__(self, code: int | None, during: str = ""):
        self.code = code
        where = f" during {during!r}" if during else ""
        if code is None:
            super().__init__(f"GRBL is in alarm{where}: reset it and home (Grbl.recover())")
            return
        meaning = ALARMS.get(code, "unknown alarm code")
        action = ALARM_ACTIONS.get(code, "reset GRBL and home the axes")
        super().__init__(f"GRBL ALARM:{code}{where}: {meaning}. To continue: {action}")


class GrblTimeout(TimeoutError):
    """Nothing (or not the expected answer) arrived in time."""


class GrblConnectionError(ConnectionError):
    """The serial link failed (unplugged, closed, I/O error)."""


class GrblPositionError(RuntimeError):
    """A move finished Idle, but the reported machine position is not the target."""


class GrblStateError(RuntimeError):
    """GRBL is in a state where the request cannot proceed (Hold, Door, Check, Jog, Alarm,
    locked after ALARM:1/2); the message says how to leave it."""


class GrblPositionUnknown(GrblStateError):
    """Motion refused: the machine position is not verified (home it, or confirm it)."""


class GrblSettingsError(RuntimeError):
    """A ``$N`` setting differs from what the rig configuration expects."""


class GrblTravelError(ValueError):
    """A target lies outside GRBL's soft-limit travel; nothing was sent."""


@dataclass(frozen=True)
class Status:
    """A ``<State|MPos:…|…>`` status report: `state` (``Idle``, ``Run``, ``Hold:0``,
    ``Door:1``, ``Alarm``, ``Check``, ``Jog``, ``Home``, ``Sleep``) and the raw fields.

    From :func:`parse_line`, `mpos`/`wpos`/`wco` are as reported (either `mpos` or `wpos` is
    empty, units as ``$13`` says); from :meth:`Grbl.status` they are converted to machine
    millimetres (degrees) and both positions are filled in where the offset is known."""

    state: str
    mpos: tuple[float, ...]
    fields: dict[str, str]
    wpos: tuple[float, ...] = ()
    wco: tuple[float, ...] | None = None

    @property
    def idle(self) -> bool:
        return self.state == "Idle"

    @property
    def base(self) -> str:
        """The state without its sub-state (``Hold:0`` -> ``Hold``)."""
        return self.state.split(":")[0]


@dataclass(frozen=True)
class Message:
    """One line from GRBL, classified: `kind` is ``ok``, ``error``, ``alarm``, ``status``,
    ``banner``, ``setting``, ``startup`` (``>line:ok``, a startup block's result), ``msg``
    (``[...]`` feedback) or ``other``; `code` for errors, alarms and failed startup blocks;
    `status` for status reports; `text` the line."""

    kind: str
    text: str
    code: int | None = None
    status: Status | None = None
    setting: tuple[int, float] | None = None


_STATUS = re.compile(r"^<([A-Za-z]+(?::\d)?)((?:\|[A-Za-z]+:[^|<>]*)*)>$")
_SETTING = re.compile(r"^\$(\d+)=(-?\d+(?:\.\d*)?)$")
_BANNER = re.compile(r"^Grbl \d+\.\d+\w* \[")
_CODE = re.compile(r"^(error|ALARM):(\d{1,3})$")
_STARTUP = re.compile(r"^>(.*):(?:ok|error:(\d{1,3}))$")
_OFFSET = re.compile(r"^\[(G5[4-9]|G92|TLO):([-\d.,]+)\]$")


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(","))


def parse_line(line: str) -> Message:
    """Classify one line from GRBL. Never raises: anything unrecognised is ``other``."""
    t = line.strip()
    if t == "ok":
        return Message("ok", t)
    m = _CODE.match(t)
    if m:
        return Message("error" if m.group(1) == "error" else "alarm", t, code=int(m.group(2)))
    m = _STATUS.match(t)
    if m:
        fields = {}
        for part in m.group(2).split("|")[1:]:
            k, _, v = part.partition(":")
            fields[k] = v
        try:
            mpos = _floats(fields["MPos"]) if "MPos" in fields else ()
            wpos = _floats(fields["WPos"]) if "WPos" in fields else ()
            wco = _floats(fields["WCO"]) if "WCO" in fields else None
        except ValueError:
            return Message("other", t)
        return Message("status", t, status=Status(m.group(1), mpos, fields, wpos, wco))
    if _BANNER.match(t):
        return Message("banner", t)
    m = _SETTING.match(t)
    if m:
        return Message("setting", t, setting=(int(m.group(1)), float(m.group(2))))
    m = _STARTUP.match(t)
    if m:
        return Message("startup", t, code=int(m.group(2)) if m.group(2) else None)
    if t.startswith("[") and t.endswith("]"):
        return Message("msg", t)
    return Message("other", t)


class LineBuffer:
    """Splits a byte stream into lines. Bytes that are not printable ASCII are dropped, lines
    longer than `max_line` are discarded, and a partial line waits for its end: garbage on the
    wire can cost a line, never an exception."""

    def __init__(self, max_line: int = 256):
        self.max_line = max_line
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> list[str]:
        out = []
        for b in data:
            if b in (10, 13):  # \n or \r ends a line
                if self._buf and not self._overflow:
                    out.append(self._buf.decode("ascii"))
                self._buf.clear()
                self._overflow = False
            elif 32 <= b < 127:
                if len(self._buf) >= self.max_line:
                    self._overflow = True
                else:
                    self._buf.append(b)
        return out


class _Pending:
    """A line sent to GRBL and not yet answered."""

    __slots__ = ("line", "info", "reply", "abandoned", "alarms")

    def __init__(self, line: str, alarms: int):
        self.line, self.alarms = line, alarms
        self.info: list[str] = []
        self.reply: Message | None = None
        self.abandoned = False


_MARKER = "$G"
_KEPT = (2, 4, 5)  # alarms after which GRBL keeps the position
_MOVING = ("Run", "Jog", "Home")


class Grbl:
    """Driver for a GRBL 1.1 controller (see the module docstring and ``docs/rig.md``).

    **Arguments:** `port` any pyserial URL or device (``/dev/ttyUSB0``, ``socket://host:port``,
    ``loop://``); `axes` the axis letters in status-report order (``"XYZ"``); `baudrate`;
    `timeout` seconds for a command's answer; `move_timeout` seconds for a move to finish;
    `home_timeout` seconds for homing; `tolerance` degrees between target and reported
    position; `poll_interval` seconds between ``?`` polls (GRBL recommends at most 5–10 Hz);
    `reset_retry` seconds between repeated soft resets; `zero` ``{axis: machine position of
    rig angle 0}`` (degrees; default 0: rig angles are machine positions).

    **Attributes:** `strays` replies that answered no live command (late, or to a command
    given up), each with its explanation; `answers` ``(line, reply)`` for every command whose
    answer was taken; `banner`; `startup` startup-block results (``>G20:ok``);
    `grbl_settings` the last ``$$``; `log` recent lines received.
    """

    def __init__(
        self,
        port: str,
        *,
        axes: str = "XYZ",
        baudrate: int = 115200,
        timeout: float = 5.0,
        move_timeout: float = 120.0,
        home_timeout: float = 300.0,
        tolerance: float = 0.01,
        poll_interval: float = 0.1,
        reset_retry: float = 0.6,
        zero: dict[str, float] | None = None,
        serial_for_url=None,
    ):
        self.port, self.axes, self.baudrate = port, axes.upper(), baudrate
        self.timeout, self.move_timeout, self.home_timeout = timeout, move_timeout, home_timeout
        self.tolerance, self.poll_interval, self.reset_retry = tolerance, poll_interval, reset_retry
        self.zero = {a: 0.0 for a in self.axes}
        self.set_zero(zero or {})
        self._serial_for_url = serial_for_url
        self._ser = None
        self._lines = LineBuffer()
        self._rx: deque[str] = deque()
        self._outstanding: deque[_Pending] = deque()
        self._desync = False
        self.strays: list[str] = []
        self.answers: list[tuple[str, str]] = []
        self.banner: str | None = None
        self.log: list[str] = []
        self.startup: list[str] = []
        self.alarm: int | None = None
        self.alarms: list[int] = []
        self._alarm_seq = self._banner_seq = self._status_seq = 0
        self._need_reset = False
        self._in_reset = False
        self._verified = False
        self._lost: str | None = None
        self._expected: list[dict[str, float]] | None = None
        self.grbl_settings: dict[int, float] = {}
        self._unit = 1.0
        self._wco: tuple[float, ...] | None = None
        self._last: Status | None = None

    def set_zero(self, zero: dict[str, float]) -> None:
        """Set the rig frame: `zero` maps axis letters to the machine position (degrees) of
        rig angle 0 (docs/rig.md, "The coordinate model")."""
        for ax, v in zero.items():
            if ax.upper() not in self.axes:
                raise ValueError(f"Grbl: zero names axis {ax!r}, not among {self.axes!r}")
            self.zero[ax.upper()] = float(v)

    @property
    def position_verified(self) -> bool:
        """Whether the driver trusts GRBL's position (homed, confirmed, or checked)."""
        return self._verified and self._lost is None

    # -- link ---------------------------------------------------------------------------------

    def _connect(self) -> None:
        import serial

        opener = self._serial_for_url or serial.serial_for_url
        try:
            self._ser = opener(self.port, baudrate=self.baudrate, timeout=0.02)
        except (serial.SerialException, OSError, ValueError, *_TTY_ERRORS) as e:
            raise GrblConnectionError(f"{self.port}: cannot open the serial port ({e})") from None
        try:
            self._ser.reset_input_buffer()  # nothing stale from before this connection
        except (serial.SerialException, OSError, *_TTY_ERRORS):
            pass
        self._lines = LineBuffer()
        self._rx.clear()
        self._outstanding.clear()
        self._desync = self._need_reset = False
        self._verified, self._lost, self.alarm = False, None, None

    def _link_lost(self, what: str, e: Exception) -> GrblConnectionError:
        self._verified = False
        self.close()
        return GrblConnectionError(f"{self.port}: link lost while {what} ({e})")

    def _write(self, data: bytes) -> None:
        import serial

        if self._ser is None:
            raise GrblConnectionError(f"{self.port}: not connected (call open())")
        try:
            self._ser.write(data)
            self._ser.flush()
        except (serial.SerialException, OSError, *_TTY_ERRORS) as e:
            raise self._link_lost("writing", e) from None

    def _read(self, until: float) -> bool:
        """Read until a line is queued or `until` passes; whether one is queued."""
        import serial

        while not self._rx:
            if self._ser is None:
                raise GrblConnectionError(f"{self.port}: not connected (call open())")
            try:
                data = self._ser.read(self._ser.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError, *_TTY_ERRORS) as e:
                raise self._link_lost("reading", e) from None
            if data:
                self._rx.extend(self._lines.feed(data))
            elif time.monotonic() >= until:
                return False
        return True

    def _waiting(self) -> int:
        import serial

        try:
            return self._ser.in_waiting
        except (serial.SerialException, OSError, TypeError, *_TTY_ERRORS) as e:
            raise self._link_lost("reading", e) from None

    def _pump(self, until: float) -> bool:
        """Handle one line from GRBL, waiting for it until `until`; False if none came."""
        if not self._read(until):
            return False
        self._dispatch(self._rx.popleft())
        return True

    def _drain(self, quiet: float, limit: float) -> None:
        """Handle everything that arrives until `quiet` seconds pass without a line (at most
        `limit` seconds)."""
        end = time.monotonic() + limit
        while True:
            t = time.monotonic()
            if t >= end or not self._pump(min(t + quiet, end)):
                return

    def _dispatch(self, line: str) -> None:
        self.log.append(line)
        if len(self.log) > 1000:
            del self.log[:500]
        m = parse_line(line)
        if m.kind in ("ok", "error"):
            if not self._outstanding:
                self.strays.append(f"{line}: answers no command")
                return
            p = self._outstanding.popleft()
            p.reply = m
            if p.abandoned:
                self.strays.append(f"{line}: late answer to {p.line!r}")
        elif m.kind == "alarm":
            self._on_alarm(m.code)
        elif m.kind == "banner":
            self._on_banner(m.text)
        elif m.kind == "status":
            self._on_status(m.status)
        elif m.kind == "startup":
            self.startup.append(m.text)
        else:
            if "Reset to continue" in m.text:
                self._need_reset = True
            if m.text.startswith("[GC:"):
                # GRBL answers in order: the first $G still waiting owns this report, and any
                # line sent before it that is still waiting lost its answer on the way
                i = next((k for k, p in enumerate(self._outstanding) if p.line == _MARKER), None)
                for _ in range(i or 0):
                    p = self._outstanding.popleft()
                    self.strays.append(f"(none): {p.line!r} was never answered")
            if self._outstanding:
                self._outstanding[0].info.append(m.text)

    def _on_alarm(self, code: int) -> None:
        self.alarm = code
        self.alarms.append(code)
        self._alarm_seq += 1
        if code in LOST_POSITION:
            self._set_lost(f"ALARM:{code} ({ALARMS[code]})")
        if code in RESET_ONLY:
            self._need_reset = True
        if self._outstanding:
            self._desync = True

    def _on_banner(self, text: str) -> None:
        self.banner = text
        self._banner_seq += 1
        for p in self._outstanding:
            self.strays.append(f"(reset): {p.line!r} discarded by GRBL's reset")
        self._outstanding.clear()
        self._desync = self._need_reset = False
        self._wco = None
        if not self._in_reset:
            self._set_lost(f"GRBL restarted unexpectedly ({text!r}): it was reset or rebooted")

    def _set_lost(self, reason: str) -> None:
        self._lost = reason
        self._verified = False
        self._expected = None

    def _on_status(self, raw: Status) -> None:
        f = self._unit
        if raw.wco is not None:
            self._wco = tuple(v * f for v in raw.wco)
        mpos = tuple(v * f for v in raw.mpos)
        wpos = tuple(v * f for v in raw.wpos)
        if self._wco is not None and len(self._wco) == max(len(mpos), len(wpos)):
            if not mpos:
                mpos = tuple(w + c for w, c in zip(wpos, self._wco))
            elif not wpos:
                wpos = tuple(m - c for m, c in zip(mpos, self._wco))
        self._last = Status(raw.state, mpos, raw.fields, wpos, self._wco)
        self._status_seq += 1

    # -- connecting ---------------------------------------------------------------------------

    def open(
        self,
        *,
        home: bool = False,
        settings: dict[int, float] | None = None,
        confirm_position: bool = False,
    ) -> Grbl:
        """:meth:`connect` (reset, ``$$``, `settings` checked before anything moves), then
        :meth:`ready`: home (``$H``) if `home`; else an Idle controller is taken as it is, and
        one in alarm is unlocked only with `confirm_position` (the user states that the arms
        stand where GRBL's position says)."""
        self.connect(settings=settings, home=home)
        self.ready(home=home, confirm_position=confirm_position)
        return self

    def connect(
        self, *, settings: dict[int, float] | None = None, home: bool = False
    ) -> dict[int, float]:
        """Open the port, let a motion in progress end (so the reset costs no position), soft
        reset (:meth:`reset`), read ``$$`` and check `settings` and, with `home`, that homing
        is enabled. Nothing moves. Returns GRBL's settings."""
        self._connect()
        self._in_reset = True  # a boot banner now is expected, not a loss
        try:
            self._let_motion_finish()
        finally:
            self._in_reset = False
        self.reset()
        have = self.read_settings()
        if settings:
            self.check_settings(settings, have)
        if home and not have.get(22):
            raise GrblSettingsError(
                f"{self.port}: setting $22 is 0 (homing disabled) but the rig asks to home "
                "([rig] home = true): enable homing with '$22=1' once the limit switches and "
                "$23 are right, or set home = false"
            )
        return have

    def _let_motion_finish(self) -> None:
        try:
            st = self._status(timeout=min(1.0, self.timeout))
        except GrblTimeout:
            return  # a locked, booting or silent controller: the reset decides
        deadline = time.monotonic() + self.move_timeout
        while st.base in _MOVING and time.monotonic() < deadline:
            time.sleep(self.poll_interval)
            st = self._status()

    def ready(self, *, home: bool = False, confirm_position: bool = False) -> Status:
        """After :meth:`connect`: home, or accept an Idle controller, or unlock an alarmed one
        on explicit confirmation; then set the driver's modal state. Raises
        :class:`GrblPositionUnknown` where the position cannot be trusted."""
        st = self._status()
        if home:
            self.home()  # sets the modal state itself
        else:
            if st.base == "Alarm" or self._lost:
                if not confirm_position:
                    raise GrblPositionUnknown(self._unknown_message(st))
                self.command("$X")
                self._lost = None
            self._preamble()
        st = self._status()
        self._verified, self._lost = True, None
        self._expected = [self._machine(st)]
        return st

    def _unknown_message(self, st: Status) -> str:
        why = self._lost or (
            "GRBL starts in alarm when homing is enabled ($22=1) because it does not know where "
            "the axes are (power-up, a reboot, or an earlier alarm)"
        )
        return (
            f"{self.port}: GRBL is in {st.state} and its position is not known: {why}. Home "
            "the axes ([rig] home = true; Grbl.open(home=True)), or, only if the arms really "
            "stand where GRBL's position says, unlock with an explicit confirmation "
            "(silkjax capture --unlock; Grbl.open(confirm_position=True))"
        )

    def reset(self) -> list[int]:
        """Soft reset: 0x18, repeated every `reset_retry` seconds until a banner arrives that
        was not already on the wire (GRBL loses a reset sent in the pause after ALARM:1/2),
        then a marker proves that GRBL reads lines again. Returns the alarm codes GRBL
        reported meanwhile (ALARM:3: the reset stopped a motion, the position is lost)."""
        if self._ser is None:
            raise GrblConnectionError(f"{self.port}: not connected (call open())")
        self._in_reset = True
        try:
            # what is on the wire now was sent before this reset, a banner among it too
            self._drain(quiet=0.05, limit=min(1.0, self.timeout))
            first = len(self.alarms)
            deadline = time.monotonic() + self.timeout
            tries = 0
            while True:
                seen = self._banner_seq
                self._write(b"\x18")
                tries += 1
                retry = min(time.monotonic() + self.reset_retry, deadline)
                while self._banner_seq == seen and self._pump(retry):
                    pass
                if self._banner_seq != seen:
                    break
                if time.monotonic() >= deadline:
                    raise GrblTimeout(
                        f"{self.port}: no banner from GRBL after {tries} soft resets (0x18) in "
                        f"{self.timeout:g} s: check the port, the baud rate ({self.baudrate}) "
                        "and that the controller is powered"
                    )
            while True:  # a second reset may follow the first (a repeated 0x18): settle
                self._drain(quiet=0.1, limit=self.timeout)
                seen = self._banner_seq
                p = self._send(_MARKER)
                end = time.monotonic() + self.timeout
                while p.reply is None and self._banner_seq == seen and self._pump(end):
                    pass
                if self._banner_seq != seen:
                    continue
                if p.reply is None:
                    raise GrblTimeout(
                        f"{self.port}: GRBL sent its banner but did not answer '$G' within "
                        f"{self.timeout:g} s; power-cycle the controller"
                    )
                break
        finally:
            self._in_reset = False
        self._desync = self._need_reset = False
        return self.alarms[first:]

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:
                pass
            self._ser = None

    def reconnect(
        self,
        *,
        home: bool = True,
        settings: dict[int, float] | None = None,
        attempts: int = 5,
        wait: float = 0.5,
        confirm_position: bool = False,
    ) -> str:
        """Reopen a dropped link: let a motion end, reset, check `settings`, then re-verify the
        position: where GRBL is Idle at the position the driver expects, nothing else is
        needed; otherwise (it rebooted, is in alarm for a reason lost with the link, or is
        elsewhere) it homes only if `home`, unlocks only with `confirm_position` and a matching
        position, or raises
        :class:`GrblPositionUnknown`. Retries `attempts` times `wait` seconds apart on link
        errors. Returns ``"verified"``, ``"homed"`` or ``"unlocked"``."""
        expect = self._expected
        last: Exception | None = None
        for _ in range(attempts):
            self.close()
            try:
                self.connect(settings=settings, home=home)
                # why GRBL is in alarm after a dropped link is unknown: never unlock by itself
                return self._reestablish(home, confirm_position, expect, unlock_ok=False)
            except (GrblConnectionError, GrblTimeout) as e:
                last = e
                time.sleep(wait)
        raise GrblConnectionError(f"{self.port}: could not reconnect ({last})")

    def recover(self, *, home: bool = False, confirm_position: bool = False) -> str:
        """After an alarm (or a stall): soft reset (repeated until the banner), then unlock
        only after an alarm seen on this connection that keeps the position (ALARM:2, 4, 5)
        and at the expected position; else home if `home`, or raise
        :class:`GrblPositionUnknown` with what to do."""
        expect = self._expected if self._lost is None else None
        unlock_ok = self._lost is None and self.alarm in _KEPT
        self.reset()
        return self._reestablish(home, confirm_position, expect, unlock_ok=unlock_ok)

    def _reestablish(self, home: bool, confirm: bool, expect, *, unlock_ok: bool) -> str:
        st = self._status()
        matches = expect is not None and self._lost is None and self._at(st, expect)
        if matches and st.base == "Idle":
            how = "verified"
        elif matches and st.base == "Alarm" and unlock_ok:
            self.command("$X")  # an alarm that keeps the position, and it is the expected one
            how = "unlocked"
        elif home:
            self.home()
            how = "homed"
        elif matches and confirm:
            self.command("$X")
            how = "unlocked"
        else:
            if expect is not None and self._lost is None and st.mpos:
                where = ", ".join(f"{a} {v:g}" for a, v in self._machine(st).items())
                was = " or ".join(
                    "(" + ", ".join(f"{a} {v:g}" for a, v in e.items()) + ")" for e in expect
                )
                self._lost = (
                    f"GRBL reports machine position {where} but the axes were at {was}: it "
                    "restarted or lost steps"
                )
            raise GrblPositionUnknown(self._unknown_message(st))
        self._preamble()
        st = self._status()
        self._verified, self._lost = True, None
        self._expected = [self._machine(st)]
        return how

    def _at(self, st: Status, expect: list[dict[str, float]]) -> bool:
        if not st.mpos:
            return False
        got = self._machine(st)
        return any(all(abs(got[a] - e[a]) <= self.tolerance for a in e) for e in expect)

    def __enter__(self) -> Grbl:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- commands -----------------------------------------------------------------------------

    def _absorb(self) -> None:
        """Handle every line that has already arrived (without waiting)."""
        while self._rx or (self._ser is not None and self._waiting()):
            if not self._pump(0.0):
                break

    def _usable(self, what: str) -> None:
        if self._ser is None:
            raise GrblConnectionError(f"{self.port}: not connected (call open())")
        self._absorb()  # an alarm already on the wire counts before deciding
        if self._need_reset:
            code = self.alarm if self.alarm in RESET_ONLY else None
            action = ALARM_ACTIONS.get(code, "reset it") if code else "reset it"
            raise GrblStateError(
                f"{self.port}: GRBL is locked after ALARM:{code} ('[MSG:Reset to continue]') and "
                f"ignores everything but a soft reset, so {what!r} was not sent. To continue: "
                f"{action}"
            )

    def _send(self, line: str) -> _Pending:
        self._absorb()  # what already arrived was sent before this line: not its answer
        p = _Pending(line, self._alarm_seq)
        self._outstanding.append(p)
        self._write(line.encode("ascii") + b"\n")
        return p

    def command(self, line: str, *, timeout: float | None = None) -> list[str]:
        """Send one line and wait for its own ``ok``; returns the lines that came with it.

        **Raises:** :class:`GrblError` on ``error:N``, :class:`GrblAlarm` on ``ALARM:N``
        while it waited (a late reply is accounted for, not taken by the next command),
        :class:`GrblStateError` where GRBL only takes a reset or restarted meanwhile,
        :class:`GrblTimeout`, :class:`GrblConnectionError`.
        """
        if "\n" in line or "\r" in line:
            raise ValueError(f"Grbl.command: one line at a time, got {line!r}")
        self._usable(line)
        if self._desync or self._outstanding:
            self._resync()
        return self._transact(line, self.timeout if timeout is None else timeout)

    def _transact(self, line: str, timeout: float) -> list[str]:
        p = self._send(line)
        banners = self._banner_seq
        deadline = time.monotonic() + timeout
        while True:
            if self._alarm_seq != p.alarms:
                p.abandoned = True
                self._desync = p.reply is None
                raise GrblAlarm(self.alarm, line)
            if self._banner_seq != banners:
                raise GrblStateError(
                    f"{self.port}: GRBL restarted while {line!r} waited for its answer; "
                    f"{self._lost or 'the position is not verified'}: home or reconnect"
                )
            if p.reply is not None:
                break
            if not self._pump(deadline):
                p.abandoned = True
                self._desync = True
                raise GrblTimeout(
                    f"{self.port}: no answer to {line!r} within {timeout:g} s (GRBL stalled or "
                    "busy); its late answer will not be taken for another command"
                )
        self.answers.append((line, p.reply.text))
        if p.reply.kind == "error":
            raise GrblError(p.reply.code, line)
        return list(p.info)

    def _resync(self) -> None:
        """After a command was given up: check GRBL is not holding, send a marker, and wait
        until it is answered; every earlier reply has then arrived or never will."""
        st = self._status()
        if st.base in ("Hold", "Door"):
            self._check_state(st, "before the next command")
        p = self._send(_MARKER)
        banners = self._banner_seq
        deadline = time.monotonic() + self.timeout
        while p.reply is None and self._banner_seq == banners:
            if self._need_reset:
                self._usable(_MARKER)
            if not self._pump(deadline):
                p.abandoned = True
                raise GrblTimeout(
                    f"{self.port}: GRBL did not answer the resynchronisation marker ('$G') "
                    f"within {self.timeout:g} s after an unanswered command: it is stalled or "
                    "waiting; check it, then Grbl.recover()"
                )
        self._desync = False

    def unlock(self, *, confirm_position: bool = False) -> None:
        """``$X``: leave the alarm lock. Refused while the position is lost (ALARM:1/3/6–10, a
        restart) unless `confirm_position` states that the arms are where GRBL says."""
        if self._lost and not confirm_position:
            raise GrblPositionUnknown(
                f"{self.port}: not unlocking: {self._lost}. Home the axes (Grbl.home()), or "
                "pass confirm_position=True if you know they are where GRBL says"
            )
        self.command("$X")
        if confirm_position:
            self._lost = None
            self._verified = True

    def home(self) -> None:
        """``$H``: run the homing cycle (needs homing enabled, ``$22=1``); the position is
        then known and the driver's modal state set again (startup blocks run after
        homing)."""
        self._verified = False
        self.command("$H", timeout=self.home_timeout)
        self._lost, self.alarm = None, None
        self._preamble()
        self._verified = True
        st = self._status()
        self._expected = [self._machine(st)]

    def _preamble(self) -> None:
        """The driver's modal state (millimetres, absolute, G54) and the offsets for
        converting WPos reports."""
        self.command("G21 G90 G94 G54")
        offsets: dict[str, tuple[float, ...]] = {}
        for text in self.command("$#"):
            m = _OFFSET.match(text)
            if m:
                try:
                    offsets[m.group(1)] = _floats(m.group(2))
                except ValueError:
                    pass
        if "G54" in offsets and "G92" in offsets:
            wco = [(a + b) * self._unit for a, b in zip(offsets["G54"], offsets["G92"])]
            if "TLO" in offsets and "Z" in self.axes and self.axes.index("Z") < len(wco):
                wco[self.axes.index("Z")] += offsets["TLO"][0] * self._unit
            self._wco = tuple(wco)

    def read_settings(self) -> dict[int, float]:
        """``$$``: the controller's settings (also kept in :attr:`grbl_settings`)."""
        out = {}
        for text in self.command("$$"):
            m = parse_line(text)
            if m.kind == "setting":
                out[m.setting[0]] = m.setting[1]
        self.grbl_settings = out
        self._unit = 25.4 if out.get(13) else 1.0
        return out

    settings = read_settings

    def check_settings(
        self, expected: dict[int, float], have: dict[int, float] | None = None, rel: float = 1e-6
    ) -> None:
        """Compare `expected` ``{N: value}`` with ``$$`` (or `have`); raise
        :class:`GrblSettingsError` naming the first mismatch and how to fix it."""
        have = self.read_settings() if have is None else have
        for k, v in expected.items():
            if k not in have:
                raise GrblSettingsError(
                    f"{self.port}: GRBL reports no setting ${k} (expected {v:g})"
                )
            if abs(have[k] - v) > rel * max(1.0, abs(v)):
                raise GrblSettingsError(
                    f"{self.port}: setting ${k} is {have[k]:g}, the rig expects {v:g}; set it "
                    f"with '${k}={v:g}' or fix the rig configuration"
                )

    def _status(self, timeout: float | None = None) -> Status:
        if self._ser is None:
            raise GrblConnectionError(f"{self.port}: not connected (call open())")
        seq = self._status_seq
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            self._write(b"?")
            again = min(time.monotonic() + 0.25, deadline)  # a '?' may go unanswered
            while self._status_seq == seq and self._pump(again):
                pass
            if self._status_seq != seq:
                return self._last
            if self._need_reset:
                self._usable("?")
            if time.monotonic() >= deadline:
                raise GrblTimeout(f"{self.port}: no status report from GRBL (is it connected?)")

    def status(self) -> Status:
        """Ask ``?``; the report with positions in machine degrees (see :class:`Status`)."""
        self._usable("?")
        return self._status()

    def _machine(self, st: Status) -> dict[str, float]:
        return {a: st.mpos[i] for i, a in enumerate(self.axes) if i < len(st.mpos)}

    def rig_position(self, st: Status) -> dict[str, float]:
        """The rig angles (machine position minus :attr:`zero`) of a converted status."""
        return {a: v - self.zero[a] for a, v in self._machine(st).items()}

    def check_travel(self, targets: dict[str, float]) -> None:
        """Raise :class:`GrblTravelError` if a rig-angle target lies outside GRBL's
        soft-limit travel ``[-$13x, 0]`` (machine coordinates; only with ``$20=1``)."""
        s = self.grbl_settings
        if not s.get(20):
            return
        for ax, v in targets.items():
            ax = ax.upper()
            i = self.axes.index(ax)
            travel = s.get(130 + i)
            m = v + self.zero[ax]
            if travel is not None and not -travel - 1e-6 <= m <= 1e-6:
                raise GrblTravelError(
                    f"{self.port}: axis {ax} at {v:g} deg is machine position {m:g}, outside "
                    f"GRBL's soft-limit travel [{-travel:g}, 0] ($13{i}={travel:g}, $20=1); check "
                    "[rig.zero] (the machine position of angle 0, docs/rig.md) and the angles"
                )

    def _check_state(self, st: Status, doing: str) -> None:
        base = st.base
        if base == "Idle":
            return
        if base == "Hold":
            msg = (
                f"GRBL is in feed hold ({st.state}) {doing}: the hold button or '!' paused it; "
                "call resume() ('~') to continue, or recover() to reset"
            )
        elif base == "Door":
            msg = f"the safety door is open ({st.state}) {doing}: close it, then resume() ('~')"
        elif base == "Check":
            msg = (
                f"GRBL is in check mode ({st.state}) {doing}: it parses G-code without moving; "
                "send '$C' to leave it (GRBL then resets: reconnect or home)"
            )
        elif base == "Jog":
            msg = f"a jog is running {doing}: wait_idle() or jog_cancel() first"
        elif base == "Alarm":
            raise GrblAlarm(self.alarm, doing)
        elif base == "Sleep":
            msg = f"GRBL is asleep ({st.state}) {doing}: reset it (recover())"
        else:
            msg = f"GRBL is busy ({st.state}) {doing}"
        raise GrblStateError(f"{self.port}: {msg}")

    def _motion_allowed(self, what: str) -> Status:
        self._usable(what)
        if not self.position_verified:
            raise GrblPositionUnknown(
                f"{self.port}: not moving ({what}): "
                f"{self._lost or 'the position is not verified since connecting'}. Home the "
                "axes (Grbl.home(), [rig] home = true) or reconnect/recover to re-verify it"
            )
        if self._desync or self._outstanding:
            self._resync()
        return self._status()

    def move_to(self, targets: dict[str, float], *, feed: float | None = None) -> Status:
        """Move the named axes to rig angles (degrees; machine position = angle +
        :attr:`zero`), in machine coordinates, then wait until GRBL is Idle at the target
        (``G4 P0`` barrier, ``?`` polling) and check the reported position.

        **Arguments:** `targets` ``{"X": 30.0, "Y": -15.0}``; `feed` degrees per minute for a
        G1 move (None: G0 at the axes' maximum rates).

        **Raises:** :class:`GrblTravelError` before sending anything if a target is beyond
        the soft-limit travel; :class:`GrblPositionUnknown` if the position is not verified;
        :class:`GrblStateError` in Hold/Door/Check/Jog; :class:`GrblAlarm`;
        :class:`GrblPositionError` when GRBL stops elsewhere.
        """
        for ax in targets:
            if ax.upper() not in self.axes:
                raise ValueError(f"Grbl.move_to: axis {ax!r} not among {self.axes!r}")
        self.check_travel(targets)
        machine = {ax.upper(): float(v) + self.zero[ax.upper()] for ax, v in targets.items()}
        words = " ".join(f"{ax}{v:.4f}" for ax, v in machine.items())
        cmd = f"G21 G90 G53 G1 {words} F{feed:.1f}" if feed else f"G21 G90 G53 G0 {words}"
        st = self._motion_allowed(cmd)
        self._check_state(st, f"before {cmd!r}")
        before = self._machine(st)
        self._expected = [before, {**before, **machine}]
        self.command(cmd)
        st = self._wait_motion(cmd)
        got = self._machine(st)
        for ax, v in machine.items():
            if ax not in got or abs(got[ax] - v) > self.tolerance:
                self._set_lost(f"after {cmd!r} GRBL stopped elsewhere")
                where = f"{got[ax] - self.zero[ax]:.4f} deg" if ax in got else "not reported"
                raise GrblPositionError(
                    f"{self.port}: after {cmd!r} axis {ax} is at {where}, target "
                    f"{v - self.zero[ax]:g} deg (tolerance {self.tolerance:g}); check steps per "
                    "degree ($100..) and for lost steps, then home again"
                )
        self._expected = [got]
        return st

    def _wait_motion(self, cmd: str) -> Status:
        """Wait for the planner to empty (``G4 P0``) and for an Idle report after it."""
        p = self._send("G4 P0")
        banners = self._banner_seq
        deadline = time.monotonic() + self.move_timeout
        seq = self._status_seq
        after: int | None = None  # the status count when the barrier's ok arrived
        next_poll = 0.0
        while True:
            if self._alarm_seq != p.alarms:
                p.abandoned = True
                self._desync = p.reply is None
                raise GrblAlarm(self.alarm, cmd)
            if self._banner_seq != banners:
                raise GrblStateError(
                    f"{self.port}: GRBL restarted during {cmd!r}; the position is lost: home again"
                )
            if p.reply is not None and after is None:
                if p.reply.kind == "error":
                    raise GrblError(p.reply.code, "G4 P0")
                after = self._status_seq
            if self._status_seq != seq:
                seq = self._status_seq
                st = self._last
                if after is not None and seq > after and st.idle:
                    self.answers.append(("G4 P0", p.reply.text))
                    return st
                if st.base not in _MOVING and not st.idle:
                    if p.reply is None:
                        p.abandoned = True
                        self._desync = True
                    self._check_state(st, f"during {cmd!r}")
            now = time.monotonic()
            if now >= deadline:
                if p.reply is None:
                    p.abandoned = True
                    self._desync = True
                self._set_lost(f"{cmd!r} did not finish within {self.move_timeout:g} s")
                raise GrblTimeout(
                    f"{self.port}: move {cmd!r} not finished after {self.move_timeout:g} s "
                    f"({self._last.state if self._last else 'no report'})"
                )
            if now >= next_poll:
                self._write(b"?")
                next_poll = now + self.poll_interval
            self._pump(min(next_poll, deadline))

    def wait_idle(self, timeout: float | None = None) -> Status:
        """Poll until GRBL is Idle (after a jog); raises in Hold/Door/Check/Alarm."""
        deadline = time.monotonic() + (self.move_timeout if timeout is None else timeout)
        while True:
            st = self.status()
            if st.idle:
                self._expected = [self._machine(st)]
                return st
            if st.base not in _MOVING:
                self._check_state(st, "while waiting for Idle")
            if time.monotonic() >= deadline:
                raise GrblTimeout(f"{self.port}: not Idle after {timeout} s ({st.state})")
            time.sleep(self.poll_interval)

    def jog(self, targets: dict[str, float], *, feed: float, relative: bool = True) -> None:
        """``$J=``: jog the named axes by (`relative`) or to rig angles, at `feed` degrees
        per minute; returns once GRBL accepted it (see :meth:`wait_idle`,
        :meth:`jog_cancel`). A jog beyond the soft-limit travel is refused (GRBL: error:15)."""
        for ax in targets:
            if ax.upper() not in self.axes:
                raise ValueError(f"Grbl.jog: axis {ax!r} not among {self.axes!r}")
        if not feed or feed <= 0:
            raise ValueError(f"Grbl.jog: feed must be a positive rate, got {feed!r}")
        st = self._motion_allowed("$J=")
        if st.base not in ("Idle", "Jog"):
            self._check_state(st, "before a jog")
        if relative:
            rig = self.rig_position(st)
            self.check_travel({ax.upper(): rig[ax.upper()] + v for ax, v in targets.items()})
            words = " ".join(f"{ax.upper()}{v:.4f}" for ax, v in targets.items())
            line = f"$J=G21 G91 {words} F{feed:.1f}"
        else:
            self.check_travel(targets)
            words = " ".join(
                f"{ax.upper()}{v + self.zero[ax.upper()]:.4f}" for ax, v in targets.items()
            )
            line = f"$J=G21 G90 G53 {words} F{feed:.1f}"
        self._expected = None  # a jog ends where it ends: wait_idle() takes the position
        self.command(line)

    def jog_cancel(self) -> None:
        """0x85: cancel the running jog (GRBL decelerates to Idle; the position is kept)."""
        self._write(b"\x85")

    def resume(self) -> None:
        """``~`` (cycle start): continue after a feed hold or a closed safety door."""
        self._write(b"~")

    def spindle(self, value: float) -> None:
        """``M3 S<value>`` (``M5`` for 0): the PWM output, which drives a servo (the filter)."""
        self.command(f"M3 S{value:g}" if value > 0 else "M5")

    def abort(self) -> None:
        """Feed hold (``!``): decelerate and stop the current motion; the position is kept."""
        try:
            self._write(b"!")
        except GrblConnectionError:
            pass
