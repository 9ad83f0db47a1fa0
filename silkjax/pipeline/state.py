"""The output folder of a fit: its resumable state in ``.partial/``, atomic writes, debris.

The state (``.partial/run.json``) is written before the first stage. It holds the settings, the
content hash of every input that is not a frame, and after the scan the content hash of every
frame (``frames``, of the kind ``frame_hash`` names: :data:`silkjax.pipeline.scan.FRAME_HASHES`;
a state without that field hashed the decoded pixels): a run resumes only on the same inputs and
options; a changed input is named.
"""

from __future__ import annotations

import json
import os
import re
import shutil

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
)
"""Everything a fit writes into its output folder (besides ``.partial/``)."""
_DEBRIS = re.compile(r"(\.tmp\d+\.[A-Za-z0-9]+|\.tmp\.npz|\.tmp)$")


class InputChanged(PipelineError):
    """An input differs from the one an interrupted run started on."""


def state_path(out: str) -> str:
    return os.path.join(out, PARTIAL, STATE)


def read_state(out: str) -> dict | None:
    try:
        with open(state_path(out)) as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("schema") == STATE_SCHEMA else None


def clean_debris(out: str) -> list[str]:
    """Remove temporary files a killed run left (``*.tmpPID.exr``, ``*.tmp.npz``, ``*.tmp``) in
    the output folder, its previews and its partial state; returns their paths."""
    gone = []
    for d in (out, os.path.join(out, "previews"), os.path.join(out, PARTIAL), tiles_dir(out)):
        if not os.path.isdir(d):
            continue
        for name in os.listdir(d):
            p = os.path.join(d, name)
            if _DEBRIS.search(name) and os.path.isfile(p):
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


def prepare_out(
    out: str, dataset_root: str, inputs: dict[str, str], settings: dict, force: bool
) -> dict | None:
    """Check the output folder; returns the saved state of a resumable run or None.

    Refuses: a folder inside (or equal to) the dataset; a finished fit, another run's partial
    state, changed inputs or foreign files without `force` (which removes what an earlier fit
    wrote there, and nothing else).
    """
    o = os.path.realpath(out)
    d = os.path.realpath(dataset_root)
    if os.path.commonpath([o, d]) == d:
        raise PipelineError(
            f"{out}: the output folder is inside the dataset {dataset_root}; silkjax never "
            "writes into a dataset, choose a folder outside it"
        )
    if not os.path.exists(out):
        return None
    if not os.path.isdir(out):
        raise PipelineError(f"{out}: exists and is not a folder")
    if force:
        remove_outputs(out)
        return None
    state = read_state(out)
    if os.path.isfile(os.path.join(out, "summary.json")):
        # a finished fit (a kill between its summary and the removal of .partial leaves both)
        shutil.rmtree(os.path.join(out, PARTIAL), ignore_errors=True)
        clean_debris(out)
        raise PipelineError(
            f"{out}: holds a finished fit; pass --force to overwrite it or choose another folder"
        )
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
