"""Suite-wide fixtures.

Real measured data live outside the repository: ``$SILKJAX_DATA`` (default ``../shared/data``
beside the checkout). Tests that need them skip with the reason when the folder is absent.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from silkjax_cli.xla import tune_xla

# Every compiled program goes to the persistent cache, however quick its compile (the CLI keeps
# those over 0.5 s): each xdist worker and each subprocess the tests start (view, ./dev) is a
# fresh process whose many small programs (the report's eager array operations) would
# otherwise compile again. Measured: a fresh process's `fit_capture` of the 64x64 synthetic
# capture, warm cache, 19.4 s CPU against 29.6 s at 0.5 s (loaded 2-core machine).
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
tune_xla()  # persistent compilation cache, as the CLI has it (set before any test imports JAX)

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SILKJAX_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.skip(
            f"real data folder {DATA} not found (set SILKJAX_DATA to the shared data folder)"
        )
    return DATA


SYNTHETIC_SIZE = 64
SYNTHETIC_TILE_ROWS = 16


@pytest.fixture(scope="session")
def synthetic_capture(tmp_path_factory) -> Path:
    """A 64x64 synthetic satin capture (32 views x 2 shots), shared by the pipeline and render
    tests."""
    from silkjax.io.synthetic import SimulationOptions, write_synthetic_capture

    d = tmp_path_factory.mktemp("capture") / "satin"
    write_synthetic_capture(d, SimulationOptions(SYNTHETIC_SIZE, SYNTHETIC_SIZE, views=32))
    return d


@dataclass
class FitRun:
    """One `fit_capture` run as the library's caller sees it."""

    out: Path  # the output folder
    summary: dict  # fit_capture's return value
    lines: list[str]  # what it passed to `echo`
    calls: list[tuple]  # what it passed to `progress`: (stage, done, total, unit)
    printed: str  # what it wrote to stdout and stderr itself (the library never prints)


@pytest.fixture(scope="session")
def synthetic_fit_run(synthetic_capture, tmp_path_factory) -> FitRun:
    """`fit_capture` of :func:`synthetic_capture` in 4 tiles, with its callbacks recorded."""
    from silkjax.pipeline import FitSettings, fit_capture

    out = tmp_path_factory.mktemp("fit") / "out"
    lines: list[str] = []
    calls: list[tuple] = []
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed):
        summary = fit_capture(
            synthetic_capture,
            out,
            FitSettings(tile_rows=SYNTHETIC_TILE_ROWS),
            progress=lambda *a: calls.append(a),
            echo=lines.append,
        )
    return FitRun(out, summary, lines, calls, printed.getvalue())


@pytest.fixture(scope="session")
def synthetic_fit(synthetic_fit_run):
    """`silkjax fit` of :func:`synthetic_capture` in 4 tiles: (folder, summary, printed lines)."""
    r = synthetic_fit_run
    return r.out, r.summary, r.lines


@contextlib.contextmanager
def figures_not_drawn():
    """Within: matplotlib lays out no figure and rasterises none; ``savefig`` writes a 1x1 PNG.

    The report's figures are ~95 % of a small `fit_capture` (measured: 16.3 s of 17.9 s at
    32x32, warm, 2 loaded cores; nearly all Agg drawing, tick layout and ``tight_layout``). For
    runs whose claims are about the maps, the summary or the messages, repeated on a capture
    whose report is drawn in full elsewhere in the suite (``synthetic_fit``, the README's
    ``silkjax fit``, the perspective and model-family fits), only the drawing is skipped: the
    report code still runs and builds every figure and still writes report.html and every
    preview file it names.
    """
    from matplotlib.figure import Figure
    from PIL import Image

    def savefig(self, fname, *args, **kwargs):
        Image.new("RGB", (1, 1)).save(fname, format="png")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Figure, "savefig", savefig)
        mp.setattr(Figure, "tight_layout", lambda self, *a, **k: None)
        yield


@pytest.fixture()
def no_figure_drawing():
    """:func:`figures_not_drawn` for one test."""
    with figures_not_drawn():
        yield


@pytest.fixture()
def ds(synthetic_capture, tmp_path):
    """A copy of :func:`synthetic_capture` without its truth, to edit or fit into."""
    d = tmp_path / "ds"
    shutil.copytree(synthetic_capture, d, ignore=shutil.ignore_patterns("truth"))
    return d


class Kill(BaseException):
    """A kill at a pipeline checkpoint: not an Exception, so the run's own error cleanup does
    not run (only what a real kill would skip is skipped)."""


def kill_at(name: str):
    """A ``fit_capture(checkpoint=...)`` hook raising :class:`Kill` at checkpoint `name`."""

    def hook(point: str) -> None:
        if point == name:
            raise Kill(point)

    return hook


# --- Scheduling --------------------------------------------------------------------------------
# `./dev test` runs `pytest -n N --dist loadfile`: xdist hands whole files to the workers. Its
# default order is by number of tests, which is no guide to time here (test_pipeline_models'
# 6 tests fit three captures seven times; test_rig's 17 are mostly one capture and fit), so a
# long file could start last and run alone while the other workers idle. Instead the files go
# longest first (LPT scheduling). FILE_SECONDS: seconds of each file's tests (setup + call +
# teardown, summed from `./dev test --durations=0`: two workers on the 2-core machine, load
# 2-4.5, 2026-12-16 15:35; only their order matters); a file not listed counts as a second a
# test. Stale figures cost balance, never a test.
FILE_SECONDS = {
    "test_readme.py": 128,
    "test_models.py": 128,
    "test_perspective_capture.py": 102,
    "test_photometric.py": 101,
    "test_pipeline_models.py": 81,
    "test_rig.py": 95,
    "test_render.py": 62,
    "test_pipeline.py": 52,
    "test_fit.py": 47,
    "test_perspective_kernels.py": 41,
    "test_native.py": 32,
    "test_ps_native.py": 26,
    "test_fault_review.py": 14,
    "test_fault_resume.py": 28,
    "test_spectral.py": 26,
    "test_shift_reference.py": 21,
    "test_integrity.py": 20,
    "test_reflectance.py": 17,
    "test_metrics_reference.py": 16,
    "test_weave.py": 14,
    "test_preprocess.py": 13,
    "test_raw.py": 12,
    "test_rig_grbl.py": 11,
    "test_render_gpu_views.py": 10,
}


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the order below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items):
    if not hasattr(config, "workerinput"):  # only xdist's workers: a plain run keeps file order
        return
    first: dict[str, int] = {}
    count: dict[str, int] = {}
    for k, it in enumerate(items):
        first.setdefault(it.path.name, k)
        count[it.path.name] = count.get(it.path.name, 0) + 1

    def key(it):
        name = it.path.name
        return (-FILE_SECONDS.get(name, count[name]), first[name])

    # a file's tests stay together and in order; files by descending time, then as collected
    items.sort(key=key)
