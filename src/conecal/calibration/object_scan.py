r"""Calibration from an ordinary object's scan: the detector's pose from the projections' own consistency.

A full turn of projections of any object determines where the detector sits relative to the
rotation axis and the source, without markers: only the right geometry makes the projections
those of one object. conecal measures that by *reprojection consistency*: with a trial geometry
:math:`g` the projections are reconstructed and the reconstruction reprojected, both on the
detector as :math:`g` places it (:mod:`conecal.imaging.circular`; the data are never resampled);
the difference between the data and their reprojection is the residual vector

.. math::

    r(g) = m \odot \bigl(y - A(g)\,R(g)\,y\bigr),
    \qquad R = F W + F W (I - A F W) \;\text{(one iterative-FDK step)},

with :math:`W` the cosine and redundancy weights (offset detectors), :math:`F` FDK (its ramp
filter along the lines the rotation plane's parallels cut from the detector), :math:`A` Joseph's
forward projector and :math:`m` a mask of the rays that pass only through voxels every view sees.
FDK alone is exact only in the central plane; its cone-beam error depends on :math:`g` and would
move the optimum, and the correction step removes most of it (on an offset detector three steps
on the finest level). Gauss-Newton on :math:`C = \sum r^2`, coarse to fine, with the Jacobian by
differences (each column one more reconstruct-reproject); on an offset detector's finest level
Newton's method instead, with the cost's gradient and curvature from central differences (around
reconstructions that reuse the iterative-FDK steps of the model's centre:
:mod:`conecal.calibration.object_scan_steps`). There
the residual never vanishes (the discrete model leaves a systematic part as large as the noise),
:math:`2 J^T J` is not the cost's curvature (1.2 to 4 times it along gamma on a half fan), and
Gauss-Newton's steps with the level's first Jacobian stopped on the wrong side of the truth there
(gamma +0.056 deg on a half-fan scan whose cost has its minimum at -0.077 deg).

What the data determine: the detector's horizontal position (``Pu``, the centre of rotation on
the detector) and its in-plane rotation ``gamma``, strongly: a shift of a pixel moves
opposite views' shadows apart by two. The vertical position ``Pv`` (the central plane's row)
and the tilt ``beta`` show only through the cone-beam parallax (a shift of the central plane by
``d`` moves a point at radius ``r`` by ``d r / R_s`` between opposite views): this method's own
discretisation biases them by more than their noise (even after the correction step), so they are held
at the start unless asked for (``free``), see docs/object-scans.md. (The steps
move, instead of ``Pu`` and ``Pv``, the point where the central ray meets the detector, so that
``beta`` is a tilt about it.) The data cannot give a length: the
source-to-axis and source-to-detector distances (``Fx``, ``D``) are held at the start, and so
is the source's sideways offset ``Fy`` (it moves the axis's projection exactly as ``Pu`` does,
but for a perspective term the data cannot separate from it). Those are named in
``fixed_parameters`` and ``warnings``.

Uncertainty: the covariance is the sandwich :math:`H^{-1} B H^{-1}` with :math:`H` the Hessian of
:math:`C / 2` (:math:`J^T J`, or Newton's measured one) and
:math:`B` the spread of the gradient contributions of blocks of views (each block a range of
angles and its opposite range, which share rays): it needs no noise model and holds for the
correlated residuals a reconstruction makes. The noise is not the only error: the discrete
reconstruction biases the optimum by a fraction of the level's pixel, so the square of the
change between the last two levels is added to each variance; and the held tilt and central-plane
row are uncertain too, so what they move the free parameters by (per degree or mm) times how far
they may be off (``held_std``) is added as well.

Examples
--------
>>> from conecal.calibration.object_scan import FREE_DEFAULT, FREE_OPTIONAL
>>> FREE_DEFAULT, FREE_OPTIONAL
(('gamma_rad', 'Pu_mm'), ('beta_rad', 'Pv_mm'))
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

import numpy as np

from conecal.calibration.object_scan_cost import (Level, build_level, footprint, geometry_of_search, omega_of_search, pixel_weights,
                                                  residual, search_start)
from conecal.calibration.object_scan_steps import gauss_newton, newton, sandwich, stencil
from conecal.errors import ConecalError, InconsistentDataError
from conecal.imaging.circular import Rig, fdk, is_offset
from conecal.io.formats import geometry_to_dict
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import OMEGA_NAMES, OUTPUT_KEYS, entry_vector, file_values, output_names, reported_name

__all__ = ["FREE_DEFAULT", "FREE_OPTIONAL", "HELD_STD_NOMINAL", "OFFSET_CAUTION", "ObjectCalibration", "calibrate_object", "preview_slices"]

#: The fit parameters an object scan determines by default (``OMEGA_NAMES``), and those it can try.
FREE_DEFAULT = ("gamma_rad", "Pu_mm")
FREE_OPTIONAL = ("beta_rad", "Pv_mm")
#: What the steps move instead of Pu and Pv: the point where the central ray (from
#: the source, perpendicular to the axis, through it) meets the detector. With it held, beta is a
#: tilt about that point; with Pu and Pv held, beta would also shift the image by D times the angle.
_SEARCH_NAME = {"Pu_mm": "uc_mm", "Pv_mm": "vc_mm", "beta_rad": "beta_rad", "gamma_rad": "gamma_rad"}
#: The warning on an offset detector (half fan), where the method is less accurate than on a full fan.
OFFSET_CAUTION = ("offset detector (half fan): on ten simulated half-fan scans this method's geometry projected the object's "
                  "points within 0.10-0.22 px RMS of the truth's, every free parameter within 3 std (docs/object-scans.md); "
                  "gamma's std here includes what the held central plane's row may move it by (--held-std Pv_mm=STD if you "
                  "know it): check the result, e.g. with a reconstruction")
#: Why each held parameter is held.
_HELD_WHY = {"beta_rad": "seen only through the cone-beam parallax; this method's own error at the resolution it "
                         "works at exceeds what the data give (free it with --free beta_deg)",
             "Pv_mm": "the central plane's row is seen only through the cone-beam parallax (a shift moves points by "
                      "the object's radius over the source-axis distance of it); free it with --free Pv_mm",
             "Fx_mm": "a length: the projections of an object and of the object scaled about the source are the same",
             "D_mm": "a length: the projections of an object and of the object scaled about the source are the same",
             "Fy_mm": "moves the axis's projection as Pu does (Pu is fitted)"}
#: How far a held tilt or central-plane row of a nominal start may be off (one std, fit units), when
#: neither the caller nor the start's own std says: a flat panel mounted to about a degree, a
#: central plane's row to about 5 pixels of 0.2 mm. The fitted parameters' std include what this
#: uncertainty moves them by (``held_parameters``' ``effect_per_unit``).
HELD_STD_NOMINAL = {"beta_rad": 0.5 * math.pi / 180, "Pv_mm": 1.0}
#: Reported names and scales of the fit parameters (names from the one vocabulary).
_REPORTED = {n: (reported_name(n), 180 / math.pi if n.endswith("_rad") else 1.0) for n in OMEGA_NAMES}


@dataclass
class ObjectCalibration:
    """The geometry found from an object scan, with what was held and how consistent the data became.

    Attributes
    ----------
    geometry, start : ScannerGeometry
    free : tuple of str
        The fit parameters determined (``OMEGA_NAMES``).
    fixed : tuple of str
        The fit parameters held, at the start's value or the one given.
    std : dict
        One standard deviation of each free parameter, by reported name (``beta_deg``, ``Pu_mm``, ...).
    covariance : ndarray
        Covariance of the free parameters in reported units, rows in the order of ``std``.
    file_std, file_covariance, file_covariance_order
        The same propagated to the keys of ``conecal/geometry@1``; keys that depend only on held
        parameters have no std (None).
    consistency : list of dict
        Per resolution level: ``downsample``, ``rms_start``, ``rms_end`` (line-integral residual,
        attenuation units), ``iterations``.
    warnings : list of str
    seconds : dict
        Time per stage.
    """

    geometry: ScannerGeometry
    start: ScannerGeometry
    free: tuple
    fixed: tuple
    std: dict
    covariance: np.ndarray
    correlation: np.ndarray
    file_std: dict
    file_covariance: np.ndarray
    file_covariance_order: list
    consistency: list
    warnings: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    n_views: int = 0
    central_ray: dict = field(default_factory=dict)
    held: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """The ``conecal/geometry@1`` keys of this result (without ``format``)."""
        d = geometry_to_dict(self.geometry)
        d["method"] = "object-consistency"
        d["std"] = self.file_std
        d["covariance"] = self.file_covariance.tolist()
        d["covariance_order"] = list(self.file_covariance_order)
        d["fixed_parameters"] = [reported_name(n) for n in self.fixed]
        d["held_parameters"] = [dict(h) for h in self.held]
        d["free_parameters"] = [_REPORTED[n][0] for n in self.free]
        d["parameter_std"] = dict(self.std)
        d["correlation"] = {"order": [_REPORTED[n][0] for n in self.free], "matrix": self.correlation.tolist()}
        d["consistency"] = [dict(c) for c in self.consistency]
        d["central_ray_point_mm"] = self.central_ray.get("point_mm")
        d["central_ray_point_std_mm"] = self.central_ray.get("std_mm")
        d["converged"] = bool(self.consistency[-1]["converged"])
        d["n_views"] = self.n_views
        d["seconds"] = {k: round(v, 3) for k, v in self.seconds.items()}
        if self.warnings:
            d["warnings"] = list(self.warnings)
        return d


def _held_entry(name: str, om: dict, fixed, fixed_values) -> dict:
    """The ``held_parameters`` entry of a parameter the data cannot test (a length, or Fy)."""
    rep, scale = _REPORTED[name]
    return {"parameter": rep, "value": om[name] * scale, "unit": "deg" if name.endswith("_rad") else "mm",
            "held_by": "caller" if name in fixed or name in fixed_values else "method", "reason": _HELD_WHY.get(name, ""),
            "testable": False, "freed_value": None, "freed_std": None, "contradicted": False, "effect_per_unit": None,
            "assumed_std": None}


def _held_effect(lv: Level, start_omega: dict, search, x, r, J, H, name: str, fixed, fixed_values) -> dict:
    """What a held tilt (beta) or central-plane row (Pv) does: how far the fitted parameters move per unit of it
    (the others refitted, one more reconstruct-reproject), and what the data say of it when freed for one step.

    Taken on the coarsest level, after its Newton steps: a sensitivity changes little with the resolution
    and costs a sixteenth there."""
    h_name = "vc_mm" if name == "Pv_mm" else name
    aug = tuple(search) + (h_name,)
    if h_name == "vc_mm":  # the central plane's row as held (or where a caller's Pv puts it)
        x_h = float(start_omega.get("vc_hold_mm", search_start(start_omega, ("vc_mm",))[0]))
    else:
        x_h = float(start_omega[name])
    xa = np.r_[x, x_h]
    step = float(stencil(lv, (h_name,))[0])
    xs = xa.copy()
    xs[-1] += step
    j_h = ((residual(lv, geometry_of_search(start_omega, aug, xs)) - r) / step).ravel()
    dx = -np.linalg.solve(H, J.T @ j_h)  # the free ones' move per unit of the held one (the cost's own curvature)
    Ja = np.column_stack([J, j_h])
    freed = xa + np.linalg.lstsq(Ja, -r.ravel(), rcond=None)[0]
    freed_std = float(np.sqrt(max(sandwich(Ja, r, lv)[-1, -1], 0.0)))
    rep, scale = _REPORTED[name]
    unit = math.pi / 180 if name.endswith("_rad") else 1.0  # one degree or one mm
    om0 = omega_of_search(start_omega, aug, xa)
    om1 = omega_of_search(start_omega, aug, np.r_[x + dx * unit * 1e-3, x_h + unit * 1e-3])
    effect = {_REPORTED[n][0]: (om1[n] - om0[n]) * _REPORTED[n][1] / 1e-3 for n in OMEGA_NAMES
              if n != name and n in om0 and abs(om1[n] - om0[n]) > 1e-12}
    moves = {"search": dx, "omega": {n: (om1[n] - om0[n]) / (unit * 1e-3) for n in OMEGA_NAMES}}  # per fit unit
    if name == "Pv_mm":  # the held quantity is the central plane's row; Pv itself is what moves with it
        freed_v, held_v, sd = freed[-1] - x_h + om0["Pv_mm"], om0["Pv_mm"], freed_std
    else:
        freed_v, held_v, sd = freed[-1] * scale, om0[name] * scale, freed_std * scale
    return {"parameter": rep, "value": float(held_v), "unit": "deg" if name.endswith("_rad") else "mm",
            "held_by": "caller" if name in fixed or name in fixed_values else "method", "reason": _HELD_WHY.get(name, ""),
            "testable": True, "freed_value": float(freed_v), "freed_std": sd,
            # the noise's std alone: this method's own bias on a tilt or a row exceeds it, so the data
            # cannot say that the held value is wrong (null: not tested)
            "contradicted": None, "effect_per_unit": {k: float(v) for k, v in effect.items()}, "assumed_std": None}, moves


def _held_std(moves: dict, held_std, fixed, fixed_values) -> dict:
    """One std of each held tilt or central-plane row (fit units): the caller's, else HELD_STD_NOMINAL for what
    the method held; none for what the caller held without saying how well it is known."""
    given = dict(held_std or {})
    out = {}
    for h in moves:
        if h in given:
            out[h] = float(given[h])
        elif h not in fixed and h not in fixed_values:
            out[h] = HELD_STD_NOMINAL[h]
    return {h: v for h, v in out.items() if v > 0}


def _held_warning(h: dict) -> str:
    """One line on what a held beta or Pv would move if it were off by a unit."""
    moved = {k: v for k, v in h["effect_per_unit"].items() if k in ("gamma_deg", "Pu_mm")}
    if not moved:
        return ""
    unit = h["unit"]
    text = ", ".join(f"{k} by {v:+.3g} {'deg' if k.endswith('_deg') else 'mm'}" for k, v in moved.items())
    tail = (f"the std include an uncertainty of {h['assumed_std']:.3g} {unit} in it (--held-std to say how well it is "
            "known)" if h.get("assumed_std") else "the std are conditional on it")
    return f"{h['parameter']} held at {h['value']:.4g} {unit}: if it is 1 {unit} off, {text}; {tail}"


def _file_values(g: ScannerGeometry) -> np.ndarray:
    return entry_vector(file_values(g, np.zeros(3)))[:-3]  # no phantom centre for an object scan


def _propagate(start_omega, names, x, cov) -> tuple[dict, np.ndarray, list]:
    """Std and covariance of the geometry file's keys from the free parameters' covariance."""
    order = output_names()[:-3]
    base = _file_values(geometry_of_search(start_omega, names, x))
    G = np.zeros((len(order), len(names)))
    for i in range(len(names)):
        h = 1e-6
        xi = np.array(x, float)
        xi[i] += h
        G[:, i] = (_file_values(geometry_of_search(start_omega, names, xi)) - base) / h
    C = G @ cov @ G.T
    sd = np.sqrt(np.clip(np.diag(C), 0, None))
    depends = np.any(np.abs(G) > 1e-5, axis=1)  # numerical noise of the differences is ~1e-8
    std: dict = {}
    i = 0
    for key, n in OUTPUT_KEYS:
        if key == "phantom_center_mm":
            continue
        vals = [float(sd[i + j]) if depends[i + j] else None for j in range(n)]
        std[key] = vals[0] if n == 1 else vals
        i += n
    return std, C, order


def calibrate_object(images: np.ndarray, angles_deg, det: DetectorGrid, start: ScannerGeometry, *,
                     fixed=(), fixed_values=None, free=(), held_std=None, levels=None, iterations=(4, 3),
                     max_residual_views: int = 60, corrections: int | None = None, progress=None) -> ObjectCalibration:
    """The detector's pose from the projections of any object over a full turn.

    Parameters
    ----------
    images : ndarray (n_views, n_rows, n_cols)
        Line integrals (``-log(I / I0)``), one image per stage angle, as stored (row 0 on top).
    angles_deg : array_like (n_views,)
        Stage angles, covering a full turn evenly (a constant offset does not matter).
    det : DetectorGrid
    start : ScannerGeometry
        The starting geometry (the scanner's nominal values, or an earlier calibration).
    fixed : sequence of str
        Fit parameters to hold as well (``OMEGA_NAMES``), e.g. ``("beta_rad",)``.
    fixed_values : dict, optional
        Values for held parameters (fit units); held parameters without one keep the start's.
    free : sequence of str
        Of :data:`FREE_OPTIONAL` (``beta_rad``, ``Pv_mm``): also fitted (by default held: the
        data give them only through the cone-beam parallax, see docs/object-scans.md).
    held_std : dict, optional
        How far a held ``beta_rad`` or ``Pv_mm`` (the central plane's row) may be off: one std in
        fit units (rad, mm), e.g. a phantom calibration's own std when it is the start. The free
        parameters' std include what it moves them by. Default: :data:`HELD_STD_NOMINAL` for what
        the method holds; nothing for what the caller holds (the std are then conditional on it).
    levels : sequence of int, optional
        Downsampling factors, coarse to fine (default: the finest about 128 pixels across the
        shorter side, the coarse one half that).
    iterations : sequence of int
        Newton steps at most per level (each a model of the cost from differences, then a step).
    max_residual_views : int
        Views reprojected for the residual (all views are reconstructed).
    corrections : int, optional
        Iterative-FDK steps after FDK in every reconstruction (0: FDK alone). Each costs a
        reprojection of every view and one more FDK. FDK's cone-beam error biases the optimum; on
        a full fan the two sides of the axis cancel most of it and one step is enough; on an
        offset detector each step leaves about 0.6 of gamma's bias (0.069, 0.042, 0.023 deg after
        one, two, three on a half-fan scan, ``docs/benchmarks/object_corrections.txt``). Default: one;
        on an offset detector three on the finest level.
    progress : tqdm-like, optional
        Its ``update(1)`` is called after every reconstruct-reproject (its ``total`` is set to
        the expected number).

    Returns
    -------
    ObjectCalibration
    """
    t_all = time.perf_counter()
    images = np.asarray(images)
    if levels is None:
        fine = max(1, int(round(min(images.shape[1:]) / 128)))
        levels = (2 * fine, fine)
    angles = np.asarray(angles_deg, float)
    _check_inputs(images, angles, det)
    start_omega = {n: float(v) for n, v in zip(OMEGA_NAMES, start.omega)}
    fixed_values = dict(fixed_values or {})
    start_omega.update(fixed_values)
    free = tuple(free or ())
    bad = [n for n in free if n not in FREE_OPTIONAL + FREE_DEFAULT]
    if bad:
        raise ConecalError(f"an object scan cannot determine {', '.join(_REPORTED.get(n, (n,))[0] for n in bad)}; "
                           "it can free beta_deg and Pv_mm")
    names = tuple(n for n in FREE_DEFAULT + FREE_OPTIONAL
                  if (n in FREE_DEFAULT or n in free) and n not in fixed and n not in fixed_values)
    if not names:
        raise ConecalError("every parameter an object scan determines is held; leave gamma_deg or Pu_mm free")
    held = tuple(n for n in OMEGA_NAMES if n not in names)
    search = tuple(_SEARCH_NAME[n] for n in names)
    if "Pv_mm" in held and "Pv_mm" not in fixed and "Pv_mm" not in fixed_values:
        start_omega["vc_hold_mm"] = float(search_start(start_omega, ("vc_mm",))[0])
    x = search_start(start_omega, search)
    g_start = ScannerGeometry.from_omega(**{k: v for k, v in start_omega.items() if k in OMEGA_NAMES})
    offset = _is_offset(det, g_start)
    seconds, consistency, per_level = {}, [], []
    lv = None
    if progress is not None and hasattr(progress, "total"):
        progress.total = (sum(3 + 2 * len(search) + n * (2 * len(search) + 2) for n in iterations[:len(levels)])  # at most
                          + sum(h in held for h in ("beta_rad", "Pv_mm")))  # what a held tilt or row would move
        progress.refresh()
    for f, n_it in zip(levels, iterations):
        t0 = time.perf_counter()
        lv = build_level(images, det, geometry_of_search(start_omega, search, x), np.radians(angles), f, max_residual_views,
                    z_oversample=2 if "vc_mm" in search else 1)
        lv.corrections = int(corrections if corrections is not None
                             else 3 if f == levels[-1] and offset else 1)
        lv.tick = (lambda: progress.update(1)) if progress is not None else None
        # Newton's steps on an offset detector's finest level: there Gauss-Newton stalls short of the minimum
        fit = newton if f == levels[-1] and offset else gauss_newton
        x, r, J, H, info, last_step = fit(lv, start_omega, search, x, n_it)
        seconds[f"level_{f}"] = time.perf_counter() - t0
        if not per_level:  # what a held tilt or row would move: a sensitivity, taken where it is cheap
            t0 = time.perf_counter()
            held_info, held_moves = [], {}
            for h in ("beta_rad", "Pv_mm"):
                if h in held:
                    entry, held_moves[h] = _held_effect(lv, start_omega, search, x, r, J, H, h, fixed, fixed_values)
                    held_info.append(entry)
            seconds["held_effects"] = time.perf_counter() - t0
        per_level.append(np.array(x, float))
        om_level = omega_of_search(start_omega, search, x)
        info["corrections"] = lv.corrections
        info["parameters"] = {_REPORTED[n][0]: float(om_level[n] * _REPORTED[n][1]) for n in names}
        consistency.append(info)
    # the search vector's covariance, then that of the free Omega parameters (a linear map near x)
    cov_search = sandwich(J, r, lv, H)
    if len(per_level) > 1:  # the change from the coarser level: the discretisation's error, added as a variance
        cov_search = cov_search + np.diag((per_level[-1] - per_level[-2]) ** 2)
    sd_noise = np.sqrt(np.clip(np.diag(cov_search), 0, None))  # the data's and the levels' (for 'converged')
    T = _search_to_omega_jacobian(start_omega, search, x, names)
    cov_fit = T @ cov_search @ T.T
    for h, sd_h in _held_std(held_moves, held_std, fixed, fixed_values).items():  # what the held ones may be off by
        cov_search = cov_search + sd_h ** 2 * np.outer(held_moves[h]["search"], held_moves[h]["search"])
        gh = np.array([held_moves[h]["omega"][n] for n in names])
        cov_fit = cov_fit + sd_h ** 2 * np.outer(gh, gh)
        entry = next(e for e in held_info if e["parameter"] == _REPORTED[h][0])
        entry["assumed_std"] = float(sd_h * _REPORTED[h][1])
    scale = np.array([_REPORTED[n][1] for n in names])
    cov = cov_fit * np.outer(scale, scale)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    corr = cov / np.where(np.outer(sd, sd) > 0, np.outer(sd, sd), 1.0)
    om = omega_of_search(start_omega, search, x)
    x_omega = np.array([om[n] for n in names])
    file_std, file_cov, order = _propagate(om, names, x_omega, cov_fit)
    g = ScannerGeometry.from_omega(**om)
    sd_search = np.sqrt(np.clip(np.diag(cov_search), 0, None))
    # steps still going but each under a tenth of its std change nothing the data can tell
    consistency[-1]["converged"] = bool(consistency[-1]["converged"] or np.all(np.abs(last_step) <= 0.1 * sd_noise))
    warnings = _warnings(held, names, corr, consistency, fixed, fixed_values)
    warnings += [w for w in (_held_warning(h) for h in held_info) if w]
    if offset:
        warnings.insert(0, OFFSET_CAUTION)
    if progress is not None and hasattr(progress, "total"):
        progress.total = progress.n  # the levels' models and steps were fewer than at most
        progress.refresh()
    seconds["total"] = time.perf_counter() - t_all
    res = ObjectCalibration(geometry=g, start=g_start, free=names, fixed=held,
                            std={_REPORTED[n][0]: float(s) for n, s in zip(names, sd)}, covariance=cov,
                            correlation=corr, file_std=file_std, file_covariance=file_cov, file_covariance_order=order,
                            consistency=consistency, warnings=warnings, seconds=seconds, n_views=int(angles.size))
    res.held = [_held_entry(n, om, fixed, fixed_values) for n in held if n not in ("beta_rad", "Pv_mm")] + held_info
    res.central_ray = {"point_mm": [float(v) for v in search_start(om, ("uc_mm", "vc_mm"))],
                       "std_mm": [float(sd_search[search.index(n)]) if n in search else None for n in ("uc_mm", "vc_mm")]}
    return res


def _search_to_omega_jacobian(start_omega, search, x, names) -> np.ndarray:
    """d(free Omega values)/d(search vector), by differences."""
    def values(v):
        om = omega_of_search(start_omega, search, v)
        return np.array([om[n] for n in names])

    base = values(x)
    T = np.zeros((len(names), len(search)))
    for j in range(len(search)):
        xj = np.array(x, float)
        xj[j] += 1e-7
        T[:, j] = (values(xj) - base) / 1e-7
    return T


def _is_offset(det: DetectorGrid, g: ScannerGeometry) -> bool:
    """Whether the axis projects so far off the detector's centre that one side sees less than half the other's width
    (the rule the redundancy weights follow: :func:`conecal.imaging.circular.is_offset`)."""
    return is_offset(footprint(g, det)[2])


def _check_inputs(images, angles, det):
    if images.ndim != 3 or images.shape[1:] != tuple(det.shape):
        raise ConecalError(f"images must have shape (n_views, {det.shape[0]}, {det.shape[1]}), got {images.shape}")
    if angles.shape != (images.shape[0],):
        raise ConecalError(f"{images.shape[0]} images but {angles.size} angles")
    if angles.size < 36:
        raise InconsistentDataError(f"an object scan needs a full turn of views (at least 36), got {angles.size}")
    if not np.all(np.isfinite(images)):
        raise ConecalError("the images hold NaN or infinite values")
    a = np.sort(np.mod(angles, 360.0))
    gaps = np.diff(np.concatenate([a, a[:1] + 360.0]))
    if gaps.max() > 20.0:
        raise InconsistentDataError(f"an object scan needs a full turn: the stage angles leave a gap of {gaps.max():.1f} "
                                    "deg (a short scan cannot give the detector's pose this way)")


def _warnings(held, names, corr, consistency, fixed, fixed_values) -> list[str]:
    out = []
    by_data = [n for n in held if n in _HELD_WHY and n not in fixed and n not in fixed_values]
    if by_data:
        out.append("held at the start (an object scan cannot give them): "
                   + "; ".join(f"{_REPORTED[n][0]} ({_HELD_WHY[n]})" for n in by_data))
    user = [n for n in held if n in fixed or n in fixed_values]
    if user:
        out.append("held as asked: " + ", ".join(_REPORTED[n][0] for n in user))
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(corr[i, j]) > 0.99:
                out.append(f"{_REPORTED[names[i]][0]} and {_REPORTED[names[j]][0]} are nearly inseparable here "
                           f"(correlation {corr[i, j]:+.3f}); their combination is well determined, each alone less so")
    last = consistency[-1]
    if not last["converged"]:
        out.append(f"the finest level stopped after {last['iterations']} Newton steps, still moving: the result "
                   "may not be the cost's minimum (a start farther off than a few pixels, or a weakly determined "
                   "parameter)")
    first = consistency[0]  # from the start (a finer level starts where the coarser one ended, its noise another)
    if first["rms_end"] > 0.9 * first["rms_start"] and first["rms_start"] > 0:
        out.append(f"the consistency improved little from the start ({first['rms_start']:.4g} -> {first['rms_end']:.4g} "
                   "on the coarsest level): the start may already be right, or the object gives little to go on")
    return out


def preview_slices(images: np.ndarray, angles_deg, det: DetectorGrid, geometry: ScannerGeometry,
                   downsample_by: int = 2) -> dict:
    """FDK of the scan with ``geometry``: the central axial slice and the vertical slice through the axis.

    For the report: the same scan reconstructed with the start and with the result shows what the
    calibration changed (a wrong centre of rotation draws arcs, a wrong in-plane rotation
    doubles edges away from the central slice).

    Returns
    -------
    dict with ``axial`` (y, x) at z = 0 (or the nearest slice), ``vertical`` (z, x) at y = 0, and
    ``voxel_mm``.
    """
    lv = build_level(np.asarray(images), det, geometry, np.radians(np.asarray(angles_deg, float)), downsample_by, 1 << 30)
    x = fdk(lv.images, Rig.of(geometry, lv.det), lv.theta, lv.volume, pixel_weights(lv, geometry))
    zs, ys, _ = lv.volume.axes()
    iz = int(np.argmin(np.abs(zs)))
    return {"axial": x[iz], "vertical": x[:, ys.size // 2, :], "voxel_mm": lv.volume.voxel_mm}
