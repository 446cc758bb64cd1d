"""Geometry out, for Nikon / Waygate software: a copy of an ``.xtekct`` file with calibrated values.

The seven parameters of a conecal geometry map one to one onto seven xtekct keys
(:func:`conecal.io.vendors.nikon.nikon_keys_from_geometry`): ``SrcToObject``, ``SrcToDetector``,
``DetectorOffsetX``, ``DetectorOffsetY``, ``ObjectOffsetX``, ``ObjectTilt`` and ``ObjectRoll``; the
detector tilt beta and rotation gamma become the axis tilt and roll, which is the same relative
pose of source, detector and axis. Older files carry the axis as ``CentreOfRotationTop`` /
``CentreOfRotationBottom`` (mm at the detector) instead of ``ObjectOffsetX`` / ``ObjectRoll``; those
are written when present. What a template has no key for is reported with its cost.

Cost of a parameter the file cannot hold (in pixels at the detector edge)
------------------------------------------------------------------------
Let g be the calibrated geometry and h the geometry a reader of the written file gets (the same
but with the missing parameter at its default, 0). The points of the field's edge are the points
p_k of the plane x = 0 through the rotation axis (Oxyz of g) that g projects onto the detector's
four corners and four edge midpoints. Each is put at the same physical place at stage angle 0 in
both scanners, with the source and the detector's axes as the common frame (``w = B_g^T (p - F_g)``,
``p_h = F_h + B_h w``, B the columns xi, u, v); each scanner turns it about its own axis,
``Rz(theta)``, theta = 0, 10, ..., 350 deg, and projects it onto the same pixel grid (``col = c_ref
+ s / pitch_col``, ``row = r_ref - t / pitch_row``, ``(s, t)`` the ray's hit point along u, v). The
cost is ``max_{k, theta} |px_g - px_h|``. An axis displaced by d costs about ``2 d M / pitch`` (M the
magnification, half a turn from angle 0); at SrcToObject 200 mm, SrcToDetector 1000 mm and 2000
pixels of 0.2 mm, a 1 deg ObjectTilt costs 28 px and a 1 deg ObjectRoll 51 px (tests/test_vendors.py).
"""

from __future__ import annotations

import math
from pathlib import Path

from conecal.io.safe import write_bytes_atomic
from conecal.io.vendors.common import VendorFormatError, number
from conecal.io.vendors.frames import check_geometry, edge_displacement_px
from conecal.io.vendors.ini import IniFile
from conecal.io.vendors.nikon import nikon_geometry, nikon_keys_from_geometry, read_xtekct

__all__ = ["export_nikon"]

_GEOMETRY_KEYS = ("SrcToObject", "SrcToDetector", "DetectorOffsetX", "DetectorOffsetY", "ObjectOffsetX",
                  "ObjectTilt", "ObjectRoll")
_MEANING = {"DetectorOffsetX": "principal point Pu (detector offset X)",
            "DetectorOffsetY": "principal point Pv (detector offset Y)",
            "ObjectOffsetX": "rotation axis offset (source Fy)",
            "ObjectTilt": "detector tilt beta (axis tilt about X)",
            "ObjectRoll": "detector rotation gamma (axis roll about the beam)"}


def _fmt(x: float) -> str:
    s = f"{x:.12g}"
    return "0" if s in ("-0", "0") else s


def _template_detector(ini: IniFile):
    src = ini.path
    def req(key, **kw):
        v = ini.get(key, "xtekct")
        if v is None or v == "":
            raise VendorFormatError(f"{src}: the template lacks {key}; use the .xtekct file of the calibration scan")
        return number(v, key, src, **kw)
    n_x = int(req("DetectorPixelsX", positive=True))
    n_y = int(req("DetectorPixelsY", positive=True))
    return (n_y, n_x), (req("DetectorPixelSizeY", positive=True), req("DetectorPixelSizeX", positive=True))


def _read_back(values: dict, present: set, shape, pitch, reference_px) -> dict:
    """The geometry a reader of the written file gets (same rules as ``scan_from_nikon``)."""
    sod, sdd = values["SrcToObject"], values["SrcToDetector"]
    H = shape[0] * pitch[0]
    top, bot = values.get("CentreOfRotationTop", 0.0), values.get("CentreOfRotationBottom", 0.0)
    obj_x = values["ObjectOffsetX"] if "ObjectOffsetX" in present else 0.5 * (top + bot) * sod / sdd
    roll = values["ObjectRoll"] if "ObjectRoll" in present else -math.degrees(math.atan2(top - bot, H))
    return nikon_geometry(src_to_object=sod, src_to_detector=sdd,
                          detector_offset_mm=(values["DetectorOffsetX"] if "DetectorOffsetX" in present else 0.0,
                                              values["DetectorOffsetY"] if "DetectorOffsetY" in present else 0.0),
                          object_offset_x=obj_x,
                          object_tilt_deg=values["ObjectTilt"] if "ObjectTilt" in present else 0.0,
                          object_roll_deg=roll, shape=shape, pixel_pitch_rc=pitch, reference_px=reference_px,
                          method="read back from the written .xtekct")


def export_nikon(geometry: dict, template, out_path=None, *, reference_px=None, add_missing_keys: bool = False) -> dict:
    """Write a copy of an ``.xtekct`` template holding a calibrated geometry; report what it cannot hold.

    Parameters
    ----------
    geometry : dict
        A ``conecal/geometry@1`` dict calibrated from the Nikon images as stored (a manifest made by
        :func:`conecal.io.vendors.scan_from_nikon`; conecal's mirror world, undone here).
    template : str or path
        The scan's ``.xtekct`` file; every line is copied, only the geometry keys' values change.
    out_path : str or path, optional
        Where to write the copy (atomically); None: compute the report only.
    reference_px : (float, float), optional
        The pixel (row, col) of ``geometry``'s ``detector_ref_mm``: the manifest's
        ``detector.reference_px``; default the centre of the template's detector.
    add_missing_keys : bool
        Append the geometry keys the template lacks to its ``[XTekCT]`` section (the reading software
        must know them) instead of reporting them as not held.

    Returns
    -------
    dict
        ``written`` (key -> value), ``added`` (keys appended), ``not_held`` (a list of
        ``{"key", "parameter", "value", "cost_px"}``: the parameters the file cannot hold, each with
        the largest pixel displacement at the detector edge over a full turn when it alone is
        dropped), ``cost_px`` (the same for the file as written against ``geometry``; ~1e-9 when
        everything is held) and ``out`` (the path written, or None).

    Raises
    ------
    VendorFormatError
        The template is not an .xtekct file or lacks the detector or distance keys.
    ValueError
        The geometry is not a valid ``conecal/geometry@1`` dict.
    """
    check_geometry(geometry, "geometry")
    ini = read_xtekct(template)
    shape, pitch = _template_detector(ini)
    if reference_px is None:
        reference_px = ((shape[0] - 1) / 2, (shape[1] - 1) / 2)
    reference_px = (float(reference_px[0]), float(reference_px[1]))
    keys = _nikon_keys(geometry, shape, pitch, reference_px)
    have = _template_keys(ini)
    cor_pair = "CentreOfRotationTop" in have and "CentreOfRotationBottom" in have
    values = _values_with_cor(keys, shape, pitch)
    present, added = _present_keys(have, add_missing_keys)
    not_held = _not_held_keys(present, cor_pair)
    cost, report_missing = _costs(geometry, values, present, not_held, cor_pair, shape, pitch, reference_px)
    written = {k: values[k] for k in _GEOMETRY_KEYS if k in present}
    if cor_pair:
        written["CentreOfRotationTop"] = values["CentreOfRotationTop"]
        written["CentreOfRotationBottom"] = values["CentreOfRotationBottom"]
    out = None
    if out_path is not None:
        out = Path(out_path)
        _write_copy(template, out, written, added)
    return {"written": written, "added": added, "not_held": report_missing, "cost_px": cost,
            "out": str(out) if out is not None else None,
            "note": "values in Nikon's own frame (conecal's mirror undone); see docs/vendors.md"}


def _nikon_keys(geometry: dict, shape, pitch, reference_px) -> dict:
    """The seven xtekct key values of ``geometry``; raises if it is not a Nikon geometry."""
    keys = nikon_keys_from_geometry(geometry, shape=shape, pixel_pitch_rc=pitch, reference_px=reference_px)
    if not 0 < keys["SrcToObject"] < keys["SrcToDetector"]:
        raise ValueError(f"the geometry puts the axis at {keys['SrcToObject']:g} mm from the source and the detector "
                         f"at {keys['SrcToDetector']:g} mm: not a Nikon geometry")
    return keys


def _template_keys(ini: IniFile) -> set:
    """The geometry keys (and CoR pair) the template has; raises if it lacks the distances."""
    have = {k for k in _GEOMETRY_KEYS + ("CentreOfRotationTop", "CentreOfRotationBottom")
            if ini.get(k, "xtekct") is not None}
    for k in ("SrcToObject", "SrcToDetector"):
        if k not in have:
            raise VendorFormatError(f"{ini.path}: the template lacks {k}; use the .xtekct file of the calibration scan")
    return have


def _values_with_cor(keys: dict, shape, pitch) -> dict:
    """The key values plus the CentreOfRotationTop / Bottom pair equivalent to the axis offset and roll."""
    H = shape[0] * pitch[0]
    values = dict(keys)
    mean_det = keys["ObjectOffsetX"] * keys["SrcToDetector"] / keys["SrcToObject"]
    half = 0.5 * math.tan(math.radians(keys["ObjectRoll"])) * H
    values["CentreOfRotationTop"] = mean_det - half
    values["CentreOfRotationBottom"] = mean_det + half
    return values


def _present_keys(have: set, add_missing_keys: bool):
    """The keys the written file will hold, and those appended to it (in ``_GEOMETRY_KEYS`` order)."""
    present = set(have)
    added = []
    if add_missing_keys:
        for k in _GEOMETRY_KEYS:
            if k not in present:
                present.add(k)
                added.append(k)
    return present, added


def _not_held_keys(present: set, cor_pair: bool) -> list:
    """The geometry keys the file cannot hold, neither by their own key nor through the CoR pair."""
    # what the file holds: the axis offset and roll through the CoR pair when their own keys are absent
    held_by_cor = set()
    if cor_pair:
        for k in ("ObjectOffsetX", "ObjectRoll"):
            if k not in present:
                held_by_cor.add(k)
    return [k for k in _GEOMETRY_KEYS if k not in present and k not in held_by_cor]


def _costs(geometry: dict, values: dict, present: set, not_held: list, cor_pair: bool, shape, pitch,
           reference_px):
    """The edge cost of the file as written, and the report of each missing parameter alone."""
    rb_present = set(present) | ({"CentreOfRotationTop", "CentreOfRotationBottom"} if cor_pair else set())
    rb_values = dict(values)
    if not cor_pair:
        rb_values["CentreOfRotationTop"] = rb_values["CentreOfRotationBottom"] = 0.0
    held = _read_back(rb_values, rb_present, shape, pitch, reference_px)
    cost = edge_displacement_px(geometry, held, shape, reference_px, pitch)
    report_missing = []
    for k in not_held:
        only = set(_GEOMETRY_KEYS) - {k}
        g1 = _read_back(rb_values, only, shape, pitch, reference_px)
        report_missing.append({"key": k, "parameter": _MEANING.get(k, k), "value": values[k],
                               "cost_px": edge_displacement_px(geometry, g1, shape, reference_px, pitch)})
    return cost, report_missing


def _same_value(text: str, value: float) -> bool:
    """Whether a template's value already says ``value`` (then its bytes are kept as they are)."""
    try:
        old = float(text.strip())
    except ValueError:
        return False
    return math.isfinite(old) and abs(old - value) <= 1e-12 * max(1.0, abs(value))


def _write_copy(template, out: Path, written: dict, added: list) -> None:
    """Write (atomically) the template with the ``written`` values, the ``added`` keys appended to [XTekCT].

    Byte for byte: every byte of a line that is not a geometry key's changed value is copied (the encoding,
    e.g. Latin-1 names, the line ends, CRLF or LF, and a value the geometry does not change stay as they are).
    """
    lines = Path(template).read_bytes().splitlines(keepends=True)
    newline = next((ln[len(ln.rstrip(b"\r\n")):] for ln in lines if ln.endswith(b"\n")), b"\r\n")
    section = ""
    insert_at = None
    norm = {IniFile.norm(k): k for k in written}
    for i, line in enumerate(lines):
        body = line.rstrip(b"\r\n")
        s = body.decode("latin-1").strip()
        if s.startswith("[") and s.endswith("]"):
            if section == "xtekct" and insert_at is None:
                insert_at = i
            section = s[1:-1].strip().lower()
            continue
        if section != "xtekct" or "=" not in s:
            continue
        k = norm.get(IniFile.norm(s.split("=", 1)[0]))
        if k is not None and not _same_value(s.split("=", 1)[1], written[k]):
            key_part = body.split(b"=", 1)[0]
            lines[i] = key_part + b"=" + _fmt(written[k]).encode("ascii") + line[len(body):]
    if section == "xtekct" and insert_at is None:
        insert_at = len(lines)
    if added:
        while insert_at > 0 and not lines[insert_at - 1].strip():
            insert_at -= 1
        if insert_at > 0 and not lines[insert_at - 1].endswith(b"\n"):
            lines[insert_at - 1] += newline
        lines[insert_at:insert_at] = [f"{k}={_fmt(written[k])}".encode("ascii") + newline for k in added]
    write_bytes_atomic(out, b"".join(lines))
