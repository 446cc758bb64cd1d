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

:func:`conecal.uncertainty.crlb.crlb` gives the Cramer-Rao bound of the same model.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares

from conecal.calibration.refine.held import held_parameter_report, held_warning
from conecal.calibration.refine.model import JointModel, correlation_analysis, covariances
from conecal.calibration.refine.result import RefinementResult
from conecal.calibration.refine.views import misfit_views, misfit_warning
from conecal.calibration.section5 import BETA_ZERO_REASON
from conecal.errors import DegenerateConfigurationError, NoRedundancyError
from conecal.io.formats import geometry_to_dict
from conecal.measurements import Measurements
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import OMEGA_NAMES, held_std, output_names, reported_name, std_dict, unit
from conecal.model.phantoms import PointPhantom
from conecal.numerics import kabsch, numeric_jacobian

__all__ = ["refine", "NOISE_FLOOR_MM"]

#: Residuals below this (0.1 nm) are rounding, not noise: no marker is called an outlier for less.
NOISE_FLOOR_MM = 1e-7


def refine(meas: Measurements, *, init: dict, fixed=(), fixed_values: dict | None = None,
           robust: bool = True, outlier_sigma: float = 4.3, bundle: bool = False, known_distance=None,
           max_nfev: int | None = None, start_name: str = "given") -> RefinementResult:
    """Joint least-squares fit of the geometry and the phantom pose to every marker of every view.

    Parameters
    ----------
    meas : Measurements
        Octahedron, point-set or point phantom, any stage angles and shifts.
    init : dict
        Starting point with keys ``geometry``, ``center_mm``, ``R_phantom2scanner`` (or
        ``point_mm`` for the point phantom) and ``shift_direction``, e.g. the ``init`` of
        :func:`conecal.calibration.start.analytic_start`.
        :func:`conecal.calibration.pipeline.calibrate_best` (``method="refine"``) is the one place
        that runs the analytic start and then this refinement.
    fixed : sequence of str
        Parameters held at their starting value (or at ``fixed_values``), e.g. ``("beta_rad",)``.
        The point phantom holds ``beta_rad`` fixed at 0 unless told otherwise (section 5: one
        circle cannot determine beta).
    robust : bool
        Find and leave out outlier markers (residual > ``outlier_sigma`` robust sigmas).
    bundle : bool
        Also fit the phantom's own point coordinates, its scale fixed by ``known_distance``
        (label_a, label_b, distance_mm); default: the nominal distance of the first two points.
    max_nfev : int, optional
        Cap on the optimiser's function evaluations.
    start_name : str
        How ``init`` was found, for the result's ``method``.

    Returns
    -------
    RefinementResult
        With ``held`` (each held parameter: who holds it, why, what the data say when it is freed;
        :mod:`conecal.calibration.refine.held`) and ``misfit_views`` (views every marker of which was
        left out, with the angle they fit; :mod:`conecal.calibration.refine.views`), both said in
        ``warnings``.
    """
    init = dict(init)
    model, n_par, reasons = _build_model(meas, init, fixed, fixed_values, bundle, known_distance)
    x = model.x_all0[model.idx_free]
    mask = np.ones(len(model.obs), dtype=bool)
    outliers = []
    if robust:
        x, mask, outliers = _robust_pass(model, meas, x, n_par, outlier_sigma, max_nfev)
    sol, mask = _final_fit(model, x, mask, n_par, outlier_sigma, max_nfev)
    if outliers:
        kept = {(int(model.vk[i]), model.labels[model.pj[i]]) for i in np.flatnonzero(~mask)}
        outliers = [o for o in outliers if (o["view"], o["label"]) in kept]
    return _assemble_result(meas, model, init, sol, mask, n_par, outliers, outlier_sigma, start_name, reasons)


def _build_model(meas, init, fixed, fixed_values, bundle, known_distance):
    """The joint model (``init`` gains the fixed values), its number of free parameters and why the method holds
    parameters the caller did not (fit name -> reason); raises without redundancy."""
    fixed = tuple(fixed)
    reasons = {}
    if isinstance(meas.phantom, PointPhantom) and "beta_rad" not in fixed:
        fixed = fixed + ("beta_rad",)
        fixed_values = {"beta_rad": 0.0, **(fixed_values or {})}
        reasons["beta_rad"] = BETA_ZERO_REASON
    if fixed_values:
        init["fixed_values"] = fixed_values
    model = JointModel(meas, init, fixed, bundle, known_distance)
    x0 = model.x_all0[model.idx_free]
    if not np.all(np.isfinite(model.residuals(x0))):
        raise DegenerateConfigurationError(
            "the analytic start puts a marker on the source's plane (its projection is not finite): these views "
            "and this phantom do not determine the geometry; check the phantom's points, the labels and the angles")
    n_obs = model.obs.size
    n_par = x0.size - model.n_constraints
    if n_obs <= n_par:
        raise NoRedundancyError(
            f"{n_obs} marker coordinates for {n_par} free parameters: add views or hold parameters fixed"
        )
    return model, n_par, reasons


def _model_jacobian(model, x):
    """The Jacobian of the model's residuals at ``x`` (analytic for unknown points, else numeric)."""
    return model.jacobian(x) if model.unknown else numeric_jacobian(lambda z: model.residuals(z), x)


def _robust_pass(model, meas, x, n_par, outlier_sigma, max_nfev):
    """The soft-L1 pass: its estimate, the inlier mask and the outlier reports."""
    outliers = []
    r0 = (model.predict(model.full(x)) - model.obs)
    s0 = max(1.4826 * float(np.median(np.abs(r0))), 1e-6)
    if model.unknown:
        sol = _levenberg_marquardt(model, x, None, loss="soft_l1", f_scale=s0, max_nfev=max_nfev, ftol=1e-8)
    else:
        sol = least_squares(lambda z: model.residuals(z), x, loss="soft_l1", f_scale=s0, x_scale="jac",
                            max_nfev=max_nfev, method="trf")
    x = sol.x
    r = (model.predict(model.full(x)) - model.obs)
    # standardise by the leverage: with few views the fit absorbs much of each residual
    Jn = _model_jacobian(model, x)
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
    return x, mask, outliers


def _final_fit(model, x, mask, n_par, outlier_sigma, max_nfev):
    """The plain least-squares pass over the inliers, re-admitting explained markers (up to three rounds); the
    solution returned is always that of the mask returned (its Jacobian gives the covariance)."""
    def solve(x, mask):
        if model.unknown:
            return _levenberg_marquardt(model, x, mask, max_nfev=max_nfev)
        return least_squares(lambda z: model.residuals(z, mask), x, x_scale="jac", max_nfev=max_nfev, method="trf",
                             xtol=1e-12, ftol=1e-12, gtol=1e-12)

    for _ in range(3):
        sol = solve(x, mask)
        x = sol.x
        if mask.all():
            break
        back = _readmitted(model, x, sol.jac, mask, n_par, outlier_sigma)
        if not back.any():
            break
        mask = mask | back
    else:  # the last round re-admitted markers: fit once more with them
        sol = solve(x, mask)
    return sol, mask


def _readmitted(model, x, jac_in, mask, n_par, outlier_sigma):
    """The left-out markers that the plain fit of the others explains."""
    # re-admit markers that the plain fit of the others explains (the robust pass, with few
    # views, can leave a good marker with a large residual)
    r_all = model.predict(model.full(x)) - model.obs
    r_in = r_all[mask]
    s_hat = max(math.sqrt((r_in**2).sum() / max(r_in.size - n_par, 1)), NOISE_FLOOR_MM)
    # prediction residual of a left-out marker: variance s^2 (1 + j^T (J^T J)^-1 j)
    Jall = _model_jacobian(model, x)
    Jin = jac_in
    Nin = np.linalg.pinv(Jin.T @ Jin)
    Jout = Jall[: r_all.size].reshape(len(r_all), 2, -1)
    h_out = np.einsum("mcp,pq,mcq->mc", Jout, Nin, Jout)
    z = r_all / (s_hat * np.sqrt(1.0 + h_out))
    return (~mask) & (np.linalg.norm(z, axis=1) <= outlier_sigma)


def _view_residuals(meas, model, rfull):
    """Residual dicts per view: label -> measured - predicted."""
    res = [dict() for _ in meas.views]
    for i, (k, j) in enumerate(zip(model.vk, model.pj)):
        res[k][model.labels[j]] = -rfull[i]  # measured - predicted
    return res


def _bundle_points(meas, model, q, par_std):
    """The fitted phantom points, their standard deviations and their deviation from the drawing (or guess)."""
    pp, pp_std, dev = None, None, None
    if model.bundle:
        pp = {lab: q[i] for i, lab in enumerate(model.labels)}
        pp_std = {lab: [par_std.get(f"q[{lab}][{c}]") for c in "tsh"] for lab in model.labels}  # None: held
        if not model.unknown:
            dev = _deviation_from_drawing(model.q0, q, model.labels)
        elif meas.phantom.points and len(meas.phantom.points) >= 3:  # the rough guess, if any
            guess = np.array([meas.phantom.points[k] for k in model.labels])
            dev = _deviation_from_drawing(guess, q, model.labels)
    return pp, pp_std, dev


def _assemble_result(meas, model, init, sol, mask, n_par, outliers, outlier_sigma, start_name, reasons):
    """The noise level, covariances, diagnostics and warnings of the final fit, as a RefinementResult."""
    warnings = []
    x = sol.x
    rfull = model.predict(model.full(x)) - model.obs
    rin = rfull[mask]
    dof = int(rin.size - n_par)
    sigma = float(np.sqrt((rin**2).sum() / dof)) if dof > 0 else float("nan")
    if not np.isfinite(sigma):
        raise DegenerateConfigurationError("no redundancy left to estimate the noise: add views")
    cov_x, cov_out, cond = covariances(model, x, sol.jac, sigma)
    if cond > 1e14:
        warnings.append("the fit is nearly singular: some parameters are poorly determined by these views")
    xf = model.full(x)
    om, c, A, e, P, q = model.unpack(xf)
    corr = correlation_analysis(cov_x, [reported_name(n) for n in model.free])
    degenerate = _degenerate_groups(corr, model, cov_x, sigma, float(om[4]))
    if degenerate:
        warnings.append(_degeneracy_warning(degenerate, P))
    geometry = ScannerGeometry.from_omega_vector(om)
    std_out = np.sqrt(np.clip(np.diag(cov_out), 0, None))
    res = _view_residuals(meas, model, rfull)
    rms = float(np.sqrt((rin**2).sum(1).mean()))
    par_std = {n: float(s) for n, s in zip(model.free, np.sqrt(np.clip(np.diag(cov_x), 0, None)))}
    pp, pp_std, dev = _bundle_points(meas, model, q, par_std)
    held = held_parameter_report(model, x, sol.jac, mask, sigma, reasons)
    warnings += [w for w in (held_warning(h) for h in held) if w]
    misfits = misfit_views(model, x, mask, meas, sigma)
    if misfits:
        warnings.append(misfit_warning(misfits))
    if outliers:
        warnings.append(f"{len(outliers)} marker(s) left out as outliers (residual > {outlier_sigma:g} robust sigmas)")
    if not sol.success:
        warnings.append(f"the optimiser stopped early: {sol.message}")
    method = "refined least squares" + (" of the scanner and the points (coordinates unknown)" if model.unknown
                                        else " with bundle adjustment" if model.bundle else "")
    return RefinementResult(
        geometry=geometry, method=f"{method} (start: {start_name})", phantom_center_mm=np.asarray(c),
        R_phantom2scanner=A, shift_direction=e, point_mm=P[0] if model.is_point else None, residuals=res, rms_mm=rms,
        sigma_mm=sigma, std=held_std(std_dict(std_out, e is not None), [f for f in model.fixed if f not in model.gauge_fixed]), covariance=cov_out,
        covariance_order=output_names(e is not None), parameter_std=par_std, outliers=outliers,
        converged=bool(sol.success), message=str(sol.message), dof=dof,
        fixed=tuple(f for f in model.fixed if f not in model.gauge_fixed), held=held, misfit_views=misfits, phantom_points_mm=pp,
        phantom_points_std_mm=pp_std, phantom_deviation_mm=dev, warnings=warnings,
        correlation={"order": corr["order"], "matrix": corr["matrix"]}, degenerate_parameters=degenerate,
        start={"method": start_name, "geometry": geometry_to_dict(init["geometry"]), "spread": init.get("spread", {})})


class _Solution:
    """What :func:`_levenberg_marquardt` returns: the fields of scipy's OptimizeResult that refine reads."""

    def __init__(self, x, jac, success, message, nfev):
        self.x, self.jac, self.success, self.message, self.nfev = x, jac, success, message, nfev


def _levenberg_marquardt(model: JointModel, x0, mask, loss: str = "linear", f_scale: float = 1.0,
                         max_nfev: int | None = None, max_iter: int = 200, ftol: float = 1e-14) -> _Solution:
    """Levenberg-Marquardt on the normal equations, for the many points of a phantom of unknown coordinates.

    scipy's trust-region solver factorises the whole Jacobian (thousands of rows) at every step;
    with a few dozen parameters the normal matrix J^T J (small) holds the same information, and
    the grouped Jacobian (:meth:`JointModel.jacobian`) costs a fraction of a plain one. The
    soft-L1 loss rho(z) = 2 (sqrt(1 + z) - 1) is handled by reweighting (the Gauss-Newton
    model of scipy's ``loss="soft_l1"``). Stops when a step changes the cost by less than
    ``ftol`` relatively or no parameter by more than 1e-12 of its size.
    """
    def cost(r):
        if loss == "soft_l1":
            z = (r / f_scale) ** 2
            return float(f_scale**2 * np.sum(np.sqrt(1.0 + z) - 1.0))
        return float(0.5 * r @ r)

    x = np.asarray(x0, dtype=float).copy()
    r = model.residuals(x, mask)
    c = cost(r)
    lam, nfev, message, success = 1e-3, 1, "maximum number of iterations", False
    J = None
    for _ in range(max_iter):
        J = model.jacobian(x, mask)
        if loss == "soft_l1":
            w = (1.0 + (r / f_scale) ** 2) ** -0.25  # sqrt(rho'(z)): the reweighted Gauss-Newton model
            Jw, rw = J * w[:, None], r * w
        else:
            Jw, rw = J, r
        H, g = Jw.T @ Jw, Jw.T @ rw
        d = np.sqrt(np.clip(np.diag(H), 1e-300, None))
        Hs = H / np.outer(d, d)
        gs = g / d
        accepted = False
        for _ in range(30):
            try:
                step = -np.linalg.solve(Hs + lam * np.eye(len(x)), gs) / d
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            xn = x + step
            rn = model.residuals(xn, mask)
            nfev += 1
            cn = cost(rn)
            if np.isfinite(cn) and cn <= c:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            message, success = "no step lowers the cost", True
            break
        small = np.all(np.abs(step) <= 1e-12 * np.maximum(1.0, np.abs(x)))
        rel = (c - cn) / max(c, 1e-300)
        x, r, c = xn, rn, cn
        lam = max(lam / 10.0, 1e-12)
        if rel < ftol or small:
            message, success = "converged", True
            break
        if max_nfev is not None and nfev >= max_nfev:
            message = "maximum number of function evaluations"
            break
    J = model.jacobian(x, mask)
    return _Solution(x, J, success, message, nfev)


def _deviation_from_drawing(q_nom, q_fit, labels) -> dict:
    """Fitted minus nominal point coordinates after the best rigid alignment (Kabsch)."""
    R, t = kabsch(q_fit, q_nom)
    dev = q_fit @ R.T + t - q_nom
    return {"rms_mm": float(np.sqrt((dev**2).sum(1).mean())), "max_mm": float(np.linalg.norm(dev, axis=1).max()),
            "per_point_mm": {lab: [float(x) for x in dv] for lab, dv in zip(labels, dev)}}


#: Parameters of the scanner (as reported) that a degeneracy warning names first.
_SCANNER = tuple(reported_name(n) for n in OMEGA_NAMES)


#: A nearly inseparable set is reported when one of its scanner parameters is known only to this
#: many marker standard deviations or worse (angles taken at the detector, times D): strongly
#: correlated parameters that are each still known to the marker noise (Fy and Pu, Fx and D in
#: every cone-beam fit) are not a problem the user must act on.
DEGENERATE_STD_IN_SIGMAS = 10.0


def _degenerate_groups(corr: dict, model: JointModel, cov_x, sigma: float, D: float) -> list:
    """The sets of nearly inseparable parameters (see :func:`correlation_analysis`), for the file.

    A set is kept when it holds a scanner parameter whose standard deviation exceeds
    :data:`DEGENERATE_STD_IN_SIGMAS` marker sigmas (an angle's std is taken times D, its
    effect at the detector); that the points of a bundle adjustment are correlated with each
    other says nothing about the geometry.
    """
    std = {reported_name(n): float(np.sqrt(max(cov_x[i, i], 0.0))) for i, n in enumerate(model.free)}
    at_detector = dict(std)
    for n in ("beta_deg", "gamma_deg"):
        if n in std:
            at_detector[n] = std[n] * D
            std[n] = math.degrees(std[n])
    out = []
    for g in corr["groups"]:
        scanner = [k for k in g if k in _SCANNER]
        if not scanner or max(at_detector[k] for k in scanner) <= DEGENERATE_STD_IN_SIGMAS * sigma:
            continue
        r = max((abs(c) for a, b, c in corr["pairs"] if a in g and b in g),
                default=math.sqrt(max(0.0, 1.0 - 1.0 / max(corr["vif"][k] for k in g))))  # multiple correlation
        out.append({"parameters": scanner, "others": [k for k in g if k not in _SCANNER],
                    "max_abs_correlation": r, "std": {k: std[k] for k in scanner},
                    "vif": {k: corr["vif"][k] for k in scanner}})
    return out


def _degeneracy_warning(groups: list, points) -> str:
    """One warning naming the nearly inseparable parameters and the remedies."""
    names = list(dict.fromkeys(k for g in groups for k in g["parameters"]))
    r = max(g["max_abs_correlation"] for g in groups)
    std = ", ".join(f"{k} +/- {g['std'][k]:.3g} {unit(k)}" for g in groups for k in g["parameters"])
    what = f"|corr| = {r:.5f}"
    others = [k for g in groups for k in g["others"]]
    msg = (f"near-degenerate: these views barely separate {' and '.join(names)} ({what}; {std})"
           + (f", also tied to {len(others)} phantom parameter(s)" if others else ""))
    P = np.asarray(points, dtype=float)
    line = False
    if len(P) >= 2:
        sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
        line = len(P) == 2 or sv[1] < 0.05 * sv[0]
    if line and "beta_deg" in names:
        msg += "; the tilt of the markers' line mimics the detector tilt beta"
    if "beta_deg" in names:
        fix = "hold beta (--fix beta_deg=0, or calibrate_best(..., fixed=('beta_rad',), fixed_values={'beta_rad': 0.0}))"
    elif "gamma_deg" in names:
        fix = "hold gamma at a known value (--fix gamma_deg=VALUE)"
    else:
        fix = f"hold one of them at a known value (--fix {names[0]}=VALUE)"
    msg += (f". Remedy: {fix}, add a prior (e.g. the balls lie on a line parallel to the rotation axis), "
            "or use a phantom with markers off that line")
    return msg
