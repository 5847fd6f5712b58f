"""Issue 20: voxcast.open(STORE) reads an OME-Zarr multiscale image in place (no conversion)."""

import json

import numpy as np
import voxcast


def write_store(root, a, chunk=16, levels=1):
    """An OME-Zarr 0.4 image on Zarr v2, uncompressed chunks written by hand: `levels` datasets,
    dataset k being level 0 sampled every 2^k voxels."""
    root.mkdir(parents=True)
    (root / ".zgroup").write_text(json.dumps({"zarr_format": 2}))
    ms = {"version": "0.4", "axes": ["z", "y", "x"],
          "datasets": [{"path": str(k), "coordinateTransformations": [{"type": "scale", "scale": [2 ** k] * 3}]}
                       for k in range(levels)]}
    (root / ".zattrs").write_text(json.dumps({"multiscales": [ms]}))
    for k in range(levels):
        lv = a[::2 ** k, ::2 ** k, ::2 ** k]
        (root / str(k)).mkdir(parents=True)
        meta = {"zarr_format": 2, "shape": list(lv.shape), "chunks": [chunk] * 3, "dtype": "<u2",
                "compressor": None, "fill_value": 0, "order": "C", "filters": None}
        (root / str(k) / ".zarray").write_text(json.dumps(meta))
        n = [-(-s // chunk) for s in lv.shape]
        for cz in range(n[0]):
            for cy in range(n[1]):
                for cx in range(n[2]):
                    c = np.zeros((chunk,) * 3, "<u2")
                    part = lv[cz * chunk:(cz + 1) * chunk, cy * chunk:(cy + 1) * chunk, cx * chunk:(cx + 1) * chunk]
                    c[:part.shape[0], :part.shape[1], :part.shape[2]] = part
                    (root / str(k) / f"{cz}.{cy}.{cx}").write_bytes(c.tobytes())


def test_a_store_samples_like_its_voxels_and_renders_like_its_conversion(tmp_path, ramp):
    store = tmp_path / "img.zarr"
    write_store(store, ramp)
    ds = voxcast.open(store)
    assert ds.shape == ramp.shape
    z, y, x = np.meshgrid(*[np.arange(n) for n in ramp.shape], indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    np.testing.assert_array_equal(ds.sample(pts), ramp.ravel().astype(np.float32))
    voxcast.convert(ramp, tmp_path / "ds", brick=64)
    conv = voxcast.open(tmp_path / "ds")
    a = ds.render(size=(64, 48), lossless=True)
    b = conv.render(size=(64, 48), lossless=True)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_render_keeps_a_stores_filled_bricks_within_its_budget(tmp_path, ramp):
    """Bricks read in place live in the process; a frame first drops those over its budget (the
    least recently used), and a dropped brick is read again, exactly, when needed."""
    # 3 x 2 x 2 bricks of 64 at level 0; the top brick, of level 2, is read from the store.
    a = (np.arange(90 * 100 * 130) * 7 % 60000).reshape(90, 100, 130).astype(np.uint16)
    store = tmp_path / "img.zarr"
    write_store(store, a, chunk=32, levels=3)
    ds = voxcast.open(store)
    assert ds.memory_bytes == 0
    first = np.asarray(ds.render(size=(64, 48), lossless=True))
    filled = ds.memory_bytes
    assert filled > 0
    # A budget of one byte: the frame starts by dropping every brick, then reads its top one.
    ds.render(size=(64, 48), budget=1)
    assert 0 < ds.memory_bytes < filled / 4
    again = np.asarray(ds.render(size=(64, 48), lossless=True, budget="none"))
    np.testing.assert_array_equal(again, first)
    assert ds.memory_bytes >= filled
    # A mapped dataset holds none of its own.
    voxcast.convert(ramp, tmp_path / "ds", brick=64)
    conv = voxcast.open(tmp_path / "ds")
    conv.render(size=(32, 24))
    assert conv.memory_bytes == 0
