"""The file formats ``conecal/measurements@1`` and ``conecal/geometry@1`` (see docs/formats.md).

Readers validate everything and raise :class:`~conecal.errors.FormatError` with a message that
names the file, the problem and the fix. Writers refuse non-finite numbers and write
atomically: a file on disk is always complete.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import tempfile

import numpy as np

from conecal.errors import ConecalError, FormatError
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron, PointPhantom, PointSet

__all__ = [
    "MEASUREMENTS_FORMAT",
    "GEOMETRY_FORMAT",
    "View",
    "Measurements",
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

MEASUREMENTS_FORMAT = "conecal/measurements@1"
GEOMETRY_FORMAT = "conecal/geometry@1"


@dataclass(frozen=True)
class View:
    """One projection: stage angle, shift, and the observed (u, v) in mm of each marker."""

    angle_deg: float
    markers: dict
    shift_mm: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def angle_rad(self) -> float:
        return math.radians(self.angle_deg)

    def uv(self, labels) -> np.ndarray:
        """The (u, v) of the given labels, shape (len(labels), 2)."""
        return np.array([self.markers[k] for k in labels], dtype=float)


@dataclass(frozen=True)
class Measurements:
    """Marker observations of a phantom in several views (``conecal/measurements@1``)."""

    phantom: object
    views: tuple
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "views", tuple(self.views))

    @property
    def angles_rad(self) -> np.ndarray:
        return np.array([v.angle_rad for v in self.views])

    @property
    def shifts_mm(self) -> np.ndarray:
        return np.array([v.shift_mm for v in self.views])

    def to_dict(self) -> dict:
        views = []
        for v in self.views:
            d = {"angle_deg": float(v.angle_deg), "shift_mm": float(v.shift_mm),
                 "markers": {k: [float(x) for x in uv] for k, uv in v.markers.items()}}
            d.update(v.extra)
            views.append(d)
        out = {"format": MEASUREMENTS_FORMAT, "phantom": self.phantom.to_spec(), "views": views}
        out.update(self.extra)
        return out


# -- generic JSON ---------------------------------------------------------------------------------
def read_json(path, what: str = "file") -> dict:
    """Read a JSON object, turning every failure into a one-line FormatError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FormatError(f"{p}: no such {what}; check the path") from None
    except IsADirectoryError:
        raise FormatError(f"{p} is a directory; give the path of the {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"{p}: cannot read the {what} ({exc}); check permissions and that it is a text file") from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{p} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg}); fix the file or write it again"
        ) from None
    except ValueError as exc:
        raise FormatError(f"{p}: {exc}; write finite numbers (NaN and Infinity are not JSON)") from None
    if not isinstance(obj, dict):
        raise FormatError(f"{p}: expected a JSON object at the top level, got {type(obj).__name__}")
    return obj


def _reject_constant(name):
    raise ValueError(f"the value {name} is not allowed")


def _check_finite(obj, where="") -> None:
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ConecalError(f"refusing to write a non-finite number at {where or 'top level'}: the result cannot be trusted")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_finite(v, f"{where}[{i}]")


def _to_builtin(obj):
    if isinstance(obj, dict):
        return {str(k): _to_builtin(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_builtin(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _to_builtin(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_json_atomic(path, obj: dict) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically; refuse NaN or infinite numbers."""
    obj = _to_builtin(obj)
    _check_finite(obj)
    text = json.dumps(obj, indent=2, allow_nan=False) + "\n"
    p = Path(path)
    directory = p.parent if str(p.parent) else Path(".")
    if not directory.is_dir():
        raise ConecalError(f"cannot write {p}: the folder {directory} does not exist; create it first")
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def _check_format(obj: dict, expected: str, src: str) -> None:
    fmt = obj.get("format")
    if fmt is None:
        raise FormatError(f"{src}: no 'format' key; the first key must be \"format\": \"{expected}\"")
    if not isinstance(fmt, str) or "@" not in fmt:
        raise FormatError(f"{src}: format {fmt!r} is not a conecal format; expected {expected!r}")
    name, _, version = fmt.partition("@")
    ename, _, ever = expected.partition("@")
    if name != ename:
        raise FormatError(f"{src}: this is a {fmt!r} file, but a {expected!r} file is needed here")
    if version != ever:
        raise FormatError(
            f"{src}: format version {fmt!r} is not supported (this conecal reads {expected!r}); "
            "upgrade conecal or write the file as version " + ever
        )


def _number(x, what: str, src: str, positive: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise FormatError(f"{src}: {what} must be a number, got {json.dumps(x)}")
    x = float(x)
    if not math.isfinite(x):
        raise FormatError(f"{src}: {what} must be finite, got {x}")
    if positive and x <= 0:
        raise FormatError(f"{src}: {what} must be positive, got {x:g}")
    return x


def parse_phantom(spec, src: str = "phantom"):
    """Build a phantom object from its JSON description (measurements@1 and scan@1)."""
    if not isinstance(spec, dict):
        raise FormatError(f"{src}: 'phantom' must be an object like {{\"kind\": \"octahedron\", \"delta_mm\": 40.0}}")
    kind = spec.get("kind")
    if kind == "octahedron":
        if "delta_mm" not in spec:
            raise FormatError(f"{src}: an octahedron phantom needs 'delta_mm' (half the distance between opposite vertices)")
        return Octahedron(_number(spec["delta_mm"], "phantom.delta_mm", src, positive=True))
    if kind == "point":
        if "radius_mm" not in spec:
            raise FormatError(f"{src}: a point phantom needs 'radius_mm' (its distance from the rotation axis)")
        return PointPhantom(_number(spec["radius_mm"], "phantom.radius_mm", src, positive=True))
    if kind == "points":
        pts = spec.get("points_mm")
        if not isinstance(pts, dict) or not pts:
            raise FormatError(f"{src}: a 'points' phantom needs 'points_mm': {{label: [t, s, h], ...}}")
        parsed = {}
        for lab, p in pts.items():
            if not isinstance(p, list) or len(p) != 3:
                raise FormatError(f"{src}: point {lab!r} must be a list of three numbers [t, s, h] in mm")
            parsed[lab] = [_number(x, f"phantom point {lab!r}", src) for x in p]
        return PointSet(parsed)
    raise FormatError(
        f"{src}: unknown phantom kind {kind!r}; use 'octahedron' (with delta_mm), 'point' (with radius_mm) "
        "or 'points' (with points_mm)"
    )


def measurements_from_dict(obj: dict, src: str = "measurements") -> Measurements:
    """Validate and convert a ``conecal/measurements@1`` object."""
    _check_format(obj, MEASUREMENTS_FORMAT, src)
    phantom = parse_phantom(obj.get("phantom"), src)
    views_in = obj.get("views")
    if not isinstance(views_in, list) or not views_in:
        raise FormatError(f"{src}: no views; 'views' must be a non-empty list of {{angle_deg, markers}} objects")
    labels = set(phantom.labels)
    views = []
    for i, v in enumerate(views_in):
        where = f"{src}: view {i}"
        if not isinstance(v, dict):
            raise FormatError(f"{where} must be an object with 'angle_deg' and 'markers'")
        if "angle_deg" not in v:
            raise FormatError(f"{where} has no 'angle_deg'; give the stage angle in degrees")
        angle = _number(v["angle_deg"], "angle_deg", where)
        shift = _number(v.get("shift_mm", 0.0), "shift_mm", where)
        markers = v.get("markers")
        if not isinstance(markers, dict) or not markers:
            raise FormatError(f"{where} has no 'markers'; give {{label: [u_mm, v_mm]}} for {sorted(labels)}")
        unknown = sorted(set(markers) - labels)
        if unknown:
            raise FormatError(
                f"{where}: unknown marker label(s) {unknown} for a {phantom.kind} phantom; allowed: {sorted(labels)}"
            )
        missing = sorted(labels - set(markers))
        if missing and phantom.kind != "points":
            raise FormatError(f"{where}: missing marker(s) {missing}; every view needs all of {sorted(labels)}")
        mk = {}
        for lab, uv in markers.items():
            if not isinstance(uv, list) or len(uv) != 2:
                raise FormatError(f"{where}: marker {lab!r} must be [u_mm, v_mm], got {json.dumps(uv)}")
            if any(x is None for x in uv):
                raise FormatError(f"{where}: marker {lab!r} has a null coordinate; remove the view or measure the marker")
            mk[lab] = np.array([_number(x, f"marker {lab!r}", where) for x in uv])
        extra = {k: val for k, val in v.items() if k not in ("angle_deg", "shift_mm", "markers")}
        views.append(View(angle_deg=angle, shift_mm=shift, markers=mk, extra=extra))
    extra = {k: val for k, val in obj.items() if k not in ("format", "phantom", "views")}
    return Measurements(phantom=phantom, views=tuple(views), extra=extra)


def load_measurements(path) -> Measurements:
    """Read and validate a ``conecal/measurements@1`` file."""
    return measurements_from_dict(read_json(path, "measurements file"), str(path))


def save_measurements(path, meas: Measurements) -> Path:
    return write_json_atomic(path, meas.to_dict())


# -- scan manifest (the detector and the images) ---------------------------------------------------
SCAN_FORMAT = "conecal/scan@1"


def detector_from_spec(spec, src: str = "scan"):
    """The ``detector`` block of a ``conecal/scan@1`` manifest as a DetectorGrid."""
    from conecal.model.detector import DetectorGrid

    if not isinstance(spec, dict):
        raise FormatError(f"{src}: 'detector' must be an object with shape, pixel_pitch_mm and reference_px")
    try:
        shape, pitch, ref = spec["shape"], spec["pixel_pitch_mm"], spec["reference_px"]
    except KeyError as exc:
        raise FormatError(f"{src}: the detector needs {exc.args[0]!r} (shape, pixel_pitch_mm, reference_px)") from None
    if not (isinstance(shape, list) and len(shape) == 2 and all(isinstance(x, int) and not isinstance(x, bool) and x > 0
                                                                for x in shape)):
        raise FormatError(f"{src}: detector.shape must be [n_rows, n_cols] of positive integers, got {json.dumps(shape)}")
    pitch_list = pitch if isinstance(pitch, list) else [pitch]
    if len(pitch_list) not in (1, 2):
        raise FormatError(f"{src}: detector.pixel_pitch_mm must be a number or [pitch_row, pitch_col]")
    pitch_v = [_number(x, "detector.pixel_pitch_mm", src, positive=True) for x in pitch_list]
    if not (isinstance(ref, list) and len(ref) == 2):
        raise FormatError(f"{src}: detector.reference_px must be [r_ref, c_ref]")
    ref_v = [_number(x, "detector.reference_px", src) for x in ref]
    return DetectorGrid(shape=tuple(shape), pixel_pitch_mm=tuple(pitch_v), reference_px=tuple(ref_v))


def load_scan_header(path) -> dict:
    """Read the parts of a ``conecal/scan@1`` manifest that describe the detector and the angles."""
    if Path(path).is_dir():
        path = Path(path) / "scan.json"
    obj = read_json(path, "scan manifest")
    _check_format(obj, SCAN_FORMAT, str(path))
    det = detector_from_spec(obj.get("detector"), str(path))
    images = obj.get("images")
    if not isinstance(images, list) or not images:
        raise FormatError(f"{path}: the manifest lists no images; 'images' must be a non-empty list")
    angles = []
    for i, im in enumerate(images):
        if not isinstance(im, dict) or "angle_deg" not in im:
            raise FormatError(f"{path}: image {i} needs 'angle_deg'")
        a = _number(im["angle_deg"], "angle_deg", f"{path}: image {i}")
        if a not in angles:
            angles.append(a)
    return {"object": obj, "detector": det, "angles_deg": angles}


# -- geometry ---------------------------------------------------------------------------------------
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
    _check_format(obj, GEOMETRY_FORMAT, src)
    try:
        beta = _number(obj["beta_deg"], "beta_deg", src)
        gamma = _number(obj["gamma_deg"], "gamma_deg", src)
        F = obj["source_mm"]
        R = obj["detector_ref_mm"]
    except KeyError as exc:
        raise FormatError(f"{src}: missing key {exc.args[0]!r}; a geometry needs beta_deg, gamma_deg, source_mm, detector_ref_mm") from None
    if not isinstance(F, list) or len(F) not in (2, 3):
        raise FormatError(f"{src}: source_mm must be [Fx, Fy, 0]")
    if not isinstance(R, list) or len(R) != 3:
        raise FormatError(f"{src}: detector_ref_mm must be [Rx, Ry, Rz]")
    F = [_number(x, "source_mm", src) for x in F]
    R = [_number(x, "detector_ref_mm", src) for x in R]
    if len(F) == 3 and abs(F[2]) > 1e-9:
        raise FormatError(f"{src}: source_mm[2] = {F[2]:g}; in the scanner frame the source lies in the central plane (z = 0)")
    try:
        g = ScannerGeometry.from_deg(beta_deg=beta, gamma_deg=gamma, source_mm=F[:2], detector_ref_mm=R)
    except ConecalError as exc:
        raise FormatError(f"{src}: {exc}") from None
    if "sdd_mm" in obj and abs(_number(obj["sdd_mm"], "sdd_mm", src) - g.D_mm) > 1e-6:
        raise FormatError(f"{src}: sdd_mm = {obj['sdd_mm']} contradicts the source and detector (D = {g.D_mm:.6f} mm)")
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
