"""The analytic start of the refinement, chosen once from the phantom and the views.

* a point phantom: section 5 (``beta-zero``);
* an octahedron with views pi apart: the two-view method of sections 3-4;
* a phantom of fewer than six points: each point's circle (eq. 46), the scale from the
  phantom's known distances;
* otherwise: the single-view pose of every view (section 3), the rotation axis from the poses.
"""

from __future__ import annotations

import numpy as np

from conecal.calibrate.analytic import calibrate, pi_pairs, view_coefficients
from conecal.calibrate.poses import geometry_from_poses
from conecal.calibrate.section3 import shift_direction, single_view_pose
from conecal.calibrate.section5 import beta_zero_geometry, rational_fit_coefficients
from conecal.errors import ConecalError, DegenerateConfigurationError
from conecal.measurements import Measurements
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron, PointPhantom, PointSet
from conecal.numerics import kabsch

__all__ = ["analytic_start", "start_few_points"]


def analytic_start(meas: Measurements) -> tuple[dict, str, object]:
    """The analytic starting point of the refinement, computed once.

    Parameters
    ----------
    meas : Measurements

    Returns
    -------
    init : dict
        ``geometry``, ``center_mm`` and ``R_phantom2scanner`` (``point_mm`` for the point
        phantom), ``shift_direction``, ``spread`` and ``warnings`` where known.
    method : str
        Which start was used.
    analytic : CalibrationResult or None
        The paper's analytic solution when the start is one (section 5, two-view), else None;
        it is the answer when the data have no redundancy for a refinement.

    Raises
    ------
    ConecalError
        When no start can be computed from these views.
    """
    ph = meas.phantom
    if isinstance(ph, PointPhantom):
        r = calibrate(meas, "beta-zero")
        return {"geometry": r.geometry, "point_mm": np.asarray(r.extra["point_mm"]), "spread": r.spread}, r.method, r
    if isinstance(ph, Octahedron) and pi_pairs(meas.views):
        r = calibrate(meas, "two-view")
        return {"geometry": r.geometry, "center_mm": r.phantom_center_mm, "R_phantom2scanner": r.R_phantom2scanner,
                "shift_direction": r.shift_direction, "spread": r.spread, "warnings": r.warnings}, "two-view", r
    if isinstance(ph, PointSet) and len(ph.labels) < 6:
        return start_few_points(meas), "section 5 per point, scale from the phantom's known distances", None
    views, poses, errors = [], [], []
    for v in meas.views:
        if v.shift_mm != 0:
            continue
        try:
            poses.append(single_view_pose(view_coefficients(ph, v)))
            views.append(v)
        except ConecalError as exc:  # a degenerate view does not stop a start from the others
            errors.append(exc)
    if len(poses) < 2 and errors:
        raise errors[0]
    g, c, A = geometry_from_poses(poses, [v.angle_rad for v in views])
    init = {"geometry": g, "center_mm": c, "R_phantom2scanner": A}
    if any(v.shift_mm != 0 for v in meas.views):
        sh = [(v.angle_rad, v.shift_mm, view_coefficients(ph, v)) for v in meas.views if v.shift_mm != 0]
        init["shift_direction"] = shift_direction(g, c, sh)["direction"]
    return init, "per-view poses", None


def start_few_points(meas: Measurements) -> dict:
    """A start for a phantom of a few points (e.g. two balls at different heights, Noo et al. 2000).

    Each point's track is a circle: the fit of eq. (46) with a unit radius gives D, P and gamma
    (they do not depend on the radius) and, with beta = 0 assumed for the start, the source and
    the point up to the point's unknown radius (the scene scales with it). One Fx for all points
    fixes the ratios of the radii; the phantom's known distances fix the scale. The refinement
    then frees beta.
    """
    ph = meas.phantom
    sols = {}
    for lab in ph.labels:
        vs = [v for v in meas.views if lab in v.markers and v.shift_mm == 0]
        if len(vs) < 5:
            raise DegenerateConfigurationError(
                f"point {lab!r} is seen in {len(vs)} unshifted views; a phantom of fewer than six points needs each "
                "point in five or more views at known angles"
            )
        coef, _ = rational_fit_coefficients([v.angle_rad for v in vs], np.array([v.markers[lab] for v in vs]), 1.0)
        sols[lab] = beta_zero_geometry(coef, 1.0)
    labs = list(sols)
    unit = {k: sols[k].point_mm / sols[k].geometry.source_mm[0] for k in labs}  # point / Fx: the same for every point
    q = np.array([ph.points[k] for k in labs])
    pairs = [(i, j) for i in range(len(labs)) for j in range(i + 1, len(labs))]
    num = sum(np.linalg.norm(q[i] - q[j]) for i, j in pairs)
    den = sum(np.linalg.norm(unit[labs[i]] - unit[labs[j]]) for i, j in pairs)
    if not pairs or den == 0:
        raise DegenerateConfigurationError("the phantom's points must be at least two, at distinct places")
    Fx = num / den
    om = np.mean([s.geometry.omega for s in sols.values()], axis=0)
    om[0] = 0.0
    om[2] = Fx
    om[3] = float(np.mean([s.geometry.source_mm[1] / s.geometry.source_mm[0] for s in sols.values()])) * Fx
    P = np.array([unit[k] * Fx for k in labs])
    # the phantom's pose: the rigid motion taking its coordinates onto the points (Kabsch)
    A, center = kabsch(q, P)
    return {"geometry": ScannerGeometry.from_omega_vector(om), "center_mm": center, "R_phantom2scanner": A}
