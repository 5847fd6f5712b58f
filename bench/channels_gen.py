"""A 3-channel NIfTI vector image (dim 5) for bench/channels.sh: a ball, a slab and a shell of
uint16, N^3 each (argv: output path, N)."""
import numpy as np, sys
N = int(sys.argv[2]) if len(sys.argv) > 2 else 256
z, y, x = np.meshgrid(np.arange(N), np.arange(N), np.arange(N), indexing="ij")
c = N / 2
r = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2)
ch0 = np.where(r < N * 0.3, 20000 + 20000 * np.sin(x / 9.0) * np.cos(y / 7.0), 0)
ch1 = np.where((x > N * 0.55) & (z < N * 0.5), 30000 + 100 * (y % 50), 0)
ch2 = np.where(np.abs(r - N * 0.4) < N * 0.03, 50000, 0)
chs = [a.astype(np.uint16) for a in (ch0, ch1, ch2)]
# NIfTI-1, dim 5 vector of 3 components, x fastest: component after component.
hdr = np.zeros(352, np.uint8)
def put(off, val, dt):
    b = np.array(val, dt).tobytes(); hdr[off:off + len(b)] = np.frombuffer(b, np.uint8)
put(0, 348, "<i4")
put(40, [5, N, N, N, 1, 3, 1, 1], "<i2")
put(68, 1007, "<i2"); put(70, 512, "<i2"); put(72, 16, "<i2")
put(76, [1.0] * 8, "<f4"); put(108, 352.0, "<f4")
hdr[344:348] = np.frombuffer(b"n+1\0", np.uint8)
with open(sys.argv[1], "wb") as f:
    f.write(hdr.tobytes())
    for a in chs:
        f.write(np.ascontiguousarray(a.astype("<u2")).tobytes())
