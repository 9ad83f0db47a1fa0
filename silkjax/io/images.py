"""Image reading and writing through OpenImageIO (EXR, TIFF, PNG, TGA …).

Pixel values come back as float32 ``(H, W, C)``, top row first:

- float formats (EXR, float TIFF) as stored;
- 16-bit integer images scaled to [0, 1] and taken as linear (raw-derived captures);
- 8-bit images taken as sRGB-encoded and linearised, unless ``colorspace="linear"``;
- camera RAW files (by extension: ``.dng``, ``.cr2``, ``.cr3``, ``.nef``, ``.arw`` …, see
  :data:`silkjax.io.raw.RAW_EXTENSIONS`) through rawpy/LibRaw (:func:`silkjax.io.raw.read_raw`):
  linear camera RGB, ``(counts − black) / (white − black)``, no white balance, the stated
  `demosaic`; channels R, G, B.
"""

from __future__ import annotations

import os

import numpy as np

from silkjax.io.errors import DataError, refuse_overwrite
from silkjax.io.raw import is_raw

__all__ = [
    "ImageInfo",
    "RowReader",
    "RowWriter",
    "image_info",
    "read_image",
    "rgb_channels",
    "write_image",
    "write_exr",
    "EXR_COMPRESSIONS",
    "check_exr_compression",
]

EXR_COMPRESSIONS = ("none", "rle", "zips", "zip", "piz")
"""The lossless OpenEXR compressions :func:`write_exr` and :class:`RowWriter` accept (every
OpenEXR reader decodes them); ``"zip"`` and ``"zips"`` may name a zlib level, ``"zip:1"`` …
``"zip:9"`` (the level changes the bytes, not the values). OpenEXR's lossy ones (``pxr24``,
``b44``, ``dwaa`` …) are refused."""


def check_exr_compression(path: str, compression: str | None) -> str | None:
    """`compression` returned as given if it is one of :data:`EXR_COMPRESSIONS` (``None``:
    OpenImageIO's default, zip); a :class:`ValueError` naming `path` otherwise."""
    if compression is None:
        return None
    name, _, level = compression.partition(":")
    ok = name in EXR_COMPRESSIONS and (
        not level or (name in ("zip", "zips") and level.isdigit() and 1 <= int(level) <= 9)
    )
    if not ok:
        raise ValueError(
            f"{path}: EXR compression {compression!r} is not one of the lossless "
            f"{', '.join(EXR_COMPRESSIONS)} (zip and zips may take a level, e.g. 'zip:1')"
        )
    return compression


class ImageInfo:
    """Size, channels and storage format of an image file."""

    def __init__(self, path: str, width: int, height: int, channels: tuple[str, ...], fmt: str):
        self.path, self.width, self.height, self.channels, self.format = (
            path,
            width,
            height,
            channels,
            fmt,
        )

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, len(self.channels))

    def __repr__(self) -> str:
        return (
            f"ImageInfo({self.path!r}, {self.width}x{self.height}, {self.channels}, {self.format})"
        )


def _utf8_name(path: str) -> str:
    """`path` itself where OpenImageIO can take it: its bindings take UTF-8 names only, and a
    name with other bytes (a Latin-1 name from an old card or share, which Python holds with
    surrogate escapes) was a TypeError traceback."""
    try:
        path.encode("utf-8")
    except UnicodeEncodeError:
        shown = os.fsencode(path).decode("utf-8", "backslashreplace")
        raise DataError(
            shown, "the file name is not UTF-8 (OpenImageIO cannot open it): rename the file"
        ) from None
    return path


def _open(path: str):
    import OpenImageIO as oiio

    _utf8_name(path)
    if not os.path.exists(path):
        raise DataError(path, "image file not found")
    if os.path.isdir(path):
        raise DataError(path, "is a folder, expected an image file")
    # measurement data as stored: OpenImageIO would otherwise multiply the colour of a file
    # with unassociated alpha (RGBA PNG, TIFF ExtraSamples = 2) by its alpha on reading, in
    # read_image but not in a read of the colour channels alone
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(path, config)
    if inp is None:
        raise DataError(path, f"cannot open image: {oiio.geterror() or 'unknown format'}")
    return inp


RAW_FORMAT = "raw"
"""The :attr:`ImageInfo.format` of a camera RAW file."""
RAW_CHANNELS = ("R", "G", "B")


def image_info(path: str | os.PathLike, *, demosaic: str = "linear") -> ImageInfo:
    """Read an image's header only: size, channel names and pixel format (``"raw"`` for a camera
    RAW file, whose size is that of :func:`read_image` with the same `demosaic`)."""
    path = os.fspath(path)
    if is_raw(path):
        from silkjax.io.raw import raw_info

        ri = raw_info(path, demosaic=demosaic)
        return ImageInfo(path, ri.width, ri.height, RAW_CHANNELS, RAW_FORMAT)
    inp = _open(path)
    try:
        spec = inp.spec()
        return ImageInfo(path, spec.width, spec.height, tuple(spec.channelnames), str(spec.format))
    finally:
        inp.close()


def rgb_channels(path: str, names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The channel names of an image's R, G and B, in that order, from its header's `names`.

    ``R``, ``G``, ``B`` where the image has them (RGB, RGBA …); else the ``X.R``, ``X.G``,
    ``X.B`` of its one layer ``X`` holding all three (an EXR written with layer names). Any
    other channels (``X, Y, Z``, two layers, unnamed ones) are not guessed at: taking the first
    three would read another quantity, another layer or another order as camera RGB.

    **Raises:** :class:`DataError` naming `path` and its channels.
    """
    names = tuple(names)
    if {"R", "G", "B"} <= set(names):
        return ("R", "G", "B")
    layers = sorted(
        {
            n[:-2]
            for n in names
            if n.endswith((".R", ".G", ".B")) and all(f"{n[:-2]}.{c}" in names for c in "RGB")
        }
    )
    if len(layers) == 1:
        return tuple(f"{layers[0]}.{c}" for c in "RGB")
    why = (
        f"layers {layers}: one is ambiguous"
        if layers
        else "no R, G, B (or one layer's X.R, X.G, X.B)"
    )
    shown = list(names[:8]) + ([f"… {len(names)} in all"] if len(names) > 8 else [])
    raise DataError(path, f"channels {shown}: expected an RGB image ({why}); re-export it as RGB")


def _srgb_to_linear(v: np.ndarray) -> np.ndarray:
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def read_image(
    path: str | os.PathLike,
    *,
    colorspace: str = "auto",
    rows: tuple[int, int] | None = None,
    channels: tuple[str, ...] | list[str] | None = None,
    demosaic: str = "linear",
) -> np.ndarray:
    """Read an image as linear float32 ``(H, W, C)``.

    EXR files store channels sorted by name, whatever order they were written in: pass
    `channels` to get them back in a given order (a missing name is a :class:`DataError`).

    **Arguments:**

    - `path`: the image file.
    - `colorspace`: ``"auto"`` (8-bit → sRGB-decoded, others linear), ``"linear"`` or ``"srgb"``.
    - `rows`: ``(y_begin, y_end)`` to read a band of scanlines only (large captures; a RAW
      file is decoded whole, then cut).
    - `demosaic`: for camera RAW files, ``"linear"`` or ``"half"`` (see
      :func:`silkjax.io.raw.read_raw`); RAW values are always linear.
    """
    import OpenImageIO as oiio

    if colorspace not in ("auto", "linear", "srgb"):
        raise ValueError(
            f"read_image: `colorspace` must be 'auto', 'linear' or 'srgb', got {colorspace!r}"
        )
    path = os.fspath(path)
    if is_raw(path):
        return _read_raw_image(path, rows, channels, demosaic)
    inp = _open(path)
    try:
        spec = inp.spec()
        eight_bit = spec.format == oiio.UINT8
        if rows is None:
            px = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        else:
            y0, y1 = rows
            if not 0 <= y0 < y1 <= spec.height:
                raise DataError(path, f"rows {rows} outside the image's 0..{spec.height}")
            px = inp.read_scanlines(
                0, 0, spec.y + y0, spec.y + y1, 0, 0, spec.nchannels, oiio.FLOAT
            )
            if px is None and _planar(spec):
                px = _whole(inp, spec)
                px = None if px is None else px[y0:y1]
        if px is None:
            raise DataError(path, f"cannot read pixels: {inp.geterror()}")
    finally:
        inp.close()
    px = np.asarray(px, dtype=np.float32).reshape(-1, spec.width, spec.nchannels)
    if channels is not None:
        names = list(spec.channelnames)
        missing = [c for c in channels if c not in names]
        if missing:
            raise DataError(path, f"channels {missing} not in the image (it has {names})")
        px = px[:, :, [names.index(c) for c in channels]]
    if colorspace == "srgb" or (colorspace == "auto" and eight_bit):
        px = _srgb_to_linear(px)
    return px


def _planar(spec) -> bool:
    """Whether a TIFF stores its channels in separate planes (PlanarConfiguration = 2, e.g.
    Photoshop's "per channel" order): libtiff cannot read a band of rows of such a compressed
    file ("does not support random access"), only the whole image."""
    return spec.get_int_attribute("tiff:PlanarConfiguration", 1) == 2


def _whole(inp, spec) -> np.ndarray | None:
    """Every pixel of an open image as float32 ``(H, W, C)`` (``None`` where it does not
    decode)."""
    import OpenImageIO as oiio

    px = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
    if px is None:
        return None
    return np.asarray(px, np.float32).reshape(spec.height, spec.width, spec.nchannels)


def _pick(path: str, px: np.ndarray, names, channels) -> np.ndarray:
    if channels is None:
        return px
    names = list(names)
    missing = [c for c in channels if c not in names]
    if missing:
        raise DataError(path, f"channels {missing} not in the image (it has {names})")
    return px[:, :, [names.index(c) for c in channels]]


def _read_raw_image(path: str, rows, channels, demosaic: str) -> np.ndarray:
    from silkjax.io.raw import read_raw

    px = read_raw(path, demosaic=demosaic).rgb
    if rows is not None:
        y0, y1 = rows
        if not 0 <= y0 < y1 <= px.shape[0]:
            raise DataError(path, f"rows {rows} outside the image's 0..{px.shape[0]}")
        px = px[y0:y1]
    return _pick(path, px, RAW_CHANNELS, channels)


def _write(
    path: str,
    pixels: np.ndarray,
    channel_names,
    metadata: dict | None,
    fmt: str,
    force: bool,
    compression: str | None = None,
) -> None:
    import OpenImageIO as oiio

    compression = check_exr_compression(path, compression)
    refuse_overwrite(path, force)
    _utf8_name(path)
    a = np.asarray(pixels)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"write_image: pixels must be (H, W) or (H, W, C), got {a.shape}")
    h, w, c = a.shape
    typ = {"half": oiio.HALF, "float": oiio.FLOAT, "uint8": oiio.UINT8, "uint16": oiio.UINT16}[fmt]
    spec = oiio.ImageSpec(w, h, c, typ)
    if channel_names is not None:
        if len(channel_names) != c:
            raise ValueError(f"write_image: {len(channel_names)} channel names for {c} channels")
        spec.channelnames = tuple(channel_names)
    for k, v in (metadata or {}).items():
        spec.attribute(k, str(v))
    if compression is not None:
        spec.attribute("compression", compression)
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{os.getpid()}{ext}"
    out = oiio.ImageOutput.create(tmp)
    if out is None or not out.open(tmp, spec):
        raise OSError(f"{path}: cannot write image: {oiio.geterror()}")
    if fmt in ("uint8", "uint16"):
        scale = 255.0 if fmt == "uint8" else 65535.0
        data = np.clip(np.round(a * scale), 0, scale).astype(
            np.uint8 if fmt == "uint8" else np.uint16
        )
    else:
        data = np.ascontiguousarray(a, dtype=np.float32)
    ok = out.write_image(data)
    out.close()
    if not ok:
        os.unlink(tmp)
        raise OSError(f"{path}: cannot write image: {oiio.geterror()}")
    os.replace(tmp, path)


def write_exr(
    path: str | os.PathLike,
    pixels: np.ndarray,
    channel_names: tuple[str, ...] | list[str] | None = None,
    *,
    metadata: dict | None = None,
    half: bool = False,
    force: bool = False,
    compression: str | None = None,
) -> None:
    """Write a multichannel float EXR atomically (temporary file, then rename). Refuses to
    overwrite an existing file unless `force`. `compression`: one of :data:`EXR_COMPRESSIONS`
    (``None``: zip at OpenEXR's default level)."""
    path = os.fspath(path)
    fmt = "half" if half else "float"
    _write(path, pixels, channel_names, metadata, fmt, force, compression)


def write_image(
    path: str | os.PathLike,
    pixels: np.ndarray,
    *,
    bits: int = 8,
    metadata: dict | None = None,
    force: bool = False,
) -> None:
    """Write display-referred values in [0, 1] as an 8- or 16-bit integer image (PNG, TIFF):
    values are stored as given (encode to sRGB first for display images)."""
    if bits not in (8, 16):
        raise ValueError(f"write_image: `bits` must be 8 or 16, got {bits}")
    _write(os.fspath(path), pixels, None, metadata, "uint8" if bits == 8 else "uint16", force)


class RowWriter:
    """Write a float EXR band of rows at a time, so maps larger than memory can be written.

    The file appears atomically at :meth:`close` (a temporary file is renamed); rows must be
    written top to bottom and cover the image exactly. Use as a context manager; on an exception
    the temporary file is removed and nothing is left at `path`. `compression`: one of
    :data:`EXR_COMPRESSIONS` (``None``: zip at OpenEXR's default level).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        width: int,
        height: int,
        channel_names: tuple[str, ...] | list[str],
        *,
        metadata: dict | None = None,
        half: bool = False,
        force: bool = False,
        compression: str | None = None,
    ):
        import OpenImageIO as oiio

        self.path = os.fspath(path)
        compression = check_exr_compression(self.path, compression)
        refuse_overwrite(self.path, force)
        _utf8_name(self.path)
        self.width, self.height, self.channels = width, height, len(channel_names)
        spec = oiio.ImageSpec(width, height, self.channels, oiio.HALF if half else oiio.FLOAT)
        spec.channelnames = tuple(channel_names)
        for k, v in (metadata or {}).items():
            spec.attribute(k, str(v))
        if compression is not None:
            spec.attribute("compression", compression)
        root, ext = os.path.splitext(self.path)
        self._tmp = f"{root}.tmp{os.getpid()}{ext}"
        self._out = oiio.ImageOutput.create(self._tmp)
        if self._out is None or not self._out.open(self._tmp, spec):
            raise OSError(f"{self.path}: cannot write image: {oiio.geterror()}")
        self._next = 0

    def write_rows(self, rows: np.ndarray) -> None:
        """Append rows ``(h, W)`` or ``(h, W, C)`` below those already written."""
        a = np.asarray(rows, np.float32)
        if a.ndim == 2:
            a = a[:, :, None]
        if a.shape[1:] != (self.width, self.channels) or self._next + a.shape[0] > self.height:
            raise ValueError(
                f"RowWriter({self.path}): rows of shape {a.shape} do not fit a "
                f"{self.width}x{self.height}x{self.channels} image at row {self._next}"
            )
        y1 = self._next + a.shape[0]
        if not self._out.write_scanlines(self._next, y1, 0, np.ascontiguousarray(a)):
            raise OSError(f"{self.path}: cannot write rows: {self._out.geterror()}")
        self._next = y1

    def close(self) -> None:
        """Finish the file and move it into place (all rows must have been written)."""
        if self._out is None:
            return
        done = self._next == self.height
        self._out.close()
        self._out = None
        if not done:
            os.unlink(self._tmp)
            raise ValueError(f"RowWriter({self.path}): {self._next} of {self.height} rows written")
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Drop the temporary file."""
        if self._out is not None:
            self._out.close()
            self._out = None
        if os.path.exists(self._tmp):
            os.unlink(self._tmp)

    def __enter__(self) -> RowWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class RowReader:
    """An image kept open for reading bands of rows in order (top to bottom), as a tiled or
    streamed pass over a large capture does.

    Opening a compressed TIFF and reading rows near its bottom decodes every strip above them;
    keeping the file open and reading forward decodes each strip once. Values follow
    :func:`read_image` (linear float32, 8-bit taken as sRGB unless ``colorspace="linear"``).

    A camera RAW file cannot be decoded by rows: it is decoded whole (with `demosaic`) at the
    first :meth:`read` into a 16-bit temporary file mapped in memory (deleted at
    :meth:`close`), so that many open RAW frames do not all stay in memory, and rows are served
    from there.

    `hasher` (an object with ``update(bytes)``, e.g. ``xxhash.xxh3_128()``), where given, is fed
    every byte of the file once, in file order, by the end of :meth:`finish_hash`: a 16-bit
    strip TIFF's compressed strips as :meth:`read` fetches them anyway (and the bytes between
    them), any other file read once more at :meth:`finish_hash`. The hash is the file's, not
    its pixels': a reader that decodes the same pixels from other bytes sees another hash.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        channels: tuple[str, ...] | list[str] | None = None,
        colorspace: str = "auto",
        demosaic: str = "linear",
        hasher=None,
    ):
        import OpenImageIO as oiio

        self.path = os.fspath(path)
        self._inp = None
        self._fast = None
        self._raw = None
        self._planes = None
        self._tmp = None
        self._hasher = hasher
        self._hash_inline = False
        if is_raw(self.path):
            info = image_info(self.path, demosaic=demosaic)
            self.width, self.height, self._demosaic = info.width, info.height, demosaic
            self._raw_channels = channels
            self.unsigned = True
            _pick(self.path, np.zeros((1, 1, 3), np.float32), RAW_CHANNELS, channels)
            return
        self._inp = _open(self.path)
        spec = self._inp.spec()
        self.width, self.height, self._nch = spec.width, spec.height, spec.nchannels
        self._y = spec.y
        names = list(spec.channelnames)
        if channels is None:
            self._index = None
        else:
            missing = [c for c in channels if c not in names]
            if missing:
                raise DataError(self.path, f"channels {missing} not in the image (it has {names})")
            self._index = [names.index(c) for c in channels]
        self._ch = (0, self._nch)
        if self._index is not None and self._index == list(
            range(self._index[0], self._index[0] + len(self._index))
        ):  # consecutive channels (R, G, B of an RGB or RGBA file): read just those, no copy
            self._ch = (self._index[0], self._index[0] + len(self._index))
            self._index = None
        self._srgb = colorspace == "srgb" or (colorspace == "auto" and spec.format == oiio.UINT8)
        self.unsigned = spec.format in (oiio.UINT8, oiio.UINT16)
        """Whether the file stores unsigned integers (8/16-bit, camera RAW): every value read
        is then finite and non-negative."""
        if (
            spec.format == oiio.UINT16
            and self._inp.format_name() == "tiff"
            and spec.tile_width == 0
            and (spec.x, spec.y) == (0, 0)
            and self._inp.current_subimage() == 0
        ):  # the common 16-bit strip TIFF: decoded with libdeflate (identical values)
            self._fast = _TiffStrips.probe(self.path, spec.width, spec.height, spec.nchannels)
            if self._fast is not None:
                self._inp.close()
                self._inp = None
                self._fast.hasher = hasher
                self._hash_inline = hasher is not None

    def read(self, y0: int, y1: int, out: np.ndarray | None = None) -> np.ndarray:
        """Rows ``y0:y1`` as float32 ``(y1 − y0, W, C)``. `out`, a float32 C-contiguous array of
        that shape, may receive them (a band after band read reusing one buffer, so that no
        fresh memory is faulted in for each); the returned array is `out` where it was used,
        a new one otherwise."""
        import OpenImageIO as oiio

        if not 0 <= y0 < y1 <= self.height:
            raise DataError(self.path, f"rows {(y0, y1)} outside the image's 0..{self.height}")
        if self._fast is not None:
            fits = (
                out is not None
                and self._index is None
                and not self._srgb
                and out.dtype == np.float32
                and out.flags.c_contiguous
                and out.shape == (y1 - y0, self.width, self._ch[1] - self._ch[0])
            )
            px = self._fast.read(y0, y1, *self._ch, out=out if fits else None)
        elif self._inp is None:
            return self._read_raw(y0, y1)
        else:
            c0, c1 = self._ch
            px = None
            if self._planes is None:
                px = self._inp.read_scanlines(
                    0, 0, self._y + y0, self._y + y1, 0, c0, c1, oiio.FLOAT
                )
                if px is None and _planar(self._inp.spec()):
                    self._decode_planes()
            if self._planes is not None:
                px = np.array(self._planes[y0:y1, :, c0:c1])
            if px is None:
                raise DataError(self.path, f"cannot read pixels: {self._inp.geterror()}")
            px = np.asarray(px, dtype=np.float32).reshape(-1, self.width, c1 - c0)
        if self._index is not None:
            px = px[:, :, self._index]
        return _srgb_to_linear(px) if self._srgb else px

    def _decode_planes(self) -> None:
        """Decode a planar TIFF whole (its bands of rows cannot be read alone) into a float32
        temporary file mapped in memory, from which rows are then served."""
        import tempfile

        spec = self._inp.spec()
        px = _whole(self._inp, spec)
        if px is None:
            return
        self._tmp = tempfile.TemporaryFile(prefix="silkjax-planes-")
        self._planes = np.memmap(self._tmp, np.float32, "w+", shape=px.shape)
        self._planes[:] = px

    def _read_raw(self, y0: int, y1: int) -> np.ndarray:
        if self._raw is None:
            import tempfile

            from silkjax.io.raw import read_raw

            rgb = read_raw(self.path, demosaic=self._demosaic).rgb
            if rgb.shape[:2] != (self.height, self.width):
                raise DataError(
                    self.path,
                    f"decoded {rgb.shape[1]}x{rgb.shape[0]}, its header said "
                    f"{self.width}x{self.height}",
                )
            self._tmp = tempfile.TemporaryFile(prefix="silkjax-raw-")
            self._raw = np.memmap(self._tmp, np.uint16, "w+", shape=rgb.shape)
            # read_raw's values are LibRaw's 16-bit output / 65535: stored back exactly
            self._raw[:] = np.rint(rgb * np.float32(65535.0)).astype(np.uint16)
            del rgb
        px = np.asarray(self._raw[y0:y1], np.float32) / np.float32(65535.0)
        return _pick(self.path, px, RAW_CHANNELS, self._raw_channels)

    def finish_hash(self) -> None:
        """Feed the `hasher` the file's bytes it has not seen yet (to the end of the file)."""
        if self._hasher is None:
            return
        if self._hash_inline:
            if self._fast is None:
                raise ValueError(f"RowReader({self.path}): finish_hash after close")
            self._fast.feed_hash_to(None)
        else:
            with open(self.path, "rb") as f:
                for block in iter(lambda: f.read(1 << 22), b""):
                    self._hasher.update(block)
        self._hasher = None

    def close(self) -> None:
        if self._inp is not None:
            self._inp.close()
            self._inp = None
        if self._fast is not None:
            self._fast.close()
            self._fast = None
        if self._raw is not None:
            del self._raw
            self._raw = None
        if self._planes is not None:
            del self._planes
            self._planes = None
        if self._tmp is not None:
            self._tmp.close()
            self._tmp = None

    def __del__(self):  # pragma: no cover - interpreter shutdown order
        try:
            self.close()
        except Exception:
            pass


# --- a faster decoder for the capture's common case: 16-bit deflate-compressed strip TIFFs ------

_U16_SCALE = np.float32(1.0 / 65535.0)
"""OpenImageIO's uint16 -> float conversion: ``float32(v) * float32(1 / 65535)`` (bit for bit)."""


def _deflate():
    try:
        import deflate  # libdeflate: ~2.3x zlib's inflate speed, releases the GIL

        return deflate
    except ImportError:  # pragma: no cover - optional speed-up
        return None


def _delta_decode():
    """imagecodecs' ``delta_decode`` (C: ~3x NumPy's cumsum along the rows of a strip), or
    ``None`` where imagecodecs is not installed (NumPy then undoes the predictor)."""
    try:
        from imagecodecs import delta_decode

        return delta_decode
    except ImportError:  # pragma: no cover - optional speed-up
        return None


def _undo_predictor(a: np.ndarray, delta_decode=None) -> None:
    """Undo TIFF's horizontal predictor in place: native uint16 ``(rows, W, spp)``, each
    sample the sum modulo 2^16 of its row's samples so far (the same values either way)."""
    if delta_decode is not None:
        delta_decode(a, axis=-2, dist=1, out=a)
    else:
        np.cumsum(a, axis=1, dtype=np.uint16, out=a)


class _TiffStrips:
    """Rows of a strip-organised, deflate-compressed (zip), unsigned 16-bit TIFF with 1 or 3
    samples per pixel and no extra samples (what cameras' and silkjax's own 16-bit exports
    are), decoded with libdeflate and NumPy instead of OpenImageIO/libtiff: zlib's inflate is
    ~75 % of libtiff's time on these files, libdeflate inflates ~2.3x faster, and the values are
    OpenImageIO's bit for bit (``v * float32(1/65535)``, horizontal predictor undone modulo
    2^16, by imagecodecs where installed: :func:`_undo_predictor`). The file's structure (byte order, tags, strip offsets) is read by tifffile;
    :meth:`probe` returns ``None`` for any other file (tiles, other compressions or bit depths,
    orientation, extra samples …), which OpenImageIO then reads.
    The last decoded strip is kept, so forward reads of bands shorter than a strip decode each
    strip once."""

    def __init__(self, path, fd, width, height, spp, rps, offsets, counts, predictor, order):
        self.path, self._fd = path, fd
        self.width, self.height, self.spp, self.rps = width, height, spp, rps
        self._offsets, self._counts, self._predictor = offsets, counts, predictor
        self._dtype = np.dtype(order + "u2")
        self._lib = _deflate()
        self._delta = _delta_decode()
        self._last: tuple[int, np.ndarray] | None = None
        self.hasher = None
        """Where given (:class:`RowReader`'s `hasher`): fed the file's bytes ``0:_hashed`` in
        order, the strips as they are read and the bytes before them."""
        self._hashed = 0

    @classmethod
    def probe(cls, path: str, width: int, height: int, nchannels: int) -> _TiffStrips | None:
        """The fast reader of `path`, or ``None`` where the file is not the common case (its
        structure read by tifffile: any TIFF tifffile cannot parse is OpenImageIO's too)."""
        if _deflate() is None:
            return None
        try:
            import tifffile
        except ImportError:  # pragma: no cover - installed with silkjax
            return None
        try:
            with tifffile.TiffFile(path) as tf:
                p = tf.pages[0]
                order = tf.byteorder
                ok = (
                    not p.is_tiled
                    and (p.imagewidth, p.imagelength, p.imagedepth) == (width, height, 1)
                    and p.samplesperpixel == nchannels
                    and nchannels in (1, 3)
                    and p.bitspersample == 16
                    and p.sampleformat == tifffile.SAMPLEFORMAT.UINT
                    and p.compression
                    in (tifffile.COMPRESSION.ADOBE_DEFLATE, tifffile.COMPRESSION.DEFLATE)
                    and p.photometric in (tifffile.PHOTOMETRIC.MINISBLACK, tifffile.PHOTOMETRIC.RGB)
                    and (nchannels == 1 or p.planarconfig == tifffile.PLANARCONFIG.CONTIG)
                    and p.predictor in (tifffile.PREDICTOR.NONE, tifffile.PREDICTOR.HORIZONTAL)
                    and p.tags.valueof(274, 1) == 1  # top-left orientation
                    and not p.extrasamples  # OpenImageIO may premultiply alpha
                    and p.fillorder == 1
                    and len(p.dataoffsets) == -(-height // min(p.rowsperstrip, height))
                )
                if not ok:
                    return None
                rps = min(p.rowsperstrip, height)
                offsets, counts = list(p.dataoffsets), list(p.databytecounts)
                predictor = int(p.predictor)
        except Exception:  # not a TIFF tifffile reads: OpenImageIO decides
            return None
        try:
            f = open(path, "rb")
        except OSError:
            return None
        return cls(path, f, width, height, nchannels, rps, offsets, counts, predictor, order)

    def _strip(self, s: int) -> np.ndarray:
        """Strip `s` as native uint16 ``(rows, W, spp)``."""
        if self._last is not None and self._last[0] == s:
            return self._last[1]
        rows = min(self.rps, self.height - s * self.rps)
        n = rows * self.width * self.spp * 2
        data = os.pread(self._fd.fileno(), self._counts[s], self._offsets[s])
        if self.hasher is not None and self._offsets[s] + len(data) > self._hashed:
            self.feed_hash_to(self._offsets[s])
            self.hasher.update(memoryview(data)[self._hashed - self._offsets[s] :])
            self._hashed = self._offsets[s] + len(data)
        try:
            buf = self._lib.zlib_decompress(data, n)
        except Exception as e:  # deflate.DeflateError: a damaged or truncated file
            raise DataError(
                self.path, f"cannot read pixels: strip {s} does not decode ({e})"
            ) from None
        if len(buf) != n:
            raise DataError(
                self.path, f"cannot read pixels: strip {s} holds {len(buf)} bytes, not {n}"
            )
        a = np.frombuffer(buf, self._dtype).reshape(rows, self.width, self.spp)
        if self._dtype != np.dtype(np.uint16):
            a = a.astype(np.uint16)
        if self._predictor == 2:  # horizontal differencing, per sample, modulo 2^16
            _undo_predictor(a, self._delta)
        self._last = (s, a)
        return a

    def feed_hash_to(self, end: int | None) -> None:
        """Feed the hasher the file's bytes from where it stopped to offset `end` (``None``:
        the end of the file)."""
        while end is None or self._hashed < end:
            n = 1 << 22 if end is None else min(1 << 22, end - self._hashed)
            block = os.pread(self._fd.fileno(), n, self._hashed)
            if not block:
                break
            self.hasher.update(block)
            self._hashed += len(block)

    def read(self, y0: int, y1: int, c0: int, c1: int, out: np.ndarray | None = None) -> np.ndarray:
        """Rows ``y0:y1``, channels ``c0:c1`` as float32 ``(y1 − y0, W, c1 − c0)`` (into `out`
        where given)."""
        if out is None:
            out = np.empty((y1 - y0, self.width, c1 - c0), np.float32)
        for s in range(y0 // self.rps, (y1 - 1) // self.rps + 1):
            a, top = self._strip(s), s * self.rps
            r0, r1 = max(y0, top), min(y1, top + len(a))
            np.multiply(a[r0 - top : r1 - top, :, c0:c1], _U16_SCALE, out=out[r0 - y0 : r1 - y0])
        return out

    def close(self) -> None:
        self._last = None
        self._fd.close()
