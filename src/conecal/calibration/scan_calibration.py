"""From a scan to a geometry in one call: :func:`calibrate_scan`, what ``conecal calibrate`` runs.

A scan of a phantom: the markers are detected (:func:`conecal.calibration.from_images.detect_scan`,
its per-image stages on any :class:`concurrent.futures.Executor`) and the measurements
calibrated (:func:`conecal.calibration.pipeline.calibrate_best`) from the analytic start the
detection computed once. A scan of an ordinary object (phantom kind ``"none"``): the detector's
pose from the projections' consistency (:func:`conecal.calibration.object_scan.calibrate_object`).

Examples
--------
A simulated helix of four balls, 12 views of 128 x 128 pixels:

>>> import tempfile
>>> import numpy as np
>>> from conecal.calibration.scan_calibration import calibrate_scan
>>> from conecal.imaging.simulate import simulate_phantom_scan
>>> from conecal.model.designs import helix
>>> from conecal.model.detector import DetectorGrid
>>> from conecal.model.geometry import ScannerGeometry
>>> truth = ScannerGeometry.from_deg(beta_deg=0.3, gamma_deg=-0.5, source_mm=(250.0, 0.5),
...                                  detector_ref_mm=(-450.0, 0.4, -0.3))
>>> folder = tempfile.mkdtemp()
>>> _ = simulate_phantom_scan(folder, truth, DetectorGrid.centred((128, 128), 1.2), helix(4, radius_mm=12.0,
...                           height_mm=30.0, ball_radius_mm=1.5), (0.5, -0.4, 0.3), np.eye(3),
...                           np.arange(12) * 30.0, seed=3, workers=1)
>>> cal = calibrate_scan(folder, progress=False, workers=1)
>>> abs(cal.geometry.D_mm - truth.D_mm) < 5 * cal.result.std["sdd_mm"]
True
>>> sorted(cal.seconds)
['calibrate', 'calibrate_first', 'localise', 'read_find', 'track_label']
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
import math
from dataclasses import dataclass, field
import time

import numpy as np
from tqdm import tqdm

from conecal.calibration.from_images import DetectionResult, detect_scan
from conecal.calibration.object_scan import calibrate_object
from conecal.calibration.pipeline import calibrate_best, diagnose_bad_fit, without_duplicate_views
from conecal.calibration.refine.per_view import PerViewResult
from conecal.errors import ConecalError, InconsistentDataError
from conecal.imaging.projections import scan_line_integrals
from conecal.io.formats import geometry_from_dict, load_geometry
from conecal.io.scan import Scan, load_scan, negated_scan
from conecal.io.text import read_number
from conecal.io.vendors import sense_assumed
from conecal.measurements import Measurements
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import fix_parameter

__all__ = ["ScanCalibration", "calibrate_scan", "calibrate_measurements", "parse_fix", "parse_held_std", "object_start"]


@dataclass(frozen=True)
class ScanCalibration:
    """What :func:`calibrate_scan` found.

    Attributes
    ----------
    geometry : ScannerGeometry or None
        None for a method that gives poses alone (``per-view``, one view's ``single-view``).
    result : CalibrationResult, RefinementResult, PerViewResult or ObjectCalibration
        The method's own result (standard deviations, residuals, held parameters, ...).
    measurements : Measurements or None
        The markers detected (None for an object scan), with ``extra["detection"]``.
    detection : DetectionResult or None
        The detection's report: first pass, shadows left out, labelling, stage times.
    warnings : tuple of str
        Everything worth saying, the detection's and the calibration's.
    seconds : dict
        Wall time of each stage (s): ``read_find``, ``track_label``, ``calibrate_first``,
        ``localise``, ``calibrate`` for a phantom scan; ``line_integrals``, ``calibrate`` for
        an object scan.
    scan : Scan
        The scan as read (and as calibrated: its stage angles negated when they were).
    problem : str or None
        Why the fit cannot be trusted, when ``force`` kept it anyway.
    extra : dict
        An object scan's ``angles_deg`` (as calibrated) and ``line_integrals`` (the images as
        the calibration used them; the report reconstructs them, so they are not read twice).
    """

    geometry: ScannerGeometry | None
    result: object
    measurements: Measurements | None
    detection: DetectionResult | None
    warnings: tuple
    seconds: dict
    scan: Scan
    problem: str | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The geometry file's object (``conecal/geometry@1``, or ``conecal/poses@1`` for poses alone)."""
        d = self.result.to_dict()
        said = list(d.get("warnings") or [])
        more = [w for w in self.extra.get("file_warnings", ()) if w not in said]
        if more:
            d["warnings"] = said + more
        return d


def parse_fix(text) -> tuple[tuple[str, ...], dict]:
    """Held parameters -> (fit names, fit values): ``"NAME[=VALUE],..."``, a mapping or names.

    Names and values are the geometry file's (``beta_deg``, ``D_mm``; ``beta_rad``,
    ``gamma_rad`` also accepted); a parameter without a value is held at its start.

    Examples
    --------
    >>> from conecal.calibration.scan_calibration import parse_fix
    >>> parse_fix("beta_deg=0,gamma_rad")
    (('beta_rad', 'gamma_rad'), {'beta_rad': 0.0})
    >>> parse_fix({"D_mm": 700.0, "Pv_mm": None})
    (('D_mm', 'Pv_mm'), {'D_mm': 700.0})
    """
    if text is None:
        return (), {}
    if isinstance(text, str):
        items = [_fix_item(x.strip()) for x in text.split(",") if x.strip()]
    elif isinstance(text, Mapping):
        items = list(text.items())
    else:
        items = [(name, None) for name in text]
    fixed, values = [], {}
    for name, value in items:
        fit_name, fit_value = fix_parameter(str(name).strip(), value)
        fixed.append(fit_name)
        if fit_value is not None:
            values[fit_name] = fit_value
    return tuple(fixed), values


def _fix_item(item: str):
    name, eq, val = item.partition("=")
    if not eq:
        return name.strip(), None
    try:
        return name.strip(), read_number(val, f"--fix {name.strip()}")
    except ConecalError:
        raise ConecalError(f"--fix {name.strip()}={val}: the value must be a number in the name's units") from None


def calibrate_measurements(meas: Measurements, *, method: str = "auto", fix=None, start=None, max_rms_mm=None,
                           force: bool = False, **refine_options):
    """Measurements -> (measurements kept, result, problem): :func:`calibrate_best` with the checks of a run.

    Views listed twice are kept once (said in the result's warnings), ``--known-distance``
    labels are checked, and a fit far above the marker noise (:func:`diagnose_bad_fit`) is
    refused unless ``force`` (then the problem is returned).

    Parameters
    ----------
    meas : Measurements
    method : str
        As :func:`calibrate_best`.
    fix
        Held parameters, as :func:`parse_fix` reads them.
    start : AnalyticStart, optional
        The start when known (the detection's).
    max_rms_mm : float, optional
        The RMS above which the fit counts as failed.
    force : bool
    **refine_options
        ``robust``, ``bundle``, ``known_distance``, ...

    Raises
    ------
    InconsistentDataError
        For a failed fit without ``force``.
    """
    opts = _refine_options(method, fix, refine_options)
    kd = opts.get("known_distance")
    unknown = [lab for lab in (kd or ())[:2] if lab not in meas.phantom.labels]
    if unknown:
        raise ConecalError(f"--known-distance: unknown label(s) {unknown} for this {meas.phantom.kind} phantom; "
                           f"labels are {', '.join(meas.phantom.labels)}")
    meas, duplicates = without_duplicate_views(meas)  # the views of the result are those of meas
    r = calibrate_best(meas, method, start=start, **opts)
    r.warnings[:0] = duplicates
    problem = None if isinstance(r, PerViewResult) else diagnose_bad_fit(meas, r, max_rms_mm=max_rms_mm, method=method, **opts)
    if problem and not force:
        raise InconsistentDataError(problem)
    return meas, r, problem


def _refine_options(method: str, fix, refine_options: dict) -> dict:
    opts = {k: v for k, v in refine_options.items() if v is not None}
    fixed, values = parse_fix(fix)
    if fixed:
        opts["fixed"] = fixed
    if values:
        opts["fixed_values"] = values
    if opts.get("known_distance") and not opts.get("bundle"):
        raise ConecalError("--known-distance applies to the bundle adjustment: add --bundle")
    if opts.get("robust") is True:
        del opts["robust"]
    if opts.get("bundle") is False:
        del opts["bundle"]
    if opts and method not in ("auto", "refine"):
        raise ConecalError("--fix, --no-robust and --bundle apply to the refinement; drop --method or use --method refine")
    return opts


def calibrate_scan(scan, *, fix=None, start=None, executor=None, progress: bool = True, method: str = "auto",
                   workers: int | None = None, free=(), held_std=None, negate_angles: bool = False,
                   max_rms_mm: float | None = None,
                   force: bool = False, allow_outside: bool = False, **refine_options) -> ScanCalibration:
    """Calibrate a scan: detect its markers and calibrate them, or an object scan's projections.

    Parameters
    ----------
    scan : str, Path or Scan
        A ``conecal/scan@1`` manifest (or its folder), or the scan read by
        :func:`conecal.io.scan.load_scan`; read once.
    fix : str, mapping or sequence of names, optional
        Parameters held (:func:`parse_fix`): ``"beta_deg=0"``, ``{"beta_deg": 0.0}``, ``["Pv_mm"]``.
    start : ScannerGeometry or path, optional
        An object scan's starting geometry (default: the manifest's ``nominal``); for a phantom
        scan, the rough geometry that labels a point set's tracks (default: the same).
    executor : concurrent.futures.Executor, optional
        Runs the per-image stages: a ``ProcessPoolExecutor``, ``distributed.Client(...).get_executor()``,
        ``mpi4py.futures.MPIPoolExecutor()``, ... (default: conecal's own pool of ``workers``
        processes). Its workers read the images from their files: they must see them.
    progress : bool
        Progress bars on stderr.
    method : str
        As :func:`conecal.calibration.pipeline.calibrate_best` (phantom scans).
    workers : int, optional
        Processes of the default pool (default: every core this process may use).
    free : sequence of str
        Object scans: also fit ``beta_deg`` and/or ``Pv_mm``.
    held_std : str or mapping, optional
        Object scans: how far a held ``beta_deg`` or ``Pv_mm`` may be off, one std in the file's
        units (``"beta_deg=0.2,Pv_mm=0.5"``); the fitted parameters' std include what it moves them
        by. Default: the start file's own std where it has them (a phantom calibration), else
        :data:`conecal.calibration.object_scan.HELD_STD_NOMINAL`.
    negate_angles : bool
        Negate every stage angle (a stage that turns the other way than conecal's convention).
    max_rms_mm : float, optional
        The RMS reprojection error above which a phantom fit counts as failed.
    force : bool
        Keep a failed fit (its problem in :attr:`ScanCalibration.problem`) instead of refusing it.
    allow_outside : bool
        Let the manifest name images outside its folder.
    **refine_options
        ``robust``, ``bundle``, ``known_distance``, ... (:func:`conecal.calibration.refine.fit.refine`).

    Returns
    -------
    ScanCalibration

    Raises
    ------
    ConecalError
        Bad input, one line; :class:`~conecal.errors.InconsistentDataError` for a fit that failed.
    """
    scan = load_scan(scan, allow_outside=allow_outside)
    if scan.phantom.kind == "none":
        if refine_options or method != "auto":
            raise ConecalError("--method, --no-robust, --bundle and --known-distance apply to phantom scans; an object "
                               "scan's calibration has none of them")
        return _calibrate_object_scan(scan, fix, start, free, negate_angles, progress, held_std)
    if free or held_std:
        raise ConecalError("--free and --held-std apply to object scans (a manifest whose phantom is {\"kind\": \"none\"})")
    _refine_options(method, fix, refine_options)  # refused before the images are read
    nominal = _geometry(start) if start is not None else None
    run = dict(fix=fix, nominal=nominal, executor=executor, workers=workers, progress=progress, method=method,
               max_rms_mm=max_rms_mm, **refine_options)
    kind = None if negate_angles else sense_assumed(scan.raw)
    if kind is None:
        return _phantom_run(negated_scan(scan) if negate_angles else scan, force=force, **run)
    return _either_sense(scan, kind, force, run)


def _either_sense(scan: Scan, kind: str, force: bool, run: dict) -> ScanCalibration:
    """A scan whose vendor's rotation sense is an assumption (Bruker, NXtomo; docs/vendors.md): when it fails in
    that sense (the detection stops, or the fit is far above the noise), the stage angles negated are tried; when
    that fits, it is used and a warning says so."""
    first, kept = None, None
    try:
        kept = _phantom_run(scan, force=True, **run)
        if kept.problem is None:
            return kept
    except ConecalError as exc:
        first = exc
    try:
        other = _phantom_run(negated_scan(scan), force=True, **run)
    except ConecalError:
        other = None
    if other is None or other.problem is not None:
        if first is not None:
            raise first
        if not force:
            raise InconsistentDataError(kept.problem)
        return kept
    note = (f"the {kind} scan fits in the other rotation sense: the sense conecal assumes for {kind} "
            "(docs/vendors.md) did not fit, so the geometry uses the stage angles negated (as --negate-angles)")
    return dataclasses.replace(other, warnings=other.warnings + (note,), extra={"file_warnings": [note]})


def _phantom_run(scan: Scan, *, fix, nominal, executor, workers, progress, method, max_rms_mm, force,
                 **refine_options) -> ScanCalibration:
    """Detect the markers of one scan and calibrate them from the detection's analytic start."""
    fixed, values = parse_fix(fix)
    first_opts = {k: v for k, v in (("fixed", fixed), ("fixed_values", values)) if v}
    det = detect_scan(scan, progress=progress, refine_options=first_opts or None, executor=executor, workers=workers,
                      nominal=nominal)
    t0 = time.perf_counter()
    meas, r, problem = calibrate_measurements(det.measurements, method=method, fix=fix, max_rms_mm=max_rms_mm,
                                              force=force, start=det.start if method in ("auto", "refine") else None,
                                              **refine_options)
    seconds = {k: float(det.timings[k]) for k in ("read_find", "track_label", "calibrate_first", "localise")
               if k in det.timings}
    seconds["calibrate"] = time.perf_counter() - t0
    warnings = tuple(dict.fromkeys([*det.warnings, *r.warnings]))
    return ScanCalibration(geometry=r.geometry, result=r, measurements=meas, detection=det, warnings=warnings,
                           seconds=seconds, scan=scan, problem=problem)


def _geometry(start) -> ScannerGeometry:
    """A starting geometry: given, or read from a ``conecal/geometry@1`` file."""
    return start if isinstance(start, ScannerGeometry) else load_geometry(start)[0]


def object_start(scan: Scan, start=None) -> ScannerGeometry:
    """An object scan's starting geometry: ``start`` (a geometry or its file), else the manifest's ``nominal``."""
    if start is not None:
        return _geometry(start)
    nom = scan.raw.get("nominal")
    if not isinstance(nom, dict):
        raise ConecalError(f"{scan.path}: an object scan needs a starting geometry: the manifest's 'nominal' (scan-from "
                           "writes it from the scanner's file) or --start GEOM (e.g. a phantom calibration)")
    return geometry_from_dict(nom, f"{scan.path}: nominal")


def parse_held_std(text, start_std=None) -> dict:
    """An object scan's held-parameter std (fit units): ``"beta_deg=0.2,Pv_mm=0.5"``, or a mapping; else those in a
    start file's ``std`` (``start_std``; a phantom calibration has them).

    Examples
    --------
    >>> from conecal.calibration.scan_calibration import parse_held_std
    >>> {k: round(v, 6) for k, v in parse_held_std("beta_deg=0.5").items()}
    {'beta_rad': 0.008727}
    """
    if text is not None:
        names, values = parse_fix(text)
        bad = [n for n in names if n not in ("beta_rad", "Pv_mm")]
        if bad or set(names) != set(values):
            raise ConecalError("--held-std takes beta_deg=STD and/or Pv_mm=STD (one std each, deg and mm), e.g. "
                               "beta_deg=0.2,Pv_mm=0.5")
        if any(not v >= 0 for v in values.values()):
            raise ConecalError("--held-std: a std must be >= 0")
        return values
    std = start_std if isinstance(start_std, Mapping) else {}
    out = {}
    beta, pp = std.get("beta_deg"), std.get("principal_point_mm")
    if isinstance(beta, (int, float)) and math.isfinite(beta):
        out["beta_rad"] = math.radians(beta)
    if isinstance(pp, list) and len(pp) == 2 and isinstance(pp[1], (int, float)) and math.isfinite(pp[1]):
        out["Pv_mm"] = float(pp[1])
    return out


def _calibrate_object_scan(scan: Scan, fix, start, free, negate: bool, progress: bool, held_std=None) -> ScanCalibration:
    """An object scan: the line integrals of its images, then the detector's pose from their consistency."""
    fixed, values = parse_fix(fix)
    start_file = {}
    if start is not None and not isinstance(start, ScannerGeometry):
        start, start_file = load_geometry(start)  # read once: the geometry and its std
    held = parse_held_std(held_std, start_file.get("std"))
    free_names = tuple(fix_parameter(str(n).strip())[0] for n in (free.split(",") if isinstance(free, str) else free)
                       if str(n).strip())
    g0 = object_start(scan, start)
    t0 = time.perf_counter()
    images, angles = scan_line_integrals(scan, progress=progress)
    seconds = {"line_integrals": time.perf_counter() - t0}
    if negate:
        angles = -angles
    t0 = time.perf_counter()
    with tqdm(desc="reconstruct-reproject", unit="step", disable=not progress) as bar:
        res = calibrate_object(images, angles, scan.detector, g0, fixed=fixed, fixed_values=values, free=free_names,
                               held_std=held, progress=bar)
    seconds["calibrate"] = time.perf_counter() - t0
    images_scan = scan if not negate else negated_scan(scan)
    return ScanCalibration(geometry=res.geometry, result=res, measurements=None, detection=None,
                           warnings=tuple(res.warnings), seconds=seconds, scan=images_scan,
                           extra={"angles_deg": np.asarray(angles, dtype=float), "line_integrals": images})
