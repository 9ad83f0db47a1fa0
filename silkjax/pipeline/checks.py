"""Checks of a capture that need only its manifest, its small inputs and the image headers: they
run before :func:`silkjax.pipeline.fit_capture` creates its output folder.

Plausibility checks that can be accepted with an explicit option (``accept``, ``silkjax fit
--accept NAME``) are named in :data:`ACCEPTABLE`.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import numpy as np

from silkjax.pipeline.errors import PipelineError

ACCEPTABLE = {
    "no-signal": "frames with no signal above their dark (a lens cap, a light that did not fire)",
    "negative": "negative raw pixel levels (a frame that was dark-subtracted already)",
    "white-level": "a white reference darker than the sample or than the chart says it must be",
    "encoding": "frames of another bit depth or encoding than the others",
    "exposure": "a frame whose level does not match its exposure_s",
    "chart": "a chart calibration with an implausible leave-one-out error (wrong corners)",
    "lights": "a light found on the mirrored ball far from frames.csv's angles for the ball's size",
}
"""Names of the plausibility checks an explicit option may accept, and what each refuses."""


def hint(name: str) -> str:
    """The sentence telling how to accept check `name`."""
    return f"(if this is intended, pass --accept {name})"


def check_accept(accept) -> frozenset[str]:
    a = frozenset(accept or ())
    unknown = sorted(a - set(ACCEPTABLE))
    if unknown:
        raise PipelineError(
            f"accept: unknown check(s) {unknown}; the checks are {', '.join(ACCEPTABLE)}"
        )
    return a


def file_digest(path: str) -> str:
    """SHA-256 of a file's bytes (hex, 32 digits)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:32]


@dataclass
class Preflight:
    """What the checks read, for the stages.

    **Fields:** `inputs`, per input file that is not a frame (name relative to the dataset),
    the SHA-256 of its content; `reference`, the chart reference spectra
    (:class:`silkjax.io.spectra.SpectraTable`, ``None`` for a calibration JSON); `ball_mask`,
    the ball's mask ``(H, W)`` bool or ``None``.
    """

    inputs: dict[str, str]
    reference: object
    ball_mask: np.ndarray | None


def _quad_ok(c: np.ndarray) -> str | None:
    """Why the chart's corner quadrilateral is unusable, or None."""
    d = np.linalg.norm(c[:, None] - c[None], axis=2)[np.triu_indices(4, 1)]
    if d.min() < 2.0:
        return "two corners (nearly) coincide"
    cross = []
    for k in range(4):
        a, b, p = c[k], c[(k + 1) % 4], c[(k + 2) % 4]
        cross.append((b[0] - a[0]) * (p[1] - b[1]) - (b[1] - a[1]) * (p[0] - b[0]))
    cross = np.asarray(cross)
    if not (np.all(cross > 0) or np.all(cross < 0)):
        return "they do not form a convex quadrilateral in the order top-left, top-right, bottom-right, bottom-left"
    x, y = c[:, 0], c[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    if area < 16.0:
        return f"they enclose {area:.1f} square pixels"
    return None


def preflight(cap, accept: frozenset[str] = frozenset()) -> Preflight:
    """Every check that needs no frame pixels: the chart reference's contents and patch names,
    the corners, a calibration's bands, the ball mask, one pixel encoding for all frames, and
    content hashes of the small inputs (the resume key).

    **Raises:** :class:`PipelineError` or :class:`silkjax.io.DataError` naming the file.
    """
    from silkjax.io.calibration import load_calibration
    from silkjax.io.images import read_image
    from silkjax.io.spectra import match_patches, read_responses_csv, read_spectra

    mpath = os.path.join(cap.root, "capture.toml")
    inputs = {}
    for path in cap.inputs:
        inputs[os.path.relpath(path, os.path.realpath(cap.root))] = file_digest(path)
    spec = cap.chart
    reference = None
    if spec.source == "calibration":
        cal = load_calibration(spec.calibration)
        if tuple(cal.bands) != tuple(cap.bands):
            raise PipelineError(
                f"{spec.calibration}: calibrated for bands {list(cal.bands)}, the dataset has "
                f"{list(cap.bands)}"
            )
    else:
        reference = read_spectra(spec.reference)
        v = np.asarray(reference.values)
        if not np.all(np.isfinite(v)):
            raise PipelineError(f"{spec.reference}: non-finite reference reflectance")
        bad = (v < -0.02) | (v > 1.5)
        if bad.any():
            m, w = np.argwhere(bad)[0]
            raise PipelineError(
                f"{spec.reference}: sample {reference.names[m]!r} has reflectance {v[m, w]:g} at "
                f"{400 + 5 * w} nm; reference reflectances are fractions 0..1.5 (or percent)"
            )
        if spec.source == "responses":
            match_patches(read_responses_csv(spec.responses, cap.bands), reference)
        else:
            n = spec.rows * spec.cols
            names = spec.patches or reference.names[:n]
            if len(names) < n:
                raise PipelineError(
                    f"{spec.reference}: {len(reference.names)} reference spectra for a "
                    f"{spec.rows}x{spec.cols} chart ({n} patches); give one per patch"
                )
            missing = [x for x in names if x not in reference.names]
            if missing:
                raise PipelineError(
                    f"{spec.reference}: no reference spectrum for chart patch(es) {missing[:8]} "
                    f"named in {mpath} [chart] patches"
                )
            why = _quad_ok(np.asarray(spec.corners, float))
            if why:
                raise PipelineError(
                    f"{mpath}: [chart] corners {np.asarray(spec.corners).tolist()}: {why}; give the "
                    "patch grid's corners top-left, top-right, bottom-right, bottom-left"
                )
    mask = None
    if cap.ball_mask is not None and cap.of("ps", "open"):
        mask = read_image(cap.ball_mask, colorspace="linear").max(axis=2) > 0.5
        if mask.sum() < 50:
            raise PipelineError(
                f"{cap.ball_mask}: the ball mask marks {int(mask.sum())} pixels; it must mark "
                "the ball (white on black)"
            )
    formats = getattr(cap, "formats", {}) or {}
    if formats and "encoding" not in accept:
        values = [formats[f.path] for f in cap.frames]
        common = max(set(values), key=values.count)
        for f in cap.frames:
            if formats[f.path] != common:
                how = " (8-bit files are decoded as sRGB)" if formats[f.path] == "uint8" else ""
                raise PipelineError(
                    f"{f.path} (frames.csv line {f.line}): pixel format {formats[f.path]}{how}, "
                    f"the other frames are {common}: re-export it like the others "
                    + hint("encoding")
                )
    return Preflight(inputs, reference, mask)
