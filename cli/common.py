"""What every `silkjax` command shares: the user-facing error and argument types.

Nothing here imports JAX: ``silkjax --help`` stays instant.
"""

from __future__ import annotations

import argparse
import os


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 1."""


def floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def band_list(text: str) -> list[str]:
    b = [x.strip() for x in text.split(",") if x.strip()]
    if not b:
        raise argparse.ArgumentTypeError("expected comma-separated band names, e.g. open.R,open.G")
    return b


def check_out(path: str, force: bool) -> None:
    if os.path.exists(path) and not force:
        raise CLIError(f"{path}: already exists; pass --force to overwrite it")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise CLIError(f"{path}: folder {parent} does not exist")


def check_out_dir(path: str, force: bool) -> None:
    """An output folder must be new or empty unless --force: a run never mixes its files with
    another run's."""
    if os.path.exists(path) and os.listdir(path) and not force:
        raise CLIError(
            f"{path}: folder exists and is not empty; pass --force or choose another folder"
        )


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
