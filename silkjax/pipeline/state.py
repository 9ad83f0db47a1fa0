"""The output folder of a fit: its resumable state in ``.partial/`` and atomic writes."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np

from silkjax.pipeline.errors import PipelineError

PARTIAL = ".partial"
STATE = "run.json"


def state_path(out: str) -> str:
    return os.path.join(out, PARTIAL, STATE)


def prepare_out(
    out: str, dataset_root: str, fingerprint: str, settings: dict, force: bool
) -> dict | None:
    """Check the output folder; returns the saved state of a resumable run or None.

    Refuses: a folder inside (or equal to) the dataset; a finished fit, another run's partial
    state or foreign files without `force`.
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
    state = None
    sp = state_path(out)
    if os.path.isfile(sp):
        try:
            with open(sp) as f:
                state = json.load(f)
        except (OSError, json.JSONDecodeError):
            state = None
    if force:
        shutil.rmtree(os.path.join(out, PARTIAL), ignore_errors=True)
        return None
    if os.path.isfile(os.path.join(out, "summary.json")):
        raise PipelineError(
            f"{out}: holds a finished fit; pass --force to overwrite it or choose another folder"
        )
    if state is not None:
        if state.get("fingerprint") == fingerprint and state.get("settings") == settings:
            return state
        raise PipelineError(
            f"{out}: holds an unfinished fit of another dataset or with other options; run "
            "that command again to resume it, or pass --force to start over"
        )
    if os.listdir(out):
        raise PipelineError(
            f"{out}: folder exists and is not empty; pass --force or choose another folder"
        )
    return None


def atomic_json(path: str, doc: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_npz(path: str, **arrays) -> None:
    tmp = path + ".tmp.npz"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
