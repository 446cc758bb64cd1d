r"""Parameters the refinement holds: reported as held, and tested against the data.

A held parameter (by the caller, ``--fix``, or by the method: section 5 assumes beta = 0 for
one point) is not measured. The result names it, gives it no standard deviation, and says
what the data say about it: freeing it for one Gauss-Newton step from the held fit,

.. math::

    \begin{pmatrix}\delta x \\ \delta h\end{pmatrix} = -(J_a^T J_a)^{-1} J_a^T r, \qquad
    J_a = [J_{free} \;|\; \partial r / \partial h],

gives the value the data prefer, ``h + delta h``, with the standard deviation
:math:`\hat\sigma \sqrt{[(J_a^T J_a)^{-1}]_{hh}}`. When that is more than
:data:`CONTRADICTION_SIGMAS` standard deviations from the held value, the data contradict
the assumption; when the standard deviation is huge (or :math:`J_a^T J_a` singular), the data
cannot test it. Either way, ``effect_per_unit`` says how far each free scanner parameter moves
per unit of the held one (per degree, per mm), the other parameters refitted: the price of a
wrong assumption.
"""

from __future__ import annotations

import math

import numpy as np

from conecal.model.parameters import OMEGA_NAMES, entry_name, output_names, reported_name

__all__ = ["held_parameter_report", "held_warning", "CONTRADICTION_SIGMAS", "SCANNER_FIT_NAMES"]

#: The held value is contradicted when the data's estimate lies this many standard deviations away.
CONTRADICTION_SIGMAS = 4.0
#: Held parameters that a user reads (scanner and phantom pose); pose angles (``rot_z``) are gauges.
SCANNER_FIT_NAMES = ("beta_rad", "gamma_rad", "Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm", "x0_mm", "y0_mm", "z0_mm")
#: The output values (in reported units) whose change per unit of a held parameter is reported.
_EFFECT_OUTPUTS = {reported_name(n): output_names().index(entry_name(reported_name(n))) for n in OMEGA_NAMES}
#: A freed parameter known only this badly (deg for angles, mm otherwise) cannot be tested by the data.
_UNTESTABLE = {"deg": 5.0, "mm": 50.0}


def _unit_scale(fit_name: str) -> tuple[str, float]:
    """The reported unit of a fit parameter and the factor from reported to fit units."""
    return ("deg", math.pi / 180) if fit_name.endswith("_rad") else ("mm", 1.0)


def _full_residuals(model, x_full, mask):
    r = model.predict(x_full) - model.obs
    if mask is not None:
        r = r[mask]
    return np.concatenate([r.ravel(), model.gauge_rows(x_full)])


def _held_column(model, x_full, i, mask):
    h = 1e-6 * max(1.0, abs(x_full[i]))
    xp, xm = x_full.copy(), x_full.copy()
    xp[i] += h
    xm[i] -= h
    return (_full_residuals(model, xp, mask) - _full_residuals(model, xm, mask)) / (2 * h)


def _effect(model, x_full, i, J, col, scale):
    """Change of each free scanner output per reported unit of held parameter ``i``, the others refitted."""
    s, *_ = np.linalg.lstsq(J, -col, rcond=None)  # how the free parameters follow a unit change of the held one
    eps = scale * 1e-3
    x1 = x_full.copy()
    x1[i] += eps
    x1[model.idx_free] += s * eps
    d = (model.outputs(x1) - model.outputs(x_full)) / 1e-3
    name = reported_name(model.all_names[i])
    return {k: float(d[j]) for k, j in _EFFECT_OUTPUTS.items() if k != name and abs(d[j]) > 1e-5}


def held_parameter_report(model, x_free, J, mask, sigma: float, reasons: dict) -> list[dict]:
    """One dict per held scanner or pose parameter: its value, why it is held, what the data say.

    Parameters
    ----------
    model : JointModel
    x_free : ndarray
        The final fit's free parameters.
    J : ndarray
        The Jacobian of the residuals (inliers, then constraint rows) at ``x_free``.
    mask : ndarray of bool
        The inlier markers.
    sigma : float
        The noise estimated from the residuals (mm).
    reasons : dict
        Fit name -> why it is held (the method's assumption); other held names are the caller's.

    Returns
    -------
    list of dict
        ``parameter`` (reported name), ``value``, ``unit``, ``held_by`` (``"method"`` or
        ``"caller"``), ``reason``, ``freed_value`` and ``freed_std`` (None when the data cannot
        determine it), ``testable``, ``contradicted`` and ``effect_per_unit`` (reported name ->
        change per unit of the held parameter).
    """
    x_full = model.full(x_free)
    r = _full_residuals(model, x_full, mask)
    out = []
    for name in model.fixed:
        if name not in SCANNER_FIT_NAMES or name in model.gauge_fixed:
            continue
        i = model.all_names.index(name)
        unit, scale = _unit_scale(name)
        col = _held_column(model, x_full, i, mask)
        Ja = np.column_stack([J, col])
        N = Ja.T @ Ja
        freed_value = freed_std = None
        if np.linalg.cond(N) < 1e15:
            Ninv = np.linalg.inv(N)
            step = -Ninv @ (Ja.T @ r)
            freed_std = float(sigma * math.sqrt(max(Ninv[-1, -1], 0.0)) / scale)
            freed_value = float((x_full[i] + step[-1]) / scale)
        value = float(x_full[i] / scale)
        testable = freed_std is not None and math.isfinite(freed_std) and freed_std < _UNTESTABLE[unit]
        contradicted = bool(testable and abs(freed_value - value) > CONTRADICTION_SIGMAS * max(freed_std, 1e-300))
        out.append({"parameter": reported_name(name), "value": value, "unit": unit,
                    "held_by": "method" if name in reasons else "caller",
                    "reason": reasons.get(name, "held by the caller (--fix)"),
                    "freed_value": freed_value if testable else None, "freed_std": freed_std if testable else None,
                    "testable": bool(testable), "contradicted": contradicted,
                    "effect_per_unit": _effect(model, x_full, i, J, col, scale)})
    return out


def held_warning(h: dict) -> str | None:
    """The warning for one held parameter (None for a caller's hold that the data do not contradict)."""
    name, unit = h["parameter"], h["unit"]
    effects = sorted(h["effect_per_unit"].items(), key=lambda kv: -abs(kv[1]))[:3]
    price = ", ".join(f"{k} by {abs(v):.3g} {'deg' if k.endswith('_deg') else 'mm'}" for k, v in effects)
    per = "degree" if unit == "deg" else "mm"
    held = f"{name} is held at {h['value']:.6g} {unit}, not measured ({h['reason']})"
    if h["contradicted"]:
        return (f"{held}, but the data contradict it: freed, {name} = {h['freed_value']:.4g} +/- {h['freed_std']:.2g} "
                f"{unit}; every {per} of {name} moves {price}: free it or check the assumption")
    if h["held_by"] == "caller":
        return None
    if not h["testable"]:
        return (f"{held}; these data cannot test it, and every {per} of {name} away from it moves {price}"
                if price else f"{held}; these data cannot test it")
    return (f"{held}; the data agree (freed: {h['freed_value']:.4g} +/- {h['freed_std']:.2g} {unit})"
            + (f"; every {per} of {name} moves {price}" if price else ""))
