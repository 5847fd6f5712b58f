#!/usr/bin/env python3
"""Strong scaling of `voxcast convert --mpi` (issue 18, docs/mpi.md): one process against 1 and
2 ranks of one thread (and one process of two threads), for generated volumes, side by side per
round.

Every run is checked byte for byte against the first single-process dataset of its volume, then
deleted. Each run records the wall time (the whole command: launch, MPI start-up, conversion,
publish), the converter's own time (rank 0's report), the CPU time of the command and its
children, and the load average before it.

    python3 bench/mpi_convert.py --voxcast target/release/voxcast --out bench/results/2026-12-15-vm/mpi-convert.json
"""

import argparse
import filecmp
import json
import os
import re
import resource
import shutil
import statistics
import subprocess
import tempfile
import time


def cpu_children():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(cmd, cwd):
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMPI_MCA_btl="self,vader")
    for f in os.listdir(cwd):
        if f.startswith("rank-"):
            os.remove(os.path.join(cwd, f))
    load = os.getloadavg()[0]
    c0, t0 = cpu_children(), time.perf_counter()
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, cpu_children() - c0
    if out.returncode != 0:
        raise SystemExit(f"{cmd}: {out.stderr}")
    m = re.search(r"^time ([0-9.]+) s", out.stdout, re.M)
    # Each process's own CPU time (user + system), from the /usr/bin/time wrapper.
    ranks = []
    for f in sorted(os.listdir(cwd)):
        if f.startswith("rank-"):
            with open(os.path.join(cwd, f)) as fh:
                e, u, s = map(float, fh.read().split()[-3:])
                ranks.append(u + s)
    return {"wall_s": wall, "cpu_s": cpu, "load1": load, "convert_s": float(m.group(1)), "rank_cpu_s": ranks,
            "max_rank_cpu_s": max(ranks)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--voxcast", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--dims", default="512,512,512")
    ap.add_argument("--kinds", default="em,ct")
    a = ap.parse_args()
    vx = os.path.abspath(a.voxcast)
    configs = {}
    for kind in a.kinds.split(","):
        # ranks 0: the plain single-process command, the baseline; with 2 threads, what two
        # cores give one process on this machine at this load.
        for n, threads in [(0, 1), (1, 1), (2, 1), (0, 2)]:
            src = ["--generate", kind, "--dims", a.dims, "--dtype", "u16", "--brick", "64", "--threads", str(threads)]
            # Each process under /usr/bin/time, writing its CPU time to rank-R.
            timed = "exec /usr/bin/time -o rank-${OMPI_COMM_WORLD_RANK:-0} -f '%e %U %S' \"$@\""
            cmd = ["bash", "-c", timed, "x", vx, "convert"] + src + ["-o", "out.vxc"]
            if n:
                cmd = ["mpirun", "--oversubscribe", "-np", str(n)] + cmd + ["--mpi"]
            configs[f"{kind} ranks={n or 'none'} threads={threads}"] = (kind, cmd)
    with tempfile.TemporaryDirectory(dir=os.environ.get("TMPDIR")) as d:
        runs = {k: [] for k in configs}
        for r in range(a.rounds):
            for k, (kind, cmd) in configs.items():
                runs[k].append(run(cmd, d))
                ref = os.path.join(d, f"ref-{kind}.vxc")
                if not os.path.exists(ref):
                    os.rename(os.path.join(d, "out.vxc"), ref)
                    continue
                for f in ["meta.vxm", "data.vxd"]:
                    if not filecmp.cmp(os.path.join(ref, f), os.path.join(d, "out.vxc", f), shallow=False):
                        raise SystemExit(f"{k}: {f} differs from one process's")
                shutil.rmtree(os.path.join(d, "out.vxc"))
            print(f"round {r + 1}/{a.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    fields = ["wall_s", "convert_s", "cpu_s", "max_rank_cpu_s", "load1"]
    med = {k: {f: statistics.median(x[f] for x in v) for f in fields} for k, v in runs.items()}
    with open(a.out, "w") as f:
        json.dump({"dims": a.dims, "dtype": "u16", "brick": 64, "rounds": a.rounds, "medians": med, "runs": runs}, f, indent=1)
    for k, m in med.items():
        print(f"{k:30s} wall {m['wall_s']:.3f} convert {m['convert_s']:.3f} cpu {m['cpu_s']:.3f} "
              f"max rank cpu {m['max_rank_cpu_s']:.3f} load {m['load1']:.1f}")


if __name__ == "__main__":
    main()
