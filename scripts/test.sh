#!/usr/bin/env bash
# Installs emdjax into ./.venv (first run only) and runs a test tier in 2 worker
# processes (pytest-xdist): with no arguments the default tier (every module, slow tests
# left out), with -m slow the slow tier.
# Extra arguments go to pytest, e.g. ./scripts/test.sh -k voxel, ./scripts/test.sh -m slow,
# ./scripts/test.sh -n 0 tests/test_voxel.py (one process). TEST_WORKERS sets the count.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
python=$(./scripts/setup_env.sh | tail -n 1)
# pytest exits 5 when no test ran, so an empty tier fails here too.
exec "$python" -m pytest -q -n "${TEST_WORKERS:-2}" --dist worksteal "$@"
