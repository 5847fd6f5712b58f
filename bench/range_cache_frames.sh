#!/bin/bash
# Issue 20 item 2: cold (empty range cache) vs warm (the cold run's cache) frames of a store read
# in place, and of the store converted; docs/benchmarks.md. The store is range_bench's:
#   cargo run --release -p voxcast-io --example range_bench -- DIR 256 1
#   bench/range_cache_frames.sh DIR [VOXCAST_BINARY]
set -e
B=${1:?usage: range_cache_frames.sh DIR [VOXCAST_BINARY]}
V=${2:-target/release/voxcast}
S=$B/range-bench.zarr
printf '2\n0 1 1 1\n1 1 0.5 0\n3\n0 0\n0.05 0\n1 40\n' > "$B/tf.txt"
[ -d "$B/conv.vxc" ] || VOXCAST_CACHE_DIR= "$V" convert "$S" -o "$B/conv.vxc" --brick 64 >/dev/null
for mode in "--lossless" ""; do
  for i in 1 2 3 4 5; do
    rm -rf "$B/cache"
    for run in cold warm; do
      out=$(VOXCAST_CACHE_DIR="$B/cache" "$V" render "$S" -o "$B/$run.png" --tf "$B/tf.txt" --size 512x512 $mode --stats 2>&1)
      echo "mode=${mode:-lod} $run time=$(echo "$out" | awk '/^time /{print $2}') read=$(echo "$out" | awk '/store read in place/{print $5}') skipped=$(echo "$out" | awk '/^nodes skipped/{print $3}')"
    done
    out=$(VOXCAST_CACHE_DIR= "$V" render "$B/conv.vxc" -o "$B/conv.png" --tf "$B/tf.txt" --size 512x512 $mode --stats 2>&1)
    echo "mode=${mode:-lod} converted time=$(echo "$out" | awk '/^time /{print $2}') skipped=$(echo "$out" | awk '/^nodes skipped/{print $3}')"
    cmp -s "$B/cold.png" "$B/warm.png" && echo "  cold == warm" || echo "  cold != warm"
    cmp -s "$B/cold.png" "$B/conv.png" && echo "  cold == converted" || echo "  cold != converted"
  done
done
