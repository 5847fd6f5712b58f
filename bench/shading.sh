#!/usr/bin/env bash
# Shaded vs unshaded DVR CPU time (issue 19): lossless 512x512, 1 thread, per binary and round.
#   bench/shading.sh DIR RUNS VOXCAST [VOXCAST...]
# DIR holds ct256.vxc, em256.vxc and ct512.vxc (u16, 64^3 bricks), made with
#   voxcast generate ct -o DIR/ct256.raw --dims 256,256,256 --dtype u16
#   voxcast convert DIR/ct256.raw --dims 256,256,256 --dtype u16 -o DIR/ct256.vxc   (likewise em256, ct512)
# Prints one line per frame: binary dataset plain|--shading cpu_seconds samples. Binaries alternate
# within each round, so the machine's other load falls on all of them.
set -euo pipefail
DIR=$1 RUNS=$2
shift 2
BINS=("$@")
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
for _ in $(seq "$RUNS"); do
  for b in "${BINS[@]}"; do
    for f in "ct256 bone" "em256 em" "ct512 bone"; do
      read -r ds tf <<< "$f"
      for sh in "" "--shading"; do
        /usr/bin/time -f "%U %S" -o "$T/time" "$b" render "$DIR/$ds.vxc" --tf "$tf" --lossless \
          --size 512x512 --threads 1 $sh -o "$T/img.png" --stats-json > "$T/stats.json"
        samples=$(python3 -c "import json, sys; print(json.load(open(sys.argv[1]))['samples'])" "$T/stats.json")
        echo "$(basename "$b") $ds ${sh:-plain} $(awk '{print $1 + $2}' "$T/time") $samples"
      done
    done
  done
done
