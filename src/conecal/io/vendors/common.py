"""What the vendor readers share: number checks, relative paths, the manifest builder, the error class."""

from __future__ import annotations

from dataclasses import dataclass
import json
import math
import os
import re
from pathlib import Path
from typing import Callable

from conecal.errors import FormatError
from conecal.io.text import MAX_ANGLE_DEG, MAX_VIEWS

__all__ = ["SCAN_FORMAT", "MAX_VIEWS", "MAX_ANGLE_DEG", "VendorReader", "READERS", "register_reader", "check_turn",
           "VendorFormatError", "where", "number", "integer", "relative_path",
           "check_views", "check_angles", "tiff_shape", "mirror_phantom", "build_manifest", "data_anchor",
           "inside_folder", "sense_assumed", "numbered_tiffs"]

SCAN_FORMAT = "conecal/scan@1"


class VendorFormatError(FormatError, ValueError):
    """A scanner file lacks a key conecal needs, or holds contradictory or impossible values.

    The message is one line: the file, the key, what is wrong and how to fix it.
    """



@dataclass(frozen=True)
class VendorReader:
    """One scanner's reader: how its key file is recognised, and the function that reads it.

    Attributes
    ----------
    name : str
        The scanner, for messages.
    read : callable
        ``read(path, *, phantom=None, manifest_dir=None) -> dict``: the ``conecal/scan@1`` manifest.
    suffixes : tuple of str
        The key file's suffixes (lower case, with the dot).
    recognises : callable
        ``recognises(head) -> bool`` on the file's first 4096 bytes (lower-cased): for a key
        file of another suffix.
    """

    name: str
    read: Callable
    suffixes: tuple = ()
    recognises: Callable = lambda head: False


#: The scanners' readers, in the order :func:`conecal.io.vendors.scan_from` tries them.
READERS: list = []


def register_reader(reader: VendorReader) -> VendorReader:
    """Add a scanner's reader to :data:`READERS` (each reader module registers its own)."""
    READERS.append(reader)
    return reader


def where(path) -> str:
    return str(path)


#: a decimal number as vendors write it (no ``1_80``, no hexadecimal); nan and inf are refused as not finite
_DECIMAL = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf|infinity)", re.IGNORECASE)


def number(value, key: str, src, *, positive: bool = False, nonneg: bool = False) -> float:
    """A finite float from a vendor value (a string, its first word, or a number), named by its key in errors."""
    if isinstance(value, bool):
        raise VendorFormatError(f"{src}: {key} must be a number, got {value!r}; fix the value in the file")
    try:
        if isinstance(value, str):
            word = value.strip().split()[0]
            if not _DECIMAL.fullmatch(word):
                raise ValueError(word)
            x = float(word)
        else:
            x = float(value)
    except (ValueError, IndexError, TypeError, OverflowError):
        raise VendorFormatError(f"{src}: {key} must be a number, got {value!r}; fix the value in the file") from None
    if not math.isfinite(x):
        raise VendorFormatError(f"{src}: {key} must be finite, got {x}; fix the value in the file")
    if positive and not x > 0:
        raise VendorFormatError(f"{src}: {key} must be positive, got {x:g}; fix the value in the file")
    if nonneg and x < 0:
        raise VendorFormatError(f"{src}: {key} must not be negative, got {x:g}; fix the value in the file")
    return x


def integer(value, key: str, src, *, lo: int = 1, hi: int | None = None) -> int:
    x = number(value, key, src)
    if x != int(x):
        raise VendorFormatError(f"{src}: {key} must be a whole number, got {x:g}; fix the value in the file")
    x = int(x)
    if x < lo or (hi is not None and x > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise VendorFormatError(f"{src}: {key} = {x} is out of range ({rng}); fix the value in the file")
    return x


def relative_path(path, manifest_dir) -> str:
    """``path`` relative to the manifest's folder, with forward slashes (a file that is a link keeps its name)."""
    p = Path(path)
    return Path(os.path.relpath(p.parent.resolve() / p.name, Path(manifest_dir).resolve())).as_posix()


def data_anchor(data_dir, manifest_dir) -> tuple[Path, str | None]:
    """The folder a manifest's file entries are written relative to, and its ``data_root`` (or None).

    A manifest written in the data's folder, or in a folder above it, names the files relative to
    itself (the folder moves as a whole). A manifest written elsewhere (the data on a read-only
    share) records the data's folder as ``data_root`` (absolute) and names the files relative to it.

    Parameters
    ----------
    data_dir : str or path
        The folder of the scanner's files (the key file's folder, or the folder of TIFFs).
    manifest_dir : str or path
        The folder the manifest will be written to.

    Returns
    -------
    (Path, str or None)
        The base folder of the ``file`` entries and the ``data_root`` to record.
    """
    data = Path(data_dir).resolve()
    mdir = Path(manifest_dir).resolve()
    if data == mdir or mdir in data.parents:
        return mdir, None
    return data, str(data)


def inside_folder(path, folder, src, what: str = "the file") -> Path:
    """``path`` itself, refused when it resolves (through ``..`` or a symlink) outside ``folder``."""
    root = Path(folder).resolve()
    try:
        Path(path).resolve().relative_to(root)
    except (ValueError, OSError, RuntimeError):
        raise VendorFormatError(f"{src}: {what} {path} lies outside the scan's folder {root} (through '..' or a "
                                "symlink); copy the data into the folder") from None
    return Path(path)


def numbered_tiffs(folder: Path, stem: str, src) -> tuple[dict, list[str]]:
    """The TIFFs ``<stem><number>.tif`` of a folder (number -> path; a number given twice is refused), and the
    names of its other TIFFs."""
    pat = re.compile(rf"^{re.escape(stem)}(\d+)\.tiff?$", re.IGNORECASE)
    try:
        listing = list(folder.iterdir()) if folder.is_dir() else []
    except OSError as exc:
        raise VendorFormatError(f"{src}: cannot list {folder} ({exc.strerror}); check its permissions") from None
    found, others = {}, []
    for q in listing:
        m = pat.match(q.name)
        if m and q.is_file():
            k = int(m.group(1))
            if k in found:
                raise VendorFormatError(f"{src}: two projections numbered {k} in {folder} ({found[k].name}, {q.name}); "
                                        "remove one")
            found[k] = q
        elif q.suffix.lower() in (".tif", ".tiff"):
            others.append(q.name)
    return found, sorted(others)


def check_views(n: int, src, key: str = "number of views") -> int:
    if n < 1:
        raise VendorFormatError(f"{src}: {key} is {n}: no projection to use; point at a scan with images")
    if n > MAX_VIEWS:
        raise VendorFormatError(f"{src}: {key} is {n}, more than conecal accepts ({MAX_VIEWS}); select fewer views")
    return n


def check_turn(start: float, step: float, n: int, src, key: str) -> None:
    """Refuse ``start + k step`` (k < n) that leaves +-MAX_ANGLE_DEG (100 turns): a step of 1e308 is a typo."""
    end = abs(start) + abs(step) * max(n - 1, 0)
    if not end <= MAX_ANGLE_DEG:
        raise VendorFormatError(f"{src}: {key} = {step:g} deg over {n} projections turns the stage beyond "
                                f"{MAX_ANGLE_DEG:g} deg (100 turns); fix {key}")


def check_angles(angles, src, key: str) -> list[float]:
    out = []
    for i, a in enumerate(angles):
        out.append(number(a, f"{key}[{i}]", src))
    return out


def tiff_shape(path, src) -> tuple[int, ...]:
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
        out["points_mm"] = {k: [-number(v[0], f"points_mm[{k!r}][0]", "phantom"), v[1], v[2]] for k, v in pts.items()}
    return out


def sense_assumed(manifest: dict) -> str | None:
    """The vendor's kind when a manifest's rotation sense is an assumption (``vendor.sense_assumed``), else None.

    Bruker and NXtomo: no vendor document states the sense; conecal follows the public readers
    (docs/vendors.md), and ``conecal calibrate`` tries the other sense when the fit fails.

    Examples
    --------
    >>> from conecal.io.vendors.common import sense_assumed
    >>> sense_assumed({"vendor": {"kind": "bruker", "sense_assumed": True}}), sense_assumed({"vendor": None})
    ('bruker', None)
    """
    vendor = manifest.get("vendor") if isinstance(manifest, dict) else None
    if isinstance(vendor, dict) and vendor.get("sense_assumed") is True:
        return str(vendor.get("kind", "vendor"))
    return None


def build_manifest(*, shape, pitch_rc, reference_px, images, phantom, nominal, vendor: dict,
                   flat=None, dark=None, acquisition: dict | None = None, data_root: str | None = None) -> dict:
    """Assemble a scan@1 manifest dict (validated numbers); a mirrored scan gets its point set mirrored.

    ``data_root`` (from :func:`data_anchor`) is recorded when the file entries are relative to it.
    """
    if phantom is not None and not isinstance(phantom, dict):
        raise VendorFormatError("phantom: a phantom description (a JSON object as written by 'conecal phantom') "
                                f"is needed, got {type(phantom).__name__}")
    if phantom is not None and vendor.get("mirrored") and phantom.get("kind") == "points":
        phantom = mirror_phantom(phantom)
        vendor = {**vendor, "phantom_mirrored": True,
                  "notes": list(vendor.get("notes", [])) + [
                      "mirrored scan: the phantom's points_mm are written mirrored (t -> -t), as the images show "
                      "them; give the phantom's real coordinates"]}
    obj = {"format": SCAN_FORMAT}
    if data_root is not None:
        obj["data_root"] = data_root
    obj |= {"detector": {"shape": [int(shape[0]), int(shape[1])],
                        "pixel_pitch_mm": [float(pitch_rc[0]), float(pitch_rc[1])],
                        "reference_px": [float(reference_px[0]), float(reference_px[1])]},
           "phantom": phantom if phantom is not None else {"kind": "none"},  # no phantom: an object scan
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
