"""Reading rows of a capture's frames with dark, white and exposure correction."""

from __future__ import annotations

import math

import numpy as np


class FrameReader:
    """Reads rows of the dataset's frames (channel order cached) and applies dark, white and
    exposure correction. Darks are averaged per (shot, exposure); the white level per shot is the
    mean over the white frames of ``(white − dark) / (t · cos θl · r_white)``."""

    def __init__(self, cap):
        self.cap = cap
        self._darks: dict[tuple, np.ndarray] = {}
        self._open: dict = {}
        self._last: dict[str, int] = {}

    def raw(self, frame, y0: int, y1: int) -> np.ndarray:
        from silkjax.io.images import RowReader

        rr = self._open.get(frame.path)
        if rr is None or y0 < self._last.get(frame.path, 0):
            # reading forward through an open file decodes each strip once; going back reopens
            if rr is not None:
                rr.close()
            if len(self._open) >= 512:
                for r in self._open.values():
                    r.close()
                self._open.clear()
            rr = self._open[frame.path] = RowReader(
                frame.path,
                channels=self.cap.channels[frame.path],
                demosaic=self.cap.demosaic,
            )
        self._last[frame.path] = y1
        return rr.read(y0, y1)

    def close(self) -> None:
        for r in self._open.values():
            r.close()
        self._open.clear()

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
