"""The scan manifest ``conecal/scan@1``: the detector, the phantom, the images (see docs/formats.md).

:func:`load_scan` reads and validates a manifest; the images it lists are read by
:func:`conecal.io.images.read_image`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import json
from pathlib import Path

from conecal.errors import ConecalError, FormatError
from conecal.io.formats import parse_phantom
from conecal.io.images import ImageRef
from conecal.io.jsonfile import check_format, read_json
from conecal.model.values import MAX_ABS_MM, number
from conecal.io.text import MAX_ANGLE_DEG
from conecal.model.detector import DetectorGrid
from conecal.model.markers import Marker
from conecal.model.phantoms import NoPhantom

__all__ = ["SCAN_FORMAT", "Scan", "ScanImage", "load_scan", "load_scan_header", "detector_from_spec", "files_folder",
           "negated_scan"]

SCAN_FORMAT = "conecal/scan@1"
#: The range of a pixel pitch (mm) and of the reference point's pixel position.
MIN_PITCH_MM, MAX_PITCH_MM = 1e-4, 100.0
MAX_REFERENCE_PX = 1e7
#: The most images a manifest may list.
MAX_IMAGES = 600_000
#: The largest page or frame index, and the most frames averaged into one flat or dark image.
MAX_INDEX = 2**31 - 1
MAX_AVERAGED = 10_000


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
    pitch_v = [number(x, "detector.pixel_pitch_mm", src, lo=MIN_PITCH_MM, hi=MAX_PITCH_MM) for x in pitch_list]
    if not (isinstance(ref, list) and len(ref) == 2):
        raise FormatError(f"{src}: detector.reference_px must be [r_ref, c_ref]")
    ref_v = [number(x, "detector.reference_px", src, lo=-MAX_REFERENCE_PX, hi=MAX_REFERENCE_PX) for x in ref]
    try:
        return DetectorGrid(shape=tuple(shape), pixel_pitch_mm=tuple(pitch_v), reference_px=tuple(ref_v))
    except ConecalError as exc:
        raise FormatError(f"{src}: {exc}") from None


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
    if len(images) > MAX_IMAGES:
        raise FormatError(f"{path}: {len(images)} images listed; at most {MAX_IMAGES} are read")
    angles = {}
    for i, im in enumerate(images):
        if not isinstance(im, dict) or "angle_deg" not in im:
            raise FormatError(f"{path}: image {i} needs 'angle_deg'")
        angles[number(im["angle_deg"], "angle_deg", f"{path}: image {i}", lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG)] = None
    return {"object": obj, "detector": det, "angles_deg": list(angles)}


# -- geometry ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScanImage:
    file: Path | ImageRef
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
    flat: Path | ImageRef | None = None
    dark: Path | ImageRef | None = None
    blur_px: float | None = None
    marker_size_known: bool = True
    raw: dict = field(default_factory=dict)
    supersample: int | None = None


#: Largest sizes of a marker (mm) and its attenuation (1/mm).
MAX_MARKER_MM = 1000.0
MAX_MU_PER_MM = 1000.0
#: Largest detector blur recorded in a manifest (pixels).
MAX_BLUR_PX = 100.0
#: Largest sub-pixel rays per side recorded in a manifest (a simulation's ``supersample``).
MAX_SUPERSAMPLE = 32


def _relative_file(name, what: str, src: str, folder: Path, allow_outside: bool) -> Path:
    """A manifest's file entry: a non-empty string naming a file inside the scan's folder (``folder``)."""
    if not isinstance(name, str) or not name.strip():
        raise FormatError(f"{src}: {what} must be a file name (a non-empty string), got {json.dumps(name)[:60]}")
    if "\x00" in name:
        raise FormatError(f"{src}: {what} {name!r} holds a NUL character")
    f = folder / name
    try:
        real = f.resolve()
    except (OSError, RuntimeError):
        raise FormatError(f"{src}: {what} {name!r} cannot be resolved (a symlink loop?); fix the link") from None
    if not allow_outside:
        root = folder.resolve()
        try:
            real.relative_to(root)
        except ValueError:
            raise FormatError(f"{src}: {what} {name!r} lies outside the manifest's folder (or its data_root) {root}; "
                              "move the images there or allow it (--allow-outside)") from None
    return f


#: folders a manifest's ``data_root`` may not name (the whole file system, system folders)
_NOT_A_DATA_ROOT = ("/", "/etc", "/proc", "/sys", "/dev", "/boot", "/root", "/usr", "/bin", "/sbin", "/lib", "/var")


def files_folder(obj: dict, manifest: Path) -> Path:
    """The folder a manifest's ``file`` entries are relative to, and confined to.

    The manifest's own folder, or its ``data_root``: the absolute path of the scan data's folder that
    ``conecal scan-from`` records when it writes the manifest elsewhere (docs/formats.md). A
    ``data_root`` must name an existing folder that is neither the file system's root, a system
    folder nor the home folder (a manifest cannot widen its own confinement to everything).

    Parameters
    ----------
    obj : dict
        The manifest.
    manifest : Path
        The manifest file.

    Returns
    -------
    Path
    """
    src = str(manifest)
    if "data_root" not in obj:
        return manifest.parent
    root = obj["data_root"]
    if not isinstance(root, str) or not root.strip() or "\x00" in root or not Path(root).is_absolute():
        raise FormatError(f"{src}: data_root must be the absolute path of the scan data's folder, got "
                          f"{json.dumps(root)[:60]}")
    try:
        real = Path(root).resolve()
        home = Path.home().resolve()
    except (OSError, RuntimeError):
        raise FormatError(f"{src}: data_root {root!r} cannot be resolved; name the scan data's folder") from None
    if not real.is_dir():
        raise FormatError(f"{src}: data_root {root!r} is not a folder; name the folder holding the scan data")
    if str(real) in _NOT_A_DATA_ROOT or real == home or real in home.parents:
        raise FormatError(f"{src}: data_root {root!r} is not a scan folder (the file system, a system folder or the "
                          "home folder); name the folder holding the scan data")
    return real


def _index(x, what: str, src: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or not 0 <= x <= MAX_INDEX:
        raise FormatError(f"{src}: {what} must be a whole number from 0 to {MAX_INDEX}, got {json.dumps(x)[:40]}")
    return x


def _inside(entry: dict, what: str, src: str, folder: Path, allow_outside: bool, *, many: bool) -> Path | ImageRef:
    """The file of an entry, or an ImageRef when the entry names a page or dataset frames inside it."""
    f = _relative_file(entry["file"], f"{what} 'file'", src, folder, allow_outside)
    has_page, has_dataset = "page" in entry, "dataset" in entry
    frame_keys = [k for k in ("frame", "frames") if k in entry]
    if has_page and (has_dataset or frame_keys):
        raise FormatError(f"{src}: {what} names both a TIFF 'page' and an HDF5 'dataset'/'frame'; give one")
    if has_page:
        return ImageRef(path=f, page=_index(entry["page"], f"{what} 'page'", src))
    if not has_dataset:
        if frame_keys:
            raise FormatError(f"{src}: {what} has '{frame_keys[0]}' but no 'dataset'; name the HDF5 dataset")
        return f
    ds = entry["dataset"]
    if not isinstance(ds, str) or not ds.strip() or "\x00" in ds:
        raise FormatError(f"{src}: {what} 'dataset' must be an HDF5 dataset path (a non-empty string), got "
                          f"{json.dumps(ds)[:60]}")
    allowed = ("frame", "frames") if many else ("frame",)
    if len(frame_keys) != 1 or frame_keys[0] not in allowed:
        raise FormatError(f"{src}: {what} needs exactly one of {' or '.join(repr(k) for k in allowed)} with its "
                          "'dataset'")
    if frame_keys[0] == "frame":
        frames = (_index(entry["frame"], f"{what} 'frame'", src),)
    else:
        fr = entry["frames"]
        if not isinstance(fr, list) or not fr or len(fr) > MAX_AVERAGED:
            raise FormatError(f"{src}: {what} 'frames' must be a list of 1 to {MAX_AVERAGED} frame numbers")
        frames = tuple(_index(x, f"{what} 'frames'", src) for x in fr)
    return ImageRef(path=f, dataset=ds, frames=frames)


def _optional_file(obj, key, src, folder, allow_outside) -> Path | ImageRef | None:
    v = obj.get(key)
    if v is None:
        return None
    if isinstance(v, dict):
        if "file" not in v:
            raise FormatError(f"{src}: '{key}' as an object needs 'file' (and 'page', or 'dataset' and 'frames')")
        return _inside(v, f"'{key}'", src, folder, allow_outside, many=True)
    return _relative_file(v, f"'{key}'", src, folder, allow_outside)


def _marker_of(ph_spec: dict, src: str) -> Marker:
    kind = ph_spec.get("marker", "ball")
    if kind not in ("ball", "cone"):
        raise FormatError(f"{src}: phantom.marker must be 'cone' or 'ball', got {json.dumps(kind)[:40]}")
    defaults = {"ball": (1.0, 8.0), "cone": (2.0, 8.0)}[kind]
    vals = {}
    for key, name, default, hi in (("marker_radius_mm", "radius_mm", defaults[0], MAX_MARKER_MM),
                                   ("marker_height_mm", "height_mm", defaults[1], MAX_MARKER_MM),
                                   ("marker_mu_per_mm", "mu_per_mm", 0.2, MAX_MU_PER_MM)):
        vals[name] = number(ph_spec.get(key, default), f"phantom.{key}", src, positive=True, hi=hi)
    try:
        return Marker(kind=kind, **vals)
    except ConecalError as exc:
        raise FormatError(f"{src}: {exc}") from None


def _image_entry(im, i: int, src: str, folder: Path, labels, kind: str, allow_outside: bool) -> ScanImage:
    where = f"{src}: image {i}"
    if not isinstance(im, dict) or "file" not in im or "angle_deg" not in im:
        raise FormatError(f"{where} needs 'file' and 'angle_deg'")
    lab = im.get("marker")
    if lab is not None and (not isinstance(lab, str) or lab not in labels):
        raise FormatError(f"{where}: marker {json.dumps(lab)[:40]} is not a label of the {kind} phantom ({sorted(labels)})")
    return ScanImage(file=_inside(im, "the image", where, folder, allow_outside, many=False),
                     angle_deg=number(im["angle_deg"], "angle_deg", where, lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG),
                     shift_mm=number(im.get("shift_mm", 0.0), "shift_mm", where, lo=-MAX_ABS_MM, hi=MAX_ABS_MM),
                     marker=lab)


def _blur_of(obj: dict, src: str) -> float | None:
    acq = obj.get("acquisition")
    if acq is None:
        return None
    if not isinstance(acq, dict):
        raise FormatError(f"{src}: 'acquisition' must be an object (or left out)")
    blur = acq.get("blur_px")
    if blur is None:
        return None
    return number(blur, "acquisition.blur_px", src, lo=0.0, hi=MAX_BLUR_PX)


def _supersample_of(obj: dict, src: str) -> int | None:
    """``acquisition.supersample``: the sub-pixel rays per side a simulation averaged each pixel over, or None."""
    acq = obj.get("acquisition")
    k = acq.get("supersample") if isinstance(acq, dict) else None
    if k is None:
        return None
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_SUPERSAMPLE:
        raise FormatError(f"{src}: acquisition.supersample must be a whole number from 1 to {MAX_SUPERSAMPLE}, "
                          f"got {k!r}; fix it or leave it out")
    return k


def _image_keys(f) -> list:
    """What identifies an image (the real file, and the page or each frame): equal keys, the same image."""
    if isinstance(f, ImageRef):
        real = f.path.resolve()
        if f.dataset is None:
            return [(real, "page", f.page)]
        return [(real, f.dataset, k) for k in f.frames]
    return [(Path(f).resolve(), "page", 0)]


def _check_distinct(images, flat, dark, src: str) -> None:
    """Refuse an image listed twice, two files for one view, and a flat or dark field listed as a projection."""
    files, views = {}, {}
    for i, im in enumerate(images):
        for key in _image_keys(im.file):
            if key in files:
                raise FormatError(f"{src}: image {i} is image {files[key]} again ({im.file}); list each image once "
                                  "(a view counted twice is not two measurements)")
            files[key] = i
        view = (im.angle_deg, im.shift_mm, im.marker)
        if view in views:
            what = f"angle_deg {im.angle_deg:g}, shift_mm {im.shift_mm:g}" + (f", marker {im.marker}" if im.marker else "")
            raise FormatError(f"{src}: images {views[view]} and {i} are the same view ({what}) in two files; keep one "
                              "(or average them into one image first)")
        views[view] = i
    for name, f in (("flat", flat), ("dark", dark)):
        hit = next((files[k] for k in (_image_keys(f) if f is not None else []) if k in files), None)
        if hit is not None:
            raise FormatError(f"{src}: the {name} image {f} is also listed as image {hit}; a {name} field is no "
                              "projection: remove it from 'images'")


def load_scan(path, *, allow_outside: bool = False, manifest: dict | None = None) -> Scan:
    """Read and validate a ``conecal/scan@1`` manifest (a JSON file, or a folder holding scan.json).

    Parameters
    ----------
    path : str, Path or Scan
        A scan already read is returned as it is.
    allow_outside : bool
        Allow image files outside the manifest's folder (``../``, absolute paths, symlinks out).
    manifest : dict, optional
        The manifest file's object when the caller has read it already (it is not read again).

    Returns
    -------
    Scan

    Raises
    ------
    FormatError
        For any field of the wrong type or out of range (see docs/formats.md), a missing image
        file, or a file outside the folder.
    """
    if isinstance(path, Scan):
        return path
    try:
        return _load_scan(Path(path), allow_outside, manifest)
    except FormatError:
        raise
    except ConecalError as exc:
        raise FormatError(f"{path}: {exc}") from None


def _load_scan(p: Path, allow_outside: bool, obj: dict | None = None) -> Scan:
    if p.is_dir():
        p = p / "scan.json"
    obj = read_json(p, "scan manifest") if obj is None else obj
    src = str(p)
    check_format(obj, SCAN_FORMAT, src)
    det = detector_from_spec(obj.get("detector"), src)
    ph_spec = obj.get("phantom")
    if isinstance(ph_spec, dict) and ph_spec.get("kind") == "none":  # an ordinary object: no markers
        phantom, marker = NoPhantom(), None
    else:
        phantom = parse_phantom(ph_spec, src)
        marker = _marker_of(ph_spec, src)
    images = obj.get("images")
    if not isinstance(images, list) or not images:
        raise FormatError(f"{src}: 'images' must be a non-empty list of {{file, angle_deg, ...}}")
    if len(images) > MAX_IMAGES:
        raise FormatError(f"{src}: {len(images)} images listed; at most {MAX_IMAGES} are read")
    labels = set(phantom.labels)
    folder = files_folder(obj, p)
    out = [_image_entry(im, i, src, folder, labels, phantom.kind, allow_outside) for i, im in enumerate(images)]
    missing = [str(im.file) for im in out if not im.file.is_file()]
    if missing:
        raise FormatError(f"{src}: {len(missing)} image file(s) missing, e.g. {missing[0]}; check the 'file' entries")
    flat = _optional_file(obj, "flat", src, folder, allow_outside)
    dark = _optional_file(obj, "dark", src, folder, allow_outside)
    for f in (flat, dark):
        if f is not None and not f.is_file():
            raise FormatError(f"{src}: flat/dark image {f} is missing")
    _check_distinct(out, flat, dark, src)
    size_known = marker is not None and "marker_radius_mm" in ph_spec and (marker.kind == "ball"
                                                                           or "marker_height_mm" in ph_spec)
    return Scan(path=p, detector=det, phantom=phantom, marker=marker, images=tuple(out), flat=flat, dark=dark,
                blur_px=_blur_of(obj, src), marker_size_known=size_known, raw=obj,
                supersample=_supersample_of(obj, src))


def negated_scan(scan: Scan) -> Scan:
    """The same scan with every stage angle negated (the other rotation sense)."""
    images = tuple(dataclasses.replace(im, angle_deg=-im.angle_deg) for im in scan.images)
    return dataclasses.replace(scan, images=images)
