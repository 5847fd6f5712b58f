#!/usr/bin/env python3
"""Issue 20: an OME-Zarr image read in place over a local HTTP server, against its converted
dataset and against its folder: first frame and steady frames, requests and bytes per frame,
with and without added latency per request.

Usage: python bench/remote.py OUT.json [--dims N] [--frames 4] [--latency-ms 0,20] [--modes lod,lossless]
       [--keep DIR] [--prepare-only]
(run with the venv of scripts/ci/python.sh, which has voxcast, numpy and zarr:
TARGET/venv-python/bin/python).

Writes, under $TMPDIR, an N^3 u16 OME-Zarr 0.5 image (zarr-python, 64^3 chunks, zstd, a level
per halving down to 64 voxels, each the 2x2x2 mean of the one below), converts it, and serves
its folder with bench/serve_store.py (Range, HEAD, an added delay per request). Each case opens
the volume once in this process (voxcast.open) and renders `--frames` 512x512 frames of the same
view at the default LOD (and, from a fresh open, lossless): frame 1 is the first (nothing
filled yet), the rest are steady (the bricks are in memory). Reports time, requests, retries, body bytes and the time
waited per frame, with the 1-minute load average before and after. The page cache is warm for
every case after the first (when it fits in RAM).

`--keep DIR` writes the store and its conversion under DIR, or reuses them when DIR already has
them (a large store takes half an hour to write); `--prepare-only` stops after that, so that the
frames can be timed later on a quiet machine. DIR is left for the caller to delete.
"""

import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import voxcast


def blobs(n):
    rng = np.random.default_rng(20)
    return [(rng.uniform(0.2, 0.8, 3) * n, rng.uniform(0.05, 0.15) * n) for _ in range(12)]


def slab(n, z0, z1, spots):
    """Voxels z0..z1 of the N^3 volume: soft blobs in noise (as bench/in_place.py), a TF-visible
    structure with a transparent background; made slab by slab so memory stays bounded. Each
    Gaussian is the product of its 1D factors (an outer product per blob, scaled per slice): the
    same field as the 3D formula up to rounding, without its full-size float64 temporaries
    (session 10; the noise is float32 normals since then, the 384^3 and 1792^3 runs of session 9
    used float64 ones)."""
    v = np.zeros((z1 - z0, n, n), np.float32)
    x = np.arange(n, dtype=np.float64)
    z = np.arange(z0, z1, dtype=np.float64)
    for c, r in spots:
        def g(t, m):
            return np.exp(-((t - m) ** 2) / (2 * r * r)).astype(np.float32)
        plane = np.outer(g(x, c[1]), g(x, c[0]))  # y, x
        ez = g(z, c[2])
        for k in range(z1 - z0):
            if ez[k] > 1e-12:
                v[k] += ez[k] * plane
    v *= 40000
    v += np.random.default_rng(z0).standard_normal(v.shape, dtype=np.float32) * 800
    np.clip(v, 0, 65535, out=v)
    return v.astype(np.uint16)


def write_store(path, n):
    """A level per halving down to 64 voxels, each the 2x2x2 mean of the one below, written slab
    by slab (128 slices at a time)."""
    import zarr

    g = zarr.open_group(path, mode="w", zarr_format=3)
    spots, shape, k, datasets, below = blobs(n), (n, n, n), 0, [], None
    while True:
        a = g.create_array(str(k), shape=shape, dtype="uint16", chunks=(64, 64, 64))
        datasets.append({"path": str(k), "coordinateTransformations": [{"type": "scale", "scale": [2.0 ** k] * 3}]})
        for z0 in range(0, shape[0], 128):
            z1 = min(z0 + 128, shape[0])
            if below is None:
                a[z0:z1] = slab(n, z0, z1, spots)
            else:
                c = below[2 * z0:2 * z1, : 2 * shape[1], : 2 * shape[2]].astype(np.float32)
                a[z0:z1] = c.reshape(z1 - z0, 2, shape[1], 2, shape[2], 2).mean(axis=(1, 3, 5)).astype(np.uint16)
        if min(shape) <= 64:
            break
        below, shape, k = a, tuple(s // 2 for s in shape), k + 1
    axes = [{"name": a, "type": "space"} for a in "zyx"]
    g.attrs["ome"] = {"version": "0.5", "multiscales": [{"axes": axes, "datasets": datasets}]}


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def frames(ds, n, lossless):
    rows = []
    for _ in range(n):
        img = ds.render(size=(512, 512), lossless=lossless)
        s = img.stats
        r = s.get("requests") or {}
        rows.append({"time_s": s["time_s"], "samples": s["samples"], "bytes_touched": s["bytes_touched"],
                     "requests": r.get("requests", 0), "retries": r.get("retries", 0),
                     "body_bytes": r.get("bytes", 0), "waited_s": r.get("waited_s", 0.0)})
    return rows


def case(location, n, modes):
    out = {}
    # A fresh open for each mode, so each first frame starts with nothing filled.
    for name, lossless in (("lod", False), ("lossless", True)):
        if name not in modes:
            continue
        start = time.perf_counter()
        ds = voxcast.open(location)
        out[f"{name}_open_s"] = time.perf_counter() - start
        rows = frames(ds, n, lossless)
        steady = rows[1:] or rows
        out[name] = {"first": rows[0], "steady_median_time_s": statistics.median(r["time_s"] for r in steady),
                     "frames": rows}
    return out


def main():
    out = sys.argv[1]
    arg = lambda k, d: sys.argv[sys.argv.index(k) + 1] if k in sys.argv else d  # noqa: E731
    n, nframes = int(arg("--dims", "512")), int(arg("--frames", "4"))
    latencies = [int(x) for x in arg("--latency-ms", "0,20").split(",")]
    # A lossless first frame in place fills every level-0 brick its rays reach, in memory (no
    # brick is evicted yet): leave it out for stores near the machine's RAM.
    modes = arg("--modes", "lod,lossless").split(",")
    keep = arg("--keep", None)
    tmp = keep or tempfile.mkdtemp(prefix="voxcast-remote-")
    try:
        store = os.path.join(tmp, "img.ome.zarr")
        ds = os.path.join(tmp, "img.vxc")
        done = os.path.join(tmp, "prepared.json")
        if keep and os.path.exists(done):
            with open(done) as fh:
                prep = json.load(fh)
            if prep["dims"] != n:
                sys.exit(f"{keep} holds a {prep['dims']}^3 store, not {n}^3")
            write_s = prep["write_s"]
        else:
            t = time.perf_counter()
            write_store(store, n)
            write_s = time.perf_counter() - t
            t = time.perf_counter()
            voxcast.convert(store, ds)
            with open(done, "w") as fh:
                json.dump({"dims": n, "write_s": write_s, "convert_s": time.perf_counter() - t}, fh)
        store_bytes = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(store) for f in fs)
        if "--prepare-only" in sys.argv:
            print(f"{n}^3 u16 store of {store_bytes / 1e9:.2f} GB and its conversion in {tmp}")
            return
        load0 = os.getloadavg()[0]
        results = {"converted": case(ds, nframes, modes), "in place, folder": case(store, nframes, modes)}
        here = os.path.dirname(os.path.abspath(__file__))
        for ms in latencies:
            port = free_port()
            srv = subprocess.Popen([sys.executable, os.path.join(here, "serve_store.py"), tmp, str(port), str(ms)],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                for _ in range(100):
                    try:
                        socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                        break
                    except OSError:
                        time.sleep(0.05)
                results[f"in place, HTTP +{ms} ms"] = case(f"http://127.0.0.1:{port}/img.ome.zarr", nframes, modes)
            finally:
                srv.kill()
                srv.wait()
        report = {"dims": [n] * 3, "modes": modes, "dtype": "u16", "store_bytes": store_bytes, "write_s": write_s,
                  "image": [512, 512], "frames": nframes, "cpus": os.cpu_count(),
                  "load_avg_1min": [load0, os.getloadavg()[0]], "results": results}
        with open(out, "w") as fh:
            json.dump(report, fh, indent=1)
        print(f"{n}^3 u16, store {store_bytes / 1e9:.2f} GB, load {load0:.2f} -> {os.getloadavg()[0]:.2f}")
        for k, r in results.items():
            for mode in modes:
                f, m = r[mode]["first"], r[mode]
                print(f"{k:24} {mode:8} first {f['time_s']:7.2f} s ({f['requests']:6} requests, "
                      f"{f['body_bytes'] / 1e6:8.1f} MB, {f['waited_s']:7.1f} s waited)  "
                      f"steady {m['steady_median_time_s']:6.3f} s ({m['frames'][-1]['requests']} requests)")
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
