"""Reprojection residuals: how well a geometry and a phantom pose explain the measurements."""

from __future__ import annotations

import math

import numpy as np

from conecal.io.formats import geometry_to_dict
from conecal.model.geometry import ScannerGeometry

__all__ = ["predict_views", "reprojection_residuals", "summarize_residuals", "result_dict"]


def predict_views(geometry: ScannerGeometry, points_mm: dict, views, shift_direction=None) -> list[dict]:
    """Predicted (u, v) of each marker of each view; ``points_mm`` are at stage angle 0."""
    out = []
    for v in views:
        labels = [k for k in v.markers if k in points_mm]
        if not labels:
            out.append({})
            continue
        P = np.array([points_mm[k] for k in labels])
        sd = shift_direction if v.shift_mm != 0 else None
        uv = geometry.project(P, math.radians(v.angle_deg), v.shift_mm if sd is not None else 0.0, sd)
        out.append({k: uv[i] for i, k in enumerate(labels)})
    return out


def reprojection_residuals(geometry: ScannerGeometry, points_mm: dict, views, shift_direction=None, skip_shifted=False):
    """Measured minus predicted (u, v) in mm, one dict per view (label -> residual)."""
    pred = predict_views(geometry, points_mm, views, shift_direction)
    res = []
    for v, p in zip(views, pred):
        if skip_shifted and v.shift_mm != 0 and shift_direction is None:
            res.append({})
            continue
        res.append({k: np.asarray(v.markers[k]) - p[k] for k in p})
    return res


def summarize_residuals(residuals: list[dict]) -> dict:
    """RMS (mm) over all markers, per view, and the per-marker residual vectors."""
    allr = [r for view in residuals for r in view.values()]
    if not allr:
        return {"rms_mm": float("nan"), "per_view_rms_mm": [], "per_marker_residuals_mm": []}
    a = np.array(allr)
    per_view = [float(np.sqrt(np.mean([float(r @ r) for r in view.values()]))) if view else None for view in residuals]
    return {
        "rms_mm": float(np.sqrt((a**2).sum(1).mean())),
        "max_mm": float(np.sqrt((a**2).sum(1)).max()),
        "per_view_rms_mm": per_view,
        "per_marker_residuals_mm": [{k: [float(x) for x in r] for k, r in view.items()} for view in residuals],
    }


def result_dict(geometry, method, center_mm, R_phantom2scanner, shift_direction, residuals) -> dict:
    """The keys every calibration result writes: the geometry (or poses only), the phantom pose, quality."""
    summ = summarize_residuals(residuals)
    if geometry is None:
        d = {"format": "conecal/poses@1", "method": method}
    else:
        d = geometry_to_dict(geometry)
        d["method"] = method
        d["phantom_center_mm"] = [float(x) for x in center_mm]
        if R_phantom2scanner is not None:
            d["phantom_orientation"] = np.asarray(R_phantom2scanner).tolist()
        if shift_direction is not None:
            d["shift_direction"] = [float(x) for x in shift_direction]
    d["rms_reprojection_mm"] = summ["rms_mm"]
    d["max_reprojection_mm"] = summ.get("max_mm")
    d["per_view_rms_mm"] = summ["per_view_rms_mm"]
    d["per_marker_residuals_mm"] = summ["per_marker_residuals_mm"]
    return d


def spread_summary(spread: dict) -> dict:
    """The redundant estimates of each quantity as ``{name: {"values": [...], "range": r}}``."""
    out = {}
    for k, vals in spread.items():
        a = np.asarray(vals, dtype=float)
        out[k] = {"values": a.tolist(), "range": float(np.ptp(a)) if a.size else 0.0}
    return out
