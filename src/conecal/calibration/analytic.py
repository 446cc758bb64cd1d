"""The analytic calibration of the paper: pick the method from the phantom and the views.

Methods
-------
``two-view``
    Octahedron, two unshifted views pi apart (sections 3-4). With several pairs pi apart,
    each pair is solved and the median over pairs is taken (the mean for two pairs); their
    spread is reported. Pairs that fail are left out (with a warning) if most pairs succeed.
``single-view``
    Octahedron, one view: the pose of that view in the phantom frame (section 3, section 8).
    Every view of a measurements file is solved on its own, with no rotation axis assumed.
``beta-zero``
    Point phantom, detector parallel to the axis (section 5): four views at pi/2 steps
    (eqs. 38-45) or five and more views at known angles (eq. 46, least squares).

Shifted views (``shift_mm`` != 0) of an octahedron give the shift direction once the
geometry is known (eq. 25).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from conecal.errors import ConecalError, DegenerateConfigurationError, InconsistentDataError
from conecal.measurements import Measurements
from conecal.model.geometry import ScannerGeometry, rot_z
from conecal.model.phantoms import Octahedron, PointPhantom
from conecal.numerics import angle_distance, nearest_orthogonal
from conecal.calibration.quality import reprojection_residuals, result_dict, spread_summary, summarize_residuals
from conecal.calibration.coefficients import Coefficients, octahedron_coefficients, linear_coefficients
from conecal.calibration.section3 import ANGLE_TOLERANCE_DEG, single_view_pose, two_view_geometry, shift_direction
from conecal.calibration.section5 import BETA_ZERO_REASON, beta_zero_geometry, quarter_turn_coefficients, rational_fit_coefficients

__all__ = ["CalibrationResult", "calibrate", "AnalyticMethod", "ANALYTIC", "ANALYTIC_METHODS", "pi_pairs",
           "view_coefficients", "Coefficients", "single_view_pose",
           "two_view_geometry", "octahedron_coefficients", "linear_coefficients", "beta_zero_geometry"]


@dataclass(frozen=True)
class CalibrationResult:
    """What a calibration found and how well it explains the data.

    Attributes
    ----------
    geometry : ScannerGeometry or None
        None for the single-view method, which determines poses only.
    method : str
    phantom_center_mm : ndarray of shape (3,) or None
        p0 at stage angle 0 and no shift (for the point phantom the circle's centre (0, 0, z0)).
    R_phantom2scanner : ndarray of shape (3, 3) or None
        Orientation A of the phantom frame at stage angle 0 (eq. 10).
    points_mm : dict
        The model's marker positions at stage angle 0 used for the residuals.
    shift_direction : ndarray of shape (3,) or None
    residuals : list of dict
        Measured minus predicted (u, v) in mm, per view and marker.
    rms_mm : float
        Root mean square length of the 2D reprojection residuals.
    spread : dict
        The redundant estimates of each quantity (they agree without noise).
    poses : list of SingleViewPose
        The per-view poses (octahedron views).
    warnings : list of str
    """

    geometry: ScannerGeometry | None
    method: str
    phantom_center_mm: np.ndarray | None
    R_phantom2scanner: np.ndarray | None
    points_mm: dict
    shift_direction: np.ndarray | None
    residuals: list
    rms_mm: float
    spread: dict = field(default_factory=dict)
    poses: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The ``conecal/geometry@1`` object (or ``conecal/poses@1`` for the single-view method)."""
        d = result_dict(self.geometry, self.method, self.phantom_center_mm, self.R_phantom2scanner,
                        self.shift_direction, self.residuals)
        d["spread"] = spread_summary(self.spread)
        if self.poses:
            d["per_view_poses"] = [_pose_dict(p) for p in self.poses]
        if self.warnings:
            d["warnings"] = list(self.warnings)
        d.update(self.extra)
        return d


def _pose_dict(p) -> dict:
    vp = p.pose_in_phantom
    return {
        "sdd_mm": p.D_mm,
        "sdd_values_mm": list(p.D_values_mm),
        "principal_point_mm": [float(x) for x in p.principal_point_mm],
        "tau0": p.tau0,
        "Theta": p.Theta.tolist(),
        "source_in_phantom_mm": vp.source_mm.tolist(),
        "detector_ref_in_phantom_mm": vp.detector_origin_mm.tolist(),
        "u_axis_in_phantom": vp.u_axis.tolist(),
        "v_axis_in_phantom": vp.v_axis.tolist(),
        "orthogonality_error": p.orthogonality_error,
    }


def view_coefficients(phantom, view) -> Coefficients:
    """Coefficients a, b, c of eq. (11) for one view of an octahedron or point set."""
    if isinstance(phantom, Octahedron):
        return octahedron_coefficients(view.markers, phantom.delta_mm)
    labels = [k for k in phantom.labels if k in view.markers]
    off = np.array([phantom.points[k] for k in labels])
    return linear_coefficients(off, view.uv(labels))


def pi_pairs(views) -> list[tuple[int, int]]:
    """Pairs of unshifted views whose stage angles differ by pi (the two-view method's input)."""
    idx = [i for i, v in enumerate(views) if v.shift_mm == 0]
    pairs, used = [], set()
    for i in idx:
        if i in used:
            continue
        for j in idx:
            if j != i and j not in used and abs(angle_distance(views[j].angle_rad, views[i].angle_rad) - math.pi) < 1e-7:
                pairs.append((i, j))
                used.update((i, j))
                break
    return pairs


def calibrate(meas: Measurements, method: str = "auto") -> CalibrationResult:
    """Determine the scanner geometry from marker measurements by the paper's analytic method.

    Parameters
    ----------
    meas : Measurements
    method : {"auto", "two-view", "single-view", "beta-zero"}
        ``auto`` picks ``beta-zero`` for a point phantom, ``single-view`` for one view of an
        octahedron and ``two-view`` for several.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    ConecalError
        If the views do not fit the method or the data are degenerate.
    """
    if method not in ("auto",) + ANALYTIC_METHODS:
        raise ConecalError(f"unknown analytic method {method!r}; choose one of auto, {', '.join(ANALYTIC_METHODS)}")
    ph = meas.phantom
    if method == "auto":
        method = next((m.name for m in ANALYTIC.values() if ph.kind in m.kinds and m.auto(len(meas.views))), None)
        if method is None:
            raise ConecalError(
                "a 'points' phantom has no closed-form two-view solution in the paper; use the refinement "
                "(conecal calibrate without --method, or conecal.calibrate_best)"
            )
    m = ANALYTIC[method]
    if ph.kind not in m.kinds:
        raise ConecalError(f"the {m.title} needs {m.needs}, got a {ph.kind} phantom")
    return m.run(meas)


def _calibrate_single_view(meas: Measurements) -> CalibrationResult:
    poses = [single_view_pose(view_coefficients(meas.phantom, v)) for v in meas.views]
    res = []
    for p, v in zip(poses, meas.views):
        off = meas.phantom.offsets_mm
        pred = p.coefficients.predict(off)
        res.append({k: np.asarray(v.markers[k]) - pred[i] for i, k in enumerate(meas.phantom.labels)})
    spread = {"D_mm": [p.D_mm for p in poses]}
    return CalibrationResult(geometry=None, method="single-view", phantom_center_mm=None, R_phantom2scanner=None,
                             points_mm={}, shift_direction=None, residuals=res,
                             rms_mm=summarize_residuals(res)["rms_mm"], spread=spread, poses=poses)


def _calibrate_two_view(meas: Measurements) -> CalibrationResult:
    views = meas.views
    pairs = pi_pairs(views)
    if not pairs:
        got = ", ".join(f"{v.angle_deg:g}" for v in views if v.shift_mm == 0) or "none"
        raise DegenerateConfigurationError(
            f"the two-view method needs two unshifted views 180 deg apart (unshifted views at: {got} deg); "
            "add the view at the opposite angle, or use --method single-view for the pose of each view"
        )
    ph: Octahedron = meas.phantom
    coefs, poses, view_errors = _view_poses(ph, views)
    sols, failures = _pair_solutions(views, pairs, poses, view_errors)
    warns = []
    # with many pairs a few may fail (outlier markers); most must agree
    if failures and (len(pairs) < 3 or len(failures) > len(pairs) // 2):
        raise failures[0][1]
    if failures:
        warns.append(f"{len(failures)} of {len(pairs)} pairs of views were inconsistent and left out: "
                     + "; ".join(f"{views[i].angle_deg:g}/{views[j].angle_deg:g} deg" for (i, j), _ in failures[:5]))
        pairs = [p for p in pairs if p not in {f[0] for f in failures}]
    geometry, center, A, spread = _combine_pairs(sols)
    alpha = min(abs(s.alpha_zh) for _, s in sols)
    if alpha < 0.3:
        warns.append(f"alpha_zh = {alpha:.2f}: the phantom's h axis is far from the rotation axis; beta and gamma are less precise")
    extra = {"alpha_zh": float(alpha), "measured_rotation_deg": [s.measured_rotation_deg for _, s in sols],
             "pairs": [[views[i].angle_deg, views[j].angle_deg] for i, j in pairs]}
    e = _two_view_shift(views, coefs, view_errors, geometry, center, extra, warns)
    used = {i for p in pairs for i in p} | {k for k, v in enumerate(views) if v.shift_mm != 0}
    ignored = [views[k].angle_deg for k in range(len(views)) if k not in used]
    if ignored:
        warns.append(f"views at {ignored} deg have no partner 180 deg apart and were not used by the two-view method")
    points = ph.points_mm(center, A)
    res = reprojection_residuals(geometry, points, views, e)
    return CalibrationResult(geometry=geometry, method="two-view", phantom_center_mm=center, R_phantom2scanner=A,
                             points_mm=points, shift_direction=e, residuals=res,
                             rms_mm=summarize_residuals(res)["rms_mm"], spread=spread,
                             poses=[p for p in poses if p is not None], warnings=warns,
                             extra=extra)


def _view_poses(ph, views):
    """The coefficients and single-view pose of every view (None where degenerate) and the errors by view index."""
    coefs, poses, view_errors = [], [], {}
    for k, v in enumerate(views):
        try:
            coefs.append(view_coefficients(ph, v))
            poses.append(single_view_pose(coefs[-1]))
        except ConecalError as exc:  # a degenerate view; fatal only if it leaves too few pairs
            coefs.append(None)
            poses.append(None)
            view_errors[k] = exc
    return coefs, poses, view_errors


def _pair_solutions(views, pairs, poses, view_errors):
    """The two-view solution of each pair as (angle of its first view, solution), and the failed pairs with their errors."""
    sols, failures = [], []
    for i, j in pairs:
        try:
            for k in (i, j):
                if k in view_errors:
                    raise view_errors[k]
            s = two_view_geometry(poses[i], poses[j])
            if abs(s.measured_rotation_deg - 180.0) > ANGLE_TOLERANCE_DEG:
                raise InconsistentDataError(
                    f"views at {views[i].angle_deg:g} and {views[j].angle_deg:g} deg are declared 180 deg apart, but the "
                    f"phantom turned by {s.measured_rotation_deg:.2f} deg between them; check the stage angles and the labels"
                )
        except ConecalError as exc:
            failures.append(((i, j), exc))
            continue
        sols.append((views[i].angle_rad, s))
    return sols, failures


def _combine_pairs(sols):
    """The geometry, phantom centre and rotation combined over the pairs, and the spread over them."""
    omegas = np.array([s.geometry.omega for _, s in sols])
    centers = np.array([rot_z(-a) @ s.center_mm for a, s in sols])
    # one pair: the paper's formulas; several: the median over pairs, robust to a bad pair
    combine = (lambda x: np.median(x, axis=0)) if len(sols) >= 3 else (lambda x: x.mean(0))
    geometry = ScannerGeometry.from_omega_vector(combine(omegas))
    center = combine(centers)
    A = nearest_orthogonal(sum(rot_z(-a) @ s.R_phantom2scanner for a, s in sols))
    spread = {}
    for _, s in sols:
        for k, val in s.spread.items():
            spread.setdefault(k, []).extend(val)
    if len(sols) > 1:
        names = ("beta_deg", "gamma_deg", "Fx_mm", "Fy_mm", "D_pairs_mm", "Pu_pairs_mm", "Pv_pairs_mm")
        for n, col in zip(names, omegas.T):
            spread[n] = np.degrees(col).tolist() if n.endswith("_deg") else col.tolist()
    return geometry, center, A, spread


def _two_view_shift(views, coefs, view_errors, geometry, center, extra, warns):
    """The shift direction e from the shifted views (None without any); adds its scale and residuals to ``extra``."""
    e = None
    shifted = [(v.angle_rad, v.shift_mm, coefs[k]) for k, v in enumerate(views) if v.shift_mm != 0 and coefs[k] is not None]
    if any(v.shift_mm != 0 for v in views) and not shifted:
        raise next(iter(view_errors.values()))
    if shifted:
        sd = shift_direction(geometry, center, shifted)
        e = sd["direction"]
        extra["shift_scale"] = sd["scale"]
        extra["shift_residual_mm"] = sd["residual_mm"].tolist()
        if abs(sd["scale"] - 1) > 0.05:
            warns.append(
                f"the phantom moved {sd['scale']:.3f} times the declared shift_mm: check the shift values and their unit (mm)"
            )
    return e


def _calibrate_beta_zero(meas: Measurements) -> CalibrationResult:
    ph: PointPhantom = meas.phantom
    views = meas.views
    if any(v.shift_mm != 0 for v in views):
        raise ConecalError("the beta-zero method (section 5) takes views without shift; remove the shifted views")
    ang = np.array([v.angle_rad for v in views])
    uv = np.array([v.markers["p"] for v in views])
    if len(views) == 4:
        try:
            coef, ref = quarter_turn_coefficients(ang, uv, ph.radius_mm)
            sub = "quarter-turn (eqs. 38-45)"
        except DegenerateConfigurationError as exc:
            if "pi/2 steps" not in str(exc):
                raise
            raise DegenerateConfigurationError(
                "four views that are not at 90 deg steps: section 5 needs views at theta, theta+90, theta+180, "
                "theta+270 deg, or five or more views at any known angles"
            ) from None
    elif len(views) >= 5:
        coef, ref = rational_fit_coefficients(ang, uv, ph.radius_mm)
        sub = "rational fit (eq. 46)"
    else:
        raise DegenerateConfigurationError(
            f"{len(views)} views of the point: section 5 needs four views at 90 deg steps or five or more views"
        )
    sol = beta_zero_geometry(coef, ph.radius_mm, ref)
    points = {"p": sol.point_mm}
    res = reprojection_residuals(sol.geometry, points, views)
    warns = ["beta_deg is held at 0 deg, not measured (section 5 assumes beta = 0 exactly; one circle of one point "
             "cannot confirm it: on the paper's section 7 scanner beta = 0.1 deg biases Pv by -0.26 mm); use an "
             "octahedron or two balls at different heights if the detector tilt is unknown"]
    held = [{"parameter": "beta_deg", "value": 0.0, "unit": "deg", "held_by": "method", "reason": BETA_ZERO_REASON,
             "freed_value": None, "freed_std": None, "testable": False, "contradicted": False, "effect_per_unit": {}}]
    if abs(sol.point_mm[2]) < 0.05 * ph.radius_mm:
        warns.append(f"z0 = {sol.point_mm[2]:.3f} mm is small: the point is close to the central plane and the result is unstable")
    return CalibrationResult(geometry=sol.geometry, method=f"beta-zero: {sub}", phantom_center_mm=sol.center_mm,
                             R_phantom2scanner=None, points_mm=points, shift_direction=None, residuals=res,
                             rms_mm=summarize_residuals(res)["rms_mm"], spread={}, warnings=warns,
                             extra={"point_mm": sol.point_mm.tolist(), **sol.diagnostics,
                                    "fixed_parameters": ["beta_deg"], "held_parameters": held})


@dataclass(frozen=True)
class AnalyticMethod:
    """One of the paper's analytic methods: the phantom kinds it serves and when ``auto`` picks it.

    Attributes
    ----------
    name : str
        The ``method`` argument of :func:`calibrate` (and ``conecal calibrate --method``).
    kinds : tuple of str
        The ``kind`` of the phantoms it takes (:data:`conecal.model.phantoms.PHANTOM_KINDS`).
    run : callable
        ``run(meas) -> CalibrationResult``.
    auto : callable
        ``auto(n_views) -> bool``: whether ``method="auto"`` picks it for that many views.
    title, needs : str
        For the message that refuses another phantom.
    """

    name: str
    kinds: tuple
    run: object
    auto: object
    title: str
    needs: str


#: The analytic methods by name (``auto`` picks the one that serves the phantom's kind and view count).
ANALYTIC = {m.name: m for m in (
    AnalyticMethod("two-view", ("octahedron",), _calibrate_two_view, lambda n: n != 1, "two-view method",
                   "an octahedron phantom"),
    AnalyticMethod("single-view", ("octahedron",), _calibrate_single_view, lambda n: n == 1, "single-view method",
                   "an octahedron phantom"),
    AnalyticMethod("beta-zero", ("point",), _calibrate_beta_zero, lambda n: True, "beta-zero method (section 5)",
                   "a point phantom"),
)}
#: Their names.
ANALYTIC_METHODS = tuple(ANALYTIC)
