#!/usr/bin/env python3
"""Issue 20: an OME-Zarr image rendered in place against its converted dataset.

Usage: python3 bench/in_place.py VOXCAST OUT.json [--dims N] [--runs 3]
(run with the venv of scripts/ci/io.sh, which has zarr and ome-zarr: TARGET/venv-io/bin/python).

Writes, under $TMPDIR, an N^3 u16 OME-Zarr 0.5 image with a 3D pyramid (ome-zarr's write_image,
halving every axis, 64^3 chunks) and the same image with level 0 only, converts the first with
`voxcast convert`, then renders each 512x512, lossless and at the default LOD, `--runs` times in a
fresh process (the page cache stays warm: every input is read from memory after the first run).
Reports per case the median of time, samples, bytes of bricks touched and voxel bytes read from
the store, with the 1-minute load average before and after.
"""

import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile

import numpy as np


def write_store(path, v, pyramid):
    import zarr
    from ome_zarr.io import parse_url
    from ome_zarr.writer import write_image
    import ome_zarr.format as of

    fmt = of.FormatV05()
    store = parse_url(path, mode="w", fmt=fmt).store
    root = zarr.group(store=store, zarr_format=3)
    factors = [{"z": 2**k, "y": 2**k, "x": 2**k} for k in range(1, 4)] if pyramid else []
    write_image(v, root, axes="zyx", fmt=fmt, scale_factors=factors, storage_options={"chunks": (64, 64, 64)})


def volume(n):
    # Soft blobs in noise: a TF-visible structure with a transparent background.
    rng = np.random.default_rng(20)
    z, y, x = np.ogrid[:n, :n, :n]
    v = np.zeros((n, n, n), np.float32)
    for _ in range(12):
        c = rng.uniform(0.2, 0.8, 3) * n
        r = rng.uniform(0.05, 0.15) * n
        v += np.exp(-(((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) / (2 * r * r)))
    v = np.clip(v * 40000 + rng.normal(0, 800, v.shape), 0, 65535)
    return v.astype(np.uint16)


def render(vx, inp, lod, runs, tmp, out):
    rows = []
    for _ in range(runs):
        cmd = [vx, "render", inp, "-o", out, "--size", "512x512", "--stats-json"] + (["--lossless"] if lod == "lossless" else [])
        p = subprocess.run(cmd, capture_output=True, text=True, check=True)
        s = json.loads(p.stdout)
        m = re.search(r"(\d+) bytes of voxels read", p.stderr)
        rows.append({"time_s": s["time_s"], "samples": s["samples"], "bytes_touched": s["bytes_touched"],
                     "store_bytes_read": int(m.group(1)) if m else 0, "max_level": s["max_level"],
                     "mean_level": s["mean_level"]})
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {"median": med, "runs": rows}


def main():
    vx, out = sys.argv[1], sys.argv[2]
    n = int(sys.argv[sys.argv.index("--dims") + 1]) if "--dims" in sys.argv else 384
    runs = int(sys.argv[sys.argv.index("--runs") + 1]) if "--runs" in sys.argv else 3
    tmp = tempfile.mkdtemp(prefix="voxcast-inplace-")
    try:
        v = volume(n)
        pyr, flat = os.path.join(tmp, "pyr.zarr"), os.path.join(tmp, "flat.zarr")
        write_store(pyr, v, True)
        write_store(flat, v, False)
        ds = os.path.join(tmp, "pyr.vxc")
        subprocess.run([vx, "convert", pyr, "-o", ds], check=True, capture_output=True)
        info = subprocess.run([vx, "info", pyr], check=True, capture_output=True, text=True).stdout
        load0 = os.getloadavg()[0]
        results = {}
        for lod in ("lossless", "lod"):
            ref = None
            for name, inp in (("converted", ds), ("in-place pyramid", pyr), ("in-place level 0 only", flat)):
                img = os.path.join(tmp, f"{len(results)}.png")
                r = render(vx, inp, lod, runs, tmp, img)
                # PSNR against the converted dataset's frame at the same LOD setting.
                if ref is None:
                    ref = img
                else:
                    c = subprocess.run([vx, "compare", ref, img], capture_output=True, text=True, check=True).stdout
                    r["psnr_vs_converted"] = c.split()[1]
                results[f"{name}, {lod}"] = r
        report = {"dims": [n, n, n], "dtype": "u16", "image": [512, 512], "runs": runs,
                  "load_avg_1min": [load0, os.getloadavg()[0]], "info": info, "results": results}
        with open(out, "w") as fh:
            json.dump(report, fh, indent=1)
        for k, r in results.items():
            m = r["median"]
            print(f"{k:36} {m['time_s']:7.3f} s  {int(m['samples']):>10} samples  "
                  f"{m['bytes_touched'] / 1e6:8.1f} MB touched  {m['store_bytes_read'] / 1e6:8.1f} MB read from store  "
                  f"mean level {m['mean_level']:.2f}  PSNR vs converted {r.get('psnr_vs_converted', '-')}")
        print(f"load average {load0:.2f} -> {os.getloadavg()[0]:.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
