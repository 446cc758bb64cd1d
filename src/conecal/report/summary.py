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

from conecal.model.parameters import STD_KEYS, block_value, symbol, unit

__all__ = ["format_summary", "plus_minus"]


def plus_minus(std, name: str, held: str = " (held, not measured)") -> str:
    """`` +/- std`` of a reported parameter, ``held`` for a held one (std None), nothing without a std block.

    Examples
    --------
    >>> from conecal.report.summary import plus_minus
    >>> plus_minus({"sdd_mm": 0.0429}, "D_mm"), plus_minus({"sdd_mm": None}, "D_mm"), plus_minus(None, "D_mm")
    (' +/- 0.0429', ' (held, not measured)', '')
    """
    if not std or STD_KEYS[name][0] not in std:
        return ""
    v = block_value(std, name)
    return held if v is None else f" +/- {v:.4f}"


def _geometry_lines(r, std) -> list[str]:
    p = r.geometry.parameters()

    def value(name, fmt=".4f"):
        return f"{p[name]:{fmt}}{plus_minus(std, name)}"

    lines = [f"  {symbol(n):5s} = {value(n, '10.5f' if unit(n) == 'deg' else '10.4f')} {unit(n)}"
             for n in ("beta_deg", "gamma_deg", "D_mm")]
    lines += [f"  Pu    = {value('Pu_mm', '10.4f')} mm   Pv = {value('Pv_mm', '10.4f')} mm",
              f"  F     = ({value('Fx_mm')}, {value('Fy_mm')}, 0) mm",
              f"  R     = ({value('Rx_mm')}, {value('Ry_mm')}, {value('Rz_mm')}) mm"]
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
