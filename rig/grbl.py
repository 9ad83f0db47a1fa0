"""A GRBL 1.1 driver for the goniometer's arms, over any port pyserial opens (DESIGN.md §6).

The arms are GRBL axes whose units are degrees (set steps per "mm" to steps per degree). The
driver resets the controller (0x18) and waits for its banner, unlocks (``$X``) or homes
(``$H``), checks settings (``$$``), moves in absolute coordinates, and waits for a move to
finish with a ``G4 P0`` barrier plus ``?`` status polling until Idle, then verifies the machine
position. ``error:N`` and ``ALARM:N`` become exceptions carrying GRBL's documented meaning.
Every wait has a timeout; :meth:`Grbl.abort` sends a feed hold; :meth:`Grbl.reconnect` reopens
a dropped link. No JAX here.

References: the GRBL v1.1 interface, commands and error/alarm code tables (github.com/gnea/grbl,
``doc/markdown/interface.md``, ``doc/csv/error_codes_en_US.csv``, ``alarm_codes_en_US.csv``).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass

__all__ = [
    "ERRORS",
    "ALARMS",
    "GrblError",
    "GrblAlarm",
    "GrblTimeout",
    "GrblConnectionError",
    "GrblPositionError",
    "GrblSettingsError",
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
    1: "hard limit triggered: machine position is likely lost, re-home ($H)",
    2: "soft limit: the motion target exceeds the machine's travel (position kept; unlock with $X)",
    3: "reset while in motion: machine position is likely lost, re-home ($H)",
    4: "probe fail: probe not in the expected initial state",
    5: "probe fail: probe did not contact within the programmed travel",
    6: "homing fail: the homing cycle was reset",
    7: "homing fail: safety door opened during homing",
    8: "homing fail: pull-off did not clear the limit switch (increase pull-off, check wiring)",
    9: "homing fail: limit switch not found within the search distance (check travel, wiring)",
}
"""GRBL 1.1 ``ALARM:N`` codes and their documented meaning."""


class GrblError(RuntimeError):
    """GRBL answered ``error:N`` to a command."""

    def __init__(self, code: int, command: str):
        self.code, self.command = code, command
        meaning = ERRORS.get(code, "unknown error code")
        super().__init__(f"GRBL error:{code} for {command!r}: {meaning}")


class GrblAlarm(RuntimeError):
    """GRBL entered an alarm state (``ALARM:N``)."""

    def __init__(self, code: int, during: str = ""):
        self.code = code
        meaning = ALARMS.get(code, "unknown alarm code")
        where = f" during {during!r}" if during else ""
        super().__init__(f"GRBL ALARM:{code}{where}: {meaning}")


class GrblTimeout(TimeoutError):
    """Nothing (or not the expected answer) arrived in time."""


class GrblConnectionError(ConnectionError):
    """The serial link failed (unplugged, closed, I/O error)."""


class GrblPositionError(RuntimeError):
    """A move finished Idle, but the reported machine position is not the target."""


class GrblSettingsError(RuntimeError):
    """A ``$N`` setting differs from what the rig configuration expects."""


@dataclass(frozen=True)
class Status:
    """A ``<State|MPos:…|…>`` status report: `state` (``Idle``, ``Run``, ``Hold:0``,
    ``Alarm``, …), machine position per axis in report order, and the raw fields."""

    state: str
    mpos: tuple[float, ...]
    fields: dict[str, str]

    @property
    def idle(self) -> bool:
        return self.state == "Idle"


@dataclass(frozen=True)
class Message:
    """One line from GRBL, classified: `kind` is ``ok``, ``error``, ``alarm``, ``status``,
    ``banner``, ``setting``, ``msg`` (``[...]`` feedback) or ``other``; `code` for errors and
    alarms; `status` for status reports; `text` the line."""

    kind: str
    text: str
    code: int | None = None
    status: Status | None = None
    setting: tuple[int, float] | None = None


_STATUS = re.compile(r"^<([A-Za-z]+(?::\d)?)((?:\|[A-Za-z]+:[^|<>]*)*)>$")
_SETTING = re.compile(r"^\$(\d+)=(-?\d+(?:\.\d*)?)$")
_BANNER = re.compile(r"^Grbl \d+\.\d+\w* \[")
_CODE = re.compile(r"^(error|ALARM):(\d{1,3})$")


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
        mpos: tuple[float, ...] = ()
        if "MPos" in fields:
            try:
                mpos = tuple(float(x) for x in fields["MPos"].split(","))
            except ValueError:
                return Message("other", t)
        return Message("status", t, status=Status(m.group(1), mpos, fields))
    if _BANNER.match(t):
        return Message("banner", t)
    m = _SETTING.match(t)
    if m:
        return Message("setting", t, setting=(int(m.group(1)), float(m.group(2))))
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


class Grbl:
    """Driver for a GRBL 1.1 controller (see the module docstring).

    **Arguments:** `port` any pyserial URL or device (``/dev/ttyUSB0``, ``socket://host:port``,
    ``loop://``); `axes` the axis letters in status-report order (``"XYZ"``); `baudrate`;
    `timeout` seconds for a command's answer; `move_timeout` seconds for a move to finish;
    `tolerance` degrees between target and reported position; `poll_interval` seconds between
    ``?`` polls (GRBL recommends at most 5–10 Hz).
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
        serial_for_url=None,
    ):
        self.port, self.axes, self.baudrate = port, axes.upper(), baudrate
        self.timeout, self.move_timeout, self.home_timeout = timeout, move_timeout, home_timeout
        self.tolerance, self.poll_interval = tolerance, poll_interval
        self._serial_for_url = serial_for_url
        self._ser = None
        self._lines = LineBuffer()
        self._pending: list[str] = []
        self.banner: str | None = None
        self.log: list[str] = []

    # -- link ---------------------------------------------------------------------------------

    def _connect(self) -> None:
        import serial

        opener = self._serial_for_url or serial.serial_for_url
        try:
            self._ser = opener(self.port, baudrate=self.baudrate, timeout=0.02)
        except (serial.SerialException, OSError) as e:
            raise GrblConnectionError(f"{self.port}: cannot open the serial port ({e})") from None
        try:
            self._ser.reset_input_buffer()  # nothing stale from before this connection
        except (serial.SerialException, OSError):
            pass
        self._lines = LineBuffer()
        self._pending = []

    def _write(self, data: bytes) -> None:
        import serial

        if self._ser is None:
            raise GrblConnectionError(f"{self.port}: not connected")
        try:
            self._ser.write(data)
            self._ser.flush()
        except (serial.SerialException, OSError) as e:
            raise GrblConnectionError(f"{self.port}: link lost while writing ({e})") from None

    def _readline(self, deadline: float, what: str) -> str:
        import serial

        while not self._pending:
            if time.monotonic() > deadline:
                raise GrblTimeout(f"{self.port}: no answer from GRBL while waiting for {what}")
            if self._ser is None:
                raise GrblConnectionError(f"{self.port}: not connected")
            try:
                data = self._ser.read(self._ser.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError) as e:
                raise GrblConnectionError(f"{self.port}: link lost while reading ({e})") from None
            if data:
                self._pending.extend(self._lines.feed(data))
        line = self._pending.pop(0)
        self.log.append(line)
        if len(self.log) > 1000:
            del self.log[:500]
        return line

    def open(self, *, home: bool = False, settings: dict[int, float] | None = None) -> Grbl:
        """Connect, soft-reset, wait for the banner, then home (``$H``) or unlock (``$X``) and
        check `settings` (``{setting number: value}``) against ``$$``."""
        self._connect()
        self.reset()
        if home:
            self.home()
        else:
            self.unlock()
        if settings:
            self.check_settings(settings)
        return self

    def reset(self) -> None:
        """Soft reset (0x18) and wait for the ``Grbl 1.1x ['$' for help]`` banner. A reset
        during motion raises ALARM:3 afterwards (position lost): re-home."""
        self._write(b"\x18")
        deadline = time.monotonic() + self.timeout
        while True:
            m = parse_line(self._readline(deadline, "the banner after a soft reset"))
            if m.kind == "banner":
                self.banner = m.text
                return

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:
                pass
            self._ser = None

    def reconnect(self, *, home: bool = True, attempts: int = 5, wait: float = 0.5) -> None:
        """Reopen a dropped link (the controller may have rebooted: it is reset, then homed or
        unlocked). Retries `attempts` times `wait` seconds apart."""
        last: Exception | None = None
        for _ in range(attempts):
            self.close()
            try:
                self.open(home=home)
                return
            except (GrblConnectionError, GrblTimeout) as e:
                last = e
                time.sleep(wait)
        raise GrblConnectionError(f"{self.port}: could not reconnect ({last})")

    def __enter__(self) -> Grbl:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- commands -----------------------------------------------------------------------------

    def command(self, line: str, *, timeout: float | None = None) -> list[str]:
        """Send one line and wait for ``ok``; returns the lines that came before it.

        **Raises:** :class:`GrblError` on ``error:N``, :class:`GrblAlarm` on ``ALARM:N``,
        :class:`GrblTimeout`, :class:`GrblConnectionError`.
        """
        if "\n" in line or "\r" in line:
            raise ValueError(f"Grbl.command: one line at a time, got {line!r}")
        self._write(line.encode("ascii") + b"\n")
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        before: list[str] = []
        while True:
            text = self._readline(deadline, f"the answer to {line!r}")
            m = parse_line(text)
            if m.kind == "ok":
                return before
            if m.kind == "error":
                raise GrblError(m.code, line)
            if m.kind == "alarm":
                raise GrblAlarm(m.code, line)
            before.append(text)

    def unlock(self) -> None:
        """``$X``: leave the alarm lock (after a soft limit, or at power-up without homing)."""
        self.command("$X")

    def home(self) -> None:
        """``$H``: run the homing cycle (needs homing enabled, ``$22=1``)."""
        self.command("$H", timeout=self.home_timeout)

    def settings(self) -> dict[int, float]:
        """``$$``: the controller's settings."""
        out = {}
        for text in self.command("$$"):
            m = parse_line(text)
            if m.kind == "setting":
                out[m.setting[0]] = m.setting[1]
        return out

    def check_settings(self, expected: dict[int, float], rel: float = 1e-6) -> None:
        have = self.settings()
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

    def status(self) -> Status:
        """Ask ``?`` and return the status report (other lines arriving meanwhile are kept)."""
        self._write(b"?")
        deadline = time.monotonic() + self.timeout
        skipped = []
        while True:
            text = self._readline(deadline, "a status report")
            m = parse_line(text)
            if m.kind == "status":
                self._pending[:0] = skipped
                return m.status
            if m.kind == "alarm":
                raise GrblAlarm(m.code, "?")
            skipped.append(text)

    def move_to(self, targets: dict[str, float], *, feed: float | None = None) -> Status:
        """Absolute move of the named axes (degrees), then wait until the machine is Idle at the
        target (``G4 P0`` barrier, ``?`` polling) and check the reported position.

        **Arguments:** `targets` ``{"X": 30.0, "Y": -15.0}``; `feed` degrees per minute for a
        G1 move (None: G0 at the axes' maximum rates).
        """
        for ax in targets:
            if ax.upper() not in self.axes:
                raise ValueError(f"Grbl.move_to: axis {ax!r} not among {self.axes!r}")
        words = " ".join(f"{ax.upper()}{v:.4f}" for ax, v in targets.items())
        cmd = f"G90 G1 {words} F{feed:.1f}" if feed else f"G90 G0 {words}"
        self.command(cmd)
        self.command("G4 P0", timeout=self.move_timeout)
        deadline = time.monotonic() + self.move_timeout
        while True:
            st = self.status()
            if st.state.startswith("Alarm"):
                raise GrblAlarm(0, cmd)
            if st.idle:
                break
            if time.monotonic() > deadline:
                raise GrblTimeout(
                    f"{self.port}: move {cmd!r} not finished after {self.move_timeout} s ({st.state})"
                )
            time.sleep(self.poll_interval)
        for ax, v in targets.items():
            i = self.axes.index(ax.upper())
            if i >= len(st.mpos) or abs(st.mpos[i] - v) > self.tolerance:
                got = st.mpos[i] if i < len(st.mpos) else None
                raise GrblPositionError(
                    f"{self.port}: after {cmd!r} axis {ax.upper()} is at {got}, target {v:g} "
                    f"(tolerance {self.tolerance:g}); check steps per degree and for lost steps"
                )
        return st

    def spindle(self, value: float) -> None:
        """``M3 S<value>`` (``M5`` for 0): the PWM output, which drives a servo (the filter)."""
        self.command(f"M3 S{value:g}" if value > 0 else "M5")

    def abort(self) -> None:
        """Feed hold (``!``): decelerate and stop the current motion; the position is kept."""
        try:
            self._write(b"!")
        except GrblConnectionError:
            pass
