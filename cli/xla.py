"""JAX settings the edges (the CLI, the benchmarks, the test suite) apply before JAX is imported.

The library never sets them: a user importing silkjax keeps their own JAX/XLA configuration.

XLA flags: none any more. Earlier kernels needed ``--xla_cpu_experimental_ynn_fusion_type=``
(their per-pixel sums over ``(P, J, B)`` arrays ran 5-12x slower through XLA:CPU's YNNPACK
reduce); the kernels are now laid out so that XLA's default pipeline is as fast
(benchmarks/README.md, "default XLA flags" beside "best flags"), so nothing is set.

Persistent compilation cache: compiled programs are kept in the user's cache folder
(``$XDG_CACHE_HOME/silkjax/jax``, default ``~/.cache/silkjax/jax``), so a second ``silkjax``
run, benchmark or test session does not recompile. It is set through JAX's own environment
variables (``JAX_COMPILATION_CACHE_DIR``), which keeps ``silkjax --help`` free of a JAX import.
A folder the user already chose is kept; ``SILKJAX_JAX_CACHE=0`` turns the cache off.

BLAS threads: ``OPENBLAS_NUM_THREADS=1`` unless the user set it. JAX:CPU runs its small LAPACK
calls (the SVDs of the spectral calibration's leave-one-out) through SciPy's OpenBLAS, whose
threads spin against XLA's own thread pool: measured on the loaded 2-core machine, one
190×61 SVD took 0.2-2 s with OpenBLAS threads and 0.7 ms without, the 190 leave-one-out SVDs
65-133 s against 0.7 s (benchmarks/README.md). XLA's matmuls do not use OpenBLAS.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def cache_dir() -> Path:
    """The persistent compilation cache folder the edges use."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "silkjax" / "jax"


def tune_xla() -> bool:
    """Enable JAX's persistent compilation cache in :func:`cache_dir` (unless the user set
    ``JAX_COMPILATION_CACHE_DIR`` or ``SILKJAX_JAX_CACHE=0``) and one OpenBLAS thread (unless
    ``OPENBLAS_NUM_THREADS`` is set). Sets no XLA flags. Returns False (and changes nothing)
    when JAX was already imported, since these are read once."""
    if "jax" in sys.modules:
        return False
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if os.environ.get("SILKJAX_JAX_CACHE") == "0":
        return True
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        d = cache_dir()
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError:
            return False  # read-only home: run without the cache
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(d)
    # cache every program that took at least half a second to compile (JAX's default: 1 s)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    return True
