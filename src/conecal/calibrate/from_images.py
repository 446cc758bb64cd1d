"""From images to measurements: find, label and localise the markers of a scan, in two passes.

First geometry-free localisers (centroids for balls, the paper's line fit for cones) and a
calibration; then the model fit of every shadow with the geometry of the first pass, which
removes the perspective bias of centroids and the tip bias of the line fit. This room sits on
the calibrate floor because its second pass needs a calibration.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from tqdm import tqdm

from conecal.calibrate.labelling import label_views
from conecal.calibrate.refine.fit import refine
from conecal.errors import ConecalError
from conecal.imaging.localise import attenuation, ball_centroid, cone_line_fit, find_blobs, fit_marker
from conecal.io.scan import load_scan, read_image
from conecal.measurements import Measurements, View
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron

__all__ = ["DetectionResult", "detect_scan"]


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
