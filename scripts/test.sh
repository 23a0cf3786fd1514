#!/usr/bin/env bash
# Installs emdjax into ./.venv (first run only) and runs the test suite.
# Extra arguments go to pytest, e.g. ./scripts/test.sh -k voxel
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
python=$(./scripts/setup_env.sh | tail -n 1)
# pytest exits 5 when no test ran, so an empty suite fails here too.
exec "$python" -m pytest -q "$@"
