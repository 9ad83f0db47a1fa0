"""`silkjax fit` as a library: the whole pipeline from a capture dataset to maps and a report.

    from silkjax.pipeline import FitSettings, fit_capture

    summary = fit_capture("my-capture", "my-fit", FitSettings(align=True), echo=print)

Stages, each in its own module with a typed result: validate
(:func:`silkjax.io.capture.read_capture`), :mod:`~silkjax.pipeline.scan`
(:class:`ScanResult`), :mod:`~silkjax.pipeline.calibrate` (:class:`ChartCalibration`),
:mod:`~silkjax.pipeline.lights` (:class:`Lights`), :mod:`~silkjax.pipeline.register`
(:class:`Registration`), :mod:`~silkjax.pipeline.normals` and :mod:`~silkjax.pipeline.tiles` (the
fit), :mod:`~silkjax.pipeline.maps` (:class:`MapsResult`), :mod:`~silkjax.pipeline.report`.

This is an orchestration layer like :mod:`silkjax.io`: it reads and writes files, but never
prints — information lines go to an `echo` callback and progress to a `progress` callback.
``import silkjax`` does not import it.
"""

from __future__ import annotations

from silkjax.pipeline.calibrate import ChartCalibration, ChartPatches
from silkjax.pipeline.errors import PipelineError
from silkjax.pipeline.lights import Lights
from silkjax.pipeline.maps import MapsResult
from silkjax.pipeline.normals import CHROMA_MIN, ps_normals
from silkjax.pipeline.progress import ProgressFn
from silkjax.pipeline.register import Registration
from silkjax.pipeline.run import fit_capture
from silkjax.pipeline.scan import ScanResult
from silkjax.pipeline.settings import FitSettings
from silkjax.pipeline.state import PARTIAL

__all__ = [
    "CHROMA_MIN",
    "PARTIAL",
    "ChartCalibration",
    "ChartPatches",
    "FitSettings",
    "Lights",
    "MapsResult",
    "PipelineError",
    "ProgressFn",
    "Registration",
    "ScanResult",
    "fit_capture",
    "ps_normals",
]
