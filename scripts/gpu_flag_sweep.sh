#!/usr/bin/env bash
# Times the C4 training step and the 3-step plan under several XLA GPU flag sets (CUDA
# graphs / command buffers: both workloads are bound by kernel launches on an H100,
# BUILD_NOTES.md "Session 4"). One process per flag set; JSON rows go to stdout and,
# with DEST set, to $DEST/flag_sweep.jsonl, each tagged with its XLA_FLAGS.
#   DEST=$OUT PER_RUN_S=60 scripts/gpu_flag_sweep.sh   (about 2 x (60 + 120) s)
# Needs no MuJoCo (the benchmark's train and plan tasks use synthetic voxels).
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
PER_RUN_S=${PER_RUN_S:-60}
DEST=${DEST:-}
# Defaults: XLA's own flags, and Triton GEMM fusion for every GEMM (it can fuse M's
# bias + tanh + residual and their backward into the GEMM kernels: fewer launches). The
# command-buffer variants left planning as fast and made training slower on an H100
# (BUILD_NOTES.md, session 5):
#   FLAG_SETS="default|--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
FLAG_SETS=${FLAG_SETS:-"default|--xla_gpu_triton_gemm_any=true"}
TRAIN_TASK=${TRAIN_TASK:-"--task=train --conv_impl=gemm --steps_per_call=200 --repeats=2"}
# The paper's search budget and two shorter ones (experiments/search_budget.py measures
# what they cost in plan quality).
# Reverse mode only (forward mode gained 1.05-1.14x at n = 3, sessions 5-6). Each
# (budget, mode) compiles a plan and a plan_batch: PLAN_RUN_S (default 2 PER_RUN_S).
PLAN_TASK=${PLAN_TASK:-"--task=plan --plan_lengths=3 --plan_patience=100 --plan_batch=256 --repeats=3 --grad_mode=reverse --plan_budgets=10x100,10x40,40x40"}
PLAN_RUN_S=${PLAN_RUN_S:-$((2 * PER_RUN_S))}
out=${DEST:+$DEST/flag_sweep.jsonl}
IFS='|' read -r -a sets <<< "$FLAG_SETS"
for f in "${sets[@]}"; do
  flags=$f; [ "$f" = "default" ] && flags=""
  for task in "$TRAIN_TASK" "$PLAN_TASK"; do
    limit=$PER_RUN_S; [ "$task" = "$PLAN_TASK" ] && limit=$PLAN_RUN_S
    XLA_FLAGS="$flags" timeout "$limit" python3 experiments/benchmark.py $task 2>/dev/null |
      grep '^{' | python3 -c '
import json, sys
for line in sys.stdin:
  row = json.loads(line); row["xla_flags"] = sys.argv[1]; print(json.dumps(row), flush=True)
' "$f" | tee -a "${out:-/dev/null}"
  done
done
