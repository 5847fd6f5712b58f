#!/usr/bin/env python3
"""Voxcast benchmark suite: the thesis's chapter-6 experiments, rerun on this machine.

Every figure calls the `voxcast` CLI (release build) and writes raw JSON under
bench/results/<date>-<host>/; `plot` turns them into PNGs under docs/img/bench/ and prints
the Markdown tables of docs/benchmarks.md. Benchmarks are not tests: nothing here passes or fails
on a speed.

    python3 bench/run.py all                 # every figure at a size that fits this machine
    python3 bench/run.py limits convert ...  # chosen figures
    python3 bench/run.py --large volumes lod # add the larger-than-RAM volume (check df first)
    python3 bench/run.py large large-bricks large-raw large-em   # the runs larger than RAM (25-34 GB each)
    python3 bench/run.py thesis thesis-em  # the thesis's own LOD method larger than RAM (#15)
    python3 bench/run.py scans               # the real scans (scripts/fetch-real-scans.sh)
    python3 bench/run.py plot RESULTS_DIR    # plots + tables from a results folder

Data lives in --data (default /tmp/voxcast-bench) and is deleted with --clean.
"""

import argparse
import datetime
import json
import math
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VOXCAST = ROOT / "target" / "release" / "voxcast"
BRICKS = [16, 32, 64, 128, 256]
RENDERERS = ["scalar", "simd", "packlet"]


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def run(args):
    """Run voxcast with `args`; return (stdout, seconds, None)."""
    cmd = [str(VOXCAST)] + [str(a) for a in args]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr.strip()}")
    return p.stdout, dt, None


def run_rss(args, guard=None):
    """Like run() but measures the child's peak RSS with wait4; returns (stdout, seconds, bytes).
    With `guard` = (dir, bytes) the child is killed, and None returned, when the free space of
    `dir` falls under `bytes` (a dataset that does not fit beside its input)."""
    cmd = [str(VOXCAST)] + [str(a) for a in args]
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=out, stderr=err)
        killed = False
        if guard is None:
            _, status, ru = os.wait4(p.pid, 0)
        else:
            while True:
                pid, status, ru = os.wait4(p.pid, os.WNOHANG)
                if pid:
                    break
                if not killed and df_free(guard[0]) < guard[1]:
                    p.kill()
                    killed = True
                time.sleep(0.5)
        dt = time.perf_counter() - t0
        p.returncode = status  # reaped here, not by Popen
        if killed:
            return None
        out.seek(0)
        err.seek(0)
        if status != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: {err.read().decode().strip()}")
        return out.read().decode(), dt, ru.ru_maxrss * 1024


VOXEL_BYTES = {"u8": 1, "i8": 1, "u16": 2, "i16": 2, "u32": 4, "f32": 4}


def measure_convert(ds, args, raw_bytes=None, guard=None, label="convert"):
    """`voxcast convert ARGS -o DS` from scratch: seconds, MB/s and % of `raw_bytes` (the voxels'
    bytes; read from the dataset when None), peak RSS and the report. None when `guard` stopped
    it (see run_rss); the partial output is deleted."""
    shutil.rmtree(ds, ignore_errors=True)
    got = run_rss(["convert", *args, "-o", ds], guard)
    if got is None:
        shutil.rmtree(ds, ignore_errors=True)
        return None
    text, dt, rss = got
    if raw_bytes is None:
        info = json.loads(run(["info", ds, "--json"])[0])
        raw_bytes = info["dims"][0] * info["dims"][1] * info["dims"][2] * VOXEL_BYTES[info["dtype"]]
    size = du(ds)
    c = {"seconds": dt, "raw_bytes": raw_bytes, "output_bytes": size, "percent_of_raw": 100 * size / raw_bytes,
         "mb_per_s": raw_bytes / dt / 1e6, "peak_rss_bytes": rss, "report": text}
    log(f"{label}: {dt:.2f} s, {c['mb_per_s']:.0f} MB/s, {c['percent_of_raw']:.1f} % of raw, "
        f"peak RSS {rss / 2**20:.0f} MiB")
    return c


def convert_generated(res, out, kind, dims, ds):
    """Convert the generated `kind` at `dims` (u16, seed 1) into `ds` once: res["convert"]."""
    if "convert" in res:
        return
    log(f"converting generated {kind} {dims}")
    res["convert"] = measure_convert(ds, ["--generate", kind, "--seed", 1, "--dims", ",".join(map(str, dims)),
                                          "--dtype", "u16"], dims[0] * dims[1] * dims[2] * 2)
    out.write_text(json.dumps(res, indent=1))


def render(ds, *extra, raw=None):
    """One frame; returns the --stats-json dict."""
    args = ["render", ds, "--stats-json"] + list(extra)
    if "-o" not in extra:
        args += ["-o", Path(ds).parent / "frame.png"]
    if raw:
        args += ["--integrator", "raw", "--dims", ",".join(map(str, raw[0])), "--dtype", raw[1]]
    out, _, _ = run(args)
    return json.loads(out[out.index("{"):])


def psnr(a, b):
    out, _, _ = run(["compare", a, b])
    for tok in out.replace("=", " ").split():
        try:
            return float(tok)
        except ValueError:
            continue
    if "inf" in out:
        return float("inf")
    raise RuntimeError(f"cannot read PSNR from {out!r}")


def evict(path):
    run(["bench", "evict", path])


def resident(path):
    out, _, _ = run(["bench", "resident", path])
    return int(out.strip())


def df_free(path):
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def ensure_raw(data, kind, dims, dtype="u16", seed=1):
    name = f"{kind}-{'x'.join(map(str, dims))}-{dtype}.raw"
    path = data / name
    if not path.exists():
        need = dims[0] * dims[1] * dims[2] * (2 if dtype in ("u16", "i16") else 1 if dtype in ("u8", "i8") else 4)
        if df_free(data) < need * 2.3:
            raise RuntimeError(f"not enough disk in {data} for {name} and its dataset ({need / 2**30:.1f} GiB each)")
        log(f"generating {name}")
        run(["generate", kind, "-o", path, "--dims", ",".join(map(str, dims)), "--dtype", dtype, "--seed", seed])
    return path


def ensure_dataset(data, raw, dims, dtype, brick=64, layout="morton"):
    ds = data / f"{raw.stem}-b{brick}-{layout}.vxc"
    if not ds.exists():
        log(f"converting {raw.name} brick {brick} {layout}")
        run(["convert", raw, "--dims", ",".join(map(str, dims)), "--dtype", dtype, "--brick", brick,
             "--layout", layout, "-o", ds])
    return ds


def du(path):
    p = Path(path)
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size


# ---------------------------------------------------------------------------------------------
# Figures

def fig_limits(ctx):
    raw = ensure_raw(ctx.data, "em", ctx.mid, "u16")
    out, _, _ = run(["bench", "limits", "--file", raw, "--json", ctx.out / "limits.json", "--runs", ctx.runs])
    log(out)


def fig_convert(ctx):
    """6.6 / 6.7: structure size and conversion time per brick size; MB/s vs disk; peak memory."""
    rows = []
    for kind in ["ct", "em"]:
        raw = ensure_raw(ctx.data, kind, ctx.mid, "u16")
        for b in BRICKS:
            ds = ctx.data / f"conv-{kind}-b{b}.vxc"
            evict(raw)
            c = measure_convert(ds, [raw, "--dims", ",".join(map(str, ctx.mid)), "--dtype", "u16", "--brick", b],
                                raw.stat().st_size, label=f"convert {kind} b{b}")
            rows.append({"kind": kind, "dims": ctx.mid, "brick": b, **c})
            shutil.rmtree(ds, ignore_errors=True)
    (ctx.out / "convert.json").write_text(json.dumps(rows, indent=1))


def frame_pair(ds, extra, cold_paths, raw=None, warm_runs=3):
    """A cold frame (pages evicted first) and the median of `warm_runs` warm frames."""
    for p in cold_paths:
        evict(p)
    cold = render(ds, *extra, raw=raw)
    working_set = sum(resident(p) for p in cold_paths)
    warm = [render(ds, *extra, raw=raw) for _ in range(warm_runs)]
    warm.sort(key=lambda s: s["time_s"])
    return {"cold": cold, "warm": warm[len(warm) // 2], "working_set_bytes": working_set,
            "cold_mb_per_s": working_set / cold["time_s"] / 1e6, "warm_runs": warm_runs}


def fig_bricks(ctx):
    """6.1 / 6.8 / 6.9: time per sample and per ray vs brick size x layout x renderer."""
    rows = []
    raw = ensure_raw(ctx.data, "em", ctx.mid, "u16")
    for b in BRICKS:
        for layout in ["morton", "linear"]:
            ds = ensure_dataset(ctx.data, raw, ctx.mid, "u16", b, layout)
            for r in RENDERERS:
                extra = ["--lossless", "--renderer", r, "--size", ctx.size, "--tf", "em"]
                render(ds, *extra)  # warm the cache
                s = sorted((render(ds, *extra) for _ in range(ctx.runs)), key=lambda s: s["time_s"])[ctx.runs // 2]
                rows.append({"brick": b, "layout": layout, "renderer": r, "ns_per_sample": 1e9 / s["samples_per_s"],
                             "us_per_ray": s["us_per_ray"], "stats": s})
                log(f"b{b} {layout} {r}: {rows[-1]['ns_per_sample']:.2f} ns/sample, {s['us_per_ray']:.1f} us/ray")
    (ctx.out / "bricks.json").write_text(json.dumps(rows, indent=1))


def fig_volumes(ctx):
    """6.2: time per sample vs volume size, raw row-major vs 64^3 bricks, cold and warm."""
    rows = []
    sizes = [[256] * 3, [512] * 3, [1024] * 3] + ctx.large_sizes
    for dims in sizes:
        raw = ensure_raw(ctx.data, "em", dims, "u16")
        ds = ensure_dataset(ctx.data, raw, dims, "u16", 64)
        extra = ["--lossless", "--size", ctx.size, "--tf", "em"]
        tree = frame_pair(ds, extra, [Path(ds) / "data.vxd"])
        rawf = frame_pair(raw, extra, [raw], raw=(dims, "u16"))
        rows.append({"dims": dims, "tree": tree, "raw": rawf})
        for name, fr in [("tree", tree), ("raw", rawf)]:
            log(f"{dims} {name}: warm {1e9 / fr['warm']['samples_per_s']:.2f} ns/sample, "
                f"cold {1e9 / fr['cold']['samples_per_s']:.2f} ns/sample, working set "
                f"{fr['working_set_bytes'] / 2**20:.0f} MiB at {fr['cold_mb_per_s']:.0f} MB/s")
    (ctx.out / "volumes.json").write_text(json.dumps(rows, indent=1))


def fig_lod(ctx):
    """6.4 / 6.5: lossless vs LOD time per ray at >= 45 dB; LOD vs uniform level at equal time."""
    rows = []
    sizes = [ctx.mid] + ctx.large_sizes
    for kind in ["ct", "em"]:
        for dims in sizes:
            raw = ensure_raw(ctx.data, kind, dims, "u16")
            ds = ensure_dataset(ctx.data, raw, dims, "u16", 64)
            tf = "bone" if kind == "ct" else "em"
            base = ["--size", ctx.size, "--tf", tf]
            ref = ctx.data / f"lod-{kind}-ref.png"
            data_file = [Path(ds) / "data.vxd"]
            lossless = frame_pair(ds, base + ["--lossless", "-o", ref], data_file)
            entry = {"kind": kind, "dims": dims, "lossless": lossless, "quality": [], "uniform": []}
            for q in [8, 4, 2, 1, 0.5, 0.25, 0.125]:
                img = ctx.data / f"lod-{kind}-q{q}.png"
                fr = frame_pair(ds, base + ["--quality", q, "-o", img], data_file)
                fr["quality"] = q
                fr["psnr"] = psnr(ref, img)
                entry["quality"].append(fr)
                log(f"{kind} {dims} quality {q}: {fr['psnr']:.1f} dB, warm {fr['warm']['time_s'] * 1e3:.1f} ms "
                    f"(lossless {lossless['warm']['time_s'] * 1e3:.1f} ms), cold {fr['cold']['time_s'] * 1e3:.1f} ms")
            info = json.loads(run(["info", ds, "--json"])[0])
            for lvl in range(1, len(info["levels"])):
                img = ctx.data / f"lod-{kind}-l{lvl}.png"
                try:
                    fr = frame_pair(ds, base + ["--level", lvl, "-o", img], data_file)
                except RuntimeError:
                    break
                fr["level"] = lvl
                fr["psnr"] = psnr(ref, img)
                entry["uniform"].append(fr)
                log(f"{kind} {dims} level {lvl}: {fr['psnr']:.1f} dB, warm {fr['warm']['time_s'] * 1e3:.1f} ms")
            rows.append(entry)
    (ctx.out / "lod.json").write_text(json.dumps(rows, indent=1))


def real_scan_datasets(ctx):
    """(name, dataset, TF) of the real scans scripts/fetch-real-scans.sh fetched, converted once."""
    scans = Path(os.environ.get("VOXCAST_REAL_SCANS", "/tmp/voxcast-real-scans"))
    sets = []
    # aal is a label volume (its NIfTI intent says so: converted as labels).
    for name, tf in [("ch2better.nii.gz", "gray"), ("lung2_image.nrrd", "bone"), ("aal.nii.gz", "gray")]:
        if (scans / name).exists():
            ds = ctx.data / f"{name.split('.')[0]}.vxc"
            if not ds.exists():
                run(["convert", scans / name, "-o", ds])
            sets.append((name.split(".")[0], ds, tf))
    return sets


LOD_RULE_CASES = [
    ("both q1", ["--quality", 1]), ("both q0.25", ["--quality", 0.25]), ("both q4", ["--quality", 4]),
    ("opacity q1", ["--lod-rule", "opacity", "--quality", 1]),
    ("opacity q0.25", ["--lod-rule", "opacity", "--quality", 0.25]),
    ("footprint b0", ["--lod-rule", "footprint"]), ("footprint b1", ["--lod-rule", "footprint", "--lod-bias", 1]),
    ("level 1", ["--level", 1]), ("level 2", ["--level", 2]),
]


def fig_lod_rules(ctx):
    """Issue 15: footprint + opacity (the default), opacity only (the thesis), footprint only and
    uniform levels, each against the lossless frame and the 4x4 supersampled lossless reference
    (what a pixel should show), with the work each frame does (samples, bytes read) and its time
    cold and warm (median of 3). In core: ct and em 256^3 and ct 512^3 at 512x512, ct 1024^3 at
    256x256 (4 finest voxels per pixel, the thesis's ratio) and 512x512, the real scans."""
    sets = []
    for kind, n, size in [("ct", 256, "512x512"), ("em", 256, "512x512"), ("ct", 512, "512x512"),
                          ("ct", 1024, "256x256"), ("ct", 1024, "512x512")]:
        raw = ensure_raw(ctx.data, kind, [n] * 3, "u16")
        sets.append((f"{kind}-{n}@{size}", ensure_dataset(ctx.data, raw, [n] * 3, "u16", 64),
                     "bone" if kind == "ct" else "em", size))
    sets += [(name + "@512x512", ds, tf, "512x512") for name, ds, tf in real_scan_datasets(ctx)]
    out = ctx.out / "lod-rules.json"
    res = json.loads(out.read_text()) if out.exists() else {}
    for name, ds, tf, size in sets:
        if name in res:
            continue
        base = ["--size", size, "--tf", tf, "--budget", "none"]
        data_file = [Path(ds) / "data.vxd"]
        ll_png, ss_png = ctx.data / f"lr-{name}-ll.png", ctx.data / f"lr-{name}-ss.png"
        entry = {"dataset": name, "size": size,
                 "lossless": frame_pair(ds, base + ["--lossless", "-o", ll_png], data_file),
                 "supersampled": render(ds, *base, "--lossless", "--supersample", 4, "-o", ss_png)}
        entry["lossless"]["psnr_vs_ss"] = psnr(ss_png, ll_png)
        entry["cases"] = []
        for label, extra in LOD_RULE_CASES:
            img = ctx.data / f"lr-{name}.png"
            try:
                fr = frame_pair(ds, base + extra + ["-o", img], data_file)
            except RuntimeError as e:
                log(f"{name} {label}: {e}")
                continue
            fr["label"] = label
            fr["psnr_vs_lossless"] = psnr(ll_png, img)
            fr["psnr_vs_ss"] = psnr(ss_png, img)
            entry["cases"].append(fr)
            ll = entry["lossless"]["warm"]
            log(f"{name} {label}: {fr['psnr_vs_lossless']:.1f} dB vs lossless, {fr['psnr_vs_ss']:.1f} vs ss "
                f"(lossless {entry['lossless']['psnr_vs_ss']:.1f}), samples {fr['warm']['samples'] / ll['samples']:.2f}x, "
                f"bytes {fr['warm']['bytes_touched'] / max(1, ll['bytes_touched']):.2f}x, "
                f"warm {ll['time_s'] / fr['warm']['time_s']:.2f}x faster")
        entry["load_after"] = os.getloadavg()
        res[name] = entry
        out.write_text(json.dumps(res, indent=1))


def fig_large(ctx):
    """The larger-than-RAM run (6.2, 6.4, 6.5, 6.6 at 2048x2048x3200 u16 CT-like, 25 GiB raw).

    The raw file's frames come first, the raw file is deleted, and the dataset is converted from
    the generator (the same voxels, streamed with no input file): beside the raw file the
    converter's worst-case space check (every brick stored, 34 GB) did not fit this disk.
    `large-bricks` converts from the raw file with --no-space-check.
    """
    dims, kind, tf = LARGE, "ct", "bone"
    d = ",".join(map(str, dims))
    base = ["--size", ctx.size, "--tf", tf]
    out = ctx.out / "large.json"
    res = json.loads(out.read_text()) if out.exists() else {"dims": dims, "kind": kind}
    raw = ctx.data / f"{kind}-{'x'.join(map(str, dims))}-u16.raw"
    ds = ctx.data / f"{kind}-{'x'.join(map(str, dims))}-b64.vxc"
    if "raw" not in res:
        if not raw.exists():
            log(f"generating {raw.name}")
            run(["generate", kind, "-o", raw, "--dims", d, "--dtype", "u16", "--seed", 1])
        evict(raw)
        res["raw_resident_after_evict"] = resident(raw)
        cold = render(raw, *base, "--lossless", "-o", ctx.data / "large-raw.png", raw=(dims, "u16"))
        ws = resident(raw)
        second = render(raw, *base, "--lossless", "-o", ctx.data / "large-raw.png", raw=(dims, "u16"))
        res["raw"] = {"cold": cold, "second": second, "working_set_bytes": ws,
                      "cold_mb_per_s": ws / cold["time_s"] / 1e6}
        log(f"raw cold {cold['time_s']:.1f} s ({1e9 / cold['samples_per_s']:.1f} ns/sample), working set "
            f"{ws / 2**30:.2f} GiB at {ws / cold['time_s'] / 1e6:.0f} MB/s; second {second['time_s']:.1f} s")
        out.write_text(json.dumps(res, indent=1))
    if raw.exists() and not ctx.keep:
        raw.unlink()
    convert_generated(res, out, kind, dims, ds)
    data_file = [Path(ds) / "data.vxd"]
    ref = ctx.data / "large-ref.png"
    if "lossless" not in res:
        res["lossless"] = frame_pair(ds, base + ["--lossless", "--budget", "none", "-o", ref], data_file)
        log(f"tree lossless cold {res['lossless']['cold']['time_s']:.1f} s, warm "
            f"{res['lossless']['warm']['time_s']:.2f} s, working set "
            f"{res['lossless']['working_set_bytes'] / 2**30:.2f} GiB")
        out.write_text(json.dumps(res, indent=1))
    lod_sweep(ctx, res, out, ds, base, ref)
    if not ctx.keep:
        shutil.rmtree(ds, ignore_errors=True)


def lod_sweep(ctx, res, out, ds, base, ref, warm_runs=3):
    """LOD qualities and uniform levels against the lossless reference `ref`, cold and warm,
    unbudgeted; each result is saved into `res` (and `out`) as it comes, so a rerun resumes."""
    data_file = [Path(ds) / "data.vxd"]
    for flag, v in [("quality", q) for q in [1, 0.5, 0.25, 0.125]] + [("level", lv) for lv in [1, 2, 3]]:
        key = f"{flag}-{v}"
        if key in res:
            continue
        img = ctx.data / f"large-{key}.png"
        fr = frame_pair(ds, base + [f"--{flag}", v, "--budget", "none", "-o", img], data_file, warm_runs=warm_runs)
        fr["psnr"] = psnr(ref, img)
        res[key] = fr
        log(f"{flag} {v}: {fr['psnr']:.1f} dB, cold {fr['cold']['time_s']:.2f} s, warm {fr['warm']['time_s']:.3f} s")
        out.write_text(json.dumps(res, indent=1))


def fig_large_em(ctx):
    """The dense EM-like volume larger than RAM: 2048x2048x3200 u16 (26.8 GB raw), whose dataset
    (about 33 GB: dense data stores nearly every brick) exceeds this machine's 24 GiB, so no frame
    is ever fully warm. Converted from the generator (the disk cannot hold its raw file too);
    lossless vs LOD vs uniform levels (6.4 / 6.5), cold and then repeated, and one frame with the
    default auto budget. Repeats are single when a cold frame is slow."""
    dims, kind, tf = LARGE, "em", "em"
    base = ["--size", ctx.size, "--tf", tf]
    out = ctx.out / "large-em.json"
    res = json.loads(out.read_text()) if out.exists() else {"dims": dims, "kind": kind}
    ds = ctx.data / f"{kind}-{'x'.join(map(str, dims))}-b64.vxc"
    convert_generated(res, out, kind, dims, ds)
    data_file = [Path(ds) / "data.vxd"]
    ref = ctx.data / "large-em-ref.png"
    warm_runs = 3
    if "lossless" not in res:
        res["lossless"] = frame_pair(ds, base + ["--lossless", "--budget", "none", "-o", ref], data_file, warm_runs=1)
        log(f"em lossless cold {res['lossless']['cold']['time_s']:.1f} s, again "
            f"{res['lossless']['warm']['time_s']:.2f} s, working set "
            f"{res['lossless']['working_set_bytes'] / 2**30:.2f} GiB")
        out.write_text(json.dumps(res, indent=1))
    if res["lossless"]["cold"]["time_s"] > 60:
        warm_runs = 1
    if "auto" not in res:
        img = ctx.data / "large-em-auto.png"
        fr = frame_pair(ds, base + ["--lossless", "-o", img], data_file, warm_runs=warm_runs)
        fr["psnr"] = psnr(ref, img)
        res["auto"] = fr
        log(f"em lossless, auto budget: {fr['psnr']:.1f} dB, cold {fr['cold']['time_s']:.2f} s")
        out.write_text(json.dumps(res, indent=1))
    lod_sweep(ctx, res, out, ds, base, ref, warm_runs)
    if not ctx.keep:
        shutil.rmtree(ds, ignore_errors=True)


def fig_large_bricks(ctx):
    """6.1 / 6.8 / 6.9 and 6.6 / 6.7 on the larger-than-RAM volume (ct 2048x2048x3200 u16, 26.8 GB
    raw): every brick size x layout is converted from the raw file (evicted first: a cold read),
    then each renderer draws a cold and three warm lossless frames; the dataset is deleted before
    the next. A dataset that does not fit on the disk beside the raw file is recorded as such."""
    dims, kind, tf = LARGE, "ct", "bone"
    d = ",".join(map(str, dims))
    out = ctx.out / "large-bricks.json"
    res = json.loads(out.read_text()) if out.exists() else {"dims": dims, "kind": kind, "runs": {}}
    raw = ctx.data / f"{kind}-{'x'.join(map(str, dims))}-u16.raw"
    if not raw.exists():
        log(f"generating {raw.name}")
        run(["generate", kind, "-o", raw, "--dims", d, "--dtype", "u16", "--seed", 1])
    inp = raw.stat().st_size
    for b in BRICKS:
        for layout in ["morton", "linear"]:
            key = f"b{b}-{layout}"
            if key in res["runs"]:
                continue
            ds = ctx.data / f"lb-{key}.vxc"
            evict(raw)
            c = measure_convert(ds, [raw, "--dims", d, "--dtype", "u16", "--brick", b, "--layout", layout,
                                     "--no-space-check"], inp, guard=(ds.parent, 2 << 30), label=key)
            if c is None:
                res["runs"][key] = {"brick": b, "layout": layout, "skipped": "dataset did not fit on the disk "
                                    f"beside the {inp / 1e9:.1f} GB raw file (conversion stopped at 2 GiB free)"}
                log(f"{key}: did not fit")
                out.write_text(json.dumps(res, indent=1))
                continue
            row = {"brick": b, "layout": layout, "convert": c, "renderers": {}}
            for r in RENDERERS:
                extra = ["--lossless", "--renderer", r, "--size", ctx.size, "--tf", tf, "--budget", "none"]
                fr = frame_pair(ds, extra, [Path(ds) / "data.vxd"])
                row["renderers"][r] = fr
                log(f"{key} {r}: cold {fr['cold']['time_s']:.2f} s ({1e9 / fr['cold']['samples_per_s']:.0f} "
                    f"ns/sample), warm {fr['warm']['time_s']:.2f} s, working set "
                    f"{fr['working_set_bytes'] / 2**30:.2f} GiB at {fr['cold_mb_per_s']:.0f} MB/s")
            res["runs"][key] = row
            out.write_text(json.dumps(res, indent=1))
            shutil.rmtree(ds, ignore_errors=True)
    if not ctx.keep:
        raw.unlink()


def fig_large_raw(ctx):
    """fig 6.2 at 2048x2048x3200 ct (26.8 GB raw), raw row-major vs 64^3 bricks side by side in
    one run: the dataset is converted from the raw file (--no-space-check), then cold frames of
    each (pages evicted first), three warm frames of the dataset and one second frame of the raw
    file (a raw frame takes minutes)."""
    dims, kind, tf = LARGE, "ct", "bone"
    d = ",".join(map(str, dims))
    raw = ctx.data / f"{kind}-{'x'.join(map(str, dims))}-u16.raw"
    if not raw.exists():
        log(f"generating {raw.name}")
        run(["generate", kind, "-o", raw, "--dims", d, "--dtype", "u16", "--seed", 1])
    ds = ctx.data / "lr-b64.vxc"
    evict(raw)
    res = {"dims": dims, "kind": kind,
           "convert": measure_convert(ds, [raw, "--dims", d, "--dtype", "u16", "--no-space-check"], raw.stat().st_size)}
    extra = ["--lossless", "--size", ctx.size, "--tf", tf, "--budget", "none"]
    evict(raw)
    cold = render(raw, *extra, "-o", ctx.data / "lr-raw.png", raw=(dims, "u16"))
    ws = resident(raw)
    second = render(raw, *extra, "-o", ctx.data / "lr-raw.png", raw=(dims, "u16"))
    res["raw"] = {"cold": cold, "second": second, "working_set_bytes": ws, "cold_mb_per_s": ws / cold["time_s"] / 1e6}
    evict(raw)
    res["tree"] = frame_pair(ds, extra + ["-o", ctx.data / "lr-tree.png"], [Path(ds) / "data.vxd"])
    res["psnr_tree_vs_raw"] = psnr(ctx.data / "lr-raw.png", ctx.data / "lr-tree.png")
    for name, cold_fr in [("raw", cold), ("tree", res["tree"]["cold"])]:
        log(f"large-raw {name}: cold {cold_fr['time_s']:.1f} s, {1e9 / cold_fr['samples_per_s']:.0f} ns/sample")
    (ctx.out / "large-raw.json").write_text(json.dumps(res, indent=1))
    if not ctx.keep:
        shutil.rmtree(ds, ignore_errors=True)
        raw.unlink()


def fig_prefetch(ctx):
    """Cold lossless frames of the 26.8 GB ct at 64^3 and 256^3 bricks with two binaries, run
    alternately: --baseline (one MADV_WILLNEED per brick) and the current one (advice in 128 KiB
    pieces). Linux reads at most its readahead window per advice, so a 32 MiB brick advised
    whole was mostly read by 4 KiB faults. Needs the raw file (large-raw --keep)."""
    if not ctx.baseline:
        raise RuntimeError("prefetch: give --baseline BINARY (the voxcast to compare against)")
    global VOXCAST
    current = VOXCAST
    dims, kind, tf = LARGE, "ct", "bone"
    d = ",".join(map(str, dims))
    raw = ctx.data / f"{kind}-{'x'.join(map(str, dims))}-u16.raw"
    res = {"dims": dims, "kind": kind, "baseline": str(ctx.baseline), "current": str(current), "runs": []}
    extra = ["--lossless", "--size", ctx.size, "--tf", tf, "--budget", "none"]
    for b in (64, 256):
        ds = ctx.data / ("lr-b64.vxc" if b == 64 else f"pf-b{b}.vxc")
        if not ds.exists():
            if not raw.exists():
                raise RuntimeError(f"{raw} is missing: run large-raw --keep first")
            run(["convert", raw, "--dims", d, "--dtype", "u16", "--brick", b, "--no-space-check", "-o", ds])
        for rnd in range(2 if b == 256 else 3):
            for name, binary in [("baseline", ctx.baseline), ("current", current)]:
                VOXCAST = binary
                evict(Path(ds) / "data.vxd")
                st = render(ds, *extra, "--renderer", "simd")
                ws = resident(Path(ds) / "data.vxd")
                res["runs"].append({"brick": b, "round": rnd, "binary": name, "stats": st, "working_set_bytes": ws,
                                    "cold_mb_per_s": ws / st["time_s"] / 1e6})
                log(f"prefetch b{b} {name}: cold {st['time_s']:.2f} s, prefetch {st['prefetch_s']:.2f} s, "
                    f"{ws / st['time_s'] / 1e6:.0f} MB/s")
                (ctx.out / "prefetch.json").write_text(json.dumps(res, indent=1))
        VOXCAST = current
        if b == 256 or not ctx.keep:
            shutil.rmtree(ds, ignore_errors=True)


SCANS = [("ch2better.nii.gz", "mri", "gray"), ("lung2_image.nrrd", "lung", "bone")]


def fig_scans(ctx):
    """The real scans of scripts/fetch-real-scans.sh through the chapter-6 figures, in core: 6.6/6.7
    (conversion per brick size: seconds, % of the raw voxel bytes, peak RSS), 6.8/6.9 (warm ns per
    sample and us per ray per renderer at 64^3) and 6.4/6.5 (LOD qualities and uniform levels
    against the lossless frame: PSNR and warm time). Warm medians of --runs frames."""
    scans = Path(os.environ.get("VOXCAST_REAL_SCANS", "/tmp/voxcast-real-scans"))
    rows = []
    for fname, name, tf in SCANS:
        src = scans / fname
        if not src.exists():
            log(f"scans: {src} is missing, skipped (run scripts/fetch-real-scans.sh {scans})")
            continue
        entry = {"scan": name, "file": fname, "convert": [], "renderers": {}, "lod": []}
        for b in BRICKS:
            ds = ctx.data / f"scan-{name}-b{b}.vxc"
            entry["convert"].append({"brick": b, **measure_convert(ds, [src, "--brick", b], label=f"{name} b{b}")})
            if b != 64:
                shutil.rmtree(ds, ignore_errors=True)
        ds = ctx.data / f"scan-{name}-b64.vxc"
        info = json.loads(run(["info", ds, "--json"])[0])
        entry["dims"], entry["dtype"] = info["dims"], info["dtype"]

        def warm(*extra):
            render(ds, *extra)
            frames = sorted((render(ds, *extra) for _ in range(ctx.runs)), key=lambda st: st["time_s"])
            return frames[ctx.runs // 2]

        base = ["--size", ctx.size, "--tf", tf, "--budget", "none"]
        for r in RENDERERS:
            st = warm(*base, "--lossless", "--renderer", r)
            entry["renderers"][r] = {"ns_per_sample": 1e9 / st["samples_per_s"], "us_per_ray": st["us_per_ray"],
                                     "time_s": st["time_s"]}
            log(f"{name} {r}: {1e9 / st['samples_per_s']:.1f} ns/sample, {st['us_per_ray']:.1f} us/ray")
        ref = ctx.data / f"scan-{name}-ref.png"
        lossless = warm(*base, "--lossless", "-o", ref)
        entry["lossless_s"] = lossless["time_s"]
        for flag, v in [("quality", q) for q in [2, 1, 0.5, 0.25, 0.125]] + [("level", lv) for lv in [1, 2]]:
            img = ctx.data / f"scan-{name}-{flag}{v}.png"
            st = warm(*base, f"--{flag}", v, "-o", img)
            entry["lod"].append({"setting": f"{flag} {v}", "psnr": psnr(ref, img), "time_s": st["time_s"],
                                 "speedup": lossless["time_s"] / st["time_s"], "bytes_touched": st["bytes_touched"]})
            log(f"{name} {flag} {v}: {entry['lod'][-1]['psnr']:.1f} dB, {st['time_s'] * 1e3:.1f} ms "
                f"(lossless {lossless['time_s'] * 1e3:.1f} ms)")
        shutil.rmtree(ds, ignore_errors=True)
        rows.append(entry)
    (ctx.out / "scans.json").write_text(json.dumps(rows, indent=1))


def fig_fidelity(ctx):
    """Calibrate and check the per-frame error estimate (fidelity report) against true PSNR.

    Every dataset renders a lossless reference, then LOD qualities, uniform levels and budgets
    (fractions of the lossless frame's bytes); each frame's error proxy is paired with its true
    PSNR. The affine fit PSNR = A + B * proxy over all points goes into crates/render/src/
    fidelity.rs by hand; the residuals are reported overall and leaving each dataset out of the fit.
    """
    sets = []
    for kind, tf in [("ct", "bone"), ("em", "em"), ("ml", "gray")]:
        for n in (256, 512):
            if kind == "ml" and n == 512:
                continue
            raw = ensure_raw(ctx.data, kind, [n] * 3, "u16")
            sets.append((f"{kind}-{n}", ensure_dataset(ctx.data, raw, [n] * 3, "u16", 64), tf))
    sets += real_scan_datasets(ctx)
    points = []
    for name, ds, tf in sets:
        base = ["--size", ctx.size, "--tf", tf]
        ref = ctx.data / f"fid-{name}-ref.png"
        full = render(ds, *base, "--lossless", "--budget", "none", "-o", ref)
        need = full["bytes_touched"]
        cases = [("quality", q, ["--quality", q, "--budget", "none"]) for q in [4, 2, 1, 0.5, 0.25, 0.125]]
        cases += [("opacity", q, ["--lod-rule", "opacity", "--quality", q, "--budget", "none"]) for q in [1, 0.25]]
        cases += [("footprint", b, ["--lod-rule", "footprint", "--lod-bias", b, "--budget", "none"]) for b in [0, 1, 2]]
        cases += [("level", lv, ["--level", lv, "--budget", "none"]) for lv in [1, 2, 3]]
        cases += [("budget", f, ["--lossless", "--budget", max(1, int(need * f))]) for f in [0.5, 0.2, 0.05]]
        cases += [("budget-q1", f, ["--quality", 1, "--budget", max(1, int(need * f))]) for f in [0.5, 0.2, 0.05]]
        for what, v, extra in cases:
            img = ctx.data / f"fid-{name}.png"
            try:
                st = render(ds, *base, *extra, "-o", img)
            except RuntimeError as e:  # a level the pyramid does not have
                log(f"{name} {what} {v}: {e}")
                continue
            true = psnr(ref, img)
            points.append({"dataset": name, "what": what, "value": v, "psnr": true,
                           "proxy_db": st["error_proxy_db"], "estimated_psnr_db": st["estimated_psnr_db"],
                           "alt_proxies_db": st.get("alt_proxies_db"),
                           "bytes_touched": st["bytes_touched"], "lossless_bytes": need})
            log(f"{name} {what} {v}: true {true:.1f} dB, proxy {st['error_proxy_db']}")
    usable = [p for p in points if p["proxy_db"] is not None and p["psnr"] != float("inf")]

    def fit(pts):
        n = len(pts)
        mx = sum(p["proxy_db"] for p in pts) / n
        my = sum(p["psnr"] for p in pts) / n
        sxx = sum((p["proxy_db"] - mx) ** 2 for p in pts)
        sxy = sum((p["proxy_db"] - mx) * (p["psnr"] - my) for p in pts)
        b = sxy / sxx if sxx > 0 else 0.0
        return my - b * mx, b

    a, b = fit(usable)
    res = [p["psnr"] - (a + b * p["proxy_db"]) for p in usable]
    loo = []
    for name in sorted({p["dataset"] for p in usable}):
        train = [p for p in usable if p["dataset"] != name]
        test = [p for p in usable if p["dataset"] == name]
        if len(train) < 3 or not test:
            continue
        la, lb = fit(train)
        errs = [p["psnr"] - (la + lb * p["proxy_db"]) for p in test]
        loo.append({"dataset": name, "max_abs_db": max(abs(e) for e in errs),
                    "rms_db": (sum(e * e for e in errs) / len(errs)) ** 0.5})
    summary = {"A": a, "B": b, "points": len(usable), "max_abs_residual_db": max(abs(r) for r in res),
               "rms_residual_db": (sum(r * r for r in res) / len(res)) ** 0.5,
               "within_3_db": sum(abs(r) <= 3 for r in res) / len(res), "leave_one_dataset_out": loo}
    log(json.dumps(summary, indent=1))
    (ctx.out / "fidelity.json").write_text(json.dumps({"summary": summary, "points": points}, indent=1))


def fig_memory(ctx):
    """#10: a dataset four times larger than the memory it is given, rendered along an orbit with
    and without a budget. The memory is a cgroup-v1 memory limit (page cache included) of a
    quarter of the dataset; each frame is one `voxcast render` process inside it. Per frame:
    time, peak RSS, the cgroup's peak usage and page cache, bytes touched, estimated PSNR."""
    ds = ctx.data / f"ct-{'x'.join(map(str, LARGE))}-b64.vxc"
    if not ds.exists():
        raise RuntimeError(f"{ds} is missing: run the large figure with --keep first")
    parent = Path(ctx.cgroup) if ctx.cgroup else None
    if parent is None or not (parent / "memory.limit_in_bytes").exists():
        raise RuntimeError("memory: give --cgroup DIR, a cgroup-v1 memory directory we may create children in")
    size = du(ds)
    limit = size // 4
    cg = parent / "voxcast-bench"
    cg.mkdir(exist_ok=True)
    (cg / "memory.limit_in_bytes").write_text(str(limit))
    rows = {"dataset_bytes": size, "limit_bytes": limit, "runs": {}}
    for name, budget in [("budget-256M", "256M"), ("budget-1G", "1G"), ("none", "none")]:
        evict(Path(ds) / "data.vxd")
        frames = []
        for i, az in enumerate(range(0, 360, 45)):
            (cg / "memory.max_usage_in_bytes").write_text("0")
            cmd = [str(VOXCAST), "render", str(ds), "-o", str(ctx.data / "mem.png"), "--size", ctx.size,
                   "--tf", "bone", "--azimuth", str(az), "--budget", budget, "--stats-json"]
            t0 = time.perf_counter()
            p = subprocess.Popen(["sh", "-c", f'echo $$ > {cg}/cgroup.procs && exec "$@"', "sh", *cmd],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            out, err = p.communicate()
            dt = time.perf_counter() - t0
            stat = dict(l.split() for l in (cg / "memory.stat").read_text().splitlines())
            fr = {"azimuth": az, "returncode": p.returncode, "wall_s": dt,
                  "cgroup_peak_bytes": int((cg / "memory.max_usage_in_bytes").read_text()),
                  "cgroup_cache_bytes": int(stat.get("cache", 0)), "cgroup_rss_bytes": int(stat.get("rss", 0)),
                  "resident_bytes": resident(Path(ds) / "data.vxd")}
            if p.returncode == 0:
                st = json.loads(out[out.index(b"{"):])
                fr["stats"] = {k: st[k] for k in ["time_s", "bytes_touched", "bricks_touched", "budget_bytes",
                                                   "budget_limited", "estimated_psnr_db", "mean_level"]}
            else:
                fr["stderr"] = err.decode()[-500:]
            frames.append(fr)
            log(f"memory {name} az {az}: rc {p.returncode}, {dt:.2f} s, cgroup peak "
                f"{fr['cgroup_peak_bytes'] / 2**20:.0f} MiB, touched "
                f"{fr.get('stats', {}).get('bytes_touched', 0) / 2**20:.0f} MiB")
        rows["runs"][name] = frames
    (ctx.out / "memory.json").write_text(json.dumps(rows, indent=1))
    cg.rmdir()


def fig_xl(ctx, kind="ct", tf="bone"):
    """2048^3 (17.2 GB raw, in RAM but larger than any earlier point): conversion from the raw
    file (MB/s against the disk's cold read, peak RSS) and raw vs 64^3 bricks, cold and warm (6.2).
    `xl` is the CT-like kind, `xl-em` the dense one (its dataset, about 21.6 GB, and raw file just
    fit a 43 GB disk together)."""
    dims = [2048] * 3
    name = "xl" if kind == "ct" else f"xl-{kind}"
    raw = ensure_raw(ctx.data, kind, dims, "u16")
    ds = ctx.data / f"xl-{kind}-2048-b64.vxc"
    evict(raw)
    res = {"dims": dims, "kind": kind, "convert": measure_convert(ds, [raw, "--dims", "2048,2048,2048", "--dtype",
                                                                        "u16"], raw.stat().st_size, label=name)}
    extra = ["--lossless", "--size", ctx.size, "--tf", tf, "--budget", "none"]
    res["tree"] = frame_pair(ds, extra, [Path(ds) / "data.vxd"])
    res["raw"] = frame_pair(raw, extra, [raw], raw=(dims, "u16"))
    for part in ["tree", "raw"]:
        fr = res[part]
        log(f"{name} {part}: cold {fr['cold']['time_s']:.1f} s ({1e9 / fr['cold']['samples_per_s']:.1f} ns/sample), "
            f"warm {fr['warm']['time_s']:.2f} s, working set {fr['working_set_bytes'] / 2**30:.2f} GiB")
    (ctx.out / f"{name}.json").write_text(json.dumps(res, indent=1))
    if not ctx.keep:
        raw.unlink()
        shutil.rmtree(ds, ignore_errors=True)


def orbit_chord(dims, size, distance, elevation, azimuths):
    """Mean length, in finest voxels, of the rays that hit the volume box over the orbit's frames
    (the camera of docs/conventions.md, unit spacing): the step for ~500 samples per ray is
    this / 500, the thesis's "one average ray represents about 500 samples"."""
    import math
    w, h = size
    ext = [d - 1 for d in dims]
    m = max(ext)
    half = [e / m / 2 for e in ext]
    t = math.tan(math.radians(35.0) / 2)
    total, hits = 0.0, 0
    for az in azimuths:
        a, el = math.radians(az), math.radians(elevation)
        eye = [distance * math.cos(el) * math.cos(a), distance * math.cos(el) * math.sin(a), distance * math.sin(el)]
        f = [-c / distance for c in eye]
        r = [f[1], -f[0], 0.0]
        rn = math.hypot(r[0], r[1])
        r = [c / rn for c in r]
        u = [r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]]
        for py in range(0, h, 2):
            v = (1 - 2 * (py + 0.5) / h) * t
            for px in range(0, w, 2):
                uu = (2 * (px + 0.5) / w - 1) * t * (w / h)
                d = [f[i] + uu * r[i] + v * u[i] for i in range(3)]
                n = math.sqrt(sum(c * c for c in d))
                t0, t1 = 0.0, float("inf")
                for i in range(3):
                    di = d[i] / n
                    if abs(di) < 1e-12:
                        if abs(eye[i]) > half[i]:
                            t1 = -1
                        continue
                    a0, a1 = (-half[i] - eye[i]) / di, (half[i] - eye[i]) / di
                    t0, t1 = max(t0, min(a0, a1)), min(t1, max(a0, a1))
                if t1 > t0:
                    total += (t1 - t0) * m
                    hits += 1
    return total / max(1, hits)


def mse_of(db):
    return 0.0 if db == float("inf") else 255.0 ** 2 / 10 ** (db / 10)


def db_of(mse):
    return float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


THESIS_FRAMES = 10
THESIS_CASES = [
    ("both q1", ["--quality", 1]), ("both q0.5", ["--quality", 0.5]), ("both q0.25", ["--quality", 0.25]),
    ("opacity q1", ["--lod-rule", "opacity", "--quality", 1]),
    ("opacity q0.5", ["--lod-rule", "opacity", "--quality", 0.5]),
    ("opacity q0.25", ["--lod-rule", "opacity", "--quality", 0.25]),
    ("footprint b0", ["--lod-rule", "footprint"]), ("footprint b1", ["--lod-rule", "footprint", "--lod-bias", 1]),
    ("level 1", ["--level", 1]), ("level 2", ["--level", 2]),
]


def orbit(ctx, ds, base, extra, tag, ref_tag=None, warm=True, warm_limit_s=300):
    """The thesis's measurement: 10 frames turning about the vertical axis (36 degrees apart),
    each a new process; `cold` evicts the dataset first and runs the orbit, `warm` runs it again
    at once (skipped when the cold orbit took over `warm_limit_s`). PSNR per frame against the
    `ref_tag` orbit's frame at the same azimuth, pooled as the PSNR of the mean squared error."""
    data_file = Path(ds) / "data.vxd"

    def one_pass():
        frames = []
        for k in range(THESIS_FRAMES):
            img = ctx.data / f"thesis-{tag}-{k}.png"
            st = render(ds, *base, *extra, "--azimuth", 30 + 36 * k, "-o", img)
            frames.append({k2: st[k2] for k2 in ("time_s", "samples", "rays", "bytes_touched", "bricks_touched",
                                                 "mean_level", "prefetch_s", "threads") if k2 in st})
        return {"frames": frames, "time_s": sum(f["time_s"] for f in frames),
                "samples": sum(f["samples"] for f in frames), "bytes_touched": sum(f["bytes_touched"] for f in frames)}

    evict(data_file)
    res = {"cold": one_pass()}
    res["working_set_bytes"] = resident(data_file)
    if warm and res["cold"]["time_s"] <= warm_limit_s:
        res["warm"] = one_pass()
    if ref_tag:
        dbs = [psnr(ctx.data / f"thesis-{ref_tag}-{k}.png", ctx.data / f"thesis-{tag}-{k}.png")
               for k in range(THESIS_FRAMES)]
        res["psnr_frames"] = dbs
        res["psnr"] = db_of(sum(mse_of(x) for x in dbs) / len(dbs))
        res["psnr_min"] = min(dbs)
    res["load_after"] = os.getloadavg()
    w = res.get("warm", {}).get("time_s", float("nan"))
    log(f"  {tag}: cold {res['cold']['time_s']:.1f} s, warm {w:.1f} s, {res['cold']['samples'] / 1e6:.1f} M samples, "
        f"{res['cold']['bytes_touched'] / 2**30:.2f} GiB touched, working set {res['working_set_bytes'] / 2**30:.2f} GiB"
        + (f", {res['psnr']:.1f} dB (min {res['psnr_min']:.1f})" if ref_tag else ""))
    return res


def fig_thesis(ctx, kind="ct", tf="bone", bricks=(32, 64, 128)):
    """Issue 15 item 6, the thesis's own method (chapter 6, "Metodika"): 256x256, 10 frames turning
    about the vertical axis, the volume filling the view (distance 1.2), the step chosen so the
    average ray through the box is about 500 samples, all cores, every optimisation on, lossless
    against near-lossless LOD, each with its fastest brick size, cold and warm; on the volume
    larger than RAM (2048x2048x3200 u16, 26.8 GB raw). Then ours: 512x512 at the default step,
    one frame cold and warm, lossless against the defaults. Unbudgeted except the default frame
    that says so. The raw file is generated, converted once per brick size and deleted."""
    dims = LARGE
    name = f"thesis-{kind}"
    out = ctx.out / f"{name}.json"
    res = json.loads(out.read_text()) if out.exists() else {"dims": dims, "kind": kind, "tf": tf}
    size, distance, elevation = (256, 256), 1.2, 20.0
    if "chord_voxels" not in res:
        res["chord_voxels"] = orbit_chord(dims, size, distance, elevation, [30 + 36 * k for k in range(THESIS_FRAMES)])
        res["step"] = round(res["chord_voxels"] / 500, 3)
        log(f"mean chord {res['chord_voxels']:.0f} voxels: step {res['step']}")
    step = res["step"]
    base = ["--size", "256x256", "--tf", tf, "--distance", distance, "--elevation", elevation, "--step", step,
            "--budget", "none"]
    sets = {}
    for b in bricks:
        ds = ctx.data / f"{kind}-{'x'.join(map(str, dims))}-b{b}.vxc"
        sets[b] = ds
        key = f"convert-b{b}"
        if key not in res:
            raw = ensure_raw(ctx.data, kind, dims, "u16")
            evict(raw)
            res[key] = measure_convert(ds, [raw, "--dims", ",".join(map(str, dims)), "--dtype", "u16", "--brick", b,
                                            "--no-space-check"], raw.stat().st_size, label=f"{name} b{b}")
            out.write_text(json.dumps(res, indent=1))
    raw = ctx.data / f"{kind}-{'x'.join(map(str, dims))}-u16.raw"
    if raw.exists():
        raw.unlink()
    res.setdefault("orbits", {})
    ss_ds = sets[64] if 64 in sets else next(iter(sets.values()))
    if ctx.supersample and "lossless ss4" not in res["orbits"]:
        # What a pixel should show (#15 item 5): lossless, 4 x 4 rays per pixel, cold only.
        res["orbits"]["lossless ss4"] = orbit(ctx, ss_ds, base, ["--lossless", "--supersample", 4], f"{kind}-ss4",
                                              warm=False)
        out.write_text(json.dumps(res, indent=1))
    for b, ds in sets.items():
        cases = [("lossless", ["--lossless"])] + (THESIS_CASES if b == 64 else
                                                   [c for c in THESIS_CASES if c[0] in ("both q1", "opacity q1")])
        for label, extra in cases:
            key = f"b{b} {label}"
            if key in res["orbits"]:
                continue
            # Frames are named by dataset kind too: the ct and em figures share ctx.data.
            res["orbits"][key] = orbit(ctx, ds, base, extra, f"{kind}-{key.replace(' ', '-')}",
                                       None if label == "lossless" else f"{kind}-b{b}-lossless",
                                       warm=label != "lossless" or kind != "em")
            if "lossless ss4" in res["orbits"]:
                fr = res["orbits"][key]
                dbs = [psnr(ctx.data / f"thesis-{kind}-ss4-{k}.png",
                            ctx.data / f"thesis-{kind}-{key.replace(' ', '-')}-{k}.png")
                       for k in range(THESIS_FRAMES)]
                fr["psnr_vs_ss_frames"] = dbs
                fr["psnr_vs_ss"] = db_of(sum(mse_of(x) for x in dbs) / len(dbs))
                log(f"    {key}: {fr['psnr_vs_ss']:.1f} dB against the 4x4 supersampled lossless orbit")
            out.write_text(json.dumps(res, indent=1))
    ds = sets[64] if 64 in sets else next(iter(sets.values()))
    ours = res.setdefault("ours", {})
    obase = ["--size", "512x512", "--tf", tf, "--distance", distance, "--elevation", elevation]
    ref = ctx.data / f"{name}-ours-lossless.png"
    for label, extra in [("lossless", ["--lossless", "--budget", "none"]), ("default, no budget", ["--budget", "none"]),
                         ("default", [])]:
        if label in ours:
            continue
        img = ctx.data / f"{name}-ours-{label.replace(' ', '').replace(',', '')}.png"
        if label == "lossless":
            img = ref
        fr = frame_pair(ds, obase + extra + ["-o", img], [Path(ds) / "data.vxd"], warm_runs=1)
        if label != "lossless":
            fr["psnr"] = psnr(ref, img)
        ours[label] = fr
        log(f"  ours {label}: cold {fr['cold']['time_s']:.1f} s, warm {fr['warm']['time_s']:.2f} s"
            + (f", {fr['psnr']:.1f} dB" if "psnr" in fr else ""))
        out.write_text(json.dumps(res, indent=1))
    if not ctx.keep:
        for ds in sets.values():
            shutil.rmtree(ds, ignore_errors=True)


LARGE = [2048, 2048, 3200]

FIGURES = {"limits": fig_limits, "convert": fig_convert, "bricks": fig_bricks, "volumes": fig_volumes,
           "lod": fig_lod, "lod-rules": fig_lod_rules, "scans": fig_scans, "fidelity": fig_fidelity, "large": fig_large, "large-bricks": fig_large_bricks, "large-raw": fig_large_raw, "prefetch": fig_prefetch, "large-em": fig_large_em, "memory": fig_memory, "xl": fig_xl,
           "xl-em": lambda ctx: fig_xl(ctx, "em", "em"), "thesis": fig_thesis,
           "thesis-em": lambda ctx: fig_thesis(ctx, "em", "em", bricks=(64,))}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("figures", nargs="+", help="all, plot, or any of: " + ", ".join(FIGURES))
    ap.add_argument("--data", default="/tmp/voxcast-bench", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--size", default="256x256", help="image size (the thesis used 256x256)")
    ap.add_argument("--mid", default="512,512,512", help="the in-core volume for brick/convert figures")
    ap.add_argument("--large", action="store_true", help="add a volume larger than RAM (2048x2048x3200 u16)")
    ap.add_argument("--clean", action="store_true", help="delete --data afterwards")
    ap.add_argument("--keep", action="store_true", help="large: keep the 25 GiB raw file and dataset")
    ap.add_argument("--supersample", action="store_true",
                    help="thesis: also a 4x4 supersampled lossless orbit, the reference of what a pixel should show")
    ap.add_argument("--cgroup", help="memory: a cgroup-v1 memory directory to create the limited group in")
    ap.add_argument("--voxcast", type=Path, help="the voxcast binary (default: target/release/voxcast)")
    ap.add_argument("--baseline", type=Path, help="prefetch: an older voxcast binary to compare against")
    a = ap.parse_args()
    if a.figures[0] == "plot":
        sys.path.insert(0, str(Path(__file__).parent))
        import plot

        plot.main(Path(a.figures[1]) if len(a.figures) > 1 else None)
        return
    global VOXCAST
    if a.voxcast:
        VOXCAST = a.voxcast
    if not VOXCAST.exists():
        subprocess.run(["cargo", "build", "--release", "-p", "voxcast"], cwd=ROOT, check=True)
    a.data.mkdir(parents=True, exist_ok=True)
    stamp = datetime.date.today().isoformat()
    out = a.out or ROOT / "bench" / "results" / f"{stamp}-{socket.gethostname()}"
    out.mkdir(parents=True, exist_ok=True)
    ctx = argparse.Namespace(data=a.data, out=out, runs=a.runs, size=a.size, keep=a.keep, cgroup=a.cgroup,
                             supersample=a.supersample,
                             baseline=a.baseline,
                             mid=[int(v) for v in a.mid.split(",")],
                             large_sizes=[[2048, 2048, 3200]] if a.large else [])
    meta = {"date": stamp, "host": socket.gethostname(), "platform": platform.platform(),
            "cpu": next((l.split(":")[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?"),
            "cores": os.cpu_count(), "mem_gib": os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30,
            "args": vars(a) | {"data": str(a.data), "out": str(out)}}
    names = [n for n in FIGURES if n not in ("large", "large-bricks", "large-raw", "prefetch", "large-em", "memory", "xl", "xl-em", "thesis", "thesis-em")] if "all" in a.figures else a.figures
    # One machine file per run's figures, so a later run does not overwrite an earlier one's record.
    meta_name = "machine.json" if "all" in a.figures else f"machine-{'-'.join(names)}.json"
    (out / meta_name).write_text(json.dumps(meta, indent=1, default=str))
    for n in names:
        log(f"== {n}")
        FIGURES[n](ctx)
    if a.clean:
        shutil.rmtree(a.data, ignore_errors=True)
    log(f"results in {out}")


if __name__ == "__main__":
    main()
