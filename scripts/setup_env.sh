#!/usr/bin/env bash
# Creates ./.venv (if missing) and installs emdjax with the tested pins.
# Usage: source-free; prints the venv's python path on its last line.
# VENV (default .venv) and EXTRAS (default test,warp) choose another environment,
# e.g. scripts/setup_aot_env.sh's.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
py=${PYTHON:-python3}
venv=${VENV:-.venv}
extras=${EXTRAS-test,warp}
if [ ! -x "$venv/bin/python" ]; then
  "$py" -m venv "$venv"
fi
stamp=$venv/.emdjax-installed
want=$( (cat pyproject.toml constraints.txt; echo "$extras") | cksum)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  "$venv/bin/python" -m pip install -q --upgrade pip
  "$venv/bin/python" -m pip install -q -c constraints.txt -e ".${extras:+[$extras]}"
  echo "$want" > "$stamp"
fi
echo "$root/$venv/bin/python"
