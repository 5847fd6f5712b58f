#!/usr/bin/env python3
"""Issue #9: time per frame of every mode against DVR, and skipping on vs off, on one dataset.

    python3 bench/modes.py DATASET [RUNS] [OUT.json]

Rounds are interleaved (every configuration once per round) and the table shows medians of the
frame time (`time_s` of --stats-json, 512x512, 2 threads). Benchmarks are not tests: nothing here
passes or fails on a speed. The uptime load is printed before and after; quote it with the numbers.
"""

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

VOXCAST = Path(__file__).resolve().parent.parent / "target" / "release" / "voxcast"
CONFIGS = {
    "dvr q1": [],
    "dvr lossless": ["--lossless"],
    "dvr q1 shaded": ["--shading"],
    "dvr lossless shaded": ["--lossless", "--shading"],
    "mip": ["--mode", "mip"],
    "mip no-skip": ["--mode", "mip", "--no-skip"],
    "minip": ["--mode", "minip"],
    "minip no-skip": ["--mode", "minip", "--no-skip"],
    "iso 30000": ["--mode", "iso", "--iso", "30000"],
    "iso 30000 no-skip": ["--mode", "iso", "--iso", "30000", "--no-skip"],
    "dvr q1 clip z>=0": ["--clip-plane", "0,0,1,0"],
}


def main():
    dataset, runs = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 3
    times = {k: [] for k in CONFIGS}
    stats = {}
    print("load before:", os.getloadavg())
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(runs):
            for k, extra in CONFIGS.items():
                cmd = [str(VOXCAST), "render", dataset, "-o", f"{tmp}/f.png", "--threads", "2", "--stats-json"]
                s = json.loads(subprocess.run(cmd + extra, capture_output=True, text=True, check=True).stdout)
                times[k].append(s["time_s"])
                stats[k] = s
    print("load after:", os.getloadavg())
    base = statistics.median(times["dvr q1"])
    print("| config | median s | min | max | x dvr q1 | samples | nodes skipped | bricks read |")
    print("|---|---|---|---|---|---|---|---|")
    for k, t in times.items():
        s = stats[k]
        bricks = sum(l["bricks"] for l in s["levels"])
        print(
            f"| {k} | {statistics.median(t):.3f} | {min(t):.3f} | {max(t):.3f} | {statistics.median(t) / base:.2f} "
            f"| {s['samples']} | {s['nodes_skipped']} | {bricks} |"
        )
    if len(sys.argv) > 3:
        Path(sys.argv[3]).write_text(json.dumps({"times_s": times, "stats": stats}, indent=1))


if __name__ == "__main__":
    main()
