"""The one place that runs a calibration from measurements: analytic start -> refinement.

:func:`calibrate_best` is what :func:`conecal.calibration.scan_calibration.calibrate_scan`
(and so ``conecal calibrate``) runs on marker measurements. Each method gives one result type:

=========================================  =============================================
method                                     result
=========================================  =============================================
``two-view``, ``single-view``, ``beta-zero``  :class:`~conecal.calibration.analytic.CalibrationResult`
``refine``                                 :class:`~conecal.calibration.refine.result.RefinementResult`
``per-view``                               :class:`~conecal.calibration.refine.per_view.PerViewResult`
=========================================  =============================================

``auto`` picks one of them (:func:`auto_method`) and returns that method's result. All three
have ``geometry`` (None for poses alone), ``method``, ``rms_mm``, ``warnings`` and ``to_dict()``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from conecal.calibration.analytic import ANALYTIC_METHODS, calibrate
from conecal.calibration.refine.fit import refine
from conecal.calibration.refine.per_view import refine_per_view
from conecal.calibration.start import AnalyticStart, analytic_start
from conecal.errors import ConecalError, DegenerateConfigurationError, InconsistentDataError, NoRedundancyError
from conecal.measurements import Measurements, coincident_labels, identical_views, same_angle
from conecal.model.phantoms import Octahedron

__all__ = ["METHODS", "calibrate_best", "auto_method", "without_duplicate_views", "negate_angles", "expected_noise_mm", "diagnose_bad_fit", "BAD_FIT_FACTOR",
           "DEFAULT_NOISE_MM"]

#: A fit whose RMS reprojection error is more than this many times the expected marker noise has failed.
BAD_FIT_FACTOR = 10.0
#: The marker noise expected when the measurements carry no precision (mm): half a 0.1 mm pixel.
DEFAULT_NOISE_MM = 0.05
#: The smallest RMS limit (mm): systematic errors of a real detection reach a few hundredths of a mm.
MIN_LIMIT_MM = 0.1
#: The advice when the same data with the stage angles negated fit.
REVERSED_ANGLES = ("the stage angles look reversed (the rotation sense differs between vendors): negate them "
                   "(--negate-angles)")

#: The methods of :func:`calibrate_best`: the paper's analytic ones (their registry, ``analytic.ANALYTIC``) and the fits.
METHODS = ("auto", *ANALYTIC_METHODS, "refine", "per-view")


def calibrate_best(meas: Measurements, method: str = "auto", *, start: AnalyticStart | None = None,
                   **refine_options):
    """The analytic solution, refined by least squares over all views when the data allow it.

    Parameters
    ----------
    meas : Measurements
    method : {"auto", "refine", "two-view", "single-view", "beta-zero", "per-view"}
        ``auto``: the method :func:`auto_method` picks (the refinement, started from the
        analytic solution, unless there is nothing to refine). ``refine`` forces the
        refinement; the analytic names return the paper's formulas alone; ``per-view`` refines
        each view's pose on its own (section 8).
    start : AnalyticStart, optional
        The refinement's start (:func:`conecal.calibration.start.analytic_start`), when it is
        known already (the same scan's earlier pass): it is not computed again.
    **refine_options
        Passed to :func:`conecal.calibration.refine.fit.refine` (``fixed``, ``robust``, ``bundle``, ...).

    Returns
    -------
    CalibrationResult, RefinementResult or PerViewResult
        The result type of the method (see the module's table).

    Examples
    --------
    >>> import numpy as np
    >>> from conecal import Octahedron, section7_geometry, simulate_markers
    >>> from conecal.calibration.pipeline import calibrate_best
    >>> from conecal.model.section7 import section7_octahedron_pose
    >>> c, A = section7_octahedron_pose()
    >>> ph = Octahedron(40.0)
    >>> m = simulate_markers(section7_geometry(), ph, ph.points_mm(c, A), np.arange(0, 360, 30.0), noise_mm=0.01, rng=1)
    >>> type(calibrate_best(m)).__name__, type(calibrate_best(m, "two-view")).__name__
    ('RefinementResult', 'CalibrationResult')
    """
    if method not in METHODS:
        raise ConecalError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    coincident = coincident_labels(meas)
    if coincident:
        a, b = coincident[0]
        raise DegenerateConfigurationError(
            f"markers {a!r} and {b!r} are at the same place in every view that shows both: one marker under two "
            "labels (two markers cannot share their shadow at every angle); check the labels")
    meas, notes = without_duplicate_views(meas)
    r = _calibrate(meas, auto_method(meas) if method == "auto" else method, start, method == "auto", refine_options)
    r.warnings[:0] = notes
    return r


def auto_method(meas: Measurements) -> str:
    """The method ``auto`` runs: the single-view pose for one view of an octahedron, else ``refine``.

    (When the refinement finds no redundancy, ``auto`` returns the analytic start's own
    solution, section 5 or two-view, with a warning.)
    """
    if isinstance(meas.phantom, Octahedron) and len(meas.views) == 1:
        return "single-view"
    return "refine"


def without_duplicate_views(meas: Measurements) -> tuple[Measurements, list[str]]:
    """The measurements with views listed twice kept once, and a warning naming them.

    Views whose every marker agrees to a nanometre (:func:`conecal.measurements.identical_views`)
    are one image or one measurement, not two independent ones: counted twice they would shrink
    every standard deviation by sqrt(2). At the same stage angle (modulo 360 deg) the later one is
    dropped; at different angles the data contradict themselves.

    Raises
    ------
    InconsistentDataError
        For identical views at different stage angles.
    """
    pairs = identical_views(meas)
    if not pairs:
        return meas, []
    drop, said = set(), []
    for i, j in pairs:
        a, b = meas.views[i], meas.views[j]
        if not same_angle(a.angle_deg, b.angle_deg):
            images = ", ".join(a.extra.get("images", []) + b.extra.get("images", []))
            raise InconsistentDataError(
                f"views {i} and {j}{f' ({images})' if images else ''} hold identical markers at different stage angles "
                f"({a.angle_deg:g} and {b.angle_deg:g} deg): one image or measurement listed at two angles (a copied "
                "file?); remove the wrong one")
        if j not in drop:
            drop.add(j)
            said.append(f"{j} ({b.angle_deg:g} deg, the same as view {i})")
    views = [v for k, v in enumerate(meas.views) if k not in drop]
    note = (f"{len(drop)} view(s) listed twice (every marker identical to another view at the same angle), counted "
            f"once: view {', '.join(said[:5])}{' ...' if len(said) > 5 else ''}")
    return dataclasses.replace(meas, views=tuple(views)), [note]


def _calibrate(meas: Measurements, method: str, start, fall_back: bool, refine_options: dict):
    """:func:`calibrate_best` after the duplicates are gone; ``fall_back``: the analytic answer without redundancy."""
    if method in ANALYTIC_METHODS:
        return calibrate(meas, method)
    if method == "per-view":
        return refine_per_view(meas)
    given = start is not None
    init, start_name, analytic = start if given else analytic_start(meas)
    try:
        return refine(meas, init=init, start_name=start_name, **refine_options)
    except NoRedundancyError:
        if not fall_back or analytic is None:
            raise
    # the analytic solution is the answer: of these measurements, not of the pass the start came from
    r = calibrate(meas) if given else analytic  # the method of the start (section 5 or two-view)
    r.warnings.append("no redundancy for a least-squares refinement (as many marker coordinates as unknowns): "
                      "the analytic solution is exact for these data but has no uncertainty; add views")
    return r


def negate_angles(meas: Measurements) -> Measurements:
    """The same measurements with every stage angle negated (the other rotation sense).

    Examples
    --------
    >>> from conecal.measurements import Measurements, View
    >>> from conecal.model.phantoms import PointPhantom
    >>> from conecal.calibration.pipeline import negate_angles
    >>> m = Measurements(phantom=PointPhantom(radius_mm=10.0), views=[View(angle_deg=30.0, markers={"p": (1, 2)})])
    >>> negate_angles(m).views[0].angle_deg
    -30.0
    """
    views = tuple(dataclasses.replace(v, angle_deg=-v.angle_deg) for v in meas.views)
    return dataclasses.replace(meas, views=views)


def expected_noise_mm(meas: Measurements) -> float:
    """The marker noise the data claim: the median per-marker precision (``quality.std_mm``), else
    :data:`DEFAULT_NOISE_MM`."""
    stds = []
    for v in meas.views:
        for q in (v.extra.get("quality") or {}).values():
            s = q.get("std_mm") if isinstance(q, dict) else None
            if isinstance(s, (list, tuple)) and s and all(isinstance(x, (int, float)) and math.isfinite(x) for x in s):
                stds.append(float(np.mean(s)))
    return float(np.median(stds)) if stds else DEFAULT_NOISE_MM


def diagnose_bad_fit(meas: Measurements, result, *, max_rms_mm: float | None = None, method: str = "auto",
                     **refine_options) -> str | None:
    """Why a calibration cannot be trusted, or None when its residuals fit the marker noise.

    A fit fails when its RMS reprojection error is above ``max_rms_mm`` (default
    :data:`BAD_FIT_FACTOR` times :func:`expected_noise_mm`). Then the same data are calibrated with
    the stage angles negated: when that fits, the message says the rotation sense is reversed.

    Parameters
    ----------
    meas : Measurements
    result : CalibrationResult or RefinementResult
        What :func:`calibrate_best` gave for ``meas``.
    max_rms_mm : float, optional
    method : str
        The method ``result`` came from, used again for the negated angles.
    **refine_options
        As given to :func:`calibrate_best`.

    Returns
    -------
    str or None
        One line: what is wrong and what to do.
    """
    wrong = [o for o in getattr(result, "misfit_views", []) if o["fits_angle_deg"] is not None]
    if wrong:
        return ("the stated stage angles do not fit the images: " + "; ".join(
            f"view {o['view']}{' (' + ', '.join(o['images']) + ')' if o['images'] else ''} is stated at "
            f"{o['angle_deg']:g} deg but "
            f"fits {o['fits_angle_deg']:.2f} deg" + (f" (the angle of view {o['swapped_with']}: swapped?)"
                                                    if o["swapped_with"] is not None else "") for o in wrong[:4])
            + (" ..." if len(wrong) > 4 else "") + "; correct the angles (or write it anyway with --force)")
    rms = float(getattr(result, "rms_mm", float("nan")))
    limit = float(max_rms_mm) if max_rms_mm is not None else max(BAD_FIT_FACTOR * expected_noise_mm(meas), MIN_LIMIT_MM)
    if math.isfinite(rms) and rms <= limit:
        return None
    text = (f"the fit failed: the RMS reprojection error {rms:.4g} mm is far above the marker noise (limit "
            f"{limit:.3g} mm), so the geometry cannot be trusted")
    wrong_hold = [h for h in getattr(result, "held", []) if h["contradicted"]]
    if wrong_hold:
        h = wrong_hold[0]
        return (f"{text}; the held {h['parameter']} = {h['value']:.6g} {h['unit']} contradicts the data (freed: "
                f"{h['freed_value']:.4g} +/- {h['freed_std']:.2g} {h['unit']}): free it or correct its value (or write "
                "it anyway with --force)")
    try:
        flipped = calibrate_best(negate_angles(meas), method, **refine_options)
        flipped_rms = float(getattr(flipped, "rms_mm", float("nan")))
    except ConecalError:
        flipped_rms = float("nan")
    if math.isfinite(flipped_rms) and flipped_rms <= limit:
        return f"{text}; {REVERSED_ANGLES}"
    return (f"{text}; check the marker labels, the stage angles and the phantom's size (or write it anyway with "
            "--force)")
