"""Shared by the benchmark scripts: where results go and what machine made them."""

from __future__ import annotations

import json
import os
import platform


def write_results(name: str, result: dict) -> str:
    """Add the machine description to `result`, write ``benchmarks/results/NAME.json``, return
    its path."""
    import jax

    result = dict(result)
    result["machine"] = {
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "device": str(jax.devices()[0]),
    }
    folder = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"{name}.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=2)
    return path
