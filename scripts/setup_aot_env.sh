#!/usr/bin/env bash
# Creates ./.aotvenv: emdjax with the tested pins plus JAX's CUDA plugin of the same
# JAX version, for compiling GPU programs on a machine without a GPU (the kernel
# counts of `experiments/benchmark.py --task=kernels --target=h100`, emdjax/bench/hlo.py).
# The CUDA wheels are ~3 GB; nothing here needs a GPU or a driver.
# Prints the command prefix to use on its last line.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
VENV=.aotvenv EXTRAS="" "$root/scripts/setup_env.sh" > /dev/null
cd "$root"
jax_version=$(.aotvenv/bin/python -c "import jax; print(jax.__version__)")
if ! .aotvenv/bin/python -c "import jax_plugins.xla_cuda12" 2> /dev/null; then
  .aotvenv/bin/python -m pip install -q -c constraints.txt "jax[cuda12]==$jax_version"
fi
echo "JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1 JAX_PLATFORMS=cpu $root/.aotvenv/bin/python"
