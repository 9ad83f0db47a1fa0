"""Reading rows of a capture's frames with dark, white and exposure correction."""

from __future__ import annotations

import math

import numpy as np

KEEP_ROWS = 16
"""Rows of each frame's last read :class:`FrameReader` keeps, so that the next read may start
that far above where the last one ended without decoding the file again from its top."""


class FrameReader:
    """Reads rows of the dataset's frames (channel order cached) and applies dark, white and
    exposure correction. Darks are averaged per (shot, exposure); the white level per shot is the
    mean over the white frames of ``(white − dark) / (t · cos θl · r_white)``."""

    def __init__(self, cap):
        self.cap = cap
        self._darks: dict[tuple, np.ndarray] = {}
        self._open: dict = {}
        self._last: dict[str, int] = {}
        self._kept: dict[str, tuple[int, np.ndarray]] = {}
        self.ball_lights: dict[str, tuple[tuple[int, int, int, int], np.ndarray]] = {}
        """Per ball frame path, the light direction the scan found on it and the ball box
        (:func:`silkjax.pipeline.lights.ball_box`) it was found in: the lights stage uses
        them instead of reading the ball frames again."""

    def raw(self, frame, y0: int, y1: int) -> np.ndarray:
        """Rows ``y0:y1`` of a frame ``(y1 − y0, W, 3)``, as read (no correction). Reads go
        forward through a kept-open file; a read that starts up to :data:`KEEP_ROWS` rows
        above the previous read's end (tiles that overlap by a halo) takes those rows from the
        previous read instead of reopening the file. Threads may read different frames at once
        (:func:`silkjax.pipeline.tiles.load_tile` does), not the same frame."""
        from silkjax.io.images import RowReader

        rr = self._open.get(frame.path)
        last = self._last.get(frame.path, 0)
        kept = self._kept.get(frame.path)
        if rr is not None and y0 < last and kept is not None and kept[0] <= y0:
            top = kept[1][y0 - kept[0] : y1 - kept[0]]
            px = top if y1 <= last else np.concatenate([top, rr.read(last, y1)])
            self._keep(frame.path, max(y1, last), px, y0)
            return px
        if rr is None or y0 < last:
            # reading forward through an open file decodes each strip once; going back reopens
            if rr is not None:
                rr.close()
            if len(self._open) >= 512:
                # dropped, not closed: a reader thread may be reading one (a RowReader closes
                # its file when the last reference goes)
                self._open.clear()
                self._kept.clear()
            rr = self._open[frame.path] = RowReader(
                frame.path,
                channels=self.cap.channels[frame.path],
                demosaic=self.cap.demosaic,
            )
        px = rr.read(y0, y1)
        self._keep(frame.path, y1, px, y0)
        return px

    def unsigned(self, frame) -> bool:
        """Whether `frame`'s file (read with :meth:`raw` already) stores unsigned integers:
        its values are finite and non-negative (:attr:`silkjax.io.images.RowReader.unsigned`)."""
        rr = self._open.get(frame.path)
        return bool(rr is not None and getattr(rr, "unsigned", False))

    def _keep(self, path: str, last: int, px: np.ndarray, y0: int) -> None:
        """Remember that the file at `path` was read up to row `last`, and the last
        :data:`KEEP_ROWS` rows of `px` (rows ``y0:``) that end there."""
        self._last[path] = last
        end = y0 + len(px)
        if end == last:
            k = min(KEEP_ROWS, len(px))
            self._kept[path] = (end - k, px[len(px) - k :].copy())
        else:
            self._kept.pop(path, None)

    def close(self) -> None:
        for r in self._open.values():
            r.close()
        self._open.clear()
        self._kept.clear()
        self._last.clear()

    def dark(self, frame, y0: int, y1: int) -> np.ndarray:
        key = (frame.shot, round(frame.exposure_s, 9), y0, y1)
        if key not in self._darks:
            if len(self._darks) > 8:
                self._darks.clear()
            ds = self.cap.dark_for(frame)
            self._darks[key] = np.mean([self.raw(d, y0, y1) for d in ds], axis=0)
        return self._darks[key]

    def white_level(self, shot: str, y0: int, y1: int) -> np.ndarray:
        from silkjax import preprocess

        levels = []
        for w in self.cap.of("white", shot):
            raw = self.raw(w, y0, y1)
            lv = np.asarray(
                preprocess.white_level(
                    raw,
                    self.dark(w, y0, y1),
                    w.exposure_s,
                    math.cos(math.radians(w.theta_l)),
                    self.cap.white_reflectance,
                )
            )
            # a saturated white pixel (a hot pixel, a speck) gives no level: its pixels are
            # masked in every frame rather than scaled wrongly
            levels.append(np.where(raw >= self.cap.saturation, 0.0, lv))
        lv = np.asarray(levels)
        return np.where(np.all(lv > 0, axis=0), lv.mean(axis=0), 0.0)

    def corrected(
        self, frame, y0: int, y1: int, level: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reflectance factors ``(h, W, 3)`` and the usable mask (finite, below saturation)."""
        from silkjax import preprocess

        raw = self.raw(frame, y0, y1)
        v, ok = preprocess.correct(
            raw,
            self.dark(frame, y0, y1),
            np.float32(frame.exposure_s),
            level,
            np.float32(self.cap.saturation),
        )
        v, ok = np.asarray(v), np.asarray(ok)
        return v, ok
