"""An exclusive hold on a folder for one long job (a fit, a capture) writing into it."""

from __future__ import annotations

import os


def lock_folder(path: str | os.PathLike) -> int | None:
    """An exclusive, non-blocking ``flock`` on the folder `path` itself: no file is added to it,
    and the system drops the lock when the process ends, however it ends. Returns the
    descriptor that holds it (close it to release), or None where there is no lock to take
    (no flock on this system or file system, a folder that cannot be opened for reading).

    **Raises:** :class:`BlockingIOError` while another process holds it (callers say which job).
    """
    try:
        import fcntl
    except ImportError:  # Windows
        return None
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise
    except OSError:  # a file system without flock (ENOLCK, EOPNOTSUPP)
        os.close(fd)
        return None
    return fd
