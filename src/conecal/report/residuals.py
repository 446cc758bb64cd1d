"""The residuals a report shows: per marker on the detector, per view, the outliers, in pixels when it can.

:func:`residual_data` reads the geometry file's ``per_marker_residuals_mm`` and ``outliers`` and
places each residual where the marker was measured (the measurements) or where the geometry
predicts it (the phantom's points, from the file or the scan).
"""

from __future__ import annotations

import math

import numpy as np

from conecal.numerics import finite_or_none

__all__ = ["phantom_points", "residual_data"]


def phantom_points(gd: dict, phantom=None):
    """Marker points in Oxyz at stage angle 0 (no shift), from the file or the phantom, or None.

    Examples
    --------
    >>> phantom_points({"point_mm": [1.0, 2.0, 3.0]})["p"].tolist()
    [1.0, 2.0, 3.0]
    """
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


def residual_data(gd: dict, g, det, meas, scan, pts, notes: list) -> dict:
    """The residuals, per view, marker counts, RMS / worst residual and outliers of a report.

    Parameters
    ----------
    gd : dict
        The ``conecal/geometry@1`` object; ``g`` its ScannerGeometry.
    det : DetectorGrid or None
        Residuals in pixels with it, in mm without.
    meas, scan : Measurements, Scan or None
        Where the markers were (and the stage angles).
    pts : dict or None
        The phantom's points (:func:`phantom_points`), for positions predicted by the geometry.
    notes : list
        Notes on the inputs are appended here.

    Returns
    -------
    dict with ``unit``, ``residuals``, ``per_view``, ``n_markers``, ``rms``, ``worst``,
    ``rms_all_mm`` and ``outliers``.

    Examples
    --------
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> g = section7_geometry()
    >>> gd = dict(geometry_to_dict(g), per_marker_residuals_mm=[{"a": [0.003, 0.004]}])
    >>> r = residual_data(gd, g, None, None, None, None, [])
    >>> r["unit"], round(r["rms"], 6)
    ('mm', 0.005)
    """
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
    d = {"unit": "px" if det else "mm"}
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
    return d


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


def _outlier_row(o: dict, det) -> dict:
    """One outlier of the geometry file, its residual also in pixels when the detector is known."""
    r_mm = finite_or_none(o.get("residual_mm"))
    return {"view": o.get("view"), "angle_deg": o.get("angle_deg"), "label": o.get("label"),
            "residual_mm": r_mm, "residual_px": (r_mm / math.sqrt(det.pitch_col * det.pitch_row)
                                                 if det and r_mm is not None else None),
            "residual_sigma": finite_or_none(o.get("residual_sigma"))}
