"""Row-wise reading of large ``.npy`` arrays without memory-mapping them.

A NumPy memmap keeps every page it has read resident (and counted in the process's RSS) until
the kernel reclaims it; a fit over a 4096×4096×32×6 capture would grow to the whole file.
:class:`NpyRows` reads only the rows asked for, with ``os.pread``, so a chunked consumer such as
:func:`silkjax.fit.fit_torrance_sparrow` holds one chunk at a time.
"""

from __future__ import annotations

import os

import numpy as np

from silkjax.io.errors import DataError

__all__ = ["NpyRows"]


class NpyRows:
    """Read-only, slice-able view of the rows (first axis) of an ``.npy`` file.

    ``NpyRows(path)[lo:hi]`` returns a NumPy array of rows ``lo … hi−1``; `shape`, `dtype` and
    `ndim` are those of the stored array. C-ordered arrays only.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        try:
            with open(self.path, "rb") as f:
                major, _ = np.lib.format.read_magic(f)
                read = (
                    np.lib.format.read_array_header_1_0
                    if major == 1
                    else np.lib.format.read_array_header_2_0
                )
                shape, fortran, dtype = read(f)
                self._offset = f.tell()
        except (OSError, ValueError) as e:
            raise DataError(self.path, f"not a readable .npy file ({e})") from None
        if fortran:
            raise DataError(
                self.path, "Fortran-ordered arrays are not supported; save it C-ordered"
            )
        if np.dtype(dtype).hasobject:
            raise DataError(self.path, f"holds Python objects (dtype {dtype}); expected numbers")
        if len(shape) == 0:
            raise DataError(self.path, "holds a single value; expected an array of rows")
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        self.ndim = len(self.shape)
        self._row = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        self._fd = os.open(self.path, os.O_RDONLY)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key: slice) -> np.ndarray:
        if not isinstance(key, slice) or key.step not in (None, 1):
            raise TypeError("NpyRows supports contiguous row slices only, e.g. rows[lo:hi]")
        lo, hi, _ = key.indices(self.shape[0])
        hi = max(hi, lo)
        n = (hi - lo) * self._row
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        while got < n:
            k = os.preadv(self._fd, [view[got:]], self._offset + lo * self._row + got)
            if k <= 0:
                raise DataError(self.path, f"file ends before row {hi}")
            got += k
        return np.frombuffer(buf, self.dtype).reshape((hi - lo,) + self.shape[1:])

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self):  # pragma: no cover - interpreter shutdown order
        try:
            self.close()
        except Exception:
            pass
