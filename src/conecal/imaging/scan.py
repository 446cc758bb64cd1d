"""Scans: folders of TIFF projections with a ``conecal/scan@1`` manifest; simulate, read, detect.

``simulate_scan`` writes a scan of a phantom of balls or cones (the truth goes to a separate
file). ``detect_scan`` turns a scan into ``conecal/measurements@1`` in two passes: first
geometry-free localisers (centroids for balls, the paper's line fit for cones) and a
calibration; then the model fit of every shadow with the geometry of the first pass, which
removes the perspective bias of centroids and the tip bias of the line fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from pathlib import Path

import numpy as np

from conecal.model.detector import DetectorGrid
from conecal.errors import ConecalError, FormatError
from conecal.io.formats import (SCAN_FORMAT, Measurements, View, _check_format, _number, detector_from_spec, parse_phantom,
                      read_json, write_json_atomic)
from conecal.model.geometry import ScannerGeometry
from conecal.imaging.render import ImageSettings, Marker, gain_map, simulate_image
from conecal.model.phantoms import Octahedron

__all__ = ["Scan", "ScanImage", "load_scan", "simulate_scan", "detect_scan"]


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
    _check_format(obj, SCAN_FORMAT, src)
    det = detector_from_spec(obj.get("detector"), src)
    ph_spec = obj.get("phantom")
    phantom = parse_phantom(ph_spec, src)
    kind = ph_spec.get("marker", "ball")
    if kind not in ("ball", "cone"):
        raise FormatError(f"{src}: phantom.marker must be 'cone' or 'ball', got {kind!r}")
    defaults = {"ball": (1.0, 8.0), "cone": (2.0, 8.0)}[kind]
    marker = Marker(kind=kind,
                    radius_mm=_number(ph_spec.get("marker_radius_mm", defaults[0]), "marker_radius_mm", src, True),
                    height_mm=_number(ph_spec.get("marker_height_mm", defaults[1]), "marker_height_mm", src, True),
                    mu_per_mm=_number(ph_spec.get("marker_mu_per_mm", 0.2), "marker_mu_per_mm", src, True))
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
        out.append(ScanImage(file=f, angle_deg=_number(im["angle_deg"], "angle_deg", where),
                             shift_mm=_number(im.get("shift_mm", 0.0), "shift_mm", where), marker=lab))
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


def _write_tiff(path: Path, img: np.ndarray) -> str:
    import tifffile

    if img.max() < 65535 and img.min() >= 0:
        data = np.round(img).astype(np.uint16)
    else:
        data = img.astype(np.float32)
    tmp = path.with_name(f".{path.name}.tmp")
    tifffile.imwrite(tmp, data)
    tmp.replace(path)
    return path.name


def read_image(path: Path, shape, allow_constant: bool = False) -> np.ndarray:
    """Read one TIFF projection and check it: readable, the manifest's shape, finite, not constant
    (``allow_constant`` for flat and dark fields)."""
    import tifffile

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


def simulate_scan(out_dir, geometry: ScannerGeometry, det: DetectorGrid, delta_mm: float, marker: Marker, center_mm,
                  R_phantom2scanner, angles_deg, *, shifts_mm=None, shift_direction=None,
                  settings: ImageSettings = ImageSettings(), one_marker_per_image: bool | None = None, flat: bool = False,
                  seed=None, progress: bool = False) -> dict:
    """Write a simulated scan of an octahedron of markers; returns the truth (also the manifest path).

    ``one_marker_per_image`` (default: True for cones, as with the paper's translation stage;
    False for balls, all six in each image).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    gain = gain_map(det, settings, rng.integers(1 << 31)) if settings.gain_sigma > 0 else None
    if (settings.gain_sigma > 0 or settings.dark) and not flat:
        raise ConecalError("a detector gain or dark level needs the flat (and dark) images: simulate with flat=True")
    ph = Octahedron(delta_mm)
    pts = ph.points_mm(center_mm, R_phantom2scanner)
    single = (marker.kind == "cone") if one_marker_per_image is None else bool(one_marker_per_image)
    angles = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    shifts = np.zeros_like(angles) if shifts_mm is None else np.broadcast_to(np.asarray(shifts_mm, float), angles.shape)
    images = []
    jobs = []
    for k, (a, s) in enumerate(zip(angles, shifts)):
        if single:
            jobs += [(k, a, s, lab) for lab in ph.labels]
        else:
            jobs.append((k, a, s, None))
    it = jobs
    if progress:
        from tqdm import tqdm

        it = tqdm(jobs, desc="simulating images", unit="image")
    for k, a, s, lab in it:
        mks = [(marker, pts[lab])] if lab else [(marker, p) for p in pts.values()]
        img = simulate_image(geometry, det, mks, math.radians(a), shift_mm=s, shift_direction=shift_direction,
                             settings=settings, rng=rng, gain=gain)
        name = f"v{k:03d}" + (f"_{lab}" if lab else "") + ".tif"
        _write_tiff(out / name, img)
        entry = {"file": name, "angle_deg": float(a), "shift_mm": float(s)}
        if lab:
            entry["marker"] = lab
        images.append(entry)
    flat_name = dark_name = None
    if flat:
        # the flat is the mean of 16 open-beam frames, so that its own noise matters little
        expect = np.full(det.shape, float(settings.I0)) * (gain if gain is not None else 1.0)
        f = rng.poisson(16 * expect).astype(float) / 16 + settings.dark
        flat_name = _write_tiff(out / "flat.tif", f)
        if settings.dark:
            dark_name = _write_tiff(out / "dark.tif", np.full(det.shape, float(settings.dark)))
    manifest = {
        "format": SCAN_FORMAT, "detector": det.to_spec(),
        "phantom": {"kind": "octahedron", "delta_mm": float(delta_mm), **marker.to_spec()},
        "acquisition": {"I0": settings.I0, "blur_px": settings.blur_px, "supersample": settings.supersample,
                        "focal_spot_mm": settings.focal_spot_mm, "gain_sigma": settings.gain_sigma,
                        "dark": settings.dark, "simulated": True},
        "flat": flat_name, "dark": dark_name, "images": images,
    }
    path = write_json_atomic(out / "scan.json", manifest)
    truth_pts = {lab: p.tolist() for lab, p in pts.items()}
    return {"manifest": str(path), "geometry": geometry, "center_mm": np.asarray(center_mm, float).tolist(),
            "R_phantom2scanner": np.asarray(R_phantom2scanner).tolist(), "points_mm": truth_pts,
            "shift_direction": None if shift_direction is None else list(map(float, shift_direction))}


@dataclass
class DetectionResult:
    measurements: Measurements
    first_pass: Measurements
    warnings: list
    geometry_first_pass: ScannerGeometry | None


def _group_views(entries, phantom) -> Measurements:
    """entries: list of (angle, shift, label, (u, v), quality dict)."""
    views = {}
    for a, s, lab, uv, q in entries:
        key = (round(a, 9), round(s, 9))
        v = views.setdefault(key, {"markers": {}, "quality": {}})
        v["markers"][lab] = np.asarray(uv, dtype=float)
        v["quality"][lab] = q
    out = []
    for (a, s), v in sorted(views.items()):
        out.append(View(angle_deg=a, shift_mm=s, markers=v["markers"], extra={"quality": v["quality"]}))
    return Measurements(phantom=phantom, views=tuple(out))


def detect_scan(path, *, passes: int | None = None, progress: bool = False, localiser: str = "auto") -> DetectionResult:
    """Find, localise and label the markers of a scan; two passes (geometry-free, then model fit).

    Parameters
    ----------
    path : str or Path
        The scan manifest (or its folder).
    passes : int, optional
        1: centroids / line fits only; 2: then the model fit with the first-pass geometry; 3: one
        more model fit with the second pass's geometry. Default: 3 for cones (the line fit's
        first geometry is rougher), 2 for balls.
    localiser : {"auto", "baseline", "model"}
        ``baseline`` stops after the first pass.
    """
    from conecal.imaging.localise import attenuation, ball_centroid, cone_line_fit, find_blobs, label_views
    from conecal.calibrate.refine.fit import refine

    scan = load_scan(path)
    det, ph, mk = scan.detector, scan.phantom, scan.marker
    if not isinstance(ph, Octahedron):
        raise ConecalError("detection supports octahedron phantoms; give marker positions in a measurements file for others")
    flat = read_image(scan.flat, det.shape, allow_constant=True) if scan.flat else None
    dark = read_image(scan.dark, det.shape, allow_constant=True) if scan.dark else None
    warnings = []
    it = list(scan.images)
    bar = None
    if progress:
        from tqdm import tqdm

        n_pass = 1 if localiser == "baseline" else (passes or (3 if mk.kind == "cone" else 2))
        bar = tqdm(total=len(it) * n_pass, desc="detecting", unit="image")
    def load(im):
        """(attenuation, I0, intensities with the flat field divided out) of one image; read again when
        needed, so that a long scan is never held in memory at once."""
        img = read_image(im.file, det.shape)
        p, I0 = attenuation(img, flat=flat, dark=dark)
        raw = img - (dark if dark is not None else 0.0)
        if flat is not None:
            raw = raw / np.maximum(flat - (dark if dark is not None else 0.0), 1e-9) * I0
        return img, p, I0, raw

    # pass 1: geometry-free localisers
    entries, multi = [], []
    base = ball_centroid if mk.kind == "ball" else cone_line_fit
    for im in it:
        img, p, I0, _ = load(im)
        if img.max() >= 65535:
            warnings.append(f"{im.file.name}: saturated pixels (65535): the shadows' model fit may be biased")
        del img
        blobs = find_blobs(p, I0)
        if im.marker is not None:
            if not blobs:
                warnings.append(f"{im.file.name}: no marker shadow found (off the detector?); marker left out")
                continue
            try:
                loc = base(p, blobs[0])
            except ConecalError as exc:
                warnings.append(f"{im.file.name}: {exc}; marker left out")
                continue
            if len(blobs) > 1:
                loc.flags.append(f"{len(blobs) - 1} other shadow(s) in the image")
            entries.append([im.angle_deg, im.shift_mm, im.marker, loc, I0, im])
        else:
            if len(blobs) != len(ph.labels):
                warnings.append(f"{im.file.name}: {len(blobs)} shadows found, {len(ph.labels)} expected; image left out")
                continue
            locs = [base(p, b) for b in blobs]
            for b, loc in zip(blobs, locs):
                if len(find_blobs(p[b["box"][0]:b["box"][1] + 1, b["box"][2]:b["box"][3] + 1], I0)) > 1:
                    loc.flags.append("overlapping another shadow")
            multi.append((im, locs, I0))
        if bar:
            bar.update()
    if multi:
        uv_views = [np.array([det.px_to_uv(l.row, l.col) for l in locs]) for _, locs, _ in multi]
        labs = label_views(uv_views, [math.radians(im.angle_deg) for im, _, _ in multi], ph.delta_mm)
        for (im, locs, I0), lab in zip(multi, labs):
            for name, idx in lab.items():
                entries.append([im.angle_deg, im.shift_mm, name, locs[idx], I0, im])
    if not entries:
        raise ConecalError("no marker could be localised in the scan")
    warnings = list(dict.fromkeys(warnings))

    def to_meas(ents):
        m = _group_views([(a, s, lab, det.px_to_uv(l.row, l.col),
                           {**l.to_dict(), "std_mm": _std_mm(l, det)}) for a, s, lab, l, _, _ in ents], ph)
        full = [v for v in m.views if len(v.markers) == len(ph.labels)]
        for v in m.views:
            if len(v.markers) < len(ph.labels):
                warnings.append(f"view at {v.angle_deg:g} deg (shift {v.shift_mm:g} mm): "
                                f"{len(ph.labels) - len(v.markers)} marker(s) missing; view left out")
        if not full:
            raise ConecalError("no view has all the phantom's markers; check the scan (markers off the detector?)")
        return Measurements(phantom=ph, views=tuple(full))

    first = to_meas(entries)
    if (passes is not None and passes < 2) or localiser == "baseline":
        if bar:
            bar.close()
        return DetectionResult(measurements=first, first_pass=first, warnings=warnings, geometry_first_pass=None)
    if passes is None:
        passes = 3 if mk.kind == "cone" else 2  # the line fit's geometry is rougher: one more round for cones
    meas, current, g1 = first, entries, None
    for _ in range(passes - 1):
        r = refine(meas)
        g1 = g1 or r.geometry
        current = _model_pass(current, r, ph, mk, det, load, scan, bar)
        meas = to_meas(current)
    if bar:
        bar.close()
    return DetectionResult(measurements=meas, first_pass=first, warnings=list(dict.fromkeys(warnings)),
                           geometry_first_pass=g1)


def _model_pass(entries, r, ph, mk, det, load, scan, bar):
    """Fit every shadow's model with the geometry and phantom pose of the previous pass."""
    from conecal.imaging.localise import fit_marker

    g = r.geometry
    pts = ph.points_mm(r.phantom_center_mm, r.R_phantom2scanner)
    new = []
    raw, current_file = None, None
    for a, s, lab, loc, I0, im in sorted(entries, key=lambda e: str(e[5].file)):
        if im.file != current_file:  # each image read once per pass
            raw, current_file = load(im)[3], im.file
            if bar:
                bar.update()
        pose = g.pose(math.radians(a), s, r.shift_direction if s else None)
        P = pts[lab]
        Q = det.pixel_position(pose, loc.row, loc.col)
        depth = float(np.linalg.norm(P - pose.source_mm) / np.linalg.norm(Q - pose.source_mm))
        others = [] if im.marker is not None else [(mk, pts[o]) for o in ph.labels if o != lab]
        try:
            f = fit_marker(raw, I0, pose, det, mk, (loc.row, loc.col), depth, blur_px=scan.blur_px,
                           others=others, fit_size=not scan.marker_size_known)
            f.flags = sorted(set(f.flags) | {x for x in loc.flags if not x.startswith(("poor fit", "the fit moved"))})
            new.append([a, s, lab, f, I0, im])
        except ConecalError as exc:
            loc.flags.append(f"model fit failed: {exc}")
            new.append([a, s, lab, loc, I0, im])
    return new


def _std_mm(loc, det: DetectorGrid):
    sr, sc = loc.std_px
    if not (math.isfinite(sr) and math.isfinite(sc)):
        return None
    return [sc * det.pitch_col, sr * det.pitch_row]
