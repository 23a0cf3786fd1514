#!/usr/bin/env bash
# The device machine's smoke test, tests/test_gpu_smoke.py: one MJX warp simulation
# (against C MuJoCo), one train step and one plan on the GPU. From the repo root, in an
# environment where emdjax's GPU extras import (jax[cuda12], warp-lang; e.g. after
# installing the .gpusite pieces of scripts/gpu_site_pack.sh, which sets up
# $HOME/gpusite):
#   PYTHONPATH=$HOME/gpusite bash scripts/gpu_smoke.sh
# Extra arguments go to pytest. Where JAX sees no CUDA device this script fails (the
# test file alone would skip).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
python3 -c 'import jax; assert jax.devices("cuda")' 2>/dev/null ||
  { echo "gpu_smoke.sh: error: JAX sees no CUDA device" >&2; exit 2; }
exec python3 -m pytest -q -p no:cacheprovider -m gpu tests/test_gpu_smoke.py "$@"
