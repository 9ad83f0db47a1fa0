#!/usr/bin/env bash
# The fit, photometric-stereo and spectral benchmarks on one GPU, sized to finish in under
# 5 minutes on an H100-class card, for the first time a GPU is available:
#
#     benchmarks/bench_gpu.sh            # writes benchmarks/results/{fit,ps,spectral}.json
#
# Needs a CUDA build of jaxlib (pip install -U "jax[cuda12]"); the kernels are the same code,
# placed on jax.devices("gpu")[0] by JAX's default device. Stops at once when no GPU is seen.
# The SciPy loop and the CPU baselines in bench_fit keep running on the host (they are the
# baselines of the same run); the flagged child process of bench_fit sets a CPU-only XLA flag,
# which is harmless on GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
"$PY" - <<'PYEOF'
import sys
import jax
gpus = [d for d in jax.devices() if d.platform == "gpu"]
if not gpus:
    sys.exit(f"bench_gpu.sh: no GPU visible to JAX (devices: {jax.devices()}); install jax[cuda12]")
print(f"GPU: {gpus[0].device_kind}, jax {jax.__version__}")
PYEOF
export XLA_PYTHON_CLIENT_PREALLOCATE=false
t0=$SECONDS
# fit: 10^6 pixels in 2^18-pixel chunks (a GPU-sized call); the baselines stay small
timeout 150 "$PY" benchmarks/bench_fit.py --pixels 1000000 --scipy-pixels 500 \
    --baseline-pixels 20000 --repeat 2 --max-scaling-pixels 1000000 --chunk 262144
timeout 60 "$PY" benchmarks/bench_ps.py
timeout 60 "$PY" benchmarks/bench_spectral.py --size 4096 --repeat 2
echo "bench_gpu.sh: done in $((SECONDS - t0)) s"
