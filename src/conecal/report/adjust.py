"""Compare geometries, and tell a technician what to move to align the scanner (the paper's figure 3).

The effect of a geometry difference is measured where it matters: take the points of the
object that the first geometry sees at the detector's edges and corners (on the plane through
the rotation axis), project them with the second geometry at stage angles around the circle,
and report how far (in pixels) they land from where the first geometry puts them.
"""

from __future__ import annotations

import math

import numpy as np

from conecal.errors import ConecalError
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import OMEGA_NAMES, reported_name

__all__ = ["edge_displacement_px", "compare_geometries", "adjustment_plan", "format_adjustment"]


def edge_pixels(det: DetectorGrid) -> np.ndarray:
    """The (row, col) of the detector's corners, edge midpoints and centre: where geometry errors show most."""
    nr, nc = det.shape
    r = [0, 0, 0, (nr - 1) / 2, (nr - 1) / 2, nr - 1, nr - 1, nr - 1, (nr - 1) / 2]
    c = [0, (nc - 1) / 2, nc - 1, 0, nc - 1, 0, (nc - 1) / 2, nc - 1, (nc - 1) / 2]
    return np.array([r, c], dtype=float).T


def edge_displacement_px(a: ScannerGeometry, b: ScannerGeometry, det: DetectorGrid, angles_deg=None) -> dict:
    """Pixel displacement between geometries a and b at the detector's edges, corners and centre.

    Points are taken where a's rays through those pixels cross the plane through the rotation
    axis facing the source; they are projected with both geometries at every angle.
    Returns ``max_px``, ``rms_px`` and ``per_point_max_px``.
    """
    angles = np.arange(0, 360, 30.0) if angles_deg is None else np.asarray(angles_deg, dtype=float)
    px = edge_pixels(det)
    pose = a.pose(0.0)
    pts = det.pixel_position(pose, px[:, 0], px[:, 1])
    F = pose.source_mm
    n = np.array([F[0], F[1], 0.0]) / math.hypot(F[0], F[1])  # plane through the axis, normal towards the source
    t = -(F @ n) / ((pts - F) @ n)
    X = F + t[:, None] * (pts - F)
    ua = det.uv_to_px(a.project(X, np.radians(angles)))
    ub = det.uv_to_px(b.project(X, np.radians(angles)))
    d = np.linalg.norm(ua - ub, axis=-1)
    return {"max_px": float(d.max()), "rms_px": float(np.sqrt((d**2).mean())), "per_point_max_px": d.max(0).tolist()}


def compare_geometries(a: ScannerGeometry, b: ScannerGeometry, det: DetectorGrid, angles_deg=None) -> dict:
    """Parameter differences (b - a) and their effect in pixels at the detector edge.

    ``difference`` holds every reported parameter, ``effect_of_each_px`` those of Omega (by their
    reported names: ``beta_deg``, ..., ``Pv_mm``; R follows from them and has no effect of its own).
    """
    ra, rb = a.parameters(), b.parameters()
    diff = {k: rb[k] - ra[k] for k in ra}
    effect = {}
    om = a.omega
    for i, n in enumerate(OMEGA_NAMES):
        o = om.copy()
        o[i] = b.omega[i]
        effect[reported_name(n)] = edge_displacement_px(a, ScannerGeometry.from_omega_vector(o), det, angles_deg)["max_px"]
    return {"a": ra, "b": rb, "difference": diff, "total": edge_displacement_px(a, b, det, angles_deg),
            "effect_of_each_px": effect}


def _check_tolerance(tolerance_px) -> float:
    if isinstance(tolerance_px, bool) or not isinstance(tolerance_px, (int, float, np.floating, np.integer)) \
            or not math.isfinite(tolerance_px) or tolerance_px < 0:
        raise ConecalError(f"the tolerance must be a finite number of pixels >= 0, got {tolerance_px!r}")
    return float(tolerance_px)


def _check_std(std) -> dict | None:
    """The ``std`` block of a geometry file: beta_deg and gamma_deg, when present, must be numbers >= 0 (or null:
    held, not measured)."""
    if std is None:
        return None
    if not isinstance(std, dict):
        raise ConecalError(f"the geometry's 'std' must be an object of standard deviations, got {type(std).__name__}")
    for key in ("beta_deg", "gamma_deg"):
        if key in std:
            v = std[key]
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConecalError(f"the geometry's std.{key} must be a finite number >= 0, got {str(v)[:40]!r}")
    return std


def adjustment_plan(g: ScannerGeometry, det: DetectorGrid, tolerance_px: float = 0.25, std: dict | None = None) -> list[dict]:
    """What to move to reach the ideal alignment, in the order a technician would do it.

    Ideal: detector parallel to the axis (beta = 0), rows perpendicular to it (gamma = 0), the
    source on the line through the axis perpendicular to the detector (Fy = 0), that line
    hitting the detector's centre (principal point at the centre), so the axis projects on the
    central column and the central plane on the central row. Each step reports the correction,
    its effect in pixels at the detector edge if left as is, and whether it matters at
    ``tolerance_px``.
    """
    tolerance_px = _check_tolerance(tolerance_px)
    std = _check_std(std)
    steps = []
    cu, cv = det.px_to_uv(*det.center_px)
    H, W = det.shape[0] * det.pitch_row, det.shape[1] * det.pitch_col
    ideal = ScannerGeometry.from_omega(beta_rad=0.0, gamma_rad=0.0, Fx_mm=g.source_mm[0], Fy_mm=0.0, D_mm=g.D_mm,
                                       Pu_mm=cu, Pv_mm=cv)
    cur = g.omega

    def effect(i, value):
        o = cur.copy()
        o[i] = value
        return edge_displacement_px(g, ScannerGeometry.from_omega_vector(o), det)["max_px"]

    b = g.beta_deg
    steps.append({
        "parameter": "beta_deg", "value": b, "correction": -b,
        "effect_px": effect(0, 0.0),
        "action": (f"tilt the detector about its horizontal axis by {abs(b):.4f} deg: its top edge leans "
                   f"{'towards' if b > 0 else 'away from'} the source by {H * math.sin(math.radians(abs(b))):.3f} mm over "
                   f"the {H:.1f} mm height; move the top edge {'away from' if b > 0 else 'towards'} the source"),
    })
    gm = g.gamma_deg
    steps.append({
        "parameter": "gamma_deg", "value": gm, "correction": -gm,
        "effect_px": effect(1, 0.0),
        "action": (f"rotate the detector in its plane by {abs(gm):.4f} deg "
                   f"{'clockwise' if gm > 0 else 'counter-clockwise'} as seen from the source: its right edge (seen "
                   f"from the source) is {W * math.sin(math.radians(abs(gm))):.3f} mm "
                   f"{'high' if gm > 0 else 'low'} across the {W:.1f} mm width"),
    })
    fy = g.source_mm[1]
    steps.append({
        "parameter": "Fy_mm", "value": fy, "correction": -fy, "effect_px": effect(3, 0.0),
        "action": (f"the source is {abs(fy):.3f} mm {'right' if fy > 0 else 'left'} (seen from the source, along the "
                   f"detector rows, +u) of the line through the rotation axis perpendicular to the detector: move the "
                   f"source {abs(fy):.3f} mm {'left' if fy > 0 else 'right'} (or the rotation stage as much the other way)"),
    })
    du, dv = g.Pu_mm - cu, g.Pv_mm - cv
    steps.append({
        "parameter": "Pu_mm", "value": du, "correction": -du, "effect_px": effect(5, cu),
        "action": (f"the principal point is {abs(du):.3f} mm ({abs(du) / det.pitch_col:.2f} px) "
                   f"{'right' if du > 0 else 'left'} of the detector centre (seen from the source): move the detector "
                   f"{abs(du):.3f} mm to the {'right' if du > 0 else 'left'} along its rows"),
    })
    steps.append({
        "parameter": "Pv_mm", "value": dv, "correction": -dv, "effect_px": effect(6, cv),
        "action": (f"the principal point is {abs(dv):.3f} mm ({abs(dv) / det.pitch_row:.2f} px) "
                   f"{'above' if dv > 0 else 'below'} the detector centre: move the detector {abs(dv):.3f} mm "
                   f"{'up' if dv > 0 else 'down'} (or the source {'down' if dv > 0 else 'up'}), so the central plane "
                   "falls on the central row"),
    })
    std = std or {}
    for s in steps:
        s["matters"] = bool(s["effect_px"] >= tolerance_px)
        key = {"beta_deg": "beta_deg", "gamma_deg": "gamma_deg"}.get(s["parameter"])
        if key and std.get(key) is not None:
            s["std"] = float(std[key])
    steps.append({"parameter": "total", "effect_px": edge_displacement_px(g, ideal, det)["max_px"]})
    return steps


def format_adjustment(steps: list[dict], tolerance_px: float) -> str:
    lines = []
    for k, s in enumerate(steps[:-1], 1):
        flag = "ADJUST" if s["matters"] else "ok    "
        unc = f" (+/- {s['std']:.4f})" if "std" in s else ""
        lines.append(f"{k}. [{flag}] {s['parameter']} = {s['value']:+.4f}{unc}: {s['effect_px']:.2f} px at the detector edge")
        if s["matters"]:
            lines.append(f"     {s['action']}")
    lines.append(f"all together: {steps[-1]['effect_px']:.2f} px at the detector edge if reconstructed with the ideal "
                 f"geometry; misalignments below {tolerance_px:g} px are marked ok")
    return "\n".join(lines)
