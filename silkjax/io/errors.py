"""The one exception the readers raise."""

from __future__ import annotations

import os


class DataError(ValueError):
    """Bad input data: the message names the file (and line/column/field) and what was expected."""

    def __init__(self, path: str | os.PathLike | None, message: str, *, line: int | None = None):
        where = "" if path is None else f"{os.fspath(path)}"
        if line is not None:
            where += f":{line}"
        self.path = None if path is None else os.fspath(path)
        self.line = line
        self.detail = message
        super().__init__(f"{where}: {message}" if where else message)


def refuse_overwrite(path: str, force: bool) -> None:
    """Raise ``FileExistsError`` if `path` exists and `force` is false: outputs never silently
    replace a user's file."""
    if os.path.exists(path) and not force:
        raise FileExistsError(f"{path}: exists; pass force=True (--force) to overwrite it")
