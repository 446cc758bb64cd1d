"""Bruker SkyScan scans: the acquisition ``.log`` file and its projection TIFFs.

Keys read (case- and space-insensitive; from ``[Acquisition]``, else ``[System]``; the sections NRecon
adds, ``[Reconstruction]`` and ``[File name convention]``, describe its output and are not read):
``Number Of Files``, ``Number Of Rows``, ``Number Of Columns``, ``Camera Pixel Size (um)``,
``Camera X/Y Ratio`` (or ``CameraXYRatio``), ``Camera binning``, ``Image Pixel Size (um)``,
``Object to Source (mm)``, ``Camera to Source (mm)``, ``Optical Axis (line)``,
``Rotation Step (deg)``, ``Rotation Direction`` (``CC`` or ``CW``), ``Scanning Start Angle``,
``Filename Prefix``, ``Image Format``, ``Reference Intensity``,
``Flat Field Correction``.

Frame: the images are taken as the view from the source (row 0 on top), and the angles as the
public readers used with real SkyScan data take them (TIGRE's ``BrukerDataLoader``, ASTRA's
``astra_parse_skyscan_log``): the source at ``+k Rotation Step`` about the axis with the images as
stored, i.e. the object turned by ``-k Rotation Step``. So for ``Rotation Direction=CC``
conecal's ``angle_deg = -(Scanning Start Angle + k Rotation Step)`` (``+`` for ``CW``). No public
Bruker document states it: the manifest says ``"sense_assumed": true`` and ``conecal calibrate``
tries the other sense when the fit fails (docs/vendors.md).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from conecal.io.vendors.common import (MAX_VIEWS, VendorFormatError, VendorReader, build_manifest, check_turn, check_views,
                                      data_anchor, inside_folder, integer, number, numbered_tiffs, register_reader,
                                      relative_path, tiff_shape)
from conecal.io.vendors.frames import geometry_from_vectors
from conecal.io.vendors.ini import IniFile

__all__ = ["scan_from_bruker"]


#: the sections the scan's keys live in, in order; [Reconstruction] and [File name convention] describe
#: NRecon's output (their own Filename Prefix, Pixel Size, ...) and are not read
_SECTIONS = ("acquisition", "system")


def _get(ini: IniFile, *keys):
    for k in keys:
        for section in _SECTIONS:
            v = ini.get(k, section)
            if v is not None and v != "":
                return k, v
    return keys[0], None


def _req(ini, *keys, **kw) -> float:
    k, v = _get(ini, *keys)
    if v is None:
        raise VendorFormatError(f"{ini.path}: key '{keys[0]}' is missing; add it to the [Acquisition] section")
    return number(v, k, ini.path, **kw)


def _opt(ini, *keys, default=None, **kw):
    k, v = _get(ini, *keys)
    return default if v is None else number(v, k, ini.path, **kw)


def _binning(text, src) -> tuple[int, int]:
    if text is None:
        return 1, 1
    m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", text)
    if not m:
        raise VendorFormatError(f"{src}: Camera binning = {text!r}; expected 'NxM' (e.g. 2x2)")
    bx, by = int(m.group(1)), int(m.group(2))
    if bx < 1 or by < 1:
        raise VendorFormatError(f"{src}: Camera binning = {text!r} must be at least 1x1")
    return bx, by


def _find_files(folder: Path, prefix: str, n: int, src) -> tuple[list[Path], list[Path]]:
    """The TIFFs ``<prefix><index>.tif`` numbered 0 to n - 1, and those numbered beyond (to be noted)."""
    found, _ = numbered_tiffs(folder, prefix, src)
    have = sum(1 for k in range(n) if k in found)
    if have != n:
        raise VendorFormatError(f"{src}: Number Of Files = {n} but {have} of the files '{prefix}NNNN.tif' numbered 0 "
                                f"to {n - 1} are in {folder}; fix Number Of Files or Filename Prefix")
    return [found[k] for k in range(n)], [found[k] for k in sorted(found) if k >= n]


def scan_from_bruker(path, *, phantom=None, manifest_dir=None) -> dict:
    """A ``conecal/scan@1`` manifest dict for a Bruker SkyScan scan (its acquisition ``.log`` file).

    Parameters
    ----------
    path : str or path
        The ``.log`` file; the projections ``<Filename Prefix><index>.tif`` (index from 0, any number
        of digits) lie beside it; files numbered beyond ``Number Of Files`` are left out with a note.
    phantom : dict, optional
        The phantom description to put in the manifest.
    manifest_dir : str or path, optional
        Where the manifest will be written (image paths are relative to it); default the folder of
        ``path``.

    Returns
    -------
    dict
        The manifest: detector (``Number Of Rows/Columns``; pitch ``Camera Pixel Size`` x binning,
        the columns' pitch times ``Camera X/Y Ratio``; reference pixel the centre), the images and
        their stage angles, ``acquisition.I0`` = ``Reference Intensity`` when given, the nominal
        geometry (source on the central ray through the axis, principal point on the centre column
        and on the row ``Optical Axis (line)``) and a ``vendor`` block.

    Raises
    ------
    VendorFormatError
        A needed key is missing, a value is not a finite (positive) number, or values contradict
        (file count, TIFF size, ``Object to Source`` >= ``Camera to Source``).
    """
    p = Path(path)
    ini = IniFile(p)
    src = p
    if not ini.has_section("acquisition"):
        raise VendorFormatError(f"{src}: no [Acquisition] section; is this a SkyScan .log file?")
    n_files = integer(_req(ini, "Number Of Files"), "Number Of Files", src, hi=MAX_VIEWS)
    check_views(n_files, src, "Number Of Files")
    n_rows = integer(_req(ini, "Number Of Rows"), "Number Of Rows", src, hi=1 << 20)
    n_cols = integer(_req(ini, "Number Of Columns"), "Number Of Columns", src, hi=1 << 20)
    sod = _req(ini, "Object to Source (mm)", positive=True)
    sdd = _req(ini, "Camera to Source (mm)", positive=True)
    if not sod < sdd:
        raise VendorFormatError(f"{src}: Object to Source = {sod:g} mm is not less than Camera to Source = {sdd:g} "
                                "mm; fix the keys")
    notes = []
    pr, pc, bx, by, ratio = _pitch(ini, src, sod, sdd, notes)
    step, start, sign, direction = _rotation(ini, src, notes)
    check_turn(start, step, n_files, src, "Rotation Step (deg)")
    files, shape = _projection_files(ini, p, n_files, n_rows, n_cols, notes)
    if n_files >= 3 and abs(abs((n_files - 1) * step) - 360.0) <= 0.5 * abs(step):
        notes.append(f"{files[-1].name} (file {n_files - 1}) repeats the first view 360 deg on: left out (a duplicate "
                     "view would count twice)")
        files = files[:-1]
    axis_row = _opt(ini, "Optical Axis (line)", default=None)
    ref = ((n_rows - 1) / 2, (n_cols - 1) / 2)
    if axis_row is None:
        axis_row = ref[0]
        notes.append("no Optical Axis (line): the central ray meets the detector at its centre row")
    elif not (0 <= axis_row <= n_rows - 1):
        raise VendorFormatError(f"{src}: Optical Axis (line) = {axis_row:g} is outside the {n_rows} rows; fix it")
    image_rotation = _opt(ini, "Image Rotation", default=0.0)
    if image_rotation:
        notes.append(f"Image Rotation = {image_rotation:g} deg (an in-plane detector rotation) is not in the nominal "
                     "geometry: its sign convention is not documented; calibrate gamma instead")
    _note_crop(ini, notes)
    nominal = _nominal_geometry(sod, sdd, ref, axis_row, pr, pc)
    base, data_root = data_anchor(p.parent, manifest_dir if manifest_dir is not None else p.parent)
    angles = [sign * (start + k * step) + 0.0 for k in range(len(files))]  # + 0.0: no -0.0
    images = [{"file": relative_path(f, base), "angle_deg": float(a), "shift_mm": 0.0} for f, a in zip(files, angles)]
    acq = _acquisition(ini, notes)
    vendor = {"kind": "bruker", "file": relative_path(p, base), "mirrored": False, "sense_assumed": True,
              "angle_rule": f"angle_deg = {'+' if sign > 0 else '-'}(Scanning Start Angle + k Rotation Step), "
                            f"Rotation Direction = {direction or 'CC (assumed)'}",
              "frame": "images taken as the view from the source, row 0 on top (assumed; see docs/vendors.md)",
              "values": {"Object to Source (mm)": sod, "Camera to Source (mm)": sdd, "Optical Axis (line)": axis_row,
                         "Rotation Step (deg)": step, "Camera binning": [bx, by], "Camera X/Y Ratio": ratio,
                         "Image Rotation": image_rotation},
              "notes": notes}
    return build_manifest(shape=(n_rows, n_cols), pitch_rc=(pr, pc), reference_px=ref, images=images, phantom=phantom,
                          nominal=nominal, vendor=vendor, acquisition=acq, data_root=data_root)


def _note_crop(ini, notes) -> None:
    """A note for a cropped detector (``Partial Width``, ``Image crop origin X``): the central ray's column is
    then unknown (the log does not give the full width), so the nominal one, the centre column, is a guess."""
    width = (_get(ini, "Partial Width")[1] or "OFF").strip().upper()
    crop_x = _get(ini, "Image crop origin X")[1]
    cropped = width not in ("OFF", "100%") or (crop_x is not None and crop_x.strip() not in ("", "0"))
    if cropped:
        notes.append(f"Partial Width = {width}, Image crop origin X = {crop_x}: a cropped detector; the nominal "
                     "principal point's column (the image's centre column) is a guess: calibrate Pu")


def _pitch(ini, src, sod, sdd, notes):
    """The detector pitch (rows, columns) in mm, the binning and the X/Y ratio; appends to ``notes``."""
    bx, by = _binning(_get(ini, "Camera binning")[1], src)
    ratio = _opt(ini, "Camera X/Y Ratio", "CameraXYRatio", default=1.0, positive=True)
    cam_um = _opt(ini, "Camera Pixel Size (um)", default=None, positive=True)
    img_um = _opt(ini, "Image Pixel Size (um)", default=None, positive=True)
    if cam_um is not None:
        pr = cam_um * by / 1000.0
        pc = cam_um * ratio * bx / 1000.0
        if img_um is not None:
            implied = img_um * sdd / sod / 1000.0
            if abs(implied - pr) > 0.25 * pr:
                notes.append(f"Image Pixel Size x magnification = {implied:.6g} mm differs from the detector pitch "
                             f"{pr:.6g} mm by more than 25 %: check Camera binning and the distances")
    elif img_um is not None:
        pr = img_um * sdd / sod / 1000.0
        pc = pr * ratio
        notes.append("no Camera Pixel Size: pitch = Image Pixel Size x Camera to Source / Object to Source")
    else:
        raise VendorFormatError(f"{src}: key 'Camera Pixel Size (um)' (or 'Image Pixel Size (um)') is missing; "
                                "add it")
    return pr, pc, bx, by, ratio


def _rotation(ini, src, notes):
    """The rotation step, start angle, sign and the ``Rotation Direction`` text; appends to ``notes``."""
    step = _req(ini, "Rotation Step (deg)")
    if step == 0:
        raise VendorFormatError(f"{src}: Rotation Step (deg) is 0; fix the key")
    start = _opt(ini, "Scanning Start Angle", default=0.0)
    direction = (_get(ini, "Rotation Direction")[1] or "").strip().upper()
    # TIGRE's and ASTRA's readers: the source at +k step, images as stored -> the object at -k step (CC)
    if direction in ("CC", "CCW"):
        sign = -1.0
    elif direction == "CW":
        sign = 1.0
    elif direction == "":
        sign = -1.0
        notes.append("no Rotation Direction: CC assumed (as for a CC scan, angle_deg = -(start + k step))")
    else:
        raise VendorFormatError(f"{src}: Rotation Direction = {direction!r}; expected CC or CW")
    return step, start, sign, direction


def _projection_files(ini, p, n_files, n_rows, n_cols, notes):
    """The projection TIFFs beside the log file and their shape (checked against the rows and columns); appends to
    ``notes``."""
    src = p
    prefix = _get(ini, "Filename Prefix")[1]
    if not prefix:
        raise VendorFormatError(f"{src}: key 'Filename Prefix' is missing; add it (the projections' name before "
                                "the index)")
    prefix = prefix.replace("\\", "/").split("/")[-1]
    fmt = (_get(ini, "Image Format")[1] or "TIFF").strip().upper()
    if fmt not in ("TIFF", "TIF"):
        raise VendorFormatError(f"{src}: Image Format = {fmt!r}; conecal reads TIFF projections only")
    files, extra = _find_files(p.parent, prefix, n_files, src)
    files = [inside_folder(f, p.parent, src, "the projection") for f in files]
    if extra:
        notes.append(f"{len(extra)} TIFF file(s) numbered beyond Number Of Files = {n_files} ({extra[0].name}"
                     f"{', ...' if len(extra) > 1 else ''}) left out; fix Number Of Files if they belong to the scan")
    shape = tiff_shape(files[0], src)
    if shape != (n_rows, n_cols):
        raise VendorFormatError(f"{src}: Number Of Rows x Columns = {n_rows} x {n_cols} but {files[0].name} is "
                                f"{' x '.join(map(str, shape))}; fix the keys")
    return files, shape


def _nominal_geometry(sod, sdd, ref, axis_row, pr, pc):
    """The nominal geometry: source at the origin, the principal point on the centre column and row ``axis_row``."""
    # nominal: source at the origin, beam along +Z, Y up, u = +X (to the right seen from the source
    # with a right-handed frame X = Y x Z ... see docs): u = (-1,0,0), v = (0,1,0), xi = (0,0,-1)
    u = np.array([-1.0, 0.0, 0.0])
    v = np.array([0.0, 1.0, 0.0])
    # the principal point (on the central ray, X = Y = 0) is at the centre column, row axis_row
    pp = np.array([0.0, 0.0, sdd])
    R = pp + (ref[1] - ref[1]) * pc * u + (axis_row - ref[0]) * pr * v
    return geometry_from_vectors(np.zeros(3), R, u, v, np.array([0.0, 0.0, sod]), v,
                                 method="nominal (Bruker SkyScan .log)")


def _acquisition(ini, notes):
    """The manifest's ``acquisition`` block (``I0`` from Reference Intensity); notes a flat-field correction."""
    acq = {}
    i0 = _opt(ini, "Reference Intensity", default=None, positive=True)
    if i0 is not None:
        acq["I0"] = i0
    ffc = (_get(ini, "Flat Field Correction")[1] or "").strip().upper()
    if ffc.startswith("ON"):
        notes.append("Flat Field Correction=ON: the projections are flat-field corrected by the scanner; no flat "
                     "image is referenced")
    return acq


register_reader(VendorReader("Bruker SkyScan", scan_from_bruker, (".log",),
                             lambda head: b"[acquisition]" in head and b"object to source" in head))
