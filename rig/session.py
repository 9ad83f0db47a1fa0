"""Capture sessions: a plan (TOML) executed into a capture dataset (DESIGN.md §5, §6).

The goniometer has a light arm and a camera arm turning in one vertical plane (signed angles
from the sample normal, degrees) and a turntable under the sample; the comb filter is switched
by a servo on the PWM output or by an axis. A frame's light and view directions in the sample
frame follow from the arms and the turntable (:func:`arm_directions`).

Each frame is written atomically (temporary file, fsync, rename) and then journalled
(``capture-journal.jsonl``, one fsynced JSON line per frame). ``resume=True`` continues after a
crash, a dropped link or an alarm without retaking journalled frames (a journalled frame whose
file is missing or altered is retaken, and said so; a journal line cut by a crash is removed
before the next record). After each exposure the controller's state and position are read
again: a frame exposed while an alarm, a reset or a move happened is not kept (the stop names
it; the resume takes it again). ``frames.csv`` and ``capture.toml`` are
written when the last frame is in: a dataset without them is unfinished.

Before anything moves or is written, the controller is connected and its settings checked, and
every frame is checked against the soft-limit travel in the plan's ``[rig.zero]`` frame
(docs/rig.md). After a dropped link (``[rig] reconnects``) the position is re-verified: homing
only where it cannot be and ``home = true``. Without a camera the session is a motion-only dry
run.

The plan format is documented in ``docs/capture-format.md`` ("Capture plans").
"""

from __future__ import annotations

import filecmp
import hashlib
import itertools
import json
import math
import os
import shutil
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = [
    "PLAN_SCHEMA",
    "PlanError",
    "SessionError",
    "Plan",
    "PlannedFrame",
    "read_plan",
    "arm_directions",
    "frame_angles",
    "Session",
    "JOURNAL",
]

PLAN_SCHEMA = "silkjax.plan/1"
JOURNAL = "capture-journal.jsonl"
KINDS = ("dark", "white", "chart", "ball", "ps", "sample")
RAW_EXTENSIONS = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw")
"""The camera RAW files `silkjax fit` reads (:data:`silkjax.io.raw.RAW_EXTENSIONS`, repeated
here so that the rig never imports the kernels; a test keeps the two equal)."""
FORMATS = ("tif", "tiff", "png") + tuple(e[1:] for e in RAW_EXTENSIONS)
"""``[camera] format``: the file type the camera writes (frames are named ``*.FORMAT``)."""
COPIED = {
    "camera": ("calibration",),
    "chart": ("reference", "responses", "calibration"),
    "ball": ("mask",),
    "illuminant": ("spectrum",),
}


class PlanError(ValueError):
    """A bad capture plan: the message names the file and the field."""


class SessionError(RuntimeError):
    """A capture stopped; the message says what happened and how far it got."""


@dataclass(frozen=True)
class PlannedFrame:
    """One frame of the expanded plan."""

    index: int
    group: int
    kind: str
    shot: str
    light_arm: float
    camera_arm: float
    turntable: float
    exposure_s: float
    file: str
    prompt: str = ""


@dataclass
class Plan:
    path: str
    doc: dict
    rig: dict
    frames: list[PlannedFrame]
    digest: str
    manifest: dict = field(default_factory=dict)


def arm_directions(light_arm: float, camera_arm: float, turntable: float):
    """Light and view unit vectors (sample frame) for signed arm angles and a turntable angle
    (degrees). The arms turn in the lab's x–z plane; the turntable turns the sample by
    `turntable` about its normal, so the plane of incidence lies at azimuth −turntable in the
    sample frame."""
    import numpy as np

    psi = math.radians(turntable)

    def d(a):
        a = math.radians(a)
        return np.array([math.sin(a) * math.cos(psi), -math.sin(a) * math.sin(psi), math.cos(a)])

    return d(light_arm), d(camera_arm)


def _wrap(phi: float) -> float:
    p = (phi + 180.0) % 360.0 - 180.0
    return 180.0 if p == -180.0 else p


def frame_angles(light_arm: float, camera_arm: float, turntable: float) -> tuple[float, ...]:
    """``(theta_l, phi_l, theta_v, phi_v)`` in degrees (frames.csv's columns) of an arm pose."""

    def one(a):
        if abs(a) < 1e-9:
            return 0.0, 0.0
        return abs(a), _wrap(-turntable + (0.0 if a > 0 else 180.0))

    return (*one(light_arm), *one(camera_arm))


def _num_list(v, where: str, src: str) -> list[float]:
    if isinstance(v, int | float) and not isinstance(v, bool):
        return [float(v)]
    if (
        isinstance(v, list)
        and v
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    ):
        return [float(x) for x in v]
    raise PlanError(f"{src}: {where}: expected a number or a list of numbers, got {v!r}")


def read_plan(path: str | os.PathLike) -> Plan:
    """Read and validate a capture plan; expand it into frames (see the module docstring)."""
    path = os.path.abspath(os.fspath(path))
    try:
        with open(path, "rb") as f:
            raw = f.read()
        doc = tomllib.loads(raw.decode())
    except FileNotFoundError:
        raise PlanError(f"{path}: plan file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise PlanError(f"{path}: not valid TOML: {e}") from None
    if doc.get("schema") != PLAN_SCHEMA:
        raise PlanError(
            f"{path}: schema = {doc.get('schema')!r}: this silkjax reads {PLAN_SCHEMA!r}"
        )
    rig = dict(doc.get("rig", {}))
    rig.setdefault("axes", "XYZ")
    rig.setdefault("light_arm", "X")
    rig.setdefault("camera_arm", "Y")
    rig.setdefault("turntable", "Z")
    rig.setdefault("filter", "servo")
    rig.setdefault("filter_open", 0.0)
    rig.setdefault("filter_comb", 1000.0)
    rig.setdefault("min_separation", 8.0)
    rig.setdefault("max_arm", 90.0)
    rig.setdefault("home", True)
    rig.setdefault("tolerance", 0.01)
    rig.setdefault("reconnects", 0)
    rig.setdefault("unlock", False)
    zero = rig.get("zero", {})
    if not isinstance(zero, dict) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in zero.values()
    ):
        raise PlanError(
            f"{path}: [rig.zero]: the machine position (degrees) of angle 0 per axis, e.g. "
            "X = -90.0; got {zero!r}"
        )
    for ax in zero:
        if ax not in rig["axes"]:
            raise PlanError(f"{path}: [rig.zero] {ax} is not among axes {rig['axes']!r}")
    rig["zero"] = {ax: float(v) for ax, v in zero.items()}
    for k in ("home", "unlock"):
        if not isinstance(rig[k], bool):
            raise PlanError(f"{path}: [rig] {k} = {rig[k]!r}: true or false")
    for k in ("light_arm", "camera_arm", "turntable"):
        if rig[k] not in rig["axes"]:
            raise PlanError(f"{path}: [rig] {k} = {rig[k]!r} is not among axes {rig['axes']!r}")
    if rig["filter"] != "servo" and rig["filter"] not in rig["axes"]:
        raise PlanError(
            f"{path}: [rig] filter = {rig['filter']!r}: 'servo' or one of the axes {rig['axes']!r}"
        )
    cam = doc.get("camera", {})
    bands = cam.get("bands")
    if not isinstance(bands, list) or not bands:
        raise PlanError(f"{path}: [camera] bands: required (e.g. ['open.R', ..., 'comb.B'])")
    shots_all = tuple(s for s in ("open", "comb") if any(str(b).startswith(s + ".") for b in bands))
    exposure = cam.get("exposure", {})
    for s in shots_all:
        if not isinstance(exposure.get(s), int | float) or exposure[s] <= 0:
            raise PlanError(
                f"{path}: [camera] exposure.{s}: a positive time in seconds is required"
            )
    fmt = str(cam.get("format", "tif")).lower().lstrip(".")
    if fmt not in FORMATS:
        raise PlanError(
            f"{path}: [camera] format = {cam.get('format')!r}: the file type the camera writes, "
            f"one of {', '.join(FORMATS)}"
        )
    if "raw" in doc and "." + fmt not in RAW_EXTENSIONS:
        raise PlanError(
            f"{path}: [raw] is for camera RAW frames, but [camera] format = {fmt!r}; set the "
            "camera's RAW format (e.g. format = 'cr2') or remove [raw]"
        )
    groups = doc.get("frames")
    if not isinstance(groups, list) or not groups:
        raise PlanError(f"{path}: no [[frames]] groups")
    frames: list[PlannedFrame] = []
    counter: dict[str, int] = {}
    for gi, g in enumerate(groups):
        where = f"[[frames]] #{gi + 1}"
        kind = g.get("kind")
        if kind not in KINDS:
            raise PlanError(f"{path}: {where}: kind = {kind!r}, expected one of {', '.join(KINDS)}")
        shots = g.get("shots", list(shots_all) if kind not in ("ball", "ps") else ["open"])
        for s in shots:
            if s not in shots_all:
                raise PlanError(
                    f"{path}: {where}: shot {s!r} is not among the bands' shots {shots_all}"
                )
        if "positions" in g:
            pos = g["positions"]
            if not isinstance(pos, list) or not all(
                isinstance(p, list) and len(p) == 3 for p in pos
            ):
                raise PlanError(
                    f"{path}: {where}: positions = [[light_arm, camera_arm, turntable], ...]"
                )
            poses = [tuple(float(x) for x in p) for p in pos]
        elif kind == "dark":
            poses = [(0.0, 0.0, 0.0)] * int(g.get("count", 1))
        else:
            poses = list(
                itertools.product(
                    _num_list(g.get("light", 0.0), f"{where} light", path),
                    _num_list(g.get("camera", 0.0), f"{where} camera", path),
                    _num_list(g.get("turntable", 0.0), f"{where} turntable", path),
                )
            )
        for p in poses:
            la, ca, tt = p
            if kind != "dark":
                for name, a in (("light", la), ("camera", ca)):
                    if abs(a) > rig["max_arm"]:
                        raise PlanError(
                            f"{path}: {where}: {name} arm at {a:g} deg beyond +-{rig['max_arm']:g}"
                        )
                if abs(la - ca) < rig["min_separation"]:
                    raise PlanError(
                        f"{path}: {where}: light arm {la:g} and camera arm {ca:g} deg are closer than "
                        f"[rig] min_separation = {rig['min_separation']:g} deg (the arms would collide)"
                    )
            if kind == "ps" and abs(ca) > 1e-9:
                raise PlanError(
                    f"{path}: {where}: photometric-stereo frames need the camera arm at 0"
                )
            for s in shots:
                n = counter.get(kind, 0)
                counter[kind] = n + 1
                frames.append(
                    PlannedFrame(
                        len(frames),
                        gi,
                        kind,
                        s,
                        la,
                        ca,
                        tt,
                        float(exposure[s]),
                        f"images/{kind}_{n:04d}_{s}.{fmt}",
                        str(g.get("prompt", "")),
                    )
                )
    manifest = {
        k: v
        for k, v in doc.items()
        if k
        in (
            "sample",
            "camera",
            "illuminant",
            "white",
            "chart",
            "ball",
            "geometry",
            "markers",
            "raw",
        )
    }
    manifest["camera"] = {k: v for k, v in cam.items() if k not in ("exposure", "format")}
    return Plan(path, doc, rig, frames, hashlib.sha256(raw).hexdigest()[:32], manifest)


def _fsync_write(path: str, text: str, mode: str = "w") -> None:
    with open(path, mode) as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Session:
    """Execute `plan` into the dataset folder `out` with a connected-on-demand
    :class:`silkjax_rig.grbl.Grbl` and a camera (see the module docstring).

    **Arguments:** `grbl` (not yet opened); `camera` with ``capture(path, exposure_s=)``, or
    None for a motion-only dry run (every move made and verified, nothing written, `out`
    unused); `confirm_position` lets an alarmed controller be unlocked without homing (the
    user states the arms are where GRBL says; also ``[rig] unlock = true``); `prompt` called with a message when the operator must change the target (a real rig waits
    for Enter; the simulation changes the target itself); `progress(done, total, eta_s)`.
    """

    def __init__(
        self,
        plan: Plan,
        out: str,
        grbl,
        camera,
        *,
        prompt: Callable[[str, PlannedFrame], None] | None = None,
        progress: Callable[[int, int, float | None], None] | None = None,
        echo: Callable[[str], None] = print,
        confirm_position: bool = False,
    ):
        self.plan, self.grbl, self.camera = plan, grbl, camera
        self.out = os.fspath(out) if out is not None else None
        self.confirm_position = confirm_position or bool(plan.rig.get("unlock", False))
        self.prompt, self.progress, self.echo = prompt, progress, echo
        self.current: PlannedFrame | None = None
        self.position: dict[str, float] = {}
        self.filter_state: str | None = None
        self.taken = 0
        self._lock: int | None = None  # the flock on the output folder while a capture runs

    # the simulated camera asks what it is looking at
    def camera_state(self):
        f = self.current
        r = self.plan.rig
        la = self.position.get(r["light_arm"], 0.0)
        ca = self.position.get(r["camera_arm"], 0.0)
        tt = self.position.get(r["turntable"], 0.0)
        light, view = arm_directions(la, ca, tt)
        target = "sample" if f.kind == "ps" else f.kind
        return target, self.filter_state, light, view, f.file

    def _journal(self) -> dict[int, dict]:
        path = os.path.join(self.out, JOURNAL)
        done: dict[int, dict] = {}
        if not os.path.exists(path):
            return done
        with open(path) as f:
            lines = f.read().splitlines()
        if not lines:
            return done
        try:
            head = json.loads(lines[0])
        except json.JSONDecodeError as e:
            raise SessionError(
                f"{path}:1: the journal's header is not JSON ({e.msg}); this folder was not "
                "written by silkjax capture, or its journal is damaged: capture into a new folder"
            ) from None
        if not isinstance(head, dict) or "plan" not in head:
            raise SessionError(
                f"{path}:1: the journal's header has no 'plan' digest; capture into a new folder"
            )
        if head.get("plan") != self.plan.digest:
            raise SessionError(
                f"{self.out}: was captured with another plan (journal {head.get('plan')}, this "
                f"plan {self.plan.digest}); use a new folder"
            )
        for n, ln in enumerate(lines[1:], start=2):
            try:
                rec = json.loads(ln)
            except json.JSONDecodeError:
                continue  # a line cut by a crash: that frame is retaken
            missing = [
                k for k in ("index", "file", "sha256") if not isinstance(rec, dict) or k not in rec
            ]
            if missing or not isinstance(rec.get("index"), int):
                raise SessionError(
                    f"{path}:{n}: journal record without {', '.join(missing) or 'an integer index'}"
                    "; remove that line to retake its frame, or capture into a new folder"
                )
            done[int(rec["index"])] = rec
        return done

    def _check_out(self, resume: bool) -> dict[int, dict]:
        """Validate the output folder and the files the plan names; read the journal. Creates
        nothing (a failed connection must leave no trace)."""
        out = self.out
        if out is None:
            raise SessionError("no output folder given (--out DATASET)")
        if os.path.exists(out) and not os.path.isdir(out):
            raise SessionError(f"{out}: exists and is not a folder")
        if os.path.exists(out) and os.listdir(out):
            if not resume:
                raise SessionError(
                    f"{out}: exists and is not empty; pass --resume to continue that capture or "
                    "choose another folder"
                )
            if not os.path.exists(os.path.join(out, JOURNAL)):
                raise SessionError(f"{out}: has no {JOURNAL}: not a capture to resume")
        done = self._journal() if os.path.isdir(out) else {}
        retake = []
        for i, rec in list(done.items()):
            p = os.path.join(out, rec["file"])
            if not os.path.isfile(p) or _sha256(p) != rec["sha256"]:
                retake.append(rec["file"])
                del done[i]
        if retake:
            self.echo(
                f"retaking {len(retake)} journalled frame(s) whose file is missing or changed: {', '.join(retake[:5])}"
            )
        unjournalled = [
            f.file
            for f in self.plan.frames
            if f.index not in done
            and f.file not in retake
            and os.path.isfile(os.path.join(out, f.file))
        ]
        if unjournalled:  # a stop between a frame's rename and its journal line
            self.echo(
                f"retaking {len(unjournalled)} frame(s) written but not journalled when the "
                f"capture stopped (its position was not recorded): {', '.join(unjournalled[:5])}"
            )
        base = os.path.dirname(self.plan.path)
        for table, keys in COPIED.items():
            for k in keys:
                rel = self.plan.manifest.get(table, {}).get(k)
                if rel and (os.path.isabs(rel) or os.path.normpath(rel).startswith("..")):
                    raise SessionError(
                        f"{self.plan.path}: [{table}] {k} = {rel!r}: give a path relative to the "
                        "plan's folder, inside it (it is copied to the same place in the dataset)"
                    )
                if rel and not os.path.isfile(os.path.join(base, rel)):
                    raise SessionError(
                        f"{self.plan.path}: [{table}] {k} = {rel!r}: file not found next to the plan"
                    )
        return done

    def _prepare(self) -> None:
        """Create the folder, the journal's header and the copies of the plan's files."""
        out = self.out
        os.makedirs(os.path.join(out, "images"), exist_ok=True)
        self._hold()  # a new folder: locked as soon as it exists
        jpath = os.path.join(out, JOURNAL)
        if os.path.exists(jpath):
            # a last line cut by a crash (no newline) is removed, else the next record would
            # be appended to it and lost with it (that frame is retaken: _journal skipped it)
            with open(jpath, "rb+") as f:
                data = f.read()
                if data and not data.endswith(b"\n"):
                    f.truncate(data.rfind(b"\n") + 1)
                    f.flush()
                    os.fsync(f.fileno())
        if not os.path.exists(jpath) or os.path.getsize(jpath) == 0:
            _fsync_write(
                os.path.join(out, JOURNAL),
                json.dumps({"plan": self.plan.digest, "frames": len(self.plan.frames)}) + "\n",
            )
        for name in os.listdir(os.path.join(out, "images")):
            if ".tmp" in name:
                os.unlink(os.path.join(out, "images", name))  # a frame cut by a crash
        base = os.path.dirname(self.plan.path)
        for table, keys in COPIED.items():
            for k in keys:
                rel = self.plan.manifest.get(table, {}).get(k)
                if rel:
                    dst, src = os.path.join(out, rel), os.path.join(base, rel)
                    if os.path.exists(dst) and filecmp.cmp(src, dst, shallow=False):
                        continue
                    if os.path.exists(dst):  # edited next to the plan since the capture began
                        self.echo(
                            f"{dst}: updated from {src}, which changed since this capture "
                            f"started ([{table}] {k})"
                        )
                    os.makedirs(os.path.dirname(dst) or out, exist_ok=True)
                    shutil.copyfile(src, dst + ".tmp")
                    os.replace(dst + ".tmp", dst)

    def _targets(self, f: PlannedFrame) -> dict[str, float]:
        r = self.plan.rig
        targets = {r["turntable"]: f.turntable}
        if f.kind != "dark":
            targets[r["light_arm"]] = f.light_arm
            targets[r["camera_arm"]] = f.camera_arm
        if r["filter"] != "servo":
            targets[r["filter"]] = float(r["filter_comb"] if f.shot == "comb" else r["filter_open"])
        return targets

    def _move(self, f: PlannedFrame) -> None:
        r = self.plan.rig
        want_filter = f.shot
        if r["filter"] == "servo" and want_filter != self.filter_state:
            self.grbl.spindle(
                float(r["filter_comb"] if want_filter == "comb" else r["filter_open"])
            )
        st = self.grbl.move_to(self._targets(f))
        self.position = self.grbl.rig_position(st)
        # the filter's state as the controller reports it, not as commanded
        if r["filter"] == "servo":
            try:
                pwm = float(st.fields.get("FS", "0,0").split(",")[1])
            except (IndexError, ValueError):
                pwm = math.nan
        else:
            pwm = self.position.get(r["filter"], math.nan)
        state = {float(r["filter_comb"]): "comb", float(r["filter_open"]): "open"}
        got = next((v for k, v in state.items() if abs(pwm - k) < 1e-3 * max(1.0, abs(k))), None)
        if got != want_filter:
            raise SessionError(
                f"the comb filter did not reach its {want_filter} position (controller reports "
                f"{pwm:g}) before {f.file}"
            )
        self.filter_state = got

    def _still(self, f: PlannedFrame) -> None:
        """After `f`'s exposure: the controller's state and position read again. Raises what
        :meth:`Grbl.status` raises (an alarm or a reset that came during the exposure) or
        :class:`~silkjax_rig.grbl.GrblPositionError` where an axis is no longer where the move
        left it."""
        from silkjax_rig.grbl import GrblPositionError, GrblPositionUnknown

        st = self.grbl.status()
        self.grbl._check_state(st, f"during the exposure of {f.file}")
        if not self.grbl.position_verified:  # a reset or a lost-position alarm meanwhile
            why = self.grbl._lost or "the position is no longer verified"
            raise GrblPositionUnknown(
                f"during the exposure of {f.file}: {why}; the frame is not kept. Home the axes "
                "([rig] home = true) or confirm the position to continue"
            )
        now = self.grbl.rig_position(st)
        tol = self.grbl.tolerance
        moved = [
            f"{ax} {self.position[ax]:g} -> {v:g} deg"
            for ax, v in now.items()
            if ax in self.position and abs(v - self.position[ax]) > tol
        ]
        if moved:
            raise GrblPositionError(
                f"the arms moved during the exposure of {f.file} ({', '.join(moved)}); the frame "
                "is not kept"
            )

    def _connect(self, todo: list[PlannedFrame]) -> None:
        """Connect and check settings, check every target against the soft-limit travel, then
        home or verify: nothing moves before the whole plan is known to fit."""
        from silkjax_rig.grbl import GrblSettingsError, GrblStateError, GrblTravelError

        r = self.plan.rig
        home = bool(r["home"])
        try:
            self.grbl.set_zero(r["zero"])
            self.grbl.connect(settings=self._settings(), home=home)
            for f in todo:
                try:
                    self.grbl.check_travel(self._targets(f))
                except GrblTravelError as e:
                    raise SessionError(
                        f"{self.plan.path}: frame {f.index + 1} ({f.file}) cannot be reached: "
                        f"{e}. Nothing was moved"
                    ) from None
            self.grbl.ready(home=home, confirm_position=self.confirm_position)
        except (GrblSettingsError, GrblStateError) as e:
            self.grbl.close()
            raise SessionError(f"{e}. Nothing was moved or written") from None
        except BaseException:
            self.grbl.close()
            raise

    def _settings(self) -> dict[int, float]:
        return {int(k): float(v) for k, v in self.plan.rig.get("settings", {}).items()}

    def run(self, *, resume: bool = False) -> dict:
        """Capture every frame not yet journalled (or, without a camera, make and verify every
        move); returns a summary. The output folder is locked meanwhile: a second capture into
        it (another rig, a second --resume) is refused instead of interleaving its frames."""
        try:
            return self._run(resume)
        finally:
            if self._lock is not None:
                os.close(self._lock)
                self._lock = None

    def _hold(self) -> None:
        """Lock the output folder (once it exists) for this capture."""
        from silkjax.io.lock import lock_folder

        if self._lock is None and self.out is not None and os.path.isdir(self.out):
            try:
                self._lock = lock_folder(self.out)
            except BlockingIOError:
                raise SessionError(
                    f"{self.out}: another silkjax capture is writing into this folder now; wait "
                    "for it to finish (or stop it), or choose another folder"
                ) from None

    def _run(self, resume: bool) -> dict:
        from silkjax_rig.camera import CameraError
        from silkjax_rig.grbl import (
            GrblAlarm,
            GrblConnectionError,
            GrblError,
            GrblPositionError,
            GrblSettingsError,
            GrblStateError,
            GrblTimeout,
            GrblTravelError,
        )

        dry = self.camera is None
        if not dry:
            self._hold()  # before the journal is read: another capture may be appending to it
        done = {} if dry else self._check_out(resume)
        frames = self.plan.frames
        todo = [f for f in frames if f.index not in done]
        if (
            not dry
            and not todo
            and all(
                os.path.isfile(os.path.join(self.out, n)) for n in ("capture.toml", "frames.csv")
            )
        ):
            # finished before: its capture.toml and frames.csv (perhaps edited by hand since)
            # are the user's now, and nothing moves
            self.echo(
                f"{self.out}: the capture is complete ({len(frames)} frames journalled, "
                "capture.toml and frames.csv written): nothing to do, nothing rewritten"
            )
            return {
                "frames": len(frames),
                "taken": 0,
                "moved": 0,
                "resumed": len(frames),
                "seconds": 0.0,
            }
        if done:
            self.echo(f"resuming: {len(done)} of {len(frames)} frames already captured")
        t0 = time.monotonic()
        reconnects = int(self.plan.rig["reconnects"])
        home = bool(self.plan.rig["home"])
        if todo:
            self._connect(todo)
        if not dry:
            self._prepare()
        jpath = os.path.join(self.out, JOURNAL) if not dry else None
        kept = (
            "nothing is written in a dry run" if dry else "{n} frames are captured and journalled"
        )
        last_group = None
        moved = 0
        try:
            k = 0
            while k < len(todo):
                f = todo[k]
                self.current = f
                if f.group != last_group and self.prompt:
                    self.prompt(f.prompt or f"{f.kind} frames next", f)
                last_group = f.group
                try:
                    self._move(f)
                    if not dry:
                        final = os.path.join(self.out, f.file)
                        tmp = os.path.join(
                            self.out,
                            os.path.dirname(f.file),
                            f".{os.path.basename(f.file)}.tmp.tif",
                        )
                        try:
                            self.camera.capture(tmp, exposure_s=f.exposure_s)
                            if not os.path.isfile(tmp) or os.path.getsize(tmp) == 0:
                                raise CameraError(
                                    f"the camera returned without an image for {f.file} ("
                                    + ("an empty file" if os.path.isfile(tmp) else "no file")
                                    + ")"
                                )
                            # the arms must still be where the frame says: an alarm, a reset
                            # or a move during the exposure discards it (retaken on resume)
                            self._still(f)
                            with open(tmp, "rb") as fh:
                                os.fsync(fh.fileno())
                        except BaseException:
                            if os.path.exists(tmp):
                                os.unlink(tmp)
                            raise
                        os.replace(tmp, final)
                except GrblConnectionError as e:
                    if reconnects > 0:
                        reconnects -= 1
                        self.echo(f"link lost at {f.file} ({e}); reconnecting")
                        try:
                            how = self.grbl.reconnect(
                                home=home,
                                settings=self._settings(),
                                confirm_position=False,
                            )
                        except (
                            GrblStateError,
                            GrblConnectionError,
                            GrblTimeout,
                            GrblSettingsError,
                        ) as e2:
                            raise SessionError(
                                f"link to the controller lost at frame {f.index + 1}/{len(frames)} "
                                f"({f.file}) and not re-established: {e2}. "
                                + kept.format(n=len(done))
                                + "; fix it and run the same command with --resume"
                            ) from None
                        self.echo(
                            {
                                "verified": "reconnected; the position is the one expected",
                                "homed": "reconnected and re-homed",
                                "unlocked": "reconnected and unlocked at the expected position",
                            }[how]
                        )
                        self.filter_state = None
                        continue  # the frame is taken again from its move
                    raise SessionError(
                        f"link to the controller lost at frame {f.index + 1}/{len(frames)} ({f.file}): {e}. "
                        + kept.format(n=len(done))
                        + "; run the same command with --resume to continue"
                    ) from None
                except (
                    GrblAlarm,
                    GrblError,
                    GrblTimeout,
                    GrblStateError,
                    GrblPositionError,
                    GrblTravelError,
                    CameraError,
                    OSError,  # the frame's write: a full disk, a folder gone read-only
                ) as e:
                    self.grbl.abort()
                    raise SessionError(
                        f"stopped at frame {f.index + 1}/{len(frames)} ({f.file}): {e}. "
                        + kept.format(n=len(done))
                        + "; fix the cause and run again with --resume"
                    ) from None
                moved += 1
                k += 1
                if dry:
                    if self.progress:
                        rate = (time.monotonic() - t0) / moved
                        self.progress(moved, len(todo), rate * (len(todo) - moved))
                    continue
                rec = {
                    "index": f.index,
                    "file": f.file,
                    "kind": f.kind,
                    "shot": f.shot,
                    "light_arm": f.light_arm,
                    "camera_arm": f.camera_arm,
                    "turntable": f.turntable,
                    "position": self.position,
                    "exposure_s": f.exposure_s,
                    "sha256": _sha256(final),
                    "time": time.time(),
                }
                _fsync_write(jpath, json.dumps(rec) + "\n", "a")
                done[f.index] = rec
                self.taken += 1
                if self.progress:
                    rate = (time.monotonic() - t0) / max(self.taken, 1)
                    self.progress(len(done), len(frames), rate * (len(frames) - len(done)))
        except KeyboardInterrupt:
            self.grbl.abort()
            raise
        finally:
            self.grbl.close()
        if dry:
            return {
                "frames": len(frames),
                "taken": 0,
                "moved": moved,
                "resumed": 0,
                "seconds": time.monotonic() - t0,
            }
        self._finish(done)
        return {
            "frames": len(frames),
            "taken": self.taken,
            "moved": moved,
            "resumed": len(frames) - len(todo),
            "seconds": time.monotonic() - t0,
        }

    def _finish(self, done: dict[int, dict]) -> None:
        from silkjax.io.capture import write_capture

        rows = []
        for f in self.plan.frames:
            rec = done[f.index]
            r = self.plan.rig
            pos = rec["position"]
            if f.kind == "dark":
                ang = (math.nan,) * 4
            else:
                ang = frame_angles(
                    pos.get(r["light_arm"], f.light_arm),
                    pos.get(r["camera_arm"], f.camera_arm),
                    pos.get(r["turntable"], f.turntable),
                )
            ang = tuple(a if math.isnan(a) else round(a, 3) for a in ang)
            rows.append(
                dict(
                    file=f.file,
                    kind=f.kind,
                    shot=f.shot,
                    theta_l=ang[0],
                    phi_l=ang[1],
                    theta_v=ang[2],
                    phi_v=ang[3],
                    exposure_s=f.exposure_s,
                )
            )
        for name in ("capture.toml", "frames.csv"):
            p = os.path.join(self.out, name)
            if os.path.exists(p):
                os.unlink(p)  # ours, from an earlier finish of this same capture
        write_capture(
            self.out,
            self.plan.manifest,
            rows,
            comment=f"Captured by silkjax capture from {os.path.basename(self.plan.path)} (plan {self.plan.digest}).",
        )
