r"""Views that do not fit their stated stage angle: found after the fit, and the angle they fit.

A view whose every marker the robust fit leaves out is not a view with a few bad markers: its
image does not belong at its stated angle (swapped images or angles, a copy, a typo). With the
fitted geometry and phantom, the angle at which its markers do fit is found by a search over the
turn (a grid of :data:`GRID_DEG`, then a bounded one-dimensional minimisation of the RMS):

.. math::

    \hat\theta_k = \arg\min_\theta \sum_j \| (u, v)_{kj} - \pi_\Omega(R_z(\theta)(p_0 + A q_j) + s_k e) \|^2 .

When that angle explains the markers to the noise, the stated angle is wrong, and when it is
the stated angle of another misfit view, the two were swapped. The search matches each marker to
the nearest predicted point (one to one), since labels found from a wrong angle may be wrong.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment, minimize_scalar

from conecal.model.geometry import project_omega

__all__ = ["misfit_views", "misfit_warning", "GRID_DEG", "FIT_SIGMAS", "LOCALISED_AT_WRONG_DEPTH"]

#: The step of the search over the stage angle (deg).
GRID_DEG = 0.5
#: A view fits an angle when its markers' RMS there is within this many noise sigmas (per coordinate, times sqrt 2).
FIT_SIGMAS = 4.0
#: ... or within a tenth of its misfit at the stated angle, up to this many sigmas: shadows fitted at the depth of a
#: wrong angle are localised a little off.
LOCALISED_AT_WRONG_DEPTH = 25.0


def _view_rms(model, x_full, k, theta, by_label: bool = True):
    """RMS (mm) of view ``k``'s markers predicted at stage angle ``theta`` (rad).

    ``by_label`` False matches each marker to the nearest predicted point, one to one (the labels
    of a view at a wrong angle may be wrong too: an octahedron's are found from the angle).
    """
    om, c, A, e, P, q = model.unpack(x_full)
    sel = model.vk == k
    X = P[model.pj[sel]] if by_label else P
    ct, st = math.cos(theta), math.sin(theta)
    Xr = np.stack([ct * X[:, 0] - st * X[:, 1], st * X[:, 0] + ct * X[:, 1], X[:, 2]], 1)
    if e is not None:
        Xr = Xr + model.shift[k] * e
    pred = project_omega(om, Xr)[0]
    obs = model.obs[sel]
    if by_label:
        d2 = ((pred - obs) ** 2).sum(1)
    else:
        cost = ((obs[:, None, :] - pred[None, :, :]) ** 2).sum(-1)
        rows, cols = linear_sum_assignment(cost)
        d2 = cost[rows, cols]
    return float(np.sqrt(d2.mean()))


def _fit_limit(sigma: float, rms_stated: float) -> float:
    """The RMS below which a view's markers fit an angle: the noise (:data:`FIT_SIGMAS` sigmas), or, since the
    shadows of a view at a wrong angle were localised at a wrong depth, a tenth of the misfit at the stated angle
    up to :data:`LOCALISED_AT_WRONG_DEPTH` sigmas."""
    noise = math.sqrt(2.0) * max(sigma, 1e-9)
    return max(FIT_SIGMAS * noise, min(0.1 * rms_stated, LOCALISED_AT_WRONG_DEPTH * noise))


def _best_angle(model, x_full, k):
    """The stage angle (deg, in [0, 360)) at which view ``k``'s markers fit best, and their RMS there."""
    grid = np.radians(np.arange(0.0, 360.0, GRID_DEG))
    rms = np.array([_view_rms(model, x_full, k, t, by_label=False) for t in grid])
    t0 = grid[int(np.argmin(rms))]
    h = math.radians(GRID_DEG)
    sol = minimize_scalar(lambda t: _view_rms(model, x_full, k, t, by_label=False), bounds=(t0 - h, t0 + h),
                          method="bounded",
                          options={"xatol": 1e-7})
    return float(math.degrees(sol.x) % 360.0), float(sol.fun)


def misfit_views(model, x_free, mask, meas, sigma: float) -> list[dict]:
    """The views every marker of which the fit left out, with the angle their markers fit.

    Parameters
    ----------
    model : JointModel
    x_free : ndarray
    mask : ndarray of bool
        The inlier markers of the final fit.
    meas : Measurements
    sigma : float
        The noise per coordinate estimated from the inliers (mm).

    Returns
    -------
    list of dict
        ``view``, ``angle_deg`` (stated), ``images`` (when the detection named them), ``markers``,
        ``rms_mm`` (at the stated angle), ``fits_angle_deg`` and ``rms_at_fit_mm`` (None when no
        angle explains the markers) and ``swapped_with`` (the view whose stated angle it fits).
    """
    x_full = model.full(x_free)
    out = []
    for k, v in enumerate(meas.views):
        sel = model.vk == k
        n = int(sel.sum())
        if n == 0 or mask[sel].any() or (n < 2 and not model.is_point):
            continue
        best, rms_best = _best_angle(model, x_full, k)
        rms_stated = _view_rms(model, x_full, k, v.angle_rad)
        fits = rms_best <= _fit_limit(sigma, rms_stated)
        out.append({"view": k, "angle_deg": float(v.angle_deg), "images": list(v.extra.get("images", [])),
                    "markers": n, "rms_mm": rms_stated,
                    "fits_angle_deg": best if fits else None, "rms_at_fit_mm": rms_best if fits else None,
                    "swapped_with": None})
    for o in out:
        if o["fits_angle_deg"] is None:
            continue
        for p in out:
            d = (o["fits_angle_deg"] - p["angle_deg"]) % 360.0
            if p is not o and min(d, 360.0 - d) < 2 * GRID_DEG:
                o["swapped_with"] = p["view"]
    return out


def _name(o) -> str:
    what = f"view {o['view']} ({o['angle_deg']:g} deg"
    return what + (f", {', '.join(o['images'])})" if o["images"] else ")")


def misfit_warning(views: list[dict]) -> str | None:
    """One line naming the views that do not fit their stated angle (None without any)."""
    if not views:
        return None
    parts = []
    for o in views[:6]:
        if o["swapped_with"] is not None:
            parts.append(f"{_name(o)} fits the stated angle of view {o['swapped_with']} (swapped?)")
        elif o["fits_angle_deg"] is not None:
            parts.append(f"{_name(o)} fits {o['fits_angle_deg']:.2f} deg")
        else:
            parts.append(f"{_name(o)} fits no stage angle (a wrong or damaged image?)")
    more = f" and {len(views) - 6} more" if len(views) > 6 else ""
    return ("views that do not fit their stated stage angle (every marker left out): " + "; ".join(parts) + more
            + "; left out of the fit: correct the angles or the images")
