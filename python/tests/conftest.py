import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

# Stores read in place cache their chunk ranges; never in the real home from the tests, and
# the folder goes when pytest ends (a run outside scripts/ci/python.sh left them in /tmp).
os.environ["VOXCAST_CACHE_DIR"] = tempfile.mkdtemp(prefix="voxcast-test-cache-")
atexit.register(shutil.rmtree, os.environ["VOXCAST_CACHE_DIR"], ignore_errors=True)


@pytest.fixture
def ramp():
    """A (D, H, W) = (37, 29, 45) uint16 volume with value x + 50*y + 1500*z (distinct per voxel)."""
    z, y, x = np.meshgrid(np.arange(37), np.arange(29), np.arange(45), indexing="ij")
    return (x + 50 * y + 1500 * z).astype(np.uint16)


@pytest.fixture
def noise():
    """Seeded float32 noise of shape (33, 40, 21): no two neighbouring voxels alike."""
    return np.random.default_rng(7).normal(size=(33, 40, 21)).astype(np.float32)
