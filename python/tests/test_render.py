"""Rendering from Python: closed-form images, the Image type, transfer functions, cameras, errors."""

import json
import math

import numpy as np
import pytest
import voxcast


@pytest.fixture
def blob(tmp_path):
    """A 48^3 uint8 Gaussian blob, converted with 16^3 bricks."""
    z, y, x = np.ogrid[0:48, 0:48, 0:48]
    a = (255 * np.exp(-((x - 24.0) ** 2 + (y - 20.0) ** 2 + (z - 26.0) ** 2) / 150.0)).astype(np.uint8)
    voxcast.convert(a, tmp_path / "blob", brick=16)
    return voxcast.open(tmp_path / "blob")


def test_camera_orbit_defaults_follow_the_design():
    c = voxcast.Camera.orbit()
    az, el, d = math.radians(30), math.radians(20), 2.2
    want = (d * math.cos(el) * math.cos(az), d * math.cos(el) * math.sin(az), d * math.sin(el))
    np.testing.assert_allclose(c.eye, want, rtol=1e-12)
    assert c.target == (0.0, 0.0, 0.0) and c.up == (0.0, 0.0, 1.0) and c.fov == 35.0
    c = voxcast.Camera.orbit(azimuth=90, elevation=0, distance=3, fov=50, target=(0.1, 0, 0))
    np.testing.assert_allclose(c.eye, (0.1, 3.0, 0.0), atol=1e-12)
    assert c.fov == 50 and c.projection == "perspective"


def test_empty_volume_renders_the_background(tmp_path):
    voxcast.convert(np.zeros((20, 20, 20), np.uint8), tmp_path / "z", brick=16)
    ds = voxcast.open(tmp_path / "z")
    img = ds.render(tf="gray", size=(31, 17), background=(0.2, 0.4, 0.6))
    assert isinstance(img, voxcast.Image) and isinstance(img, np.ndarray)
    assert img.shape == (17, 31, 3) and img.dtype == np.uint8
    want = [round(0.2 * 255), round(0.4 * 255), round(0.6 * 255)]
    assert np.all(img == np.array(want, np.uint8))
    assert img.stats["rays"] == 31 * 17


def test_homogeneous_cube_follows_beer_lambert(tmp_path):
    # A constant cube seen head-on by an orthographic camera: every central ray crosses exactly
    # one world unit, so the pixel is c * (1 - exp(-sigma)) + exp(-sigma) * background.
    voxcast.convert(np.full((33, 33, 33), 200, np.uint8), tmp_path / "c", brick=16)
    ds = voxcast.open(tmp_path / "c")
    sigma, colour, bg = 1.5, (1.0, 0.5, 0.25), (0.0, 0.0, 1.0)
    tf = voxcast.TransferFunction.from_points([(0, *colour, sigma), (1, *colour, sigma)])
    cam = voxcast.Camera.orbit(azimuth=0, elevation=0, distance=2, fov=10, projection="orthographic")
    img = ds.render(camera=cam, tf=tf, size=(16, 16), background=bg)
    t = math.exp(-sigma)
    want = [round((c * (1 - t) + t * b) * 255) for c, b in zip(colour, bg)]
    # The view's half height is 2 * tan(5 deg) = 0.175 < 0.5: every pixel sees the cube.
    assert np.abs(img.astype(int) - want).max() <= 1, (img[8, 8], want)


def test_lod_modes_and_stats(blob):
    lossless = blob.render(size=(64, 48), lossless=True, tf="hot")
    assert [lv["level"] for lv in lossless.stats["levels"] if lv["samples"] > 0] == [0]
    level0 = blob.render(size=(64, 48), level=0, tf="hot")
    np.testing.assert_array_equal(lossless, level0)
    coarse = blob.render(size=(64, 48), level=2, tf="hot")
    assert coarse.stats["max_level"] == 2 and coarse.stats["mean_level"] == 2.0
    assert lossless.any() and not np.array_equal(coarse, lossless)
    q = blob.render(size=(64, 48), quality=4.0, tf="hot")
    assert voxcast.psnr(q, lossless) > 30
    assert set(q.stats) >= {"time_s", "rays", "samples", "levels", "max_level", "mean_level", "range"}
    json.dumps(q.stats)


def test_threads_and_renderers_agree(blob):
    base = blob.render(size=(40, 40), tf="bone", lossless=True, threads=1)
    for kw in [dict(threads=2), dict(renderer="scalar"), dict(renderer="packlet")]:
        np.testing.assert_array_equal(blob.render(size=(40, 40), tf="bone", lossless=True, **kw), base)


def test_image_png_round_trip_and_jupyter_display(tmp_path, blob):
    img = blob.render(size=(50, 30), tf="hot")
    png = img._repr_png_()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "repr.png").write_bytes(png)
    np.testing.assert_array_equal(voxcast.read_png(tmp_path / "repr.png"), img)
    img.save(tmp_path / "saved.png")
    with pytest.raises(ValueError, match="PNG images only"):  # issue 23: not PNG bytes in a .jpg
        img.save(tmp_path / "saved.jpg")
    assert not (tmp_path / "saved.jpg").exists()
    assert (tmp_path / "saved.png").read_bytes() == png
    assert voxcast.psnr(img, img) == math.inf
    # Arithmetic gives plain arrays, not images.
    assert type(img.astype(float) / 255) is np.ndarray
    assert isinstance(img.mean(), float)


THESIS_TF = """3
0.0 0.0 0.0 1.0
0.5 1.0 0.0 0.0
1.0 1.0 1.0 1.0
3
0.0 0.0
0.3 0.0
1.0 30.0
"""


def test_transfer_functions_from_files_points_and_presets(tmp_path, blob):
    path = tmp_path / "tf.txt"
    path.write_text(THESIS_TF)
    tf_file = voxcast.TransferFunction.from_file(path)
    tf_points = voxcast.TransferFunction.from_points(
        [(0.0, 0.0, 0.0, 1.0), (0.5, 1.0, 0.0, 0.0), (1.0, 1.0, 1.0, 1.0)],
        opacity=[(0.0, 0.0), (0.3, 0.0), (1.0, 30.0)],
    )
    assert tf_file.colors == tf_points.colors and tf_file.opacity == tf_points.opacity
    assert tf_file.color_at(0.25) == (0.5, 0.0, 0.5)
    assert tf_file.sigma_at(0.65) == pytest.approx(15.0)
    a = blob.render(size=(40, 30), tf=tf_file)
    np.testing.assert_array_equal(blob.render(size=(40, 30), tf=tf_points), a)
    np.testing.assert_array_equal(blob.render(size=(40, 30), tf=str(path)), a)

    # ParaView JSON: keys in data units become the TF's value range.
    pv = tmp_path / "pv.json"
    pv.write_text(json.dumps([{"RGBPoints": [10, 0, 0, 0, 210, 1, 1, 1], "Points": [10, 0, 0.5, 0, 210, 0.9, 0.5, 0]}]))
    tf_pv = voxcast.TransferFunction.from_file(pv)
    assert tf_pv.range == (10.0, 210.0)
    assert blob.render(size=(40, 30), tf=tf_pv).stats["range"] == [10.0, 210.0]

    assert voxcast.TransferFunction.presets() == list(voxcast.PRESETS)
    for name in voxcast.PRESETS:
        tf = voxcast.TransferFunction.preset(name)
        np.testing.assert_array_equal(blob.render(size=(24, 24), tf=tf), blob.render(size=(24, 24), tf=name))


def test_render_argument_errors(tmp_path, blob):
    with pytest.raises(ValueError, match="at most one"):
        blob.render(quality=2.0, lossless=True)
    with pytest.raises(ValueError, match="level 7"):
        blob.render(level=7)
    with pytest.raises(ValueError, match="image size"):
        blob.render(size=(0, 10))
    with pytest.raises(ValueError, match="quality"):
        blob.render(quality=-1.0)
    with pytest.raises(ValueError, match="renderer"):
        blob.render(renderer="gpu")
    with pytest.raises(ValueError, match="range"):
        blob.render(range=(5.0, 1.0))
    with pytest.raises(voxcast.VoxcastError, match="neither a preset"):
        blob.render(tf="no-such-tf")
    with pytest.raises(TypeError, match="camera"):
        blob.render(camera="front")
    with pytest.raises(TypeError, match="tf must be"):
        blob.render(tf=42)
    with pytest.raises(ValueError, match="fov"):
        voxcast.Camera.orbit(fov=0)
    with pytest.raises(ValueError, match="distance"):
        voxcast.Camera.orbit(distance=-1)
    with pytest.raises(ValueError, match="projection"):
        voxcast.Camera((1, 1, 1), projection="fisheye")
    with pytest.raises(ValueError, match="differ"):
        voxcast.Camera((0, 0, 0))
    with pytest.raises(ValueError, match="unknown preset"):
        voxcast.TransferFunction.preset("nope")
    with pytest.raises(FileNotFoundError):
        voxcast.TransferFunction.from_file(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("2\n0 0 0 0\n")
    with pytest.raises(voxcast.VoxcastError, match="transfer function"):
        voxcast.TransferFunction.from_file(bad)
    with pytest.raises(ValueError, match="colours in"):
        voxcast.TransferFunction.from_points([(0, 2.0, 0, 0, 1)])
    with pytest.raises(ValueError, match="sigma"):
        voxcast.TransferFunction.from_points([(0, 1, 0, 0)])
    with pytest.raises(ValueError, match=r"\(h, w, 3\)"):
        voxcast.encode_png(np.zeros((4, 4), np.uint8))


@pytest.mark.parametrize("work", ["render", "convert"])
def test_the_gil_is_released(tmp_path, blob, work):
    # While another thread renders or converts, this thread keeps running Python code: the
    # longest pause it sees inside the call is a small part of the call (holding the GIL would
    # make it the whole call).
    import threading
    import time

    big = np.random.default_rng(0).integers(0, 255, size=(160, 160, 160), dtype=np.uint8)
    jobs = {
        "render": lambda: blob.render(size=(256, 256), lossless=True, step=0.05, threads=1),
        "convert": lambda: voxcast.convert(big, tmp_path / "big", brick=16, threads=1),
    }
    span = []

    def run():
        t0 = time.perf_counter()
        jobs[work]()
        span.extend([t0, time.perf_counter()])

    t = threading.Thread(target=run)
    pauses, last = [], time.perf_counter()
    t.start()
    while t.is_alive():
        now = time.perf_counter()
        if now - last > 1e-3:
            pauses.append((last, now))
        last = now
    t.join()
    t0, t1 = span
    inside = [min(b, t1) - max(a, t0) for a, b in pauses if b > t0 and a < t1]
    longest = max(inside, default=0.0)
    assert t1 - t0 > 0.05, "the call is too short to tell"
    assert longest < 0.5 * (t1 - t0), f"paused {longest:.3f} s of a {t1 - t0:.3f} s {work}"


def test_budget_caps_the_bytes_read_and_the_stats_report_it(blob):
    full = blob.render(tf="gray", size=(48, 48), lossless=True, budget="none")
    assert full.stats["budget_bytes"] is None and full.stats["estimated_psnr_db"] is None
    need = full.stats["bytes_touched"]
    brick = 16**3  # uint8 bricks of 16^3
    tight = blob.render(tf="gray", size=(48, 48), lossless=True, budget=need // 3, prefetch=False)
    s = tight.stats
    assert s["budget_bytes"] == need // 3 and s["budget_limited"]
    assert s["bytes_touched"] <= max(need // 3, brick) and s["refinements_refused"] > 0
    assert s["estimated_psnr_db"] is not None and len(s["opacity_by_level"]) >= 2
    assert not np.array_equal(np.asarray(tight), np.asarray(full))
    same = blob.render(tf="gray", size=(48, 48), lossless=True, budget=f"{need}")
    assert np.array_equal(np.asarray(same), np.asarray(full)) and not same.stats["budget_limited"]
    with pytest.raises(ValueError, match="budget"):
        blob.render(budget="12X")
    with pytest.raises(ValueError, match="negative"):
        blob.render(budget=-5)


def test_modes_shading_and_clipping(blob):
    """Issue #9: the keywords reach the renderer and bad values are ValueErrors."""
    base = blob.render(size=(24, 24), tf="gray", lossless=True)
    mip = blob.render(size=(24, 24), tf="gray", mode="mip")
    iso = blob.render(size=(24, 24), tf="gray", mode="iso", iso=100.0)
    shaded = blob.render(size=(24, 24), tf="gray", lossless=True, shading=True)
    for img in (mip, iso, shaded):
        assert img.max() > 20 and not np.array_equal(np.asarray(img), np.asarray(base))
    # Keeping only the far side of a plane the whole volume lies in front of leaves the background.
    gone = blob.render(size=(24, 24), tf="gray", clip_planes=[(1.0, 0.0, 0.0, -0.6)])
    assert gone.max() == 0
    cropped = blob.render(size=(24, 24), tf="gray", lossless=True, crop=((0, 0, 0), (47, 47, 23)))
    assert 0 < np.asarray(cropped).sum() < np.asarray(base).sum()
    for kw in (
        dict(mode="iso"),
        dict(iso=3.0),
        dict(mode="nope"),
        dict(gradient_opacity=True),
        dict(crop=((5, 5, 5), (5, 9, 9))),
        dict(clip_planes=[(1.0, 0.0, 0.0, 0.0)] * 7),
    ):
        with pytest.raises(ValueError):
            blob.render(size=(8, 8), **kw)


def test_lod_rules_bias_and_supersampling(blob):
    """Issue 15: the LOD rule and bias reach the renderer; supersampling keeps the image size,
    traces K x K rays per pixel and averages them (a 2x2 supersampled frame is the mean of the
    four sub-pixel frames within rounding)."""
    base = blob.render(size=(32, 24), lossless=True)
    for rule in ("both", "opacity", "footprint"):
        img = blob.render(size=(32, 24), lod_rule=rule, lod_bias=-0.5)
        assert img.shape == (24, 32, 3)
    ss = blob.render(size=(32, 24), lossless=True, supersample=2)
    assert ss.shape == base.shape and ss.stats["rays"] == 32 * 24 * 4
    big = blob.render(size=(64, 48), lossless=True).astype(np.float64)
    mean = big.reshape(24, 2, 32, 2, 3).mean(axis=(1, 3))
    assert np.abs(ss.astype(np.float64) - mean).max() <= 1.0
    for bad in (dict(lod_rule="nearest"), dict(supersample=3), dict(lod_bias=float("nan"))):
        with pytest.raises(ValueError):
            blob.render(size=(8, 8), **bad)
