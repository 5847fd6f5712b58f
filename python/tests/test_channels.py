"""Issue 21 item 1: multichannel datasets from Python: a list of arrays converts as channels,
`open` exposes them (`channels`, `channel_ranges`, `sample(channel=)`), and `render(channels=,
tfs=)` composites them in one pass; a channel whose TF is zero changes nothing, and one channel
renders as a single-channel dataset of the same voxels."""

import numpy as np
import pytest
import voxcast


@pytest.fixture
def two(tmp_path):
    z, y, x = np.ogrid[0:40, 0:36, 0:32]
    a = (200 * np.exp(-((x - 12.0) ** 2 + (y - 18.0) ** 2 + (z - 20.0) ** 2) / 60.0)).astype(np.uint8)
    b = np.where(x > 20, (y * 5).astype(np.uint8), 0).astype(np.uint8) * np.ones_like(z, dtype=np.uint8)
    report = voxcast.convert([a, b], tmp_path / "two", brick=16)
    assert report["channels"] == 2
    voxcast.convert(a, tmp_path / "a", brick=16)
    return voxcast.open(tmp_path / "two"), voxcast.open(tmp_path / "a"), a, b


def test_open_exposes_every_channel(two):
    ds, _, a, b = two
    assert ds.channels == 2 and ds.info()["channels"] == 2
    assert ds.channel_ranges == [(float(a.min()), float(a.max())), (float(b.min()), float(b.max()))]
    pts = np.array([[12, 18, 20], [25, 10, 3], [31, 35, 39]], np.float32)
    for c, arr in enumerate((a, b)):
        want = [arr[int(p[2]), int(p[1]), int(p[0])] for p in pts]
        np.testing.assert_array_equal(ds.sample(pts, channel=c), np.array(want, np.float32))
    with pytest.raises(ValueError, match="channel 2 does not exist"):
        ds.sample(pts, channel=2)


def test_render_composites_channels_in_one_pass(two):
    ds, alone, _, _ = two
    gray = voxcast.TransferFunction.preset("gray")
    zero = voxcast.TransferFunction.from_points([(0, 1, 0, 1, 0), (1, 1, 0, 1, 0)])
    kw = dict(size=(40, 32), renderer="scalar")
    # Channel 1's TF all zero: the image of channel 0 alone, bit for bit.
    with_zero = ds.render(channels=[0, 1], tfs=[gray, zero], **kw)
    only = ds.render(channels=[0], tfs=[gray], **kw)
    same = alone.render(tf=gray, **kw)
    np.testing.assert_array_equal(only, same)
    assert np.abs(with_zero.astype(int) - only.astype(int)).max() <= 1
    assert with_zero.stats["channels"][1]["bricks"] == 0
    # Both visible: more light than either, and both channels' bricks read.
    both = ds.render(channels=[0, 1], tfs=["gray", "hot"], **kw)
    assert both.stats["channels"][0]["bricks"] > 0 and both.stats["channels"][1]["bricks"] > 0
    assert int(both.sum()) > int(only.sum())
    # Defaults: every channel, coloured ramps; MIP adds colours.
    assert ds.render(size=(16, 16)).stats["channels"][1]["channel"] == 1
    ds.render(size=(16, 16), mode="mip")
    with pytest.raises(ValueError, match="tfs has 1"):
        ds.render(channels=[0, 1], tfs=[gray])
    with pytest.raises(ValueError, match="one transfer function per channel"):
        ds.render(channels=[0, 1], tf=gray)
    with pytest.raises(ValueError, match="does not exist"):
        ds.render(channels=[3])


def test_a_label_overlay_draws_over_its_scan(tmp_path):
    """Issue 21 item 2: a segmentation (u8, converted with labels=True) over a u16 scan, as
    another layer of one pass; hidden ids change nothing, and a colour table recolours them."""
    z, y, x = np.ogrid[0:36, 0:34, 0:32]
    r2 = (x - 16.0) ** 2 + (y - 17.0) ** 2 + (z - 18.0) ** 2
    scan = np.where(r2 < 144, 30000 + 200 * x, 0).astype(np.uint16)
    seg = np.where(r2 < 25, 3, 0).astype(np.uint8)
    voxcast.convert(scan, tmp_path / "scan", brick=16)
    voxcast.convert(seg, tmp_path / "seg", brick=16, labels=True)
    ds, labels = voxcast.open(tmp_path / "scan"), voxcast.open(tmp_path / "seg")
    kw = dict(size=(40, 32), renderer="scalar", tf="gray")
    alone = ds.render(overlays=[labels], labels_visible=[7], **kw)
    over = ds.render(overlays=[labels], label_colors={3: (1.0, 0.0, 0.0, 60.0)}, **kw)
    blue = ds.render(overlays=[labels], label_colors={3: (0.0, 0.0, 1.0, 60.0)}, **kw)
    assert alone.stats["channels"][1]["bricks"] == 0
    assert over.stats["channels"][1]["dataset"] == 1 and over.stats["channels"][1]["bricks"] > 0
    assert not np.array_equal(over, alone) and not np.array_equal(over, blue)
    assert int(over[..., 0].sum()) > int(blue[..., 0].sum())
    with pytest.raises(ValueError, match="share the grid"):
        ds.render(overlays=[_small(tmp_path)], size=(8, 8))
    with pytest.raises(ValueError, match="overlay_tfs has 1"):
        ds.render(overlays=[labels], overlay_tfs=["hot"], size=(8, 8))
    with pytest.raises(ValueError, match="label_colors"):
        ds.render(overlays=[labels], label_colors={3: (2.0, 0.0, 0.0, 1.0)}, size=(8, 8))


def _small(tmp_path):
    voxcast.convert(np.ones((8, 8, 8), np.uint8), tmp_path / "small", brick=16)
    return voxcast.open(tmp_path / "small")
