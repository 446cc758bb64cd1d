"""Nikon / Waygate (X-Tek) ``.xtekct`` scans: the manifest, and the frame mapping both ways.

Frames (see docs/vendors.md for the reasoning)
----------------------------------------------
The xtekct geometry, as CIL's ``NikonDataReader`` reads it, lives in a right-handed frame N with
the source at the origin, X along the image columns (increasing column index), Y up and Z along
the beam from the source to the detector; the detector is perpendicular to Z, its centre at
``(DetectorOffsetX, DetectorOffsetY, SrcToDetector)``; the rotation axis passes through
``(ObjectOffsetX, 0, SrcToObject)`` with direction ``R_X(ObjectTilt) R_Z(ObjectRoll) Y``; and the
stage angle ``InitialAngle + k AngularStep`` turns the object clockwise seen from above (CIL uses
``180 - angle`` as its anticlockwise angle and puts the panel origin top-right).

Seen from the source, X points to the left: the images as stored are the mirror image of the view
from the source. conecal uses the images as stored, so it works in the mirror world
``M = diag(-1, 1, 1)`` (X -> -X) of N, where the columns do run to the right seen from the source
and the stage turns the object anticlockwise seen from above, i.e. right-handed about the axis
``M R_X(tilt) R_Z(roll) Y``: **conecal's angle_deg is the Nikon angle itself**. The geometry
conecal calibrates is that of the mirror world; :func:`nikon_keys_from_geometry` undoes the mirror
when the keys are written back, so the round trip is exact.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from conecal.io.vendors.common import (MAX_ANGLE_DEG, MAX_VIEWS, VendorFormatError, VendorReader, build_manifest,
                                      check_turn, check_views, data_anchor, inside_folder, integer, number, numbered_tiffs,
                                      register_reader, relative_path, tiff_shape)
from conecal.io.vendors.frames import geometry_from_vectors, rot_x, rot_z, vectors_from_geometry
from conecal.io.vendors.ini import IniFile, read_vendor_text

__all__ = ["scan_from_nikon", "nikon_geometry", "nikon_keys_from_geometry", "read_xtekct", "MIRROR"]

#: the mirror X -> -X between Nikon's frame N and the frame conecal works in
MIRROR = np.diag([-1.0, 1.0, 1.0])

_SECTION = "xtekct"


def read_xtekct(path) -> IniFile:
    """Parse an ``.xtekct`` file; it must have an ``[XTekCT]`` section.

    Parameters
    ----------
    path : str or path
        The ``.xtekct`` file.

    Returns
    -------
    IniFile
        Its sections of keys (looked up case-insensitively).
    """
    ini = IniFile(path)
    if not ini.has_section(_SECTION):
        raise VendorFormatError(f"{path}: no [XTekCT] section; is this an .xtekct file?")
    return ini


def _req(ini: IniFile, key: str, **kw) -> float:
    v = ini.get(key, _SECTION)
    if v is None or v == "":
        raise VendorFormatError(f"{ini.path}: key {key} is missing from [XTekCT]; add it (see docs/vendors.md)")
    return number(v, key, ini.path, **kw)


def _opt(ini: IniFile, key: str, default=None, **kw):
    v = ini.get(key, _SECTION)
    if v is None or v == "":
        return default
    return number(v, key, ini.path, **kw)


def nikon_geometry(*, src_to_object: float, src_to_detector: float, detector_offset_mm=(0.0, 0.0),
                   object_offset_x: float = 0.0, object_tilt_deg: float = 0.0, object_roll_deg: float = 0.0,
                   shape, pixel_pitch_rc, reference_px=None, method: str = "nominal (Nikon .xtekct)") -> dict:
    """The ``conecal/geometry@1`` dict (mirror world, images as stored) of xtekct geometry values.

    Parameters
    ----------
    src_to_object, src_to_detector : float
        ``SrcToObject`` and ``SrcToDetector`` (mm).
    detector_offset_mm : (float, float)
        ``(DetectorOffsetX, DetectorOffsetY)`` (mm).
    object_offset_x : float
        ``ObjectOffsetX`` (mm).
    object_tilt_deg, object_roll_deg : float
        ``ObjectTilt`` (about X) and ``ObjectRoll`` (about the beam, Z), degrees.
    shape : (int, int)
        ``(DetectorPixelsY, DetectorPixelsX)``: rows, columns.
    pixel_pitch_rc : (float, float)
        ``(DetectorPixelSizeY, DetectorPixelSizeX)`` (mm).
    reference_px : (float, float), optional
        The pixel (row, col) whose position becomes ``detector_ref_mm``; default the centre.
    method : str
        The ``method`` string of the result.

    Returns
    -------
    dict
        A geometry@1 dict in conecal's frame for the images as stored.
    """
    n_r, n_c = shape
    pr, pc = pixel_pitch_rc
    if reference_px is None:
        reference_px = ((n_r - 1) / 2, (n_c - 1) / 2)
    dx, dy = detector_offset_mm
    # everything in the mirror world M N (X -> -X): u = -X, v = +Y, xi = -Z
    u = np.array([-1.0, 0.0, 0.0])
    v = np.array([0.0, 1.0, 0.0])
    centre = MIRROR @ np.array([dx, dy, src_to_detector])
    # the reference pixel's position: from the centre ((n-1)/2) along u and v
    R = centre + (reference_px[1] - (n_c - 1) / 2) * pc * u + ((n_r - 1) / 2 - reference_px[0]) * pr * v
    axis_n = rot_x(math.radians(object_tilt_deg)) @ rot_z(math.radians(object_roll_deg)) @ np.array([0.0, 1.0, 0.0])
    A0 = MIRROR @ np.array([object_offset_x, 0.0, src_to_object])
    return geometry_from_vectors(np.zeros(3), R, u, v, A0, MIRROR @ axis_n, method=method)


def nikon_keys_from_geometry(g: dict, *, shape, pixel_pitch_rc, reference_px=None) -> dict:
    """The xtekct geometry values that describe a conecal geometry (the inverse of :func:`nikon_geometry`).

    Parameters
    ----------
    g : dict
        A ``conecal/geometry@1`` dict for the Nikon images as stored (conecal's mirror world).
    shape, pixel_pitch_rc, reference_px
        The detector, as in :func:`nikon_geometry` (``reference_px`` is the pixel of ``g``'s
        ``detector_ref_mm``; default the centre).

    Returns
    -------
    dict
        ``SrcToObject``, ``SrcToDetector``, ``DetectorOffsetX``, ``DetectorOffsetY``, ``ObjectOffsetX``,
        ``ObjectTilt`` and ``ObjectRoll`` (mm and degrees). Together they hold all seven parameters.

    Notes
    -----
    With ``Bo = [xi u v]`` (Oxyz) and ``Bw = [-Z, -X, Y]`` (the mirror world), ``T(p) = Bw Bo^T (p - F)``
    takes Oxyz to the mirror world with the source at the origin. The detector centre lands at
    ``(-DetectorOffsetX, DetectorOffsetY, SrcToDetector)``; the axis (O, +z) becomes a line whose mirror
    image in N has direction ``(-sin r, cos r cos t, cos r sin t)`` (``r`` = ObjectRoll, ``t`` =
    ObjectTilt) and crosses the plane Y = 0 at ``(ObjectOffsetX, 0, SrcToObject)``.
    """
    n_r, n_c = shape
    pr, pc = pixel_pitch_rc
    if reference_px is None:
        reference_px = ((n_r - 1) / 2, (n_c - 1) / 2)
    vec = vectors_from_geometry(g)
    F, R, u, v, xi = vec["source"], vec["det_point"], vec["u"], vec["v"], vec["xi"]
    centre = R + ((n_c - 1) / 2 - reference_px[1]) * pc * u + (reference_px[0] - (n_r - 1) / 2) * pr * v
    Bo = np.column_stack([xi, u, v])
    Bw = np.column_stack([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    Rt = Bw @ Bo.T
    C = Rt @ (centre - F)
    A_n = MIRROR @ (Rt @ (-F))
    a_n = MIRROR @ (Rt @ np.array([0.0, 0.0, 1.0]))
    if not a_n[1] > 0:
        raise ValueError("the rotation axis is more than 90 deg from the detector's vertical; Nikon keys cannot hold it")
    roll = math.asin(max(-1.0, min(1.0, -a_n[0])))
    tilt = math.atan2(a_n[2], a_n[1])
    s = -A_n[1] / a_n[1]
    P0 = A_n + s * a_n
    return {"SrcToObject": float(P0[2]), "SrcToDetector": float(C[2]),
            "DetectorOffsetX": float(-C[0]), "DetectorOffsetY": float(C[1]),
            "ObjectOffsetX": float(P0[0]),
            "ObjectTilt": math.degrees(tilt), "ObjectRoll": math.degrees(roll)}


# ---------------------------------------------------------------------------------------------
# angles

_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def _row(line: str, kind: str):
    """(projection number, angle) of one data line, or None: ``n angle ...`` (ctdata) or ``n: angle`` (.ang)."""
    s = line.strip()
    if kind == "ang" and ":" in s:
        head, rest = s.split(":", 1)
        nums = _NUM.findall(rest)
        toks = [head.strip()] + nums[:1]
    else:
        toks = s.replace(",", " ").split()
        toks = [t.rstrip(":") for t in toks[:2]]
    if len(toks) < 2 or not re.fullmatch(r"\d+", toks[0]) or not _NUM.fullmatch(toks[1]):
        return None
    return int(toks[0]), float(toks[1])


def _parse_angle_rows(path: Path, kind: str) -> list[tuple[int, float]]:
    """(projection number, angle) rows of a ``_ctdata.txt`` or ``.ang`` file.

    The rows follow the last column-header line (a line naming the angle: ``Projection\tAngle(deg)\t...``).
    Nikon's XT software writes ``_ctdata.txt`` with three header lines, the second of them numbers
    (``Projections Frames Exposure`` / ``1570 1 708.00`` / ``Projection Angle(deg) Time(s)``), which
    are therefore never taken as a row.
    """
    try:
        text = read_vendor_text(path)
    except OSError as exc:
        raise VendorFormatError(f"{path}: cannot read the angle file ({exc.strerror})") from None
    lines = text.splitlines()
    headers = [i for i, line in enumerate(lines) if "angle" in line.lower()]
    start = headers[-1] + 1 if headers else 0
    return [r for r in (_row(line, kind) for line in lines[start:] if line.strip()) if r is not None]


def _drop_repeat(rows, n: int, path: Path, notes) -> list[tuple[int, float]]:
    """The rows without a last one that repeats the first at +-360 deg (Projections + 1 rows), noted."""
    if len(rows) != n + 1 or n < 2:
        return rows
    a = np.degrees(np.unwrap(np.radians([r[1] for r in rows])))
    step = (a[-2] - a[0]) / (n - 1)
    if abs(abs(a[-1] - a[0]) - 360.0) <= 0.5 * abs(step):
        notes.append(f"{path.name}: row {rows[-1][0]} ({rows[-1][1]:g} deg) repeats the first view 360 deg on: "
                     "left out (a duplicate view would count twice)")
        return rows[:-1]
    return rows


def _check_steady(rows, path: Path) -> None:
    """Refuse angles that do not advance steadily (two rows swapped, a wrong row): each step within 50 % of the median."""
    if len(rows) < 3:
        return
    a = np.degrees(np.unwrap(np.radians([r[1] for r in rows])))
    d = np.diff(a)
    med = float(np.median(d))
    if med == 0:
        raise VendorFormatError(f"{path}: the angles do not advance (median step 0); fix or remove the angle file")
    bad = np.flatnonzero(np.abs(d - med) > 0.5 * abs(med))
    if bad.size:
        k = int(bad[0])
        raise VendorFormatError(f"{path}: projection {rows[k][0]} ({rows[k][1]:g} deg) to {rows[k + 1][0]} "
                                f"({rows[k + 1][1]:g} deg) steps {d[k]:.4g} deg where the angles step {med:.4g} deg "
                                "(rows swapped or wrong?); fix or remove the angle file")


def _angles_from_file(path: Path, kind: str, n: int, step, src, notes) -> tuple[list[float], str]:
    rows = _parse_angle_rows(path, kind)
    if not rows:
        raise VendorFormatError(f"{path}: no 'number angle' rows found; fix or remove the angle file")
    idx = [r[0] for r in rows]
    if len(set(idx)) != len(idx):
        dup = next(i for i in idx if idx.count(i) > 1)
        raise VendorFormatError(f"{path}: projection number {dup} appears twice; fix or remove the angle file")
    big = [r for r in rows if not abs(r[1]) <= MAX_ANGLE_DEG]
    if big:
        raise VendorFormatError(f"{path}: projection {big[0][0]} has the angle {big[0][1]:g} deg, beyond "
                                f"{MAX_ANGLE_DEG:g} deg; fix the angle file")
    rows = _drop_repeat(sorted(rows), n, path, notes)
    if len(rows) != n:
        raise VendorFormatError(f"{path}: lists {len(rows)} angles but Projections = {n} in {src}; "
                                "they must agree (fix Projections or remove the angle file)")
    _check_steady(rows, path)
    angles = np.array([a for _, a in rows], dtype=float)
    # direction: the file's angles against AngularStep (when given) or the documented default
    default_sign = 1.0 if kind == "ctdata" else -1.0
    sign, note = default_sign, ""
    if n >= 2:
        unwrapped = np.degrees(np.unwrap(np.radians(angles)))
        slope = float(np.polyfit(np.arange(n), unwrapped, 1)[0])
        if step is not None and step != 0:
            sign = 1.0 if slope * step > 0 else -1.0
            if abs(abs(slope) - abs(step)) > 0.05 * abs(step):
                raise VendorFormatError(f"{path}: the angles advance {abs(slope):.6g} deg per projection but "
                                        f"AngularStep = {step:g} in {src}; they contradict: fix one or remove the "
                                        "angle file")
            note = "direction taken from AngularStep"
        else:
            note = f"no AngularStep: {kind} default direction"
    out = (sign * angles).tolist()
    rule = f"angle_deg = {'+' if sign > 0 else '-'}(angle in {path.name}); {note}".rstrip("; ")
    return out, rule


def _find_angle_file(folders, name: str):
    for folder in folders:
        for cand in (folder / f"{name}_ctdata.txt", folder / "_ctdata.txt"):
            if cand.is_file():
                return cand, "ctdata"
        hits = sorted(folder.glob("*_ctdata.txt"))
        if len(hits) == 1:
            return hits[0], "ctdata"
        cand = folder / f"{name}.ang"
        if cand.is_file():
            return cand, "ang"
        hits = sorted(folder.glob("*.ang"))
        if len(hits) == 1:
            return hits[0], "ang"
    return None, None


# ---------------------------------------------------------------------------------------------
# images

def _find_projections(folder: Path, name: str, sep: str, n: int, src) -> tuple[list[Path], dict]:
    """The TIFFs ``<name><sep><k>.tif`` numbered 1 to n, and those numbered otherwise (number -> path)."""
    found, others = numbered_tiffs(folder, f"{name}{sep}", src)
    have = sum(1 for k in range(1, n + 1) if k in found)
    if have != n:
        other = f" (and {len(others)} other TIFF file(s), e.g. {others[0]})" if others else ""
        raise VendorFormatError(f"{src}: Projections = {n} but {have} of the TIFF files '{name}{sep}NNNN.tif' "
                                f"numbered 1 to {n} are in {folder}{other}; fix Projections, Name or InputSeparator, "
                                "or add the projections")
    return [found[k] for k in range(1, n + 1)], {k: q for k, q in found.items() if not 1 <= k <= n}


def _note_extra_tiffs(extra: dict, n: int, repeat_dropped: bool, init: float, step, notes) -> None:
    """A note for the TIFFs numbered beyond ``Projections`` (never dropped silently)."""
    if not extra:
        return
    ks = sorted(extra)
    if ks == [n + 1] and (repeat_dropped or (step is not None and abs(abs(n * step) - 360.0) <= 0.5 * abs(step))):
        notes.append(f"{extra[n + 1].name} (projection {n + 1}, one more than Projections = {n}) repeats the first "
                     "view 360 deg on: left out")
        return
    notes.append(f"{len(ks)} TIFF file(s) numbered outside 1..Projections = {n} ({extra[ks[0]].name}"
                 f"{', ...' if len(ks) > 1 else ''}) left out; fix Projections if they belong to the scan")


def scan_from_nikon(path, *, phantom=None, manifest_dir=None) -> dict:
    """A ``conecal/scan@1`` manifest dict for a Nikon / Waygate ``.xtekct`` scan.

    Parameters
    ----------
    path : str or path
        The ``.xtekct`` file. The projections ``<Name><InputSeparator><NNNN>.tif`` (numbered from 1,
        any number of digits) are looked for in ``InputFolderName`` (relative to the
        file) and else beside it.
    phantom : dict, optional
        The phantom description to put in the manifest.
    manifest_dir : str or path, optional
        Where the manifest will be written (image paths are relative to it); default the folder of
        ``path``.

    Returns
    -------
    dict
        The manifest: detector (``DetectorPixelsY/X``, ``DetectorPixelSizeY/X``, reference pixel the
        centre), one image per projection with its stage angle (from ``_ctdata.txt``, else the ``.ang``
        file, else ``InitialAngle + k AngularStep``), ``acquisition.I0`` = ``WhiteLevel``, the nominal
        geometry and a ``vendor`` block recording the keys used and the frame (``mirrored``: true).

    Raises
    ------
    VendorFormatError
        A needed key is missing, a value is not a finite (positive) number, or two sources disagree
        (angle file vs ``Projections``/``AngularStep``, TIFF size vs ``DetectorPixels``,
        ``SrcToObject`` >= ``SrcToDetector``).
    """
    p = Path(path)
    ini = read_xtekct(p)
    src = p
    _check_units(ini, src)
    n_x = integer(_req(ini, "DetectorPixelsX"), "DetectorPixelsX", src, hi=1 << 20)
    n_y = integer(_req(ini, "DetectorPixelsY"), "DetectorPixelsY", src, hi=1 << 20)
    px = _req(ini, "DetectorPixelSizeX", positive=True)
    py = _req(ini, "DetectorPixelSizeY", positive=True)
    sod = _req(ini, "SrcToObject", positive=True)
    sdd = _req(ini, "SrcToDetector", positive=True)
    if not sod < sdd:
        raise VendorFormatError(f"{src}: SrcToObject = {sod:g} mm is not less than SrcToDetector = {sdd:g} mm; "
                                "the object must lie between source and detector: fix the keys")
    det_dx = _opt(ini, "DetectorOffsetX", 0.0)
    det_dy = _opt(ini, "DetectorOffsetY", 0.0)
    keys_used = ["DetectorPixelsX", "DetectorPixelsY", "DetectorPixelSizeX", "DetectorPixelSizeY", "SrcToObject",
                 "SrcToDetector", "DetectorOffsetX", "DetectorOffsetY"]
    notes = []
    obj_x, roll, tilt = _axis_pose(ini, src, sod, sdd, n_y * py, keys_used, notes)
    n_proj = integer(_req(ini, "Projections"), "Projections", src, hi=MAX_VIEWS)
    check_views(n_proj, src, "Projections")
    step = _opt(ini, "AngularStep", None)
    init = _opt(ini, "InitialAngle", 0.0)
    check_turn(init, step or 0.0, n_proj, src, "AngularStep")
    name = _name(ini, p)
    sep = ini.get("InputSeparator", _SECTION)
    sep = "_" if sep is None else sep
    if "/" in sep or "\\" in sep:
        raise VendorFormatError(f"{src}: InputSeparator = {sep!r} holds a path separator; fix it")
    folders = _projection_folders(ini, p, notes)
    files, extra = _locate_projections(folders, name, sep, n_proj, src)
    files = [inside_folder(f, p.parent, src, "the projection") for f in files]
    shape = tiff_shape(files[0], src)
    if shape != (n_y, n_x):
        raise VendorFormatError(f"{src}: DetectorPixelsY x DetectorPixelsX = {n_y} x {n_x} but {files[0].name} is "
                                f"{' x '.join(map(str, shape))}; fix the keys (binned scan?)")
    _note_float_images(files[0], ini, notes)
    n_notes = len(notes)
    angles, rule, angle_source = _stage_angles(folders, name, n_proj, step, init, src, notes)
    _note_extra_tiffs(extra, n_proj, len(notes) > n_notes, init, step, notes)
    base, data_root = data_anchor(p.parent, manifest_dir if manifest_dir is not None else p.parent)
    shape_rc = (n_y, n_x)
    pitch = (py, px)
    ref = ((n_y - 1) / 2, (n_x - 1) / 2)
    nominal = nikon_geometry(src_to_object=sod, src_to_detector=sdd, detector_offset_mm=(det_dx, det_dy),
                             object_offset_x=obj_x, object_tilt_deg=tilt, object_roll_deg=roll, shape=shape_rc,
                             pixel_pitch_rc=pitch, reference_px=ref)
    images = [{"file": relative_path(f, base), "angle_deg": float(a), "shift_mm": 0.0} for f, a in zip(files, angles)]
    acq = _acquisition(ini)
    values = {"SrcToObject": sod, "SrcToDetector": sdd, "DetectorOffsetX": det_dx, "DetectorOffsetY": det_dy,
              "ObjectOffsetX": obj_x, "ObjectTilt": tilt, "ObjectRoll": roll, "InitialAngle": init,
              "AngularStep": step, "Projections": n_proj}
    vendor = _vendor_block(p, base, angle_source, rule, keys_used, values, notes)
    return build_manifest(shape=shape_rc, pitch_rc=pitch, reference_px=ref, images=images, phantom=phantom,
                          nominal=nominal, vendor=vendor, acquisition=acq, data_root=data_root)


def _name(ini, p: Path) -> str:
    """The projections' base name (``Name``, default the file's stem); a name that holds a path is refused."""
    name = ini.get("Name", _SECTION) or p.stem
    if "/" in name or "\\" in name or name in (".", "..") or "\x00" in name:
        raise VendorFormatError(f"{p}: Name = {name!r} holds a path; Name is the projections' file name before "
                                "'_NNNN.tif' (the images must lie beside the file or in InputFolderName)")
    return name


def _note_float_images(first: Path, ini, notes) -> None:
    """A note when the projections are floating point: already normalised, so WhiteLevel may not be their I0."""
    import tifffile

    with tifffile.TiffFile(first) as tf:
        kind = np.dtype(tf.pages[0].dtype).kind if tf.pages[0].dtype is not None else ""
    if kind == "f":
        notes.append(f"{first.name} holds floating-point values: projections processed after the scan (flat-field "
                     "corrected?); acquisition.I0 is WhiteLevel as the file says, check it against the images")


def _axis_pose(ini, src, sod, sdd, height_mm, keys_used, notes):
    """The axis offset ``ObjectOffsetX``, roll and tilt, derived from the centres of rotation when not given.

    ``height_mm`` is the detector height (DetectorPixelsY DetectorPixelSizeY); appends to
    ``keys_used`` and ``notes``.
    """
    cor_top = _opt(ini, "CentreOfRotationTop", None)
    cor_bot = _opt(ini, "CentreOfRotationBottom", None)
    obj_x = _opt(ini, "ObjectOffsetX", None)
    roll = _opt(ini, "ObjectRoll", None)
    tilt = _opt(ini, "ObjectTilt", 0.0)
    if obj_x is None:
        t, b = cor_top or 0.0, cor_bot or 0.0
        obj_x = 0.5 * (t + b) * sod / sdd
        keys_used += ["CentreOfRotationTop", "CentreOfRotationBottom"]
        notes.append("no ObjectOffsetX: the axis offset is the mean of CentreOfRotationTop/Bottom (mm at the "
                     "detector) scaled by SrcToObject/SrcToDetector")
    else:
        keys_used.append("ObjectOffsetX")
    if roll is None:
        t, b = cor_top or 0.0, cor_bot or 0.0
        roll = -math.degrees(math.atan2(t - b, height_mm))
        if "CentreOfRotationTop" not in keys_used:
            keys_used += ["CentreOfRotationTop", "CentreOfRotationBottom"]
        notes.append("no ObjectRoll: the roll is -atan((CentreOfRotationTop - CentreOfRotationBottom) / "
                     "(DetectorPixelsY DetectorPixelSizeY))")
    else:
        keys_used.append("ObjectRoll")
    keys_used.append("ObjectTilt")
    if abs(tilt) >= 45 or abs(roll) >= 45:
        raise VendorFormatError(f"{src}: ObjectTilt = {tilt:g} / ObjectRoll = {roll:g} deg: conecal supports "
                                "axis tilts below 45 deg; check the keys")
    return obj_x, roll, tilt


def _projection_folders(ini, p: Path, notes) -> list[Path]:
    """The folders to look for the projections in: ``InputFolderName`` (if it is one), then beside the file.

    ``InputFolderName`` must lie inside the file's folder (``..`` or a symlink out of it is refused).
    """
    folders = [p.parent]
    in_folder = ini.get("InputFolderName", _SECTION)
    if in_folder:
        cand = p.parent / in_folder.replace("\\", "/")
        if cand.is_dir():
            folders.insert(0, inside_folder(cand, p.parent, p, "InputFolderName"))
        else:
            notes.append(f"InputFolderName {in_folder!r} is not a folder here: images looked for beside the file")
    return folders


def _locate_projections(folders, name, sep, n_proj, src):
    """The projection files from the first folder that holds them all (else the last folder's error), and the
    TIFFs of that folder numbered outside 1..n_proj."""
    last_err = None
    for folder in folders:
        try:
            return _find_projections(folder, name, sep, n_proj, src)
        except VendorFormatError as exc:
            last_err = exc
    raise last_err


def _stage_angles(folders, name, n_proj, step, init, src, notes):
    """The stage angles, their rule and the angle file (None: from InitialAngle and AngularStep); appends to notes."""
    angle_file, kind = _find_angle_file(folders, name)
    if angle_file is not None:
        inside_folder(angle_file, src.parent, src, "the angle file")
        angles, rule = _angles_from_file(angle_file, kind, n_proj, step, src, notes)
        angle_source = angle_file
    else:
        if step is None:
            raise VendorFormatError(f"{src}: key AngularStep is missing and no _ctdata.txt or .ang file is beside "
                                    "it; add AngularStep (degrees per projection)")
        angles = [init + k * step for k in range(n_proj)]
        rule = "angle_deg = InitialAngle + k AngularStep (k = 0, 1, ...)"
        angle_source = None
    return angles, rule, angle_source


def _acquisition(ini) -> dict:
    """The manifest's ``acquisition`` block: ``I0`` = ``WhiteLevel`` when given."""
    acq = {}
    wl = _opt(ini, "WhiteLevel", None, positive=True)
    if wl is not None:
        acq["I0"] = wl
    return acq


def _vendor_block(p: Path, base: Path, angle_source, rule, keys_used, values, notes) -> dict:
    """The manifest's ``vendor`` block: the file, the frame, the angle rule and the keys and values used."""
    return {"kind": "nikon", "file": relative_path(p, base), "mirrored": True,
            "angle_source": relative_path(angle_source, base) if angle_source is not None else "InitialAngle/AngularStep",
            "angle_rule": rule,
            "frame": "conecal works in the mirror image (X -> -X) of Nikon's frame, in which the images as "
                     "stored are the view from the source; see docs/vendors.md",
            "keys_used": keys_used,
            "values": values,
            "notes": notes}


def _check_units(ini, src) -> None:
    """Refuse a file whose ``Units`` are not mm."""
    units = ini.get("Units", _SECTION)
    if units is not None and units.strip().lower() not in ("", "mm", "millimetre", "millimeter", "millimetres",
                                                            "millimeters"):
        raise VendorFormatError(f"{src}: Units = {units!r}; conecal reads xtekct geometry in mm only")


register_reader(VendorReader("Nikon / Waygate", scan_from_nikon, (".xtekct",), lambda head: b"[xtekct]" in head))
