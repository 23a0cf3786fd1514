#!/usr/bin/env bash
# On the GPU machine: the cloth study (experiments/cloth_study.py, C MuJoCo on the
# machine's CPU cores, one setting per worker), then scripts/gpu_pipeline.sh started in
# the background with the setting the study chose (its CHOSEN_FLAGS line) as GEN_FLAGS,
# so the dataset is generated with it on the GPU.
#   SETTINGS="damping=0;damping=0.03" WORK=/tmp/emdjax_gpu CONFIG=C4-small \
#     DEADLINE_S=1200 bash scripts/gpu_study_pipeline.sh
# SETTINGS: ';'-separated --setting values (the first is the reference). STUDY_FLAGS:
# more cloth_study.py flags. The study's table lands in $WORK/results/ (so gpu_wait.sh
# brings it home) and the pipeline's log in $WORK/pipeline.log.
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
WORK=${WORK:-/tmp/emdjax_gpu}
SETTINGS=${SETTINGS:?set SETTINGS, e.g. SETTINGS="damping=0;damping=0.03"}
mkdir -p "$WORK/results"
args=()
IFS=';' read -ra list <<< "$SETTINGS"
for s in "${list[@]}"; do args+=("--setting=$s"); done
workers=${WORKERS:-${#list[@]}}
start=$(date +%s)
# The study is C MuJoCo; its JAX work (voxelizing) stays on the CPU, so that its worker
# processes do not each claim most of the GPU's memory.
JAX_PLATFORMS=cpu python3 experiments/cloth_study.py "${args[@]}" --workers="$workers" ${STUDY_FLAGS:-} \
  --out="$WORK/results" --stem=cloth_study > "$WORK/results/cloth_study.log" 2>&1
rc=$?
echo "cloth study rc=$rc in $(( $(date +%s) - start ))s"
grep -v "^I1\|^W1" "$WORK/results/cloth_study.log" | tail -n 12 | cut -c1-400
chosen=$(grep '^CHOSEN_FLAGS:' "$WORK/results/cloth_study.log" | cut -d: -f2-)
[ $rc -eq 0 ] || chosen=""
echo "generation flags: ${chosen:-(none: the SimConfig defaults)}"
GEN_FLAGS="${GEN_FLAGS:-} $chosen" setsid nohup bash scripts/gpu_pipeline.sh \
  > "$WORK/nohup.log" 2>&1 < /dev/null &
sleep 20
cat "$WORK/pipeline.log" 2>/dev/null
