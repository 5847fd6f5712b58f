"""Bad arguments raise clear Python exceptions carrying the reason."""

import numpy as np
import pytest
import voxcast


@pytest.fixture
def ds(tmp_path, ramp):
    voxcast.convert(ramp, tmp_path / "ds", brick=16)
    return voxcast.open(tmp_path / "ds")


def test_open_missing_or_invalid_dataset(tmp_path):
    with pytest.raises(voxcast.VoxcastError, match="meta.vxm"):
        voxcast.open(tmp_path / "nothing-here")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "meta.vxm").write_bytes(b"NOTVOXCAST" + b"\0" * 300)
    (bad / "data.vxd").write_bytes(b"")
    with pytest.raises(voxcast.VoxcastError):
        voxcast.open(bad)


def test_convert_argument_errors(tmp_path, ramp):
    out = tmp_path / "o"
    with pytest.raises(ValueError, match="3 dimensions"):
        voxcast.convert(ramp[0], out)
    with pytest.raises(ValueError, match="empty axis"):
        voxcast.convert(np.zeros((0, 4, 4), np.uint8), out)
    with pytest.raises(voxcast.VoxcastError, match="17"):
        voxcast.convert(ramp, out, brick=17)
    with pytest.raises(ValueError, match="layout"):
        voxcast.convert(ramp, out, layout="hilbert")
    with pytest.raises(ValueError, match="memory"):
        voxcast.convert(ramp, out, memory="lots")
    with pytest.raises(ValueError, match="threads"):
        voxcast.convert(ramp, out, threads=0)
    with pytest.raises(ValueError, match="spacing"):
        voxcast.convert(ramp, out, spacing=(1.0, 0.0, 1.0))
    with pytest.raises(TypeError, match="dtype="):
        voxcast.convert(ramp.astype(np.int64), out)
    with pytest.raises(TypeError, match="not a Voxcast voxel type"):
        voxcast.convert(ramp, out, dtype=np.float64)
    with pytest.raises(TypeError, match="callable"):
        voxcast.convert(ramp, out, progress=3)
    with pytest.raises(TypeError, match="source must be"):
        voxcast.convert(object(), out)
    with pytest.raises(TypeError, match="raw"):
        voxcast.convert(ramp, out, shape=(1, 2, 3))
    assert not out.exists()


def test_convert_path_errors(tmp_path, ramp):
    raw = tmp_path / "v.raw"
    raw.write_bytes(ramp.tobytes()[:-2])
    with pytest.raises(voxcast.VoxcastError, match=str(ramp.nbytes)):
        voxcast.convert(raw, tmp_path / "o", shape=ramp.shape, dtype="u16")
    with pytest.raises(TypeError, match="both shape"):
        voxcast.convert(raw, tmp_path / "o", shape=ramp.shape)
    with pytest.raises(voxcast.VoxcastError):
        voxcast.convert(tmp_path / "missing.raw", tmp_path / "o", shape=ramp.shape, dtype="u16")
    with pytest.raises(ValueError, match="endian"):
        voxcast.convert(raw, tmp_path / "o", shape=ramp.shape, dtype="u16", endian="middle")


def test_existing_output_needs_force(tmp_path, ramp):
    out = tmp_path / "o"
    voxcast.convert(ramp, out, brick=16)
    with pytest.raises(voxcast.VoxcastError, match=r"force=True to replace it") as e:
        voxcast.convert(ramp, out, brick=16)
    assert "--force" not in str(e.value)  # issue 23: Python's word is force=True
    voxcast.convert(ramp[::-1].copy(), out, brick=16, force=True)
    assert float(voxcast.open(out).sample([0, 0, 0])) == ramp[-1, 0, 0]


def _nifti_gz(path, vol):
    """A minimal gzip-compressed NIfTI-1 file holding the uint16 (D, H, W) array `vol`."""
    import gzip
    import struct

    hdr = bytearray(352)
    struct.pack_into("<i", hdr, 0, 348)
    d, h, w = vol.shape
    struct.pack_into("<8h", hdr, 40, 3, w, h, d, 1, 1, 1, 1)
    struct.pack_into("<2h", hdr, 70, 512, 16)  # datatype uint16, bitpix
    struct.pack_into("<8f", hdr, 76, 1, 1, 1, 1, 1, 1, 1, 1)
    struct.pack_into("<2f", hdr, 108, 352.0, 0.0)  # vox_offset, scl_slope (0: none)
    hdr[344:348] = b"n+1\0"
    path.write_bytes(gzip.compress(bytes(hdr) + vol.astype("<u2").tobytes()))


def test_messages_name_python_keywords_not_cli_options(tmp_path, ramp):
    # Issue 23: the libraries' messages name the command line's options; Python has keywords.
    src = tmp_path / "v.nii.gz"
    _nifti_gz(src, ramp)
    # A budget too small for whole slabs: the file needs its temporary copy, which the cap refuses.
    with pytest.raises(voxcast.VoxcastError, match="max_temp=") as e:
        voxcast.convert(src, tmp_path / "o", max_temp=1000, memory=1000)
    assert "--max-temp" not in str(e.value)
    assert not (tmp_path / "o").exists()


def test_gzip_files_convert_as_they_decompress(tmp_path, ramp):
    # Issue 16: converting reads a .nii.gz forward, so no temporary copy (a 1000-byte cap) is made.
    src = tmp_path / "v.nii.gz"
    _nifti_gz(src, ramp)
    voxcast.convert(src, tmp_path / "o", brick=16, max_temp=1000)
    assert float(voxcast.open(tmp_path / "o").sample([1, 2, 3])) == ramp[3, 2, 1]


def test_space_check_can_be_turned_off(tmp_path, ramp):
    # The check itself is exercised on a 4 MiB tmpfs by the CLI tests; here the keyword reaches it.
    out = tmp_path / "o"
    voxcast.convert(ramp, out, brick=16, space_check=False)
    assert float(voxcast.open(out).sample([1, 2, 3])) == ramp[3, 2, 1]


class Failing:
    shape = (40, 30, 30)
    dtype = np.dtype(np.uint8)

    def __getitem__(self, key):
        if key[0].start > 0:
            raise RuntimeError("the storage went away")
        return np.zeros(tuple(s.stop - s.start for s in key), np.uint8)


def test_errors_inside_the_source_propagate(tmp_path):
    with pytest.raises(RuntimeError, match="storage went away"):
        voxcast.convert(Failing(), tmp_path / "o", brick=16, memory="256K", threads=1)
    assert not (tmp_path / "o").exists()


class WrongShape:
    shape = (20, 20, 20)
    dtype = np.dtype(np.uint8)

    def __getitem__(self, key):
        return np.zeros((1, 1, 1), np.uint8)


def test_a_source_returning_the_wrong_shape_is_reported(tmp_path):
    with pytest.raises(ValueError, match="slicing"):
        voxcast.convert(WrongShape(), tmp_path / "o", brick=16)


def test_a_raising_progress_callback_stops_the_conversion(tmp_path, ramp):
    def progress(done, total):
        if done > 0:
            raise KeyError("stop here")

    with pytest.raises(KeyError, match="stop here"):
        voxcast.convert(ramp, tmp_path / "o", brick=16, memory="64K", threads=1, progress=progress)
    assert not (tmp_path / "o").exists()


def test_sample_argument_errors(ds):
    with pytest.raises(ValueError, match="level 9"):
        ds.sample([[0, 0, 0]], level=9)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        ds.sample(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="not finite"):
        ds.sample([[0, np.nan, 0]])
    with pytest.raises(ValueError, match="numbers"):
        ds.sample([["a", "b", "c"]])
    with pytest.raises(OverflowError):
        ds.sample([[0, 0, 0]], level=-1)


def test_ctrl_c_interrupts_a_render(tmp_path):
    """Issue 22: a render checks Python's signals, so Ctrl-C (here SIGINT from a timer) stops it."""
    import signal
    import time
    import numpy as np
    import pytest
    import voxcast
    vol = (np.arange(96 ** 3, dtype=np.uint16).reshape(96, 96, 96) % 4096)
    voxcast.convert(vol, str(tmp_path / "ct.vxc"))
    ds = voxcast.open(str(tmp_path / "ct.vxc"))
    signal.setitimer(signal.ITIMER_REAL, 0.2)
    old = signal.signal(signal.SIGALRM, lambda *_: signal.raise_signal(signal.SIGINT))
    t0 = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            for _ in range(1000):
                ds.render(size=(1024, 1024), lossless=True, threads=1)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert time.monotonic() - t0 < 30


def test_plain_reads_render_like_the_map_and_refuse_a_flipped_brick(tmp_path):
    """Issue 22: open(mmap=False) renders the same image; a flipped brick raises in both modes."""
    import numpy as np
    import pytest
    import voxcast
    vol = (np.arange(48 ** 3, dtype=np.uint16).reshape(48, 48, 48) * 7 % 60000).astype(np.uint16)
    voxcast.convert(vol, str(tmp_path / "d.vxc"), brick=16)
    a = voxcast.open(str(tmp_path / "d.vxc")).render(size=(32, 32), lossless=True)
    b = voxcast.open(str(tmp_path / "d.vxc"), mmap=False).render(size=(32, 32), lossless=True)
    assert np.array_equal(np.asarray(a), np.asarray(b))
    data = tmp_path / "d.vxc" / "data.vxd"
    raw = bytearray(data.read_bytes())
    # One flipped byte in every stored brick (each starts on a 4096-byte page), so whichever
    # bricks the view reads, one of them is bad.
    for page in range(0, len(raw), 4096):
        raw[page + 100] ^= 0xFF
    data.write_bytes(bytes(raw))
    for mmap in (True, False):
        with pytest.raises(voxcast.VoxcastError, match="checksum"):
            voxcast.open(str(tmp_path / "d.vxc"), mmap=mmap).render(size=(32, 32), lossless=True)
