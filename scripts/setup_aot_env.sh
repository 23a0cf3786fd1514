#!/usr/bin/env bash
# Creates ./.aotvenv: emdjax with the tested pins plus JAX's CUDA plugin of the same
# JAX version, for compiling GPU programs on a machine without a GPU (the kernel
# counts of `experiments/benchmark.py --task=kernels --target=h100`, emdjax/hlo.py).
# The CUDA wheels are ~3 GB; nothing here needs a GPU or a driver.
# Prints the environment to use on its last line.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
py=${PYTHON:-python3}
if [ ! -x .aotvenv/bin/python ]; then
  "$py" -m venv .aotvenv
fi
stamp=.aotvenv/.emdjax-installed
want=$(cat pyproject.toml constraints.txt | cksum)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  .aotvenv/bin/python -m pip install -q --upgrade pip
  .aotvenv/bin/python -m pip install -q -c constraints.txt -e .
  jax_version=$(.aotvenv/bin/python -c "import jax; print(jax.__version__)")
  .aotvenv/bin/python -m pip install -q -c constraints.txt "jax[cuda12]==$jax_version"
  echo "$want" > "$stamp"
fi
echo "JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1 JAX_PLATFORMS=cpu $root/.aotvenv/bin/python"
