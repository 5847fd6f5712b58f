#!/usr/bin/env bash
# Issue 20: first LOD frames of an OME-Zarr store over HTTP with added latency, --threads 2 (the
# cores) against the default (at least 8 threads for a remote store), alternating, range cache off.
# Usage: bench/remote_threads.sh VOXCAST STORE_PARENT STORE_NAME [DELAY_MS] [RUNS]
# (write a store with bench/remote.py's write_store, e.g. 512^3).
set -euo pipefail
VX=$1 DIR=$2 NAME=$3 DELAY=${4:-20} RUNS=${5:-3}
PORT=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
python3 "$(dirname "$0")/serve_store.py" "$DIR" "$PORT" "$DELAY" & SRV=$!
trap 'kill $SRV' EXIT
sleep 1
OUT=$(mktemp -d)
echo "load $(cut -d' ' -f1 /proc/loadavg); +$DELAY ms a request; threads time_s requests waited_s"
for _ in $(seq "$RUNS"); do
  for t in 2 default; do
    args=(); [ "$t" = 2 ] && args=(--threads 2)
    VOXCAST_CACHE_DIR= "$VX" render "http://127.0.0.1:$PORT/$NAME" -o "$OUT/$t.png" --stats-json "${args[@]}" 2>/dev/null |
      python3 -c "import json,sys; s=json.load(sys.stdin); r=s['requests']; print('$t', s['threads'], round(s['time_s'],2), r['requests'], round(r['waited_s'],1))"
  done
done
echo "load $(cut -d' ' -f1 /proc/loadavg)"
cmp -s "$OUT/2.png" "$OUT/default.png" && echo "images identical" || echo "images differ"
rm -rf "$OUT"
