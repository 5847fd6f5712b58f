"""Type stubs for the Rust extension module (re-exported by ``voxcast``)."""

import os
from pathlib import Path
from typing import Any, Callable, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

from ._image import Image

__version__: str
PRESETS: list[str]

PathLike = Union[str, "os.PathLike[str]"]
ByteCount = Union[int, str]
Vec3 = Tuple[float, float, float]

class VoxcastError(Exception):
    """An error reported by the Voxcast Rust crates; the message is theirs."""

def convert(
    source: Any,
    out: PathLike,
    brick: int = 64,
    *,
    layout: str = "morton",
    memory: Optional[ByteCount] = None,
    threads: Optional[int] = None,
    force: bool = False,
    space_check: bool = True,
    spacing: Optional[Vec3] = None,
    dtype: Optional[npt.DTypeLike] = None,
    shape: Optional[Tuple[int, int, int]] = None,
    header_bytes: int = 0,
    endian: str = "little",
    progress: Optional[Callable[[int, int], Any]] = None,
    format: Optional[str] = None,
    array: Optional[str] = None,
    level: Optional[int] = None,
    channel: Optional[int] = None,
    time: Optional[int] = None,
    rescale: str = "apply",
    temp_dir: Optional[PathLike] = None,
    max_temp: Optional[ByteCount] = None,
    labels: bool = False,
) -> dict[str, Any]:
    """Convert a volume into a Voxcast dataset directory ``out`` and return the report.

    ``source``: a path (any format the importers read; a raw file needs ``shape`` and
    ``dtype``), a numpy array, a ``numpy.memmap`` (read straight from its file), or any
    array-like with ``shape``, ``dtype`` and ``[z0:z1, y0:y1, x0:x1]`` slicing (zarr, dask,
    h5py), read slab by slab so memory stays within ``memory`` bytes (default 1 GiB) plus one
    slab. Arrays are ``(D, H, W)`` with x fastest; ``spacing`` is ``(sz, sy, sx)``.
    ``dtype`` casts the source slab by slab (float64 becomes float32 and bool uint8 without it;
    other unsupported types need it). ``progress(done_bytes, total_bytes)`` is called about
    every percent. For files, ``format`` (nrrd, nifti, tiff, zarr, dicom), ``array`` and
    ``level`` (Zarr / OME-Zarr), ``channel``, ``time``, ``rescale`` ("apply" or "keep"),
    ``temp_dir`` and ``max_temp`` are the importer options of ``voxcast convert``.
    ``labels=True`` builds a label volume (as ``--labels``; automatic for a NIfTI label intent
    and an OME-Zarr image-label). A file with a channel axis keeps every channel unless
    ``channel`` picks one; a list or tuple of arrays of one shape converts each as a channel.
    The GIL is released while converting; Ctrl-C cancels and removes the output.
    """

def open(path: Union[PathLike, str], mmap: bool = True, s3_endpoint: Optional[str] = None) -> Dataset:
    """Open a converted dataset directory (memory-mapped), or an OME-Zarr multiscale image read
    in place: a folder, an ``http(s)://`` URL or an ``s3://bucket/path`` (``s3_endpoint``: an
    S3-compatible server, default the AWS environment variables)."""

class Dataset:
    """An opened dataset. ``shape`` and ``spacing`` are numpy order ``(z, y, x)``; ``dims`` is
    Voxcast's ``(W, H, D)``; points are ``(x, y, z)`` in level-0 index space."""

    @property
    def shape(self) -> Tuple[int, int, int]: ...
    @property
    def dims(self) -> Tuple[int, int, int]: ...
    @property
    def dtype(self) -> np.dtype[Any]: ...
    @property
    def spacing(self) -> Vec3: ...
    @property
    def labels(self) -> bool:
        """A label volume (ids: pyramid by mode, nearest sampling)."""
    @property
    def affine(self) -> Tuple[Tuple[float, float, float, float], ...]:
        """Index -> physical, three rows ``(m0, m1, m2, t)`` in ``(x, y, z)`` order."""
    @property
    def channels(self) -> int:
        """Channels in the dataset (each its own pyramid)."""
    @property
    def channel_ranges(self) -> list[Optional[Tuple[float, float]]]:
        """Each channel's own level-0 ``(min, max)``."""
    @property
    def memory_bytes(self) -> int:
        """Bytes of bricks held in this process's memory (plain reads, stores read in place;
        0 when memory-mapped); ``render`` keeps them within its budget."""
    @property
    def levels(self) -> int: ...
    @property
    def brick(self) -> int: ...
    @property
    def path(self) -> Path: ...
    def info(self) -> dict[str, Any]:
        """Header and octree facts as a dict (shapes in ``(z, y, x)`` order)."""
    def sample(self, points: npt.ArrayLike, level: int = 0, channel: int = 0) -> npt.NDArray[np.float32]:
        """Trilinear samples at ``(..., 3)`` points ``(x, y, z)`` from ``level``'s bricks of
        ``channel``; points outside the volume are clamped to it. Shape ``points.shape[:-1]``."""
    def render(
        self,
        camera: Optional[Camera] = None,
        tf: Union[TransferFunction, str, "os.PathLike[str]", None] = None,  # None: "bone", as the CLI
        size: Tuple[int, int] = (512, 512),
        *,
        quality: Optional[float] = None,
        lossless: bool = False,
        level: Optional[int] = None,
        step: float = 0.5,
        termination: float = 0.01,
        renderer: str = "simd",
        preintegration: bool = True,
        background: Vec3 = (0.0, 0.0, 0.0),
        range: Optional[Tuple[float, float]] = None,
        threads: Optional[int] = None,
        skip_empty: bool = True,
        homogeneous: bool = True,
        level_step: bool = True,
        prefetch: bool = True,
        isa: Optional[str] = None,
        budget: Union[int, str, None] = None,  # bytes, "512M", "none"; None: "auto"
        mode: str = "dvr",
        iso: Optional[float] = None,
        shading: bool = False,
        gradient_opacity: bool = False,
        crop: Optional[Tuple[Vec3, Vec3]] = None,
        clip_planes: Optional[list[Tuple[float, float, float, float]]] = None,
        lod_rule: str = "both",
        lod_bias: float = 0.0,
        supersample: int = 1,
        channels: Optional[list[int]] = None,  # None: every channel
        tfs: Optional[list[Union[TransferFunction, str, "os.PathLike[str]"]]] = None,  # one per channel
        overlays: Optional[list["Dataset"]] = None,  # single-channel datasets on the same grid
        overlay_tfs: Optional[list[Union[TransferFunction, str, "os.PathLike[str]"]]] = None,  # one per intensity overlay
        label_colors: Optional[dict[int, Tuple[float, float, float, float]]] = None,  # id -> (r, g, b, a)
        labels_visible: Optional[list[int]] = None,
    ) -> Image:
        """Render to an (h, w, 3) uint8 :class:`Image` (``size=(w, h)``) with ``.stats``.
        Give at most one of ``quality`` (per-ray LOD, larger is finer, default 1),
        ``lossless=True`` and ``level``. ``budget`` caps the bytes of bricks the frame reads
        (default "auto": half the available memory); ``.stats`` reports how it was spent and the
        estimated PSNR against the lossless image. The GIL is released while rendering."""

class Camera:
    """A look-at camera in world space (volume centred at the origin, longest edge 1)."""

    def __init__(
        self,
        eye: Vec3,
        target: Vec3 = (0.0, 0.0, 0.0),
        up: Vec3 = (0.0, 0.0, 1.0),
        fov: float = 35.0,
        projection: str = "perspective",
    ) -> None: ...
    @staticmethod
    def orbit(
        azimuth: float = 30.0,
        elevation: float = 20.0,
        distance: float = 2.2,
        fov: float = 35.0,
        target: Vec3 = (0.0, 0.0, 0.0),
        projection: str = "perspective",
    ) -> Camera:
        """``eye = target + distance * (cos el cos az, cos el sin az, sin el)``, degrees, up +z."""
    @property
    def eye(self) -> Vec3: ...
    @property
    def target(self) -> Vec3: ...
    @property
    def up(self) -> Vec3: ...
    @property
    def fov(self) -> float: ...
    @property
    def projection(self) -> str: ...

class TransferFunction:
    """Piecewise-linear colour and extinction (sigma per world unit) over keys in [0, 1]."""

    @staticmethod
    def from_file(path: PathLike) -> TransferFunction:
        """The thesis's text format, or ParaView colour-map JSON."""
    @staticmethod
    def from_points(
        colors: Sequence[Sequence[float]],
        opacity: Optional[Sequence[Tuple[float, float]]] = None,
        range: Optional[Tuple[float, float]] = None,
    ) -> TransferFunction:
        """``colors`` as ``(key, r, g, b)`` with ``opacity`` as ``(key, sigma)``, or
        ``colors`` alone as ``(key, r, g, b, sigma)``."""
    @staticmethod
    def preset(name: str) -> TransferFunction: ...
    @staticmethod
    def presets() -> list[str]: ...
    @property
    def colors(self) -> list[Tuple[float, Vec3]]: ...
    @property
    def opacity(self) -> list[Tuple[float, float]]: ...
    @property
    def range(self) -> Optional[Tuple[float, float]]: ...
    def color_at(self, k: float) -> Vec3: ...
    def sigma_at(self, k: float) -> float: ...

def encode_png(pixels: npt.ArrayLike) -> bytes:
    """PNG bytes of an (h, w, 3) uint8 image."""

def write_png(pixels: npt.ArrayLike, path: PathLike) -> None:
    """Write an (h, w, 3) uint8 image as an 8-bit RGB PNG."""

def read_png(path: PathLike) -> npt.NDArray[np.uint8]:
    """Read a PNG as an (h, w, 3) uint8 array."""

def psnr(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """PSNR in dB of two (h, w, 3) uint8 images, MSE over all channels (inf when equal)."""
