#!/usr/bin/env bash
# Installs emdjax into ./.venv (first run only) and runs the small end-to-end job on
# the CPU: generate a small cloth dataset, train a small model, plan to goals, print
# the errors and write pictures. Extra arguments go to experiments/quickstart.py.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
python=$(./scripts/setup_env.sh | tail -n 1)
exec "$python" experiments/quickstart.py "$@"
