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
* :func:`scan_from` - picks one of these by the type of ``source``: the TIFF reader for TIFFs and
  folders, otherwise the first of :data:`~conecal.io.vendors.common.READERS` whose suffix or first
  bytes match (each reader module registers its :class:`~conecal.io.vendors.common.VendorReader`
  with ``register_reader``; a new scanner is one module and one import here).

How each vendor's frame and angle direction map to conecal's is stated in docs/vendors.md.
"""

from __future__ import annotations

from pathlib import Path

from conecal.io.vendors.common import (MAX_VIEWS, READERS, SCAN_FORMAT, VendorFormatError, mirror_phantom,
                                      sense_assumed)
# each reader registers itself in READERS on import; scan_from tries them in this order
from conecal.io.vendors.nxtomo import scan_from_nxtomo
from conecal.io.vendors.nikon import scan_from_nikon
from conecal.io.vendors.bruker import scan_from_bruker
from conecal.io.vendors.tiffs import TIFF_SUFFIXES, scan_from_tiffs

__all__ = ["VendorFormatError", "scan_from", "scan_from_nikon", "scan_from_bruker", "scan_from_nxtomo",
           "scan_from_tiffs", "mirror_phantom", "SCAN_FORMAT", "MAX_VIEWS", "sense_assumed"]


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
        ``phantom`` is ``{"kind": "none"}``: an object scan, which ``conecal calibrate`` calibrates
        from the projections' own consistency (give the phantom for ``conecal detect``).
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
    if p.is_dir() or suffix in TIFF_SUFFIXES:
        return scan_from_tiffs(p, angles_deg=angles_deg, pixel_pitch_mm=pixel_pitch_mm, reference_px=reference_px,
                               phantom=phantom, manifest_dir=manifest_dir)
    given = [k for k, v in tiff_only.items() if v is not None]
    if given:
        raise VendorFormatError(f"{p}: {', '.join(given)} apply to TIFF sources only; the scanner file holds "
                                "them: drop the option(s)")
    reader = next((r for r in READERS if suffix in r.suffixes), None)
    if reader is None:  # sniff the first bytes: an HDF5 signature, an [XTekCT] section, ...
        with open(p, "rb") as fh:
            head = fh.read(4096).lower()
        reader = next((r for r in READERS if r.recognises(head)), None)
    if reader is not None:
        return reader.read(p, phantom=phantom, manifest_dir=manifest_dir)
    raise VendorFormatError(f"{p}: not a known scanner file (.xtekct, SkyScan .log, NXtomo HDF5, TIFF or a "
                            "folder of TIFFs); pass one of those")
