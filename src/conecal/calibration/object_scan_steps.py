r"""Object scans: the steps on one level's consistency cost, and the sandwich covariance.

:func:`gauss_newton` (coarse levels and full fans: the Jacobian by forward differences, kept over
the level) and :func:`newton` (an offset detector's finest level: the cost's own gradient and
curvature from central differences, the dear iterative-FDK steps taken once per model and reused
around it) move the search parameters of :mod:`conecal.calibration.object_scan_cost`;
:func:`sandwich` is the covariance ``H^-1 B H^-1`` with ``B`` the spread of the gradient's
contributions from blocks of views. :mod:`conecal.calibration.object_scan` runs them coarse to fine.

Examples
--------
>>> import math
>>> from conecal.calibration.object_scan_steps import STEP
>>> round(math.degrees(STEP["gamma_rad"]), 3)  # gamma's difference step, whatever the level's pixel
0.2
"""

from __future__ import annotations

import math

import numpy as np

from conecal.calibration.object_scan_cost import Level, freeze_correction, geometry_of_search, residual

__all__ = ["SMOOTH_VOXELS", "STEP", "STEP_GN", "gauss_newton", "lower", "newton", "pixel_scale", "sandwich", "stencil"]

#: Difference steps of the cost model (central differences; a Newton step within them ends a level), in fit
#: units per detector pixel of the level (angles: rad, whatever the level).
STEP = {"uc_mm": 0.5, "vc_mm": 0.5, "beta_rad": 1.0 * math.pi / 180, "gamma_rad": 0.2 * math.pi / 180}
#: The frozen iterative-FDK sum is smoothed over this many voxels (a Gaussian's sigma) for the curvature.
SMOOTH_VOXELS = 2.0
#: Gauss-Newton's forward differences on the coarse levels (the same units; gamma's half as large).
STEP_GN = {**STEP, "gamma_rad": 0.1 * math.pi / 180}


def stencil(lv, names, steps=STEP) -> np.ndarray:
    """The difference step of each search parameter on this level (lengths scale with its pixel)."""
    return np.array([steps[n] * (lv.det.pitch_col if n.endswith("_mm") else 1.0) for n in names])


def pixel_scale(lv, names) -> np.ndarray:
    """What moves the projection by one pixel of the level: a pixel of the lengths, a pixel over the radius of angles."""
    return np.array([lv.det.pitch_col if n.endswith("_mm") else lv.det.pitch_col / lv.volume.radius_mm for n in names])


def _jacobian(lv, start_omega, names, x, r0):
    cols = []
    for i, h in enumerate(stencil(lv, names, STEP_GN)):
        xi = np.array(x, float)
        xi[i] += h
        cols.append(((residual(lv, geometry_of_search(start_omega, names, xi)) - r0) / h).ravel())
    return np.stack(cols, 1)


def lower(lv, start_omega, names, x, step, cost, halvings, evaluate=residual):
    """The step, halved until the cost is no higher than ``cost``: (x, r, cost, step), or None."""
    for _ in range(halvings):
        xn = np.asarray(x) + step
        rn = evaluate(lv, geometry_of_search(start_omega, names, xn))
        cn = float(np.sum(rn * rn))
        if cn <= cost:
            return xn, rn, cn, step
        step = 0.5 * step
    return None


def gauss_newton(lv, start_omega, names, x, iterations, tol_px=0.002):
    """Gauss-Newton on a coarse level; the Jacobian at the first step is kept (it changes little over one level's steps).

    Far from the minimum its direction is the safer one (on a coarse level the cost's own slope and
    curvature can point the wrong way several tenths of a degree out); the finest level then takes
    Newton's steps to the cost's minimum (:func:`newton`).

    The level has converged when a step moves no parameter by ``tol_px`` of a pixel, or when no step
    along the Gauss-Newton direction lowers the cost; not when the steps ran out (the caller then
    compares the last step with the std). Returns x, r, J, ``J^T J``, the level's record and the last step taken."""
    r = residual(lv, geometry_of_search(start_omega, names, x))
    rms0 = float(np.sqrt(np.mean(r[:, lv.mask > 0] ** 2)))
    J = _jacobian(lv, start_omega, names, x, r)
    cost = float(np.sum(r * r))
    it, converged, last = 0, False, np.full(len(names), np.inf)
    for it in range(1, iterations + 1):
        found = lower(lv, start_omega, names, x, np.linalg.lstsq(J, -r.ravel(), rcond=None)[0], cost, 6)
        if found is None:
            converged = True  # no step lowers the cost: the minimum, as far as this Jacobian sees
            break
        xn, rn, cn, step = found
        x, r, cost, last = xn, rn, cn, step
        if np.max(np.abs(step) / pixel_scale(lv, names)) < tol_px:
            converged = True
            break
    rms1 = float(np.sqrt(np.mean(r[:, lv.mask > 0] ** 2)))
    return np.asarray(x, float), r, J, J.T @ J, {"downsample": lv.downsample, "rms_start": rms0, "rms_end": rms1,
                                                 "iterations": it, "converged": converged,
                                                 "views_reprojected": int(lv.residual_views.size),
                                                 "reconstructions": lv.evaluations}, last


def _cost_model(lv, start_omega, names, x, r0, d2=None):
    """The cost ``C = sum r^2`` near ``x``: its gradient and Hessian from central differences (two
    reconstruct-reprojects per parameter), and the residual's Jacobian.

    The residual never vanishes here: the discrete reconstruct-reproject model leaves a systematic
    part that is as large as the noise, and the term ``sum r (d^2 r)`` that Gauss-Newton leaves
    out is not small. Gauss-Newton's ``2 J^T J`` overstates the cost's curvature along gamma 1.2 to
    4 times on a half-fan scan (``docs/benchmarks/object_levels.txt``; its steps then stall short of
    the minimum, and a std from it is too small). The curvature along each parameter is measured instead; the cross terms are
    Gauss-Newton's correlations scaled to it. ``d2``: the curvature along each parameter, if measured
    already (:func:`_frozen_curvature`).
    """
    J, g, d2_own = _central_differences(lv, start_omega, names, x, r0.size, float(np.sum(r0 * r0)))
    d2 = d2_own if d2 is None else np.asarray(d2, float)
    G = 2.0 * (J.T @ J)
    gn = np.maximum(np.diag(G), 1e-300)
    curv = np.where(d2 > 0.25 * gn, d2, np.where(d2 > 0, 0.25 * gn, gn))  # no flatter than a quarter of Gauss-Newton's
    s = np.sqrt(curv / gn)
    return J, g, G * np.outer(s, s)


def _central_differences(lv, start_omega, names, x, size, c0):
    """The residual's Jacobian and the cost's gradient and curvature along each parameter, from central differences
    about ``x`` (two reconstruct-reprojects per parameter; ``c0`` the cost at ``x``, ``size`` the residual's)."""
    n = len(names)
    J = np.empty((size, n))
    g, d2 = np.empty(n), np.empty(n)
    for i, h in enumerate(stencil(lv, names)):
        xp, xm = np.array(x, float), np.array(x, float)
        xp[i] += h
        xm[i] -= h
        rp = residual(lv, geometry_of_search(start_omega, names, xp))
        rm = residual(lv, geometry_of_search(start_omega, names, xm))
        J[:, i] = ((rp - rm) / (2 * h)).ravel()
        cp, cm = float(np.sum(rp * rp)), float(np.sum(rm * rm))
        g[i] = (cp - cm) / (2 * h)
        d2[i] = (cp - 2 * c0 + cm) / (h * h)
    return J, g, d2


def _frozen_curvature(lv, start_omega, names, x) -> np.ndarray:
    """The cost's curvature along each parameter at ``x`` with the frozen iterative-FDK sum smoothed.

    The sum taken at the centre also fits part of the data's noise and inconsistency there, so the
    frozen cost has a dip at the centre: on a half fan with Poisson noise its curvature was 4.0 times
    the full cost's along gamma, 1.4 times along the centre of rotation (without noise 1.6 times along
    gamma). Smoothed over ``SMOOTH_VOXELS`` voxels the sum keeps the smooth cone-beam correction and
    loses that fit: the curvatures came to 1.04 and 0.98 of the full cost's
    (``docs/benchmarks/object_frozen.txt``). One reconstruction per point, 1 + 2 per parameter."""
    from scipy.ndimage import gaussian_filter

    raw = lv.frozen
    lv.frozen = gaussian_filter(raw, SMOOTH_VOXELS)
    try:
        r0 = residual(lv, geometry_of_search(start_omega, names, x))
        return _central_differences(lv, start_omega, names, x, r0.size, float(np.sum(r0 * r0)))[2]
    finally:
        lv.frozen = raw


def newton(lv, start_omega, names, x, iterations, tol_px=0.002):
    """Newton's method on one level, on the cost's own gradient and curvature (:func:`_cost_model`).

    Every reconstruction takes ``lv.corrections`` iterative-FDK steps, and they are what is dear
    (on the half fan's finest level four FDKs and three reprojections of every view). So the
    model's points around its centre reuse the steps' sum taken at the centre
    (:func:`~conecal.calibration.object_scan_cost.freeze_correction`: one FDK each), while the centre
    and each trial step are reconstructed in full: the cost the steps lower is the full one, and the
    trial a step lands on is the next model's centre. The gradient comes from the frozen sum as it is
    (1.01 and 0.98 of the full cost's along gamma and the centre of rotation on a noisy half fan,
    ``docs/benchmarks/object_frozen.txt``); the curvature, once per level, from the sum smoothed
    (:func:`_frozen_curvature`). A model costs ``2 n`` FDKs, each with a reprojection of the residual's
    views (``n`` parameters), instead of ``2 n`` full reconstructions; a step, one full reconstruction.

    The level has converged when a step moves no parameter by ``tol_px`` of a pixel or by half its
    std, or when neither the step nor half of it lowers the cost (each a full reconstruction; a
    smaller step lowers it by less than its float32 rounding); not when the steps ran out (the
    caller then compares the last step with the std).
    Returns x, r, J, the cost's Hessian (halved: that of ``sum r^2 / 2``), the level's record and the
    last step taken."""
    scale = pixel_scale(lv, names)
    steps_h = stencil(lv, names)
    r = freeze_correction(lv, geometry_of_search(start_omega, names, x))
    rms0 = float(np.sqrt(np.mean(r[:, lv.mask > 0] ** 2)))
    cost = float(np.sum(r * r))
    d2 = _frozen_curvature(lv, start_omega, names, x)
    it, converged, last = 0, False, np.full(len(names), np.inf)
    for it in range(1, max(1, iterations) + 1):  # one model at least: the std need it
        J, g, H = _cost_model(lv, start_omega, names, x, r, d2)  # lv.frozen: the centre's sum
        step = -np.linalg.solve(H, g)
        step *= min(1.0, 4.0 / max(np.max(np.abs(step) / steps_h), 1e-300))  # at most 4 stencils
        found = lower(lv, start_omega, names, x, step, cost, 2, evaluate=freeze_correction)  # the step, then half
        if found is None:
            converged = True  # no step lowers the cost: the minimum, as far as the model sees
            break
        x, r, cost, last = found
        sd = np.sqrt(np.clip(np.diag(sandwich(J, r, lv, 0.5 * H)), 0, None))
        if np.max(np.abs(last) / scale) < tol_px or np.all(np.abs(last) <= 0.5 * sd):
            converged = True  # a step within half the noise's std: nothing more the data can tell
            break
    lv.frozen = None
    rms1 = float(np.sqrt(np.mean(r[:, lv.mask > 0] ** 2)))
    return np.asarray(x, float), r, J, 0.5 * H, {"downsample": lv.downsample, "rms_start": rms0, "rms_end": rms1,
                                                  "iterations": it, "converged": converged,
                                                  "views_reprojected": int(lv.residual_views.size),
                                                  "reconstructions": lv.evaluations}, last


def _blocks(psi_residual: np.ndarray, n_blocks: int = 12) -> np.ndarray:
    """Block index of each residual view: its angle modulo 180 deg in ``n_blocks`` ranges (a range and its opposite)."""
    a = np.mod(psi_residual, math.pi)
    return np.minimum((a / math.pi * n_blocks).astype(int), n_blocks - 1)


def sandwich(J: np.ndarray, r: np.ndarray, lv: Level, H: np.ndarray | None = None) -> np.ndarray:
    """H^-1 B H^-1 with B from blocks of views (see the module's docstring); ``H`` the Hessian of ``sum r^2 / 2``
    (default Gauss-Newton's ``J^T J``)."""
    nv = r.shape[0]
    Jv = J.reshape(nv, -1, J.shape[1])
    rv = r.reshape(nv, -1)
    blk = _blocks(lv.theta[lv.residual_views])
    nb = int(blk.max()) + 1
    scores = np.zeros((nb, J.shape[1]))
    for k in range(nv):
        scores[blk[k]] += Jv[k].T @ rv[k]
    scores -= scores.mean(axis=0)
    B = scores.T @ scores * nb / max(nb - 1, 1)
    Hinv = np.linalg.pinv(J.T @ J if H is None else H)
    return Hinv @ B @ Hinv
