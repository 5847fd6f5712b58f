"""Plots (PNG, docs/img/bench/) and Markdown tables from a bench/results/<date>-<host>/ folder.

    python3 bench/run.py plot bench/results/2026-12-13-host
Needs matplotlib for the plots (tables are printed without it).
"""

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IMG = ROOT / "docs" / "img" / "bench"


def load(d, name):
    p = d / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def table(head, rows):
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def main(d=None):
    if d is None:
        d = sorted((ROOT / "bench" / "results").iterdir())[-1]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        plt = None
        print("(matplotlib not installed: tables only)", file=sys.stderr)
    IMG.mkdir(parents=True, exist_ok=True)

    conv = load(d, "convert")
    if conv:
        print("\n### Conversion (fig 6.6 / 6.7)\n")
        print(table(["data", "brick", "time s", "MB/s", "% of raw", "peak RSS MiB"],
                    [[r["kind"], r["brick"], f"{r['seconds']:.2f}", f"{r['mb_per_s']:.0f}",
                      f"{r['percent_of_raw']:.1f}", f"{r['peak_rss_bytes'] / 2**20:.0f}"] for r in conv]))
        if plt:
            fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
            for kind in sorted({r["kind"] for r in conv}):
                rs = [r for r in conv if r["kind"] == kind]
                ax[0].plot([r["brick"] for r in rs], [r["percent_of_raw"] for r in rs], "o-", label=kind)
                ax[1].plot([r["brick"] for r in rs], [r["seconds"] for r in rs], "o-", label=kind)
            for a, t in zip(ax, ["structure size, % of raw", "conversion time, s"]):
                a.set_xscale("log", base=2)
                a.set_xlabel("brick edge")
                a.set_title(t)
                a.legend()
            fig.tight_layout()
            fig.savefig(IMG / "convert.png", dpi=90)

    br = load(d, "bricks")
    if br:
        print("\n### Time per sample and per ray vs brick size (fig 6.1, 6.8, 6.9)\n")
        print(table(["brick", "layout", "renderer", "ns/sample", "us/ray"],
                    [[r["brick"], r["layout"], r["renderer"], f"{r['ns_per_sample']:.2f}", f"{r['us_per_ray']:.1f}"]
                     for r in br]))
        if plt:
            fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
            for layout, a in zip(["morton", "linear"], ax):
                for rend in ["scalar", "simd", "packlet"]:
                    rs = [r for r in br if r["layout"] == layout and r["renderer"] == rend]
                    a.plot([r["brick"] for r in rs], [r["ns_per_sample"] for r in rs], "o-", label=rend)
                a.set_xscale("log", base=2)
                a.set_title(f"{layout}: ns per sample")
                a.set_xlabel("brick edge")
                a.legend()
            fig.tight_layout()
            fig.savefig(IMG / "bricks.png", dpi=90)

    vol = load(d, "volumes")
    if vol:
        print("\n### Time per sample vs volume size, raw vs 64^3 bricks (fig 6.2)\n")
        rows = []
        for r in vol:
            t, w = r["tree"], r["raw"]
            rows.append(["x".join(map(str, r["dims"])),
                         f"{1e9 / w['warm']['samples_per_s']:.2f}", f"{1e9 / t['warm']['samples_per_s']:.2f}",
                         f"{1e9 / w['cold']['samples_per_s']:.2f}", f"{1e9 / t['cold']['samples_per_s']:.2f}",
                         f"{(t['cold']['samples_per_s'] / w['cold']['samples_per_s']):.1f}x",
                         f"{t['working_set_bytes'] / 2**20:.0f} MiB @ {t['cold_mb_per_s']:.0f} MB/s"])
        print(table(["volume", "raw warm ns/sample", "bricks warm ns/sample", "raw cold ns/sample", "bricks cold ns/sample",
                     "bricks vs raw (cold)", "bricks working set"], rows))

    lod = load(d, "lod")
    if lod:
        print("\n### LOD vs lossless and vs uniform levels (fig 6.4 / 6.5)\n")
        rows = []
        for e in lod:
            ll = e["lossless"]
            for q in e["quality"]:
                rows.append([e["kind"], "x".join(map(str, e["dims"])), f"quality {q['quality']}", f"{q['psnr']:.1f}",
                             f"{q['warm']['time_s'] * 1e3:.1f}", f"{ll['warm']['time_s'] / q['warm']['time_s']:.1f}x",
                             f"{q['cold']['time_s'] * 1e3:.1f}", f"{ll['cold']['time_s'] / q['cold']['time_s']:.1f}x"])
            for u in e["uniform"]:
                rows.append([e["kind"], "x".join(map(str, e["dims"])), f"level {u['level']}", f"{u['psnr']:.1f}",
                             f"{u['warm']['time_s'] * 1e3:.1f}", f"{ll['warm']['time_s'] / u['warm']['time_s']:.1f}x",
                             f"{u['cold']['time_s'] * 1e3:.1f}", f"{ll['cold']['time_s'] / u['cold']['time_s']:.1f}x"])
        print(table(["data", "volume", "setting", "PSNR dB", "warm ms", "speed-up warm", "cold ms", "speed-up cold"],
                    rows))

    scans = load(d, "scans")
    if scans:
        print("\n### Real scans (scans.json)\n")
        print(table(["scan", "brick", "convert s", "% of raw", "peak RSS MiB"],
                    [[e["scan"], c["brick"], f"{c['seconds']:.2f}", f"{c['percent_of_raw']:.1f}",
                      f"{c['peak_rss_bytes'] / 2**20:.0f}"] for e in scans for c in e["convert"]]))
        print()
        print(table(["scan", "renderer", "warm ns/sample", "warm us/ray"],
                    [[e["scan"], r, f"{v['ns_per_sample']:.1f}", f"{v['us_per_ray']:.1f}"]
                     for e in scans for r, v in e["renderers"].items()]))
        print()
        print(table(["scan", "setting", "PSNR dB", "warm ms", "speed-up vs lossless"],
                    [[e["scan"], "lossless", "inf", f"{e['lossless_s'] * 1e3:.1f}", "1.0x"] for e in scans]
                    + [[e["scan"], x["setting"], f"{x['psnr']:.1f}", f"{x['time_s'] * 1e3:.1f}", f"{x['speedup']:.1f}x"]
                       for e in scans for x in e["lod"]]))

    large = load(d, "large")
    if large and "lossless" in large:
        print("\n### Larger than RAM (large.json)\n")
        ll = large["lossless"]
        settings = [k for k in large if k.startswith("quality-") or k.startswith("level-")]
        print(table(["setting", "PSNR dB", "cold s", "warm s", "speed-up cold", "speed-up warm"],
                    [["lossless", "inf", f"{ll['cold']['time_s']:.2f}", f"{ll['warm']['time_s']:.2f}", "1.0x", "1.0x"]]
                    + [[k.replace("-", " "), f"{large[k]['psnr']:.1f}", f"{large[k]['cold']['time_s']:.2f}",
                        f"{large[k]['warm']['time_s']:.2f}", f"{ll['cold']['time_s'] / large[k]['cold']['time_s']:.1f}x",
                        f"{ll['warm']['time_s'] / large[k]['warm']['time_s']:.1f}x"] for k in settings]))
        if plt:
            fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
            raw = large["raw"]
            names = ["raw cold", "raw 2nd", "bricks cold", "bricks warm"]
            frames = [raw["cold"], raw["second"], ll["cold"], ll["warm"]]
            ax[0].bar(names, [1e9 / f["samples_per_s"] for f in frames], color=["C3", "C3", "C0", "C0"])
            ax[0].set_yscale("log")
            ax[0].set_title("fig 6.2 at 26.8 GB: ns per sample (lossless)")
            for mode, marker in [("quality-", "o-"), ("level-", "s--")]:
                ks = [k for k in settings if k.startswith(mode)]
                ax[1].plot([large[k]["warm"]["time_s"] for k in ks], [large[k]["psnr"] for k in ks], marker,
                           label="LOD --quality" if mode == "quality-" else "uniform --level")
            ax[1].axvline(ll["warm"]["time_s"], color="gray", lw=1, label="lossless time")
            ax[1].axhline(45, color="gray", lw=1, ls=":")
            ax[1].set_xlabel("warm frame, s")
            ax[1].set_ylabel("PSNR vs lossless, dB")
            ax[1].set_title("fig 6.4 / 6.5 at 26.8 GB")
            ax[1].legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(IMG / "large.png", dpi=90)

    lb = load(d, "large-bricks")
    if lb:
        lim = load(d, "limits-4g") or {}
        disk = lim.get("cold_read", {}).get("gb_per_s", 0) * 1e9 or None
        print("\n### Brick size x layout x renderer larger than RAM (large-bricks.json)\n")
        rows, crow = [], []
        for key, r in lb["runs"].items():
            if "skipped" in r:
                crow.append([r["brick"], r["layout"], "-", "-", "-", "-", "-", r["skipped"]])
                continue
            c = r["convert"]
            crow.append([r["brick"], r["layout"], f"{c['seconds']:.0f}", f"{c['mb_per_s']:.0f}",
                         f"{100 * c['mb_per_s'] * 1e6 / disk:.1f} %" if disk else "?", f"{c['percent_of_raw']:.1f}",
                         f"{c['peak_rss_bytes'] / 2**20:.0f}", ""])
            for rend, fr in r["renderers"].items():
                rows.append([r["brick"], r["layout"], rend, f"{1e9 / fr['cold']['samples_per_s']:.0f}",
                             f"{1e9 / fr['warm']['samples_per_s']:.0f}", f"{fr['cold']['us_per_ray']:.0f}",
                             f"{fr['warm']['us_per_ray']:.0f}", f"{fr['working_set_bytes'] / 2**30:.2f}",
                             f"{fr['cold_mb_per_s']:.0f}"])
        print(table(["brick", "layout", "convert s", "MB/s", "of disk read", "% of raw", "peak RSS MiB", "note"], crow))
        print()
        print(table(["brick", "layout", "renderer", "cold ns/sample", "warm ns/sample", "cold us/ray", "warm us/ray",
                     "working set GiB", "cold MB/s"], rows))
        if plt:
            fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
            for which, a in zip(["cold", "warm"], ax):
                for layout, ls in [("morton", "-"), ("linear", "--")]:
                    for i, rend in enumerate(["scalar", "simd", "packlet"]):
                        pts = [(r["brick"], 1e9 / r["renderers"][rend][which]["samples_per_s"])
                               for r in lb["runs"].values() if r["layout"] == layout and "renderers" in r]
                        if pts:
                            a.plot(*zip(*pts), "o" + ls, color=f"C{i}", label=f"{rend} {layout}")
                a.set_xscale("log", base=2)
                a.set_yscale("log")
                a.set_xlabel("brick edge")
                a.set_title(f"26.8 GB ct, {which}: ns per sample")
            pf = load(d, "prefetch")
            if pf:  # the 256^3 cold frames again after the prefetch fix (SIMD, Morton)
                after = sorted(1e9 / r["stats"]["samples_per_s"] for r in pf["runs"]
                               if r["brick"] == 256 and r["binary"] == "current")
                if after:
                    ax[0].plot([256], [after[len(after) // 2]], "*", color="C1", ms=12, label="simd morton, prefetch fix")
            ax[0].legend(fontsize=7)
            fig.tight_layout()
            fig.savefig(IMG / "large-bricks.png", dpi=90)

    em = load(d, "large-em")
    if em and "lossless" in em:
        print("\n### Dense EM-like larger than RAM (large-em.json)\n")
        ll = em["lossless"]
        settings = [k for k in em if k == "auto" or k.startswith("quality-") or k.startswith("level-")]
        print(table(["setting", "PSNR dB", "cold s", "again s", "working set GiB", "cold MB/s", "speed-up cold",
                     "speed-up again"],
                    [["lossless", "inf", f"{ll['cold']['time_s']:.1f}", f"{ll['warm']['time_s']:.1f}",
                      f"{ll['working_set_bytes'] / 2**30:.2f}", f"{ll['cold_mb_per_s']:.0f}", "1.0x", "1.0x"]]
                    + [["lossless, budget auto" if k == "auto" else k.replace("-", " "), f"{em[k]['psnr']:.1f}",
                        f"{em[k]['cold']['time_s']:.2f}", f"{em[k]['warm']['time_s']:.2f}",
                        f"{em[k]['working_set_bytes'] / 2**30:.2f}", f"{em[k]['cold_mb_per_s']:.0f}",
                        f"{ll['cold']['time_s'] / em[k]['cold']['time_s']:.1f}x",
                        f"{ll['warm']['time_s'] / em[k]['warm']['time_s']:.1f}x"] for k in settings]))
        if plt:
            fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
            for which, a in zip(["cold", "warm"], ax):
                for mode, marker in [("quality-", "o-"), ("level-", "s--")]:
                    ks = [k for k in settings if k.startswith(mode)]
                    a.plot([em[k][which]["time_s"] for k in ks], [em[k]["psnr"] for k in ks], marker,
                           label="LOD --quality" if mode == "quality-" else "uniform --level")
                if "auto" in em:
                    a.plot([em["auto"][which]["time_s"]], [em["auto"]["psnr"]], "*", ms=11, label="budget auto")
                a.axvline(ll[which]["time_s"], color="gray", lw=1, label="lossless time")
                a.axhline(45, color="gray", lw=1, ls=":")
                a.set_xscale("log")
                a.set_xlabel(f"{'cold' if which == 'cold' else 'repeated'} frame, s")
                a.set_ylabel("PSNR vs lossless, dB")
                a.set_title(f"dense em, 33.7 GB stored: {'cold' if which == 'cold' else 'repeated'}")
            ax[0].legend(fontsize=7)
            fig.tight_layout()
            fig.savefig(IMG / "large-em.png", dpi=90)

    mem = load(d, "memory")
    if mem and plt:
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
        for name, frames in mem["runs"].items():
            az = [f["azimuth"] for f in frames]
            ax[0].plot(az, [f["wall_s"] for f in frames], "o-", label=f"--budget {name.replace('budget-', '')}")
            ax[1].plot(az, [f["cgroup_peak_bytes"] / 2**20 for f in frames], "o-", label=name)
        ax[0].set_yscale("log")
        ax[0].set_title("frame time, s (cgroup = 1/4 of the dataset)")
        ax[1].axhline(mem["limit_bytes"] / 2**20, color="gray", lw=1, label="cgroup limit")
        ax[1].set_title("cgroup peak memory, MiB")
        for a in ax:
            a.set_xlabel("azimuth, degrees")
            a.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(IMG / "memory.png", dpi=90)

    for kind in ["ct", "em"]:
        th = load(d, f"thesis-{kind}")
        if th and th.get("orbits"):
            thesis_figure(th, kind, plt)


def thesis_figure(th, kind, plt):
    """#15 item 6: the thesis's method (10 frames turning, 256x256, ~500 samples per ray) on a
    volume larger than RAM: one row per orbit, and time against PSNR for each rule."""
    orbits = th["orbits"]
    lossless = {k: v for k, v in orbits.items() if k.endswith(" lossless")}
    best = {m: min(v[m]["time_s"] for v in lossless.values() if m in v) for m in ["cold", "warm"]
            if any(m in v for v in lossless.values())}
    print(f"\n### Thesis method, {kind} {'x'.join(map(str, th['dims']))} (step {th['step']})\n")
    rows = []
    for key, o in orbits.items():
        c, w = o["cold"], o.get("warm")
        rows.append([key, f"{o['psnr']:.1f} (min {o['psnr_min']:.1f})" if "psnr" in o else "-",
                     f"{o['psnr_vs_ss']:.1f}" if "psnr_vs_ss" in o else "-",
                     f"{c['samples'] / 1e6:.1f}", f"{c['bytes_touched'] / 2**30:.2f}",
                     f"{o['working_set_bytes'] / 2**30:.2f}", f"{c['time_s']:.1f}",
                     f"{w['time_s']:.1f}" if w else "-",
                     f"{best['cold'] / c['time_s']:.2f}x" if "cold" in best else "-",
                     f"{best['warm'] / w['time_s']:.2f}x" if w and "warm" in best else "-"])
    print(table(["orbit", "dB vs lossless", "dB vs 4x4", "M samples", "GiB touched", "working set GiB",
                 "cold s", "warm s", "vs best lossless, cold", "warm"], rows))
    if not plt:
        return
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    groups = {"both (default)": "both", "opacity (thesis)": "opacity", "footprint": "footprint",
              "uniform level": "level"}
    for a, mode in zip(ax, ["cold", "warm"]):
        for name, word in groups.items():
            pts = sorted((o["psnr"], o[mode]["time_s"]) for k, o in orbits.items()
                         if f" {word} " in f" {k} " and "psnr" in o and mode in o and o["psnr"] != float("inf"))
            if pts:
                a.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=name)
        for k, o in lossless.items():
            if mode in o:
                a.axhline(o[mode]["time_s"], lw=0.8, ls="--", color="gray")
        a.axvline(45, lw=0.8, color="red")
        a.set_yscale("log")
        a.set_xlabel("PSNR against the lossless orbit, dB")
        a.set_ylabel("10-frame orbit, s")
        a.set_title(f"{kind}: {mode} (dashed: lossless per brick size)")
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(IMG / f"thesis-{kind}.png", dpi=90)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else None)
