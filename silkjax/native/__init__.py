"""Optional native kernel (C++ through the XLA FFI) for the paper's per-pixel Torrance–Sparrow fit.

``fit_torrance_sparrow(..., method="native")`` runs the same algorithm as the default
``method="batched"`` (variable-projection start on the roughness grid with its parabola
refinement, Levenberg–Marquardt on the log-parameters with the arrow-shaped normal equations,
the same stopping rule, result codes and standard errors), but per pixel in C++: one pass over
the J configurations per model evaluation, the pixels spread over the CPU cores by threads.
The per-pixel geometry and weights (:func:`silkjax.fit.prepare`'s masks: saturated,
non-finite, back-facing, grazing) are computed in the same pass; the result assembly (standard
errors, codes) is the JAX path's. :func:`silkjax.fit.fit_torrance_sparrow` calls the kernel
directly on its NumPy inputs (:func:`fit_arrays`, a plain C entry through ``ctypes``: no XLA
dispatch, no per-chunk copies, the assembly done per pixel in C++ into the result arrays);
:func:`silkjax.fit.fit_chunk` (jit, vmap, a user's own pipeline) calls it through the XLA FFI
(:func:`fit_raw`). Both run the same compiled per-pixel fit, with subnormals flushed to zero as
in XLA's threads: the same steps and codes, floats to an ulp or two. Supported:
``specular="shared"`` (any number of bands), a fixed refractive index (scalar or per pixel),
the ``"gaussian"``, ``"beckmann"`` and ``"ggx"`` distributions, float32 and float64, CPU only. Anything else raises a ``ValueError``
naming the option; the JAX path stays the default and the reference.

Build: the C++ source ``ts_fit.cc`` ships with the package and is compiled on first use with
the system C++ compiler (``$CXX``, else ``c++``/``g++``/``clang++`` on ``PATH``; headers from
``jax.ffi.include_dir()``) into ``$XDG_CACHE_HOME/silkjax/native/<key>/`` (default
``~/.cache/silkjax/native``), where ``<key>`` hashes the source, the flags, the compiler, the
jaxlib version and the CPU (the build uses ``-march=native``). The library is written to a
temporary name, flushed to disk and renamed to a name carrying the SHA-256 digest of its bytes
(``silkjax_ts_fit.<digest>.so``), so concurrent first uses are safe, and a cached library is
loaded only while its bytes still match that digest: a damaged one (truncated by a crash or a
full disk, a partial copy of the cache), which ``dlopen`` could turn into a SIGBUS that kills
the process, is removed and built anew. ``SILKJAX_NATIVE_CACHE=0``
builds into a temporary folder each process instead; ``SILKJAX_NATIVE_CXXFLAGS`` adds compiler
flags. Threads per call: the CPUs this process
may run on (``os.sched_getaffinity``), or ``SILKJAX_NATIVE_THREADS`` (read by every
``fit_torrance_sparrow`` call; under jit, when a fit is traced, i.e. once per compiled shape).
The threads take blocks of 64 pixels from a shared counter as they go (dynamic scheduling: a
thread slowed by other load takes fewer).

:func:`available` says whether the kernel could be built and loaded; when it could not,
``method="native"`` raises :class:`NativeUnavailableError` with the reason (no compiler: how
to install one).

A second kernel, ``ps_robust.cc`` (its own library and cache key, built the same way on first
use, with ``-ffp-contract=fast`` added), runs ``photometric.normals(method="robust",
kernel="native")``: :func:`ps_robust_arrays` on host arrays through ``ctypes``;
:func:`ps_available`, :func:`ps_require` and :func:`ps_needs_build` are its
:func:`available`, :func:`require` and :func:`needs_build` (which stay those of the fit).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

__all__ = [
    "available",
    "require",
    "NativeUnavailableError",
    "fit_raw",
    "fit_arrays",
    "threads",
    "SOURCE",
    "ps_available",
    "ps_require",
    "ps_needs_build",
    "ps_robust_arrays",
    "PS_SOURCE",
]

SOURCE = Path(__file__).with_name("ts_fit.cc")
"""The kernel's C++ source (shipped as package data)."""

FLAGS = (
    "-O3",
    "-march=native",
    "-std=c++17",
    "-fPIC",
    "-shared",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-fopenmp-simd",
    "-pthread",
)
"""Compiler flags. No ``-ffast-math``: the kernel's accept/reject and step checks rely on NaN
and inf keeping their meaning; ``-fopenmp-simd`` lets the marked reductions vectorise."""


def _flags() -> list[str]:
    """:data:`FLAGS` plus ``SILKJAX_NATIVE_CXXFLAGS`` (extra flags, e.g. ``-march=x86-64-v3``
    for a cache folder shared by different CPUs)."""
    return [*FLAGS, *shlex.split(os.environ.get("SILKJAX_NATIVE_CXXFLAGS", ""))]


DISTRIBUTION_CODES = {"gaussian": 0, "beckmann": 1, "ggx": 2}
_TARGETS = {
    np.dtype(np.float32): "silkjax_ts_fit_raw_f32",
    np.dtype(np.float64): "silkjax_ts_fit_raw_f64",
}


_NP_OUTPUTS = (
    "diffuse",
    "specular",
    "roughness",
    "refractive_index",
    "diffuse_std",
    "specular_std",
    "roughness_std",
    "rms",
    "converged",
    "num_steps",
    "num_used",
    "result",
)
"""The :class:`silkjax.fit.FitResult` fields the direct entry writes (in ``NpCall`` order);
``refractive_index_std`` is all zeros (the index is fixed)."""


class NativeUnavailableError(RuntimeError):
    """The native kernel could not be built or loaded (the message says why)."""


def cache_dir() -> Path:
    """Folder of the built kernels: ``$XDG_CACHE_HOME/silkjax/native`` (default
    ``~/.cache/silkjax/native``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "silkjax" / "native"


def compiler() -> list[str] | None:
    """The C++ compiler command: ``$CXX`` (may hold arguments), else the first of ``c++``,
    ``g++``, ``clang++`` on ``PATH``; None if there is none."""
    cxx = os.environ.get("CXX")
    if cxx:
        cmd = shlex.split(cxx)
        return cmd if cmd and shutil.which(cmd[0]) else None
    for name in ("c++", "g++", "clang++"):
        path = shutil.which(name)
        if path:
            return [path]
    return None


def threads() -> int:
    """Threads the kernel uses per call: ``SILKJAX_NATIVE_THREADS`` if set (>= 1), else the
    number of CPUs this process may run on."""
    from silkjax._cpus import env_threads, usable_cpus

    n = env_threads("SILKJAX_NATIVE_THREADS")
    return usable_cpus() if n is None else n


def _cpu_fingerprint() -> str:
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    flags = line
                    break
    except OSError:
        pass
    return platform.machine() + "|" + platform.processor() + "|" + flags


def _build_key(cxx: list[str], include: str, source: Path = SOURCE, extra: tuple = ()) -> str:
    """Cache key of a build of `source` (the fit's by default) with :func:`_flags` plus `extra`."""
    import jaxlib

    try:
        version = subprocess.run(
            [*cxx, "--version"], capture_output=True, text=True, timeout=60
        ).stdout.splitlines()[:1]
    except (OSError, subprocess.SubprocessError):
        version = []
    h = hashlib.sha256()
    flags = _flags() + list(extra)
    for part in (
        source.read_bytes(),
        repr((cxx, flags, version, include)).encode(),
        jaxlib.__version__.encode(),
        _cpu_fingerprint().encode(),
    ):
        h.update(part)
        h.update(b"\0")
    return h.hexdigest()[:20]


LIBRARY = "silkjax_ts_fit.so"
"""File name of the built kernel (in the cache, with its digest inserted: :func:`_named`)."""

DIGEST_HEX = 16
"""Hex digits of the SHA-256 digest a cached build carries in its file name."""


def _named(library: str, digest: str) -> str:
    """The file name of a build of `library` whose bytes hash to `digest`:
    ``silkjax_ts_fit.<digest>.so``."""
    stem, ext = os.path.splitext(library)
    return f"{stem}.{digest}{ext}"


def _file_digest(path: Path) -> str:
    """The first :data:`DIGEST_HEX` hex digits of the SHA-256 of the file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:DIGEST_HEX]


def _verified(folder: Path, library: str) -> Path | None:
    """A build of `library` in `folder` whose bytes still hash to the digest in its name, or
    None. A damaged one (truncated by a crash or a full disk, a partial copy of the cache: its
    ``dlopen`` could kill the process with SIGBUS) is removed and not used; a file without a
    digest in its name (an older silkjax's) is not used either."""
    stem, ext = os.path.splitext(library)
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return None
    for name in names:
        digest = name[len(stem) + 1 : len(name) - len(ext)]
        if not (
            name == _named(library, digest)
            and len(digest) == DIGEST_HEX
            and all(ch in "0123456789abcdef" for ch in digest)
        ):
            continue
        path = folder / name
        try:
            if _file_digest(path) == digest:
                return path
            path.unlink()  # damaged: build anew
        except OSError:
            pass
    return None


def _cache_folder(cxx: list[str], include: str, source: Path = SOURCE, extra: tuple = ()) -> Path:
    """Where the builds of `source` for this compiler, flags, jaxlib and CPU are cached."""
    return cache_dir() / _build_key(cxx, include, source, extra)


def _build(
    cxx: list[str],
    include: str,
    out: Path,
    source: Path = SOURCE,
    extra: tuple = (),
    what: str = "the kernel",
) -> Path:
    """Compile `source` (the fit's kernel by default) into the folder of ``out`` (a temporary
    name, flushed to disk, then renamed to ``out``'s name with the digest of its bytes,
    :func:`_named`); returns the library's path."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        cmd = [*cxx, *_flags(), *extra, "-I", include, str(source), "-o", tmp]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            log = out.with_suffix(".log")
            log.write_text(" ".join(cmd) + "\n" + proc.stdout + proc.stderr)
            lines = [ln for ln in proc.stderr.splitlines() if "error" in ln] or (
                proc.stderr.strip().splitlines() or ["(no output)"]
            )
            raise NativeUnavailableError(
                f"silkjax.native: building {what} with {cxx[0]} failed: {lines[0].strip()} "
                f"(full log: {log})"
            )
        with open(tmp, "rb") as f:  # on disk before the name that says it is complete
            os.fsync(f.fileno())
        final = out.parent / _named(out.name, _file_digest(Path(tmp)))
        os.replace(tmp, final)
        return final
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _library(
    cxx: list[str],
    include: str,
    source: Path = SOURCE,
    library: str = LIBRARY,
    extra: tuple = (),
    what: str = "the kernel",
) -> Path:
    """The built library of `source`: a cached build whose bytes match its digest
    (:func:`_verified`), else built now (into the cache, or a temporary folder with
    ``SILKJAX_NATIVE_CACHE=0`` or a read-only cache)."""
    if os.environ.get("SILKJAX_NATIVE_CACHE") == "0":
        tmp = Path(tempfile.mkdtemp(prefix="silkjax-native-")) / library
        return _build(cxx, include, tmp, source, extra, what)
    folder = _cache_folder(cxx, include, source, extra)
    found = _verified(folder, library)
    if found is not None:
        return found
    try:
        return _build(cxx, include, folder / library, source, extra, what)
    except OSError as e:  # read-only cache: build in a temporary folder
        tmp = Path(tempfile.mkdtemp(prefix="silkjax-native-")) / library
        try:
            return _build(cxx, include, tmp, source, extra, what)
        except OSError:
            raise e from None


def _no_compiler(what: str) -> str:
    cxx = os.environ.get("CXX")
    where = f"CXX={cxx!r} is not a command on PATH; set CXX to a C++ compiler" if cxx else "set CXX"
    return (
        f"silkjax.native: no C++ compiler found ({where}, or install one: "
        "`apt-get install g++` on Debian/Ubuntu, `xcode-select --install` on macOS); "
        f"{what} compiles its kernel with it on first use"
    )


class _NpCall(ctypes.Structure):
    """ts_fit.cc's ``NpCall`` (every field 8 bytes, in this order)."""

    _fields_ = [
        *((f, ctypes.c_int64) for f in ("P", "J", "B", "G", "t_f64", "in_f64", "wmode")),
        *((f, ctypes.c_int64) for f in ("distribution", "max_steps", "threads")),
        *((f, ctypes.c_int64) for f in ("l_per_pixel", "v_per_pixel", "s_n")),
        ("xtol", ctypes.c_double),
        ("ftol", ctypes.c_double),
        *((f, ctypes.c_void_p) for f in ("y", "w", "L", "V", "N", "n", "sat", "graz", "grid")),
        *((f, ctypes.c_void_p) for f in _NP_OUTPUTS),
        ("bad_normal", ctypes.c_int64),
    ]


_LIB: dict = {}
"""The loaded library's direct entry (``fit_np``), set by :func:`_load`."""


@functools.lru_cache(maxsize=1)
def _load() -> str:
    """Build (once per machine), load and register the kernel; returns "" on success or the
    reason it is unavailable."""
    try:
        import jax

        cxx = compiler()
        if cxx is None:
            return _no_compiler("method='native'")
        include = jax.ffi.include_dir()
        lib_path = _library(cxx, include)
        lib = ctypes.CDLL(str(lib_path))
        fit_np = lib.silkjax_ts_fit_np
        fit_np.argtypes = [ctypes.POINTER(_NpCall)]
        fit_np.restype = ctypes.c_int64
        _LIB["fit_np"] = fit_np
        for dt, name in _TARGETS.items():
            fn = getattr(lib, "SilkjaxTsFitRaw" + ("F32" if dt == np.float32 else "F64"))
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(fn), platform="cpu")
        return ""
    except NativeUnavailableError as e:
        return str(e)
    except (OSError, subprocess.SubprocessError, AttributeError) as e:
        return f"silkjax.native: the kernel could not be built or loaded: {e}"


def _needs_build(load, source: Path, library: str, extra: tuple = ()) -> bool:
    """Whether loading `source` through `load` (an ``lru_cache``'d loader) would compile it
    now: see :func:`needs_build`."""
    cxx = compiler()
    if load.cache_info().currsize or cxx is None:
        return False
    if os.environ.get("SILKJAX_NATIVE_CACHE") == "0":
        return True
    import jax

    return _verified(_cache_folder(cxx, jax.ffi.include_dir(), source, extra), library) is None


def needs_build() -> bool:
    """True when :func:`require` would compile the kernel now (a C++ compiler is there, the
    kernel is not loaded and no cached build matches this source, compiler, jaxlib and CPU):
    for a caller that wants to say so before the pause."""
    return _needs_build(_load, SOURCE, LIBRARY)


def available() -> bool:
    """True when the native kernel is built (or could be built now) and loaded."""
    return _load() == ""


def require() -> None:
    """Build/load the kernel or raise :class:`NativeUnavailableError` saying why."""
    reason = _load()
    if reason:
        raise NativeUnavailableError(reason)


def check_options(distribution: str, specular: str, fit_refractive_index: bool) -> None:
    """Raise a ``ValueError`` naming the first option the native kernel does not support."""
    where = "fit_torrance_sparrow(method='native')"
    if distribution not in DISTRIBUTION_CODES:
        raise ValueError(
            f"{where}: `distribution` {distribution!r} is not supported (use one of "
            f"{tuple(DISTRIBUTION_CODES)}, or method='batched')"
        )
    if specular != "shared":
        raise ValueError(
            f"{where}: `specular`={specular!r} is not supported (only 'shared'; use "
            "method='batched' for a per-band beta)"
        )
    if fit_refractive_index:
        raise ValueError(
            f"{where}: `fit_refractive_index=True` is not supported (the index is fixed; use "
            "method='batched' to fit it)"
        )


def fit_raw(y, lights, views, normals, weights, refractive_index, saturation, grazing, options):
    """The native kernel on one chunk of raw inputs, as :func:`silkjax.fit.fit_chunk` takes
    them: :func:`silkjax.fit.prepare` (weights, masks, geometry), start, LM and the covariance
    diagonal, per pixel in C++.

    **Arguments:** `y` ``(P, J, B)``; `lights`, `views` ``(J, 3)`` or ``(P, J, 3)``; `normals`
    ``(P, 3)``; `weights` None, ``(P, J)`` or ``(P, J, B)``; `refractive_index`, `saturation`,
    `grazing` scalars or ``(P,)``; `options` a :class:`silkjax.fit.FitOptions` (its grid set).

    **Returns:** ``(x, var, cost, steps, done, used, sum_w)``: log-parameters ``(P, B + 2)``
    (d_1..d_B, β, μ), the diagonal of ``(JᵀJ)⁻¹`` in log-parameters (``finfo.max`` where
    singular), the weighted cost ``(P,)``, LM steps ``(P,)`` int32, converged-or-not-fitted
    ``(P,)`` bool, usable observations ``(P,)`` int32 and the sum of the weights ``(P,)``.
    """
    import jax
    import jax.numpy as jnp

    require()
    check_options(options.distribution, options.specular, options.fit_refractive_index)
    y = jnp.asarray(y)
    dt = np.dtype(y.dtype)
    if dt not in _TARGETS:
        raise ValueError(f"silkjax.native: dtype must be float32 or float64, got {dt}")
    P, J, B = y.shape
    k = B + 2
    per_pixel = lambda a: jnp.broadcast_to(jnp.asarray(a, dt), (P,))
    if weights is None:
        wmode, w = 0, jnp.zeros((1,), dt)
    else:
        w = jnp.asarray(weights, dt)
        wmode = 1 if w.ndim == 2 else 2
    out = (
        jax.ShapeDtypeStruct((P, k), dt),
        jax.ShapeDtypeStruct((P, k), dt),
        jax.ShapeDtypeStruct((P,), dt),
        jax.ShapeDtypeStruct((P,), jnp.int32),
        jax.ShapeDtypeStruct((P,), jnp.int32),
        jax.ShapeDtypeStruct((P,), jnp.int32),
        jax.ShapeDtypeStruct((P,), dt),
    )
    call = jax.ffi.ffi_call(_TARGETS[dt], out, vmap_method="broadcast_all")
    x, var, cost, steps, conv, used, sum_w = call(
        y,
        w,
        jnp.asarray(lights, dt),
        jnp.asarray(views, dt),
        jnp.asarray(normals, dt),
        per_pixel(refractive_index),
        per_pixel(saturation),
        per_pixel(grazing),
        jnp.asarray(sorted(options.roughness_grid), dt),
        wmode=np.int64(wmode),
        distribution=np.int64(DISTRIBUTION_CODES[options.distribution]),
        max_steps=np.int64(options.max_steps),
        xtol=np.float64(options.xtol),
        ftol=np.float64(options.ftol),
        threads=np.int64(threads()),
    )
    return x, var, cost, steps, conv != 0, used, sum_w


def _rows(a, lo: int, hi: int, dtype=None) -> np.ndarray:
    """Rows ``lo:hi`` of `a` (any array-like that slices) as a C-contiguous NumPy array: a view
    where `a` already is one (float32 or float64 kept as they are unless `dtype` is given),
    else a copy of those rows only."""
    part = np.asarray(a[lo:hi])
    if dtype is not None:
        return np.ascontiguousarray(part, dtype)
    if part.dtype not in (np.float32, np.float64):
        part = part.astype(np.float32)
    return np.ascontiguousarray(part)


def _in_place(a, dtypes) -> bool:
    """Whether the kernel reads `a` as it is: an in-memory (not memory-mapped) C-contiguous
    NumPy array of one of `dtypes`."""
    return (
        isinstance(a, np.ndarray)
        and not isinstance(a, np.memmap)
        and a.flags.c_contiguous
        and a.dtype in dtypes
    )


def fit_arrays(
    intensities,
    lights,
    views,
    normals,
    weights,
    refractive_index,
    saturation,
    grazing,
    options,
    dtype,
    chunk_size: int,
    progress=None,
) -> dict[str, np.ndarray]:
    """:func:`silkjax.fit.fit_torrance_sparrow`'s ``method="native"``: the kernel called
    directly on host arrays (no XLA dispatch), each call's pixels spread over :func:`threads`
    threads taking blocks of 64 pixels as they go; the inputs are read in place (float64
    intensities and weights too, for a float32 fit: each value is rounded to float32 as it is
    read) and the results are written straight into the returned arrays. In-memory C-contiguous
    float32/float64 inputs are fitted in one call when there is no `progress` (every call ends
    by waiting for its slowest thread, which on a loaded machine may have been descheduled);
    other inputs (memory-mapped, strided, other dtypes, any array-like that slices) and any
    fit with `progress` go `chunk_size` rows per call, each chunk's rows converted or read
    when its turn comes.

    **Arguments:** as :func:`fit_raw`, already checked by ``fit_torrance_sparrow`` (shapes,
    unit shared directions, `refractive_index` > 1); `dtype` the fit's float dtype; `progress`
    called as ``progress(pixels_done, P)`` after each chunk.

    **Returns:** the :class:`silkjax.fit.FitResult` fields as NumPy arrays, each ``(P, ...)``
    (the same values as the XLA path's assembly in :func:`silkjax.fit.fit_chunk`).

    **Raises:** ``ValueError`` naming the first pixel whose normal is not a unit vector.
    """
    require()
    check_options(options.distribution, options.specular, options.fit_refractive_index)
    dt = np.dtype(dtype)
    if dt not in _TARGETS:
        raise ValueError(f"silkjax.native: dtype must be float32 or float64, got {dt}")
    P, J, B = np.shape(intensities)
    out = {
        name: np.empty((P, B) if name in ("diffuse", "diffuse_std") else (P,), dt)
        for name in _NP_OUTPUTS[:8]
    }
    out["converged"] = np.empty(P, np.bool_)
    out["num_steps"] = np.empty(P, np.int32)
    out["num_used"] = np.empty(P, np.int32)
    out["result"] = np.empty(P, np.int8)
    out["refractive_index_std"] = np.zeros(P, dt)
    per_pixel = lambda a: np.ndim(a) == 3
    L = None if per_pixel(lights) else np.ascontiguousarray(lights, dt)
    V = None if per_pixel(views) else np.ascontiguousarray(views, dt)
    n = np.ascontiguousarray(np.reshape(np.asarray(refractive_index, dt), (-1,)))
    sat = np.array([np.inf if saturation is None else saturation], dt)
    graz = np.array([grazing], dt)
    grid = np.asarray(sorted(options.roughness_grid), dt)
    c = _NpCall(
        J=J,
        B=B,
        G=len(grid),
        t_f64=int(dt == np.float64),
        wmode=0 if weights is None else (1 if np.ndim(weights) == 2 else 2),
        distribution=DISTRIBUTION_CODES[options.distribution],
        max_steps=int(options.max_steps),
        threads=threads(),
        l_per_pixel=int(L is None),
        v_per_pixel=int(V is None),
        s_n=int(n.size > 1),
        xtol=float(options.xtol),
        ftol=float(options.ftol),
        sat=sat.ctypes.data,
        graz=graz.ctypes.data,
        grid=grid.ctypes.data,
    )
    fit_np = _LIB["fit_np"]
    chunk = max(1, min(int(chunk_size), P))
    if (
        progress is None
        and _in_place(intensities, (np.float32, np.float64))
        and (weights is None or _in_place(weights, (intensities.dtype,)))
        and (L is not None or _in_place(lights, (dt,)))
        and (V is not None or _in_place(views, (dt,)))
    ):
        chunk = max(P, 1)  # nothing to copy but the normals: one call, one join of the threads
    for lo in range(0, P, chunk):
        hi = min(lo + chunk, P)
        y = _rows(intensities, lo, hi)
        w = None if weights is None else _rows(weights, lo, hi, y.dtype)
        Lc = L if L is not None else _rows(lights, lo, hi, dt)
        Vc = V if V is not None else _rows(views, lo, hi, dt)
        N = _rows(normals, lo, hi, dt)
        c.P, c.in_f64 = hi - lo, int(y.dtype == np.float64)
        c.y, c.w = y.ctypes.data, None if w is None else w.ctypes.data
        c.L, c.V, c.N = Lc.ctypes.data, Vc.ctypes.data, N.ctypes.data
        c.n = n.ctypes.data + (lo * n.itemsize if n.size > 1 else 0)
        for name in _NP_OUTPUTS:
            a = out[name]
            setattr(c, name, a.ctypes.data + lo * a.strides[0])
        rc = fit_np(ctypes.byref(c))
        if rc == 2:
            raise MemoryError(
                f"silkjax.native: out of memory fitting {hi - lo} pixels (no kernel thread "
                "could allocate its work buffers: an address-space limit such as ulimit -v?)"
            )
        if rc != 0:
            raise ValueError(f"silkjax.native: the kernel refused its arguments (P={hi - lo})")
        if c.bad_normal >= 0:
            i = lo + int(c.bad_normal)
            length = float(np.linalg.norm(np.asarray(normals[i], np.float64)))
            raise ValueError(
                f"fit_torrance_sparrow: `normals`[{i}] has length {length:.4g}, must be a unit "
                "vector (normalise the directions)"
            )
        if progress is not None:
            progress(hi, P)
    return out


# --- photometric stereo: normals(method="robust", kernel="native") -----------------------------

PS_SOURCE = Path(__file__).with_name("ps_robust.cc")
"""The robust photometric-stereo kernel's C++ source (shipped as package data)."""

PS_LIBRARY = "silkjax_ps_robust.so"
"""File name of the built photometric-stereo kernel."""

PS_EXTRA_FLAGS = ("-ffp-contract=fast",)
"""Flags of the photometric-stereo kernel beyond :data:`FLAGS`: fused multiply-adds in its sums
(still no ``-ffast-math``)."""

PS_BLOCK_READINGS = 24576
"""Readings per scheduling block of the photometric-stereo kernel's threads (256 pixels at 96
lights, 2048 at 12)."""


class _PsCall(ctypes.Structure):
    """ps_robust.cc's ``PsCall`` (every field 8 bytes, in this order)."""

    _fields_ = [
        *((f, ctypes.c_int64) for f in ("P", "K", "B", "f64", "threads", "iterations")),
        *((f, ctypes.c_int64) for f in ("curve_from", "min_obs", "has_w", "block")),
        *((f, ctypes.c_double) for f in ("threshold", "shadow", "curve", "kappa")),
        *((f, ctypes.c_double) for f in ("outlier_cut", "conf_scale", "curve_min")),
        *((f, ctypes.c_void_p) for f in ("y", "w", "L", "bands")),
        *((f, ctypes.c_void_p) for f in ("normals", "albedo", "residual", "outlier_fraction")),
        *((f, ctypes.c_void_p) for f in ("std_error", "confidence", "valid", "num_used")),
    ]


@functools.lru_cache(maxsize=1)
def _load_ps() -> str:
    """Build (once per machine) and load the photometric-stereo kernel; returns "" on success
    or the reason it is unavailable."""
    what = "the photometric-stereo kernel"
    try:
        import jax

        cxx = compiler()
        if cxx is None:
            return _no_compiler("normals(kernel='native')")
        lib_path = _library(cxx, jax.ffi.include_dir(), PS_SOURCE, PS_LIBRARY, PS_EXTRA_FLAGS, what)
        lib = ctypes.CDLL(str(lib_path))
        fn = lib.silkjax_ps_robust_np
        fn.argtypes = [ctypes.POINTER(_PsCall)]
        fn.restype = ctypes.c_int64
        _LIB["ps_robust_np"] = fn
        return ""
    except NativeUnavailableError as e:
        return str(e)
    except (OSError, subprocess.SubprocessError, AttributeError) as e:
        return f"silkjax.native: {what} could not be built or loaded: {e}"


def ps_needs_build() -> bool:
    """:func:`needs_build` for the photometric-stereo kernel."""
    return _needs_build(_load_ps, PS_SOURCE, PS_LIBRARY, PS_EXTRA_FLAGS)


def ps_available() -> bool:
    """True when the photometric-stereo kernel is built (or could be built now) and loaded."""
    return _load_ps() == ""


def ps_require() -> None:
    """Build/load the photometric-stereo kernel or raise :class:`NativeUnavailableError`."""
    reason = _load_ps()
    if reason:
        raise NativeUnavailableError(reason)


def ps_robust_arrays(
    grey: np.ndarray,
    lights: np.ndarray,
    weights: np.ndarray | None,
    bands: np.ndarray | None,
    *,
    threshold: float,
    shadow: float,
    iterations: int,
    curve: float,
    curve_from: int,
    curve_min: float,
    min_observations: int,
    kappa: float,
    outlier_cut: float,
    confidence_scale: float,
    threads: int,
) -> dict[str, np.ndarray]:
    """``photometric.normals(method="robust")`` per pixel in C++ on host arrays: the same
    least-squares start, joint biweight IRLS and diagnostics (see ps_robust.cc), the pixels
    spread over `threads` threads in blocks of :data:`PS_BLOCK_READINGS` readings.

    **Arguments:** `grey` ``(P, K)`` float32 or float64 (non-finite readings are left out);
    `lights` ``(K, 3)`` unit directions of the same dtype; `weights` None or ``(P, K)`` of the
    same dtype (clipped at 0; non-finite ones 0); `bands` None or ``(P, K, B)`` of the same
    dtype, whose per-band albedo is fitted from the grey solve's shading; the options as
    :func:`silkjax.photometric.normals` takes them, `kappa` the noise scale's consistency
    factor, `outlier_cut` and `confidence_scale` the diagnostics' constants.

    **Returns:** the :class:`silkjax.photometric.PSResult` fields as NumPy arrays.
    """
    ps_require()
    dt = np.dtype(grey.dtype)
    if dt not in (np.float32, np.float64):
        raise ValueError(f"silkjax.native: dtype must be float32 or float64, got {dt}")
    # the kernel reads these shapes as given: checked here (a wrong one would be read out of
    # bounds)
    where = "silkjax.native.ps_robust_arrays"
    if grey.ndim != 2 or grey.shape[1] < 3:
        raise ValueError(f"{where}: `grey` must have shape (P, K >= 3), got {grey.shape}")
    P, K = grey.shape
    for name, a, shape in (
        ("lights", lights, (K, 3)),
        ("weights", weights, (P, K)),
        ("bands", bands, (P, K, np.shape(bands)[-1] if np.ndim(bands) == 3 else -1)),
    ):
        if a is not None and np.shape(a) != shape:
            want = "(P, K, B)" if name == "bands" else str(shape)
            raise ValueError(
                f"{where}: `{name}` must have shape {want} for `grey` {grey.shape}, got "
                f"{np.shape(a)}"
            )
    y = np.ascontiguousarray(grey)
    L = np.ascontiguousarray(lights, dt)
    w = None if weights is None else np.ascontiguousarray(weights, dt)
    bd = None if bands is None else np.ascontiguousarray(bands, dt)
    B = 0 if bd is None else bd.shape[2]
    out = {
        "normals": np.empty((P, 3), dt),
        "albedo": np.empty((P, B) if B else (P,), dt),
        "residual": np.empty(P, dt),
        "valid": np.empty(P, np.uint8),
        "num_used": np.empty(P, np.int32),
        "outlier_fraction": np.empty(P, dt),
        "std_error": np.empty(P, dt),
        "confidence": np.empty(P, dt),
    }
    c = _PsCall(
        P=P,
        K=K,
        B=B,
        f64=int(dt == np.float64),
        threads=int(threads),
        iterations=int(iterations),
        curve_from=int(curve_from),
        min_obs=int(min_observations),
        has_w=int(w is not None),
        block=max(1, PS_BLOCK_READINGS // K),
        threshold=float(threshold),
        shadow=float(shadow),
        curve=float(curve),
        kappa=float(kappa),
        outlier_cut=float(outlier_cut),
        conf_scale=float(confidence_scale),
        curve_min=float(curve_min),
        y=y.ctypes.data,
        w=None if w is None else w.ctypes.data,
        L=L.ctypes.data,
        bands=None if bd is None else bd.ctypes.data,
        **{k: v.ctypes.data for k, v in out.items()},
    )
    code = _LIB["ps_robust_np"](ctypes.byref(c))
    if code == 2:
        raise MemoryError(
            f"silkjax.native: the photometric-stereo kernel ran out of memory (P={P}, K={K}, "
            f"{threads} threads): free memory or raise the address-space limit (ulimit -v)"
        )
    if code != 0:
        raise ValueError(f"silkjax.native: the kernel refused its arguments (P={P}, K={K})")
    out["valid"] = out["valid"].view(np.bool_)
    return out
