"""Camera RAW files (DNG, CR2/CR3, NEF, ARW, …) through rawpy (LibRaw), as measurement data.

:func:`read_raw` returns *linear* camera RGB: the black level subtracted (LibRaw's per-channel
black), scaled so that the white level (saturation) is 1, **no white balance** (unit
multipliers), **no colour matrix** (the camera's own RGB: silkjax's chart calibration maps it to
spectra), **no gamma**, no automatic brightening, and a stated demosaic: ``"linear"`` (bilinear
interpolation, LibRaw's LINEAR; the default: it mixes no colour between channels beyond the
neighbouring photosites) or ``"half"`` (no interpolation: each 2×2 Bayer cell becomes one pixel,
half the size). A linear DNG (already demosaiced, ``LinearRaw``) is read as stored, with no
demosaic. Exposure time and ISO come from the file's metadata (:attr:`RawFrame.exposure_s`,
:attr:`RawFrame.iso`; :func:`raw_info` reads them without decoding the pixels) for frames.csv
lines that leave them out.

The scale: a pixel value is ``(raw counts − black level) / (white level − black level)``, the
same [0, 1] full-scale range as a 16-bit TIFF frame, so RAW frames and EXR/TIFF frames go
through the same dark, white and exposure correction and the same ``[camera] saturation``.
LibRaw rounds the result to 16 bits (steps of 1/65535).

:func:`write_dng` writes a minimal uncompressed Bayer or linear DNG (for tests and for tools that
want a RAW of known content).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass

import numpy as np

from silkjax.io.errors import DataError

__all__ = [
    "RAW_EXTENSIONS",
    "DEMOSAIC",
    "RawFrame",
    "RawInfo",
    "is_raw",
    "raw_info",
    "read_raw",
    "write_dng",
]

RAW_EXTENSIONS = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw")
DEMOSAIC = ("linear", "half")


@dataclass(frozen=True)
class RawFrame:
    """A RAW frame read by :func:`read_raw`: `rgb` ``(H, W, 3)`` float32, 0 at the black level
    and 1 at the white level (linear camera RGB); `exposure_s` and `iso` from the metadata
    (None when the file has none); `black_level` per Bayer channel and `white_level` in raw
    counts; `pattern` e.g. ``"RGGB"``; `demosaic` as asked."""

    rgb: np.ndarray
    exposure_s: float | None
    iso: float | None
    black_level: tuple[float, ...]
    white_level: float
    pattern: str
    demosaic: str


@dataclass(frozen=True)
class RawInfo:
    """What :func:`raw_info` reads from a RAW file's header: the size of the image
    :func:`read_raw` returns with that demosaic (`width`, `height`), `exposure_s` and `iso`
    (None when absent), `pattern` (``"RGGB"`` …, ``""`` for a linear DNG)."""

    path: str
    width: int
    height: int
    exposure_s: float | None
    iso: float | None
    pattern: str


def is_raw(path: str | os.PathLike) -> bool:
    """Whether `path` names a camera RAW file, by its extension (:data:`RAW_EXTENSIONS`, any
    case)."""
    return os.path.splitext(os.fspath(path))[1].lower() in RAW_EXTENSIONS


def _open_raw(path: str, demosaic: str):
    import rawpy

    if demosaic not in DEMOSAIC:
        raise DataError(path, f"demosaic = {demosaic!r}: expected one of {', '.join(DEMOSAIC)}")
    if not os.path.isfile(path):
        raise DataError(path, "RAW file not found")
    try:
        try:
            path.encode("utf-8")
        except UnicodeEncodeError:  # rawpy takes UTF-8 names only: give it the file's bytes
            with open(path, "rb") as f:
                return rawpy.imread(f)
        return rawpy.imread(path)
    except (rawpy.LibRawError, OSError) as e:
        raise DataError(path, f"not a RAW file LibRaw can read ({type(e).__name__}: {e})") from None


def _header(raw, path: str):
    """Pattern, exposure, ISO of an open rawpy file; refuses colour filters other than RGB."""
    desc = raw.color_desc.decode(errors="replace")
    if raw.num_colors != 3 or set(desc) - set("RGB"):
        raise DataError(
            path,
            f"colour filter {desc!r} ({raw.num_colors} colours): silkjax reads RGB Bayer or "
            "linear RGB RAW files",
        )
    rp = raw.raw_pattern
    # a linear (already demosaiced) DNG has no CFA pattern
    pat = "".join(desc[i] for i in np.asarray(rp).ravel()[:4]) if rp is not None else ""
    other = raw.other
    # LibRaw keeps the exposure as float32: 7 significant digits give back the file's 1/50 s
    t = float(f"{float(other.shutter_speed):.7g}") if other.shutter_speed > 0 else None
    iso = float(other.iso_speed) if other.iso_speed and other.iso_speed > 0 else None
    return pat, t, iso


def raw_info(path: str | os.PathLike, *, demosaic: str = "linear") -> RawInfo:
    """Read a RAW file's header (size, exposure time, ISO) without decoding its pixels.

    **Raises:** :class:`~silkjax.io.errors.DataError` naming the file when it is missing or
    LibRaw cannot read it.
    """
    import rawpy

    path = os.fspath(path)
    raw = _open_raw(path, demosaic)
    with raw:
        try:
            pat, t, iso = _header(raw, path)
            sz = raw.sizes
            # flip = 0 in read_raw: the stored orientation
            w, h = int(sz.width), int(sz.height)
        except rawpy.LibRawError as e:
            raise DataError(path, f"LibRaw cannot decode it ({type(e).__name__}: {e})") from None
    if demosaic == "half" and pat:
        w, h = w // 2, h // 2
    return RawInfo(path, w, h, t, iso, pat)


def read_raw(path: str | os.PathLike, *, demosaic: str = "linear") -> RawFrame:
    """Read a camera RAW file as linear camera RGB (see the module docstring).

    **Raises:** :class:`~silkjax.io.errors.DataError` naming the file when LibRaw cannot read
    it or `demosaic` is unknown.
    """
    import rawpy

    path = os.fspath(path)
    raw = _open_raw(path, demosaic)
    with raw:
        try:
            pat, t, iso = _header(raw, path)
            black = tuple(float(b) for b in raw.black_level_per_channel)
            white = float(raw.white_level)
            rgb16 = raw.postprocess(
                demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR,
                half_size=demosaic == "half",
                use_camera_wb=False,
                use_auto_wb=False,
                user_wb=[1.0, 1.0, 1.0, 1.0],
                output_color=rawpy.ColorSpace.raw,
                gamma=(1.0, 1.0),
                no_auto_bright=True,
                bright=1.0,
                output_bps=16,
                user_flip=0,
                adjust_maximum_thr=0.0,  # the white level is the file's, not the data maximum
            )
        except rawpy.LibRawError as e:
            raise DataError(path, f"LibRaw cannot decode it ({type(e).__name__}: {e})") from None
    # LibRaw scales (raw − black) so that its white level maps to 65535
    rgb = rgb16.astype(np.float32) / np.float32(65535.0)
    return RawFrame(rgb, t, iso, black, white, pat, demosaic)


def _ifd_entry(tag: int, typ: int, values, data: bytearray, base: int) -> bytes:
    """One 12-byte IFD entry; values that do not fit in 4 bytes go to `data` (offset `base`)."""
    fmt = {1: "B", 2: "s", 3: "H", 4: "I", 5: "II", 10: "ii", 11: "f", 12: "d"}[typ]
    size = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 10: 8, 11: 4, 12: 8}[typ]
    if typ == 2:
        payload = values.encode() + b"\0"
        count = len(payload)
    else:
        vals = list(values) if isinstance(values, list | tuple) else [values]
        if typ in (5, 10):
            flat = [x for pair in vals for x in pair]
            payload = struct.pack("<" + fmt[0] * len(flat), *flat)
            count = len(vals)
        else:
            payload = struct.pack("<" + fmt * len(vals), *vals)
            count = len(vals)
    del size
    if len(payload) <= 4:
        return struct.pack("<HHI", tag, typ, count) + payload.ljust(4, b"\0")
    off = base + len(data)
    data += payload
    if len(data) % 2:
        data += b"\0"
    return struct.pack("<HHII", tag, typ, count, off)


def write_dng(
    path: str | os.PathLike,
    cfa: np.ndarray,
    *,
    black_level: int = 512,
    white_level: int = 16383,
    pattern: str = "RGGB",
    exposure_s: float | None = None,
    iso: int | None = None,
) -> None:
    """Write a minimal uncompressed 16-bit DNG (1.4) of the raw counts `cfa`: ``(H, W)`` a
    Bayer mosaic (H, W even) with the CFA `pattern`, or ``(H, W, 3)`` a linear (already
    demosaiced, ``LinearRaw``) RGB image; with the given black and white levels, and the
    exposure time and ISO in the metadata. LibRaw reads images of 22 × 22 pixels or more only.
    Refuses to replace an existing file."""
    from silkjax.io.errors import refuse_overwrite

    path = os.fspath(path)
    refuse_overwrite(path, False)
    a = np.asarray(cfa)
    linear = a.ndim == 3
    if a.ndim not in (2, 3) or (linear and a.shape[2] != 3):
        raise ValueError(f"write_dng: `cfa` must be (H, W) or (H, W, 3), got {a.shape}")
    H, W = a.shape[:2]
    if not linear and (H % 2 or W % 2):
        raise ValueError(f"write_dng: `cfa` must have even height and width, got {a.shape}")
    pix = np.clip(np.rint(a), 0, 65535).astype("<u2").tobytes()
    colour = {"R": 0, "G": 1, "B": 2}
    cfa_pat = [colour[c] for c in pattern]
    entries = [
        (254, 4, 0),
        (256, 4, W),
        (257, 4, H),
        (258, 3, [16, 16, 16] if linear else 16),
        (259, 3, 1),
        (262, 3, 34892 if linear else 32803),
        (271, 2, "silkjax"),
        (272, 2, "synthetic linear" if linear else "synthetic Bayer"),
        (273, 4, 0),  # strip offset, patched below
        (274, 3, 1),
        (277, 3, 3 if linear else 1),
        (278, 4, H),
        (279, 4, len(pix)),
        (284, 3, 1),
    ]
    if not linear:
        entries += [(33421, 3, [2, 2]), (33422, 1, cfa_pat)]
    entries += [
        (50706, 1, [1, 4, 0, 0]),
        (50707, 1, [1, 1, 0, 0]),
        (50708, 2, "silkjax synthetic linear" if linear else "silkjax synthetic Bayer"),
        (50714, 4, int(black_level)),
        (50717, 4, int(white_level)),
        (50721, 10, [(1, 1), (0, 1), (0, 1), (0, 1), (1, 1), (0, 1), (0, 1), (0, 1), (1, 1)]),
        (50728, 5, [(1, 1), (1, 1), (1, 1)]),
        (50778, 3, 21),
    ]
    if exposure_s is not None:
        entries.append((33434, 5, [(int(round(exposure_s * 1_000_000)), 1_000_000)]))
    # the ISO goes in an EXIF IFD (where LibRaw reads it), written first, at offset 8
    exif = b""
    if iso is not None:
        exif = struct.pack("<H", 1) + struct.pack("<HHIHH", 34855, 3, 1, int(iso), 0)
        exif += struct.pack("<I", 0)
        entries.append((34665, 4, 8))
    entries.sort(key=lambda e: e[0])
    n = len(entries)
    ifd_off = 8 + len(exif)
    data_off = ifd_off + 2 + 12 * n + 4
    for _ in range(2):  # the second pass knows where the pixels go
        data = bytearray()
        blob = b"".join(_ifd_entry(tag, typ, v, data, data_off) for tag, typ, v in entries)
        strip = data_off + len(data)
        entries = [(t, ty, strip if t == 273 else v) for t, ty, v in entries]
    data = bytearray()
    blob = b"".join(_ifd_entry(tag, typ, v, data, data_off) for tag, typ, v in entries)
    with open(path, "wb") as f:
        f.write(b"II*\0" + struct.pack("<I", ifd_off) + exif)
        f.write(struct.pack("<H", n) + blob + struct.pack("<I", 0))
        f.write(bytes(data))
        f.write(pix)
