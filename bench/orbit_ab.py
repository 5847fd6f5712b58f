#!/usr/bin/env python3
"""Two voxcast binaries side by side on the thesis's orbit (bench/run.py `thesis`): 10 frames
turning about the vertical axis at 256x256, the step for about 500 samples per ray, each frame a
new process; per round and binary one cold orbit (dataset evicted first) and one warm orbit, the
binaries' order alternating between rounds. Prints per-orbit sums (time, prefetch and plan time,
bricks prefetched) and the medians, and writes them as JSON.

    python3 bench/orbit_ab.py --dataset em.vxc --dims 2048,2048,3200 --tf em --old A --new B --out ab.json
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import run  # noqa: E402


def orbit(binary, ds, extra, step, tmp, tf):
    total = {"time_s": 0.0, "prefetch_s": 0.0, "plan_s": 0.0, "prefetched_bricks": 0, "samples": 0}
    for k in range(run.THESIS_FRAMES):
        out = subprocess.run([binary, "render", ds, "--stats-json", "--size", "256x256", "--distance", "1.2",
                              "--elevation", "20", "--step", str(step), "--budget", "none", "--tf", tf,
                              "--azimuth", str(30 + 36 * k), "-o", str(tmp / f"ab-{k}.png"), *extra],
                             capture_output=True, text=True, check=True).stdout
        st = json.loads(out[out.index("{"):])
        for key in total:
            total[key] += st[key]
    return total


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True, type=Path)
    ap.add_argument("--dims", required=True, help="the volume's dims, for the step (W,H,D)")
    ap.add_argument("--old", required=True)
    ap.add_argument("--new", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--tf", default="bone", help="transfer function (bench/run.py: bone for ct, em for em)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cases", default="opacity q1,both q1",
                    help="comma-separated labels of bench/run.py THESIS_CASES")
    a = ap.parse_args()
    dims = [int(v) for v in a.dims.split(",")]
    step = round(run.orbit_chord(dims, (256, 256), 1.2, 20.0, [30 + 36 * k for k in range(run.THESIS_FRAMES)]) / 500, 3)
    run.VOXCAST = Path(a.old)
    cases = dict(run.THESIS_CASES)
    tmp = a.dataset.parent
    res = {"dataset": str(a.dataset), "dims": dims, "step": step, "tf": a.tf, "rounds": []}
    for r in range(a.rounds):
        order = [("old", a.old), ("new", a.new)][:: 1 if r % 2 == 0 else -1]
        rnd = {}
        for label in a.cases.split(","):
            extra = [str(x) for x in cases[label]]
            for name, binary in order:
                run.evict(a.dataset / "data.vxd")
                cold = orbit(binary, a.dataset, extra, step, tmp, a.tf)
                warm = orbit(binary, a.dataset, extra, step, tmp, a.tf)
                rnd[f"{label} {name}"] = {"cold": cold, "warm": warm, "load": os.getloadavg()}
                print(f"round {r} {label} {name}: cold {cold['time_s']:.2f} s (prefetch {cold['prefetch_s']:.2f}, "
                      f"{cold['prefetched_bricks']} bricks asked), warm {warm['time_s']:.2f} s "
                      f"(plan {warm['plan_s']:.2f}), load {os.getloadavg()[0]:.1f}", flush=True)
        res["rounds"].append(rnd)
        a.out.write_text(json.dumps(res, indent=1))
    for key in res["rounds"][0]:
        for mode in ["cold", "warm"]:
            ts = [rd[key][mode]["time_s"] for rd in res["rounds"]]
            print(f"{key} {mode}: median {statistics.median(ts):.2f} s of {[round(t, 2) for t in ts]}")


if __name__ == "__main__":
    main()
