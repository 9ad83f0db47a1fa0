"""Colour-chart patch extraction from an image (pure NumPy; no I/O).

Given the chart's four outer corners and its rows × cols layout, every patch's central part is
sampled through the perspective map (a homography from the unit square to the corners), robustly
averaged (pixels further than `clip_sigma` robust standard deviations from the median in any
channel are rejected: dust, specks, glare), and its pixel spread is kept as the noise estimate
that :func:`silkjax.spectral.calibrate` takes as ``noise_std``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "PatchStats",
    "extract_patches",
    "homography",
    "patch_pixels",
    "patch_stats",
    "quad_problem",
]


@dataclass(frozen=True)
class PatchStats:
    """Per-patch statistics, patches in row-major order from the first corner.

    `means` and `stds` ``(rows·cols, C)``; `counts` pixels kept and `rejected` pixels dropped
    ``(rows·cols,)``."""

    means: np.ndarray
    stds: np.ndarray
    counts: np.ndarray
    rejected: np.ndarray

    @property
    def noise_std(self) -> np.ndarray:
        """Per-band pixel noise: the median over patches of the patch standard deviations ``(C,)``."""
        return np.median(self.stds, axis=0)


def homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3×3 projective map taking the 4 points `src` ``(4, 2)`` to `dst` ``(4, 2)``."""
    A, b = [], []
    for (x, y), (u, v) in zip(np.asarray(src, float), np.asarray(dst, float)):
        A.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        A.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        b += [u, v]
    h = np.linalg.solve(np.asarray(A), np.asarray(b))
    return np.append(h, 1.0).reshape(3, 3)


def quad_problem(corners: np.ndarray) -> str | None:
    """Why four corners ``(4, 2)``, in order around the patch grid, do not bound a chart: they
    repeat or lie on one line, or cross (listed out of order, e.g. top-left, top-right,
    bottom-left, bottom-right), or are not finite; ``None`` when they form a convex
    quadrilateral. (Through such corners the homography folds the grid: patches are sampled in
    the wrong places, or not at all.)"""
    c = np.asarray(corners, float)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        return "expected four finite [x, y] positions"
    e = np.roll(c, -1, axis=0) - c  # the edges, corner k to corner k+1
    turn = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    scale = max(float(np.max(np.abs(e))), 1e-300) ** 2
    if np.any(np.abs(turn) <= 1e-9 * scale):
        return "three of them lie on one line (or two coincide)"
    if not (np.all(turn > 0) or np.all(turn < 0)):
        return (
            "they do not go around a convex quadrilateral in order (top-left, top-right, "
            "bottom-right, bottom-left): two are swapped"
        )
    return None


def _check(corners, fraction: float, H: int, W: int, name: str) -> np.ndarray:
    c = np.asarray(corners, float)
    if c.shape != (4, 2):
        raise ValueError(f"{name}: `corners` must have shape (4, 2), got {c.shape}")
    why = quad_problem(c)
    if why is not None:
        raise ValueError(f"{name}: corners {c.tolist()}: {why}")
    if not 0 < fraction <= 1:
        raise ValueError(f"{name}: `fraction` must be in (0, 1], got {fraction}")
    inside = (c[:, 0] >= -0.5) & (c[:, 0] <= W - 0.5) & (c[:, 1] >= -0.5) & (c[:, 1] <= H - 0.5)
    if not inside.all():
        raise ValueError(f"{name}: corners {c[~inside].tolist()} lie outside the {W}×{H} image")
    return c


def patch_pixels(
    corners: np.ndarray,
    rows: int,
    cols: int,
    shape: tuple[int, int],
    *,
    fraction: float = 0.5,
    _name: str = "patch_pixels",
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The pixels :func:`extract_patches` samples of each patch: per patch (row-major from the
    first corner) its rows and columns ``(n_k,)`` each, in row-major order. Arguments as
    :func:`extract_patches`'s; `shape` is the image's ``(H, W)``.

    Each pixel centre is mapped to the unit square by the inverse homography and kept where it
    falls in the central `fraction` of a cell; only the pixels in the bounding box of each
    patch's central part (its four corners mapped forward, one pixel wider) are tested.
    """
    H, W = int(shape[0]), int(shape[1])
    c = _check(corners, fraction, H, W, _name)
    unit = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    Hinv = homography(c, unit)
    Hfwd = homography(unit, c)
    x0, y0 = np.floor(c.min(axis=0)).astype(int)
    x1, y1 = np.ceil(c.max(axis=0)).astype(int)
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, W - 1), min(y1, H - 1)
    half = fraction / 2
    out = []
    for k in range(rows * cols):
        r, q = divmod(k, cols)
        us = np.array([q + 0.5 - half, q + 0.5 + half]) / cols
        vs = np.array([r + 0.5 - half, r + 0.5 + half]) / rows
        pts = np.array([[u, v, 1.0] for u in us for v in vs]).T
        m = Hfwd @ pts
        px, py = m[0] / m[2], m[1] / m[2]
        bx0, bx1 = max(x0, int(np.floor(px.min())) - 1), min(x1, int(np.ceil(px.max())) + 1)
        by0, by1 = max(y0, int(np.floor(py.min())) - 1), min(y1, int(np.ceil(py.max())) + 1)
        if bx0 > bx1 or by0 > by1:
            out.append((np.zeros(0, int), np.zeros(0, int)))
            continue
        # the same per-pixel test as over the chart's whole bounding box (row-major order kept)
        ys, xs = np.mgrid[by0 : by1 + 1, bx0 : bx1 + 1]
        p = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=0)
        qq = Hinv @ p
        u, v = qq[0] / qq[2], qq[1] / qq[2]
        cu, cv = u * cols, v * rows
        col, row = np.floor(cu).astype(int), np.floor(cv).astype(int)
        central = (
            (np.abs(cu - col - 0.5) <= half)
            & (np.abs(cv - row - 0.5) <= half)
            & (col >= 0)
            & (col < cols)
            & (row >= 0)
            & (row < rows)
            & (row * cols + col == k)
        )
        sel = np.flatnonzero(central)
        out.append((ys.ravel()[sel], xs.ravel()[sel]))
    return out


def patch_stats(
    values: list[np.ndarray], cols: int, *, clip_sigma: float = 3.0, min_pixels: int = 4
) -> PatchStats:
    """:class:`PatchStats` of each patch's sampled pixel values ``(n_k, C)`` float64 (in
    :func:`patch_pixels`'s order): the robust mean and spread of :func:`extract_patches`."""
    n = len(values)
    C = values[0].shape[1] if n else 0
    means, stds = np.zeros((n, C)), np.zeros((n, C))
    counts, rejected = np.zeros(n, int), np.zeros(n, int)
    for k, vals in enumerate(values):
        if len(vals) < min_pixels:
            raise ValueError(
                f"extract_patches: patch {k} (row {k // cols}, column {k % cols}) covers "
                f"{len(vals)} pixels, fewer than {min_pixels}: check the corners and rows×cols"
            )
        # a NaN or inf pixel (a dead pixel of a float image) is rejected like a speck: kept,
        # it would make the patch's median, mean and spread NaN
        finite = np.all(np.isfinite(vals), axis=1)
        if finite.sum() < min_pixels:
            raise ValueError(
                f"extract_patches: patch {k} (row {k // cols}, column {k % cols}) has "
                f"{int(finite.sum())} finite pixels of {len(vals)}, fewer than {min_pixels}"
            )
        keep = finite
        for _ in range(3):
            med = np.median(vals[keep], axis=0)
            mad = 1.4826 * np.median(np.abs(vals[keep] - med), axis=0)
            scale = np.maximum(mad, 1e-6 * np.maximum(np.abs(med), 1e-3))
            with np.errstate(invalid="ignore"):
                new = finite & np.all(np.abs(vals - med) <= clip_sigma * scale, axis=1)
            if new.sum() < min_pixels or np.array_equal(new, keep):
                break
            keep = new
        kept = vals[keep]
        means[k], stds[k] = kept.mean(axis=0), kept.std(axis=0, ddof=1) if len(kept) > 1 else 0.0
        counts[k], rejected[k] = len(kept), len(vals) - len(kept)
    return PatchStats(means, stds, counts, rejected)


def extract_patches(
    image: np.ndarray,
    corners: np.ndarray,
    rows: int,
    cols: int,
    *,
    fraction: float = 0.5,
    clip_sigma: float = 3.0,
    min_pixels: int = 4,
) -> PatchStats:
    """Robust mean and spread of each patch of a chart.

    **Arguments:**

    - `image`: linear image ``(H, W, C)``.
    - `corners`: the chart's outer corners as pixel coordinates ``(x, y)`` (x right, y down, pixel
      centres at integers), in the order top-left, top-right, bottom-right, bottom-left of the
      patch grid (i.e. patch 0 is at the first corner, rows run towards the fourth).
    - `rows`, `cols`: the patch grid (4 × 6 for a ColorChecker Classic).
    - `fraction`: linear fraction of each patch cell sampled around its centre (borders and the
      gaps between patches are avoided).
    - `clip_sigma`: rejection threshold in robust (MAD) standard deviations.
    - `min_pixels`: a patch with fewer usable pixels raises ``ValueError``.

    **Returns:** :class:`PatchStats` (the pixels of :func:`patch_pixels`, statistics of
    :func:`patch_stats`).
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3:
        raise ValueError(f"extract_patches: `image` must be (H, W, C), got {img.shape}")
    regions = patch_pixels(
        corners, rows, cols, img.shape[:2], fraction=fraction, _name="extract_patches"
    )
    return patch_stats(
        [img[ys, xs].astype(np.float64) for ys, xs in regions],
        cols,
        clip_sigma=clip_sigma,
        min_pixels=min_pixels,
    )
