#!/usr/bin/env python3
"""Voxcast from Python, start to finish: numpy array -> dataset -> samples -> rendered PNGs.

    pip install ./python            # from the repository root (builds the Rust extension)
    python examples/python/quickstart.py [OUT_DIR]

Writes OUT_DIR/quickstart (the dataset) and three PNGs: lossless, per-ray LOD and a uniform
coarse level, and prints what each frame cost. OUT_DIR defaults to a new temporary folder.
"""

import sys
import tempfile
from pathlib import Path

import numpy as np
import voxcast


def main():
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="voxcast-"))
    out.mkdir(parents=True, exist_ok=True)

    # 1. A (D, H, W) = (96, 128, 160) uint16 volume: two soft shells. x is the fastest axis.
    z, y, x = np.ogrid[0:96, 0:128, 0:160]
    r1 = np.sqrt((x - 60.0) ** 2 + (y - 64.0) ** 2 + (z - 48.0) ** 2)
    r2 = np.sqrt((x - 110.0) ** 2 + (y - 70.0) ** 2 + (z - 50.0) ** 2)
    volume = (30000 * np.exp(-((r1 - 30) ** 2) / 20) + 50000 * np.exp(-(r2**2) / 150)).astype(np.uint16)

    # 2. Convert: bricks of 32^3, at most 64 MiB of converter memory (it streams slab by slab).
    report = voxcast.convert(volume, out / "quickstart", brick=32, memory="64M", force=True)
    print(f"converted {report['input_bytes'] / 1e6:.1f} MB in {report['seconds']:.2f} s, "
          f"{report['percent_of_raw']:.0f} % of raw, {report['constant_percent']:.0f} % of bricks constant")

    # 3. Open and sample: points are (x, y, z); voxel (x, y, z) is volume[z, y, x].
    ds = voxcast.open(out / "quickstart")
    print(ds, "levels:", ds.levels)
    pts = np.array([[110, 70, 50], [60.5, 64.25, 18.0]])
    print("samples:", ds.sample(pts), "array at the first point:", volume[50, 70, 110])

    # 4. Render: lossless, per-ray level of detail, and a uniform coarse level.
    camera = voxcast.Camera.orbit(azimuth=40, elevation=25, distance=2.0)
    tf = voxcast.TransferFunction.from_points(
        [(0.0, 0.1, 0.2, 0.6), (0.4, 0.9, 0.5, 0.2), (1.0, 1.0, 1.0, 0.9)],
        opacity=[(0.0, 0.0), (0.15, 0.0), (0.5, 20.0), (1.0, 60.0)],
    )
    for name, lod in [("lossless", dict(lossless=True)), ("lod", dict(quality=1.0)), ("level2", dict(level=2))]:
        img = ds.render(camera=camera, tf=tf, size=(320, 240), **lod)
        img.save(out / f"{name}.png")
        s = img.stats
        print(f"{name:9s} {s['time_s'] * 1e3:6.1f} ms  mean level {s['mean_level']:.2f}  "
              f"{s['samples'] / 1e6:.1f} M samples  -> {out / (name + '.png')}")
    ref = ds.render(camera=camera, tf=tf, size=(320, 240), lossless=True)
    lod = ds.render(camera=camera, tf=tf, size=(320, 240))
    print(f"PSNR of the LOD frame against lossless: {voxcast.psnr(lod, ref):.1f} dB")


if __name__ == "__main__":
    main()
