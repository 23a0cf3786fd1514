#!/usr/bin/env bash
# One device call that needs no MuJoCo: train a configuration (C4) on a dataset carried
# packed (experiments/pack_dataset.py's float16 copy; the default dataset is 23 MB, so
# it fits the device tool's 64 MiB carry), score Table 3 on it, and bring the results
# and the validation-best checkpoint home.
#   TRAIN_S=180 DEST=$OUT bash scripts/gpu_train_packed.sh   (carry .gpudata/packed)
# Writes to DEST:
#   results.tgz          logs, metrics.jsonl, curves.png, table3.* and device.txt; written
#                        after training and again after evaluation, so a call cut off by
#                        its limit still brings the training's numbers home
#   ckpt/C4_best.tgz.*   the validation-best checkpoint in <= 15 MiB pieces (C4 is ~63
#                        MiB: four full pieces and one small one); at home:
#                        mkdir -p runs/C4_gpu && cat ckpt/C4_best.tgz.* | tar xzf - -C runs/C4_gpu
# Settings: PACKED (default .gpudata/packed), WORK (/tmp/emdjax_train), CONFIG (C4),
# TRAIN_S (training wall-clock limit, the trainer's clean stop), EVAL_SPLITS
# (test,train), TRAIN_FLAGS (extra train.py flags; they come last, so they win),
# EVAL_EVERY / CKPT_EVERY / LOG_EVERY (10000 / 10000 / 2000 batches), TRAIN_XLA_FLAGS
# (XLA_FLAGS for training only), DATA (a dataset directory used as it is instead of
# unpacking PACKED), RESULTS_TGZ (1; 0 leaves the results in $WORK/results only) and
# LAST (1: also DEST/last/CONFIG_last.tgz.*, the newest periodic checkpoint; at home
# unpack both into one run directory, then scripts/gpu_run_pack.sh carries it back).
# scripts/gpu_pipeline.sh runs its training stage through this script (DATA, 2,500-batch
# intervals, RESULTS_TGZ=0, DEST=$WORK/export).
# A second call on the same warm machine resumes the run in $WORK (same flags). RESUME
# (a directory of a run's pieces, scripts/gpu_run_pack.sh's $HOME/carried_run) resumes a
# run brought home from an earlier machine: unpacked into the run directory first.
set -u
source "$(dirname "${BASH_SOURCE[0]}")/pieces.sh"
cd "$(dirname "$0")/.."
PACKED=${PACKED:-.gpudata/packed}
WORK=${WORK:-/tmp/emdjax_train}
CONFIG=${CONFIG:-C4}
TRAIN_S=${TRAIN_S:-180}
EVAL_SPLITS=${EVAL_SPLITS:-test,train}
DEST=${DEST:?set DEST, e.g. DEST=\$OUT}
DATA=${DATA:-}
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
if [ -n "$DATA" ] && [ ! -f "$DATA/meta.json" ]; then
  echo "gpu_train_packed: DATA=$DATA is not a dataset directory (no meta.json)" >&2
  exit 2
elif [ -z "$DATA" ] && [ ! -f "$PACKED/meta.json" ]; then
  echo "gpu_train_packed: no packed dataset at $PACKED (experiments/pack_dataset.py" \
    "--src=DATASET --dst=$PACKED, then carry it)" >&2
  exit 2
fi
run="$WORK/runs/$CONFIG"
if [ -n "${RESUME:-}" ] && [ ! -d "$run/checkpoints" ]; then
  want=$(cat "$RESUME/count" 2>/dev/null || echo "?")
  have=$(ls "$RESUME" 2>/dev/null | grep -c '^run\.tgz\.' || true)
  if [ "$have" != "$want" ]; then
    echo "gpu_train_packed: RESUME=$RESUME holds $have of $want pieces of the run" >&2
    exit 2
  fi
fi
R="$WORK/results"
mkdir -p "$R" "$DEST"
start=$(date +%s)
say() { echo "[$(( $(date +%s) - start ))s] $*" | tee -a "$R/steps.log"; }
pack_results() { [ "${RESULTS_TGZ:-1}" = 0 ] || tar czf "$DEST/results.tgz" -C "$R" .; }
nvidia-smi --query-gpu=name,memory.total --format=csv > "$R/device.txt" 2>/dev/null ||
  python3 -c "import jax; print(jax.devices()[0].device_kind)" > "$R/device.txt" 2>&1
say "device: $(tail -n 1 "$R/device.txt")"
if [ -z "$DATA" ]; then
  DATA="$WORK/data"
  if [ ! -f "$DATA/meta.json" ]; then
    python3 experiments/pack_dataset.py --unpack --src="$PACKED" --dst="$DATA" \
      > "$R/unpack.log" 2>&1
    say "unpack rc=$? $(tail -n 1 "$R/unpack.log" | cut -c1-200)"
  fi
fi
if [ -n "${RESUME:-}" ] && [ ! -d "$run/checkpoints" ]; then
  mkdir -p "$run" && cat "$RESUME"/run.tgz.* | tar xzf - -C "$run"
  say "carried run unpacked: $(ls "$run/checkpoints/last" | tr '\n' ' ')"
fi
XLA_FLAGS="${TRAIN_XLA_FLAGS:-${XLA_FLAGS:-}}" \
  python3 experiments/train.py --config="$CONFIG" --data="$DATA" --workdir="$run" \
  --time_limit_s="$TRAIN_S" --eval_every="${EVAL_EVERY:-10000}" \
  --checkpoint_every="${CKPT_EVERY:-10000}" --log_every="${LOG_EVERY:-2000}" \
  --progress=false ${TRAIN_FLAGS:-} > "$R/train.log" 2>&1
rc=$?
say "train rc=$rc $(tail -n 2 "$R/train.log" | tr '\n' ' ' | cut -c1-400)"
cp "$run/metrics.jsonl" "$run/curves.png" "$R/" 2>/dev/null
pack_results
[ $rc -eq 0 ] || exit $rc
python3 experiments/evaluate_prediction.py --data="$DATA" --runs="$run" \
  --splits="$EVAL_SPLITS" --out="$R" --overwrite > "$R/eval_prediction.log" 2>&1
rc=$?
say "evaluate prediction rc=$rc"
cat "$R/table3.md" 2>/dev/null | head -30
pack_results
tar_pieces "$DEST/ckpt/${CONFIG}_best.tgz" "$run" checkpoints/best metrics.jsonl
if [ "${LAST:-0}" = 1 ]; then
  # The newest periodic checkpoint too, for resuming on another machine (its own folder:
  # C4's two checkpoints are 10 pieces, over one call's 8 files; fetch them apart).
  tar_pieces "$DEST/last/${CONFIG}_last.tgz" "$run" "checkpoints/last/$(newest_step "$run")"
fi
say "checkpoint: $(du -sh "$DEST/ckpt" | cut -f1) in $(ls "$DEST/ckpt" | wc -l) pieces"
exit $rc
