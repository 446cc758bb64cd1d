"""A calibration report to share: one self-contained HTML file (or a PNG page, or a PDF).

:func:`report_data` gathers what a colleague or a service engineer needs to judge a
calibration from a ``conecal/geometry@1`` object (and, when given, the measurements, the scan,
a previous calibration and the scanner's history); :func:`write_report` writes it. The HTML
file holds every figure as an embedded PNG (``data:image/png;base64``), inline CSS and no
script, and refers to nothing outside itself: it opens in any browser, offline, as an e-mail
attachment. Every string from the inputs is escaped (:func:`html.escape`), and control
characters (NUL, ESC, BEL, ...: HTML allows none of them) are shown as ``\x1b``.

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
  corners over a turn, :func:`conecal.report.adjust.edge_displacement_px`), is below 0.25 px:
  a ray misplaced by a quarter pixel at most keeps a reconstruction's resolution (the same
  tolerance as ``conecal adjust``);
* the refinement converged.

Examples
--------
>>> import tempfile, os
>>> from conecal.io.formats import geometry_to_dict
>>> from conecal.model.section7 import section7_geometry
>>> from conecal.report.html import write_report
>>> p = write_report(os.path.join(tempfile.mkdtemp(), "r.html"), geometry_to_dict(section7_geometry()))
>>> p.read_text().startswith("<!DOCTYPE html>")
True
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import math
import platform
import re
import shlex
from pathlib import Path

import numpy as np

from conecal import __version__
from conecal.errors import ConecalError
from conecal.io.formats import geometry_from_dict, geometry_to_dict, load_measurements
from conecal.io.jsonfile import read_json
from conecal.io.safe import write_atomic, write_text_atomic
from conecal.io.text import visible_controls
from conecal.io.scan import detector_from_spec, load_scan, read_image
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import PARAMETERS, STD_KEYS
from conecal.numerics import finite_or_none
from conecal.report import figures as F
from conecal.report.adjust import (
    adjustment_plan,
    compare_geometries,
    edge_pixels,
    format_adjustment,
)
from conecal.report.figures import figure_png
from conecal.report.history import drift_flags, hash_inputs, list_calibrations

__all__ = ["THRESHOLDS", "SECTIONS", "DEGENERATE_R", "report_data", "write_report", "render_html", "correlation_of"]

#: Thresholds of the verdict (see the module's docstring for why).
THRESHOLDS = {"rms_px": 0.1, "worst_px": 0.5, "edge_uncertainty_px": 0.25}

#: |r| above which two parameters are named near-degenerate.
DEGENERATE_R = 0.99

#: The sections of the HTML report, by element id, in order.
SECTIONS = ("verdict", "parameters", "residuals", "per-view", "outliers", "localisation", "correlation", "adjustment",
            "tracks", "history", "provenance")

_TITLES = {"verdict": "Verdict", "parameters": "Parameters", "residuals": "Residuals on the detector",
           "per-view": "Residual per view", "outliers": "Outliers", "localisation": "Localisation precision",
           "correlation": "Parameter correlation", "adjustment": "Adjustment guide",
           "tracks": "Marker tracks over the scan", "history": "Calibration history", "provenance": "Provenance"}

_COV_NAMES = {"beta_deg": "beta_deg", "gamma_deg": "gamma_deg", "source_mm[0]": "Fx_mm", "source_mm[1]": "Fy_mm",
              "source_mm[2]": "Fz_mm", "detector_ref_mm[0]": "Rx_mm", "detector_ref_mm[1]": "Ry_mm",
              "detector_ref_mm[2]": "Rz_mm", "sdd_mm": "D_mm", "principal_point_mm[0]": "Pu_mm",
              "principal_point_mm[1]": "Pv_mm", "phantom_center_mm[0]": "x0_mm", "phantom_center_mm[1]": "y0_mm",
              "phantom_center_mm[2]": "z0_mm", "shift_direction[0]": "ex", "shift_direction[1]": "ey",
              "shift_direction[2]": "ez"}

#: Omega's names (compare_geometries' effects) as reported names.
_OMEGA_TO_REPORTED = {"beta_rad": "beta_deg", "gamma_rad": "gamma_deg", "Fx_mm": "Fx_mm", "Fy_mm": "Fy_mm",
                      "D_mm": "D_mm", "Pu_mm": "Pu_mm", "Pv_mm": "Pv_mm"}
_OMEGA_COV = ("beta_deg", "gamma_deg", "source_mm[0]", "source_mm[1]", "sdd_mm", "principal_point_mm[0]",
              "principal_point_mm[1]")


# -- inputs ------------------------------------------------------------------------------------------


def _as_geometry_dict(obj, what="geometry"):

    if obj is None:
        return None, None
    if isinstance(obj, ScannerGeometry):
        return geometry_to_dict(obj), None
    if isinstance(obj, dict):
        return obj, None
    return read_json(obj, f"{what} file"), str(obj)


def _as_measurements(obj):

    if obj is None or not isinstance(obj, (str, Path)):
        return obj, None
    return load_measurements(obj), str(obj)


def _as_scan(obj):

    if obj is None or not isinstance(obj, (str, Path)):
        return obj, None
    return load_scan(obj), str(obj)


def _param_value(gd: dict, g, name: str):
    if name in ("x0_mm", "y0_mm", "z0_mm"):
        c = gd.get("phantom_center_mm")
        return finite_or_none(c[("x0_mm", "y0_mm", "z0_mm").index(name)]) if isinstance(c, list) and len(c) == 3 else None
    return float(g.parameters()[name])


def _block_value(block, name):
    if not isinstance(block, dict):
        return None
    key, i = STD_KEYS[name]
    try:
        return finite_or_none(block[key] if i is None else block[key][i])
    except (KeyError, IndexError, TypeError):
        return None


def correlation_of(geometry_dict: dict):
    """The parameter correlation matrix of a geometry, with names, and its near-degenerate pairs.

    Uses ``correlation`` when the file holds it (a matrix in ``covariance_order``, or
    ``{"names"/"order", "matrix"}``), else computes it from ``covariance``; parameters of zero
    variance (held fixed, or ``source_mm[2]`` which is 0 by definition) are left out.

    Returns
    -------
    (matrix, names, pairs) or None when the file has no covariance.
    ``pairs`` lists ``(name_a, name_b, r)`` with ``|r| > DEGENERATE_R``, largest first.

    Examples
    --------
    >>> m, names, pairs = correlation_of({"covariance": [[1, 0.999], [0.999, 1]],
    ...                                   "covariance_order": ["source_mm[1]", "principal_point_mm[0]"]})
    >>> names, pairs
    (['Fy_mm', 'Pu_mm'], [('Fy_mm', 'Pu_mm', 0.999)])
    """
    order = geometry_dict.get("covariance_order")
    corr = geometry_dict.get("correlation")
    R = None
    if isinstance(corr, dict) and "matrix" in corr:
        R = np.asarray(corr["matrix"], dtype=float)
        order = corr.get("names") or corr.get("order") or order
    elif isinstance(corr, list) and order and len(corr) == len(order):
        R = np.asarray(corr, dtype=float)
    keep = None
    if R is None:
        C = geometry_dict.get("covariance")
        if C is None or not order:
            return None
        C = np.asarray(C, dtype=float)
        if C.ndim != 2 or C.shape[0] != C.shape[1] or C.shape[0] != len(order):
            return None
        s = np.sqrt(np.clip(np.diag(C), 0, None))
        keep = s > 0
        R = C[np.ix_(keep, keep)] / np.outer(s[keep], s[keep])
        order = [n for n, k in zip(order, keep) if k]
    else:
        ok = np.all(np.isfinite(R), axis=0)
        R = R[np.ix_(ok, ok)]
        order = [n for n, k in zip(order, ok) if k]
    R = np.clip(R, -1.0, 1.0)
    names = [_COV_NAMES.get(n, n) for n in order]
    pairs = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(R[i, j]) > DEGENERATE_R:
                pairs.append((names[i], names[j], float(R[i, j])))
    pairs.sort(key=lambda t: -abs(t[2]))
    return R, names, pairs


def _edge_uncertainty_px(gd: dict, g, det, n_draws: int = 4000, seed: int = 0):
    """95th percentile of the largest edge displacement over draws of Omega from the covariance.

    The same points as :func:`conecal.report.adjust.edge_displacement_px` (the detector's edges,
    corners and centre, on the plane through the axis), at 12 angles; the displacement is
    linear in the parameters' errors (a Jacobian by finite differences), so the draws are cheap.
    """

    order = gd.get("covariance_order")
    C = gd.get("covariance")
    if det is None or not order or C is None or not all(n in order for n in _OMEGA_COV):
        return None
    C = np.asarray(C, dtype=float)
    idx = [order.index(n) for n in _OMEGA_COV]
    scale = np.array([math.pi / 180, math.pi / 180, 1, 1, 1, 1, 1])
    S = C[np.ix_(idx, idx)] * np.outer(scale, scale)
    w, V = np.linalg.eigh((S + S.T) / 2)
    L = V * np.sqrt(np.clip(w, 0, None))
    px = edge_pixels(det)
    pose = g.pose(0.0)
    pts = det.pixel_position(pose, px[:, 0], px[:, 1])
    F = pose.source_mm
    n = np.array([F[0], F[1], 0.0]) / math.hypot(F[0], F[1])
    X = F + (-(F @ n) / ((pts - F) @ n))[:, None] * (pts - F)
    ang = np.radians(np.arange(0, 360, 30.0))
    om = g.omega
    base = det.uv_to_px(g.project(X, ang))
    J = []
    for i in range(7):
        h = 1e-7 if i < 2 else 1e-5
        o = om.copy()
        o[i] += h
        J.append((det.uv_to_px(ScannerGeometry.from_omega_vector(o).project(X, ang)) - base) / h)
    J = np.stack(J, -1)  # (angles, points, 2, 7)
    delta = L @ np.random.default_rng(seed).standard_normal((7, n_draws))
    d = np.linalg.norm(np.einsum("apcj,jn->apcn", J, delta), axis=2)
    return float(np.percentile(d.reshape(-1, n_draws).max(0), 95))


def _phantom_points(gd: dict, phantom=None):
    """Marker points in Oxyz at stage angle 0 (no shift), from the file or the phantom, or None."""
    c, A = gd.get("phantom_center_mm"), gd.get("phantom_orientation")
    if isinstance(gd.get("point_mm"), list):
        return {"p": np.asarray(gd["point_mm"], dtype=float)}
    if c is None or A is None:
        return None
    c, A = np.asarray(c, dtype=float), np.asarray(A, dtype=float)
    pts = gd.get("phantom_points_mm")
    if isinstance(pts, dict) and pts:
        return {k: c + A @ np.asarray(v, dtype=float) for k, v in pts.items()}
    if phantom is not None and getattr(phantom, "kind", None) in ("octahedron", "points"):
        return {k: np.asarray(v) for k, v in phantom.points_mm(c, A).items()}
    return None


def _mip(scan, max_images: int):
    """Minimum-intensity projection (marker shadows are dark) of a subsample of the scan's images."""

    n = len(scan.images)
    idx = sorted(set(np.linspace(0, n - 1, min(n, max_images)).round().astype(int).tolist()))
    img = None
    for i in idx:
        a = read_image(scan.images[i].file, scan.detector.shape)
        img = a if img is None else np.minimum(img, a)
    return img, len(idx)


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

    gd, _ = _as_geometry_dict(geometry_dict)
    meas, _ = _as_measurements(measurements)
    scan, _ = _as_scan(scan)
    prev, _ = _as_geometry_dict(compare, "previous geometry")
    g = geometry_from_dict(gd, "geometry")
    det, det_src = _report_detector(gd, scan, detector)
    notes = []
    d = {"geometry": g, "geometry_dict": gd, "detector": det, "detector_source": det_src, "notes": notes,
         "tolerance_px": float(tolerance_px), "method": gd.get("method"), "warnings": list(gd.get("warnings") or []),
         "converged": gd.get("converged")}
    pts = _phantom_points(gd, (meas.phantom if meas is not None else None) or (scan.phantom if scan else None))
    _add_residuals(d, gd, g, det, meas, scan, pts, notes)
    refs = _references(gd, g, det, scan, prev, notes)
    d["parameters"] = _parameter_rows(gd, g, refs)
    d["references"] = refs
    d["edge_uncertainty_px"] = _edge_uncertainty_px(gd, g, det)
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


def _view_angles(meas, scan, n_views: int, notes: list):
    """The stage angles and shifts of the residuals' views (from the measurements or the scan), or None, None."""
    angles = shifts = None
    if meas is not None:
        if len(meas.views) == n_views:
            angles = [v.angle_deg for v in meas.views]
            shifts = [v.shift_mm for v in meas.views]
        else:
            notes.append(f"the measurements hold {len(meas.views)} views, the geometry's residuals {n_views}: "
                         "the measurements are not the ones of this calibration and are not used for the residuals")
    if angles is None and scan is not None:
        a_s = []
        for im in scan.images:
            if (im.angle_deg, im.shift_mm) not in a_s:
                a_s.append((im.angle_deg, im.shift_mm))
        if len(a_s) == n_views:
            angles, shifts = [a for a, _ in a_s], [s for _, s in a_s]
    return angles, shifts


def _collect_residuals(res: list, bad: set, det, meas, angles, pred_uv):
    """Per marker kept: position, residual vector (px or mm) and angle; the outliers' positions; RMS per view."""
    pc = det.pitch_col if det else None
    pr = det.pitch_row if det else None

    def to_unit(dd):  # (du, dv) mm -> (d col, d row) px, or (du, dv) mm
        return (dd[0] / pc, -dd[1] / pr) if det else (dd[0], dd[1])

    positions, vectors, vec_angles, out_pos, per_view = [], [], [], [], []
    for k, r in enumerate(res):
        sq = []
        for lab, dd in (r or {}).items():
            dd = np.asarray(dd, dtype=float)
            uv = None
            if meas is not None and angles is not None and lab in meas.views[k].markers:
                uv = np.asarray(meas.views[k].markers[lab], dtype=float)
            elif pred_uv is not None and lab in pred_uv[k]:
                uv = pred_uv[k][lab] + dd
            if uv is not None:
                uv_pos = det.uv_to_px(uv)[::-1] if det else uv  # (col, row) or (u, v)
            if (k, lab) in bad:
                if uv is not None:
                    out_pos.append(uv_pos)
                continue
            vectors.append(to_unit(dd))
            sq.append(float(np.sum(np.square(to_unit(dd)))))
            vec_angles.append(angles[k] if angles is not None else k)
            if uv is not None:
                positions.append(uv_pos)
        per_view.append(math.sqrt(np.mean(sq)) if sq else float("nan"))
    return positions, vectors, vec_angles, out_pos, per_view


def _add_residuals(d: dict, gd: dict, g, det, meas, scan, pts, notes: list) -> None:
    """Fill ``d``'s residuals, per view, marker counts, RMS / worst residual and outliers."""
    res = gd.get("per_marker_residuals_mm") or []
    angles, shifts = _view_angles(meas, scan, len(res), notes)
    out = [o for o in gd.get("outliers") or [] if isinstance(o, dict)]
    bad = {(o.get("view"), o.get("label")) for o in out}
    pred_uv = None
    if meas is None and pts is not None and angles is not None:
        labels = list(pts)
        P = g.project(np.array([pts[k] for k in labels]), np.radians(angles), shifts, gd.get("shift_direction"))
        pred_uv = [dict(zip(labels, P[k])) for k in range(len(angles))]
    positions, vectors, vec_angles, out_pos, per_view = _collect_residuals(res, bad, det, meas, angles, pred_uv)
    vectors = np.array(vectors, dtype=float).reshape(-1, 2)
    norms = np.linalg.norm(vectors, axis=1)
    d["unit"] = "px" if det else "mm"
    d["residuals"] = {"positions": np.array(positions).reshape(-1, 2) if len(positions) == len(vectors) and positions
                      else None, "vectors": vectors, "angles": vec_angles, "outlier_positions": out_pos,
                      "from": "measured positions" if meas is not None and angles is not None else
                      ("positions predicted by the geometry" if pred_uv is not None else None)}
    d["per_view"] = {"angles": angles, "rms": per_view,
                     "outlier_angles": sorted({o.get("angle_deg") for o in out if finite_or_none(o.get("angle_deg")) is not None})}
    d["n_markers"] = int(norms.size + len(out))
    d["rms"] = float(np.sqrt(np.mean(norms**2))) if norms.size else finite_or_none(gd.get("rms_reprojection_mm"))
    d["worst"] = float(norms.max()) if norms.size else finite_or_none(gd.get("max_reprojection_mm"))
    if not norms.size and d["rms"] is not None and det:
        p = math.sqrt(det.pitch_col * det.pitch_row)
        d["rms"], d["worst"] = d["rms"] / p, (d["worst"] / p if d["worst"] is not None else None)
    d["rms_all_mm"] = finite_or_none(gd.get("rms_reprojection_mm"))
    d["outliers"] = [_outlier_row(o, det) for o in out]


def _outlier_row(o: dict, det) -> dict:
    """One outlier of the geometry file, its residual also in pixels when the detector is known."""
    r_mm = finite_or_none(o.get("residual_mm"))
    return {"view": o.get("view"), "angle_deg": o.get("angle_deg"), "label": o.get("label"),
            "residual_mm": r_mm, "residual_px": (r_mm / math.sqrt(det.pitch_col * det.pitch_row)
                                                 if det and r_mm is not None else None),
            "residual_sigma": finite_or_none(o.get("residual_sigma"))}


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
            item["effect_px"] = {_OMEGA_TO_REPORTED[k]: v for k, v in c["effect_of_each_px"].items()}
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


# -- figures ----------------------------------------------------------------------------------------


def _figures(d: dict) -> dict:
    """Matplotlib figures by section id (only the sections with data)."""

    figs = {}
    r = d["residuals"]
    unit = d["unit"]
    det = d["detector"]
    pp = None
    if r["positions"] is not None:
        ppmm = d["geometry"].principal_point_mm
        pp = det.uv_to_px(ppmm)[::-1] if det else ppmm
    if len(r["vectors"]):
        figs["residuals"] = F.residual_arrows_figure(
            r["positions"], r["vectors"], r["angles"], r["outlier_positions"] if r["positions"] is not None else None,
            detector=det, principal_point=pp, unit=unit)
    pv = d["per_view"]
    if pv["rms"]:
        th = {f"RMS threshold {THRESHOLDS['rms_px']:g} px": THRESHOLDS["rms_px"]} if unit == "px" else None
        figs["per-view"] = F.per_view_figure(pv["angles"], pv["rms"], pv["outlier_angles"] if pv["angles"] else (),
                                             unit=unit, thresholds=th)
    if d["correlation"] is not None:
        figs["correlation"] = F.correlation_figure(d["correlation"]["matrix"], d["correlation"]["names"], DEGENERATE_R)
    t = d["tracks"]
    if t is not None:
        figs["tracks"] = F.tracks_figure(t["image"], t["measured"], t["predicted"],
                                         f"marker tracks over the minimum-intensity projection of {t['n_images']} of "
                                         f"{t['n_total']} images")
    h = d["history"]
    if h is not None and h["records"]:
        figs["history"] = F.history_figure(h["records"], h["flags"])
    return figs


# -- HTML -------------------------------------------------------------------------------------------

_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;margin:1.5em auto;padding:0 1em;
color:#222;line-height:1.4}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}td,th{border:1px solid #ddd;padding:.2em .5em;
text-align:right}th{background:#f4f4f4}td.l,th.l{text-align:left}
.good{color:#0a6b0a;font-weight:bold}.bad{color:#b00;font-weight:bold}.unknown{color:#a60;font-weight:bold}
.verdict{font-size:1.15em;padding:.6em;border:2px solid #ccc;border-radius:6px}
pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.85em}img{max-width:100%}.note{color:#555}
"""


def _e(x) -> str:
    return html.escape(visible_controls(str(x)), quote=True)


def _n(x, fmt=".4g", none="&mdash;") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return _e(format(x, fmt))


def _img(fig, alt: str, dpi: int = 90) -> str:

    data = base64.b64encode(figure_png(fig, dpi)).decode("ascii")
    return f'<p><img src="data:image/png;base64,{data}" alt="{_e(alt)}"></p>'


def _table(head, rows, left=()) -> str:
    h = "".join(f'<th class="l">{_e(c)}</th>' if i in left else f"<th>{_e(c)}</th>" for i, c in enumerate(head))
    body = "".join("<tr>" + "".join(f'<td class="l">{c}</td>' if i in left else f"<td>{c}</td>" for i, c in enumerate(r))
                   + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _section(sid: str, body: str) -> str:
    return f'<section id="{_e(sid)}">\n<h2>{_e(_TITLES[sid])}</h2>\n{body}\n</section>\n'


def _verdict_sentence(d: dict) -> tuple[str, str]:
    v = d["verdict"]
    u = d["unit"]
    rms, worst = d["rms"], d["worst"]
    if rms is None:
        return "unknown", "The geometry file holds no residuals: nothing can be said about the fit."
    base = (f"RMS reprojection error {_n(rms, '.3g')} {u}, worst {_n(worst, '.3g')} {u} over "
            f"{d['n_markers'] - len(d['outliers'])} markers kept ({len(d['outliers'])} outlier(s) left out)")
    if v["status"] == "unknown":
        return "unknown", (base + ". No detector given (give the scan, or --shape and --pixel-pitch-mm): the "
                           "verdict needs the residuals in pixels.")
    parts = [f"{c['name']} {_n(c['value'], '.3g')} px {'&lt;' if c['ok'] else '&ge;'} {_n(c['threshold'], 'g')} px"
             for c in v["checks"]]
    if d.get("converged") is False:
        parts.append("the refinement did not converge")
    word = "GOOD ENOUGH" if v["status"] == "good" else "NOT GOOD ENOUGH"
    return v["status"], f"{word} for this detector: {base}; " + "; ".join(parts) + "."


def render_html(d: dict, *, command=None, inputs=(), figures=None, title: str | None = None) -> str:
    """The report's HTML text from :func:`report_data` (figures embedded as base64 PNG).

    Examples
    --------
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> text = render_html(report_data(geometry_to_dict(section7_geometry())))
    >>> '<section id="verdict">' in text and "<script" not in text
    True
    """

    figs = _figures(d) if figures is None else figures
    status, body = _verdict_html(d)
    parts = [_section("verdict", body)]
    parts.append(_section("parameters", _parameters_html(d)))
    parts.append(_section("residuals", _residuals_html(d, figs)))
    parts.append(_section("per-view", _per_view_html(d, figs)))
    parts.append(_section("outliers", _outliers_html(d)))
    parts.append(_section("localisation", _localisation_html(d)))
    parts.append(_section("correlation", _correlation_html(d, figs)))
    parts.append(_section("adjustment", _adjustment_html(d)))
    parts.append(_section("tracks", _tracks_html(d, figs)))
    parts.append(_section("history", _history_html(d, figs)))
    parts.append(_section("provenance", _provenance_html(command, inputs)))
    title = title or f"conecal calibration report: {status}"
    return visible_controls("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
                             "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
                             f"<title>{_e(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n<h1>{_e(title)}</h1>\n"
                             + "".join(parts) + "</body>\n</html>\n")  # and any that reached the page unescaped


def _verdict_html(d: dict) -> tuple[str, str]:
    """The verdict section's body: the status, its reasons, the detector, the method, warnings and notes."""
    det = d["detector"]
    status, sentence = _verdict_sentence(d)
    cls = {"good": "good", "not good enough": "bad"}.get(status, "unknown")
    body = f'<p class="verdict"><span class="{cls}">{_e(status.upper())}</span> &mdash; {sentence}</p>'
    body += (f"<p class='note'>Thresholds: RMS &lt; {THRESHOLDS['rms_px']:g} px and worst &lt; "
             f"{THRESHOLDS['worst_px']:g} px for the markers kept, geometry uncertainty at the detector edge (95 %) "
             f"&lt; {THRESHOLDS['edge_uncertainty_px']:g} px. Why: markers are localised to about 0.05&ndash;0.1 px, "
             "so larger residuals mean the scanner model does not describe the scan (mislabelled or moving markers, "
             "stage wobble, a bent phantom, a wrong pixel pitch) and the parameters are biased beyond their "
             "standard deviations; a ray misplaced by at most a quarter pixel at the detector edge keeps the "
             "reconstruction's resolution (the tolerance of <code>conecal adjust</code>).</p>")
    if det is not None:
        body += (f"<p>Detector ({_e(d['detector_source'])}): {det.shape[0]} &times; {det.shape[1]} pixels of "
                 f"{_n(det.pitch_row, 'g')} &times; {_n(det.pitch_col, 'g')} mm, reference pixel "
                 f"({_n(det.reference_px[0], 'g')}, {_n(det.reference_px[1], 'g')}).</p>")
    body += f"<p>Method: {_e(d['method'] or 'not stated')}"
    if d["rms_all_mm"] is not None:
        body += f"; RMS with the outliers: {_n(d['rms_all_mm'] * 1e3, '.3g')} &micro;m"
    body += ".</p>"
    if d["warnings"]:
        body += "<p>Warnings of the calibration:</p><ul>" + "".join(f"<li>{_e(w)}</li>" for w in d["warnings"]) + "</ul>"
    if d["notes"]:
        body += "<p>Notes on the inputs:</p><ul>" + "".join(f"<li>{_e(w)}</li>" for w in d["notes"]) + "</ul>"
    return status, body


def _parameters_html(d: dict) -> str:
    """The parameters section's body: the table with the references, and their total effect."""
    head = ["parameter", "value", "std", "95 % interval"]
    for ref in d["references"]:
        head += [f"{ref['name']}", f"value - {ref['name']}", "at the edge (px)"]
    rows = []
    for r in d["parameters"]:
        lo_hi = (f"[{_n(r['value'] - r['ci95'], '.5f')}, {_n(r['value'] + r['ci95'], '.5f')}]"
                 if r["ci95"] is not None else "&mdash;")
        row = [_e(r["parameter"]), _n(r["value"], ".5f"), "held" if r.get("held") else _n(r["std"], ".2g"), lo_hi]
        for x in r["refs"]:
            row += [_n(x["value"], ".5f"), _n(x["difference"], "+.5f"), _n(x["effect_px"], ".3f")]
        rows.append(row)
    body = _table(head, rows, left=(0,))
    body += ("<p class='note'>Units: degrees for beta and gamma, mm otherwise; x0, y0, z0 is the phantom centre. "
             "&ldquo;At the edge&rdquo;: how far (px) points at the detector's edges and corners move over a turn "
             "when this one parameter of the reference is replaced by the calibrated value; R follows from the "
             "other parameters and has no effect of its own.</p>")
    for ref in d["references"]:
        if ref["total_px"] is not None:
            body += (f"<p>All differences from {_e(ref['source'])} together move points at the detector edge by up "
                     f"to <b>{_n(ref['total_px'], '.3f')} px</b> over a turn.</p>")
        else:
            body += f"<p>Compared with {_e(ref['source'])}; no detector, so no effect in pixels.</p>"
    if not d["references"]:
        body += ("<p class='note'>No nominal geometry (key <code>nominal</code> of the geometry or the scan) and no "
                 "previous calibration (<code>--compare</code>) given: no differences shown.</p>")
    return body


def _residuals_html(d: dict, figs: dict) -> str:
    """The residuals section's body: the arrows on the detector."""
    r = d["residuals"]
    if "residuals" in figs:
        src = r["from"] or "no positions"
        body = _img(figs.pop("residuals"), "residual arrows on the detector")
        body += f"<p class='note'>Arrows at the {_e(src)}; colour: stage angle; outliers as red crosses.</p>"
    else:
        body = "<p>The geometry file holds no per-marker residuals.</p>"
    return body


def _per_view_html(d: dict, figs: dict) -> str:
    """The per-view section's body: the RMS residual against the stage angle."""
    body = (_img(figs.pop("per-view"), "residual per view against the stage angle") if "per-view" in figs
            else "<p>No per-view residuals.</p>")
    if d["per_view"]["angles"] is None and d["per_view"]["rms"]:
        body += "<p class='note'>Stage angles unknown (give the measurements or the scan): plotted against the view.</p>"
    return body


def _outliers_html(d: dict) -> str:
    """The outliers section's body: the markers left out of the fit."""
    if d["outliers"]:
        rows = [[_e(o["view"]), _n(o["angle_deg"], "g"), _e(o["label"]), _n(o["residual_mm"], ".4g"),
                 _n(o["residual_px"], ".3g"), _n(o["residual_sigma"], ".3g")] for o in d["outliers"]]
        body = (f"<p>{len(d['outliers'])} marker(s) left out of the fit:</p>"
                + _table(["view", "angle (deg)", "label", "residual (mm)", "residual (px)", "robust sigmas"], rows, (2,)))
    else:
        body = "<p>No marker was left out as an outlier.</p>"
    return body


def _localisation_html(d: dict) -> str:
    """The localisation section's body: the markers' localisation precision and the noise."""
    lo = d["localisation"]
    if lo["n"]:
        body = (f"<p>Marker localisation (the measurements' <code>quality.std_px</code>, {lo['n']} coordinates): "
                f"median {_n(lo['median_px'], '.3g')} px, 90th percentile {_n(lo['p90_px'], '.3g')} px, "
                f"largest {_n(lo['max_px'], '.3g')} px.</p>")
        body += _table(["marker", "median std (px)"], [[_e(k), _n(v, ".3g")] for k, v in lo["by_label"].items()], (0,))
    else:
        body = ("<p>The measurements carry no localisation precision (measurements written by <code>conecal "
                "detect</code> do, in <code>quality.std_px</code>).</p>")
    if lo["noise_sigma_mm"] is not None:
        body += (f"<p>Noise per coordinate estimated from the residuals: {_n(lo['noise_sigma_mm'] * 1e3, '.3g')} &micro;m"
                 + (f" = {_n(lo['noise_sigma_px'], '.3g')} px" if lo["noise_sigma_px"] is not None else "") + ".</p>")
    return body


def _correlation_html(d: dict, figs: dict) -> str:
    """The correlation section's body: the matrix and the near-degenerate pairs."""
    c = d["correlation"]
    if c is not None:
        body = _img(figs.pop("correlation"), "parameter correlation matrix")
        if c["pairs"]:
            body += (f"<p>Near-degenerate pairs (|r| &gt; {DEGENERATE_R:g}): the data hardly tell them apart; a "
                     "change of one is taken up by the other.</p>"
                     + _table(["parameter", "parameter", "r"], [[_e(a), _e(b), _n(v, "+.4f")] for a, b, v in c["pairs"]],
                              (0, 1)))
        else:
            body += f"<p>No pair of parameters with |r| &gt; {DEGENERATE_R:g}.</p>"
    else:
        body = "<p>The geometry file has no covariance (an analytic result): no correlations.</p>"
    dp = d.get("degenerate_parameters")
    if dp:
        body += f"<p>Parameters the calibration names degenerate: {_e(', '.join(map(str, dp)) if isinstance(dp, list) else dp)}.</p>"
    return body


def _adjustment_html(d: dict) -> str:
    """The adjustment section's body: the steps of the adjustment guide."""
    a = d["adjustment"]
    if a is not None:
        rows = []
        for k, s in enumerate(a["steps"][:-1], 1):
            rows.append([str(k), _e(s["parameter"]), _n(s["value"], "+.4f"), _n(s.get("std"), ".2g"),
                         _n(s["effect_px"], ".3f"), "<b>ADJUST</b>" if s["matters"] else "ok",
                         _e(s["action"]) if s["matters"] else ""])
        body = _table(["step", "parameter", "value", "std", "at the edge (px)", "", "what to do"], rows, (1, 6))
        body += (f"<p>All together: {_n(a['steps'][-1]['effect_px'], '.3f')} px at the detector edge from the ideal "
                 f"alignment; steps below {d['tolerance_px']:g} px are marked ok. Ideal: beta = gamma = 0, the "
                 "source on the line through the axis perpendicular to the detector, that line through the detector "
                 "centre.</p>")
    else:
        body = "<p>No detector given: the adjustment guide needs it (give the scan, or --shape and --pixel-pitch-mm).</p>"
    return body


def _tracks_html(d: dict, figs: dict) -> str:
    """The tracks section's body: the marker tracks over the scan."""
    t = d["tracks"]
    if t is not None:
        body = _img(figs.pop("tracks"), "marker tracks over a minimum-intensity projection of the scan")
        body += ("<p class='note'>Minimum-intensity projection (marker shadows are dark) of "
                 f"{t['n_images']} of the scan's {t['n_total']} images; circles: measured positions, lines: the "
                 "calibrated geometry's prediction.</p>")
    else:
        body = "<p>No scan given (<code>--scan</code>): no image to draw the tracks on.</p>"
    return body


def _history_html(d: dict, figs: dict) -> str:
    """The history section's body: the plot and the table of the recorded calibrations."""
    h = d["history"]
    if h is not None:
        body = f"<p>History database {_e(h['path'])}" + (f", scanner {_e(h['scanner'])}" if h["scanner"] else "") + ".</p>"
        if h["records"]:
            body += _img(figs.pop("history"), "calibration history: every parameter over time")
            by_to = {f["to_id"]: f for f in h["flags"]}
            rows = []
            for rec in h["records"][-50:]:
                f = by_to.get(rec["id"])
                ch = "" if f is None else (_n(f["edge_px"], ".3f") if f["edge_px"] is not None else "no detector")
                flag = "" if f is None or f["exceeds"] is None else (
                    f"<b>DRIFT</b> ({_e(f['largest'][0])})" if f["exceeds"] else "ok")
                rows.append([str(rec["id"]), _e(rec["scanner"]), _e(rec["time_utc"][:19]), _n(rec["beta_deg"], ".4f"),
                             _n(rec["gamma_deg"], ".4f"), _n(rec["D_mm"], ".3f"), _n(rec["Pu_mm"], ".3f"),
                             _n(rec["Pv_mm"], ".3f"), ch, flag])
            body += _table(["id", "scanner", "time (UTC)", "beta", "gamma", "D", "Pu", "Pv",
                            "change at the edge (px)", f"tolerance {d['tolerance_px']:g} px"], rows, (1, 2))
        else:
            body += "<p>No calibration recorded.</p>"
    else:
        body = "<p>No history database given (<code>--history DB</code>).</p>"
    return body


def _provenance_html(command, inputs) -> str:
    """The provenance section's body: versions, time, command and the inputs' hashes."""
    if isinstance(command, (list, tuple)):
        command = shlex.join(str(x) for x in command)
    hashed = hash_inputs(inputs)
    rows = [[_e(i.get("path")), f"<code>{_e(i.get('sha256') or 'missing')}</code>", _n(i.get("bytes"), "d")]
            for i in hashed]
    body = (f"<p>conecal {_e(__version__)}, Python {_e(platform.python_version())}, report written "
            f"{_e(_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds'))}.</p>"
            f"<p>Command: <code>{_e(command) if command else 'not given (library call)'}</code></p>")
    body += (_table(["input", "SHA-256", "bytes"], rows, (0, 1)) if rows else "<p>No input files named.</p>")
    return body


# -- PNG and PDF --------------------------------------------------------------------------------------


def _summary_lines(d: dict, command=None) -> list[str]:
    _, sentence = _verdict_sentence(d)
    plain = html.unescape(re.sub("<[^>]+>", "", sentence))
    import textwrap

    lines = textwrap.wrap(plain, 70) + [""]
    lines.append(f"{'parameter':>10s} {'value':>12s} {'std':>9s}"
                 + "".join(f" {('- ' + r['name'])[:11]:>11s} {'px':>6s}" for r in d["references"]))
    for r in d["parameters"]:
        s = f"{r['parameter']:>10s} {r['value']:12.5f} {(format(r['std'], '9.2g') if r['std'] is not None else ''):>9s}"
        for x in r["refs"]:
            s += (f" {(format(x['difference'], '+11.5f') if x['difference'] is not None else ''):>11s}"
                  f" {(format(x['effect_px'], '6.3f') if x['effect_px'] is not None else ''):>6s}")
        lines.append(s)
    c = d["correlation"]
    if c and c["pairs"]:
        lines += ["", f"near-degenerate pairs (|r| > {DEGENERATE_R:g}):"]
        lines += [f"  {a} ~ {b}: r = {v:+.4f}" for a, b, v in c["pairs"][:6]]
    if d["outliers"]:
        lines += ["", f"outliers left out: {len(d['outliers'])}"]
    if command:
        lines += ["", "command: " + (shlex.join(map(str, command)) if isinstance(command, (list, tuple)) else command)]
    return lines


def _write_png(path, d, command):

    plt = F.pyplot()
    fig = plt.figure(figsize=(17, 10), layout="constrained")
    gs = fig.add_gridspec(2, 3, width_ratios=[1.3, 1.0, 1.0])
    r = d["residuals"]
    det = d["detector"]
    pp = None
    if r["positions"] is not None:
        ppmm = d["geometry"].principal_point_mm
        pp = det.uv_to_px(ppmm)[::-1] if det else ppmm
    ax = fig.add_subplot(gs[:, 0])
    if len(r["vectors"]):
        F.draw_residual_arrows(ax, r["positions"], r["vectors"], r["angles"],
                               r["outlier_positions"] if r["positions"] is not None else None, detector=det,
                               principal_point=pp, unit=d["unit"])
    else:
        ax.axis("off")
    ax = fig.add_subplot(gs[0, 1])
    if d["per_view"]["rms"]:
        F.draw_per_view(ax, d["per_view"]["angles"], d["per_view"]["rms"], d["per_view"]["outlier_angles"]
                        if d["per_view"]["angles"] else (), unit=d["unit"])
    else:
        ax.axis("off")
    ax = fig.add_subplot(gs[1, 1])
    if d["correlation"] is not None:
        F.draw_correlation(ax, d["correlation"]["matrix"], d["correlation"]["names"], DEGENERATE_R)
    else:
        ax.axis("off")
    ax = fig.add_subplot(gs[:, 2])
    ax.axis("off")
    ax.text(0, 1, "\n".join(_summary_lines(d, command)), va="top", family="monospace", fontsize=8)
    fig.suptitle(f"conecal calibration report: {d['verdict']['status']}")
    F.save_figure(fig, path)


def _write_pdf(path, d, command, inputs):
    from matplotlib.backends.backend_pdf import PdfPages


    plt = F.pyplot()
    figs = _figures(d)

    def text_page(lines, title):
        fig = plt.figure(figsize=(8.27, 11.69))
        fig.text(0.06, 0.96, title, fontsize=13, va="top")
        fig.text(0.06, 0.93, "\n".join(lines), va="top", family="monospace", fontsize=7)
        return fig

    def writer(tmp):
        with PdfPages(tmp) as pdf:
            pages = [text_page(_summary_lines(d, command), "conecal calibration report")]
            if d["adjustment"] is not None:
                import textwrap

                lines = []
                for ln in d["adjustment"]["text"].splitlines():
                    lines += textwrap.wrap(ln, 110, subsequent_indent="     ") or [""]
                pages.append(text_page(lines, "adjustment guide"))
            pages += [figs[k] for k in ("residuals", "per-view", "correlation", "tracks", "history") if k in figs]

            prov = [f"conecal {__version__}", f"written {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}",
                    ""] + [f"{i.get('path')}  sha256 {i.get('sha256')}" for i in hash_inputs(inputs)]
            pages.append(text_page(prov, "provenance"))
            for f in pages:
                pdf.savefig(f)
                plt.close(f)

    write_atomic(path, writer)


def write_report(path, geometry_dict, *, measurements=None, scan=None, compare=None, detector=None, command=None,
                 inputs=(), history=None, scanner=None, tolerance_px: float = 0.25, kind: str | None = None):
    """Write a calibration report; the extension picks the kind: ``.html``, ``.png`` or ``.pdf``.

    Parameters
    ----------
    path : str or Path
        ``.html`` / ``.htm``: one self-contained HTML file (figures embedded, no script, no
        external reference); ``.png``: a one-page figure (residuals, per view, correlation,
        parameters); ``.pdf``: several pages (summary, adjustment guide, every figure, provenance).
    geometry_dict : dict or path
        A ``conecal/geometry@1`` object.
    measurements, scan, compare, detector, history, scanner, tolerance_px
        See :func:`report_data`. Paths given here are added to ``inputs``.
    command : str or list of str, optional
        The command line, for the provenance.
    kind : {".html", ".htm", ".png", ".pdf"}, optional
        Overrides the extension (to write a temporary file of another name).
    inputs : iterable of paths
        Input files listed with their SHA-256 in the provenance.

    Returns
    -------
    Path
        The file written (atomically).

    Examples
    --------
    >>> import tempfile, os
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> from conecal.model.detector import DetectorGrid
    >>> p = write_report(os.path.join(tempfile.mkdtemp(), "r.html"), geometry_to_dict(section7_geometry()),
    ...                  detector=DetectorGrid.centred((1536, 1536), 0.1))
    >>> "Adjustment guide" in p.read_text()
    True
    """

    p = Path(path)
    kind = (kind or p.suffix).lower()
    if kind not in (".html", ".htm", ".png", ".pdf"):
        raise ConecalError(f"{p}: the report's extension picks its kind: .html, .png or .pdf (not {kind or 'none'!r})")
    names = [str(x) for x in inputs or ()]
    for x in (geometry_dict, measurements, scan, compare):
        if isinstance(x, (str, Path)) and str(x) not in names:
            names.append(str(x))
    d = report_data(geometry_dict, measurements=measurements, scan=scan, compare=compare, detector=detector,
                    history=history, scanner=scanner, tolerance_px=tolerance_px)
    if kind in (".html", ".htm"):
        return write_text_atomic(p, render_html(d, command=command, inputs=names))
    if kind == ".png":
        _write_png(p, d, command)
        return p
    _write_pdf(p, d, command, names)
    return p
