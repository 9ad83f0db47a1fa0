"""Suite-wide fixtures.

Real measured data live outside the repository: ``$SILKJAX_DATA`` (default ``../shared/data``
beside the checkout). Tests that need them skip with the reason when the folder is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from cli.xla import tune_xla

tune_xla()  # the suite runs with the CLI's XLA settings (set before any test imports JAX)

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SILKJAX_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.skip(
            f"real data folder {DATA} not found (set SILKJAX_DATA to the shared data folder)"
        )
    return DATA
