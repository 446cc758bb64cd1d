"""The analytic start of the refinement, chosen once from the phantom and the views.

* a point phantom: section 5 (``beta-zero``);
* an octahedron with views pi apart: the two-view method of sections 3-4;
* a phantom of fewer than six points: each point's circle (eq. 46), the scale from the
  phantom's known distances;
* a phantom of unknown coordinates: each point's circle (eq. 46) gives the geometry up to the
  scene's scale, every point is triangulated with it, and the phantom's one scale fixes the
  scale (:func:`start_unknown_points`);
* otherwise: the single-view pose of every view (section 3), the rotation axis from the poses.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from conecal.calibration.analytic import calibrate, pi_pairs, view_coefficients
from conecal.calibration.poses import geometry_from_poses
from conecal.calibration.section3 import shift_direction, single_view_pose
from conecal.calibration.section5 import beta_zero_geometry, rational_fit_coefficients
from conecal.errors import ConecalError, DegenerateConfigurationError, InconsistentDataError
from conecal.measurements import Measurements
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron, PointPhantom, PointSet, UnknownPointSet
from conecal.numerics import kabsch

__all__ = ["AnalyticStart", "analytic_start", "start_few_points", "start_unknown_points", "triangulate", "phantom_labels"]


#: The name of the start of a phantom of a few points.
FEW_POINTS = "section 5 per point, scale from the phantom's known distances"


class AnalyticStart(NamedTuple):
    """The start of a refinement (:func:`analytic_start`).

    Attributes
    ----------
    init : dict
        ``geometry``, ``center_mm`` and ``R_phantom2scanner`` (``point_mm`` for the point
        phantom), ``shift_direction``, ``spread`` and ``warnings`` where known.
    name : str
        Which start was used.
    analytic : CalibrationResult or None
        The paper's analytic solution when the start is one (section 5, two-view), else None;
        it is the answer when the data have no redundancy for a refinement.
    """

    init: dict
    name: str
    analytic: object


def analytic_start(meas: Measurements) -> AnalyticStart:
    """The analytic starting point of the refinement, computed once.

    Parameters
    ----------
    meas : Measurements

    Returns
    -------
    AnalyticStart
        ``(init, name, analytic)``.

    Raises
    ------
    ConecalError
        When no start can be computed from these views.
    """
    ph = meas.phantom
    if isinstance(ph, UnknownPointSet):
        return AnalyticStart(start_unknown_points(meas),
                             "section 5 per point, points triangulated, scale from the phantom's scale", None)
    if isinstance(ph, PointPhantom):
        r = calibrate(meas, "beta-zero")
        return AnalyticStart({"geometry": r.geometry, "point_mm": np.asarray(r.extra["point_mm"]), "spread": r.spread},
                             r.method, r)
    if isinstance(ph, Octahedron) and pi_pairs(meas.views):
        r = calibrate(meas, "two-view")
        return AnalyticStart({"geometry": r.geometry, "center_mm": r.phantom_center_mm,
                              "R_phantom2scanner": r.R_phantom2scanner, "shift_direction": r.shift_direction,
                              "spread": r.spread, "warnings": r.warnings}, "two-view", r)
    if isinstance(ph, PointSet) and len(ph.labels) < 6:
        return AnalyticStart(start_few_points(meas), FEW_POINTS, None)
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
        if isinstance(ph, PointSet):  # e.g. a column of balls: no single-view pose, but each ball's circle
            try:
                return AnalyticStart(start_few_points(meas), FEW_POINTS, None)
            except ConecalError:
                pass
        raise errors[0]
    try:
        g, c, A = geometry_from_poses(poses, [v.angle_rad for v in views])
    except InconsistentDataError:
        # a small point set's single-view poses are weak (depth against rotation); each point's
        # circle over many views is not
        if not isinstance(ph, PointSet):
            raise
        return AnalyticStart(start_few_points(meas), FEW_POINTS, None)
    init = {"geometry": g, "center_mm": c, "R_phantom2scanner": A}
    if any(v.shift_mm != 0 for v in meas.views):
        sh = [(v.angle_rad, v.shift_mm, view_coefficients(ph, v)) for v in meas.views if v.shift_mm != 0]
        init["shift_direction"] = shift_direction(g, c, sh)["direction"]
    return AnalyticStart(init, "per-view poses", None)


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


def phantom_labels(meas: Measurements) -> list:
    """The phantom's labels; for a phantom of unknown coordinates without them, the views' markers."""
    labels = list(meas.phantom.labels)
    if not labels:
        seen = {}
        for v in meas.views:
            seen.update(dict.fromkeys(v.markers))
        labels = list(seen)
    return labels


def triangulate(geometry: ScannerGeometry, meas: Measurements, labels=None, shift_direction=None) -> dict:
    """Each label's point (object frame, stage angle 0) closest to its rays, for a known geometry.

    Linear least squares: the point X minimising the sum over the views of the squared
    distance from the ray through the source and the marker's detector position,
    ``sum_k |(I - d_k d_k^T)(X - F_k)|^2``, with source F_k and unit direction d_k of view k in
    the object frame (:meth:`ScannerGeometry.pose`).

    Parameters
    ----------
    geometry : ScannerGeometry
    meas : Measurements
    labels : sequence of str, optional
        Default: every label of the views.
    shift_direction : array_like of shape (3,), optional
        Needed for shifted views; without it they are left out.

    Returns
    -------
    dict
        label -> ndarray of shape (3,).

    Raises
    ------
    DegenerateConfigurationError
        For a label seen in fewer than two usable views, or whose rays are nearly parallel.
    """
    labels = phantom_labels(meas) if labels is None else list(labels)
    A = {k: np.zeros((3, 3)) for k in labels}
    b = {k: np.zeros(3) for k in labels}
    n = dict.fromkeys(labels, 0)
    for v in meas.views:
        if v.shift_mm != 0 and shift_direction is None:
            continue
        pose = geometry.pose(v.angle_rad, v.shift_mm, shift_direction)
        F = pose.source_mm
        for lab, uv in v.markers.items():
            if lab not in A:
                continue
            Q = pose.detector_origin_mm + uv[0] * pose.u_axis + uv[1] * pose.v_axis  # the marker's shadow, eq. (5)
            d = (Q - F) / np.linalg.norm(Q - F)
            M = np.eye(3) - np.outer(d, d)
            A[lab] += M
            b[lab] += M @ F
            n[lab] += 1
    out = {}
    for lab in labels:
        sv = np.linalg.svd(A[lab], compute_uv=False)
        if n[lab] < 2 or sv[-1] < 1e-9 * max(sv[0], 1e-300):
            raise DegenerateConfigurationError(
                f"marker {lab!r} is seen in {n[lab]} usable view(s) along nearly one ray; a phantom of unknown "
                "coordinates needs each marker in two or more views at different stage angles"
            )
        out[lab] = np.linalg.solve(A[lab], b[lab])
    return out


def start_unknown_points(meas: Measurements) -> dict:
    """A start for a phantom of unknown coordinates: the geometry, then the points, then the scale.

    1. Each point seen in five or more unshifted views: the fit of eq. (46) with a unit radius
       (section 5) gives D, P and gamma, and, with beta = 0 assumed for the start, the source and
       the point in units of the source-to-axis distance (the scene scales with the unknown
       radius; :func:`start_few_points`). The geometry is the median over the points.
    2. Every point is triangulated with that geometry (:func:`triangulate`), in the object frame
       at stage angle 0, which is the phantom frame of a phantom of unknown coordinates.
    3. The phantom's scale (:class:`conecal.model.phantoms.PhantomScale`) fixes the scale: the
       source and the points are scaled about the rotation axis (D, P, beta, gamma unchanged).

    Returns
    -------
    dict
        ``geometry``, ``center_mm`` (zeros), ``R_phantom2scanner`` (identity), ``points_mm``
        (label -> point), ``spread`` (the per-point values of D, Pu, Pv, gamma).

    Raises
    ------
    DegenerateConfigurationError
        When no point's circle can be fitted (each needs five or more views at known angles and
        must not lie on the axis or in the central plane) or a point cannot be triangulated.
    """
    ph = meas.phantom
    labels = phantom_labels(meas)
    sols, errors = {}, []
    for lab in labels:
        vs = [v for v in meas.views if lab in v.markers and v.shift_mm == 0]
        if len(vs) < 5:
            continue
        try:
            coef, _ = rational_fit_coefficients([v.angle_rad for v in vs], np.array([v.markers[lab] for v in vs]), 1.0)
            sols[lab] = beta_zero_geometry(coef, 1.0)  # eqs. (40)-(45), radius 1
        except (DegenerateConfigurationError, InconsistentDataError) as exc:  # e.g. a ball in the central plane
            errors.append(f"{lab}: {exc}")
    if not sols:
        why = f" ({errors[0]})" if errors else ""
        raise DegenerateConfigurationError(
            "no marker of the phantom gives a circle to start from: each needs five or more unshifted views at known "
            f"angles, off the rotation axis and off the central plane{why}"
        )
    om = np.median([s.geometry.omega / np.r_[1, 1, s.geometry.source_mm[0], s.geometry.source_mm[0], 1, 1, 1]
                    for s in sols.values()], axis=0)
    om[0] = 0.0  # beta = 0 for the start (section 5)
    om[2] = 1.0  # the scene in units of Fx; om[3] is Fy / Fx
    g1 = ScannerGeometry.from_omega_vector(om)
    X1 = triangulate(g1, meas, labels)
    s1 = ph.scale.value_of(g1.source_mm, X1)
    if not s1 > 1e-9:
        raise DegenerateConfigurationError(f"the scale's length is zero in the start ({ph.scale.kind} of "
                                           f"{', '.join(ph.scale.labels) or 'the source'}): choose another scale")
    k = ph.scale.value_mm / s1
    om[2:4] *= k  # the scale: the whole scene, source and points, about the rotation axis
    spread = {"D_mm": [s.geometry.D_mm for s in sols.values()], "Pu_mm": [s.geometry.Pu_mm for s in sols.values()],
              "Pv_mm": [s.geometry.Pv_mm for s in sols.values()],
              "gamma_deg": [s.geometry.gamma_deg for s in sols.values()]}
    return {"geometry": ScannerGeometry.from_omega_vector(om), "center_mm": np.zeros(3), "R_phantom2scanner": np.eye(3),
            "points_mm": {lab: k * X1[lab] for lab in labels}, "spread": spread}
