"""The printed summary of a calibration result: parameters with their uncertainty, quality, warnings.

Examples
--------
>>> from conecal import calibrate_best, simulate_markers, section7_geometry, Octahedron
>>> from conecal.model.section7 import section7_octahedron_pose
>>> from conecal.report.summary import format_summary
>>> c, A = section7_octahedron_pose()
>>> ph = Octahedron(40.0)
>>> m = simulate_markers(section7_geometry(), ph, ph.points_mm(c, A), [0, 180])
>>> format_summary(calibrate_best(m, "two-view")).splitlines()[0]
'method: two-view'
"""

from __future__ import annotations

import numpy as np

__all__ = ["format_summary"]


def _pm(std, key, i=None) -> str:
    """`` +/- std``, `` (held)`` for a held parameter (std None), nothing without a std block."""
    if not std or key not in std:
        return ""
    v = std[key] if i is None else std[key][i]
    return " (held, not measured)" if v is None else f" +/- {v:.4f}"


def _geometry_lines(r, std) -> list[str]:
    g = r.geometry
    F, R = g.source, g.detector_ref
    lines = [f"  beta  = {g.beta_deg:10.5f}{_pm(std, 'beta_deg')} deg",
             f"  gamma = {g.gamma_deg:10.5f}{_pm(std, 'gamma_deg')} deg",
             f"  D     = {g.D_mm:10.4f}{_pm(std, 'sdd_mm')} mm",
             f"  Pu    = {g.Pu_mm:10.4f}{_pm(std, 'principal_point_mm', 0)} mm   "
             f"Pv = {g.Pv_mm:10.4f}{_pm(std, 'principal_point_mm', 1)} mm",
             f"  F     = ({F[0]:.4f}{_pm(std, 'source_mm', 0)}, {F[1]:.4f}{_pm(std, 'source_mm', 1)}, 0) mm",
             f"  R     = ({R[0]:.4f}{_pm(std, 'detector_ref_mm', 0)}, {R[1]:.4f}{_pm(std, 'detector_ref_mm', 1)}, "
             f"{R[2]:.4f}{_pm(std, 'detector_ref_mm', 2)}) mm"]
    c = r.phantom_center_mm
    lines.append(f"  phantom centre p0 = ({c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}) mm")
    if r.shift_direction is not None:
        e = r.shift_direction
        lines.append(f"  shift direction e = ({e[0]:.5f}, {e[1]:.5f}, {e[2]:.5f})")
    return lines


def _quality_lines(r, std) -> list[str]:
    lines = [f"quality: RMS reprojection error {r.rms_mm:.5f} mm over {sum(len(v) for v in r.residuals)} markers"]
    if std:
        lines.append(f"  noise estimated from the residuals: {r.sigma_mm:.5f} mm per coordinate ({r.dof} degrees of "
                     "freedom); +/- is one standard deviation")
        if r.outliers:
            lines.append("  outliers left out: " + ", ".join(f"view {o['view']} {o['label']} ({o['residual_mm']:.3f} mm)"
                                                            for o in r.outliers[:10])
                         + (" ..." if len(r.outliers) > 10 else ""))
    for name, vals in getattr(r, "spread", {}).items():
        a = np.asarray(vals, dtype=float)
        if a.size > 1:
            lines.append(f"  redundant estimates of {name}: spread {np.ptp(a):.5f}")
    return lines


def format_summary(r) -> str:
    """The text ``conecal calibrate`` prints for a result.

    Parameters
    ----------
    r : CalibrationResult or RefinementResult

    Returns
    -------
    str
        Several lines: method, parameters (+/- one standard deviation when known), quality, warnings.
    """
    std = getattr(r, "std", None)
    lines = [f"method: {r.method}"]
    if r.geometry is not None:
        lines += _geometry_lines(r, std)
    else:
        for k, p in enumerate(r.poses):
            lines.append(f"  view {k}: D = {p.D_mm:.4f} mm, P = ({p.principal_point_mm[0]:.4f}, "
                         f"{p.principal_point_mm[1]:.4f}) mm, tau0 = {p.tau0:.4f}")
    lines += _quality_lines(r, std)
    lines += [f"warning: {w}" for w in r.warnings]
    return "\n".join(lines)
