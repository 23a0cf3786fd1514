#!/usr/bin/env bash
# Repacks the wheels that ../shared/gpu/stage_wheels.sh staged in .gpuwheels/ as one
# xz-compressed site directory in fewer pieces: 2 device calls instead of 3 on every
# fresh GPU machine (a call carries at most 64 MiB with the working tree).
#   scripts/gpu_site_pack.sh            -> .gpusite/p1 .. pN (git-ignored), prints N
# Each device call k carries [".gpusite/pk"] and runs `bash .gpusite/pk/install.sh`;
# the last one unpacks everything into $HOME/gpusite (what the .gpuwheels route
# installs), so later commands use `export PYTHONPATH=$HOME/gpusite:$PYTHONPATH`.
# Wheels are unzipped as they are (no .data directories in these), minus warp's tests
# and examples; nothing is compiled here. PIECE_MB caps the piece size (default: 64
# less the tracked tree and 4 MiB); the pieces are of equal size.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/pieces.sh"
root=$(git rev-parse --show-toplevel)
cd "$root"
[ -d .gpuwheels ] || { echo "no .gpuwheels/: run ../shared/gpu/stage_wheels.sh first" >&2; exit 2; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/w" "$tmp/site"
cp .gpuwheels/p*/*.whl* "$tmp/w/"
(cd "$tmp/w" && for f in *.part00of*; do [ -e "$f" ] || continue; base=${f%.part00of*}
   cat "$base".part*of* > "$base" && rm "$base".part*of*; done)
for w in "$tmp"/w/*.whl; do
  if unzip -l "$w" | grep -q '\.data/'; then
    echo "$(basename "$w") has a .data directory: unzipping would not install it" >&2; exit 2
  fi
  unzip -q -o "$w" -d "$tmp/site"
done
rm -rf "$tmp/site/warp/tests" "$tmp/site/warp/examples"
rm -rf .gpusite && mkdir -p .gpusite
tar cf - -C "$tmp/site" . | xz -T0 -6 > "$tmp/site.tar.xz"
# As few pieces as PIECE_MB allows, of equal size. A call carries the piece and the
# working tree together (64 MiB at most): the default leaves room for the tracked
# tree as it is now (the shipped model alone is 7.3 MiB) and 4 MiB for a Warp cache
# and untracked files.
total=$(stat -c %s "$tmp/site.tar.xz")
max=$(( ${PIECE_MB:-$(carry_mib)} * 1048576 ))
count=$(( (total + max - 1) / max ))
split -b $(( (total + count - 1) / count )) "$tmp/site.tar.xz" "$tmp/site.tar.xz."
rm "$tmp/site.tar.xz"
n=0
for part in "$tmp"/site.tar.xz.*; do
  n=$((n + 1)); mkdir -p ".gpusite/p$n"; mv "$part" ".gpusite/p$n/"
done
for k in $(seq 1 $n); do
  cat > ".gpusite/p$k/install.sh" <<EOF
#!/usr/bin/env bash
# Piece $k of $n: collected across consecutive calls on one warm machine; the last
# one unpacks the site directory into \$HOME/gpusite.
here=\$(cd "\$(dirname "\$0")" && pwd)
mkdir -p \$HOME/gpusite_parts && cp "\$here"/site.tar.xz.* \$HOME/gpusite_parts/ && touch \$HOME/gpusite_parts/.got-p$k
if [ \$(ls -a \$HOME/gpusite_parts | grep -c '^\.got-') -ge $n ] && [ ! -f \$HOME/gpusite/.done ]; then
  # Python's lzma and tarfile, not xz(1): the machine has python3 for sure.
  mkdir -p \$HOME/gpusite && cat \$HOME/gpusite_parts/site.tar.xz.* | python3 -c "import sys, tarfile
t = tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz')
t.extractall(sys.argv[1], **({'filter': 'fully_trusted'} if hasattr(tarfile, 'data_filter') else {}))" \$HOME/gpusite && touch \$HOME/gpusite/.done
fi
if [ -f \$HOME/gpusite/.done ]; then echo "GPU packages ready: export PYTHONPATH=\$HOME/gpusite:\\\$PYTHONPATH"; else echo "pieces here so far: \$(ls -a \$HOME/gpusite_parts | grep '^\.got-' | tr '\n' ' ') of $n"; fi
EOF
  chmod +x ".gpusite/p$k/install.sh"
done
echo "$n" > .gpusite/count
du -sh .gpusite/p* >&2
echo "$n"
