#!/usr/bin/env python3
"""Voxcast benchmark suite: the thesis's chapter-6 experiments, rerun on this machine.

Every figure calls the `voxcast` CLI (release build) and writes raw JSON under
bench/results/<date>-<host>/; `plot` turns them into PNGs under docs/img/bench/ and prints
the Markdown tables of docs/benchmarks.md. Benchmarks are not tests: nothing here passes or fails
on a speed.

    python3 bench/run.py all                 # every figure at a size that fits this machine
    python3 bench/run.py limits convert ...  # chosen figures
    python3 bench/run.py --large volumes lod # add the larger-than-RAM volume (check df first)
    python3 bench/run.py plot RESULTS_DIR    # plots + tables from a results folder

Data lives in --data (default /tmp/voxcast-bench) and is deleted with --clean.
"""

import argparse
import datetime
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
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


def run_rss(args):
    """Like run() but measures the child's peak RSS with wait4."""
    cmd = [str(VOXCAST)] + [str(a) for a in args]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out = p.stdout.read().decode()
    err = p.stderr.read().decode()
    _, status, ru = os.wait4(p.pid, 0)
    dt = time.perf_counter() - t0
    if status != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {err.strip()}")
    return out, dt, ru.ru_maxrss * 1024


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
            shutil.rmtree(ds, ignore_errors=True)
            evict(raw)
            out, dt, rss = run_rss(["convert", raw, "--dims", ",".join(map(str, ctx.mid)), "--dtype", "u16",
                                    "--brick", b, "-o", ds])
            size = du(ds)
            rows.append({"kind": kind, "dims": ctx.mid, "brick": b, "seconds": dt, "input_bytes": raw.stat().st_size,
                         "output_bytes": size, "percent_of_raw": 100 * size / raw.stat().st_size,
                         "mb_per_s": raw.stat().st_size / dt / 1e6, "peak_rss_bytes": rss})
            log(f"convert {kind} b{b}: {dt:.2f} s, {rows[-1]['mb_per_s']:.0f} MB/s, "
                f"{rows[-1]['percent_of_raw']:.1f} % of raw, peak RSS {rss / 2**20:.0f} MiB")
            shutil.rmtree(ds, ignore_errors=True)
    (ctx.out / "convert.json").write_text(json.dumps(rows, indent=1))


def frame_pair(ds, extra, cold_paths, raw=None):
    """A cold frame (pages evicted first) and the median of warm frames."""
    for p in cold_paths:
        evict(p)
    cold = render(ds, *extra, raw=raw)
    working_set = sum(resident(p) for p in cold_paths)
    warm = [render(ds, *extra, raw=raw) for _ in range(3)]
    warm.sort(key=lambda s: s["time_s"])
    return {"cold": cold, "warm": warm[1], "working_set_bytes": working_set,
            "cold_mb_per_s": working_set / cold["time_s"] / 1e6}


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


FIGURES = {"limits": fig_limits, "convert": fig_convert, "bricks": fig_bricks, "volumes": fig_volumes,
           "lod": fig_lod}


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
    a = ap.parse_args()
    if a.figures[0] == "plot":
        sys.path.insert(0, str(Path(__file__).parent))
        import plot

        plot.main(Path(a.figures[1]) if len(a.figures) > 1 else None)
        return
    if not VOXCAST.exists():
        subprocess.run(["cargo", "build", "--release", "-p", "voxcast"], cwd=ROOT, check=True)
    a.data.mkdir(parents=True, exist_ok=True)
    stamp = datetime.date.today().isoformat()
    out = a.out or ROOT / "bench" / "results" / f"{stamp}-{socket.gethostname()}"
    out.mkdir(parents=True, exist_ok=True)
    ctx = argparse.Namespace(data=a.data, out=out, runs=a.runs, size=a.size,
                             mid=[int(v) for v in a.mid.split(",")],
                             large_sizes=[[2048, 2048, 3200]] if a.large else [])
    meta = {"date": stamp, "host": socket.gethostname(), "platform": platform.platform(),
            "cpu": next((l.split(":")[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?"),
            "cores": os.cpu_count(), "mem_gib": os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30,
            "args": vars(a) | {"data": str(a.data), "out": str(out)}}
    (out / "machine.json").write_text(json.dumps(meta, indent=1, default=str))
    names = list(FIGURES) if "all" in a.figures else a.figures
    for n in names:
        log(f"== {n}")
        FIGURES[n](ctx)
    if a.clean:
        shutil.rmtree(a.data, ignore_errors=True)
    log(f"results in {out}")


if __name__ == "__main__":
    main()
