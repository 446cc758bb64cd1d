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

from conecal.calibrate.refine.model import JointModel, covariances
from conecal.calibrate.refine.result import RefinementResult
from conecal.calibrate.start import analytic_start
from conecal.errors import DegenerateConfigurationError, NoRedundancyError
from conecal.io.formats import geometry_to_dict
from conecal.measurements import Measurements
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import output_names, std_dict
from conecal.model.phantoms import PointPhantom
from conecal.numerics import kabsch, numeric_jacobian

__all__ = ["refine", "NOISE_FLOOR_MM"]

#: Residuals below this (0.1 nm) are rounding, not noise: no marker is called an outlier for less.
NOISE_FLOOR_MM = 1e-7


def refine(meas: Measurements, *, init: dict | None = None, fixed=(), fixed_values: dict | None = None,
           robust: bool = True, outlier_sigma: float = 4.3, bundle: bool = False, known_distance=None,
           max_nfev: int | None = None, start_name: str = "given") -> RefinementResult:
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
    max_nfev : int, optional
        Cap on the optimiser's function evaluations.
    start_name : str
        How ``init`` was found, for the result's ``method`` (ignored without ``init``).

    Returns
    -------
    RefinementResult
    """
    if init is None:
        init, start_name, _ = analytic_start(meas)
    init = dict(init)
    fixed = tuple(fixed)
    if isinstance(meas.phantom, PointPhantom) and "beta_rad" not in fixed:
        fixed = fixed + ("beta_rad",)
        fixed_values = {"beta_rad": 0.0, **(fixed_values or {})}
    if fixed_values:
        init["fixed_values"] = fixed_values
    model = JointModel(meas, init, fixed, bundle, known_distance)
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
        Jn = numeric_jacobian(lambda z: model.residuals(z), x)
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
        Jall = numeric_jacobian(lambda z: model.residuals(z), x)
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
    cov_x, cov_out, cond = covariances(model, x, sol.jac, sigma)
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
        sigma_mm=sigma, std=std_dict(std_out, e is not None), covariance=cov_out,
        covariance_order=output_names(e is not None), parameter_std=par_std, outliers=outliers,
        converged=bool(sol.success), message=str(sol.message), dof=dof, fixed=model.fixed, phantom_points_mm=pp,
        phantom_deviation_mm=dev, warnings=warnings,
        start={"method": start_name, "geometry": geometry_to_dict(init["geometry"]), "spread": init.get("spread", {})})


def _deviation_from_drawing(q_nom, q_fit, labels) -> dict:
    """Fitted minus nominal point coordinates after the best rigid alignment (Kabsch)."""
    R, t = kabsch(q_fit, q_nom)
    dev = q_fit @ R.T + t - q_nom
    return {"rms_mm": float(np.sqrt((dev**2).sum(1).mean())), "max_mm": float(np.linalg.norm(dev, axis=1).max()),
            "per_point_mm": {lab: [float(x) for x in dv] for lab, dv in zip(labels, dev)}}
