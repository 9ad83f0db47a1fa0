"""The scan stage: every frame's pixels read once, before any fitting."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from silkjax.pipeline.errors import PipelineError
from silkjax.pipeline.frames import FrameReader
from silkjax.pipeline.progress import StageProgress


@dataclass
class ScanResult:
    """What the scan found.

    **Fields:**

    - `frames`: per frame path, ``{"file", "kind", "shot", "saturated_fraction", "mean"}``.
    - `crops`: per sample frame path, a central grey crop ``(c, c)`` for registration.
    """

    frames: dict[str, dict] = field(default_factory=dict)
    crops: dict[str, np.ndarray] = field(default_factory=dict)


def scan(cap, reader: FrameReader, progress: StageProgress, band_rows: int = 256) -> ScanResult:
    """Read every frame once: non-finite pixels and all-saturated frames are errors; returns
    per-frame statistics and central grey crops of the sample views for registration."""
    H, W = cap.height, cap.width
    c = min(512, H, W)
    cy0, cx0 = (H - c) // 2, (W - c) // 2
    res = ScanResult()
    with progress.bar(len(cap.frames), "scan", "frame") as bar:
        for f in cap.frames:
            bad, first, sat, total = 0, None, 0, 0
            mean = 0.0
            crop = np.zeros((c, c), np.float32) if f.kind == "sample" else None
            for y0 in range(0, H, band_rows):
                y1 = min(H, y0 + band_rows)
                px = reader.raw(f, y0, y1)
                fin = np.isfinite(px).all(axis=2)
                if not fin.all():
                    nb = np.argwhere(~fin)
                    bad += len(nb)
                    if first is None:
                        first = (int(nb[0][0]) + y0, int(nb[0][1]))
                    continue
                s = (
                    (px >= cap.saturation).all(axis=2)
                    if f.kind != "white"
                    else (px >= cap.saturation).any(axis=2)
                )
                sat += int(s.sum())
                total += s.size
                mean += float(px.sum())
                if crop is not None:
                    a, b = max(y0, cy0), min(y1, cy0 + c)
                    if a < b:
                        crop[a - cy0 : b - cy0] = px[a - y0 : b - y0, cx0 : cx0 + c].mean(axis=2)
            where = f"{f.path} (frames.csv line {f.line})"
            if bad:
                raise PipelineError(
                    f"{where}: {bad} non-finite (NaN or inf) pixel(s), the first at row {first[0]}, "
                    f"column {first[1]}; re-export the frame (silkjax masks saturation itself)"
                )
            if f.kind == "white" and sat > 0.001 * max(total, 1):
                raise PipelineError(
                    f"{where}: the white reference is saturated at {sat} pixel(s) "
                    f"({100 * sat / max(total, 1):.2f} %); shoot it with a shorter exposure"
                )
            if total and sat >= 0.99 * total:
                raise PipelineError(
                    f"{where}: {100 * sat / total:.1f} % of the pixels are saturated (>= "
                    f"{cap.saturation:g} of full scale); retake the frame with a shorter exposure"
                )
            res.frames[f.path] = {
                "file": f.file,
                "kind": f.kind,
                "shot": f.shot,
                "saturated_fraction": sat / max(total, 1),
                "mean": mean / max(total * 3, 1),
            }
            if crop is not None:
                res.crops[f.path] = crop
            bar.update(1)
    return res
