#!/usr/bin/env bash
# Times the C4 training step and the 3-step plan under several XLA GPU flag sets (CUDA
# graphs / command buffers: both workloads are bound by kernel launches on an H100,
# BUILD_NOTES.md). One process per flag set; JSON rows go to stdout and,
# with DEST set, to $DEST/flag_sweep.jsonl, each tagged with its XLA_FLAGS.
#   DEST=$OUT PER_RUN_S=45 scripts/gpu_flag_sweep.sh   (at most 225 + 270 s per flag set)
# Needs no MuJoCo (the benchmark's train and plan tasks use synthetic voxels).
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
PER_RUN_S=${PER_RUN_S:-60}
DEST=${DEST:-}
# Default: XLA's own flags only. Measured alternatives (BUILD_NOTES.md): the
# command-buffer variants left planning as fast and made training slower (H100);
# Triton GEMM fusion for every GEMM changed training and the 10-instance search by
# < 0.5 % and saved 5 % at 40 instances (H100):
#   FLAG_SETS="default|--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
#   FLAG_SETS="default|--xla_gpu_triton_gemm_any=true"
FLAG_SETS=${FLAG_SETS:-"default"}
# The C4 step with its untested levers for issue 5's 15 minutes: the failure rows'
# off-cloth points found without a data-dependent while loop
# (PerfConfig.candidate_search "all", the GPU default; XLA:GPU reads a while loop's
# condition on the host every iteration), and the batches of a whole call drawn in one
# vmap before its steps (PerfConfig.sample_ahead; the sampler was 0.30 of 1.71 ms on
# an H200). Rows per sample_ahead: flat parameters with M's biases folded, flat
# without, the tree.
# bfloat16 (1.11x on an H200): TRAIN_TASK="... --compute_dtype=float32,bfloat16". The
# parameters carried as one flat vector (PerfConfig.flat_params; 192.6 launches per
# step by the deviceless H100 count against the tree's 261) against the tree
# (--flat_params=0); candidate_search "loop" is left out (add it with
# --candidate_search=all,loop). M's biases folded into its stacked kernels
# (PerfConfig.fold_biases, the default; 183.7 launches) against kept apart (192.6);
# it acts only with flat_params, so the tree rows are not repeated. Six compiles:
# TRAIN_RUN_S (default 5 PER_RUN_S; rows print as they finish).
TRAIN_TASK=${TRAIN_TASK:-"--task=train --steps_per_call=200 --repeats=2 --compute_dtype=float32 --sample_ahead=0,200 --candidate_search=all --flat_params=1,0 --fold_biases=1,0"}
TRAIN_RUN_S=${TRAIN_RUN_S:-$((5 * PER_RUN_S))}
# The paper's search budget and the shorter ones that fit issue 6's 20 ms for a 3-step
# plan by an H100 fit (3.7 ms + 0.42 ms per iteration at 10 instances, ~0.50 at 40):
# 10x40 measured 20.4 ms there; 40x30 is projected at 18.7 ms.
# experiments/search_budget.py measures what a budget costs in plan quality. Each at
# check_every 1 (the default) and 10 (one device->host stop test per 10 iterations),
# in float32 (bfloat16 made plans 1.2x faster on an H200: add it with
# --compute_dtype=float32,bfloat16). Reverse mode only (forward mode gained
# 1.05-1.14x at n = 3). Each combination compiles a plan and a plan_batch: PLAN_RUN_S
# (default 6 PER_RUN_S).
# M's kernels stacked once before the search loop (emd.prepare; 114 instead of 132
# launches per 3-step iteration by the deviceless H100 count) against stacking them
# in every iteration (--prepare=0), in one process on one device.
PLAN_TASK=${PLAN_TASK:-"--task=plan --plan_lengths=3 --plan_patience=100 --plan_batch=256 --repeats=3 --grad_mode=reverse --compute_dtype=float32 --plan_budgets=10x100,40x30,10x40 --plan_check_every=1,10 --prepare=1,0"}
PLAN_RUN_S=${PLAN_RUN_S:-$((6 * PER_RUN_S))}
# The device's own compiled programs, counted (emdjax/bench/hlo.py; no timing): launches per
# training step and per planner iteration, to set against the deviceless H100 counts
# of BUILD_NOTES.md (compiled without the device's autotuning). Runs once,
# with XLA's default flags, after the timed tasks; KERNELS_TASK="" skips it.
KERNELS_TASK=${KERNELS_TASK-"--task=kernels --target=local --grid=21 --steps_per_call=200 --compute_dtype=float32 --sample_ahead=0,200 --flat_params=1,0 --plan_lengths=3 --grad_mode=reverse,forward --plan_check_every=1"}
KERNELS_RUN_S=${KERNELS_RUN_S:-$((2 * PER_RUN_S))}
out=${DEST:+$DEST/flag_sweep.jsonl}
IFS='|' read -r -a sets <<< "$FLAG_SETS"
for f in "${sets[@]}"; do
  flags=$f; [ "$f" = "default" ] && flags=""
  for task in "$TRAIN_TASK" "$PLAN_TASK"; do
    limit=$TRAIN_RUN_S; [ "$task" = "$PLAN_TASK" ] && limit=$PLAN_RUN_S
    XLA_FLAGS="$flags" timeout "$limit" python3 experiments/benchmark.py $task 2>/dev/null |
      grep '^{' | python3 -c '
import json, sys
for line in sys.stdin:
  row = json.loads(line); row["xla_flags"] = sys.argv[1]; print(json.dumps(row), flush=True)
' "$f" | tee -a "${out:-/dev/null}"
  done
done
if [ -n "$KERNELS_TASK" ]; then
  timeout "$KERNELS_RUN_S" python3 experiments/benchmark.py $KERNELS_TASK 2>/dev/null |
    grep '^{' | tee -a "${out:-/dev/null}"
fi
