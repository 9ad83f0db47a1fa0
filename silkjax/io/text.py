"""Reading users' text files: one decoding rule for every reader.

Every text input (spectra and responses CSV, CGATS, capture manifests, ``frames.csv``, light
files, listings) goes through :func:`read_text`: UTF-8, a leading byte-order mark (which
spreadsheet programs write) removed, and undecodable bytes reported as one line naming the file,
the line and the column, instead of a bare codec message.
"""

from __future__ import annotations

import os

from silkjax.io.errors import DataError

__all__ = ["read_text", "decode_text"]

_BOM = "\ufeff"


def decode_text(data: bytes, path: str | os.PathLike, what: str = "text file") -> str:
    """Decode `data` (the bytes of `path`) as UTF-8 without a byte-order mark.

    **Raises:** :class:`DataError` ``"PATH:LINE: <what> is not UTF-8 text (byte 0xNN at column
    C) …"`` naming the first undecodable byte.
    """
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):  # a UTF-16 byte-order mark
        raise DataError(
            path,
            f"{what} is UTF-16 text (a spreadsheet's 'Unicode text'); save it as UTF-8 (e.g. "
            "'CSV UTF-8' in a spreadsheet program)",
            line=1,
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise DataError(
            path,
            f"{what} is not UTF-8 text (byte 0x{data[e.start]:02x} at column {col}); save it "
            "as UTF-8 (e.g. 'CSV UTF-8' in a spreadsheet program)",
            line=line,
        ) from None
    return text[1:] if text.startswith(_BOM) else text


def read_text(path: str | os.PathLike, what: str = "text file") -> str:
    """Read the whole of `path` as UTF-8 text, without a leading byte-order mark.

    **Arguments:** `path`; `what`, how to call the file in messages (``"spectra CSV"``).

    **Returns:** the text, with universal newlines (``\\r\\n`` and ``\\r`` become ``\\n``).

    **Raises:** :class:`DataError` naming the file when it cannot be read, and the line and column
    of the first byte that is not UTF-8.
    """
    p = os.fspath(path)
    try:
        with open(p, "rb") as f:
            data = f.read()
    except IsADirectoryError:
        raise DataError(p, f"is a folder, expected a {what}") from None
    except OSError as e:
        raise DataError(p, f"cannot read: {e.strerror}") from None
    text = decode_text(data, p, what)
    return text.replace("\r\n", "\n").replace("\r", "\n")
