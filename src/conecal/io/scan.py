"""The scan manifest ``conecal/scan@1``: the detector, the phantom, the images (see docs/formats.md).

:func:`load_scan` reads and validates a manifest; :func:`read_image` reads one projection and
checks it; :func:`write_tiff` writes one atomically.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
from pathlib import Path

import numpy as np
import tifffile

from conecal.errors import ConecalError, FormatError
from conecal.io.formats import parse_phantom
from conecal.io.jsonfile import check_format, number, read_json
from conecal.io.safe import write_atomic
from conecal.model.detector import DetectorGrid
from conecal.model.markers import Marker

__all__ = ["SCAN_FORMAT", "Scan", "ScanImage", "load_scan", "load_scan_header", "detector_from_spec", "read_image",
           "write_tiff"]

SCAN_FORMAT = "conecal/scan@1"


def detector_from_spec(spec, src: str = "scan"):
    """The ``detector`` block of a ``conecal/scan@1`` manifest as a DetectorGrid."""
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
    pitch_v = [number(x, "detector.pixel_pitch_mm", src, positive=True) for x in pitch_list]
    if not (isinstance(ref, list) and len(ref) == 2):
        raise FormatError(f"{src}: detector.reference_px must be [r_ref, c_ref]")
    ref_v = [number(x, "detector.reference_px", src) for x in ref]
    return DetectorGrid(shape=tuple(shape), pixel_pitch_mm=tuple(pitch_v), reference_px=tuple(ref_v))


def load_scan_header(path) -> dict:
    """Read the parts of a ``conecal/scan@1`` manifest that describe the detector and the angles."""
    if Path(path).is_dir():
        path = Path(path) / "scan.json"
    obj = read_json(path, "scan manifest")
    check_format(obj, SCAN_FORMAT, str(path))
    det = detector_from_spec(obj.get("detector"), str(path))
    images = obj.get("images")
    if not isinstance(images, list) or not images:
        raise FormatError(f"{path}: the manifest lists no images; 'images' must be a non-empty list")
    angles = []
    for i, im in enumerate(images):
        if not isinstance(im, dict) or "angle_deg" not in im:
            raise FormatError(f"{path}: image {i} needs 'angle_deg'")
        a = number(im["angle_deg"], "angle_deg", f"{path}: image {i}")
        if a not in angles:
            angles.append(a)
    return {"object": obj, "detector": det, "angles_deg": angles}


# -- geometry ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScanImage:
    file: Path
    angle_deg: float
    shift_mm: float = 0.0
    marker: str | None = None


@dataclass(frozen=True)
class Scan:
    path: Path
    detector: DetectorGrid
    phantom: object
    marker: Marker
    images: tuple
    flat: Path | None = None
    dark: Path | None = None
    blur_px: float | None = None
    marker_size_known: bool = True
    raw: dict = field(default_factory=dict)


def load_scan(path) -> Scan:
    """Read and validate a ``conecal/scan@1`` manifest (a JSON file, or a folder holding scan.json)."""
    p = Path(path)
    if p.is_dir():
        p = p / "scan.json"
    obj = read_json(p, "scan manifest")
    src = str(p)
    check_format(obj, SCAN_FORMAT, src)
    det = detector_from_spec(obj.get("detector"), src)
    ph_spec = obj.get("phantom")
    phantom = parse_phantom(ph_spec, src)
    kind = ph_spec.get("marker", "ball")
    if kind not in ("ball", "cone"):
        raise FormatError(f"{src}: phantom.marker must be 'cone' or 'ball', got {kind!r}")
    defaults = {"ball": (1.0, 8.0), "cone": (2.0, 8.0)}[kind]
    marker = Marker(kind=kind,
                    radius_mm=number(ph_spec.get("marker_radius_mm", defaults[0]), "marker_radius_mm", src, True),
                    height_mm=number(ph_spec.get("marker_height_mm", defaults[1]), "marker_height_mm", src, True),
                    mu_per_mm=number(ph_spec.get("marker_mu_per_mm", 0.2), "marker_mu_per_mm", src, True))
    images = obj.get("images")
    if not isinstance(images, list) or not images:
        raise FormatError(f"{src}: 'images' must be a non-empty list of {{file, angle_deg, ...}}")
    labels = set(phantom.labels)
    out = []
    for i, im in enumerate(images):
        where = f"{src}: image {i}"
        if not isinstance(im, dict) or "file" not in im or "angle_deg" not in im:
            raise FormatError(f"{where} needs 'file' and 'angle_deg'")
        lab = im.get("marker")
        if lab is not None and lab not in labels:
            raise FormatError(f"{where}: marker {lab!r} is not a label of the {phantom.kind} phantom ({sorted(labels)})")
        f = p.parent / im["file"]
        out.append(ScanImage(file=f, angle_deg=number(im["angle_deg"], "angle_deg", where),
                             shift_mm=number(im.get("shift_mm", 0.0), "shift_mm", where), marker=lab))
    missing = [str(im.file) for im in out if not im.file.is_file()]
    if missing:
        raise FormatError(f"{src}: {len(missing)} image file(s) missing, e.g. {missing[0]}; check the 'file' entries")
    flat = p.parent / obj["flat"] if obj.get("flat") else None
    dark = p.parent / obj["dark"] if obj.get("dark") else None
    for f in (flat, dark):
        if f is not None and not f.is_file():
            raise FormatError(f"{src}: flat/dark image {f} is missing")
    acq = obj.get("acquisition", {}) if isinstance(obj.get("acquisition"), dict) else {}
    blur = acq.get("blur_px")
    size_known = "marker_radius_mm" in ph_spec and (kind == "ball" or "marker_height_mm" in ph_spec)
    return Scan(path=p, detector=det, phantom=phantom, marker=marker, images=tuple(out), flat=flat, dark=dark,
                blur_px=float(blur) if isinstance(blur, (int, float)) else None, marker_size_known=size_known, raw=obj)


def write_tiff(path: Path, img: np.ndarray) -> str:
    """Write an image as a TIFF atomically: uint16 when its values fit, else float32; returns the file name."""
    if img.max() < 65535 and img.min() >= 0:
        data = np.round(img).astype(np.uint16)
    else:
        data = img.astype(np.float32)
    write_atomic(path, lambda tmp: tifffile.imwrite(tmp, data))
    return path.name


def read_image(path: Path, shape, allow_constant: bool = False) -> np.ndarray:
    """Read one TIFF projection and check it: readable, the manifest's shape, finite, not constant
    (``allow_constant`` for flat and dark fields)."""
    try:
        img = tifffile.imread(path)
    except Exception as exc:  # noqa: BLE001 - any decoder error
        raise ConecalError(f"{path}: cannot read the image ({type(exc).__name__}: {exc}); is it a TIFF?") from None
    if img.ndim != 2:
        raise ConecalError(f"{path}: expected a 2D image, got shape {img.shape}")
    if tuple(img.shape) != tuple(shape):
        raise ConecalError(f"{path}: image shape {img.shape} differs from the manifest's detector shape {tuple(shape)}")
    a = img.astype(float)
    if not np.all(np.isfinite(a)):
        raise ConecalError(f"{path}: the image holds NaN or infinite values")
    if not allow_constant and float(a.max()) == float(a.min()):
        raise ConecalError(f"{path}: the image is constant ({a.max():g}): no markers to find")
    return a
