#!/usr/bin/env bash
# Packs a training run here for the next GPU machine to resume it (a call carries at
# most 64 MiB with the working tree; C4's checkpoints are 63 MiB each):
#   scripts/gpu_run_pack.sh RUN_DIR [DEST]     (DEST default .gpudata/resume)
# Packs RUN_DIR's newest checkpoints/last/<step>, its checkpoints/best and metrics.jsonl
# as one gzipped tar in pieces (run.tgz.aa, ...), grouped into DEST/p1 .. pN of at most
# PIECE_MB (default: 64 less the tracked tree and 4 MiB), each with an install.sh; prints
# N. Device call k carries [".gpudata/resume/pk"] and runs `bash .gpudata/resume/pk/install.sh`,
# which copies its pieces to $HOME/carried_run; once all N are there,
# `RESUME=$HOME/carried_run bash scripts/gpu_train_packed.sh` (same CONFIG) unpacks them
# into its run directory and the trainer resumes at the checkpoint's step.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/pieces.sh"
run=${1:?usage: gpu_run_pack.sh RUN_DIR [DEST]}
dest=${2:-.gpudata/resume}
last=$(newest_step "$run")
if [ -z "$last" ] || [ ! -d "$run/checkpoints/best" ] || [ ! -f "$run/metrics.jsonl" ]; then
  echo "gpu_run_pack: $run is not a resumable run (needs checkpoints/last/<step>," \
    "checkpoints/best and metrics.jsonl)" >&2
  exit 2
fi
max_mib=${PIECE_MB:-$(carry_mib)}
per_call=$(( max_mib / PIECE_MIB ))
[ "$per_call" -ge 1 ] ||
  { echo "gpu_run_pack: PIECE_MB=$max_mib holds no $PIECE_MIB MiB piece" >&2; exit 2; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
tar_pieces "$tmp/run.tgz" "$run" "checkpoints/last/$last" checkpoints/best metrics.jsonl
pieces=("$tmp"/run.tgz.*)
total=${#pieces[@]}
calls=$(( (total + per_call - 1) / per_call ))
rm -rf "$dest" && mkdir -p "$dest"
for k in $(seq 1 "$calls"); do
  d="$dest/p$k"
  mkdir -p "$d"
  for p in "${pieces[@]:$(( (k - 1) * per_call )):$per_call}"; do mv "$p" "$d/"; done
  cat > "$d/install.sh" <<SH
#!/usr/bin/env bash
# Call $k of $calls: collects this call's pieces of a carried run in \$HOME/carried_run.
here=\$(cd "\$(dirname "\$0")" && pwd)
mkdir -p \$HOME/carried_run && cp "\$here"/run.tgz.* \$HOME/carried_run/ && echo $total > \$HOME/carried_run/count
echo "carried run pieces: \$(ls \$HOME/carried_run | grep -c '^run\.tgz\.') of $total (checkpoint step $last)"
SH
done
echo "$calls"
