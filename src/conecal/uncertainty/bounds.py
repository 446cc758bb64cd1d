r"""Section 6 of the paper and appendices A-C: error bounds of the two-view method.

For a planned setup (geometry, octahedron size and pose, two views pi apart) and a maximal
absolute marker error :math:`\delta_m`, the bounds (47)-(57) limit the errors of D, Pu, Pv,
gamma and beta to first order. As in section 6, the observation frame is moved so that its
origin is the orthogonal projection of the source (u' = u - Pu, v' = v - Pv).

Per view k, with :math:`\tau_k` its magnification (13), :math:`\chi_k = 1/(\tau_k\Delta)`,
:math:`\kappa_k = D/(\tau_k\Delta)` (50):

* (55) :math:`\ell = \min_i \max(|u_i - u_{-i}|, |v_i - v_{-i}|)`;
* (56)-(57) :math:`\rho_u, \rho_v`: the largest :math:`|u_i + u_{-i}| / \ell_i` (resp. v) over
  the axes, with :math:`\ell_i` the larger spread of axis i (the coordinate form of (37) that
  is used, appendix C);
* (52) :math:`\kappa_k\|\delta C^k\| \le 4\sqrt3 D\delta_m/(\tau_k \ell\Delta)`,
  (53)-(54) :math:`\chi_k\|\delta A^k\| \le (2\rho_u + 1)\sqrt3\delta_m/(\tau_k\Delta)`;
* (47)-(49) :math:`|\delta D|/D,\ |\delta P_u|/D \le \chi_k\|\delta A^k\| + \kappa_k\|\delta C^k\|`,
  :math:`|\delta P_v|/D \le \chi_k\|\delta B^k\| + \kappa_k\|\delta C^k\|`;
* (51) :math:`|\tan\delta\gamma| \le (|\varepsilon|\alpha_{y,h} + \delta r)/(2\alpha_{z,h}\cos\beta)`,
  :math:`|\tan\delta\beta| \le (|\varepsilon|\alpha_{x,h} + \delta R)/(\nu\alpha_{z,h})` with
  :math:`|\varepsilon| \le \kappa_0\|\delta C^0\| + \kappa_1\|\delta C^1\|`, :math:`\nu \approx 2`,
  and :math:`\delta r`, :math:`\delta R` bounded to first order from (66) and (75)-(80).

The two-view method averages D and P over the two views, so their bounds are the mean of the
per-view bounds.
"""

from __future__ import annotations

import math

import numpy as np

from conecal.model.geometry import ScannerGeometry, rot_z
from conecal.model.phantoms import Octahedron

__all__ = ["paper_bounds"]


def _view_terms(g: ScannerGeometry, ph: Octahedron, pts: dict, angle_rad: float, delta_m: float) -> dict:
    P = np.array([pts[k] for k in ph.labels])
    uv = g.project(P, angle_rad) - g.principal_point_mm  # section 6: origin at the principal point
    D, Delta = g.D_mm, ph.delta_mm
    center = np.mean(P, axis=0)
    xi = g.R_scanner2det[0]
    tau = D / (xi @ g.source - xi @ (rot_z(angle_rad) @ center))  # eq. (13)
    ell_i, rho_u, rho_v = [], [], []
    for n in range(3):
        a, b = uv[2 * n], uv[2 * n + 1]
        li = max(abs(a[0] - b[0]), abs(a[1] - b[1]))
        ell_i.append(li)
        rho_u.append(abs(a[0] + b[0]) / li)
        rho_v.append(abs(a[1] + b[1]) / li)
    ell = min(ell_i)  # eq. (55)
    ru, rv = max(rho_u), max(rho_v)  # eqs. (56)-(57)
    kC = 4 * math.sqrt(3) * D * delta_m / (tau * ell * Delta)  # eq. (52)
    xA = (2 * ru + 1) * math.sqrt(3) * delta_m / (tau * Delta)  # eq. (53)
    xB = (2 * rv + 1) * math.sqrt(3) * delta_m / (tau * Delta)  # eq. (54)
    dm_h = 2 * delta_m / (ell_i[2] - 2 * delta_m)  # eq. (89) for the h axis
    return {"tau": tau, "ell": ell, "rho_u": ru, "rho_v": rv, "kappa_dC": kC, "chi_dA": xA, "chi_dB": xB,
            "dA_h": (2 * rho_u[2] + 1) * delta_m, "dB_h": (2 * rho_v[2] + 1) * delta_m, "dC_h": 2 * dm_h,
            "D": (xA + kC) * D, "Pu": (xA + kC) * D, "Pv": (xB + kC) * D}


def paper_bounds(geometry: ScannerGeometry, phantom: Octahedron, center_mm, R_phantom2scanner, delta_m_mm: float,
                 angles_deg=(0.0, 180.0)) -> dict:
    """The paper's first-order error bounds (47)-(57) for a planned two-view calibration.

    Parameters
    ----------
    geometry : ScannerGeometry
        The (expected) scanner geometry.
    phantom : Octahedron
    center_mm, R_phantom2scanner
        The octahedron's centre and orientation A at stage angle 0.
    delta_m_mm : float
        The maximal absolute error of a marker coordinate.
    angles_deg : pair of floats
        The two views, pi apart.

    Returns
    -------
    dict with the bounds of ``|dD|``, ``|dPu|``, ``|dPv|`` (mm) and ``|dgamma|``, ``|dbeta|`` (deg)
    under their names of :data:`conecal.model.parameters.PARAMETERS`, and the per-view terms.
    """
    g, ph = geometry, phantom
    A = np.asarray(R_phantom2scanner, dtype=float)
    pts = ph.points_mm(center_mm, A)
    views = [_view_terms(g, ph, pts, math.radians(a), delta_m_mm) for a in angles_deg]
    D, Delta = g.D_mm, ph.delta_mm
    bD = float(np.mean([v["D"] for v in views]))
    bPu = float(np.mean([v["Pu"] for v in views]))
    bPv = float(np.mean([v["Pv"] for v in views]))
    h = A[:, 2]
    a_xh, a_yh, a_zh = abs(h[0]), abs(h[1]), abs(h[2])
    eps = sum(v["kappa_dC"] for v in views)  # |epsilon| <= kappa0 |dC0| + kappa1 |dC1|
    # |C_h^k| = ||c^k|| Delta |theta_xi,h| <= tau_k Delta / D (eq. 12)
    dr = sum((v["dA_h"] + v["dB_h"] + v["tau"] * Delta / D * (bPu + bPv)) / (v["tau"] * Delta) for v in views)  # (66)
    dw_xi = sum(v["dC_h"] / (v["tau"] * Delta) for v in views)  # below (75)
    nu1 = 2 * a_zh * math.cos(g.beta_rad)
    dR = D * dw_xi + nu1 * bD / D + dr  # (80) to first order, |1 - mu| <= |dD| / D
    bgamma = math.degrees(math.atan((eps * a_yh + dr) / (2 * a_zh * math.cos(g.beta_rad))))  # eq. (51)
    bbeta = math.degrees(math.atan((eps * a_xh + dR) / (2 * a_zh)))  # eq. (51), nu = 2
    return {"delta_m_mm": float(delta_m_mm), "D_mm": bD, "Pu_mm": bPu, "Pv_mm": bPv, "gamma_deg": bgamma,
            "beta_deg": bbeta, "per_view": views, "alpha_h": [float(a_xh), float(a_yh), float(a_zh)]}
