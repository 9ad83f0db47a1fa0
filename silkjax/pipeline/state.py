"""The output folder of a fit: its resumable state in ``.partial/``, atomic writes, debris.

The state (``.partial/run.json``) is written before the first stage. It holds the settings, the
content hash of every input that is not a frame, and after the scan the content hash of every
frame (``frames``, of the kind ``frame_hash`` names: :data:`silkjax.pipeline.scan.FRAME_HASHES`;
a state without that field hashed the decoded pixels): a run resumes only on the same inputs and
options; a changed input is named.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import zipfile

import numpy as np

from silkjax.pipeline.errors import PipelineError

PARTIAL = ".partial"
STATE = "run.json"
STATE_SCHEMA = "silkjax.fit-state/2"
OUTPUTS = (
    "diffuse.exr",
    "diffuse_bands.exr",
    "alpha.exr",
    "beta.exr",
    "mu.exr",
    "n.exr",
    "normals.exr",
    "rms.exr",
    "valid.exr",
    "std.exr",
    "spectra.exr",
    "basis.csv",
    "maps.json",
    "calibration.json",
    "report.html",
    "summary.json",
    "colours.csv",
    "previews",
    "model.exr",
    "params.exr",
    "normal_std.exr",
    "heldout.exr",
    "fibre.exr",
)
"""Everything a fit writes into its output folder (besides ``.partial/``; the last five are
the model family's maps, :data:`silkjax.pipeline.reflection.MAP_NAMES`)."""
_DEBRIS = re.compile(r"(\.tmp\d+\.[A-Za-z0-9]+|\.tmp\.npz|\.tmp)$")


def _debris_of_ours(name: str, top: bool) -> bool:
    """Whether `name` is a temporary file a fit leaves when killed (``mu.tmpPID.exr``,
    ``summary.json.tmp``, ``tile_00003.npz.tmp.npz``). In the output folder itself (`top`)
    only those of the fit's own outputs (:data:`OUTPUTS`): a file of the user's that merely
    looks temporary (``notes.tmp``, ``data.tmp2.csv``) is not the fit's to remove."""
    m = _DEBRIS.search(name)
    if m is None:
        return False
    if not top:
        return True
    stem, suffix = name[: m.start()], m.group(1)
    if suffix in (".tmp", ".tmp.npz"):
        return stem in OUTPUTS
    return f"{stem}.{suffix.rsplit('.', 1)[1]}" in OUTPUTS


class InputChanged(PipelineError):
    """An input differs from the one an interrupted run started on."""


def state_path(out: str) -> str:
    return os.path.join(out, PARTIAL, STATE)


def read_state(out: str, strict: bool = True) -> dict | None:
    """The saved state of an unfinished run in `out`, or ``None`` where it has none (no
    ``.partial/run.json``: a new folder, or a run killed before its state was written).

    **Raises:** :class:`PipelineError` naming the file (with `strict`; else ``None``) for a
    state this silkjax cannot resume: damaged (not JSON) or of another schema (a newer
    silkjax's run). Its folder must then be kept as it is, not taken for one without a state.
    """
    p = state_path(out)
    try:
        with open(p) as f:
            doc = json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        if not strict:
            return None
        why = e.strerror if isinstance(e, OSError) and e.strerror else f"not JSON: {e}"
        raise PipelineError(
            f"{p}: the interrupted run's state is unreadable ({why}); pass --force to start "
            "over (its fitted tiles are then removed), or choose another folder"
        ) from None
    schema = doc.get("schema") if isinstance(doc, dict) else None
    if schema != STATE_SCHEMA:
        if not strict:
            return None
        raise PipelineError(
            f"{p}: a fit state of schema {schema!r}, this silkjax resumes {STATE_SCHEMA!r}; "
            "resume it with the silkjax that started it, or pass --force to start over"
        )
    return doc


def clean_debris(out: str) -> list[str]:
    """Remove temporary files a killed run left (``*.tmpPID.exr``, ``*.tmp.npz``, ``*.tmp``) in
    the output folder (those of its :data:`OUTPUTS` only), its previews and its partial state;
    returns their paths."""
    gone = []
    for d in (out, os.path.join(out, "previews"), os.path.join(out, PARTIAL), tiles_dir(out)):
        if not os.path.isdir(d):
            continue
        for name in os.listdir(d):
            p = os.path.join(d, name)
            if _debris_of_ours(name, d == out) and os.path.isfile(p):
                os.unlink(p)
                gone.append(p)
    return gone


def tiles_dir(out: str) -> str:
    return os.path.join(out, PARTIAL, "tiles")


def is_fit_folder(out: str) -> bool:
    """Whether `out` holds a silkjax fit (finished, or a run's partial state)."""
    if os.path.isfile(os.path.join(out, "summary.json")) or os.path.isdir(
        os.path.join(out, PARTIAL)
    ):
        return True
    try:
        with open(os.path.join(out, "maps.json")) as f:
            return json.load(f).get("schema") == "silkjax.maps/1"
    except (OSError, ValueError, AttributeError):
        return False


def remove_outputs(out: str) -> None:
    """Remove what a silkjax fit wrote into `out` (:data:`OUTPUTS`, those its summary.json lists,
    the partial state, temporary files); anything else stays. A folder that holds no fit is
    left alone."""
    if not is_fit_folder(out):
        return
    names = set(OUTPUTS)
    try:
        with open(os.path.join(out, "summary.json")) as f:
            doc = json.load(f)
        listed = list(doc.get("outputs", [])) + list(doc.get("written", []))
        names |= {
            n.rstrip("/")
            for n in listed
            if isinstance(n, str) and "/" not in n.rstrip("/") and n.strip("./")  # no "..", no path
        }
    except (OSError, ValueError, AttributeError):
        pass
    clean_debris(out)
    for n in sorted(names | {PARTIAL}):
        p = os.path.join(out, n)
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p, ignore_errors=True)
        elif os.path.lexists(p):
            os.unlink(p)


def _differences(old: dict, new: dict) -> list[str]:
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def _describe(names: list[str]) -> str:
    shown = ", ".join(names[:3])
    return shown + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def check_out_path(out: str, dataset_root: str) -> None:
    """Refuse an output folder inside (or equal to) the dataset, or a path that is not a
    folder."""
    o = os.path.realpath(out)
    d = os.path.realpath(dataset_root)
    if os.path.commonpath([o, d]) == d:
        raise PipelineError(
            f"{out}: the output folder is inside the dataset {dataset_root}; silkjax never "
            "writes into a dataset, choose a folder outside it"
        )
    if os.path.lexists(out) and not os.path.isdir(out):
        raise PipelineError(f"{out}: exists and is not a folder")


class OutputLock:
    """A run's hold on its output folder: an exclusive ``flock`` on the folder itself (no file
    is added to it; the system drops it when the process ends, however it ends), so that a
    second run into the same folder is refused instead of removing the first one's temporary
    files and state under it. :meth:`claim` creates the folder where it is missing
    (`created`)."""

    def __init__(self, out: str):
        self.out, self.fd, self.created = out, None, False

    def claim(self) -> OutputLock:
        try:
            os.makedirs(os.path.dirname(os.path.abspath(self.out)), exist_ok=True)
            os.mkdir(self.out)
            self.created = True
        except FileExistsError:
            pass
        from silkjax.io.lock import lock_folder

        try:
            self.fd = lock_folder(self.out)
        except BlockingIOError:
            raise PipelineError(
                f"{self.out}: another silkjax fit is writing into this folder now; wait for it "
                "to finish (or stop it) and run the command again, or choose another folder"
            ) from None
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def prepare_out(
    out: str, dataset_root: str, inputs: dict[str, str], settings: dict, force: bool
) -> dict | None:
    """Check the output folder; returns the saved state of a resumable run or None.

    Refuses: a folder inside (or equal to) the dataset; a finished fit, another run's partial
    state, a state this silkjax cannot read (:func:`read_state`), changed inputs or foreign
    files without `force` (which removes what an earlier fit wrote there, and nothing else).
    """
    d = os.path.realpath(dataset_root)
    check_out_path(out, dataset_root)
    if not os.path.exists(out):
        return None
    if force:
        remove_outputs(out)
        return None
    if os.path.isfile(os.path.join(out, "summary.json")):
        # a finished fit (a kill between its summary and the removal of .partial leaves both)
        shutil.rmtree(os.path.join(out, PARTIAL), ignore_errors=True)
        clean_debris(out)
        raise PipelineError(
            f"{out}: holds a finished fit; pass --force to overwrite it or choose another folder"
        )
    state = read_state(out)
    if state is not None:
        if os.path.realpath(state.get("dataset", "")) != d:
            raise PipelineError(
                f"{out}: holds an unfinished fit of another dataset ({state.get('dataset')}); "
                "run that command again to resume it, or pass --force to start over"
            )
        if state.get("settings") != settings:
            was = state.get("settings") or {}
            diff = "; ".join(
                f"{k} was {was.get(k)!r}, now {settings.get(k)!r}"
                for k in _differences(was, settings)
            )
            raise PipelineError(
                f"{out}: holds an unfinished fit of another dataset or with other options "
                f"({diff}); run that command again to resume it, or pass --force to start over"
            )
        changed = _differences(state.get("inputs") or {}, inputs)
        if changed:
            raise InputChanged(
                f"{out}: {_describe(changed)} changed since the interrupted run; pass --force "
                "to refit from scratch (or restore the file to resume)"
            )
        return state
    rest = set(os.listdir(out)) - {PARTIAL}
    if rest:
        raise PipelineError(
            f"{out}: folder exists and is not empty; pass --force or choose another folder"
        )
    # a run killed before its state was written: nothing to resume
    shutil.rmtree(os.path.join(out, PARTIAL), ignore_errors=True)
    return None


def check_frames(out: str, state: dict, hashes: dict[str, str]) -> None:
    """A resumed run's frames must hold the pixels the interrupted run scanned."""
    old = state.get("frames")
    if old is None:
        return
    changed = _differences(old, hashes)
    if changed:
        raise InputChanged(
            f"{out}: {_describe(changed)} changed since the interrupted run (other content); pass "
            "--force to refit from scratch (or restore the frame to resume)"
        )


def atomic_json(path: str, doc: dict) -> None:
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def save_npz(path: str, **arrays) -> None:
    tmp = path + ".tmp.npz"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


TILE_KEY = "_key"
"""The member of a tile file that holds the :func:`tile_key` of the run that fitted it."""
_TILE_NEEDS = ("alpha", "valid", "result")


def tile_key(doc: dict, tile_rows: int, width: int) -> str:
    """What a run's tiles are fitted from: its settings, the hashes of its inputs and frames
    and its tile size (hex, 32 digits; not the dataset's location). A tile whose key differs
    is another run's."""
    ident = {k: doc.get(k) for k in ("settings", "inputs", "frames", "frame_hash")}
    ident.update(tile_rows=int(tile_rows), width=int(width))
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:32]


def tile_problem(path: str, pixels: int, key: str | None) -> str | None:
    """Why the tile file `path` cannot be reused by a run whose tiles hold `pixels` pixels and
    carry `key` (``None``: a run started before tiles carried one, whose unmarked tiles are
    its own), or ``None`` where it can. Reads the file's directory and array headers only."""
    try:
        with np.load(path) as z:
            names = set(z.files)
            missing = [n for n in _TILE_NEEDS if n not in names]
            if missing:
                return f"not a fitted tile (no {', '.join(missing)})"
            if TILE_KEY in names:
                own = str(z[TILE_KEY])
                if own != key:
                    return "fitted by another run (other inputs, options or tile size)"
            elif key is not None:
                return "fitted by another run (it carries no run key)"
            for n in names - {TILE_KEY}:
                if n.startswith("obs"):
                    continue
                with z.zip.open(n + ".npy") as f:
                    version = np.lib.format.read_magic(f)
                    read = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape = read(f)[0]
                if not shape or shape[0] != pixels:
                    got = shape[0] if shape else "no"
                    return f"holds {got} pixels per array ({n}), this run's tile {pixels}"
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        return f"unreadable ({type(e).__name__}: {e})"
    return None
