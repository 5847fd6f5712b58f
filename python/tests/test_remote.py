"""Issue 20: an OME-Zarr image written by zarr-python, read in place from a real HTTP server and
from an S3-compatible server (moto's server mode), renders exactly like the same store read
from its folder."""

import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import voxcast

try:
    import zarr
except ImportError:
    if os.environ.get("CI") == "true":
        raise
    print("skipped: zarr is not installed (scripts/ci/python.sh installs it)")
    pytest.skip("zarr is not installed", allow_module_level=True)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(port, proc, what):
    for _ in range(200):
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"{what} did not listen on {port}")


@pytest.fixture
def pyramid(tmp_path):
    """An OME-Zarr 0.5 image on Zarr v3, two levels of a (48, 80, 136) uint16 blob, written by
    zarr-python (8^3 chunks of level 1 sharded in 16^3)."""
    z, y, x = np.meshgrid(np.arange(48), np.arange(80), np.arange(136), indexing="ij")
    a = (3000 * np.exp(-((x - 68) ** 2 + (y - 40) ** 2 + (z - 24) ** 2) / 600.0)).astype(np.uint16)
    root = tmp_path / "img.ome.zarr"
    g = zarr.open_group(str(root), mode="w", zarr_format=3)
    g.create_array("0", data=a, chunks=(16, 16, 16))
    g.create_array("1", data=a[::2, ::2, ::2], chunks=(8, 8, 8), shards=(16, 16, 16))
    axes = [{"name": n, "type": "space"} for n in "zyx"]
    g.attrs["ome"] = {"version": "0.5", "multiscales": [{"axes": axes, "datasets": [
        {"path": str(k), "coordinateTransformations": [{"type": "scale", "scale": [2.0 ** k] * 3}]}
        for k in range(2)]}]}
    return root


def frame(ds):
    return np.asarray(ds.render(size=(72, 56), lossless=True))


def test_a_store_over_http_renders_like_its_folder(pyramid):
    port = free_port()
    srv = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1",
                            "--directory", str(pyramid.parent)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(port, srv, "http.server")
        local = voxcast.open(pyramid)
        remote = voxcast.open(f"http://127.0.0.1:{port}/{pyramid.name}")
        assert remote.shape == local.shape
        np.testing.assert_array_equal(frame(remote), frame(local))
        # A level-1 frame reads the sharded level (the server ignores Range: whole shards, cut).
        a = np.asarray(remote.render(size=(72, 56), level=1))
        b = np.asarray(local.render(size=(72, 56), level=1))
        np.testing.assert_array_equal(a, b)
    finally:
        srv.kill()
        srv.wait()


def test_a_store_on_s3_renders_like_its_folder(pyramid, monkeypatch):
    try:
        import boto3
        from moto.server import ThreadedMotoServer  # noqa: F401
    except ImportError:
        if os.environ.get("CI") == "true":
            raise
        print("skipped: moto[server] and boto3 are not installed (scripts/ci/python.sh installs them)")
        pytest.skip("moto[server] and boto3 are not installed")
    port = free_port()
    code = (f"from moto.server import ThreadedMotoServer; import time; "
            f"s = ThreadedMotoServer(ip_address='127.0.0.1', port={port}); s.start(); time.sleep(3600)")
    srv = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(port, srv, "moto server")
        endpoint = f"http://127.0.0.1:{port}"
        for k, v in {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                     "AWS_REGION": "us-east-1"}.items():
            monkeypatch.setenv(k, v)
        s3 = boto3.client("s3", endpoint_url=endpoint)
        s3.create_bucket(Bucket="cells")
        for f in pyramid.rglob("*"):
            if f.is_file():
                s3.upload_file(str(f), "cells", f"data/{f.relative_to(pyramid.parent)}")
        local = voxcast.open(pyramid)
        remote = voxcast.open(f"s3://cells/data/{pyramid.name}", s3_endpoint=endpoint)
        np.testing.assert_array_equal(frame(remote), frame(local))
        # The endpoint from the environment, as the AWS tools take it.
        monkeypatch.setenv("AWS_ENDPOINT_URL", endpoint)
        again = voxcast.open(f"s3://cells/data/{pyramid.name}")
        a = np.asarray(again.render(size=(72, 56), level=1))
        b = np.asarray(local.render(size=(72, 56), level=1))
        np.testing.assert_array_equal(a, b)
        with pytest.raises(voxcast.VoxcastError, match="nothing|no Zarr metadata"):
            voxcast.open("s3://cells/missing.zarr", s3_endpoint=endpoint)
    finally:
        srv.kill()
        srv.wait()
