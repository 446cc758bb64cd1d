"""A folder of TIFFs, or one multi-page TIFF, with the angles, pitch and reference pixel given.

The images are the view from the source (row 0 on top) and the angles are already in conecal's
convention; nothing is known of the distances, so the manifest has no nominal geometry.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import tifffile

from conecal.io.text import parse_angles as read_angles
from conecal.io.vendors.common import (VendorFormatError, build_manifest, check_views, data_anchor, inside_folder, number,
                                      relative_path)

__all__ = ["scan_from_tiffs", "parse_angles", "TIFF_SUFFIXES"]

#: A TIFF source's suffixes (or a folder of TIFFs); the angles and the pitch are given by the caller.
TIFF_SUFFIXES = (".tif", ".tiff")


def parse_angles(spec, src="angles_deg") -> np.ndarray:
    """Stage angles (deg) from a sequence of numbers or a string ``"a,b,c"`` / ``"start:stop:step"``.

    :func:`conecal.io.text.parse_angles` (``stop`` excluded, at most ``MAX_VIEWS`` angles), its
    refusals raised as :class:`VendorFormatError` naming ``src``.
    """
    if spec is None:
        raise VendorFormatError(f"{src}: the stage angles are needed for TIFF sources; give --angles-deg")
    return read_angles(spec, str(src), error=VendorFormatError)


def _pitch(p, src="pixel_pitch_mm") -> tuple[float, float]:
    if p is None:
        raise VendorFormatError(f"{src}: the pixel pitch is needed for TIFF sources; give --pixel-pitch-mm")
    if isinstance(p, str):
        p = [x for x in re.split(r"[,\s]+", p.strip()) if x]
    if isinstance(p, (list, tuple)):
        if len(p) == 1:
            p = p[0]
        elif len(p) == 2:
            return (number(p[0], f"{src}[0]", src, positive=True), number(p[1], f"{src}[1]", src, positive=True))
        else:
            raise VendorFormatError(f"{src}: give one pitch or two (pitch_row, pitch_col)")
    x = number(p, src, src, positive=True)
    return x, x


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def scan_from_tiffs(source, *, angles_deg, pixel_pitch_mm, reference_px=None, phantom=None,
                    manifest_dir=None) -> dict:
    """A ``conecal/scan@1`` manifest dict for a folder of TIFF projections or one multi-page TIFF.

    Parameters
    ----------
    source : str or path
        A folder (its ``*.tif``/``*.tiff`` files in natural order: ``p2`` before ``p10``; files named
        like ``flat*`` or ``dark*`` are taken as the flat and dark images) or one TIFF file (one
        projection per page).
    angles_deg : sequence of float or str
        One stage angle per projection, in conecal's convention (see :func:`parse_angles`).
    pixel_pitch_mm : float, (float, float) or str
        The pitch, or ``(pitch_row, pitch_col)``.
    reference_px : (float, float), optional
        The reference pixel (row, col); default the centre of the pixel array.
    phantom : dict, optional
        The phantom description to put in the manifest.
    manifest_dir : str or path, optional
        Where the manifest will be written; default the folder (or the file's folder).

    Returns
    -------
    dict
        The manifest, with ``nominal`` null. For a multi-page TIFF each image is ``{"file", "page"}``.

    Raises
    ------
    VendorFormatError
        No images, images of different sizes, or as many angles as images not given.
    """
    p = Path(source)
    src = p
    angles = parse_angles(angles_deg)
    pitch = _pitch(pixel_pitch_mm)
    flat = dark = None
    if p.is_dir():
        base, data_root = data_anchor(p, manifest_dir if manifest_dir is not None else p)
        shape, entries, flat, dark = _folder_entries(p, src, base)
    elif p.is_file():
        base, data_root = data_anchor(p.parent, manifest_dir if manifest_dir is not None else p.parent)
        shape, entries = _multipage_entries(p, src, base)
    else:
        raise VendorFormatError(f"{p}: no such file or folder")
    if len(shape) != 2:
        raise VendorFormatError(f"{src}: the images have shape {shape}; 2D grey-level images are needed")
    if len(angles) != len(entries):
        raise VendorFormatError(f"{src}: {len(angles)} angles for {len(entries)} images; give one angle per image")
    ref = _reference(reference_px, shape, src)
    for e, a in zip(entries, angles):
        e["angle_deg"] = float(a)
        e["shift_mm"] = 0.0
    vendor = {"kind": "tiff", "mirrored": False,
              "angle_rule": "angle_deg as given (conecal's convention)",
              "frame": "images taken as the view from the source, row 0 on top", "notes": []}
    return build_manifest(shape=shape, pitch_rc=pitch, reference_px=ref, images=entries, phantom=phantom, nominal=None,
                          vendor=vendor, flat=flat, dark=dark, data_root=data_root)


def _folder_entries(p: Path, src, base: Path):
    """A folder of one-page TIFFs: (shape, image entries relative to ``base``, flat, dark), the headers checked."""
    files = sorted((inside_folder(q, p, src, "the TIFF") for q in _tiff_files(p, src)), key=_natural_key)
    flats = [q for q in files if q.stem.lower().startswith(("flat", "white", "open"))]
    darks = [q for q in files if q.stem.lower().startswith(("dark", "black"))]
    files = [q for q in files if q not in flats and q not in darks]
    if len(flats) > 1 or len(darks) > 1:
        raise VendorFormatError(f"{src}: several flat or dark images ({', '.join(q.name for q in flats + darks)}); "
                                "keep one of each (average them first)")
    if not files:
        raise VendorFormatError(f"{src}: no TIFF files in the folder")
    check_views(len(files), src, "number of TIFF files")
    shapes = {}
    for q in files + flats + darks:
        try:
            with tifffile.TiffFile(q) as tf:
                shapes[q] = tuple(int(x) for x in tf.pages[0].shape)
                if len(tf.pages) > 1:
                    raise VendorFormatError(f"{q}: has {len(tf.pages)} pages in a folder of projections; "
                                            "pass the multi-page file alone")
        except VendorFormatError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise VendorFormatError(f"{q}: cannot read the TIFF header ({type(exc).__name__})") from None
    shape = shapes[files[0]]
    bad = [q.name for q in shapes if shapes[q] != shape]
    if bad:
        raise VendorFormatError(f"{src}: images of different sizes ({bad[0]} is {shapes[Path(p / bad[0])]}, "
                                f"{files[0].name} is {shape}); all must match")
    entries = [{"file": relative_path(q, base)} for q in files]
    flat = relative_path(flats[0], base) if flats else None
    dark = relative_path(darks[0], base) if darks else None
    return shape, entries, flat, dark


def _tiff_files(p: Path, src) -> list[Path]:
    """The TIFF files of a folder (a symlink loop or an unreadable entry named in one line)."""
    try:
        tiffs = [q for q in p.iterdir() if q.suffix.lower() in TIFF_SUFFIXES]
    except OSError as exc:
        raise VendorFormatError(f"{src}: cannot list the folder ({exc.strerror}); check its permissions") from None
    broken = [q for q in tiffs if q.is_symlink() and not q.exists()]
    if broken:
        raise VendorFormatError(f"{src}: {broken[0].name} is a broken symlink or a symlink loop; remove it or fix "
                                "the link (an image is never left out silently)")
    return [q for q in tiffs if q.is_file()]


def _multipage_entries(p: Path, src, base: Path):
    """One multi-page TIFF: (shape, image entries with their page, relative to ``base``)."""
    try:
        with tifffile.TiffFile(p) as tf:
            n_pages = len(tf.pages)
            shapes = {tuple(int(x) for x in pg.shape) for pg in tf.pages}
    except Exception as exc:  # noqa: BLE001
        raise VendorFormatError(f"{p}: cannot read the TIFF ({type(exc).__name__}); is it a TIFF?") from None
    if len(shapes) != 1:
        raise VendorFormatError(f"{p}: pages of different sizes {sorted(shapes)}; all must match")
    shape = shapes.pop()
    if len(shape) == 3 and n_pages == 1:
        raise VendorFormatError(f"{p}: one page holding a {shape} volume; write one projection per page")
    check_views(n_pages, src, "number of pages")
    rel = relative_path(p, base)
    entries = [{"file": rel, "page": k} for k in range(n_pages)] if n_pages > 1 else [{"file": rel}]
    return shape, entries


def _reference(reference_px, shape, src):
    """The reference pixel (row, col): given, or the centre of the pixel array."""
    if reference_px is None:
        return ((shape[0] - 1) / 2, (shape[1] - 1) / 2)
    if isinstance(reference_px, str):
        reference_px = [x for x in re.split(r"[,\s]+", reference_px.strip()) if x]
    if len(reference_px) != 2:
        raise VendorFormatError("reference_px: give two numbers, row and column")
    return (number(reference_px[0], "reference_px[0]", src), number(reference_px[1], "reference_px[1]", src))
