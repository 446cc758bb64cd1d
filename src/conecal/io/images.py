"""Projection images in files: one TIFF, a page of a multi-page TIFF, frames of an HDF5 dataset.

:func:`read_image` reads one projection and checks it (the header before the pixels are
decoded, then the values); :class:`ImageRef` names an image inside a file; :func:`write_tiff`
writes one atomically; :func:`hdf5_outside_links` finds what in an HDF5 file reads data from
outside the scan's folder. The manifests that list the images are read by :mod:`conecal.io.scan`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import warnings

import numpy as np
import tifffile

from conecal.errors import ConecalError
from conecal.io.safe import write_atomic

__all__ = ["ImageRef", "read_image", "write_tiff", "hdf5_outside_links", "MAX_IMAGE_PIXELS"]


@dataclass(frozen=True)
class ImageRef:
    """An image inside a file: a page of a multi-page TIFF, or frames of an HDF5 dataset (averaged).

    Stands where a TIFF file's path stands (``ScanImage.file``, ``Scan.flat``, ``Scan.dark``):
    :func:`read_image` reads it, ``name`` and ``str`` say which image it is, equal references are
    the same image. Deliberately not a path (no ``__fspath__``): opened as a file it would give
    the wrong image.

    Parameters
    ----------
    path : Path
        The file.
    page : int, optional
        TIFF: the page (from 0).
    dataset : str, optional
        HDF5: the dataset of shape (frames, rows, columns).
    frames : tuple of int
        HDF5: the frames (from 0); several are averaged (flat and dark fields).
    """

    path: Path
    page: int | None = None
    dataset: str | None = None
    frames: tuple = ()

    @property
    def name(self) -> str:
        """The file's name with the image in brackets, e.g. ``scan.nx[/entry/data:17]``."""
        return f"{self.path.name}[{self._where()}]"

    def _where(self) -> str:
        if self.dataset is None:
            return f"page {self.page}"
        f = ",".join(map(str, self.frames[:4])) + (",..." if len(self.frames) > 4 else "")
        return f"{self.dataset}:{f}"

    def is_file(self) -> bool:
        """Whether the file holding the image exists (the image itself is checked when read)."""
        return self.path.is_file()

    def __str__(self) -> str:
        return f"{self.path}[{self._where()}]"


def write_tiff(path: Path, img: np.ndarray) -> str:
    """Write an image as a TIFF atomically: uint16 when its values fit, else float32; returns the file name."""
    if img.max() < 65535 and img.min() >= 0:
        data = np.round(img).astype(np.uint16)
    else:
        data = img.astype(np.float32)
    write_atomic(path, lambda tmp: tifffile.imwrite(tmp, data))
    return path.name


#: The most pixels an image may have (a 16384 x 16384 detector).
MAX_IMAGE_PIXELS = 16384 * 16384


def _check_header_values(path, shape, hshape, dtype, n_pages) -> None:
    if n_pages != 1 or len(hshape) != 2:
        raise ConecalError(f"{path}: expected one 2D image, got {n_pages} page(s) of shape {hshape}")
    _check_shape(path, hshape, shape)
    _check_dtype(path, dtype)


def _check_shape(path, hshape, shape) -> None:
    """Refuse an image larger than MAX_IMAGE_PIXELS or of another shape than the detector's."""
    if int(np.prod(hshape)) > MAX_IMAGE_PIXELS:
        raise ConecalError(f"{path}: the image is {hshape[0]} x {hshape[1]} pixels; at most {MAX_IMAGE_PIXELS} are read")
    if hshape != tuple(shape):
        raise ConecalError(f"{path}: image shape {hshape} differs from the manifest's detector shape {tuple(shape)}")


def _check_dtype(path, dtype) -> None:
    if dtype is None or dtype.kind not in "uif":
        what = {"c": "complex numbers", "b": "booleans"}.get(getattr(dtype, "kind", ""), f"values of type {dtype}")
        raise ConecalError(f"{path}: the image holds {what}; a projection holds real intensities (integers or floats)")


def _read_page(ref: ImageRef, shape) -> np.ndarray:
    """One page of a multi-page TIFF, its header checked before it is decoded."""
    path = ref.path
    try:
        with tifffile.TiffFile(path) as tif:
            n_pages = len(tif.pages)
            if ref.page >= n_pages:
                raise ConecalError(f"{ref}: the file has {n_pages} page(s); page {ref.page} does not exist")
            page = tif.pages[ref.page]
            hshape, dtype = tuple(page.shape), np.dtype(page.dtype) if page.dtype is not None else None
            if len(hshape) != 2:
                raise ConecalError(f"{ref}: expected a 2D image, got a page of shape {hshape}")
            _check_shape(ref, hshape, shape)
            _check_dtype(ref, dtype)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return page.asarray()
    except ConecalError:
        raise
    except Exception as exc:  # noqa: BLE001 - any decoder error
        raise ConecalError(f"{ref}: cannot read the image ({type(exc).__name__}); is it a TIFF?") from None


def _read_frames(ref: ImageRef, shape) -> np.ndarray:
    """Frames of an HDF5 dataset (frames, rows, columns), averaged; the dataset's shape and type checked first."""
    try:
        import h5py  # optional dependency (conecal[nxtomo]), imported lazily
    except ImportError:
        raise ConecalError(f"{ref}: reading images from HDF5 files needs the 'h5py' package: "
                           "pip install 'conecal[nxtomo]'") from None
    try:
        with h5py.File(ref.path, "r") as f:
            bad = hdf5_outside_links(f, ref.path.parent)
            if bad:
                raise ConecalError(f"{ref}: the HDF5 file reads data from outside its folder ({bad[0]}); copy the "
                                   "data into the file or its folder")
            ds = f.get(ref.dataset)
            if not isinstance(ds, h5py.Dataset):
                raise ConecalError(f"{ref}: the file has no dataset {ref.dataset}")
            if ds.ndim != 3:
                raise ConecalError(f"{ref}: {ref.dataset} has shape {ds.shape}; expected (frames, rows, columns)")
            hshape = tuple(int(x) for x in ds.shape[1:])
            _check_shape(ref, hshape, shape)
            _check_dtype(ref, ds.dtype)
            bad = [k for k in ref.frames if k >= ds.shape[0]]
            if bad:
                raise ConecalError(f"{ref}: {ref.dataset} has {ds.shape[0]} frames; frame {bad[0]} does not exist")
            acc = np.zeros(hshape)
            for k in ref.frames:
                a = np.asarray(ds[k])
                _check_dtype(ref, a.dtype)
                acc += a.astype(float)
            return acc / len(ref.frames)
    except ConecalError:
        raise
    except Exception as exc:  # noqa: BLE001 - any HDF5 error
        raise ConecalError(f"{ref}: cannot read the frames ({type(exc).__name__}); is it an HDF5 file?") from None


def hdf5_outside_links(f, folder: Path) -> list[str]:
    """What in an open HDF5 file reads data from outside ``folder``: external links, virtual datasets and
    external raw storage whose files lie elsewhere (resolved against the file's own folder).

    Parameters
    ----------
    f : h5py.File
        The file, open for reading.
    folder : Path
        The scan's folder.

    Returns
    -------
    list of str
        One entry per offending object (``/entry/data -> /elsewhere/x.h5``); empty when all is inside.
    """
    import h5py

    root = Path(folder).resolve()
    here = Path(f.filename).resolve().parent
    bad, seen = [], set()

    def outside(name) -> bool:
        name = name.decode() if isinstance(name, bytes) else str(name)
        if name in (".", ""):
            return False
        try:
            (here / name).resolve().relative_to(root)
            return False
        except (ValueError, OSError, RuntimeError):
            return True

    def walk(group, prefix):
        for key in group:
            path = f"{prefix}/{key}"
            link = group.get(key, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                if outside(link.filename):
                    bad.append(f"{path} -> {link.filename}")
                continue
            if isinstance(link, h5py.SoftLink):
                continue
            obj = group.get(key)
            if obj is None or obj.id in seen:
                continue
            seen.add(obj.id)
            if isinstance(obj, h5py.Group):
                walk(obj, path)
            elif isinstance(obj, h5py.Dataset):
                if obj.is_virtual:
                    bad.extend(f"{path} -> {v.file_name}" for v in obj.virtual_sources() if outside(v.file_name))
                bad.extend(f"{path} -> {e[0]}" for e in (obj.external or []) if outside(e[0]))

    walk(f, "")
    return bad


def read_image(path, shape, allow_constant: bool = False) -> np.ndarray:
    """Read one projection (a TIFF file, a TIFF page or HDF5 frames) and check it.

    The header is checked before the pixels are decoded: one 2D page of the manifest's shape
    (a TIFF file holding one page; or the named page of a multi-page TIFF; or frames of a 3D HDF5
    dataset whose frames have that shape), real intensities (integer or float; not complex, not
    boolean). Then the values: finite, not negative, and not constant (``allow_constant`` for flat
    and dark fields). Several HDF5 frames (a flat or dark field) are averaged.

    Parameters
    ----------
    path : Path or ImageRef
    shape : (n_rows, n_cols)
    allow_constant : bool

    Returns
    -------
    numpy.ndarray of float

    Raises
    ------
    ConecalError
        One line naming the file (and the page or frames) and the reason.
    """
    if isinstance(path, ImageRef):
        raw = _read_page(path, shape) if path.dataset is None else _read_frames(path, shape)
    else:
        raw = _read_tiff(path, shape)
    return _checked_values(path, raw, allow_constant)


def _read_tiff(path: Path, shape) -> np.ndarray:
    """A one-page TIFF, opened once: its header checked (shape, dtype, size) before the pixels are decoded."""
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            hshape, dtype = tuple(page.shape), np.dtype(page.dtype) if page.dtype is not None else None
            n_pages = len(tif.pages)
            _check_header_values(path, shape, hshape, dtype, n_pages)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                img = page.asarray()
    except ConecalError:
        raise
    except Exception as exc:  # noqa: BLE001 - any decoder error
        raise ConecalError(f"{path}: cannot read the image ({type(exc).__name__}); is it a TIFF?") from None
    _check_dtype(path, img.dtype)
    if img.ndim != 2 or tuple(img.shape) != tuple(shape):
        raise ConecalError(f"{path}: image shape {img.shape} differs from the manifest's detector shape {tuple(shape)}")
    return img


def _checked_values(path, raw: np.ndarray, allow_constant: bool) -> np.ndarray:
    """Finite (floats), not negative (signed types), not constant; as float64. Integer images skip the checks
    their type cannot fail, so a 16-bit image costs two reductions."""
    kind = raw.dtype.kind
    if kind == "f" and not np.all(np.isfinite(raw)):
        raise ConecalError(f"{path}: the image holds NaN or infinite values")
    lo, hi = float(raw.min()), float(raw.max())
    if kind != "u" and lo < 0:
        raise ConecalError(f"{path}: the image holds negative intensities (min {lo:g}); a projection counts "
                           "photons: subtract no offset, or give the dark field separately")
    if not allow_constant and hi == lo:
        raise ConecalError(f"{path}: the image is constant ({hi:g}): no markers to find")
    return raw.astype(float)
