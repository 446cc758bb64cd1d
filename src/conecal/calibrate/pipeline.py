"""The one place that runs a calibration end to end: analytic start -> refinement.

:func:`calibrate_best` is what ``conecal calibrate`` runs on marker measurements.
"""

from __future__ import annotations

from conecal.calibrate.analytic import ANALYTIC_METHODS, calibrate
from conecal.calibrate.refine.fit import refine
from conecal.calibrate.refine.per_view import refine_per_view
from conecal.calibrate.start import analytic_start
from conecal.errors import ConecalError, NoRedundancyError
from conecal.measurements import Measurements
from conecal.model.phantoms import Octahedron

__all__ = ["METHODS", "calibrate_best"]

METHODS = ("auto", "two-view", "single-view", "beta-zero", "refine", "per-view")


def calibrate_best(meas: Measurements, method: str = "auto", **refine_options):
    """The analytic solution, refined by least squares over all views when the data allow it.

    Parameters
    ----------
    meas : Measurements
    method : {"auto", "refine", "two-view", "single-view", "beta-zero", "per-view"}
        ``auto``: one view -> the single-view pose; otherwise the analytic method for the
        phantom (or per-view poses at any angles) as the start of :func:`conecal.calibrate.refine.fit.refine`.
        ``refine`` forces the refinement; the analytic names return the paper's formulas alone;
        ``per-view`` refines each view's pose on its own (section 8).
    **refine_options
        Passed to :func:`conecal.calibrate.refine.fit.refine` (``fixed``, ``robust``, ``bundle``, ...).

    Returns
    -------
    CalibrationResult, RefinementResult, or a list of per-view pose dicts for ``per-view``.
    """
    if method not in METHODS:
        raise ConecalError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if method in ANALYTIC_METHODS:
        return calibrate(meas, method)
    if method == "per-view":
        return refine_per_view(meas)
    if method == "auto" and isinstance(meas.phantom, Octahedron) and len(meas.views) == 1:
        return calibrate(meas, "single-view")
    init, start_name, analytic = analytic_start(meas)
    try:
        return refine(meas, init=init, start_name=start_name, **refine_options)
    except NoRedundancyError:
        if method != "auto" or analytic is None:
            raise
    r = analytic
    r.warnings.append("no redundancy for a least-squares refinement (as many marker coordinates as unknowns): "
                      "the analytic solution is exact for these data but has no uncertainty; add views")
    return r
