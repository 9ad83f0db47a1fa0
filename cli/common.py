"""What every `silkjax` command shares: the user-facing error and argument types.

Nothing here imports JAX: ``silkjax --help`` stays instant.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import threading
import time


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 1."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, after the command has said what was kept and how to go on (main adds no line)."""


def floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def nonneg_float(text: str) -> float:
    """A finite number >= 0 (ridge strengths, noise levels)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def nonneg_floats(text: str) -> list[float]:
    """Comma-separated finite numbers >= 0."""
    v = floats(text)
    if not v or not all(math.isfinite(x) and x >= 0 for x in v):
        raise argparse.ArgumentTypeError(
            f"expected comma-separated finite numbers >= 0, got {text!r}"
        )
    return v


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return v


@contextlib.contextmanager
def busy(desc: str, *, stream=None):
    """Show that a long single call is running: a line with the elapsed time, updated twice a
    second on a terminal (one line at the start and one at the end otherwise)."""
    stream = stream or sys.stderr
    tty = hasattr(stream, "isatty") and stream.isatty()
    t0 = time.perf_counter()
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(0.5):
            stream.write(f"\r{desc} … {time.perf_counter() - t0:.0f} s")
            stream.flush()

    th = threading.Thread(target=tick, daemon=True) if tty else None
    if th:
        th.start()
    else:
        print(f"{desc} …", file=stream, flush=True)
    ok = False
    try:
        yield
        ok = True
    finally:
        stop.set()
        if th:
            th.join()
        end = "done" if ok else "stopped"
        msg = f"{desc}: {end} in {time.perf_counter() - t0:.1f} s"
        print(("\r\x1b[K" if tty else "") + msg, file=stream, flush=True)


def band_list(text: str) -> list[str]:
    b = [x.strip() for x in text.split(",") if x.strip()]
    if not b:
        raise argparse.ArgumentTypeError("expected comma-separated band names, e.g. open.R,open.G")
    return b


def _existing_folder(path: str) -> str:
    """The folder a new file or folder at `path` is created in: `path` itself when it is a
    folder, else its nearest existing ancestor (``os.makedirs`` creates the missing ones)."""
    p = os.path.abspath(path)
    if os.path.isdir(p):
        return p
    p = os.path.dirname(p)
    while not os.path.exists(p):
        p = os.path.dirname(p)
    return p


def _can_write(folder: str) -> bool:
    return os.access(folder, os.W_OK | os.X_OK)


def check_writable(path: str) -> None:
    """Refuse an output path whose folder this user cannot write into, before any work (the
    write would otherwise fail at the end with an ``OSError``)."""
    folder = _existing_folder(path)
    if not os.path.isdir(folder):
        raise CLIError(f"{path}: {folder} is a file, not a folder")
    if not _can_write(folder):
        raise CLIError(
            f"{path}: no permission to write in {folder}; choose a folder you can write to"
        )


def check_out(path: str, force: bool) -> None:
    """An output file: not a folder, new unless --force, in an existing folder this user can
    write into."""
    if os.path.isdir(path):
        raise CLIError(f"{path}: is a folder; expected the name of a file to write")
    if os.path.exists(path) and not force:
        raise CLIError(f"{path}: already exists; pass --force to overwrite it")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise CLIError(f"{path}: folder {parent} does not exist")
    check_writable(path)


def check_out_dir(path: str, force: bool) -> None:
    """An output folder must be new or empty unless --force: a run never mixes its files with
    another run's. It must not be a file, and this user must be able to write there."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise CLIError(f"{path}: is a file; expected a folder to write into")
    if os.path.exists(path) and os.listdir(path) and not force:
        raise CLIError(
            f"{path}: folder exists and is not empty; pass --force or choose another folder"
        )
    check_writable(path)


def direction_arg(text: str) -> tuple[float, float]:
    v = floats(text)
    if len(v) != 2 or not 0 <= v[0] <= 90:
        raise argparse.ArgumentTypeError(
            f"expected theta,phi in degrees (theta from the normal, 0..90), got {text!r}"
        )
    return (v[0], v[1])


def size_arg(text: str) -> tuple[int, int]:
    try:
        parts = [int(x) for x in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 16 or max(parts) > 16384:
        raise argparse.ArgumentTypeError(
            f"expected a size N or WxH between 16 and 16384 pixels, got {text!r}"
        )
    return (parts[1], parts[0])  # (height, width)


def pair_arg(text: str) -> tuple[float, float]:
    v = floats(text)
    if len(v) != 2:
        raise argparse.ArgumentTypeError(f"expected two numbers dy,dx, got {text!r}")
    return (v[0], v[1])
