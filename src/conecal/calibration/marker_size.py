"""The marker's size: the manifest's against the shadows' (the detection's check before its model fit).

A manifest's wrong marker radius would bias every model fit; one without a size leaves the
fit to find it. A few shadows are fitted with their size free at the first calibration's depth
(:func:`check_marker_size`); :func:`size_problem` says when that contradicts the manifest.
"""

from __future__ import annotations

from dataclasses import replace
import math

import numpy as np

from conecal.errors import ConecalError
from conecal.imaging.fields import image_source, normalised_image
from conecal.imaging.localise import fit_marker
from conecal.model.detector import DetectorGrid

__all__ = ["check_marker_size", "size_problem", "SIZE_TOLERANCE", "SIZE_PROBES"]

#: The manifest's marker size is refused when the shadows' fitted size differs from it by more than this factor.
SIZE_TOLERANCE = 1.3
#: Shadows fitted with their size free to check the manifest's marker size.
SIZE_PROBES = 6


def _blob_scale(loc, depth: float, det: DetectorGrid, mk) -> float | None:
    """How much larger the shadow found is than the one ``mk`` would cast at ``depth`` (1 for the right size).

    A ball casts a disc of radius R / depth (mm on the detector, depth = 1 / magnification); a
    cone, seen from the side, about a triangle of base 2 R and height H, area R H / depth^2.
    """
    area = loc.info.get("blob_area_px")
    if not area or depth <= 0:
        return None
    pitch2 = det.pitch_row * det.pitch_col
    pred = (math.pi * mk.radius_mm**2 if mk.kind == "ball" else mk.radius_mm * mk.height_mm) / (depth**2 * pitch2)
    return math.sqrt(area / pred) if pred > 0 else None


def _probe_jobs(jobs, n: int):
    """Up to ``n`` unflagged markers spread over the images, for the size check."""
    picks = []
    stride = max(1, len(jobs) // n)
    for im, todo in jobs[::stride]:
        for job in todo:
            if not job[1].flags and job[1].info.get("blob_area_px"):
                picks.append((im, job))
                break
        if len(picks) >= n:
            break
    return picks


def _fitted_size(scan, im, job, scale: float):
    """The marker's (radius, height) from the model fit of one shadow with its size free, started at ``scale``."""
    lab, loc, I0, pose, depth, others = job
    mk = scan.marker
    start = replace(mk, radius_mm=mk.radius_mm * scale, height_mm=mk.height_mm * scale)
    others = [(replace(o, radius_mm=o.radius_mm * scale, height_mm=o.height_mm * scale), q) for o, q in others]
    f = fit_marker(normalised_image(image_source(scan), im.file), I0, pose, scan.detector, start, (loc.row, loc.col), depth,
                   blur_px=scan.blur_px, others=others, fit_size=True,
                   **({"supersample": scan.supersample} if scan.supersample else {}))
    if "the fit did not converge" in f.flags:
        return None
    r = start.radius_mm * f.info.get("radius_scale", 1.0)
    h = start.height_mm * f.info.get("height_scale", 1.0)
    return r, h


def check_marker_size(scan, jobs) -> tuple[float, float, int] | None:
    """The marker size the shadows suggest: (radius_mm, height_mm, number of shadows), or None.

    A few shadows are fitted with their size free (:func:`conecal.imaging.localise.fit_marker`,
    ``fit_size``) at the depth of the first calibration, started at the size of the shadow as
    found (its area against the area the manifest's marker would cast), so that a wrong size
    in the manifest does not leave the shadow outside the fitted window.

    Parameters
    ----------
    scan : Scan
    jobs : list of (ScanImage, list of model-fit jobs)
        Per image, its markers' (label, Localisation, I0, pose, depth, others), as the detection
        (:func:`conecal.calibration.from_images.detect_scan`) fits them.
    """
    sizes, scales = [], []
    for im, job in _probe_jobs(jobs, SIZE_PROBES):
        s0 = _blob_scale(job[1], job[4], scan.detector, scan.marker)
        if s0 is None:
            continue
        scales.append(s0)
        try:
            rh = _fitted_size(scan, im, job, min(max(s0, 0.1), 10.0))
        except ConecalError:
            rh = None
        if rh is not None:
            sizes.append(rh)
    if sizes:
        a = np.median(np.array(sizes), axis=0)
        return float(a[0]), float(a[1]), len(sizes)
    if scales:  # no fit converged: the shadows' areas alone (rougher)
        k = float(np.median(scales))
        return scan.marker.radius_mm * k, scan.marker.height_mm * k, 0
    return None


def size_problem(scan, size) -> str | None:
    """One line when the shadows' size contradicts the manifest's marker size."""
    if size is None or not scan.marker_size_known:
        return None
    mk = scan.marker
    r, h, n = size
    tol = SIZE_TOLERANCE if n else 2.0 * SIZE_TOLERANCE
    how = f"the model fit of {n} shadows with their size free" if n else "the areas of the shadows found"
    if not 1 / tol <= r / mk.radius_mm <= tol:
        return (f"{scan.path}: the shadows do not fit the manifest's marker size: phantom.marker_radius_mm = "
                f"{mk.radius_mm:g} mm, but {how} gives {r:.3g} mm; correct marker_radius_mm (or leave it out and "
                "conecal fits the size)")
    if mk.kind == "cone" and not 1 / tol <= h / mk.height_mm <= tol:
        return (f"{scan.path}: the shadows do not fit the manifest's marker size: phantom.marker_height_mm = "
                f"{mk.height_mm:g} mm, but {how} gives {h:.3g} mm; correct marker_height_mm (or leave it out and "
                "conecal fits the size)")
    return None
