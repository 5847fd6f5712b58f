"""The rendered image type: a numpy array that also carries its frame stats and shows itself in
Jupyter. PNG encoding is done by the Rust render crate (``voxcast.encode_png``)."""

import numpy as np

from . import _voxcast


class Image(np.ndarray):
    """An (h, w, 3) uint8 RGB image returned by :meth:`voxcast.Dataset.render`.

    It is a plain numpy array (view it with ``np.asarray(img)``) with two additions: ``stats``,
    the frame report (the dict ``voxcast render --stats`` prints), and ``_repr_png_`` so Jupyter
    shows it inline. ``save(path)`` writes the PNG ``voxcast render`` would write.
    """

    stats: dict

    def __new__(cls, pixels, stats=None):
        obj = np.asarray(pixels, dtype=np.uint8).view(cls)
        obj.stats = stats
        return obj

    def __array_finalize__(self, obj):
        self.stats = getattr(obj, "stats", None)

    def __array_wrap__(self, arr, context=None, return_scalar=False):
        # Arithmetic and reductions give plain arrays (or scalars), not images.
        arr = np.asarray(arr).view(np.ndarray)
        return arr[()] if arr.ndim == 0 else arr

    def _repr_png_(self):
        return _voxcast.encode_png(self.view(np.ndarray))

    def save(self, path):
        """Write the image as an 8-bit RGB PNG file."""
        _voxcast.write_png(self.view(np.ndarray), path)
