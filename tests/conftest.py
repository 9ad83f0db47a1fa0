"""Suite-wide fixtures.

Real measured data live outside the repository: ``$SILKJAX_DATA`` (default ``../shared/data``
beside the checkout). Tests that need them skip with the reason when the folder is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from silkjax_cli.xla import tune_xla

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


@pytest.fixture(scope="session")
def synthetic_fit(synthetic_capture, tmp_path_factory):
    """`silkjax fit` of :func:`synthetic_capture` in 4 tiles: (folder, summary, printed lines)."""
    from silkjax.pipeline import FitSettings, fit_capture

    out = tmp_path_factory.mktemp("fit") / "out"
    lines: list[str] = []
    summary = fit_capture(
        synthetic_capture, out, FitSettings(tile_rows=SYNTHETIC_TILE_ROWS), echo=lines.append
    )
    return out, summary, lines
