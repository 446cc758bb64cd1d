"""NXtomo (NeXus) HDF5 scans, read with the ``nxtomo`` package (``pip install conecal[nxtomo]``).

Fields read (through ``nxtomo.NXtomo.load``): ``instrument/detector/data`` (frames, rows, columns),
``instrument/detector/image_key_control`` (0 projection, 1 flat, 2 dark, 3 invalid),
``sample/rotation_angle`` (degrees), ``instrument/detector/x_pixel_size`` and ``y_pixel_size``,
``instrument/detector/distance`` (sample to detector), ``instrument/source/distance`` (source to
sample), ``instrument/detector/x_rotation_axis_pixel_position`` (the axis column, from the
detector centre) and the detector's left-right / up-down flip transformations.

The frames stay in the HDF5 file: each manifest image is ``{"file", "dataset", "frame"}`` (and
``flat``/``dark`` are ``{"file", "dataset", "frames"}`` to be averaged), a form of ``scan@1``
entries that conecal's image loader must accept (docs/vendors.md).
"""

from __future__ import annotations

import contextlib
import logging
import math
from pathlib import Path

import numpy as np

from conecal.io.vendors.common import (VendorFormatError, VendorReader, build_manifest, check_views, data_anchor, number,
                                      register_reader, relative_path)
from conecal.io.images import hdf5_outside_links
from conecal.io.vendors.frames import geometry_from_vectors

__all__ = ["scan_from_nxtomo", "nxtomo_entries"]

_DATA = "instrument/detector/data"


def _require_nxtomo():
    try:
        from nxtomo.application.nxtomo import NXtomo  # noqa: PLC0415 - optional dependency, imported lazily
    except ImportError:
        raise VendorFormatError("reading NXtomo files needs the 'nxtomo' package: pip install 'conecal[nxtomo]'") \
            from None
    return NXtomo


def nxtomo_entries(path) -> list[str]:
    """Names of the NXtomo entries (``NXentry`` groups with ``definition = NXtomo``) of an HDF5 file.

    Parameters
    ----------
    path : str or path
        The HDF5 file.

    Returns
    -------
    list of str
        Entry names, e.g. ``["entry0000"]``.
    """
    import h5py

    out = []
    try:
        with h5py.File(path, "r") as f:
            bad = hdf5_outside_links(f, Path(path).parent)
            if bad:
                raise VendorFormatError(f"{path}: the HDF5 file reads data from outside its folder ({bad[0]}: an "
                                        "external link or virtual dataset); copy the data into the file or its folder")
            for name, grp in f.items():
                if not isinstance(grp, h5py.Group):
                    continue
                definition = grp.get("definition")
                d = definition[()] if definition is not None else b""
                d = d.decode() if isinstance(d, bytes) else str(d)
                if d.strip().lower() == "nxtomo" or _DATA in grp:
                    out.append(name)
    except OSError as exc:
        raise VendorFormatError(f"{path}: cannot open as HDF5 ({exc}); is it an NXtomo file?") from None
    return out


def _mm(q, key: str, src, *, positive=True):
    if q is None:
        return None
    try:
        x = float(q.to("mm").magnitude)
    except Exception:  # noqa: BLE001 - pint errors or plain numbers
        raise VendorFormatError(f"{src}: {key} has no length unit; fix its 'units' attribute") from None
    return number(x, key, src, positive=positive)


def scan_from_nxtomo(path, *, entry: str | None = None, phantom=None, manifest_dir=None) -> dict:
    """A ``conecal/scan@1`` manifest dict for an NXtomo (NeXus HDF5) cone-beam scan.

    Parameters
    ----------
    path : str or path
        The NXtomo file.
    entry : str, optional
        The entry to read; default the only NXtomo entry of the file.
    phantom : dict, optional
        The phantom description to put in the manifest.
    manifest_dir : str or path, optional
        Where the manifest will be written; default the folder of ``path``.

    Returns
    -------
    dict
        The manifest. Its images are frames of the HDF5 dataset (``file``, ``dataset``, ``frame``);
        flats and darks (image keys 1 and 2) are listed under ``flat`` and ``dark`` as frame lists.

    Raises
    ------
    VendorFormatError
        The ``nxtomo`` package is missing, the file has no or several NXtomo entries, or a field is
        missing or contradictory (no source distance: a parallel-beam scan; counts of angles, keys
        and frames differ).
    """
    NXtomo = _require_nxtomo()
    import h5py  # noqa: F401 - fail early without h5py

    p = Path(path)
    src = p
    entry = _pick_entry(p, entry)
    notes = []
    try:
        with _package_log(notes):
            nx = NXtomo().load(str(p), entry, detector_data_as="as_data_url")
    except Exception as exc:  # noqa: BLE001 - any nxtomo / h5py error
        raise VendorFormatError(f"{src}: nxtomo cannot load entry {entry!r} ({type(exc).__name__}: {exc})") from None
    det = nx.instrument.detector
    dataset = f"/{entry}/{_DATA}"
    n_frames, n_rows, n_cols = _frame_shape(p, dataset)
    keys, angles, proj = _keys_and_angles(nx, det, src, n_frames, dataset)
    px, py, odd, sod = _pixel_sizes_and_distances(nx, det, src)
    lr = _left_right_flipped(det, src)
    sign = -1.0 if lr else 1.0
    if lr:
        notes.append("left-right flipped detector: conecal works in the mirror world, angle_deg = -rotation_angle")
    cor = det.x_rotation_axis_pixel_position
    cor = 0.0 if cor is None else number(cor, "x_rotation_axis_pixel_position", src)
    ref = ((n_rows - 1) / 2, (n_cols - 1) / 2)
    nominal = _nominal_geometry(sod, odd, cor, px)
    base, data_root = data_anchor(p.parent, manifest_dir if manifest_dir is not None else p.parent)
    rel = relative_path(p, base)
    images = [{"file": rel, "dataset": dataset, "frame": int(i), "angle_deg": float(sign * angles[i]),
               "shift_mm": 0.0} for i in proj]
    flats = np.flatnonzero(keys == 1)
    darks = np.flatnonzero(keys == 2)
    flat = {"file": rel, "dataset": dataset, "frames": [int(i) for i in flats]} if flats.size else None
    dark = {"file": rel, "dataset": dataset, "frames": [int(i) for i in darks]} if darks.size else None
    if int(np.sum(keys == 3)):
        notes.append(f"{int(np.sum(keys == 3))} frame(s) with image_key 3 (invalid) left out")
    vendor = {"kind": "nxtomo", "file": rel, "entry": entry, "mirrored": bool(lr), "sense_assumed": True,
              "angle_rule": f"angle_deg = {'-' if lr else '+'}sample/rotation_angle",
              "frame": "frames taken as the view from the source, row 0 on top, rotation_angle right-handed about "
                       "the up axis (assumed; see docs/vendors.md)",
              "values": {"source_distance_mm": sod, "detector_distance_mm": odd, "x_pixel_size_mm": px,
                         "y_pixel_size_mm": py, "x_rotation_axis_pixel_position": cor,
                         "lr_flipped": bool(lr)},
              "notes": notes}
    if math.isclose(px, 0.0) or math.isclose(py, 0.0):
        raise VendorFormatError(f"{src}: a pixel size is zero")
    return build_manifest(shape=(n_rows, n_cols), pitch_rc=(py, px), reference_px=ref, images=images, phantom=phantom,
                          nominal=nominal, vendor=vendor, flat=flat, dark=dark, data_root=data_root)


@contextlib.contextmanager
def _package_log(notes: list):
    """The nxtomo package's log records (e.g. "Unable to find nexus version ...") as notes, not on stderr."""
    logger = logging.getLogger("nxtomo")
    records = []

    class _Collect(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    handler = _Collect(logging.WARNING)
    old = logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.propagate = old
        notes += [f"nxtomo: {m}" for m in records]


def _pick_entry(p: Path, entry):
    """The NXtomo entry to read: ``entry`` if the file has it, else the file's only one."""
    src = p
    entries = nxtomo_entries(p)
    if entry is None:
        if len(entries) != 1:
            raise VendorFormatError(f"{src}: {len(entries)} NXtomo entries ({', '.join(entries) or 'none'}); "
                                    "name one with entry=")
        entry = entries[0]
    elif entry not in entries:
        raise VendorFormatError(f"{src}: no NXtomo entry {entry!r} (entries: {', '.join(entries) or 'none'})")
    return entry


def _frame_shape(p: Path, dataset: str) -> tuple[int, int, int]:
    """The (frames, rows, columns) of the detector dataset; checks the number of frames."""
    import h5py

    src = p
    with h5py.File(p, "r") as f:
        if dataset not in f:
            raise VendorFormatError(f"{src}: no dataset {dataset}; the NXtomo entry holds no frames")
        dshape = tuple(int(x) for x in f[dataset].shape)
    if len(dshape) != 3:
        raise VendorFormatError(f"{src}: {dataset} has shape {dshape}; expected (frames, rows, columns)")
    n_frames, n_rows, n_cols = dshape
    check_views(n_frames, src, "number of frames")
    return n_frames, n_rows, n_cols


def _keys_and_angles(nx, det, src, n_frames: int, dataset: str):
    """The image keys, the rotation angles (degrees) of every frame and the indices of the projections."""
    keys = det.image_key_control
    if keys is None:
        raise VendorFormatError(f"{src}: instrument/detector/image_key_control (or image_key) is missing; add it")
    keys = np.array([int(getattr(k, "value", k)) for k in keys])
    if keys.shape != (n_frames,):
        raise VendorFormatError(f"{src}: image_key_control has {keys.size} values for {n_frames} frames; they must "
                                "agree")
    rot = nx.sample.rotation_angle
    if rot is None:
        raise VendorFormatError(f"{src}: sample/rotation_angle is missing; add it (degrees, one per frame)")
    angles = np.asarray(rot.to("degree").magnitude, dtype=float).ravel()
    if angles.size != n_frames:
        raise VendorFormatError(f"{src}: sample/rotation_angle has {angles.size} values for {n_frames} frames; they "
                                "must agree")
    proj = np.flatnonzero(keys == 0)
    if proj.size == 0:
        raise VendorFormatError(f"{src}: no projection (image_key 0) in {dataset}")
    if not np.all(np.isfinite(angles[proj])):
        raise VendorFormatError(f"{src}: sample/rotation_angle holds NaN or infinite values for projections")
    return keys, angles, proj


def _pixel_sizes_and_distances(nx, det, src):
    """The pixel sizes (x, y) and the sample-detector and source-sample distances, in mm."""
    px = _mm(det.x_pixel_size, "instrument/detector/x_pixel_size", src)
    py = _mm(det.y_pixel_size, "instrument/detector/y_pixel_size", src)
    if px is None or py is None:
        raise VendorFormatError(f"{src}: instrument/detector/x_pixel_size and y_pixel_size are needed; add them")
    odd = _mm(det.distance, "instrument/detector/distance", src)
    sod = nx.instrument.source.distance
    sod = None if sod is None else abs(_mm(sod, "instrument/source/distance", src, positive=False))
    if odd is None:
        raise VendorFormatError(f"{src}: instrument/detector/distance (sample to detector) is missing; add it")
    if not sod:
        raise VendorFormatError(f"{src}: instrument/source/distance is missing or zero: a parallel-beam scan; "
                                "conecal calibrates cone-beam scanners only")
    return px, py, odd, sod


def _transformation_deg(t) -> float:
    val = t.transformation_values
    val = val.to("degree").magnitude if hasattr(val, "to") else val
    return float(np.asarray(val, dtype=float).ravel()[0])


def _left_right_flipped(det, src) -> bool:
    """Whether the detector's transformations flip it left-right; refuses an up-down flip."""
    from nxtomo.utils.transformation import get_lr_flip, get_ud_flip  # noqa: PLC0415

    tr = tuple(det.transformations.transformations) if det.transformations is not None else ()
    lr = any(abs(_transformation_deg(t) % 360 - 180) < 1e-6 for t in get_lr_flip(tr))
    ud = any(abs(_transformation_deg(t) % 360 - 180) < 1e-6 for t in get_ud_flip(tr))
    # a left-right flip mirrors the world in a plane holding the axis: the angle changes sign;
    # an up-down flip mirrors it in a plane across the axis: the angle keeps its sign, but the
    # v axis runs down the stored image, which conecal cannot express without flipping: refuse.
    if ud:
        raise VendorFormatError(f"{src}: the detector is flipped up-down (transformations); conecal uses the "
                                "frames as stored with row 0 on top: unsupported")
    return lr


def _nominal_geometry(sod, odd, cor, px):
    """The nominal geometry: the central ray on the detector centre, the axis at column offset ``cor``."""
    # frame: source at the origin, beam along +Z, Y up, u = -X, v = +Y (images seen from the source)
    u = np.array([-1.0, 0.0, 0.0])
    v = np.array([0.0, 1.0, 0.0])
    sdd = sod + odd
    R = np.array([0.0, 0.0, sdd])
    # the axis projects onto column c_centre + cor: it lies cor * pitch * sod / sdd along u at the axis
    A0 = np.array([0.0, 0.0, sod]) + (cor * px * sod / sdd) * u
    return geometry_from_vectors(np.zeros(3), R, u, v, A0, v, method="nominal (NXtomo)")


register_reader(VendorReader("NXtomo", scan_from_nxtomo, (".nx", ".nxs", ".h5", ".hdf5", ".hdf", ".nexus"),
                             lambda head: head.startswith(b"\x89hdf\r\n\x1a\n")))
