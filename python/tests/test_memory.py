"""A memmap (and a lazy array-like) larger than the memory budget converts with peak memory
bounded: each conversion runs in a fresh subprocess that reports its peak RSS (VmHWM)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import voxcast

# (D, H, W) uint16: 256 * 512 * 1024 * 2 bytes = 256 MiB.
SHAPE = (256, 512, 1024)
NBYTES = int(np.prod(SHAPE)) * 2
BUDGET = 32 << 20

CHILD = r"""
import json, sys, time
import numpy as np
import voxcast

def vmhwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024

kind, raw, out, shape, budget = sys.argv[1], sys.argv[2], sys.argv[3], tuple(json.loads(sys.argv[4])), int(sys.argv[5])

class Lazy:
    # Computes the same values as the file, slab by slab (nothing is read or cached).
    shape = shape
    dtype = np.dtype(np.uint16)
    def __getitem__(self, key):
        # uint16 arithmetic wraps modulo 65536, so no wider temporaries are needed.
        z, y, x = (np.arange(s.start, s.stop, dtype=np.uint16) for s in key)
        out = np.empty((len(z), len(y), len(x)), np.uint16)
        np.add(x[None, None, :], np.uint16(3) * y[None, :, None], out=out)
        out += np.uint16(7) * z[:, None, None]
        return out

mm = np.memmap(raw, dtype=np.uint16, mode="r", shape=shape)
source = {"memmap": mm, "memmap-view": mm[:, :, :], "lazy": Lazy()}[kind]
before = vmhwm()
t = time.perf_counter()
report = voxcast.convert(source, out, brick=64, memory=budget, threads=2)
seconds = time.perf_counter() - t
print(json.dumps({"before": before, "peak": vmhwm(), "seconds": seconds, "report_peak": report["peak_rss"]}))
"""


@pytest.fixture(scope="module")
def big_raw(tmp_path_factory):
    """A 256 MiB raw file written plane by plane (never held in memory), deleted afterwards."""
    path = tmp_path_factory.mktemp("big") / "big.u16"
    d, h, w = SHAPE
    y, x = np.ogrid[0:h, 0:w]
    with open(path, "wb") as f:
        for z in range(d):
            f.write(((x + 3 * y + 7 * z) % 65536).astype(np.uint16).tobytes())
    yield path
    os.remove(path)


def run_child(kind, raw, out):
    cmd = [sys.executable, "-c", CHILD, kind, str(raw), str(out), json.dumps(SHAPE), str(BUDGET)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("kind", ["memmap", "lazy"])
def test_larger_than_budget_converts_with_bounded_peak_memory(tmp_path, big_raw, kind):
    out = tmp_path / kind
    m = run_child(kind, big_raw, out)
    print(f"\n{kind}: {NBYTES >> 20} MiB input, budget {BUDGET >> 20} MiB: peak RSS {m['peak'] / 2**20:.0f} MiB "
          f"(before converting {m['before'] / 2**20:.0f} MiB), {m['seconds']:.2f} s")
    # Peak memory is the interpreter plus about the budget, far below the array's size.
    assert m["peak"] - m["before"] < 3 * BUDGET
    assert m["peak"] < NBYTES / 2
    # And the result is right: sample voxels against the closed form.
    ds = voxcast.open(out)
    assert ds.shape == SHAPE
    rng = np.random.default_rng(0)
    pts = rng.integers(0, [SHAPE[2], SHAPE[1], SHAPE[0]], size=(2000, 3))
    want = (pts[:, 0] + 3 * pts[:, 1] + 7 * pts[:, 2]) % 65536
    np.testing.assert_array_equal(ds.sample(pts), want.astype(np.float32))


def test_memmap_and_its_view_and_the_array_give_the_same_dataset(tmp_path, ramp):
    raw = tmp_path / "r.u16"
    ramp.tofile(raw)
    mm = np.memmap(raw, dtype=np.uint16, mode="r", shape=ramp.shape)
    for name, src in [("array", ramp), ("memmap", mm), ("view", mm[:, 2:, :])]:
        voxcast.convert(src, tmp_path / name, brick=16)
    a = voxcast.open(tmp_path / "array")
    pts = np.random.default_rng(1).uniform(0, 28, size=(500, 3))
    np.testing.assert_array_equal(voxcast.open(tmp_path / "memmap").sample(pts), a.sample(pts))
    v = voxcast.open(tmp_path / "view")
    assert v.shape == (37, 27, 45)
    np.testing.assert_array_equal(v.sample(pts[:, :] * [1, 0, 1]), a.sample(pts[:, :] * [1, 0, 1] + [0, 2, 0]))


def test_copy_on_write_memmap_changes_are_converted(tmp_path, ramp):
    raw = tmp_path / "r.u16"
    ramp.tofile(raw)
    mm = np.memmap(raw, dtype=np.uint16, mode="c", shape=ramp.shape)
    mm[5, 6, 7] = 12345  # only in this process's private copy, not in the file
    voxcast.convert(mm, tmp_path / "cow", brick=16)
    assert float(voxcast.open(tmp_path / "cow").sample([7, 6, 5])) == 12345.0
    # A file longer than the memmap (trailing bytes) is read by slicing, also correctly.
    with open(raw, "ab") as f:
        f.write(b"trailer")
    mm = np.memmap(raw, dtype=np.uint16, mode="r", shape=ramp.shape)
    voxcast.convert(mm, tmp_path / "long", brick=16)
    assert float(voxcast.open(tmp_path / "long").sample([7, 6, 5])) == ramp[5, 6, 7]
