#!/bin/bash
# Issue 21 item 2: the cost of a label overlay. A 256^3 u16 CT rendered alone (the single-channel
# SIMD path), through the several-layer path with its 256^3 u8 label overlay hidden
# (--labels-visible names no id, so the same samples), and with the labels shown. 512^2, default
# LOD, default threads; 3 runs each, side by side.
#
# usage: bench/overlay.sh [VOXCAST_BINARY]   (default target/release/voxcast)
set -euo pipefail
V=${1:-target/release/voxcast}
work=$(mktemp -d -p "${TMPDIR:-/tmp}" voxcast-overlay.XXXXXX)
trap 'rm -rf "$work"' EXIT
"$V" generate ct -o "$work/ct.raw" --dims 256,256,256 --dtype u16 >/dev/null
"$V" convert "$work/ct.raw" --dims 256,256,256 --dtype u16 -o "$work/ct" >/dev/null
"$V" generate ct -o "$work/seg.raw" --dims 256,256,256 --dtype u8 --seed 7 >/dev/null
"$V" convert "$work/seg.raw" --dims 256,256,256 --dtype u8 --labels -o "$work/seg" >/dev/null
rm "$work/ct.raw" "$work/seg.raw"
echo "load before: $(cut -d' ' -f1-3 /proc/loadavg)"
for rep in 1 2 3; do
  for case in alone hidden shown; do
    case $case in
      alone) extra=() ;;
      hidden) extra=(--overlay "$work/seg" --labels-visible 100000) ;;
      shown) extra=(--overlay "$work/seg") ;;
    esac
    /usr/bin/time -f "%e %U %S %M" -o "$work/t.txt" "$V" render "$work/ct" -o "$work/$case.png" \
      --size 512x512 --tf bone "${extra[@]}" --stats-json >"$work/s.json"
    python3 - "$case" "$work/t.txt" "$work/s.json" <<'PY'
import json, sys
case, t, s = sys.argv[1], open(sys.argv[2]).read().split(), json.load(open(sys.argv[3]))
cpu = float(t[1]) + float(t[2])
print(f"{case:7} wall {t[0]} s  cpu {cpu:.2f} s  rss {int(t[3]) // 1024} MiB  samples {s['samples']}"
      f"  ({s['samples'] / cpu / 1e6:.1f} M/cpu-s)  bytes {s['bytes_touched']}  renderer {s['renderer']}")
PY
  done
done
echo "load after: $(cut -d' ' -f1-3 /proc/loadavg)"
