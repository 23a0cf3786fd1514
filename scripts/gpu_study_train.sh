#!/usr/bin/env bash
# On the GPU machine, two jobs side by side in the background: the cloth study
# (experiments/cloth_study.py, C MuJoCo on the machine's CPU cores) and the training of
# a configuration on a carried packed dataset (scripts/gpu_train_packed.sh, on the GPU).
# Needs the MuJoCo wheel installed (../shared/gpu/README.md) and .gpudata/packed carried.
#   start:  MODE=start SETTINGS="default;damping=0.03" CONFIG=C4-small TRAIN_S=1100 \
#             bash scripts/gpu_study_train.sh
#   poll:   MODE=poll WAIT_S=540 bash scripts/gpu_study_train.sh
#   fetch:  MODE=fetch DEST=$OUT bash scripts/gpu_study_train.sh   (copies what is ready)
# SETTINGS: ';'-separated --setting values (the first is the reference). STUDY_FLAGS:
# more cloth_study.py flags (e.g. --tasks=60 --screen_tasks=20). WORKERS: study
# processes (default: one per setting, at most the cores less two, at least one). The study's files
# land in $WORK/study, the training's in $WORK/train (gpu_train_packed.sh's WORK) and
# $WORK/export (its DEST: results.tgz and the checkpoint pieces).
set -u
source "$(dirname "${BASH_SOURCE[0]}")/pieces.sh"
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
WORK=${WORK:-/tmp/emdjax_study_train}
MODE=${MODE:?set MODE=start, poll or fetch}
mkdir -p "$WORK/study"
report() {
  echo "--- study ($(date +%T))"
  grep -v "^I1\|^W1" "$WORK/study/cloth_study.log" 2>/dev/null | tail -n 30 | cut -c1-400
  [ -f "$WORK/study/rc" ] && echo "study rc=$(cat "$WORK/study/rc")"
  echo "--- training"
  tail -n 4 "$WORK/train/results/steps.log" 2>/dev/null
  tail -n 2 "$WORK/train/results/train.log" 2>/dev/null | cut -c1-300
}
case "$MODE" in
  start)
    SETTINGS=${SETTINGS:?set SETTINGS, e.g. SETTINGS="default;damping=0.03"}
    args=()
    IFS=';' read -ra list <<< "$SETTINGS"
    for s in "${list[@]}"; do args+=("--setting=$s"); done
    cores=$(nproc)
    spare=$(( cores > 3 ? cores - 2 : 1 ))
    workers=${WORKERS:-$(( ${#list[@]} < spare ? ${#list[@]} : spare ))}
    # JAX in the study's processes (voxelizing) stays on the CPU, off the GPU's memory.
    setsid nohup bash -c 'log=$1/cloth_study.log; shift
      JAX_PLATFORMS=cpu python3 experiments/cloth_study.py "$@" > "$log" 2>&1
      echo $? > "${log%/*}/rc"' _ "$WORK/study" "${args[@]}" --workers="$workers" \
      ${STUDY_FLAGS:-} --out="$WORK/study" --stem=cloth_study < /dev/null > /dev/null 2>&1 &
    if [ -n "${CONFIG:-}" ]; then
      # (bash expands DEST after the WORK assignment before it: name it first.)
      dest="$WORK/export"
      WORK="$WORK/train" DEST="$dest" CONFIG="$CONFIG" TRAIN_S="${TRAIN_S:-600}" \
        setsid nohup bash scripts/gpu_train_packed.sh > "$WORK/train.log" 2>&1 < /dev/null &
    fi
    sleep "${WAIT_S:-60}"
    report
    ;;
  poll)
    end=$(( $(date +%s) + ${WAIT_S:-500} ))
    while [ "$(date +%s)" -lt "$end" ]; do
      [ -f "$WORK/study/rc" ] && { [ -z "${CONFIG:-}" ] || [ -n "$(ls "$WORK/export/ckpt" 2>/dev/null)" ]; } && break
      sleep 10
    done
    report
    ;;
  fetch)
    DEST=${DEST:?set DEST}
    mkdir -p "$DEST"
    tar czf "$DEST/study.tgz" -C "$WORK" study
    [ -f "$WORK/export/results.tgz" ] && cp "$WORK/export/results.tgz" "$DEST/train_results.tgz"
    [ -d "$WORK/export/ckpt" ] && cp -r "$WORK/export/ckpt" "$DEST/"
    report
    ls -la "$DEST" "$DEST/ckpt" 2>/dev/null
    ;;
  *) echo "gpu_study_train: MODE must be start, poll or fetch, got $MODE" >&2; exit 2 ;;
esac
