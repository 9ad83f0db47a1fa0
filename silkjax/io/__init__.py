"""The I/O edge of silkjax: readers and writers for spectra, chart responses, images and
calibrations. Kernels never import this package; the CLI and users' scripts do.

Every reader validates what it reads and raises :class:`DataError` naming the file, the line or
column and what was expected.
"""

from __future__ import annotations

from silkjax.io.errors import DataError

__all__ = ["DataError"]
