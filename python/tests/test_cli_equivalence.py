"""A Python render equals the `voxcast render` CLI render of the same dataset and parameters,
bit for bit, and its stats match the CLI's --stats-json (all but the timings)."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import voxcast

REPO = Path(__file__).resolve().parents[2]


def find_cli():
    candidates = [os.environ.get("VOXCAST_CLI")] + [str(REPO / "target" / p / "voxcast") for p in ("debug", "release")]
    for c in candidates:
        if c and os.access(c, os.X_OK):
            return c
    if os.environ.get("VOXCAST_REQUIRE_CLI"):
        pytest.fail(f"the voxcast CLI is required but not found (VOXCAST_CLI={os.environ.get('VOXCAST_CLI')})")
    pytest.skip("the voxcast CLI is not built (cargo build -p voxcast); scripts/ci/python.sh builds it")


@pytest.fixture(scope="module")
def cli():
    return find_cli()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two overlapping u16 blobs plus noise, 70x50x40 with anisotropic spacing, 16^3 bricks."""
    d = tmp_path_factory.mktemp("cli")
    z, y, x = np.ogrid[0:40, 0:50, 0:70]
    a = 40000 * np.exp(-((x - 30.0) ** 2 + (y - 25.0) ** 2 + (z - 20.0) ** 2) / 120.0)
    a += 25000 * np.exp(-((x - 52.0) ** 2 + (y - 30.0) ** 2 + (z - 18.0) ** 2) / 60.0)
    a += np.random.default_rng(11).uniform(0, 2000, size=a.shape)
    voxcast.convert(a.astype(np.uint16), d / "ds", brick=16, spacing=(1.5, 1.0, 1.0))
    return d / "ds"


THESIS_TF = "2\n0 0.2 0.4 1\n1 1 0.8 0.2\n3\n0 0\n0.2 0\n1 25\n"

CASES = [
    # (CLI arguments, the same as Python keyword arguments)
    ([], {}),
    (["--lossless", "--tf", "hot"], dict(lossless=True, tf="hot")),
    (["--level", "1", "--tf", "gray", "--size", "45x33"], dict(level=1, tf="gray", size=(45, 33))),
    (
        ["--quality", "3", "--azimuth", "-70", "--elevation", "35", "--distance", "1.8", "--fov", "40"],
        dict(quality=3.0, camera=voxcast.Camera.orbit(azimuth=-70, elevation=35, distance=1.8, fov=40)),
    ),
    (
        ["--orthographic", "--target", "0.1,0,-0.05", "--renderer", "packlet", "--background", "0.1,0.2,0.3"],
        dict(
            camera=voxcast.Camera.orbit(target=(0.1, 0, -0.05), projection="orthographic"),
            renderer="packlet",
            background=(0.1, 0.2, 0.3),
        ),
    ),
    (
        ["--tf", "{tf}", "--range", "1000,45000", "--step", "0.8", "--termination", "0.05", "--no-preintegration"],
        dict(tf="{tf}", range=(1000.0, 45000.0), step=0.8, termination=0.05, preintegration=False),
    ),
    (
        ["--no-skip", "--no-homogeneous", "--fixed-step", "--no-prefetch", "--renderer", "scalar", "--threads", "1"],
        dict(skip_empty=False, homogeneous=False, level_step=False, prefetch=False, renderer="scalar", threads=1),
    ),
    (["--lossless", "--budget", "40K", "--threads", "1"], dict(lossless=True, budget="40K", threads=1)),
]


@pytest.mark.parametrize("args,kwargs", CASES, ids=[" ".join(c[0]) or "defaults" for c in CASES])
def test_python_render_equals_cli_render(tmp_path, cli, dataset, args, kwargs):
    tf_file = tmp_path / "tf.txt"
    tf_file.write_text(THESIS_TF)
    args = [a.replace("{tf}", str(tf_file)) for a in args]
    kwargs = {k: (str(tf_file) if v == "{tf}" else v) for k, v in kwargs.items()}
    size = kwargs.pop("size", (96, 72))
    size_args = [] if "--size" in args else ["--size", f"{size[0]}x{size[1]}"]

    out = tmp_path / "cli.png"
    res = subprocess.run(
        [cli, "render", str(dataset), "-o", str(out), "--stats-json", *size_args, *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    cli_stats = json.loads(res.stdout)

    img = voxcast.open(dataset).render(size=size, **kwargs)
    cli_img = voxcast.read_png(out)
    assert img.shape == cli_img.shape
    np.testing.assert_array_equal(img, cli_img)
    assert img.any(), "a blank frame would make this comparison vacuous"
    # The PNG Python writes is the CLI's, byte for byte.
    assert img._repr_png_() == out.read_bytes()

    timing = {"time_s", "prefetch_s", "plan_s", "samples_per_s", "us_per_ray"}
    if "budget" not in kwargs:
        timing.add("budget_bytes")  # auto: half of the memory available at that moment
    py_stats = {k: v for k, v in img.stats.items() if k not in timing}
    assert py_stats == {k: v for k, v in cli_stats.items() if k not in timing}
