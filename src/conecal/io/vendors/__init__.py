"""Scanner files in: ``conecal/scan@1`` manifests from the files a scanner's software writes.

One reader per source kind, each returning a manifest dict (JSON-ready) that points at the
vendor's own image files (paths relative to ``manifest_dir``; no copies, images used as
stored) with the detector shape, pixel pitch and reference pixel, the stage angles in conecal's
convention (an active right-handed rotation of the object about +z, z up) and the vendor's
nominal geometry under ``"nominal"`` (a ``conecal/geometry@1`` dict):

* :func:`scan_from_nikon` - Nikon / Waygate ``.xtekct`` (angles from ``_ctdata.txt``, ``.ang`` or
  ``InitialAngle``/``AngularStep``);
* :func:`scan_from_bruker` - Bruker SkyScan ``.log``;
* :func:`scan_from_nxtomo` - NXtomo HDF5 (needs the ``nxtomo`` package: ``pip install conecal[nxtomo]``);
* :func:`scan_from_tiffs` - a folder of TIFFs or one multi-page TIFF, with the angles, the pitch
  and optionally the reference pixel given by the caller;
* :func:`scan_from` - picks one of these by the type of ``source``.

How each vendor's frame and angle direction map to conecal's is stated in docs/vendors.md.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from conecal.errors import FormatError

__all__ = ["VendorFormatError", "mirror_phantom", "scan_from", "scan_from_nikon", "scan_from_bruker", "scan_from_nxtomo",
           "scan_from_tiffs", "SCAN_FORMAT", "MAX_VIEWS"]

SCAN_FORMAT = "conecal/scan@1"
#: the largest number of views a reader accepts
MAX_VIEWS = 100_000


class VendorFormatError(FormatError, ValueError):
    """A scanner file lacks a key conecal needs, or holds contradictory or impossible values.

    The message is one line: the file, the key, what is wrong and how to fix it.
    """


# ---------------------------------------------------------------------------------------------
# helpers shared by the readers (private)

def _where(path) -> str:
    return str(path)


def _num(value, key: str, src, *, positive: bool = False, nonneg: bool = False) -> float:
    """A finite float from a vendor value (a string or a number), named by its key in errors."""
    if isinstance(value, bool):
        raise VendorFormatError(f"{src}: {key} must be a number, got {value!r}; fix the value in the file")
    try:
        x = float(str(value).strip().split()[0]) if isinstance(value, str) else float(value)
    except (ValueError, IndexError, TypeError):
        raise VendorFormatError(f"{src}: {key} must be a number, got {value!r}; fix the value in the file") from None
    if not math.isfinite(x):
        raise VendorFormatError(f"{src}: {key} must be finite, got {x}; fix the value in the file")
    if positive and not x > 0:
        raise VendorFormatError(f"{src}: {key} must be positive, got {x:g}; fix the value in the file")
    if nonneg and x < 0:
        raise VendorFormatError(f"{src}: {key} must not be negative, got {x:g}; fix the value in the file")
    return x


def _int(value, key: str, src, *, lo: int = 1, hi: int | None = None) -> int:
    x = _num(value, key, src)
    if x != int(x):
        raise VendorFormatError(f"{src}: {key} must be a whole number, got {x:g}; fix the value in the file")
    x = int(x)
    if x < lo or (hi is not None and x > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise VendorFormatError(f"{src}: {key} = {x} is out of range ({rng}); fix the value in the file")
    return x


def _rel(path, manifest_dir) -> str:
    """``path`` relative to the manifest's folder, with forward slashes."""
    return Path(os.path.relpath(Path(path).resolve(), Path(manifest_dir).resolve())).as_posix()


def _check_views(n: int, src, key: str = "number of views") -> int:
    if n < 1:
        raise VendorFormatError(f"{src}: {key} is {n}: no projection to use; point at a scan with images")
    if n > MAX_VIEWS:
        raise VendorFormatError(f"{src}: {key} is {n}, more than conecal accepts ({MAX_VIEWS}); select fewer views")
    return n


def _check_angles(angles, src, key: str) -> list[float]:
    out = []
    for i, a in enumerate(angles):
        out.append(_num(a, f"{key}[{i}]", src))
    return out


def _tiff_shape(path, src) -> tuple[int, ...]:
    """Shape of the first page of a TIFF file, read from its header only."""
    import tifffile

    try:
        with tifffile.TiffFile(path) as tf:
            return tuple(int(x) for x in tf.pages[0].shape)
    except Exception as exc:  # noqa: BLE001 - any decoder error, reported with the file
        raise VendorFormatError(f"{src}: cannot read the TIFF header of {path} ({type(exc).__name__}); "
                                "check that the file is a TIFF") from None


def mirror_phantom(phantom: dict) -> dict:
    """A phantom description for a mirrored scan: a point set's coordinates mirrored t -> -t.

    In conecal's mirror world (a left-right mirrored detector: Nikon, a flipped NXtomo detector)
    the images show the mirror image of the phantom; a chiral point set (a helix) must be
    described mirrored, or no rigid pose fits it. The octahedron and the one-point phantom are
    their own mirror images (up to a relabelling conecal does not need) and are returned as they are.

    Parameters
    ----------
    phantom : dict
        The phantom description as written by ``conecal phantom`` (its real coordinates).

    Returns
    -------
    dict
        A copy, with ``points_mm`` mirrored for a ``points`` phantom.
    """
    out = json.loads(json.dumps(phantom))
    pts = out.get("points_mm")
    if out.get("kind") == "points" and isinstance(pts, dict):
        bad = [k for k, v in pts.items() if not (isinstance(v, list) and len(v) == 3)]
        if bad:
            raise VendorFormatError(f"phantom: points_mm[{bad[0]!r}] must be [t, s, h]; fix the phantom description")
        out["points_mm"] = {k: [-_num(v[0], f"points_mm[{k!r}][0]", "phantom"), v[1], v[2]] for k, v in pts.items()}
    return out


def _manifest(*, shape, pitch_rc, reference_px, images, phantom, nominal, vendor: dict,
              flat=None, dark=None, acquisition: dict | None = None) -> dict:
    """Assemble a scan@1 manifest dict (validated numbers); a mirrored scan gets its point set mirrored."""
    if phantom is not None and not isinstance(phantom, dict):
        raise VendorFormatError("phantom: a phantom description (a JSON object as written by 'conecal phantom') "
                                f"is needed, got {type(phantom).__name__}")
    if phantom is not None and vendor.get("mirrored") and phantom.get("kind") == "points":
        phantom = mirror_phantom(phantom)
        vendor = {**vendor, "phantom_mirrored": True,
                  "notes": list(vendor.get("notes", [])) + [
                      "mirrored scan: the phantom's points_mm are written mirrored (t -> -t), as the images show "
                      "them; give the phantom's real coordinates"]}
    obj = {"format": SCAN_FORMAT,
           "detector": {"shape": [int(shape[0]), int(shape[1])],
                        "pixel_pitch_mm": [float(pitch_rc[0]), float(pitch_rc[1])],
                        "reference_px": [float(reference_px[0]), float(reference_px[1])]},
           "phantom": phantom,
           "flat": flat, "dark": dark,
           "images": images}
    if acquisition:
        obj["acquisition"] = acquisition
    obj["nominal"] = nominal
    obj["vendor"] = vendor
    # every number finite: the manifest must be writable as strict JSON
    json.dumps(obj, allow_nan=False)
    return obj


# ---------------------------------------------------------------------------------------------

from .nikon import scan_from_nikon  # noqa: E402
from .bruker import scan_from_bruker  # noqa: E402
from .nxtomo import scan_from_nxtomo  # noqa: E402
from .tiffs import scan_from_tiffs  # noqa: E402

_NXTOMO_SUFFIXES = (".nx", ".nxs", ".h5", ".hdf5", ".hdf", ".nexus")
_TIFF_SUFFIXES = (".tif", ".tiff")


def scan_from(source, *, phantom=None, angles_deg=None, pixel_pitch_mm=None, reference_px=None,
              manifest_dir=None) -> dict:
    """A ``conecal/scan@1`` manifest dict from a scanner's files, the reader picked by file type.

    Parameters
    ----------
    source : str or path
        A Nikon/Waygate ``.xtekct`` file, a Bruker SkyScan ``.log`` file, an NXtomo file
        (``.nx``, ``.nxs``, ``.h5``, ``.hdf5``), a folder of TIFFs or one (multi-page) TIFF.
    phantom : dict, optional
        The phantom description (the ``phantom`` object of a manifest); without it the manifest's
        ``phantom`` is null and must be filled in before ``conecal detect``.
    angles_deg : sequence of float or str, optional
        TIFF sources only (required there): one stage angle per image, in conecal's convention, or a
        string ``"a,b,c"`` or ``"start:stop:step"`` (stop excluded).
    pixel_pitch_mm : float or (float, float), optional
        TIFF sources only (required there): the pitch, or ``(pitch_row, pitch_col)``.
    reference_px : (float, float), optional
        TIFF sources only: the reference pixel (row, col); default the centre of the pixel array.
    manifest_dir : str or path, optional
        The folder the manifest will be written to; image paths are made relative to it.
        Default: the folder of ``source`` (the folder itself for a folder of TIFFs).

    Returns
    -------
    dict
        The manifest, ready for ``json.dump``.

    Raises
    ------
    VendorFormatError
        When the source is of no known kind, or a key is missing or contradictory.
    """
    p = Path(source)
    if not p.exists():
        raise VendorFormatError(f"{p}: no such file or folder; check the path")
    suffix = p.suffix.lower()
    tiff_only = {"angles_deg": angles_deg, "pixel_pitch_mm": pixel_pitch_mm, "reference_px": reference_px}
    if p.is_dir() or suffix in _TIFF_SUFFIXES:
        return scan_from_tiffs(p, angles_deg=angles_deg, pixel_pitch_mm=pixel_pitch_mm, reference_px=reference_px,
                               phantom=phantom, manifest_dir=manifest_dir)
    given = [k for k, v in tiff_only.items() if v is not None]
    if given:
        raise VendorFormatError(f"{p}: {', '.join(given)} apply to TIFF sources only; the scanner file holds "
                                "them: drop the option(s)")
    if suffix == ".xtekct":
        return scan_from_nikon(p, phantom=phantom, manifest_dir=manifest_dir)
    if suffix == ".log":
        return scan_from_bruker(p, phantom=phantom, manifest_dir=manifest_dir)
    if suffix in _NXTOMO_SUFFIXES:
        return scan_from_nxtomo(p, phantom=phantom, manifest_dir=manifest_dir)
    # sniff: HDF5 signature, or an [XTekCT] section
    with open(p, "rb") as fh:
        head = fh.read(4096)
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return scan_from_nxtomo(p, phantom=phantom, manifest_dir=manifest_dir)
    if b"[xtekct]" in head.lower():
        return scan_from_nikon(p, phantom=phantom, manifest_dir=manifest_dir)
    if b"[acquisition]" in head.lower() and b"object to source" in head.lower():
        return scan_from_bruker(p, phantom=phantom, manifest_dir=manifest_dir)
    raise VendorFormatError(f"{p}: not a known scanner file (.xtekct, SkyScan .log, NXtomo HDF5, TIFF or a "
                            "folder of TIFFs); pass one of those")
