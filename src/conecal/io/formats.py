"""The file formats ``conecal/measurements@1`` and ``conecal/geometry@1`` (see docs/formats.md).

Readers validate everything and raise :class:`~conecal.errors.FormatError` with a message that
names the file, the problem and the fix. Writers refuse non-finite numbers and write
atomically: a file on disk is always complete.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from conecal.errors import ConecalError, FormatError
from conecal.io.jsonfile import check_format, read_json, write_json_atomic
from conecal.model.values import MAX_ABS_MM, number
from conecal.io.text import MAX_ANGLE_DEG, MAX_VIEWS
from conecal.measurements import MEASUREMENTS_FORMAT, Measurements, View
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import phantom_from_spec

__all__ = [
    "MEASUREMENTS_FORMAT",
    "GEOMETRY_FORMAT",
    "parse_phantom",
    "read_json",
    "write_json_atomic",
    "load_measurements",
    "save_measurements",
    "geometry_to_dict",
    "geometry_from_dict",
    "load_geometry",
    "save_geometry",
]

GEOMETRY_FORMAT = "conecal/geometry@1"


def parse_phantom(spec, src: str = "phantom", views=None):
    """Build a phantom object from its JSON description (measurements@1 and scan@1).

    :func:`conecal.model.phantoms.phantom_from_spec`, any registered kind.

    Parameters
    ----------
    spec : dict
        The ``phantom`` object.
    src : str
        The file, for messages.
    views : list, optional
        The measurements' raw ``views``: a ``points`` phantom with ``"coordinates": "unknown"``
        and no ``points_mm`` takes its labels from their markers.

    Raises
    ------
    FormatError
        One line naming the problem and the fix.
    """
    seen = {}
    for v in views if isinstance(views, list) else ():
        if isinstance(v, dict) and isinstance(v.get("markers"), dict):
            seen.update(dict.fromkeys(v["markers"]))
    return phantom_from_spec(spec, src, tuple(seen))


def measurements_from_dict(obj: dict, src: str = "measurements") -> Measurements:
    """Validate and convert a ``conecal/measurements@1`` object.

    Raises
    ------
    FormatError
        For anything that does not follow docs/formats.md, including values out of range.
    """
    try:
        return _measurements_from_dict(obj, src)
    except FormatError:
        raise
    except ConecalError as exc:
        raise FormatError(f"{src}: {exc}") from None


def _measurements_from_dict(obj: dict, src: str) -> Measurements:
    check_format(obj, MEASUREMENTS_FORMAT, src)
    phantom = parse_phantom(obj.get("phantom"), src, views=obj.get("views"))
    views_in = obj.get("views")
    if not isinstance(views_in, list) or not views_in:
        raise FormatError(f"{src}: no views; 'views' must be a non-empty list of {{angle_deg, markers}} objects")
    if len(views_in) > MAX_VIEWS:
        raise FormatError(f"{src}: {len(views_in)} views; at most {MAX_VIEWS} are read")
    labels = set(phantom.labels)
    views = []
    for i, v in enumerate(views_in):
        where = f"{src}: view {i}"
        if not isinstance(v, dict):
            raise FormatError(f"{where} must be an object with 'angle_deg' and 'markers'")
        if "angle_deg" not in v:
            raise FormatError(f"{where} has no 'angle_deg'; give the stage angle in degrees")
        angle = number(v["angle_deg"], "angle_deg", where, lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG)
        shift = number(v.get("shift_mm", 0.0), "shift_mm", where, lo=-MAX_ABS_MM, hi=MAX_ABS_MM)
        markers = v.get("markers")
        if not isinstance(markers, dict) or not markers:
            raise FormatError(f"{where} has no 'markers'; give {{label: [u_mm, v_mm]}} for {sorted(labels)}")
        unknown = sorted(set(markers) - labels)
        if unknown:
            raise FormatError(
                f"{where}: unknown marker label(s) {unknown} for a {phantom.kind} phantom; allowed: {sorted(labels)}"
            )
        missing = sorted(labels - set(markers))
        if missing and phantom.labelling != "tracks":  # markers followed over the views may be missed in some
            raise FormatError(f"{where}: missing marker(s) {missing}; every view needs all of {sorted(labels)}")
        mk = {}
        for lab, uv in markers.items():
            if not isinstance(uv, list) or len(uv) != 2:
                raise FormatError(f"{where}: marker {lab!r} must be [u_mm, v_mm], got {json.dumps(uv)}")
            if any(x is None for x in uv):
                raise FormatError(f"{where}: marker {lab!r} has a null coordinate; remove the view or measure the marker")
            mk[lab] = np.array([number(x, f"marker {lab!r}", where, lo=-MAX_ABS_MM, hi=MAX_ABS_MM) for x in uv])
        extra = {k: val for k, val in v.items() if k not in ("angle_deg", "shift_mm", "markers")}
        views.append(View(angle_deg=angle, shift_mm=shift, markers=mk, extra=extra))
    extra = {k: val for k, val in obj.items() if k not in ("format", "phantom", "views")}
    return Measurements(phantom=phantom, views=tuple(views), extra=extra)


def load_measurements(path) -> Measurements:
    """Read and validate a ``conecal/measurements@1`` file."""
    return measurements_from_dict(read_json(path, "measurements file"), str(path))


def save_measurements(path, meas: Measurements) -> Path:
    return write_json_atomic(path, meas.to_dict())


def geometry_to_dict(geometry: ScannerGeometry) -> dict:
    """The required keys of ``conecal/geometry@1`` for a scanner geometry."""
    F = geometry.source
    return {
        "format": GEOMETRY_FORMAT,
        "beta_deg": geometry.beta_deg,
        "gamma_deg": geometry.gamma_deg,
        "source_mm": [float(F[0]), float(F[1]), 0.0],
        "detector_ref_mm": [float(x) for x in geometry.detector_ref],
        "sdd_mm": geometry.D_mm,
        "principal_point_mm": [geometry.Pu_mm, geometry.Pv_mm],
    }


def geometry_from_dict(obj: dict, src: str = "geometry") -> ScannerGeometry:
    """Read the scanner geometry from a ``conecal/geometry@1`` object.

    The geometry is built from beta, gamma, the source and the detector reference point; the
    redundant keys ``sdd_mm`` and ``principal_point_mm`` must agree with them (to 1e-6 mm).
    """
    try:
        return _geometry_from_dict(obj, src)
    except FormatError:
        raise
    except ConecalError as exc:
        raise FormatError(f"{src}: {exc}") from None


def _geometry_from_dict(obj: dict, src: str) -> ScannerGeometry:
    check_format(obj, GEOMETRY_FORMAT, src)
    try:
        beta = number(obj["beta_deg"], "beta_deg", src)
        gamma = number(obj["gamma_deg"], "gamma_deg", src)
        F = obj["source_mm"]
        R = obj["detector_ref_mm"]
    except KeyError as exc:
        raise FormatError(f"{src}: missing key {exc.args[0]!r}; a geometry needs beta_deg, gamma_deg, source_mm, detector_ref_mm") from None
    if not isinstance(F, list) or len(F) not in (2, 3):
        raise FormatError(f"{src}: source_mm must be [Fx, Fy, 0]")
    if not isinstance(R, list) or len(R) != 3:
        raise FormatError(f"{src}: detector_ref_mm must be [Rx, Ry, Rz]")
    F = [number(x, "source_mm", src, lo=-MAX_ABS_MM, hi=MAX_ABS_MM) for x in F]
    R = [number(x, "detector_ref_mm", src, lo=-MAX_ABS_MM, hi=MAX_ABS_MM) for x in R]
    if len(F) == 3 and abs(F[2]) > 1e-9:
        raise FormatError(f"{src}: source_mm[2] = {F[2]:g}; in the scanner frame the source lies in the central plane (z = 0)")
    try:
        g = ScannerGeometry.from_deg(beta_deg=beta, gamma_deg=gamma, source_mm=F[:2], detector_ref_mm=R)
    except ConecalError as exc:
        raise FormatError(f"{src}: {exc}") from None
    if "sdd_mm" in obj and abs(number(obj["sdd_mm"], "sdd_mm", src) - g.D_mm) > 1e-6:
        raise FormatError(f"{src}: sdd_mm = {obj['sdd_mm']} contradicts the source and detector (D = {g.D_mm:.6f} mm)")
    if "principal_point_mm" in obj:
        P = obj["principal_point_mm"]
        if not isinstance(P, list) or len(P) != 2:
            raise FormatError(f"{src}: principal_point_mm must be [Pu, Pv]")
        P = [number(x, "principal_point_mm", src) for x in P]
        if max(abs(P[0] - g.Pu_mm), abs(P[1] - g.Pv_mm)) > 1e-6:
            raise FormatError(f"{src}: principal_point_mm = {P} contradicts the source and detector (Pu, Pv = "
                              f"{g.Pu_mm:.6f}, {g.Pv_mm:.6f} mm); correct it or leave it out")
    return g


def load_geometry(path) -> tuple[ScannerGeometry, dict]:
    """Read a ``conecal/geometry@1`` file; returns the geometry and the whole JSON object."""
    obj = read_json(path, "geometry file")
    return geometry_from_dict(obj, str(path)), obj


def save_geometry(path, geometry: ScannerGeometry, extra: dict | None = None) -> Path:
    d = geometry_to_dict(geometry)
    if extra:
        for k, v in extra.items():
            if k not in d:
                d[k] = v
    return write_json_atomic(path, d)
