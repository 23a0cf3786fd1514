# Sourced by the GPU scripts. tar_pieces PREFIX DIR NAME...: DIR/NAME... as one gzipped
# tar in files of at most PIECE_MIB (15) MiB, PREFIX.aa, PREFIX.ab, ... (the device tool
# brings back files of at most 16 MiB). Creates PREFIX's folder and removes older
# PREFIX.* pieces first (a stale piece would corrupt the concatenation). Join:
# cat PREFIX.* | tar xzf -
PIECE_MIB=15
_PIECES_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
tar_pieces() {
  local prefix=$1 dir=$2
  shift 2
  mkdir -p "$(dirname "$prefix")" && rm -f "$prefix".?? &&
    tar czf - -C "$dir" "$@" 2> /dev/null | split -b ${PIECE_MIB}M - "$prefix."
}

# carry_mib: MiB a device call can carry beside the working tree (64 MiB in all), less
# the tracked tree of the repository this script is in and 4 MiB for untracked files.
carry_mib() {
  local root tree
  root=$(git -C "$_PIECES_DIR" rev-parse --show-toplevel)
  tree=$(git -C "$root" ls-files -z | (cd "$root" && xargs -0 -r stat -c %s) |
    awk '{s += $1} END {print s + 0}')
  echo $(( 64 - (tree + 1048575) / 1048576 - 4 ))
}

# newest_step RUN_DIR: the step of RUN_DIR's newest periodic checkpoint (empty if none).
newest_step() {
  ls "$1/checkpoints/last" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -n 1 || true
}
