"""A scan's open beam (flat and dark fields) on any worker: read once per process, keyed by its files.

A worker of any executor (a forked or spawned process, a Dask worker, an MPI rank) gets an
:class:`ImageSource`: the detector's shape and the paths of the flat and dark fields, a few
hundred bytes. :func:`open_beam` reads the fields the first time a process needs them and
keeps them keyed by the files' paths, sizes and modification times, so that a worker serving
several scans, or a scan whose flat was rewritten, never uses another's fields.

Examples
--------
>>> import numpy as np
>>> from conecal.imaging.fields import ImageSource, open_beam
>>> beam = open_beam(ImageSource(shape=(2, 2)))
>>> beam.I0 is None, beam.normalised(np.full((2, 2), 7.0)).tolist()
(True, [[7.0, 7.0], [7.0, 7.0]])
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
import os
from pathlib import Path

import numpy as np

from conecal.io.images import ImageRef, read_image

__all__ = ["ImageSource", "OpenBeam", "open_beam", "image_source", "sampled_median", "absolute_image", "normalised_image", "FIELDS_CACHED"]

#: Open beams a process keeps (the most recent): two scans' fields at once, bounded memory.
FIELDS_CACHED = 2


@dataclass(frozen=True)
class ImageSource:
    """Where a worker finds a scan's fields: the detector's shape, the flat and dark fields (absolute paths)."""

    shape: tuple
    flat: Path | ImageRef | None = None
    dark: Path | ImageRef | None = None


def image_source(scan) -> ImageSource:
    """The :class:`ImageSource` of a scan (its fields' paths made absolute: workers may run elsewhere)."""
    return ImageSource(shape=tuple(int(x) for x in scan.detector.shape), flat=absolute_image(scan.flat),
                       dark=absolute_image(scan.dark))


def absolute_image(ref):
    """An image's file (a path or an :class:`~conecal.io.images.ImageRef`) with an absolute path; None stays None."""
    if ref is None:
        return None
    if isinstance(ref, ImageRef):
        return ImageRef(Path(ref.path).absolute(), page=ref.page, dataset=ref.dataset, frames=ref.frames)
    return Path(ref).absolute()


@dataclass(frozen=True)
class OpenBeam:
    """A scan's fields ready for many images.

    Attributes
    ----------
    dark : ndarray of float32 or None
    gain : ndarray of float32 or None
        ``I0 / (flat - dark)``: an image times the gain is the image a uniform beam of ``I0`` would give.
    I0 : float or None
        The median of ``flat - dark`` (None without a flat).
    """

    dark: np.ndarray | None
    gain: np.ndarray | None
    I0: float | None

    def normalised(self, img: np.ndarray) -> np.ndarray:
        """The image with the dark subtracted and the flat divided out (times ``I0``), in float64."""
        raw = np.asarray(img, dtype=float)
        if self.dark is not None:
            raw = raw - self.dark
        return raw * self.gain if self.gain is not None else raw


def normalised_image(source: ImageSource, file, img=None) -> np.ndarray:
    """One image of the scan (``img`` when read already) with the open beam divided out (float64)."""
    return open_beam(source).normalised(read_image(file, source.shape) if img is None else img)


def sampled_median(a: np.ndarray, n: int = 65_536) -> float:
    """The median of about ``n`` evenly spaced pixels (the open beam, when most pixels see it)."""
    return float(np.median(a.ravel()[:: max(1, a.size // n)]))


def open_beam(source: ImageSource) -> OpenBeam:
    """The fields of ``source``, read once per process and kept (:data:`FIELDS_CACHED`) by their files' identity."""
    return _read_beam(source, _stamp(source.flat), _stamp(source.dark))


def _stamp(ref):
    """What changes when a field's file changes: its size and modification time."""
    if ref is None:
        return None
    st = os.stat(ref.path if isinstance(ref, ImageRef) else ref)
    return st.st_size, st.st_mtime_ns


@lru_cache(maxsize=FIELDS_CACHED)
def _read_beam(source: ImageSource, flat_stamp, dark_stamp) -> OpenBeam:
    flat = read_image(source.flat, source.shape, allow_constant=True) if source.flat is not None else None
    dark = read_image(source.dark, source.shape, allow_constant=True) if source.dark is not None else None
    dark32 = dark.astype(np.float32) if dark is not None else None
    if flat is None:
        return OpenBeam(dark=dark32, gain=None, I0=None)
    f = flat - (dark if dark is not None else 0.0)
    I0 = float(np.median(f))
    return OpenBeam(dark=dark32, gain=(I0 / np.maximum(f, 1e-9)).astype(np.float32), I0=I0)
