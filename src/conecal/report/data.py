"""What a calibration report shows, computed once from a geometry file and what came with it.

:func:`report_data` gathers what a colleague or a service engineer needs to judge a
calibration from a ``conecal/geometry@1`` object (and, when given, the measurements, the scan,
a previous calibration and the scanner's history); :mod:`conecal.report.html` renders it as one
HTML file, :mod:`conecal.report.pages` as a PNG page or a PDF.

The verdict
-----------
A calibration is called good enough for the detector when all of these hold (:data:`THRESHOLDS`):

* the RMS reprojection residual of the markers kept is below 0.1 px, and the worst one below
  0.5 px. The residuals test the model, not the geometry's precision: markers are localised to
  about 0.05-0.1 px, so larger residuals mean that the scanner model does not describe the scan
  (mislabelled or moving markers, stage wobble, a bent phantom, a wrong pixel pitch), and the
  parameters are then biased beyond what their standard deviations say; one marker off by half
  a pixel is a mistake to find, not noise;
* the geometry's own uncertainty, propagated from the covariance to the detector edge (the 95th
  percentile over draws of the scanner parameters of the largest displacement at the edges and
  corners over a turn, :func:`conecal.report.precision.edge_uncertainty_px`), is below 0.25 px:
  a ray misplaced by a quarter pixel at most keeps a reconstruction's resolution (the same
  tolerance as ``conecal adjust``);
* the refinement converged.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from conecal.errors import ConecalError
from conecal.io.formats import geometry_from_dict, geometry_to_dict, load_measurements
from conecal.io.jsonfile import read_json
from conecal.io.images import read_image
from conecal.io.scan import detector_from_spec, load_scan
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import PARAMETERS, block_value
from conecal.numerics import finite_or_none
from conecal.report.adjust import adjustment_plan, compare_geometries, format_adjustment
from conecal.report.history import drift_flags, list_calibrations
from conecal.report.precision import correlation_of, edge_uncertainty_px
from conecal.report.residuals import phantom_points, residual_data

__all__ = ["THRESHOLDS", "report_data", "verdict_sentence", "format_number"]

#: Thresholds of the verdict (see the module's docstring for why).
THRESHOLDS = {"rms_px": 0.1, "worst_px": 0.5, "edge_uncertainty_px": 0.25}


def format_number(x, spec: str = ".4g", none="\u2014"):
    """``format(x, spec)``, or ``none`` for None and non-finite numbers.

    Examples
    --------
    >>> format_number(0.123456, ".3g"), format_number(None), format_number(float("nan"), none="-")
    ('0.123', '—', '-')
    """
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return format(x, spec)


# -- inputs ------------------------------------------------------------------------------------------


def _as_geometry_dict(obj, what="geometry"):
    if obj is None:
        return None
    if isinstance(obj, ScannerGeometry):
        return geometry_to_dict(obj)
    if isinstance(obj, dict):
        return obj
    return read_json(obj, f"{what} file")


def _loaded(obj, load):
    return load(obj) if isinstance(obj, (str, Path)) else obj


def _param_value(gd: dict, g, name: str):
    """A reported parameter's value: the geometry's, or (the phantom centre) the file's, or None."""
    p = g.parameters()
    if name in p:
        return float(p[name])
    try:
        return finite_or_none(block_value(gd, name))
    except (KeyError, IndexError, TypeError):
        return None


def _block_value(block, name):
    if not isinstance(block, dict):
        return None
    try:
        return finite_or_none(block_value(block, name))
    except (KeyError, IndexError, TypeError):
        return None


# -- the data of a report ---------------------------------------------------------------------------


def report_data(geometry_dict, *, measurements=None, scan=None, compare=None, detector=None, history=None,
                scanner=None, tolerance_px: float = 0.25, max_images: int = 24) -> dict:
    """Everything a report shows, computed once (the HTML, PNG and PDF writers draw from it).

    Parameters
    ----------
    geometry_dict : dict or path
        A ``conecal/geometry@1`` object (or its file).
    measurements : Measurements or path, optional
        The measurements the calibration came from: marker positions for the arrows, stage
        angles, and the localisation precision (``quality.std_px``, written by ``conecal detect``).
    scan : Scan or path, optional
        The scan manifest: the detector, the nominal geometry (``"nominal"``) and the images
        under the marker tracks (a subsample of at most ``max_images``).
    compare : dict, ScannerGeometry or path, optional
        A previous calibration to compare with.
    detector : DetectorGrid, optional
        The detector when no scan is given; without one, nothing is said in pixels.
    history : path, optional
        A history database (:mod:`conecal.report.history`): its plot and drift flags.
    scanner : str, optional
        The scanner whose history is shown (default: all).
    tolerance_px : float
        Tolerance at the detector edge of the adjustment guide and the drift flags.

    Returns
    -------
    dict

    Examples
    --------
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> d = report_data(geometry_to_dict(section7_geometry()))
    >>> d["verdict"]["status"]
    'unknown'
    """
    gd = _as_geometry_dict(geometry_dict)
    meas = _loaded(measurements, load_measurements)
    scan = _loaded(scan, load_scan)
    prev = _as_geometry_dict(compare, "previous geometry")
    g = geometry_from_dict(gd, "geometry")
    det, det_src = _report_detector(gd, scan, detector)
    notes = []
    d = {"geometry": g, "geometry_dict": gd, "detector": det, "detector_source": det_src, "notes": notes,
         "tolerance_px": float(tolerance_px), "method": gd.get("method"), "warnings": list(gd.get("warnings") or []),
         "converged": gd.get("converged")}
    pts = phantom_points(gd, (meas.phantom if meas is not None else None) or (scan.phantom if scan else None))
    d.update(residual_data(gd, g, det, meas, scan, pts, notes))
    refs = _references(gd, g, det, scan, prev, notes)
    d["parameters"] = _parameter_rows(gd, g, refs)
    d["references"] = refs
    d["edge_uncertainty_px"] = edge_uncertainty_px(gd, g, det)
    d["verdict"] = _verdict(d, gd, det)
    d["localisation"] = _localisation(gd, meas, det)
    cr = correlation_of(gd)
    d["correlation"] = None if cr is None else {"matrix": cr[0], "names": cr[1], "pairs": cr[2]}
    d["degenerate_parameters"] = gd.get("degenerate_parameters")
    d["adjustment"] = None
    if det is not None:
        steps = adjustment_plan(g, det, tolerance_px, gd.get("std"))
        d["adjustment"] = {"steps": steps, "text": format_adjustment(steps, tolerance_px)}
    d["tracks"] = _tracks(scan, meas, pts, g, max_images) if scan is not None else None
    d["history"] = None
    if history is not None:
        recs = list_calibrations(history, scanner) if Path(history).is_file() else []
        d["history"] = {"path": str(history), "scanner": scanner, "records": recs,
                        "flags": drift_flags(recs, tolerance_px, det)}
    return d


def _report_detector(gd: dict, scan, detector):
    """The detector of the report and where it came from: the scan, the options, the geometry file, or none."""
    if scan is not None:
        return scan.detector, "the scan manifest"
    if detector is not None:
        return detector, "the options"
    if isinstance(gd.get("detector"), dict):
        return detector_from_spec(gd["detector"], "geometry"), "the geometry file"
    return None, None


def _references(gd: dict, g, det, scan, prev, notes: list) -> list:
    """The geometries to compare with (nominal, previous), each with its effect at the detector edge."""
    refs = []
    nominal = gd.get("nominal") if isinstance(gd.get("nominal"), dict) else None
    nominal_src = "the geometry file's nominal"
    if nominal is None and scan is not None and isinstance(scan.raw.get("nominal"), dict):
        nominal, nominal_src = scan.raw["nominal"], "the scan's nominal"
    for name, ref, src in (("nominal", nominal, nominal_src), ("previous", prev, "the previous calibration")):
        if ref is None:
            continue
        try:
            rg = geometry_from_dict(dict(ref, format=ref.get("format", "conecal/geometry@1")), name)
        except ConecalError as exc:
            notes.append(f"{src} cannot be read: {exc}")
            continue
        item = {"name": name, "source": src, "geometry": rg, "dict": ref, "effect_px": {}, "total_px": None}
        if det is not None:
            c = compare_geometries(rg, g, det)
            item["effect_px"] = dict(c["effect_of_each_px"])
            item["total_px"] = c["total"]["max_px"]
        refs.append(item)
    return refs


def _parameter_rows(gd: dict, g, refs: list) -> list:
    """One row per parameter: value, std, 95 % half-width and the differences from each reference."""
    rows = []
    std, ci = gd.get("std"), gd.get("ci95_halfwidth")
    for p in PARAMETERS:
        v = _param_value(gd, g, p)
        if v is None:
            continue
        row = {"parameter": p, "value": v, "std": _block_value(std, p), "ci95": _block_value(ci, p), "refs": [],
               "held": p in (gd.get("fixed_parameters") or [])}  # held, not measured: no std
        for ref in refs:
            rv = _param_value(ref["dict"], ref["geometry"], p)
            row["refs"].append({"value": rv, "difference": v - rv if rv is not None else None,
                                "effect_px": ref["effect_px"].get(p)})
        rows.append(row)
    return rows


def _verdict(d: dict, gd: dict, det) -> dict:
    """The verdict (good, not good enough, unknown) and its checks against :data:`THRESHOLDS`."""
    checks = []
    if det is not None:
        if d["rms"] is not None:
            checks.append(("RMS residual", d["rms"], THRESHOLDS["rms_px"]))
        if d["worst"] is not None:
            checks.append(("worst residual", d["worst"], THRESHOLDS["worst_px"]))
        if d["edge_uncertainty_px"] is not None:
            checks.append(("geometry uncertainty at the detector edge (95 %)", d["edge_uncertainty_px"],
                           THRESHOLDS["edge_uncertainty_px"]))
    failed = [c for c in checks if not c[1] < c[2]]
    if det is None or not checks:
        status = "unknown"
    elif failed or gd.get("converged") is False:
        status = "not good enough"
    else:
        status = "good"
    return {"status": status, "checks": [{"name": n, "value": v, "threshold": t, "ok": bool(v < t)}
                                         for n, v, t in checks]}


def verdict_sentence(d: dict) -> tuple[str, str]:
    """The verdict's status and its sentence (plain text: the HTML escapes it) from :func:`report_data`.

    Examples
    --------
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> verdict_sentence(report_data(geometry_to_dict(section7_geometry())))[1][:40]
    'The geometry file holds no residuals: no'
    """
    v = d["verdict"]
    u = d["unit"]
    rms, worst = d["rms"], d["worst"]
    if rms is None:
        return "unknown", "The geometry file holds no residuals: nothing can be said about the fit."
    base = (f"RMS reprojection error {format_number(rms, '.3g')} {u}, worst {format_number(worst, '.3g')} {u} over "
            f"{d['n_markers'] - len(d['outliers'])} markers kept ({len(d['outliers'])} outlier(s) left out)")
    if v["status"] == "unknown":
        return "unknown", (base + ". No detector given (give the scan, or --shape and --pixel-pitch-mm): the "
                           "verdict needs the residuals in pixels.")
    parts = [f"{c['name']} {format_number(c['value'], '.3g')} px {'<' if c['ok'] else chr(0x2265)} "
             f"{format_number(c['threshold'], 'g')} px" for c in v["checks"]]
    if d.get("converged") is False:
        parts.append("the refinement did not converge")
    word = "GOOD ENOUGH" if v["status"] == "good" else "NOT GOOD ENOUGH"
    return v["status"], f"{word} for this detector: {base}; " + "; ".join(parts) + "."


def _localisation(gd: dict, meas, det) -> dict:
    """The localisation precision of the measurements (``quality.std_px``) and the noise from the residuals."""
    stds, by_label = [], {}
    if meas is not None:
        for v in meas.views:
            for lab, q in (v.extra.get("quality") or {}).items():
                s = q.get("std_px") if isinstance(q, dict) else None
                vals = [x for x in (s if isinstance(s, list) else [s]) if finite_or_none(x) is not None]
                stds += vals
                by_label.setdefault(lab, []).extend(vals)
    noise = finite_or_none(gd.get("noise_sigma_mm"))
    return {"n": len(stds),
            "median_px": float(np.median(stds)) if stds else None,
            "p90_px": float(np.percentile(stds, 90)) if stds else None,
            "max_px": float(np.max(stds)) if stds else None,
            "by_label": {k: float(np.median(v)) for k, v in sorted(by_label.items()) if v},
            "noise_sigma_mm": noise,
            "noise_sigma_px": (noise / math.sqrt(det.pitch_col * det.pitch_row)
                               if noise is not None and det else None)}


def _mip(scan, max_images: int):
    """Minimum-intensity projection (marker shadows are dark) of a subsample of the scan's images."""
    n = len(scan.images)
    idx = sorted(set(np.linspace(0, n - 1, min(n, max_images)).round().astype(int).tolist()))
    img = None
    for i in idx:
        a = read_image(scan.images[i].file, scan.detector.shape)
        img = a if img is None else np.minimum(img, a)
    return img, len(idx)


def _tracks(scan, meas, pts, g, max_images: int) -> dict:
    """The marker tracks over the scan: a minimum-intensity projection, measured and predicted positions."""
    img, n_read = _mip(scan, max_images)
    measured = {}
    if meas is not None:
        for v in sorted(meas.views, key=lambda v: v.angle_deg):
            for lab, uv in v.markers.items():
                measured.setdefault(lab, []).append(scan.detector.uv_to_px(np.asarray(uv, dtype=float)))
    predicted = {}
    if pts is not None:
        a_s = sorted({im.angle_deg for im in scan.images})
        dense = np.unique(np.concatenate([np.arange(0, 360, 2.0), a_s])) if len(a_s) > 1 else np.array(a_s)
        labels = list(pts)
        try:
            P = g.project(np.array([pts[k] for k in labels]), np.radians(dense))
            for i, lab in enumerate(labels):
                predicted[lab] = scan.detector.uv_to_px(P[:, i])
        except ConecalError:
            predicted = {}
    return {"image": img, "n_images": n_read, "n_total": len(scan.images), "measured": measured,
            "predicted": predicted}
