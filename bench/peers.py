#!/usr/bin/env python3
"""Voxcast side by side with its peers: VTK's CPU ray caster and yt (issue #8).

Renders the same volumes with the same camera, image size, thread count, transfer function and
(as closely as each tool allows) sampling rate in

  * VTK's vtkFixedPointVolumeRayCastMapper (PyPI `vtk`, offscreen through EGL),
  * yt's volume rendering (`load_uniform_grid` + `create_scene`, linear scaling),
  * Voxcast lossless, and Voxcast with LOD at >= 45 dB against its own lossless image,

and measures per tool the time per frame (first frame apart, median of the later ones), peak
RSS (wait4 on the tool's own process) and PSNR/SSIM against a Voxcast lossless reference at step
0.125 and against the tool's own finest setting. `--largest` also tries growing volumes in each
peer under a 16 GiB address-space cap, to find the largest one it can open.

    python3 bench/peers.py                         # every in-core data set, all tools
    python3 bench/peers.py --sets ct256 --runs 3   # a quick look
    python3 bench/peers.py --largest-only          # only the largest-volume attempts

It creates its own virtual environment (--data/venv: vtk 9.7.2, yt 4.4.3, nibabel, pynrrd) on the
first run and re-runs itself inside it. Data and images live in --data (default
/work/peers-data); raw results go to --out. The mapping of camera, TF, optical model and step onto
each tool is in bench/peers/worker.py and in the "Peers" section of docs/benchmarks.md.
"""

import argparse
import datetime
import json
import os
import platform
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WORKER = ROOT / "bench" / "peers" / "worker.py"
REQUIREMENTS = ["vtk==9.7.2", "yt==4.4.3", "numpy", "nibabel", "pynrrd", "pillow"]
CAMERA = {"azimuth": 30.0, "elevation": 20.0, "distance": 2.2, "fov": 35.0}
GIB = 1 << 30

# Voxcast's presets (crates/render/src/transfer.rs), copied here so that one set of control points
# feeds all three tools: Voxcast reads them back as a thesis-format TF file (the run checks that
# the file and the preset give the same image). Colours: (key, r, g, b); sigma: (key, extinction
# per unit world length).
TFS = {
    "bone": {
        "colors": [
            [0.0, 0.0, 0.0, 0.0],
            [0.25, 0.75, 0.45, 0.35],
            [0.45, 0.9, 0.7, 0.55],
            [0.7, 1.0, 1.0, 0.92],
            [1.0, 1.0, 1.0, 1.0],
        ],
        "sigma": [[0.0, 0.0], [0.18, 0.0], [0.28, 4.0], [0.4, 2.0], [0.55, 60.0], [1.0, 120.0]],
    },
    "em": {
        "colors": [[0.0, 1.0, 1.0, 1.0], [0.5, 0.6, 0.6, 0.65], [1.0, 0.1, 0.1, 0.15]],
        "sigma": [[0.0, 30.0], [0.4, 4.0], [0.6, 0.0], [1.0, 0.0]],
    },
    "gray": {
        "colors": [[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]],
        "sigma": [[0.0, 0.0], [0.1, 0.0], [1.0, 40.0]],
    },
}

# name -> how to make it. Synthetic volumes come from `voxcast generate`; real scans from
# scripts/fetch-real-scans.sh, decoded with nibabel / pynrrd into one raw file that every tool reads.
SETS = {
    "ct256": {"kind": "ct", "dims": [256, 256, 256], "tf": "bone"},
    "em256": {"kind": "em", "dims": [256, 256, 256], "tf": "em"},
    "ct512": {"kind": "ct", "dims": [512, 512, 512], "tf": "bone"},
    "em512": {"kind": "em", "dims": [512, 512, 512], "tf": "em"},
    "mri": {"scan": "ch2better.nii.gz", "tf": "gray", "range": [0, 255]},
    "lung": {"scan": "lung2_image.nrrd", "tf": "bone", "range": [-1000, 2000]},
}
LOD_QUALITIES = [0.125, 0.25, 0.5, 1.0, 2.0, 4.0]


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# ---------------------------------------------------------------- environment


def ensure_venv(data):
    """Re-run this script inside data/venv, creating it (pinned peers) when missing."""
    venv = data / "venv"
    py = venv / "bin" / "python"
    if Path(sys.prefix).resolve() == venv.resolve():
        return
    if not py.exists():
        log(f"creating {venv} and installing {' '.join(REQUIREMENTS)}")
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q"] + REQUIREMENTS, check=True)
    os.execv(str(py), [str(py), str(Path(__file__).resolve())] + sys.argv[1:])


def ensure_voxcast(path):
    if path.exists():
        return path
    if path != ROOT / "target" / "release" / "voxcast":
        raise SystemExit(f"--voxcast {path}: no such file")
    log("building voxcast (cargo build --release -p voxcast)")
    subprocess.run(["cargo", "build", "--release", "-p", "voxcast"], cwd=ROOT, check=True)
    return path


# ---------------------------------------------------------------- processes


def measured(cmd, env=None, cap_bytes=None, timeout=None):
    """Run `cmd`; return (returncode, stdout, stderr, wall seconds, peak RSS bytes).

    Peak RSS comes from wait4 on the child itself. `cap_bytes` limits the child's address space
    (RLIMIT_AS), so a peer that tries to hold more fails instead of pushing the machine into
    trouble."""

    def limit():
        if cap_bytes:
            resource.setrlimit(resource.RLIMIT_AS, (cap_bytes, cap_bytes))

    t0 = time.perf_counter()
    # preexec_fn runs between fork and exec; this process has no other threads then (the pipe
    # readers of the previous call have been joined).
    p = subprocess.Popen(
        [str(c) for c in cmd],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        preexec_fn=limit,  # noqa: PLW1509
    )
    chunks = {"out": [], "err": []}
    readers = [
        threading.Thread(target=lambda f=f, k=k: chunks[k].append(f.read()), daemon=True)
        for f, k in ((p.stdout, "out"), (p.stderr, "err"))
    ]
    for t in readers:
        t.start()
    timed_out = False
    while True:
        pid, status, ru = os.wait4(p.pid, os.WNOHANG)
        if pid:
            break
        if timeout and time.perf_counter() - t0 > timeout:
            p.kill()
            timed_out = True
            _, status, ru = os.wait4(p.pid, 0)
            break
        time.sleep(0.01)
    dt = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    for t in readers:
        t.join()
    out = b"".join(chunks["out"]).decode(errors="replace")
    err = b"".join(chunks["err"]).decode(errors="replace") + ("\n[timed out]" if timed_out else "")
    return p.returncode, out, err, dt, ru.ru_maxrss * 1024


class Runner:
    def __init__(self, args):
        self.voxcast = args.voxcast
        self.threads = args.threads
        self.size = args.size
        self.data = args.data
        self.env = dict(os.environ)
        self.env["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"
        self.env["OMP_NUM_THREADS"] = str(args.threads)
        self.env["LP_NUM_THREADS"] = str(args.threads)

    def vx(self, *a):
        rc, out, err, dt, rss = measured([self.voxcast] + list(a))
        if rc != 0:
            raise RuntimeError(f"voxcast {' '.join(map(str, a))}: {err.strip()}")
        return out, dt, rss

    def render(self, ds, png, tf, rng, *extra, threads=None):
        """One Voxcast frame in its own process; returns stats, process wall time, peak RSS."""
        args = ["render", ds, "-o", png, "--size", f"{self.size[0]}x{self.size[1]}", "--tf", tf]
        args += ["--threads", threads or self.threads, "--stats-json"]
        if rng:
            args += ["--range", f"{rng[0]},{rng[1]}"]
        args += [f"--{k}={v}" for k, v in CAMERA.items()]
        out, dt, rss = self.vx(*(args + list(extra)))
        return json.loads(out[out.index("{") :]), dt, rss

    def compare(self, ref, img):
        out, _, _ = self.vx("compare", ref, img)
        vals = {}
        for line in out.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] in ("PSNR", "SSIM"):
                vals[parts[0].lower()] = float(parts[1])
        return vals

    def peer(self, job, cap_bytes=16 * GIB, timeout=1800):
        """One peer job in its own process (the worker), under the memory cap."""
        path = Path(job["png"]).with_suffix(".job.json")
        path.write_text(json.dumps(job))
        rc, out, err, dt, rss = measured(
            [sys.executable, WORKER, path], env=self.env, cap_bytes=cap_bytes, timeout=timeout
        )
        res = {"rc": rc, "process_s": dt, "peak_rss_bytes": rss}
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        if lines:
            res.update(json.loads(lines[-1]))
        if rc != 0:
            if "error" not in res:
                tail = err.strip().splitlines() or [f"exit status {rc}, no message"]
                res["error"] = tail[-1][-300:]
            res["stderr_tail"] = err[-2000:]
        return res


# ---------------------------------------------------------------- data


def write_tf(path, tf):
    """The TF in the thesis's text format (docs/rendering.md)."""
    lines = [str(len(tf["colors"]))] + [" ".join(f"{x:g}" for x in p) for p in tf["colors"]]
    lines += [str(len(tf["sigma"]))] + [" ".join(f"{x:g}" for x in p) for p in tf["sigma"]]
    path.write_text("\n".join(lines) + "\n")


def prepare(run, name, spec, scans):
    """Raw file + Voxcast dataset for one data set; returns its description."""
    d = run.data / "vol"
    d.mkdir(parents=True, exist_ok=True)
    raw, ds = d / f"{name}.raw", d / f"{name}.vxc"
    if "kind" in spec:
        desc = {
            "dims": spec["dims"],
            "dtype": "u16",
            "spacing": [1.0, 1.0, 1.0],
            "source": f"voxcast generate {spec['kind']}",
        }
        if not raw.exists():
            run.vx("generate", spec["kind"], "-o", raw, "--dims", ",".join(map(str, spec["dims"])), "--dtype", "u16")
    else:
        import numpy as np

        src = scans / spec["scan"]
        if not src.exists():
            raise SystemExit(f"{src} missing: run scripts/fetch-real-scans.sh {scans}")
        if spec["scan"].endswith(".nii.gz"):
            import nibabel

            img = nibabel.load(str(src))
            arr = np.asarray(img.dataobj.get_unscaled())
            spacing = [float(z) for z in img.header.get_zooms()[:3]]
        else:
            import nrrd

            arr, hdr = nrrd.read(str(src), index_order="F")
            spacing = [float(np.linalg.norm(v)) for v in hdr["space directions"]]
        dtype = {"uint8": "u8", "int16": "i16", "uint16": "u16"}[str(arr.dtype)]
        desc = {"dims": list(arr.shape), "dtype": dtype, "spacing": spacing, "source": str(src.name)}
        if not raw.exists():
            # x fastest: the array is indexed [x, y, z], so Fortran order.
            arr.ravel(order="F").astype(arr.dtype.newbyteorder("<")).tofile(raw)
    if not ds.exists():
        run.vx(
            "convert", raw, "--dims", ",".join(map(str, desc["dims"])), "--dtype", desc["dtype"],
            "--spacing", ",".join(map(str, desc["spacing"])), "-o", ds, "--force",
        )  # fmt: skip
    desc.update(raw=str(raw), dataset=str(ds), tf=spec["tf"], range=spec.get("range"))
    return desc


# ---------------------------------------------------------------- measurements


def frames_summary(times):
    later = times[1:]
    return {"first_s": times[0], "median_s": statistics.median(later) if later else None, "frames_s": times}


def merge_rounds(rounds):
    """One row from several rounds of the same measurement: the first frame of the first round,
    the median of every later frame of every round, and each round's own median."""
    ok = [r for r in rounds if r.get("frames_s")]
    if not ok:
        return rounds[0]
    row = dict(ok[0])
    for r in ok:
        r.setdefault("first_s", r["frames_s"][0])
        r.setdefault("median_s", statistics.median(r["frames_s"][1:]) if len(r["frames_s"]) > 1 else None)
    later = [t for r in ok for t in r["frames_s"][1:]]
    row.update(
        first_s=ok[0]["frames_s"][0], median_s=statistics.median(later) if later else None,
        frames_s=[t for r in ok for t in r["frames_s"]], rounds=len(ok),
        round_medians_s=[r["median_s"] for r in ok], round_first_s=[r["frames_s"][0] for r in ok],
        peak_rss_bytes=max(r.get("peak_rss_bytes") or 0 for r in ok),
    )  # fmt: skip
    if ok[0].get("load_s") is not None:
        row["load_s"] = [r.get("load_s") for r in ok]
    return row


def bench_voxcast(run, desc, out, tf_file, runs, mode, extra):
    """`runs + 1` frames, each in its own process: the first apart, the median of the rest."""
    times, walls, rss = [], [], []
    stats = None
    for i in range(runs + 1):
        stats, wall, r = run.render(desc["dataset"], out, tf_file, desc["range"], *extra)
        times.append(stats["time_s"])
        walls.append(wall)
        rss.append(r)
    res = frames_summary(times)
    res.update(
        tool="voxcast", mode=mode, flags=list(extra), process_s=walls, peak_rss_bytes=max(rss),
        samples=stats["samples"], mean_level=stats["mean_level"], png=str(out),
    )  # fmt: skip
    return res


def peer_job(run, tool, desc, png, frames, threads, **kw):
    job = {
        "tool": tool, "raw": desc["raw"], "dims": desc["dims"], "dtype": desc["dtype"],
        "spacing": desc["spacing"], "range": desc["range"] or default_range(desc["dtype"]),
        "tf": TFS[desc["tf"]], "camera": CAMERA, "size": list(run.size), "threads": threads,
        "step": 0.5, "yt_samples": 2, "frames": frames, "png": str(png),
    }  # fmt: skip
    job.update(kw)
    return job


def default_range(dtype):
    return {"u8": [0, 255], "i8": [-128, 127], "u16": [0, 65535], "i16": [-32768, 32767]}[dtype]


def bench_set(run, name, desc, args, img_dir):
    """Every tool on one data set; returns the list of result rows."""
    tf_file = run.data / f"tf-{desc['tf']}.txt"
    write_tf(tf_file, TFS[desc["tf"]])
    rows = []

    def p(tag):
        return img_dir / f"{name}-{tag}.png"

    # Reference: Voxcast lossless at step 0.125 (one frame).
    run.render(desc["dataset"], p("ref"), tf_file, desc["range"], "--lossless", "--step", "0.125")
    # The TF file and Voxcast's own preset must give the same picture.
    run.render(desc["dataset"], p("preset"), desc["tf"], desc["range"], "--lossless")
    run.render(desc["dataset"], p("vx-lossless"), tf_file, desc["range"], "--lossless")
    tf_check = run.compare(p("preset"), p("vx-lossless"))
    log(f"  {name}: TF file vs preset {tf_check}")

    if "voxcast" in args.tools:
        # Voxcast lossless and VTK, the pair the goal compares, alternate in --rounds rounds so
        # that the other work on the machine falls on both alike.
        vx_rounds, vtk_rounds = [], []
        for k in range(args.rounds):
            log(f"  {name}: round {k + 1}: voxcast lossless" + (", vtk" if "vtk" in args.tools else ""))
            vx_rounds.append(bench_voxcast(run, desc, p("vx-lossless"), tf_file, args.runs, "lossless", ["--lossless"]))
            if "vtk" in args.tools:
                vtk_rounds.append(run.peer(peer_job(run, "vtk", desc, p("vtk"), args.runs + 1, run.threads)))
        rows.append(merge_rounds(vx_rounds))
        # LOD: the fastest quality at >= 45 dB against lossless (one frame each to choose).
        sweep = []
        for q in LOD_QUALITIES:
            st, _, _ = run.render(desc["dataset"], p(f"vx-q{q}"), tf_file, desc["range"], "--quality", q)
            st2, _, _ = run.render(desc["dataset"], p(f"vx-q{q}"), tf_file, desc["range"], "--quality", q)
            q_psnr = run.compare(p("vx-lossless"), p(f"vx-q{q}")).get("psnr")
            sweep.append({"quality": q, "time_s": min(st["time_s"], st2["time_s"]), "psnr_vs_lossless": q_psnr})
            os.remove(p(f"vx-q{q}"))
        ok = [s for s in sweep if s["psnr_vs_lossless"] is not None and s["psnr_vs_lossless"] >= 45.0]
        if ok:
            best = min(ok, key=lambda s: s["time_s"])
            log(f"  {name}: voxcast LOD quality {best['quality']}")
            r = bench_voxcast(run, desc, p("vx-lod"), tf_file, args.runs, "lod", ["--quality", best["quality"]])
            r["lod_sweep"] = sweep
            r["psnr_vs_own_lossless"] = run.compare(p("vx-lossless"), p("vx-lod"))
            rows.append(r)
        else:
            rows.append({"tool": "voxcast", "mode": "lod", "error": "no quality reached 45 dB", "lod_sweep": sweep})

    if "vtk" in args.tools:
        log(f"  {name}: vtk finest")
        fine = run.peer(peer_job(run, "vtk", desc, p("vtk-fine"), 1, run.threads, step=0.125))
        if "voxcast" not in args.tools:
            vtk_rounds = [run.peer(peer_job(run, "vtk", desc, p("vtk"), args.runs + 1, run.threads))]
        r = merge_rounds(vtk_rounds)
        r.update(tool="vtk", mode="step 0.5", png=str(p("vtk")), finest={"step": 0.125, **fine})
        if "frames_s" in r:
            r["psnr_vs_own_finest"] = run.compare(p("vtk-fine"), p("vtk"))
            r["finest"]["vs_reference"] = run.compare(p("ref"), p("vtk-fine"))
            if "voxcast" in args.tools:
                # Per round: how many times faster Voxcast lossless was than VTK.
                r["voxcast_lossless_faster_by_round"] = [
                    v["median_s"] / x["median_s"] for v, x in zip(vtk_rounds, vx_rounds) if "median_s" in v
                ]
        rows.append(r)

    if "yt" in args.tools:
        log(f"  {name}: yt")
        fine = run.peer(peer_job(run, "yt", desc, p("yt-fine"), 1, run.threads, yt_samples=8))
        r = run.peer(peer_job(run, "yt", desc, p("yt"), args.yt_runs + 1, run.threads))
        r.update(tool="yt", mode="2 samples/cell", png=str(p("yt")), finest={"yt_samples": 8, **fine})
        if "frames_s" in r:
            r.update(frames_summary(r["frames_s"]))
            r["psnr_vs_own_finest"] = run.compare(p("yt-fine"), p("yt"))
        rows.append(r)

    if "yt" in args.tools and args.yt_ortho and name == args.sets.split(",")[0]:
        # yt's plane-parallel lens against Voxcast's --orthographic (one frame each).
        log(f"  {name}: yt plane-parallel vs voxcast orthographic")
        run.render(desc["dataset"], p("vx-ortho"), tf_file, desc["range"], "--lossless", "--orthographic")
        r = run.peer(peer_job(run, "yt", desc, p("yt-ortho"), 1, run.threads, yt_lens="plane-parallel"))
        r.update(tool="yt", mode="plane-parallel, 2 samples/cell", png=None)
        if "frames_s" in r:
            r.update(frames_summary(r["frames_s"]))
            r["vs_voxcast_orthographic"] = run.compare(p("vx-ortho"), p("yt-ortho"))
        rows.append(r)

    if args.one_thread:
        log(f"  {name}: 1 thread")
        times = [run.render(desc["dataset"], p("vx-1t"), tf_file, desc["range"], "--lossless", threads=1)[0]["time_s"]
                 for _ in range(4)]  # fmt: skip
        r = frames_summary(times)
        r.update(tool="voxcast", mode="lossless, 1 thread", threads=1)
        rows.append(r)
        r = run.peer(peer_job(run, "vtk", desc, p("vtk-1t"), 4, 1))
        r.update(tool="vtk", mode="step 0.5, 1 thread", threads=1)
        if "frames_s" in r:
            r.update(frames_summary(r["frames_s"]))
        rows.append(r)

    for r in rows:
        r.setdefault("load", uptime())
        if r.get("png") and Path(r["png"]).exists():
            r["vs_reference"] = run.compare(p("ref"), r["png"])
        r["set"] = name
        r.setdefault("threads", run.threads)
    return rows, tf_check


def largest(run, args):
    """Grow the volume until each peer fails (or exceeds the cap / timeout)."""
    d = run.data / "big"
    d.mkdir(parents=True, exist_ok=True)
    out = []
    plan = {"vtk": args.vtk_sizes, "yt": args.yt_sizes}
    for tool, sizes in plan.items():
        if tool not in args.tools:
            continue
        for n in sizes:
            raw = d / f"ct-{n}.raw"
            need = n**3 * 2
            sparse = d / f"zeros-{n}.raw"
            if not raw.exists() and not sparse.exists():
                free = shutil.disk_usage(d).free
                if need < args.cap_gib * GIB and free >= need + 8 * GIB:
                    log(f"  generating {raw} ({need / GIB:.2f} GiB)")
                    run.vx("generate", "ct", "-o", raw, "--dims", f"{n},{n},{n}", "--dtype", "u16")
                else:
                    # Voxels alone over the cap, or too little disk: a sparse file of zeros (no disk
                    # used). The peer still has to read every byte into memory, which is what the
                    # attempt tests.
                    log(f"  {sparse}: sparse file of zeros ({free / GIB:.1f} GiB free)")
                    with open(sparse, "wb") as f:
                        f.truncate(need)
            if sparse.exists():
                raw = sparse
            desc = {"raw": str(raw), "dims": [n, n, n], "dtype": "u16", "spacing": [1, 1, 1], "tf": "bone",
                    "range": None}  # fmt: skip
            log(f"  {tool} {n}^3 under a {args.cap_gib} GiB cap")
            png = d / f"{tool}-{n}.png"
            yt_kw = {"yt_samples": 2} if tool == "yt" else {}
            r = run.peer(peer_job(run, tool, desc, png, 1, run.threads, **yt_kw), args.cap_gib * GIB, args.big_timeout)
            r.update(tool=tool, n=n, bytes=need, data="zeros (sparse file)" if raw == sparse else "voxcast generate ct")
            r.pop("stderr_tail", None) if r["rc"] == 0 else None
            out.append(r)
            log(f"    rc {r['rc']} rss {(r['peak_rss_bytes'] or 0) / GIB:.2f} GiB {r.get('error', '')}")
            if r["rc"] != 0:
                break
    if args.clean:
        shutil.rmtree(d)
    return out


# ---------------------------------------------------------------- report


def table(res, img_dir, montages):
    """Markdown tables of one results JSON (stdout) and a montage (Voxcast lossless, VTK, yt) for
    each data set named in `montages`."""
    from PIL import Image

    load = f"load average {res['load_start']} at the start, {res.get('load_end')} at the end"
    print(f"Run {res['date']}, {res['threads']} threads, {res['size'][0]}x{res['size'][1]}, {load}.\n")
    print(
        "| data | tool | setting | first frame s | median s (frames) | Voxcast lossless / tool time (tool / Voxcast) "
        "| peak RSS MiB | PSNR dB / SSIM vs reference | PSNR dB vs own finest |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, desc in res["sets"].items():
        rows = [r for r in res["rows"] if r["set"] == name]
        base = next((r for r in rows if r["tool"] == "voxcast" and r.get("mode") == "lossless"), None)
        base1 = next((r for r in rows if r.get("mode") == "lossless, 1 thread"), None)
        dims = "x".join(map(str, desc["dims"]))
        for r in rows:
            if "vs_voxcast_orthographic" in r:
                continue
            if "error" in r and not r.get("frames_s"):
                print(f"| {name} | {r['tool']} | {r.get('mode')} | failed: {r['error']} | | | | | |")
                continue
            ref = base1 if r.get("threads") == 1 else base
            # The ratio: Voxcast lossless time / this tool's time (below 1: Voxcast faster).
            ratio = ""
            if ref and r is not ref and r.get("median_s"):
                ratio = f"{ref['median_s'] / r['median_s']:.2f} ({r['median_s'] / ref['median_s']:.1f}x)"
            rss = f"{r['peak_rss_bytes'] / 2**20:.0f}" if r.get("peak_rss_bytes") else ""
            vr = r.get("vs_reference") or {}
            q = f"{vr['psnr']:.1f} / {vr['ssim']:.4f}" if vr else ""
            own = r.get("psnr_vs_own_finest") or r.get("psnr_vs_own_lossless") or {}
            own = f"{own['psnr']:.1f}" if own else ""
            mode = r.get("mode", "")
            if r["tool"] == "voxcast" and mode == "lod":
                mode = f"LOD {' '.join(map(str, r['flags']))}"
            med = f"{r['median_s']:.3f} ({len(r['frames_s']) - r.get('rounds', 1)})" if r.get("median_s") else ""
            per_round = r.get("voxcast_lossless_faster_by_round")
            if ratio and per_round:
                ratio += f", rounds {1 / max(per_round):.2f}-{1 / min(per_round):.2f}"
            print(f"| {name} {dims} {desc['dtype']} | {r['tool']} | {mode} | {r['first_s']:.3f} | {med} | {ratio} "
                  f"| {rss} | {q} | {own} |")  # fmt: skip
        pngs = [next((r["png"] for r in rows if r["tool"] == t and r.get("mode") == m), None)
                for t, m in (("voxcast", "lossless"), ("vtk", "step 0.5"), ("yt", "2 samples/cell"))]  # fmt: skip
        pngs = [Path(p) for p in pngs if p and Path(p).exists()]
        if pngs and name in montages:
            # Small, palette PNGs for the docs (a few hundred KB in all); PSNRs are of the full images.
            img_dir.mkdir(parents=True, exist_ok=True)
            tile = 224
            sheet = Image.new("RGB", (tile * len(pngs), tile))
            for i, p in enumerate(pngs):
                sheet.paste(Image.open(p).convert("RGB").resize((tile, tile), Image.LANCZOS), (i * tile, 0))
            sheet.quantize(256, method=Image.Quantize.MEDIANCUT).save(img_dir / f"{name}.png", optimize=True)
    ortho = [r for r in res["rows"] if "vs_voxcast_orthographic" in r]
    for r in ortho:
        v = r["vs_voxcast_orthographic"]
        print(
            f"\nyt plane-parallel vs Voxcast --orthographic ({r['set']}): PSNR {v['psnr']:.1f} dB, SSIM {v['ssim']:.4f}"
        )
    if res.get("largest"):
        print("\n| tool | volume | GiB | result | peak RSS GiB | load s | first frame s |")
        print("|---|---|---|---|---|---|---|")
        for r in res["largest"]:
            ok = "rendered" if r.get("rc") == 0 else f"failed: {r.get('error', '')}"
            rss = f"{r['peak_rss_bytes'] / 2**30:.2f}" if r.get("peak_rss_bytes") else ""
            load = f"{r['load_s']:.1f}" if r.get("load_s") else ""
            first = f"{r['frames_s'][0]:.2f}" if r.get("frames_s") else ""
            print(
                f"| {r['tool']} | {r['n']}^3 u16 | {r.get('bytes', 0) / 2**30:.2f} | {ok} | {rss} | {load} | {first} |"
            )


# ---------------------------------------------------------------- main


def uptime():
    try:
        return open("/proc/loadavg").read().split()[:3]
    except OSError:
        return None


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxcast", type=Path, default=ROOT / "target" / "release" / "voxcast")
    ap.add_argument("--data", type=Path, default=Path("/work/peers-data"))
    ap.add_argument("--scans", type=Path, default=Path(os.environ.get("VOXCAST_REAL_SCANS", "/tmp/voxcast-real-scans")))
    ap.add_argument("--out", type=Path, default=None, help="results JSON (default bench/results/DATE-HOST/peers.json)")
    ap.add_argument("--sets", default=",".join(SETS), help="comma-separated: " + ", ".join(SETS))
    ap.add_argument("--tools", default="voxcast,vtk,yt")
    ap.add_argument("--runs", type=int, default=5, help="frames after the first (Voxcast, VTK)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds of Voxcast lossless and VTK")
    ap.add_argument("--yt-runs", type=int, default=3, help="frames after the first for yt (slow)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", default="512x512")
    ap.add_argument("--one-thread", action="store_true", help="also Voxcast lossless and VTK with 1 thread")
    ap.add_argument("--yt-ortho", action="store_true", help="also yt plane-parallel vs Voxcast orthographic")
    ap.add_argument("--table", type=Path, help="print the Markdown tables of a results JSON and write montages")
    ap.add_argument("--images", type=Path, default=ROOT / "docs" / "img" / "peers", help="montages for --table")
    ap.add_argument("--montages", default="ct512,em512,mri,lung", help="data sets that get a montage")
    ap.add_argument("--largest", action="store_true", help="also the largest volume each peer can open")
    ap.add_argument("--largest-only", action="store_true")
    ap.add_argument("--vtk-sizes", type=lambda t: [int(x) for x in t.split(",")], default=[1024, 1536, 2048],
                    help="edges of the cubes VTK tries with --largest")  # fmt: skip
    ap.add_argument("--yt-sizes", type=lambda t: [int(x) for x in t.split(",")], default=[512, 768, 1024],
                    help="edges of the cubes yt tries with --largest")  # fmt: skip
    ap.add_argument("--cap-gib", type=int, default=16, help="address-space cap for --largest attempts")
    ap.add_argument("--big-timeout", type=int, default=900, help="seconds per --largest attempt")
    ap.add_argument("--clean", action="store_true", help="delete the --largest volumes afterwards")
    args = ap.parse_args()
    args.data.mkdir(parents=True, exist_ok=True)
    ensure_venv(args.data)
    if args.table:
        table(json.loads(args.table.read_text()), args.images, args.montages.split(","))
        return
    args.voxcast = ensure_voxcast(args.voxcast.resolve())
    args.size = tuple(int(x) for x in args.size.split("x"))
    args.tools = args.tools.split(",")
    host = socket.gethostname()
    date = datetime.date.today().isoformat()
    args.out = args.out or ROOT / "bench" / "results" / f"{date}-{host}" / "peers.json"
    run = Runner(args)
    img_dir = args.data / "img"
    img_dir.mkdir(exist_ok=True)

    import vtk
    import yt

    result = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "host": host, "machine": platform.machine(), "cpus": os.cpu_count(),
        "command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]),
        "voxcast": str(args.voxcast), "vtk": vtk.vtkVersion.GetVTKVersion(), "yt": yt.__version__,
        "threads": args.threads, "size": list(args.size), "camera": CAMERA, "load_start": uptime(),
        "sets": {}, "rows": [], "largest": [],
    }  # fmt: skip
    t0 = time.time()
    if not args.largest_only:
        for name in args.sets.split(","):
            log(f"{name}: preparing")
            desc = prepare(run, name, SETS[name], args.scans)
            rows, tf_check = bench_set(run, name, desc, args, img_dir)
            desc["tf_file_vs_preset"] = tf_check
            result["sets"][name] = desc
            result["rows"] += rows
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(result, indent=1))
    if args.largest or args.largest_only:
        result["largest"] = largest(run, args)
    result["load_end"] = uptime()
    result["wall_s"] = time.time() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    log(f"wrote {args.out}")


if __name__ == "__main__":
    main()
