"""Converting numpy arrays and array-likes, then sampling: against closed forms and scipy."""

import numpy as np
import pytest
import voxcast
from scipy.ndimage import map_coordinates


def random_points(shape, n, seed):
    """n random (x, y, z) index-space points inside a (D, H, W) volume, plus its 8 corners."""
    d, h, w = shape
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 1, size=(n, 3)) * [w - 1, h - 1, d - 1]
    corners = np.array([[x, y, z] for x in (0, w - 1) for y in (0, h - 1) for z in (0, d - 1)], float)
    return np.vstack([pts, corners])


def scipy_sample(a, pts):
    """scipy's trilinear interpolation of a (D, H, W) array at (x, y, z) points, in float64."""
    return map_coordinates(a.astype(np.float64), [pts[:, 2], pts[:, 1], pts[:, 0]], order=1)


def test_integer_points_equal_the_array(tmp_path, ramp):
    voxcast.convert(ramp, tmp_path / "ds", brick=16)
    ds = voxcast.open(tmp_path / "ds")
    assert ds.shape == ramp.shape == (37, 29, 45)
    assert ds.dims == (45, 29, 37)
    assert ds.dtype == np.uint16
    assert ds.spacing == (1.0, 1.0, 1.0)
    assert ds.brick == 16
    # Every voxel: sample at (x, y, z) is a[z, y, x], exactly.
    z, y, x = np.meshgrid(*[np.arange(n) for n in ramp.shape], indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    np.testing.assert_array_equal(ds.sample(pts), ramp.ravel().astype(np.float32))


@pytest.mark.parametrize("brick", [16, 32])
@pytest.mark.parametrize("layout", ["morton", "linear"])
def test_sample_matches_scipy_map_coordinates(tmp_path, noise, ramp, brick, layout):
    for name, a in [("noise", noise), ("ramp", ramp)]:
        out = tmp_path / f"{name}-{brick}-{layout}"
        voxcast.convert(a, out, brick=brick, layout=layout)
        ds = voxcast.open(out)
        pts = random_points(a.shape, 3000, seed=brick)
        got = ds.sample(pts)
        want = scipy_sample(a, pts)
        assert got.dtype == np.float32 and got.shape == (len(pts),)
        # f32 trilinear against f64: a few ulps of the largest value.
        scale = float(np.abs(a).max())
        np.testing.assert_allclose(got, want, rtol=0, atol=4e-6 * scale)


def test_sample_keeps_the_leading_shape(tmp_path, ramp):
    voxcast.convert(ramp, tmp_path / "ds", brick=16)
    ds = voxcast.open(tmp_path / "ds")
    grid = np.zeros((4, 5, 3))
    grid[..., 0] = 2.0  # x = 2 everywhere
    assert ds.sample(grid).shape == (4, 5)
    assert np.all(ds.sample(grid) == ramp[0, 0, 2])
    assert float(ds.sample([3.0, 1.0, 2.0])) == ramp[2, 1, 3]


def test_coarse_levels_of_a_linear_volume_are_linear(tmp_path):
    # The (1/4, 1/2, 1/4) filter reproduces a linear function away from the clamped edges, and
    # level-l voxel j sits at level-0 position j * 2^l, so sampling level l there gives f itself.
    d, h, w = 40, 36, 70
    z, y, x = np.meshgrid(np.arange(d), np.arange(h), np.arange(w), indexing="ij")
    a = (0.5 * x + 2.0 * y - 1.25 * z + 100).astype(np.float32)
    voxcast.convert(a, tmp_path / "lin", brick=16)
    ds = voxcast.open(tmp_path / "lin")
    assert ds.levels == 4
    for level in range(1, 3):
        s = 2**level
        # Interior points of level l (one level-l voxel away from every edge).
        xs = np.arange(s, w - 1 - s, s)
        ys = np.arange(s, h - 1 - s, s)
        zs = np.arange(s, d - 1 - s, s)
        px, py, pz = np.meshgrid(xs, ys, zs, indexing="ij")
        pts = np.stack([px.ravel(), py.ravel(), pz.ravel()], axis=1).astype(float)
        want = 0.5 * pts[:, 0] + 2.0 * pts[:, 1] - 1.25 * pts[:, 2] + 100
        np.testing.assert_allclose(ds.sample(pts, level=level), want, rtol=1e-6)


def test_constant_volume_samples_its_value_everywhere(tmp_path):
    a = np.full((20, 20, 20), 7, np.uint8)
    report = voxcast.convert(a, tmp_path / "c", brick=16)
    assert report["constant_bricks"] == report["total_bricks"]
    ds = voxcast.open(tmp_path / "c")
    pts = random_points(a.shape, 200, seed=1)
    for level in range(ds.levels):
        assert np.all(ds.sample(pts, level=level) == 7.0)


@pytest.mark.parametrize(
    "dtype", [np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.float32, np.float64, np.bool_]
)
def test_every_numpy_type_that_voxcast_stores(tmp_path, dtype):
    rng = np.random.default_rng(3)
    a = rng.integers(0, 100, size=(17, 18, 19)).astype(dtype)
    voxcast.convert(a, tmp_path / "t", brick=16)
    ds = voxcast.open(tmp_path / "t")
    expected = {np.float64: np.float32, np.bool_: np.uint8}.get(dtype, dtype)
    assert ds.dtype == expected
    pts = random_points(a.shape, 500, seed=2)
    np.testing.assert_allclose(ds.sample(pts), scipy_sample(a.astype(expected), pts), atol=1e-3)


def test_explicit_dtype_casts_and_big_endian_is_read(tmp_path, ramp):
    voxcast.convert(ramp.astype(np.int64), tmp_path / "i64", brick=16, dtype="uint16")
    voxcast.convert(ramp.astype(">u2"), tmp_path / "be", brick=16)
    pts = random_points(ramp.shape, 300, seed=4)
    want = voxcast.open(tmp_path / "i64").sample(pts)
    np.testing.assert_array_equal(voxcast.open(tmp_path / "be").sample(pts), want)
    np.testing.assert_allclose(want, scipy_sample(ramp, pts), atol=0.05)


def test_non_contiguous_views_and_lists(tmp_path, ramp):
    view = np.asfortranarray(ramp)[:, ::-1, :]
    voxcast.convert(view, tmp_path / "v", brick=16)
    pts = random_points(ramp.shape, 300, seed=5)
    np.testing.assert_allclose(voxcast.open(tmp_path / "v").sample(pts), scipy_sample(view, pts), atol=0.05)
    small = [[[1, 2], [3, 4]], [[5, 6], [7, 8]]]
    voxcast.convert(np.asarray(small, np.uint8), tmp_path / "l", brick=16)
    assert float(voxcast.open(tmp_path / "l").sample([1, 0, 1])) == 6.0


class LazyRamp:
    """An array-like that computes each requested slab (like a dask or zarr array would read it)
    and records the slabs asked for."""

    def __init__(self, shape):
        self.shape = shape
        self.dtype = np.dtype(np.float32)
        self.requests = []

    def __getitem__(self, key):
        zs, ys, xs = key
        self.requests.append((zs.start, zs.stop))
        z, y, x = np.meshgrid(
            np.arange(zs.start, zs.stop), np.arange(ys.start, ys.stop), np.arange(xs.start, xs.stop), indexing="ij"
        )
        return (np.sin(0.3 * x) + np.cos(0.2 * y) * z).astype(np.float32)


def test_array_like_is_read_slab_by_slab(tmp_path):
    lazy = LazyRamp((60, 40, 50))
    voxcast.convert(lazy, tmp_path / "lazy", brick=16, memory="1M", threads=1)
    # It was read in several slabs, not at once.
    assert len(lazy.requests) > 1
    full = lazy[slice(0, 60), slice(0, 40), slice(0, 50)]
    ds = voxcast.open(tmp_path / "lazy")
    pts = random_points(full.shape, 2000, seed=6)
    np.testing.assert_allclose(ds.sample(pts), scipy_sample(full, pts), atol=1e-4)


def test_spacing_and_report(tmp_path, ramp):
    report = voxcast.convert(ramp, tmp_path / "s", brick=32, spacing=(2.0, 0.5, 0.25))
    ds = voxcast.open(tmp_path / "s")
    assert ds.spacing == (2.0, 0.5, 0.25)
    info = ds.info()
    assert info["shape"] == (37, 29, 45) and info["dims"] == (45, 29, 37)
    assert info["dtype"] == "u16" and info["brick"] == 32 and info["layout"] == "morton"
    assert info["value_range"] == (float(ramp.min()), float(ramp.max()))
    assert info["levels"] == ds.levels == len(info["level_info"]) == len(report["levels"])
    assert info["level_info"][0]["shape"] == ramp.shape
    assert report["input_bytes"] == ramp.nbytes
    assert report["data_bytes"] == info["data_bytes"]
    assert report["total_bricks"] == info["nodes"]


def test_progress_reaches_the_total(tmp_path, ramp):
    calls = []
    voxcast.convert(ramp, tmp_path / "p", brick=16, progress=lambda done, total: calls.append((done, total)))
    assert calls[0][0] == 0
    assert calls[-1][0] == calls[-1][1] > 0
    assert all(a[0] <= b[0] for a, b in zip(calls, calls[1:]))


def test_raw_file_path(tmp_path, ramp):
    raw = tmp_path / "v.raw"
    raw.write_bytes(b"\0" * 16 + ramp.tobytes())
    report = voxcast.convert(str(raw), tmp_path / "r", brick=16, shape=ramp.shape, dtype="uint16", header_bytes=16)
    # A raw file is mapped, not read (docs/importers.md): level 0, then again the finer box that
    # level 1 is filtered from (one slab here: every voxel twice); an array is read.
    assert report["mapped_bytes"] == 2 * ramp.nbytes
    assert voxcast.convert(ramp, tmp_path / "a", brick=16)["mapped_bytes"] == 0
    big = tmp_path / "be.raw"
    big.write_bytes(ramp.astype(">u2").tobytes())
    voxcast.convert(big, tmp_path / "b", brick=16, shape=ramp.shape, dtype=np.uint16, endian="big")
    pts = random_points(ramp.shape, 300, seed=8)
    want = scipy_sample(ramp, pts)
    np.testing.assert_allclose(voxcast.open(tmp_path / "r").sample(pts), want, atol=0.05)
    np.testing.assert_allclose(voxcast.open(tmp_path / "b").sample(pts), want, atol=0.05)


def test_importer_path_nrrd(tmp_path, ramp):
    # An attached raw NRRD: the importer reads dims, type and spacing from its header.
    header = (
        "NRRD0004\ntype: uint16\ndimension: 3\nsizes: 45 29 37\nendian: little\n"
        "encoding: raw\nspacings: 0.5 1 2\n\n"
    )
    path = tmp_path / "v.nrrd"
    path.write_bytes(header.encode() + ramp.tobytes())
    voxcast.convert(path, tmp_path / "n", brick=16)
    ds = voxcast.open(tmp_path / "n")
    assert ds.shape == ramp.shape and ds.dtype == np.uint16
    assert ds.spacing == (2.0, 1.0, 0.5)
    pts = random_points(ramp.shape, 300, seed=9)
    np.testing.assert_allclose(ds.sample(pts), scipy_sample(ramp, pts), atol=0.05)
    # The caller's spacing wins over the file's.
    voxcast.convert(path, tmp_path / "n2", brick=16, spacing=(1.0, 1.0, 3.0))
    assert voxcast.open(tmp_path / "n2").spacing == (1.0, 1.0, 3.0)
    with pytest.raises(voxcast.VoxcastError, match="channel"):
        voxcast.convert(path, tmp_path / "n3", channel=2)


def test_unrecognised_file_asks_for_shape_and_dtype(tmp_path):
    path = tmp_path / "mystery.bin"
    path.write_bytes(b"\1\2\3\4" * 100)
    with pytest.raises(voxcast.VoxcastError, match="shape="):
        voxcast.convert(path, tmp_path / "o")
    with pytest.raises(ValueError, match="unknown format"):
        voxcast.convert(path, tmp_path / "o", format="hdf9")
    with pytest.raises(TypeError, match="select what to read"):
        voxcast.convert(np.zeros((2, 2, 2), np.uint8), tmp_path / "o", channel=1)


def test_real_zarr_array_converts_chunk_by_chunk(tmp_path, noise):
    zarr = pytest.importorskip("zarr")
    z = zarr.open_array(str(tmp_path / "a.zarr"), mode="w", shape=noise.shape, chunks=(8, 16, 16), dtype=noise.dtype)
    z[:] = noise
    voxcast.convert(z, tmp_path / "z", brick=16, memory="1M", threads=1)
    ds = voxcast.open(tmp_path / "z")
    assert ds.shape == noise.shape
    pts = random_points(noise.shape, 2000, seed=8)
    np.testing.assert_allclose(ds.sample(pts), scipy_sample(noise, pts), atol=1e-5)


def test_real_dask_array_converts_slab_by_slab(tmp_path, ramp):
    da = pytest.importorskip("dask.array")
    lazy = (da.from_array(ramp, chunks=(5, 29, 45)) // 3 + 7).astype(np.uint16)
    voxcast.convert(lazy, tmp_path / "d", brick=16, memory="1M", threads=1)
    ds = voxcast.open(tmp_path / "d")
    assert ds.dtype == np.dtype(np.uint16)
    pts = random_points(ramp.shape, 2000, seed=9)
    want = scipy_sample((ramp // 3 + 7).astype(np.uint16), pts)
    np.testing.assert_allclose(ds.sample(pts), want, rtol=1e-6, atol=1e-2)
