"""`CHROMA_MIN` (where the pipeline switches from robust grey to SUV photometric stereo) against
the synthetic data it was chosen on (``benchmarks/choose_chroma_min.py``; the real DiLiGenT
ball and cat in ``test_photometric.py`` are the held-out check). A smaller draw than the
benchmark's (one seed, 4000 pixels a scene), so the assertion has a margin."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import numpy as np

from silkjax.pipeline import CHROMA_MIN


def _bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "choose_chroma_min.py"
    spec = importlib.util.spec_from_file_location("choose_chroma_min", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_chroma_min_is_near_the_best_threshold_on_synthetic_spheres():
    b = _bench()
    ts = np.asarray(b.THRESHOLDS)
    score = np.zeros(len(ts))
    at = np.zeros(1)
    for br, noise in itertools.product(b.REGIMES.values(), b.NOISE.values()):
        chroma, er, es = b.measure(b.lights_capture(), 4000, 7, br, noise)
        score += [np.where(chroma >= t, es, er).mean() for t in ts]
        at += np.where(chroma >= CHROMA_MIN, es, er).mean()
    # within 5 % of the best threshold on the grid, and clearly better than either extreme
    assert at[0] <= 1.05 * score.min(), (CHROMA_MIN, at, dict(zip(ts, score)))
    assert at[0] < 0.85 * score[0] and at[0] < 0.9 * score[-1], (at, score[0], score[-1])
