#!/usr/bin/env python3
"""Strong scaling and compositing cost of `voxcast render --mpi` (issue 18, docs/mpi.md).

Runs every configuration once per round, side by side, for several rounds, and writes the raw
runs, their medians and each MPI frame's PSNR against the single-process frame as JSON. Each run
records wall time (the whole command: launch, open, frame, PNG), the frame's time from
--stats-json (rank 0, open to image), the compositing time and bytes, the ranks' part times and
samples, CPU time of the command and its children, and the load average.

    python3 bench/mpi.py --voxcast target/release/voxcast --out bench/results/2026-12-15-vm/mpi.json

Several builds side by side: `--voxcast base=/tmp/vx-before --voxcast new=target/release/voxcast`
runs every configuration of every build once per round (the dataset converted by the first).
"""

import argparse
import json
import os
import resource
import statistics
import subprocess
import tempfile
import time


def cpu_children():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(cmd, cwd):
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMPI_MCA_btl="self,vader")
    load = os.getloadavg()[0]
    c0, t0 = cpu_children(), time.perf_counter()
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, cpu_children() - c0
    if out.returncode != 0:
        raise SystemExit(f"{cmd}: {out.stderr}")
    stats = json.loads(out.stdout)
    mpi = stats.get("mpi", {})
    return {
        "wall_s": wall,
        "cpu_s": cpu,
        "load1": load,
        "frame_s": stats["time_s"],
        "samples": stats["samples"],
        "bricks_touched": stats["bricks_touched"],
        "composite_s": mpi.get("composite_s", 0.0),
        "bytes_exchanged": mpi.get("bytes_exchanged", 0),
        "part_s": mpi.get("render_s", []),
        "part_samples": mpi.get("samples", []),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--voxcast", required=True, action="append", help="PATH or NAME=PATH, repeatable")
    ap.add_argument("--out", required=True)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--dims", default="256,256,256")
    a = ap.parse_args()
    builds = {}
    for v in a.voxcast:
        name, _, path = v.rpartition("=")
        builds[name or ("" if len(a.voxcast) == 1 else path)] = os.path.abspath(path)
    vx = next(iter(builds.values()))
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([vx, "convert", "--generate", "ct", "--dims", a.dims, "--dtype", "u16", "--brick", "32", "-o", "ct.vxc"],
                       cwd=d, check=True, capture_output=True)

        def render(vx, n, threads, size, lod):
            png = f"{abs(hash((vx, n, threads, size, lod))):x}.png"
            base = [vx, "render", "ct.vxc", "-o", png, "--size", f"{size},{size}", "--threads", str(threads),
                    "--stats-json", lod]
            if n == 0:
                return base
            return ["mpirun", "--oversubscribe", "-np", str(n)] + base + ["--mpi"]

        configs = {}
        for name, vx in builds.items():
            tag = f"{name} " if name else ""
            for lod in ["--lossless", "--quality=1"]:
                # n = 0: the plain single-process command, the baseline.
                for n, threads in [(0, 1), (1, 1), (2, 1), (0, 2), (2, 2), (3, 2)]:
                    configs[f"{tag}scaling {lod} ranks={n or 'none'} threads={threads} 512"] = render(vx, n, threads, 512, lod)
            for size in [128, 256, 512, 1024]:
                configs[f"{tag}compositing --lossless ranks=2 threads=1 {size}"] = render(vx, 2, 1, size, "--lossless")
        runs = {k: [] for k in configs}
        for r in range(a.rounds):
            for k, cmd in configs.items():
                runs[k].append(run(cmd, d))
            print(f"round {r + 1}/{a.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
        # Each MPI frame against the same build's single-process frame (same LOD and size).
        psnr = {}
        for k, cmd in configs.items():
            ref = k.split(" ranks=")[0] + " ranks=none threads=1 " + k.rsplit(" ", 1)[1]
            if cmd[0] != "mpirun" or ref not in configs:
                continue
            out = subprocess.run([vx, "compare", configs[ref][configs[ref].index("-o") + 1], cmd[cmd.index("-o") + 1]],
                                 cwd=d, capture_output=True, text=True, check=True).stdout
            psnr[k] = out.split()[1]
    med = {
        k: {f: statistics.median(x[f] for x in v) for f in ["wall_s", "cpu_s", "load1", "frame_s", "composite_s", "bytes_exchanged"]}
        for k, v in runs.items()
    }
    with open(a.out, "w") as f:
        json.dump({"dims": a.dims, "brick": 32, "rounds": a.rounds, "builds": builds, "psnr_db": psnr, "medians": med,
                   "runs": runs}, f, indent=1)
    for k, m in med.items():
        parts = runs[k][0]["part_samples"]
        balance = f" largest/mean part {max(parts) * len(parts) / sum(parts):.3f}" if parts else ""
        print(f"{k:60s} wall {m['wall_s']:.3f} frame {m['frame_s']:.3f} cpu {m['cpu_s']:.3f} "
              f"comp {m['composite_s']:.4f} load {m['load1']:.1f} samples {runs[k][0]['samples']}{balance}"
              + (f" {psnr[k]} dB vs one process" if k in psnr else ""))


if __name__ == "__main__":
    main()
