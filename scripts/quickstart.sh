#!/usr/bin/env bash
# Installs emdjax into ./.venv (first run only) and runs the main job on the CPU: the
# pretrained model shipped in emdjax/pretrained_models plans the common folds and two
# dataset tasks closed loop in C MuJoCo, prints the errors beside doing nothing and the
# scripted actions, and writes pictures and a GIF (outputs/quickstart).
# --from_scratch runs the small end-to-end job instead: generate a small cloth dataset,
# train a small model, plan. Extra arguments go to experiments/quickstart.py.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
python=$(./scripts/setup_env.sh | tail -n 1)
exec "$python" experiments/quickstart.py "$@"
