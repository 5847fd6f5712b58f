"""Voxcast: out-of-core CPU volume ray casting with opacity-driven level of detail.

Everything here is implemented in Rust (the ``voxcast._voxcast`` extension module); this package
only re-exports it, plus :class:`Image`, the numpy array subclass that rendered frames come in.
Axis convention: a C-ordered numpy array of shape ``(D, H, W)`` has x fastest, Voxcast's raw
order, so ``shape`` and ``spacing`` are ``(z, y, x)`` while points given to
:meth:`Dataset.sample` are ``(x, y, z)`` index-space coordinates.
"""

from . import _voxcast
from ._image import Image
from ._voxcast import *  # noqa: F401,F403
from ._voxcast import __version__  # noqa: F401

__all__ = [name for name in dir(_voxcast) if not name.startswith("_")] + ["Image"]
