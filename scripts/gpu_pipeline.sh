#!/usr/bin/env bash
# The full-scale run on one GPU machine, against a wall-clock deadline:
#   1. generate the default dataset (2,900 sequences) with the MJX warp backend, and
#      pack a float16 copy of it in files of <= 15 MiB (to bring it home),
#   2. train CONFIG (default C4) until the deadline leaves only the evaluation time (clean stop:
#      validated and checkpointed, resumable); its best checkpoint goes to export/ckpt,
#   3. Table 3 (prediction), Tables 4/5 (closed-loop planning executed in MJX, plan
#      times), then, while time is left, the planner comparison, the region goal, the
#      grasp-on-cloth rows and the search-budget table (plan quality and GPU latency).
# Usage (from the repo root, with mujoco/mjx/warp importable):
#   DEADLINE_S=1400 WORK=/tmp/emdjax_gpu scripts/gpu_pipeline.sh
# Everything goes to $WORK (logs, dataset, run, results/, export/); $WORK/DONE marks
# the end. GEN_FLAGS and TRAIN_FLAGS add flags to the generator and the trainer (a dry
# run on a tiny cloth: GEN_FLAGS="--grid=5 --num_train=6 ..."; see BUILD_NOTES.md).
# GEN_BACKEND=cpu (with the GEN_FLAGS it was made with) takes a dataset made here with
# C MuJoCo and carried as .gpudata/data.tgz.* (or packed, as .gpudata/packed/):
# complete, it is used as is (the generator checks that its parameters match and
# returns); evaluation still executes plans in MJX warp.
# CONFIG names the configuration to train (default C4). PLANNING=0 stops after the
# checkpoint's export (set EVAL_RESERVE_S to Table 3's time, ~90 s).
# GEN_LIMIT_S caps MJX generation (a measurement of its speed); with
# FALLBACK=1 the carried .gpudata dataset is kept apart in $WORK/fallback/data, and a
# generation cut off by the cap leaves training and evaluation to it (logged).
# A Warp kernel cache carried as .warpcache/warp_cache.tgz.* (scripts/warp_aot.py builds
# one without a GPU, or an earlier run's export) is restored first (it skips ~330 s of
# kernel builds), and this machine's is saved to
# $WORK/export/warp/ after generation; so is a cut-off dataset carried as .gpudata/.
set -u
source "$(dirname "${BASH_SOURCE[0]}")/pieces.sh"
WORK=${WORK:-/tmp/emdjax_gpu}
DEADLINE_S=${DEADLINE_S:-1400}
EVAL_RESERVE_S=${EVAL_RESERVE_S:-330}
BATCH=${BATCH:-512}
PER_KIND=${PER_KIND:-30}
CONFIG=${CONFIG:-C4}
start=$(date +%s)
deadline=$((start + DEADLINE_S))
mkdir -p "$WORK/results" "$WORK/export"
export PYTHONUNBUFFERED=1
# Benchmarks may share the GPU with this pipeline: allocate as needed, not 75 %.
export XLA_PYTHON_CLIENT_PREALLOCATE=false
log() { echo "[$(( $(date +%s) - start ))s] $*" | tee -a "$WORK/pipeline.log"; }
left() { echo $(( deadline - $(date +%s) )); }

log "device: $(nvidia-smi -L 2>/dev/null | head -1)"
# Run from a private copy of the code: later device calls re-send the working tree,
# and a changed file must not reach a pipeline stage that is already under way.
mkdir -p "$WORK/src"
tar cf - --exclude=./.gpuwheels --exclude=./.gpusite --exclude=./.git --exclude=./.venv --exclude=./outputs \
  --exclude=./.scratch --exclude=./data --exclude=./runs . | tar xf - -C "$WORK/src"
cd "$WORK/src"
export PYTHONPATH="$HOME/gpusite:$WORK/src"
if ls .warpcache/warp_cache.tgz.* >/dev/null 2>&1; then
  mkdir -p ~/.cache && cat .warpcache/warp_cache.tgz.* | tar xzf - -C ~/.cache && \
    log "restored the Warp kernel cache"
fi

# A dataset directory carried as .gpudata/data.tgz.* (gpu_wait.sh EXPORT=rawdata of a
# cut-off run) is restored first: the generator resumes it where it stopped.
gdest="$WORK"; [ "${FALLBACK:-0}" = 1 ] && gdest="$WORK/fallback"
if ls .gpudata/data.tgz.* >/dev/null 2>&1 && [ ! -e "$gdest/data" ]; then
  mkdir -p "$gdest" && cat .gpudata/data.tgz.* | tar xzf - -C "$gdest" && \
    log "restored a carried dataset to $gdest/data:" \
      "$(tr -d ' \n' < "$gdest/data/progress.json" | cut -c1-40)"
fi
# A packed float16 copy carried as .gpudata/packed/ (experiments/pack_dataset.py's
# output: the 23 MB a finished GPU generation brings home, gpu_gen_collect.sh) is
# unpacked there instead; complete, the generator checks its parameters and returns.
if [ -f .gpudata/packed/meta.json ] && [ ! -e "$gdest/data" ]; then
  mkdir -p "$gdest" && python3 experiments/pack_dataset.py --unpack --src=.gpudata/packed \
    --dst="$gdest/data" > "$WORK/results/unpack.log" 2>&1 &&
    log "unpacked the carried dataset to $gdest/data: $(tail -n 1 "$WORK/results/unpack.log")"
fi
DATA="$WORK/data"

# Save the Warp kernel cache as soon as this run's first chunk is on disk (every kernel is
# built by then), so a run cut off by the end of the device time still brings it home
# (gpu_wait.sh EXPORT=warp); it is saved again after generation.
save_warp() {
  tar_pieces "$WORK/export/warp/warp_cache.tgz" ~/.cache warp
}
chunks() { grep -o '"chunks_done": *[0-9]*' "$WORK/data/progress.json" 2>/dev/null |
  grep -o '[0-9]*$' || echo 0; }
c0=$(chunks)
(while [ "$(chunks)" -le "$c0" ]; do [ -f "$WORK/DONE" ] && exit 0; sleep 10; done
 save_warp && log "Warp cache saved early: $(du -sh "$WORK/export/warp" | cut -f1); modules" \
   "loaded from it: $(grep -c "(cached)" "$WORK/results/generate.log"), compiled here:" \
   "$(grep -c "(compiled)" "$WORK/results/generate.log")") &
log "generate: batch $BATCH"
# GEN_POOL: chunks of 50 sequences simulated together; the default pools all of them
# (MJX streams every sequence's manipulations through the refilled slots, and each chunk
# is written as soon as it and the ones before it are done).
# A failed run is resumed once (the generator keeps the chunks it wrote and finishes
# the same dataset), while at least half the time is left.
for attempt in 1 2; do
  ${GEN_LIMIT_S:+timeout -s TERM -k 10 $GEN_LIMIT_S} \
  python3 experiments/generate_data.py --out="$WORK/data" --backend="${GEN_BACKEND:-mjx}" \
     --batch_size="$BATCH" \
     ${GEN_POOL:+--pool_chunks=$GEN_POOL} ${GEN_FLAGS:-} >> "$WORK/results/generate.log" 2>&1
  rc=$?
  log "generate (attempt $attempt) rc=$rc $(tail -n 3 "$WORK/results/generate.log" | tr '\n' ' ' |
    tail -c 600)"
  if { [ $rc -eq 124 ] || [ $rc -eq 137 ]; } && [ -n "${GEN_LIMIT_S:-}" ]; then
    # The last progress-bar state is the speed measurement of the cut-off run.
    log "generation cut at GEN_LIMIT_S=${GEN_LIMIT_S}s after $(chunks) chunks:" \
      "$(tr '\r' '\n' < "$WORK/results/generate.log" | grep 'generate:' | tail -n 1)"
    break
  fi
  [ $rc -eq 0 ] || [ "$(left)" -lt $((DEADLINE_S / 2)) ] && break
done
save_warp
log "Warp cache saved: $(du -sh "$WORK/export/warp" | cut -f1)"
if [ $rc -ne 0 ] && [ -f "$WORK/fallback/data/progress.json" ]; then
  DATA="$WORK/fallback/data"
  log "generation rc=$rc: training and evaluation use the carried dataset $DATA"
elif [ $rc -ne 0 ]; then
  # No dataset: nothing below can run (the Warp cache above is still worth keeping).
  log "generation failed: stopping"; touch "$WORK/DONE"; exit 1
else
  python3 experiments/pack_dataset.py --src="$DATA" --dst="$WORK/export/dataset" \
     > "$WORK/results/pack.log" 2>&1
  log "pack rc=$? $(du -sh "$WORK/export/dataset" 2>/dev/null | cut -f1)"
fi

# A benchmark run beside this pipeline may leave its fastest training-step settings in
# $WORK/train_choice (e.g. "--sample_ahead=200"); they change speed only.
choice=$(cat "$WORK/train_choice" 2>/dev/null)
[ -n "$choice" ] && log "training settings from the benchmark: $choice"
budget=$(( $(left) - EVAL_RESERVE_S ))
[ $budget -lt 60 ] && budget=60
log "train $CONFIG for ${budget}s${TRAIN_XLA_FLAGS:+ (XLA_FLAGS=$TRAIN_XLA_FLAGS)}"
# Training, Table 3 and the validation-best checkpoint's export (float32 orbax, in files
# of <= 15 MiB under $WORK/export/ckpt; at home:
#   cat ckpt/C4_best.tgz.* | tar xzf - -C runs/C4   (then load_run("runs/C4") works)
# are the one-call training script's stages, with the pipeline's intervals.
# TRAIN_XLA_FLAGS: XLA flags for training only (e.g. command buffers a flag sweep found
# faster); generation and evaluation keep the environment's.
DATA="$DATA" WORK="$WORK" DEST="$WORK/export" CONFIG="$CONFIG" TRAIN_S="$budget" \
  EVAL_SPLITS=test,train EVAL_EVERY=2500 CKPT_EVERY=2500 LOG_EVERY=500 RESULTS_TGZ=0 \
  TRAIN_FLAGS="$choice ${TRAIN_FLAGS:-}" bash scripts/gpu_train_packed.sh \
  > "$WORK/results/train_stage.log" 2>&1
log "train and evaluate prediction rc=$? $(grep -E 'train rc|evaluate prediction rc' \
  "$WORK/results/steps.log" 2>/dev/null | cut -c1-300 | tr '\n' ' ')"
log "checkpoint exported: $(du -sh "$WORK/export/ckpt" 2>/dev/null | cut -f1)"

if [ "${PLANNING:-1}" = 0 ]; then
  # PLANNING=0: the planning tables are left to another machine (e.g. C MuJoCo on a
  # CPU, from the exported checkpoint); training gets their reserve.
  log "planning stages skipped (PLANNING=0)"; log "done"; touch "$WORK/DONE"; exit 0
fi
log "evaluate planning ($PER_KIND per kind, executed in MJX warp)"
python3 experiments/evaluate_planning.py --data="$DATA" --runs="$WORK/runs/$CONFIG" \
   --planners=latent,voxel --splits=test --per_kind="$PER_KIND" --backend=mjx \
   --batch_size="$PER_KIND" --out="$WORK/results" > "$WORK/results/eval_planning.log" 2>&1
log "evaluate planning rc=$?"

if [ -f experiments/compare_planners.py ] && [ "$(left)" -gt 150 ]; then
  log "compare planners"
  python3 experiments/compare_planners.py --data="$DATA" --runs="$WORK/runs/$CONFIG" \
     --per_kind="$PER_KIND" --backend=mjx --batch_size="$PER_KIND" --out="$WORK/results" \
     > "$WORK/results/compare_planners.log" 2>&1
  log "compare planners rc=$?"
fi
if [ -f experiments/region_goal.py ] && [ "$(left)" -gt 60 ]; then
  log "region goal"
  python3 experiments/region_goal.py --data="$DATA" --runs="$WORK/runs/$CONFIG" \
     --backend=mjx --batch_size=1 --steps=1 --out="$WORK/results/region_goal" \
     > "$WORK/results/region_goal.log" 2>&1
  log "region goal rc=$?"
fi
if [ "$(left)" -gt 90 ]; then
  log "evaluate planning with the grasp-on-cloth cost (weight ${GRASP_W:-10})"
  python3 experiments/evaluate_planning.py --data="$DATA" --runs="$WORK/runs/$CONFIG" \
     --planners=latent --splits=test --per_kind="$PER_KIND" --backend=mjx \
     --batch_size="$PER_KIND" --baselines=nothing --time_plans=0 --figures=2 \
     --grasp_on_cloth="${GRASP_W:-10}" --stem=table4_grasp --out="$WORK/results" \
     > "$WORK/results/eval_planning_grasp.log" 2>&1
  log "evaluate planning with grasp rc=$?"
fi
if [ -f experiments/search_budget.py ] && [ "$(left)" -gt 120 ]; then
  log "search budget (plan quality vs iRprop- instances x iterations, GPU latency)"
  python3 experiments/search_budget.py --data="$DATA" --run="$WORK/runs/$CONFIG" \
     --budgets=10x100,10x40,40x30,40x40 --kinds=1-0,2-0,3-0 --per_kind="$PER_KIND" \
     --time_plans=10 --out="$WORK/results" > "$WORK/results/search_budget.log" 2>&1
  log "search budget rc=$?"
fi
log "done"
touch "$WORK/DONE"
