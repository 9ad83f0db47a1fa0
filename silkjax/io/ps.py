"""Photometric-stereo folders and normal maps at the I/O edge.

A photometric-stereo folder holds one image per light, a mask and, optionally, the lights:

- images: listed in ``filenames.txt`` (DiLiGenT; ``#`` starts a comment line; the order pairs
  them with the lights, so a line that is not an image name is an error) or ``<name>.txt`` with a
  count on its first line (UW ``chrome.txt``), else every image file in natural order (``img.9``
  before ``img.10``); files named like ``*mask*`` or ``Normal_gt*`` are never observations;
- ``mask.png`` / ``*mask*.<ext>``: the object (non-zero pixels);
- ``light_directions.txt``: K rows ``x y z`` (unit vectors, x right, y up, z towards the camera);
  also the UW form (first line K, then K rows);
- ``light_intensities.txt``: K rows, one value per colour channel (images are divided by them).

16-bit images stay 16-bit (OpenImageIO, scaled to [0, 1]); all images are read as linear.

Normal maps are written as float EXR (channels ``N.x N.y N.z``) and as 16-bit PNG holding
``(n + 1) / 2`` per axis; both carry the axis convention in their metadata
(``silkjax:normal_axes``): x right, y up, z towards the camera.
"""

from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass

import numpy as np

from silkjax.io.errors import DataError
from silkjax.io.images import read_image, write_exr, write_image
from silkjax.io.text import read_text

__all__ = ["PSFolder", "read_ps_folder", "read_lights", "write_normal_map", "NORMAL_AXES"]

NORMAL_AXES = "x right, y up, z towards the camera (orthographic view along -z)"
_IMAGE_EXT = (".png", ".tif", ".tiff", ".exr", ".tga", ".jpg", ".jpeg", ".bmp", ".hdr")


@dataclass(frozen=True)
class PSFolder:
    """Images ``(K, H, W, C)`` (divided by `intensities` when the folder has them), lights
    ``(K, 3)`` or None, mask ``(H, W)`` bool, the image file names."""

    images: np.ndarray
    lights: np.ndarray | None
    mask: np.ndarray
    names: tuple[str, ...]
    folder: str
    intensities: np.ndarray | None = None


def _number_lines(path: str, what: str) -> list[tuple[int, list[str]]]:
    """The non-blank, non-comment (``#``) lines of a text file, split on blanks and commas."""
    return [
        (i + 1, ln.replace(",", " ").split())
        for i, ln in enumerate(read_text(path, what).split("\n"))
        if ln.strip() and not ln.lstrip().startswith("#")
    ]


def _numbers(path: str, line: int, toks: list[str], what: str) -> list[float]:
    try:
        v = [float(t) for t in toks]
    except ValueError:
        bad = next(t for t in toks if not _is_float(t))
        raise DataError(
            path, f"{bad!r} is not a number (expected {what}, got {' '.join(toks)!r})", line=line
        ) from None
    if not all(np.isfinite(v)):
        raise DataError(path, f"non-finite value in {' '.join(toks)!r} ({what})", line=line)
    return v


def _is_float(t: str) -> bool:
    try:
        float(t)
    except ValueError:
        return False
    return True


def read_lights(path: str | os.PathLike, count: int | None = None) -> np.ndarray:
    """Read light directions (K × 3 text, or the UW form with K on the first line); checks that
    each is a finite unit vector (within 1 %) above the sample (z > 0: z points towards the
    camera) and, if given, that there are `count` of them."""
    path = os.fspath(path)
    lines = _number_lines(path, "light directions")
    if lines and len(lines[0][1]) == 1:
        line, toks = lines[0]
        declared = _numbers(path, line, toks, "the number of lights")[0]
        lines = lines[1:]
        if declared != len(lines):
            raise DataError(
                path, f"first line says {declared:g} lights, the file lists {len(lines)}"
            )
    rows = []
    for line, toks in lines:
        if len(toks) != 3:
            raise DataError(path, f"expected 3 numbers (x y z), got {len(toks)}", line=line)
        v = _numbers(path, line, toks, "x y z")
        n = float(np.linalg.norm(v))
        if abs(n - 1) > 0.01:
            raise DataError(
                path, f"light direction {v} is not a unit vector (norm {n:.4f})", line=line
            )
        if v[2] <= 0:
            raise DataError(
                path,
                f"light direction {v} is at or below the horizon (z = {v[2]:g}; z points "
                "towards the camera, so a light that reaches the visible surface has z > 0)",
                line=line,
            )
        rows.append(np.asarray(v) / n)
    if not rows:
        raise DataError(path, "no light directions")
    if count is not None and len(rows) != count:
        raise DataError(path, f"{len(rows)} light directions for {count} images")
    return np.asarray(rows)


def _natural(name: str) -> list:
    """Sort key putting ``img.10`` after ``img.9``."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _list_images(folder: str) -> list[str]:
    listing = os.path.join(folder, "filenames.txt")
    explicit = os.path.exists(listing)
    cands = [listing] if explicit else sorted(glob.glob(os.path.join(folder, "*.txt")))
    for c in cands:
        if os.path.basename(c).startswith(("light", "lights")):
            continue
        lines = [
            (i + 1, ln.strip())
            for i, ln in enumerate(read_text(c, "image listing").split("\n"))
            if ln.strip() and not ln.lstrip().startswith("#")
        ]
        if lines and lines[0][1].isdigit():
            lines = lines[1:]  # UW listing: a count, then the files (the mask among them)
        lines = [
            (i, os.path.basename(e)) for i, e in lines if "mask" not in os.path.basename(e).lower()
        ]
        not_images = [(i, e) for i, e in lines if not e.lower().endswith(_IMAGE_EXT)]
        if explicit and (not lines or not_images):
            # filenames.txt pairs images with lights: never fall back to another order
            if not lines:
                raise DataError(c, "lists no images")
            i, e = not_images[0]
            raise DataError(
                c,
                f"{e!r} is not an image file name (expected one of {', '.join(_IMAGE_EXT)}; "
                "comment lines start with #)",
                line=i,
            )
        if lines and not not_images:
            entries = [e for _, e in lines]
            missing = [e for e in entries if not os.path.exists(os.path.join(folder, e))]
            if missing:
                raise DataError(c, f"lists images that are not in the folder: {missing[:5]}")
            return entries
    names = sorted(
        (
            f
            for f in os.listdir(folder)
            if f.lower().endswith(_IMAGE_EXT)
            and "mask" not in f.lower()
            and not f.startswith("Normal_gt")
        ),
        key=_natural,
    )
    if not names:
        raise DataError(folder, "no images found")
    return names


def _find_mask(folder: str) -> str | None:
    for f in sorted(os.listdir(folder)):
        if "mask" in f.lower() and f.lower().endswith(_IMAGE_EXT):
            return os.path.join(folder, f)
    return None


def read_ps_folder(
    folder: str | os.PathLike, *, lights: str | os.PathLike | None = None
) -> PSFolder:
    """Read a photometric-stereo folder (see the module docstring). `lights` overrides the
    folder's ``light_directions.txt``; without either, `lights` of the result is None."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise DataError(folder, "not a folder")
    names = _list_images(folder)
    # the lights first: a missing or malformed file is named before the images are decoded
    lpath = (
        os.fspath(lights) if lights is not None else os.path.join(folder, "light_directions.txt")
    )
    L = read_lights(lpath, len(names)) if (lights is not None or os.path.exists(lpath)) else None
    imgs = []
    shape = None
    for n in names:
        img = read_image(os.path.join(folder, n), colorspace="linear")
        if shape is None:
            shape = img.shape
        elif img.shape != shape:
            raise DataError(
                os.path.join(folder, n),
                f"image is {img.shape[1]}x{img.shape[0]}x{img.shape[2]}, the first image {names[0]} is {shape[1]}x{shape[0]}x{shape[2]}",
            )
        if not np.all(np.isfinite(img)):
            bad = np.argwhere(~np.all(np.isfinite(img), axis=2))[0]
            raise DataError(
                os.path.join(folder, n),
                f"non-finite pixel at (row, col) {tuple(int(b) for b in bad)}",
            )
        imgs.append(img)
    images = np.stack(imgs)
    mpath = _find_mask(folder)
    if mpath is None:
        mask = np.ones(shape[:2], bool)
    else:
        m = read_image(mpath, colorspace="linear")
        if m.shape[:2] != shape[:2]:
            raise DataError(
                mpath, f"mask is {m.shape[1]}x{m.shape[0]}, the images are {shape[1]}x{shape[0]}"
            )
        mask = m.max(axis=2) > 0.5
        if not mask.any():
            raise DataError(mpath, "mask marks no pixels (expected the object's pixels non-zero)")
    ipath = os.path.join(folder, "light_intensities.txt")
    intens = None
    if os.path.exists(ipath):
        rows = [
            _numbers(ipath, line, toks, "one intensity per channel")
            for line, toks in _number_lines(ipath, "light intensities")
        ]
        if len({len(r) for r in rows}) > 1:
            raise DataError(ipath, "rows have different numbers of values")
        intens = np.atleast_2d(np.asarray(rows, float)) if rows else np.zeros((0, 1))
        if intens.shape[0] != len(names) or intens.shape[1] not in (1, images.shape[3]):
            raise DataError(
                ipath, f"shape {intens.shape}, expected ({len(names)}, 1 or {images.shape[3]})"
            )
        if not np.all(np.isfinite(intens)) or np.any(intens <= 0):
            raise DataError(ipath, "light intensities must be finite and positive")
        images = images / intens[:, None, None, :]
    peak = images[:, mask].max(axis=(1, 2))
    if not np.any(peak > 0):
        raise DataError(folder, "every image is black (0) inside the mask: nothing to measure")
    black = np.flatnonzero(peak <= 0)
    if black.size:
        raise DataError(
            os.path.join(folder, names[black[0]]),
            "image is black (0) everywhere inside the mask: a failed exposure? remove it (and "
            "its light)",
        )
    return PSFolder(images, L, mask, tuple(names), folder, intens)


def write_normal_map(
    prefix: str | os.PathLike, normal_map: np.ndarray, *, force: bool = False
) -> tuple[str, str]:
    """Write ``PREFIX.exr`` (float, channels N.x N.y N.z) and ``PREFIX.png`` (16-bit
    ``(n + 1) / 2``) for a normal map ``(H, W, 3)``; returns both paths."""
    prefix = os.fspath(prefix)
    n = np.asarray(normal_map, np.float32)
    meta = {"silkjax:normal_axes": NORMAL_AXES, "silkjax:encoding": "float unit vectors"}
    exr = prefix + ".exr"
    png = prefix + ".png"
    write_exr(exr, n, ["N.x", "N.y", "N.z"], metadata=meta, force=force)
    meta_png = {
        "silkjax:normal_axes": NORMAL_AXES,
        "silkjax:encoding": "(n + 1) / 2 per axis, 16-bit",
    }
    write_image(png, (n + 1.0) / 2.0, bits=16, metadata=meta_png, force=force)
    return exr, png
