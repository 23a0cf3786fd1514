#!/usr/bin/env bash
# The full-scale run on one GPU machine, against a wall-clock deadline:
#   1. generate the default dataset (2,900 sequences) with the MJX warp backend,
#   2. train C4 until the deadline leaves only the evaluation time,
#   3. Table 3 (prediction), Tables 4/5 (closed-loop planning, plan latency).
# Usage (from the repo root, with mujoco/mjx/warp importable):
#   DEADLINE_S=1000 WORK=/tmp/emdjax_gpu scripts/gpu_pipeline.sh
# Everything goes to $WORK (logs, dataset, run, results/); $WORK/DONE marks the end.
set -u
WORK=${WORK:-/tmp/emdjax_gpu}
DEADLINE_S=${DEADLINE_S:-1000}
EVAL_RESERVE_S=${EVAL_RESERVE_S:-240}
BATCH=${BATCH:-725}
PER_KIND=${PER_KIND:-20}
start=$(date +%s)
deadline=$((start + DEADLINE_S))
mkdir -p "$WORK/results"
export PYTHONUNBUFFERED=1
log() { echo "[$(( $(date +%s) - start ))s] $*" | tee -a "$WORK/pipeline.log"; }
py() { python3 "$@"; }

log "device: $(nvidia-smi -L 2>/dev/null | head -1)"
# A Warp kernel cache carried from an earlier machine skips ~330 s of kernel builds.
if [ -f "${WARP_CACHE_IN:-.warpcache/warp_cache.tgz}" ]; then
  mkdir -p ~/.cache && tar xzf "${WARP_CACHE_IN:-.warpcache/warp_cache.tgz}" -C ~/.cache
  log "restored the Warp kernel cache"
fi
log "generate: batch $BATCH"
py experiments/generate_data.py --out="$WORK/data" --backend=mjx --batch_size="$BATCH" \
   --progress=false > "$WORK/results/generate.log" 2>&1
log "generate rc=$? $(tail -n 3 "$WORK/results/generate.log" | tr '\n' ' ')"
# Save the Warp kernel cache (bring it back under $OUT, carry it as .warpcache/).
tar czf "$WORK/warp_cache.tgz" -C ~/.cache warp 2>/dev/null && \
  log "Warp cache saved: $(du -h "$WORK/warp_cache.tgz" | cut -f1)"

left=$((deadline - $(date +%s) - EVAL_RESERVE_S))
[ $left -lt 60 ] && left=60
log "train C4 for ${left}s"
timeout --signal=INT "$left" python3 experiments/train.py --config=C4 --data="$WORK/data" \
   --workdir="$WORK/runs/C4" --eval_every=5000 --checkpoint_every=5000 --log_every=1000 \
   --progress=false > "$WORK/results/train.log" 2>&1
log "train rc=$? $(tail -n 2 "$WORK/results/train.log" | tr '\n' ' ')"
cp "$WORK/runs/C4/metrics.jsonl" "$WORK/runs/C4/curves.png" "$WORK/results/" 2>/dev/null

log "evaluate prediction"
py experiments/evaluate_prediction.py --data="$WORK/data" --runs="$WORK/runs/C4" \
   --splits=test,train --out="$WORK/results" > "$WORK/results/eval_prediction.log" 2>&1
log "evaluate prediction rc=$?"

log "plan benchmark"
py experiments/benchmark.py --task=plan --workdir="$WORK/runs/C4" --plan_batch=64,256 \
   --repeats=5 --out="$WORK/results/bench_plan.json" > "$WORK/results/bench_plan.log" 2>&1
py experiments/benchmark.py --task=plan --workdir="$WORK/runs/C4" --mode=voxel \
   --plan_batch=64 --repeats=5 --out="$WORK/results/bench_plan_voxel.json" \
   >> "$WORK/results/bench_plan.log" 2>&1
log "plan benchmark rc=$?"

log "evaluate planning ($PER_KIND per kind, C MuJoCo on the host's CPUs)"
py experiments/evaluate_planning.py --data="$WORK/data" --runs="$WORK/runs/C4" \
   --planners=latent,voxel --splits=test --per_kind="$PER_KIND" --backend=cpu \
   --out="$WORK/results" > "$WORK/results/eval_planning.log" 2>&1
log "evaluate planning rc=$?"

if [ $(( deadline - $(date +%s) )) -gt 90 ]; then
  log "train benchmark"
  py experiments/benchmark.py --task=train --steps_per_call=200 --repeats=3 \
     --out="$WORK/results/bench_train.json" > "$WORK/results/bench_train.log" 2>&1
  log "train benchmark rc=$?"
fi
log "done"
touch "$WORK/DONE"
