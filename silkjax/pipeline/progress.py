"""Progress reporting through a callback: the library never prints or draws bars itself."""

from __future__ import annotations

from collections.abc import Callable

ProgressFn = Callable[[str, int, int, str], None]
"""``progress(stage, done, total, unit)``: called when a stage starts (``done = 0``), as it
advances and when it ends (``done = total``). `unit` is ``"frame"``, ``"px"``, ``"tile"`` …"""


class _Bar:
    def __init__(self, fn: ProgressFn | None, stage: str, total: int, unit: str):
        self.fn, self.stage, self.total, self.unit = fn, stage, total, unit
        self.done = 0

    def update(self, n: int = 1) -> None:
        self.done += n
        if self.fn is not None:
            self.fn(self.stage, self.done, self.total, self.unit)

    def __enter__(self) -> _Bar:
        if self.fn is not None:
            self.fn(self.stage, 0, self.total, self.unit)
        return self

    def __exit__(self, *exc) -> None:
        return None


class StageProgress:
    """Wraps a :data:`ProgressFn` (or ``None``: silent) as per-stage bars for the stages."""

    def __init__(self, fn: ProgressFn | None = None):
        self.fn = fn

    def bar(self, total: int, stage: str, unit: str = "it") -> _Bar:
        return _Bar(self.fn, stage, total, unit)
