"""How many threads a kernel's host-side work may use (shared by the native fit kernel and
photometric stereo's pixel groups): a positive integer from an environment variable, else the
CPUs this process may run on."""

from __future__ import annotations

import os


def usable_cpus() -> int:
    """The CPUs this process may run on (``os.sched_getaffinity``; ``os.cpu_count()`` where
    that is not available), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def env_threads(name: str) -> int | None:
    """The positive integer in environment variable `name`, or ``None`` where it is unset or
    empty. Raises `ValueError` naming the variable for anything else."""
    env = os.environ.get(name)
    if not env:
        return None
    try:
        n = int(env)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{name} must be a positive integer, got {env!r}")
    return n
