"""XLA settings the edges (the CLI, the benchmarks, the test suite) apply before JAX is imported.

The library never sets them: a user importing silkjax keeps their own XLA configuration.

``--xla_cpu_experimental_ynn_fusion_type=`` (empty) turns off XLA:CPU's experimental YNNPACK
fusions. Measured on the 2-core CI machine with jax 0.10 (benchmarks/README.md), the
Torrance–Sparrow fit is 5–10x faster without them (its per-pixel reductions over the
configuration axis run slowly through the YNN path). The flag is harmless on GPU.
"""

from __future__ import annotations

import os
import sys

FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=",)


def tune_xla() -> bool:
    """Append silkjax's XLA flags to ``XLA_FLAGS`` unless the user set the same option, or set
    ``SILKJAX_XLA_DEFAULTS=1`` to keep XLA's defaults. Returns False (and changes nothing) when
    JAX was already imported, since XLA reads the flags once."""
    if os.environ.get("SILKJAX_XLA_DEFAULTS") == "1" or "jax" in sys.modules:
        return False
    current = os.environ.get("XLA_FLAGS", "")
    add = [f for f in FLAGS if f.split("=")[0] not in current]
    if add:
        os.environ["XLA_FLAGS"] = " ".join([current, *add]).strip()
    return True
