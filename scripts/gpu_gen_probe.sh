#!/usr/bin/env bash
# Issue 3's speed measurement in one device call: MJX warp generation of the default
# dataset for at most GEN_LIMIT_S seconds (the generator's progress bar gives the
# rate and the ETA of the whole dataset), after restoring a carried Warp kernel cache
# (.warpcache/warp_cache.tgz.*). Writes to DEST (the device tool's $OUT):
# generate.log (the bar's states one per line, last 3,000 lines), progress.json, and
# this machine's Warp kernel cache as warp/warp_cache.tgz.* (15 MiB pieces).
#   GEN_LIMIT_S=420 BATCH=512 DEST=$OUT scripts/gpu_gen_probe.sh
# PACK_DEST: where a generation that finished (rc 0) is packed as the float16 copy of
# <= 15 MiB files that can travel home (experiments/pack_dataset.py; 23 MB for the
# default dataset); unpack it here with `pack_dataset.py --unpack`.
# GEN_FLAGS adds generate_data.py flags, e.g. the cheaper solver budget proposed for the
# 10-minute goal: GEN_FLAGS="--solver_iterations=10 --ls_iterations=5"
# (the carried cache then misses the line-search kernel, specialised on its count).
# Needs mujoco, mujoco-mjx and warp importable (PYTHONPATH=$HOME/gpusite after the
# carried site's install.sh calls).
set -u
source "$(dirname "${BASH_SOURCE[0]}")/pieces.sh"
cd "$(dirname "$0")/.."
export PYTHONPATH="$HOME/gpusite:$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
# Warp allocates its buffers beside XLA: XLA takes memory as needed, not 75 % up front.
export XLA_PYTHON_CLIENT_PREALLOCATE=${XLA_PYTHON_CLIENT_PREALLOCATE:-false}
GEN_LIMIT_S=${GEN_LIMIT_S:-420}
BATCH=${BATCH:-512}
DEST=${DEST:-/tmp/emdjax_gen_probe}
WORK=${WORK:-/tmp/emdjax_gen_probe_data}
mkdir -p "$DEST"
nvidia-smi -L 2>/dev/null | head -1
if ls .warpcache/warp_cache.tgz.* >/dev/null 2>&1; then
  mkdir -p ~/.cache && cat .warpcache/warp_cache.tgz.* | tar xzf - -C ~/.cache &&
    echo "restored the Warp kernel cache ($(du -sh ~/.cache/warp | cut -f1))"
fi
start=$(date +%s)
timeout -s TERM -k 10 "$GEN_LIMIT_S" python3 experiments/generate_data.py --out="$WORK" \
  --backend=mjx --batch_size="$BATCH" ${GEN_FLAGS:-} > "$DEST/generate_raw.log" 2>&1
rc=$?
echo "generate rc=$rc after $(( $(date +%s) - start ))s (124: cut at GEN_LIMIT_S=$GEN_LIMIT_S)"
# The raw log (progress-bar states joined by carriage returns) is written to DEST as it
# runs, so a call cut off by its limit still brings it back; here it is split into lines.
tr '\r' '\n' < "$DEST/generate_raw.log" | grep -v '^[[:space:]]*$' > "$WORK.lines"
tail -n 3000 "$WORK.lines" > "$DEST/generate.log"
gzip -c "$WORK.lines" > "$DEST/generate_full.log.gz" && rm -f "$DEST/generate_raw.log"
echo "Warp modules loaded from the cache: $(grep -c '(cached)' "$WORK.lines"), built" \
  "here: $(grep -c '(compiled)' "$WORK.lines")"
grep 'generate:' "$DEST/generate.log" | tail -n 3
grep -iv 'generate:\|module' "$DEST/generate.log" | tail -n 15
if [ $rc -eq 0 ] && [ -n "${PACK_DEST:-}" ]; then
  python3 experiments/pack_dataset.py --src="$WORK" --dst="$PACK_DEST" > "$DEST/pack.log" 2>&1
  echo "pack rc=$? $(du -sh "$PACK_DEST" 2>/dev/null | cut -f1)"
  cp "$WORK/meta.json" "$DEST/" 2>/dev/null
fi
cp "$WORK/progress.json" "$DEST/" 2>/dev/null && head -c 400 "$DEST/progress.json"; echo
tar_pieces "$DEST/warp/warp_cache.tgz" ~/.cache warp
ls -la "$DEST" "$DEST/warp"
