r"""Least-squares refinement over all views, and the uncertainty of the result.

The analytic method uses two views; noise then propagates strongly. The refinement fits the
scanner geometry Omega (eq. 7), the phantom pose (p0 and A, eq. 10), the shift direction e and,
optionally, the phantom's own point coordinates (bundle adjustment) to every marker of every
view at any stage angles, by maximum likelihood under Gaussian marker noise
(:func:`scipy.optimize.least_squares`, trust-region reflective):

.. math::

    \min \sum_{k, j} \| (u, v)_{kj} - \pi_\Omega(R_z(\theta_k)(p_0 + \mathcal{A} q_j) + s_k \mathbf{e}) \|^2 .

Robustness: a first pass with a soft-L1 loss at the robust noise scale finds markers whose
leverage-standardised residual exceeds ``outlier_sigma`` robust standard deviations (the
robust sigma is the MAD of the standardised residuals; 4.3 sigma is the 1e-4 tail of a
2-D Gaussian); they are reported and left out of the final, plain least-squares pass, whose estimate is efficient and whose covariance
:math:`\hat\sigma^2 (J^T J)^{-1}` uses the noise level estimated from the residuals.

:func:`crlb` gives the Cramer-Rao bound of the same model for a planned setup and noise level.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from conecal.errors import ConecalError, DegenerateConfigurationError, NoRedundancyError
from conecal.io.formats import Measurements, geometry_to_dict
from conecal.model.geometry import ScannerGeometry, project_omega
from conecal.model.phantoms import Octahedron, PointPhantom, PointSet

__all__ = ["OUTPUT_KEYS", "RefinementResult", "refine", "crlb", "refine_per_view", "output_names"]

#: Residuals below this (0.1 nm) are rounding, not noise: no marker is called an outlier for less.
NOISE_FLOOR_MM = 1e-7

SCANNER_PARAMS = ("beta_rad", "gamma_rad", "Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm")

#: The geometry file's keys that get a standard deviation, with their shapes.
OUTPUT_KEYS = (("beta_deg", 1), ("gamma_deg", 1), ("source_mm", 3), ("detector_ref_mm", 3), ("sdd_mm", 1),
               ("principal_point_mm", 2), ("phantom_center_mm", 3))


def output_names(with_shift: bool = False) -> list[str]:
    """Order of the covariance matrix: each key of :data:`OUTPUT_KEYS` expanded, e.g. source_mm[0]."""
    names = []
    for k, n in OUTPUT_KEYS + ((("shift_direction", 3),) if with_shift else ()):
        names += [k] if n == 1 else [f"{k}[{i}]" for i in range(n)]
    return names


def _tangent_basis(e):
    e = e / np.linalg.norm(e)
    a = np.array([1.0, 0, 0]) if abs(e[0]) < 0.9 else np.array([0, 1.0, 0])
    t1 = np.cross(e, a)
    t1 /= np.linalg.norm(t1)
    return e, t1, np.cross(e, t1)


class _Model:
    """The joint model: parameter layout, prediction and reported outputs."""

    def __init__(self, meas: Measurements, init: dict, fixed=(), bundle=False, known_distance=None):
        ph = meas.phantom
        self.phantom = ph
        self.is_point = isinstance(ph, PointPhantom)
        if self.is_point:
            self.labels = ["p"]
            self.q0 = np.zeros((1, 3))
        else:
            self.labels = list(ph.labels)
            self.q0 = np.asarray(ph.offsets_mm, dtype=float)
        lab_index = {k: i for i, k in enumerate(self.labels)}
        vk, pj, obs = [], [], []
        for k, v in enumerate(meas.views):
            for lab, uv in v.markers.items():
                vk.append(k)
                pj.append(lab_index[lab])
                obs.append(uv)
        self.vk, self.pj = np.array(vk), np.array(pj)
        self.obs = np.array(obs, dtype=float)
        self.theta = meas.angles_rad
        self.shift = meas.shifts_mm
        self.has_shift = bool(np.any(self.shift != 0))
        self.init = init
        names = list(SCANNER_PARAMS)
        if self.is_point:
            names += ["alpha0_rad", "z0_mm"]
        else:
            names += ["x0_mm", "y0_mm", "z0_mm", "rot_x", "rot_y", "rot_z"]
        if self.has_shift:
            names += ["e_1", "e_2"]
        self.bundle = bool(bundle) and not self.is_point
        if self.bundle:
            names += [f"q[{lab}][{c}]" for lab in self.labels for c in "tsh"]
        # rotations are parametrised in a basis; for points on one line the turn about it is not seen
        self.Bmat = np.eye(3)
        if not self.is_point:
            A0 = np.asarray(init["R_phantom2scanner"], dtype=float)
            sv, vt = np.linalg.svd(self.q0 - self.q0.mean(0))[1:]
            if len(self.q0) < 3 or sv[1] < 1e-9 * max(sv[0], 1e-12):
                line = A0 @ vt[0]
                _, n1, n2 = _tangent_basis(line)
                self.Bmat = np.stack([n1, n2, line], 1)
                fixed = tuple(fixed) + (("rot_z",) if "rot_z" not in fixed else ())
        bad = [f for f in fixed if f not in names]
        if bad:
            raise ConecalError(f"cannot hold {bad} fixed; parameters are {', '.join(names)}")
        self.all_names = names
        self.fixed = tuple(fixed)
        self.free = [n for n in names if n not in self.fixed]
        x_all = np.zeros(len(names))
        om = init["geometry"].omega
        x_all[:7] = om
        if self.is_point:
            p = init["point_mm"]
            x_all[7], x_all[8] = math.atan2(p[1], p[0]), p[2]
            self.radius = ph.radius_mm
        else:
            x_all[7:10] = init["center_mm"]
            self.A0 = np.asarray(init["R_phantom2scanner"], dtype=float)
        if self.has_shift:
            e0 = init.get("shift_direction")
            if e0 is None:
                e0 = np.array([0.0, 0.0, 1.0])
            self.e0, self.t1, self.t2 = _tangent_basis(np.asarray(e0, dtype=float))
        self.x_all0 = x_all
        for n, val in init.get("fixed_values", {}).items():
            if n in names:
                x_all[names.index(n)] = val
        self.idx_free = np.array([names.index(n) for n in self.free])
        self.known_distance = known_distance
        if self.bundle:
            if known_distance is None:
                a, b = 0, 1
                self.known_distance = (self.labels[a], self.labels[b], float(np.linalg.norm(self.q0[a] - self.q0[b])))
            la, lb, dist = self.known_distance
            self.kd_idx = (lab_index[la], lab_index[lb], float(dist))

    def full(self, x_free):
        x = self.x_all0.copy()
        x[self.idx_free] = x_free
        return x

    def unpack(self, x):
        om = x[:7]
        if self.is_point:
            a0, z0 = x[7], x[8]
            P = np.array([[self.radius * math.cos(a0), self.radius * math.sin(a0), z0]])
            c = np.array([0.0, 0.0, z0])
            A = None
            q = None
            off = 9
        else:
            c = x[7:10]
            A = Rotation.from_rotvec(self.Bmat @ x[10:13]).as_matrix() @ self.A0
            off = 13
            q = self.q0
            if self.bundle:
                nb = 3 * len(self.labels)
                q = self.q0 + x[off + (2 if self.has_shift else 0):][:nb].reshape(-1, 3)
            P = c + q @ A.T
        e = None
        if self.has_shift:
            e = self.e0 + x[off] * self.t1 + x[off + 1] * self.t2
            e = e / np.linalg.norm(e)
        return om, c, A, e, P, q

    def predict(self, x):
        om, c, A, e, P, q = self.unpack(x)
        X = P[self.pj]
        th = self.theta[self.vk]
        ct, st = np.cos(th), np.sin(th)
        Xr = np.stack([ct * X[:, 0] - st * X[:, 1], st * X[:, 0] + ct * X[:, 1], X[:, 2]], 1)
        if e is not None:
            Xr = Xr + self.shift[self.vk][:, None] * e
        return project_omega(om, Xr)[0]

    def gauge_rows(self, x):
        """Bundle adjustment: fix translation, rotation and scale of the phantom's own points."""
        if not self.bundle:
            return np.zeros(0)
        *_, q = self.unpack(x)
        dq = q - self.q0
        ia, ib, dist = self.kd_idx
        w = 1e3
        return w * np.concatenate([dq.sum(0), np.cross(self.q0, dq).sum(0), [np.linalg.norm(q[ia] - q[ib]) - dist]])

    def residuals(self, x_free, mask=None):
        x = self.full(x_free)
        r = (self.predict(x) - self.obs)
        if mask is not None:
            r = r[mask]
        return np.concatenate([r.ravel(), self.gauge_rows(x)])

    def outputs(self, x) -> np.ndarray:
        om, c, A, e, P, q = self.unpack(x)
        g = ScannerGeometry.from_omega_vector(om)
        v = [math.degrees(om[0]), math.degrees(om[1]), om[2], om[3], 0.0, *g.detector_ref, g.D_mm, g.Pu_mm, g.Pv_mm, *c]
        if e is not None:
            v += list(e)
        return np.array(v)


@dataclass(frozen=True)
class RefinementResult:
    """The refined geometry with its uncertainty.

    Attributes
    ----------
    geometry : ScannerGeometry
    phantom_center_mm, R_phantom2scanner, shift_direction, point_mm
        The fitted phantom pose (at stage angle 0, no shift).
    sigma_mm : float
        Marker noise (standard deviation per coordinate) estimated from the residuals.
    std : dict
        One standard deviation for each key of :data:`OUTPUT_KEYS` (same shapes and units).
    covariance : ndarray
        Covariance of the reported values in the order of :attr:`covariance_order`.
    outliers : list of dict
        Markers left out as outliers: view index, angle, label, residual (mm).
    phantom_points_mm : dict or None
        Bundle adjustment: the fitted point coordinates in the phantom frame.
    """

    geometry: ScannerGeometry
    method: str
    phantom_center_mm: np.ndarray
    R_phantom2scanner: np.ndarray | None
    shift_direction: np.ndarray | None
    point_mm: np.ndarray | None
    residuals: list
    rms_mm: float
    sigma_mm: float
    std: dict
    covariance: np.ndarray
    covariance_order: list
    parameter_std: dict
    outliers: list
    converged: bool
    message: str
    dof: int
    fixed: tuple = ()
    phantom_points_mm: dict | None = None
    phantom_deviation_mm: dict | None = None
    warnings: list = field(default_factory=list)
    start: dict = field(default_factory=dict)

    @property
    def t95(self) -> float:
        """Two-sided 95 % quantile of Student's t with the fit's degrees of freedom."""
        from scipy.stats import t

        return float(t.ppf(0.975, max(self.dof, 1)))

    def interval95(self, key: str):
        """(low, high) of the 95 % confidence interval of a reported key."""
        v = np.asarray(_value_of(self, key), dtype=float)
        h = self.t95 * np.asarray(self.std[key], dtype=float)
        return v - h, v + h

    def to_dict(self) -> dict:
        from conecal.calibrate.quality import result_dict

        d = result_dict(self.geometry, self.method, self.phantom_center_mm, self.R_phantom2scanner,
                        self.shift_direction, self.residuals)
        if self.point_mm is not None:
            d["point_mm"] = [float(x) for x in self.point_mm]
        d["std"] = {k: v for k, v in self.std.items()}
        d["ci95_halfwidth"] = {k: (np.asarray(v) * self.t95).tolist() for k, v in self.std.items()}
        d["covariance"] = self.covariance.tolist()
        d["covariance_order"] = list(self.covariance_order)
        d["noise_sigma_mm"] = self.sigma_mm
        d["degrees_of_freedom"] = self.dof
        d["outliers"] = self.outliers
        d["fixed_parameters"] = list(self.fixed)
        d["converged"] = self.converged
        if self.phantom_points_mm is not None:
            d["phantom_points_mm"] = {k: [float(x) for x in v] for k, v in self.phantom_points_mm.items()}
            d["phantom_deviation_mm"] = self.phantom_deviation_mm
        if self.warnings:
            d["warnings"] = list(self.warnings)
        if self.start:
            from conecal.calibrate.analytic import _spread_summary

            d["start"] = {k: v for k, v in self.start.items() if k != "spread"}
            d["spread"] = _spread_summary(self.start.get("spread", {}))
        return d


def _value_of(res, key: str):
    g = res.geometry
    return {"beta_deg": g.beta_deg, "gamma_deg": g.gamma_deg, "source_mm": g.source, "detector_ref_mm": g.detector_ref,
            "sdd_mm": g.D_mm, "principal_point_mm": g.principal_point_mm, "phantom_center_mm": res.phantom_center_mm,
            "shift_direction": res.shift_direction}[key]


def _std_dict(values_std: np.ndarray, with_shift: bool) -> dict:
    out, i = {}, 0
    for k, n in OUTPUT_KEYS + ((("shift_direction", 3),) if with_shift else ()):
        out[k] = float(values_std[i]) if n == 1 else [float(x) for x in values_std[i:i + n]]
        i += n
    return out


def _output_jacobian(model: _Model, x_free: np.ndarray) -> np.ndarray:
    return _numeric_jacobian(lambda z: model.outputs(model.full(z)), x_free)


def _covariances(model: _Model, x_free, J, sigma):
    JTJ = J.T @ J
    try:
        cov_x = sigma**2 * np.linalg.inv(JTJ)
    except np.linalg.LinAlgError:
        raise DegenerateConfigurationError("the views do not determine all parameters (singular normal matrix)") from None
    cond = np.linalg.cond(JTJ)
    G = _output_jacobian(model, x_free)
    cov_out = G @ cov_x @ G.T
    return cov_x, cov_out, cond


def _start(meas: Measurements) -> tuple[dict, str]:
    """Analytic starting point: two-view pairs, or per-view poses at any angles, or section 5."""
    from conecal.calibrate.analytic import calibrate, view_coefficients
    from conecal.calibrate.section3 import single_view_pose
    from conecal.calibrate.poses import geometry_from_poses
    from conecal.calibrate.analytic import _pi_pairs

    ph = meas.phantom
    if isinstance(ph, PointPhantom):
        r = calibrate(meas, "beta-zero")
        return {"geometry": r.geometry, "point_mm": np.asarray(r.extra["point_mm"]), "spread": r.spread}, r.method
    if isinstance(ph, Octahedron) and _pi_pairs(meas.views):
        r = calibrate(meas, "two-view")
        return {"geometry": r.geometry, "center_mm": r.phantom_center_mm, "R_phantom2scanner": r.R_phantom2scanner,
                "shift_direction": r.shift_direction, "spread": r.spread, "warnings": r.warnings}, "two-view"
    if isinstance(ph, PointSet) and len(ph.labels) < 6:
        return _start_few_points(meas), "section 5 per point, scale from the phantom's known distances"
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
        from conecal.calibrate.section3 import shift_direction

        sh = [(v.angle_rad, v.shift_mm, view_coefficients(ph, v)) for v in meas.views if v.shift_mm != 0]
        init["shift_direction"] = shift_direction(g, c, sh)["direction"]
    return init, "per-view poses"


def _start_few_points(meas: Measurements) -> dict:
    """A start for a phantom of a few points (e.g. two balls at different heights, Noo et al. 2000).

    Each point's track is a circle: the fit of eq. (46) with a unit radius gives D, P and gamma
    (they do not depend on the radius) and, with beta = 0 assumed for the start, the source and
    the point up to the point's unknown radius (the scene scales with it). One Fx for all points
    fixes the ratios of the radii; the phantom's known distances fix the scale. The refinement
    then frees beta.
    """
    from conecal.calibrate.section5 import beta_zero_geometry, rational_fit_coefficients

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
    qc, Pc = q.mean(0), P.mean(0)
    U, _, Vt = np.linalg.svd((P - Pc).T @ (q - qc))
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    A = U @ np.diag([1.0, 1.0, d]) @ Vt
    return {"geometry": ScannerGeometry.from_omega_vector(om), "center_mm": Pc - A @ qc, "R_phantom2scanner": A}


def refine(meas: Measurements, *, init: dict | None = None, fixed=(), fixed_values: dict | None = None,
           robust: bool = True, outlier_sigma: float = 4.3, bundle: bool = False, known_distance=None,
           max_nfev: int | None = None) -> RefinementResult:
    """Joint least-squares fit of the geometry and the phantom pose to every marker of every view.

    Parameters
    ----------
    meas : Measurements
        Octahedron, point-set or point phantom, any stage angles and shifts.
    init : dict, optional
        Starting point with keys ``geometry``, ``center_mm``, ``R_phantom2scanner`` (or
        ``point_mm`` for the point phantom) and ``shift_direction``; by default the analytic
        solution (two-view pairs, else per-view poses at any angles, else section 5).
    fixed : sequence of str
        Parameters held at their starting value (or at ``fixed_values``), e.g. ``("beta_rad",)``.
        The point phantom holds ``beta_rad`` fixed at 0 unless told otherwise (section 5: one
        circle cannot determine beta).
    robust : bool
        Find and leave out outlier markers (residual > ``outlier_sigma`` robust sigmas).
    bundle : bool
        Also fit the phantom's own point coordinates, its scale fixed by ``known_distance``
        (label_a, label_b, distance_mm); default: the nominal distance of the first two points.

    Returns
    -------
    RefinementResult
    """
    start_name = "given"
    if init is None:
        init, start_name = _start(meas)
    init = dict(init)
    fixed = tuple(fixed)
    if isinstance(meas.phantom, PointPhantom) and "beta_rad" not in fixed:
        fixed = fixed + ("beta_rad",)
        fixed_values = {"beta_rad": 0.0, **(fixed_values or {})}
    if fixed_values:
        init["fixed_values"] = fixed_values
    model = _Model(meas, init, fixed, bundle, known_distance)
    x0 = model.x_all0[model.idx_free]
    n_obs = model.obs.size
    n_par = x0.size - (7 if model.bundle else 0)
    if n_obs <= n_par:
        raise NoRedundancyError(
            f"{n_obs} marker coordinates for {n_par} free parameters: add views or hold parameters fixed"
        )
    mask = np.ones(len(model.obs), dtype=bool)
    warnings = []
    outliers = []

    x = x0
    if robust:
        r0 = (model.predict(model.full(x)) - model.obs)
        s0 = max(1.4826 * float(np.median(np.abs(r0))), 1e-6)
        sol = least_squares(lambda z: model.residuals(z), x, loss="soft_l1", f_scale=s0, x_scale="jac",
                            max_nfev=max_nfev, method="trf")
        x = sol.x
        r = (model.predict(model.full(x)) - model.obs)
        # standardise by the leverage: with few views the fit absorbs much of each residual
        Jn = _numeric_jacobian(lambda z: model.residuals(z), x)
        try:
            lev = np.einsum("ij,ji->i", Jn, np.linalg.solve(Jn.T @ Jn, Jn.T))[: r.size].reshape(r.shape)
        except np.linalg.LinAlgError:
            lev = np.zeros_like(r)
        rs = r / np.sqrt(np.clip(1.0 - lev, 1e-3, None))
        s_rob = max(1.4826 * float(np.median(np.abs(rs))), NOISE_FLOOR_MM)  # noiseless data: no false outliers
        norm = np.linalg.norm(r, axis=1)
        mask = np.linalg.norm(rs, axis=1) <= outlier_sigma * s_rob
        if mask.sum() < len(mask):
            for i in np.flatnonzero(~mask):
                k = int(model.vk[i])
                outliers.append({"view": k, "angle_deg": float(meas.views[k].angle_deg), "label": model.labels[model.pj[i]],
                                 "residual_mm": float(norm[i]),
                                 "residual_sigma": float(np.linalg.norm(rs[i]) / s_rob)})
        if model.obs[mask].size <= n_par:
            raise DegenerateConfigurationError("too many markers look like outliers; check the labels and the angles")
    for _ in range(3):
        sol = least_squares(lambda z: model.residuals(z, mask), x, x_scale="jac", max_nfev=max_nfev, method="trf",
                            xtol=1e-12, ftol=1e-12, gtol=1e-12)
        x = sol.x
        if mask.all():
            break
        # re-admit markers that the plain fit of the others explains (the robust pass, with few
        # views, can leave a good marker with a large residual)
        r_all = model.predict(model.full(x)) - model.obs
        r_in = r_all[mask]
        s_hat = max(math.sqrt((r_in**2).sum() / max(r_in.size - n_par, 1)), NOISE_FLOOR_MM)
        # prediction residual of a left-out marker: variance s^2 (1 + j^T (J^T J)^-1 j)
        Jall = _numeric_jacobian(lambda z: model.residuals(z), x)
        Jin = sol.jac
        Nin = np.linalg.pinv(Jin.T @ Jin)
        Jout = Jall[: r_all.size].reshape(len(r_all), 2, -1)
        h_out = np.einsum("mcp,pq,mcq->mc", Jout, Nin, Jout)
        z = r_all / (s_hat * np.sqrt(1.0 + h_out))
        back = (~mask) & (np.linalg.norm(z, axis=1) <= outlier_sigma)
        if not back.any():
            break
        mask = mask | back
    if outliers:
        kept = {(int(model.vk[i]), model.labels[model.pj[i]]) for i in np.flatnonzero(~mask)}
        outliers = [o for o in outliers if (o["view"], o["label"]) in kept]
    rfull = model.predict(model.full(x)) - model.obs
    rin = rfull[mask]
    dof = int(rin.size - n_par)
    sigma = float(np.sqrt((rin**2).sum() / dof)) if dof > 0 else float("nan")
    if not np.isfinite(sigma):
        raise DegenerateConfigurationError("no redundancy left to estimate the noise: add views")
    cov_x, cov_out, cond = _covariances(model, x, sol.jac, sigma)
    if cond > 1e14:
        warnings.append("the fit is nearly singular: some parameters are poorly determined by these views")
    xf = model.full(x)
    om, c, A, e, P, q = model.unpack(xf)
    geometry = ScannerGeometry.from_omega_vector(om)
    std_out = np.sqrt(np.clip(np.diag(cov_out), 0, None))
    # residual dicts per view
    res = [dict() for _ in meas.views]
    for i, (k, j) in enumerate(zip(model.vk, model.pj)):
        res[k][model.labels[j]] = -rfull[i]  # measured - predicted
    rms = float(np.sqrt((rin**2).sum(1).mean()))
    par_std = {n: float(s) for n, s in zip(model.free, np.sqrt(np.clip(np.diag(cov_x), 0, None)))}
    pp, dev = None, None
    if model.bundle:
        pp = {lab: q[i] for i, lab in enumerate(model.labels)}
        dev = _deviation_from_drawing(model.q0, q, model.labels)
    if outliers:
        warnings.append(f"{len(outliers)} marker(s) left out as outliers (residual > {outlier_sigma:g} robust sigmas)")
    if not sol.success:
        warnings.append(f"the optimiser stopped early: {sol.message}")
    method = "refined least squares" + (" with bundle adjustment" if model.bundle else "")
    return RefinementResult(
        geometry=geometry, method=f"{method} (start: {start_name})", phantom_center_mm=np.asarray(c),
        R_phantom2scanner=A, shift_direction=e, point_mm=P[0] if model.is_point else None, residuals=res, rms_mm=rms,
        sigma_mm=sigma, std=_std_dict(std_out, e is not None), covariance=cov_out,
        covariance_order=output_names(e is not None), parameter_std=par_std, outliers=outliers,
        converged=bool(sol.success), message=str(sol.message), dof=dof, fixed=model.fixed, phantom_points_mm=pp,
        phantom_deviation_mm=dev, warnings=warnings,
        start={"method": start_name, "geometry": geometry_to_dict(init["geometry"]), "spread": init.get("spread", {})})


def _deviation_from_drawing(q_nom, q_fit, labels) -> dict:
    """Fitted minus nominal point coordinates after the best rigid alignment (Kabsch)."""
    a = q_fit - q_fit.mean(0)
    b = q_nom - q_nom.mean(0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(U @ Vt))
    R = U @ np.diag([1, 1, d]) @ Vt
    aligned = a @ R + q_nom.mean(0)
    dev = aligned - q_nom
    return {"rms_mm": float(np.sqrt((dev**2).sum(1).mean())), "max_mm": float(np.linalg.norm(dev, axis=1).max()),
            "per_point_mm": {lab: [float(x) for x in dv] for lab, dv in zip(labels, dev)}}


def crlb(geometry: ScannerGeometry, phantom, *, angles_deg, noise_mm: float, center_mm=None, R_phantom2scanner=None,
         point_mm=None, shifts_mm=None, shift_direction=None, fixed=(), bundle: bool = False) -> dict:
    """Cramer-Rao bound of every reported parameter for a planned setup and marker noise.

    Gaussian noise of standard deviation ``noise_mm`` on u and v of every marker. Returns
    ``{"std": {key: ...}, "covariance": ..., "covariance_order": [...]}``.
    """
    from conecal.io.formats import View

    ang = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    shifts = np.zeros_like(ang) if shifts_mm is None else np.broadcast_to(np.asarray(shifts_mm, float), ang.shape)
    if isinstance(phantom, PointPhantom):
        pts = {"p": np.asarray(point_mm, dtype=float)}
        init = {"geometry": geometry, "point_mm": pts["p"]}
        if "beta_rad" not in fixed:
            fixed = tuple(fixed) + ("beta_rad",)
    else:
        pts = phantom.points_mm(center_mm, R_phantom2scanner)
        init = {"geometry": geometry, "center_mm": np.asarray(center_mm, float), "R_phantom2scanner": R_phantom2scanner,
                "shift_direction": shift_direction}
    P = np.array([pts[k] for k in pts])
    views = []
    for a, s in zip(ang, shifts):
        uv = geometry.project(P, math.radians(a), s, shift_direction if s != 0 else None)
        views.append(View(angle_deg=float(a), shift_mm=float(s), markers={k: uv[i] for i, k in enumerate(pts)}))
    meas = Measurements(phantom=phantom, views=views)
    model = _Model(meas, init, tuple(fixed), bundle)
    x = model.x_all0[model.idx_free]
    J = _numeric_jacobian(lambda z: model.residuals(z), x)
    _, cov_out, _ = _covariances(model, x, J, noise_mm)
    e = shift_direction is not None and np.any(shifts != 0)
    return {"std": _std_dict(np.sqrt(np.clip(np.diag(cov_out), 0, None)), bool(e)), "covariance": cov_out,
            "covariance_order": output_names(bool(e))}


def _numeric_jacobian(f, x):
    f0 = f(x)
    J = np.empty((f0.size, x.size))
    for i in range(x.size):
        h = 1e-6 * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (f(xp) - f(xm)) / (2 * h)
    return J


def refine_per_view(meas: Measurements) -> list[dict]:
    """Section 8: refine the pose of every view on its own (no rotation axis assumed).

    Each view's nine pose parameters (source in the phantom frame, detector orientation, D, Pu,
    Pv) are fitted to its markers, starting from the analytic single-view pose.
    Returns one dict per view with the pose, its standard deviations and the RMS residual.
    """
    from conecal.calibrate.analytic import view_coefficients
    from conecal.calibrate.section3 import single_view_pose

    ph = meas.phantom
    if isinstance(ph, PointPhantom):
        raise ConecalError("the per-view pose needs a phantom with six or more points (octahedron or point set)")
    out = []
    for v in meas.views:
        labels = [k for k in ph.labels if k in v.markers]
        if isinstance(ph, Octahedron):
            q = ph.offsets_mm
        else:
            q = np.array([ph.points[k] for k in labels])
        obs = v.uv(labels)
        if obs.size <= 9:
            raise DegenerateConfigurationError(f"view at {v.angle_deg:g} deg: {obs.size} coordinates for 9 pose parameters")
        p = single_view_pose(view_coefficients(ph, v))
        T0 = p.Theta
        s0 = p.pose_in_phantom.source_mm

        def resid(z):
            T = Rotation.from_rotvec(z[3:6]).as_matrix() @ T0
            y = (q - z[:3]) @ T.T  # q - F in the detector frame
            tau = z[6] / (-y[:, 0])
            return (np.stack([z[7] + y[:, 1] * tau, z[8] + y[:, 2] * tau], 1) - obs).ravel()

        z0 = np.concatenate([s0, np.zeros(3), [p.D_mm], p.principal_point_mm])
        sol = least_squares(resid, z0, x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
        dof = obs.size - 9
        sig = float(np.sqrt((sol.fun**2).sum() / dof))
        cov = sig**2 * np.linalg.pinv(sol.jac.T @ sol.jac)
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        T = Rotation.from_rotvec(sol.x[3:6]).as_matrix() @ T0
        out.append({"angle_deg": v.angle_deg, "source_in_phantom_mm": sol.x[:3].tolist(), "Theta": T.tolist(),
                    "sdd_mm": float(sol.x[6]), "principal_point_mm": sol.x[7:9].tolist(),
                    "std": {"source_in_phantom_mm": sd[:3].tolist(), "orientation_rad": sd[3:6].tolist(),
                            "sdd_mm": float(sd[6]), "principal_point_mm": sd[7:9].tolist()},
                    "rms_mm": float(np.sqrt((sol.fun**2).reshape(-1, 2).sum(1).mean()))})
    return out
