"""Issue 20: voxcast.open(STORE) reads an OME-Zarr multiscale image in place (no conversion)."""

import json

import numpy as np
import voxcast


def write_store(root, a, chunk=16):
    """An OME-Zarr 0.4 image on Zarr v2 with level 0 only, uncompressed chunks written by hand."""
    (root / "0").mkdir(parents=True)
    (root / ".zgroup").write_text(json.dumps({"zarr_format": 2}))
    ms = {"version": "0.4", "axes": ["z", "y", "x"],
          "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": [1, 1, 1]}]}]}
    (root / ".zattrs").write_text(json.dumps({"multiscales": [ms]}))
    meta = {"zarr_format": 2, "shape": list(a.shape), "chunks": [chunk] * 3, "dtype": "<u2",
            "compressor": None, "fill_value": 0, "order": "C", "filters": None}
    (root / "0" / ".zarray").write_text(json.dumps(meta))
    n = [-(-s // chunk) for s in a.shape]
    for cz in range(n[0]):
        for cy in range(n[1]):
            for cx in range(n[2]):
                c = np.zeros((chunk,) * 3, "<u2")
                part = a[cz * chunk:(cz + 1) * chunk, cy * chunk:(cy + 1) * chunk, cx * chunk:(cx + 1) * chunk]
                c[:part.shape[0], :part.shape[1], :part.shape[2]] = part
                (root / "0" / f"{cz}.{cy}.{cx}").write_bytes(c.tobytes())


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
