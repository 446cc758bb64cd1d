"""``conecal calibrate`` and ``conecal detect``: markers to geometry, images to markers."""

from __future__ import annotations

import argparse
from pathlib import Path
import warnings

import numpy as np

from conecal.calibration.from_images import detect_scan
from conecal.calibration.pipeline import calibrate_best, diagnose_bad_fit, negate_angles, without_duplicate_views
from conecal.cli.common import positive_float, refuse_overwrite, warn
from conecal.cli.object_scan import cmd_calibrate_object, is_object_scan
from conecal.errors import ConecalError, InconsistentDataError
from conecal.io.formats import load_measurements
from conecal.io.jsonfile import read_json, to_json_text
from conecal.io.safe import OutputSet
from conecal.io.text import read_number
from conecal.io.scan import SCAN_FORMAT, load_scan, load_scan_header, negated_scan
from conecal.io.vendors import sense_assumed
from conecal.model.parameters import fix_parameter
from conecal.report.summary import format_summary
from conecal.report.history import check_history
from conecal.cli.report import add_history_options, calibrate_command, check_report_name, record_calibration, report_writer

__all__ = ["register", "cmd_calibrate", "cmd_detect", "parse_fix", "measurements_or_scan"]

CALIBRATE_DESCRIPTION = """\
Calibrate from a conecal/measurements@1 file, a scan of a phantom, or a scan of an
ordinary object (a manifest whose phantom is {"kind": "none"}: the detector's position,
rotation and tilt from the projections' own consistency, the distances held; start from the
manifest's nominal or --start GEOM; --fix holds more).

By default (--method auto) the paper's analytic solution is refined by least squares
over every marker of every view, with outlier markers found and left out, and every
parameter gets a standard deviation. The analytic start follows from the phantom and
views: two-view (octahedron, views 180 deg apart), per-view poses (octahedron or point
set at any angles), beta-zero (point phantom, section 5; beta held at 0).
--method two-view|single-view|beta-zero gives the paper's formulas alone;
--method per-view refines the pose of each view on its own (section 8)."""


def _is_scan(p: Path) -> bool:
    if p.is_dir() and (p / "scan.json").is_file():
        return True
    if p.is_file() and p.suffix == ".json":
        try:
            return read_json(p).get("format") == SCAN_FORMAT
        except ConecalError:
            return False
    return False


def measurements_or_scan(path, progress: bool = True, allow_outside: bool = False, refine_options=None,
                         negate_scan: bool = False):
    """A measurements file, or a scan manifest (or its folder) whose markers are detected first.

    ``refine_options`` (``fixed``, ``fixed_values``) also hold for the detection's first calibration;
    ``negate_scan`` detects a scan with its stage angles negated (the other rotation sense).
    """
    p = Path(path)
    if _is_scan(p):
        opts = {k: v for k, v in (refine_options or {}).items() if k in ("fixed", "fixed_values")}
        scan = load_scan(p, allow_outside=allow_outside)
        res = detect_scan(negated_scan(scan) if negate_scan else scan, progress=progress, refine_options=opts or None)
        for w in res.warnings:  # shown after a success only (conecal.cli.main): a failure is one line
            warnings.warn(w, RuntimeWarning, stacklevel=1)
        return res.measurements
    return load_measurements(p)


def parse_fix(text: str) -> tuple[tuple[str, ...], dict]:
    """``--fix NAME[=VALUE][,NAME[=VALUE]...]`` in the geometry file's units -> (fixed, fixed_values).

    Examples
    --------
    >>> from conecal.cli.calibrate import parse_fix
    >>> parse_fix("beta_deg=0,gamma_rad")
    (('beta_rad', 'gamma_rad'), {'beta_rad': 0.0})
    """
    fixed, values = [], {}
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        name, eq, val = item.partition("=")
        value = None
        if eq:
            try:
                value = read_number(val, f"--fix {name.strip()}")
            except ConecalError:
                raise ConecalError(f"--fix {name.strip()}={val}: the value must be a number in the name's units") from None
        fit_name, fit_value = fix_parameter(name.strip(), value)
        fixed.append(fit_name)
        if fit_value is not None:
            values[fit_name] = fit_value
    return tuple(fixed), values


def _refine_options(args) -> dict:
    opts = {}
    if args.fix:
        opts["fixed"], values = parse_fix(args.fix)
        if values:
            opts["fixed_values"] = values
    if args.no_robust:
        opts["robust"] = False
    if args.bundle:
        opts["bundle"] = True
        if args.known_distance:
            opts["known_distance"] = args.known_distance
    elif args.known_distance:
        raise ConecalError("--known-distance applies to the bundle adjustment: add --bundle")
    if opts and args.method not in ("auto", "refine"):
        raise ConecalError("--fix, --no-robust and --bundle apply to the refinement; drop --method or use --method refine")
    return opts


def _check_known_distance(opts: dict, m) -> None:
    kd = opts.get("known_distance")
    if kd:
        unknown = [lab for lab in kd[:2] if lab not in m.phantom.labels]
        if unknown:
            raise ConecalError(f"--known-distance: unknown label(s) {unknown} for this {m.phantom.kind} phantom; "
                               f"labels are {', '.join(m.phantom.labels)}")


def _refuse_bad_fit(args, m, r, opts) -> None:
    problem = diagnose_bad_fit(m, r, max_rms_mm=args.max_rms_mm, method=args.method, **opts)
    if problem and not args.force:
        raise InconsistentDataError(problem)
    if problem:
        warn(f"{problem}; written anyway (--force)")


def _measure_and_calibrate(args, opts):
    """The measurements (detected first for a scan) and their calibration, and a warning or None.

    A scan whose vendor's rotation sense is an assumption (Bruker, NXtomo; docs/vendors.md) that fails
    in that sense (the detection stops, or the fit is far above the noise) is tried with its stage
    angles negated; when that fits, it is used and the warning says so.
    """
    def run(negate):
        m = measurements_or_scan(args.measurements, progress=not args.quiet, allow_outside=args.allow_outside,
                                 refine_options=opts, negate_scan=negate)
        if args.negate_angles:
            m = negate_angles(m)
        _check_known_distance(opts, m)
        m, duplicates = without_duplicate_views(m)  # the views of the result are those of m
        r = calibrate_best(m, args.method, **opts)
        if not isinstance(r, list):
            r.warnings[:0] = duplicates
        for w in duplicates if isinstance(r, list) else ():
            warnings.warn(w, RuntimeWarning, stacklevel=1)
        return m, r

    def fits(m, r):
        return isinstance(r, list) or diagnose_bad_fit(m, r, max_rms_mm=args.max_rms_mm, method=args.method,
                                                      **opts) is None

    p = Path(args.measurements)
    kind = sense_assumed(load_scan_header(p)["object"]) if not args.negate_angles and _is_scan(p) else None
    if kind is None:
        return (*run(False), None)
    try:
        m, r = run(False)
        if fits(m, r):
            return m, r, None
        first = None
    except ConecalError as exc:
        first = exc
    try:
        m2, r2 = run(True)
        other_fits = fits(m2, r2)
    except ConecalError:
        other_fits = False
    if not other_fits:
        if first is not None:
            raise first
        return m, r, None
    note = (f"the {kind} scan fits in the other rotation sense: the sense conecal assumes for {kind} "
            "(docs/vendors.md) did not fit, so the geometry uses the stage angles negated (as --negate-angles)")
    warnings.warn(note, RuntimeWarning, stacklevel=1)  # shown after a success only (conecal.cli.main)
    return m2, r2, note


def _per_view_dict(r) -> dict:
    for k, p in enumerate(r):
        print(f"view {k} ({p['angle_deg']:g} deg): D = {p['sdd_mm']:.4f} +/- {p['std']['sdd_mm']:.4f} mm, "
              f"P = ({p['principal_point_mm'][0]:.4f}, {p['principal_point_mm'][1]:.4f}) mm, RMS {p['rms_mm']:.5f} mm")
    return {"format": "conecal/poses@1", "method": "per-view refined poses", "per_view_poses": r}


def _detector_of(path):
    """The detector of a scan manifest, or None for a measurements file."""
    try:
        return load_scan_header(path)["detector"]
    except ConecalError:
        return None


def cmd_calibrate(args) -> int:
    """Run ``conecal calibrate``."""
    refuse_overwrite([args.output, args.report], [args.measurements])
    if args.report:
        check_report_name(args.report, "--report")
    if bool(args.history) != bool(args.scanner):
        raise ConecalError("--history DB and --scanner NAME go together: the history is kept per scanner")
    if args.history:
        check_history(args.history)  # before the calibration runs: a history it cannot record in stops it here
    if is_object_scan(args.measurements):  # an ordinary object: the projections' own consistency
        fixed, values = parse_fix(args.fix) if args.fix else ((), {})
        free = tuple(n for n, v in (fix_parameter(x.strip()) for x in (args.free or "").split(",") if x.strip()))
        return cmd_calibrate_object(args, fix=fixed, fix_values=values, free=free)
    if args.start or args.free:
        raise ConecalError("--start and --free apply to object scans (a manifest whose phantom is {\"kind\": \"none\"})")
    opts = _refine_options(args)
    m, r, sense_note = _measure_and_calibrate(args, opts)
    per_view = isinstance(r, list)
    if per_view and (args.report or args.history):
        raise ConecalError("--report and --history need a calibrated geometry; the per-view method has none")
    if per_view:
        d = _per_view_dict(r)
    else:
        d = r.to_dict()
        if sense_note:
            d["warnings"] = list(d.get("warnings") or []) + [sense_note]
        print(format_summary(r))
        _refuse_bad_fit(args, m, r, opts)
    d["source_measurements"] = str(args.measurements)
    with OutputSet() as outs:
        if args.output:
            text = to_json_text(d)
            outs.add(args.output, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
        if args.report:
            det = _detector_of(args.measurements)
            outs.add(args.report, report_writer(args.report, d, result=r, measurements=m, scan=args.measurements,
                                                detector=det, command=calibrate_command(args),
                                                inputs=[args.measurements], history=args.history, scanner=args.scanner))
        if args.history:  # the last step before the outputs are put in place: a failure leaves none of them
            record_calibration(args, d, inputs=[args.measurements], command=calibrate_command(args),
                               detector=_detector_of(args.measurements))
    for f in (args.output, args.report):
        if f:
            print(f"wrote {f}")
    return 0


def _known_distance(text: str):
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("--known-distance needs LABEL_A,LABEL_B,DISTANCE_MM, e.g. +t,-t,80")
    try:
        d = read_number(parts[2], "--known-distance")
    except ConecalError:
        raise argparse.ArgumentTypeError(f"--known-distance: {parts[2]!r} is not a distance in mm") from None
    if not (np.isfinite(d) and d > 0):
        raise argparse.ArgumentTypeError(f"--known-distance: the distance must be positive and finite, got {parts[2]!r}")
    return parts[0].strip(), parts[1].strip(), d


def _add_calibrate(sub) -> None:
    s = sub.add_parser("calibrate", help="determine the geometry from a measurements file or a scan",
                       formatter_class=argparse.RawDescriptionHelpFormatter, description=CALIBRATE_DESCRIPTION)
    s.add_argument("measurements", help="conecal/measurements@1 file, or a conecal/scan@1 manifest (or its folder): "
                   "the markers are then detected in the images first")
    s.add_argument("-o", "--output", help="geometry file to write (conecal/geometry@1)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--report", metavar="FILE", help="also write a report: .html (one self-contained file to share), "
                   ".pdf, or .png (one page: residuals on the detector and per view, parameters with their uncertainty)")
    add_history_options(s)
    s.add_argument("--method", default="auto", choices=("auto", "refine", "two-view", "single-view", "beta-zero", "per-view"))
    s.add_argument("--fix", metavar="NAME[=VALUE],...", help="parameters held fixed, at VALUE in the geometry file's "
                   "units or at their analytic value, e.g. beta_deg=0 or beta_deg=0,gamma_deg=0.5 (names: beta_deg "
                   "gamma_deg Fx_mm Fy_mm D_mm Pu_mm Pv_mm x0_mm y0_mm z0_mm; beta_rad, gamma_rad also accepted)")
    s.add_argument("--no-robust", action="store_true", help="plain least squares, no outlier rejection")
    s.add_argument("--bundle", action="store_true", help="also fit the phantom's own point coordinates (bundle adjustment)")
    s.add_argument("--known-distance", metavar="A,B,MM", type=_known_distance,
                   help="with --bundle: the distance that fixes the scale (default: the nominal distance of the "
                   "phantom's first two points)")
    s.add_argument("--negate-angles", action="store_true", help="negate every stage angle first (for scanners whose "
                   "stage turns the other way than conecal's right-handed convention)")
    s.add_argument("--force", action="store_true", help="write the geometry even when the fit failed (residuals far "
                   "above the marker noise)")
    s.add_argument("--max-rms-mm", type=positive_float("--max-rms-mm"), help="the RMS reprojection error above which "
                   "the fit counts as failed (default: 10 times the markers' precision, at least 0.1 mm; 0.5 mm when "
                   "the markers carry no precision)")
    s.add_argument("--allow-outside", action="store_true", help="with a scan: let the manifest name images outside "
                   "its folder")
    s.add_argument("--start", metavar="GEOM", help="object scans: the starting geometry (a conecal/geometry@1 file, "
                   "e.g. last week's phantom calibration); default: the manifest's nominal")
    s.add_argument("--free", metavar="NAME,...", help="object scans: also fit beta_deg and/or Pv_mm (held by default: an "
                   "object's projections give them only through the cone-beam parallax; see docs/object-scans.md)")
    s.set_defaults(func=cmd_calibrate)


def _print_detection(output, m) -> None:
    n = sum(len(v.markers) for v in m.views)
    flagged = [(k, lab, q["flags"]) for k, v in enumerate(m.views) for lab, q in v.extra.get("quality", {}).items()
               if q.get("flags")]
    stds = [q["std_px"] for v in m.views for q in v.extra.get("quality", {}).values() if q.get("std_px")
            and q["std_px"][0] is not None]
    print(f"wrote {output}: {n} markers in {len(m.views)} views")
    if stds:
        s = np.array(stds, dtype=float)
        print(f"  localisation precision (model fit): median {np.median(s[:, 0]):.3f} px (rows), "
              f"{np.median(s[:, 1]):.3f} px (columns)")
    for k, lab, fl in flagged[:20]:
        print(f"  view {k} {lab}: {'; '.join(fl)}")


def cmd_detect(args) -> int:
    """Run ``conecal detect``."""
    refuse_overwrite([args.output], [args.scan])
    res = detect_scan(load_scan(args.scan, allow_outside=args.allow_outside), progress=not args.quiet,
                      passes=1 if args.localiser == "baseline" else None)
    text = to_json_text(res.measurements.to_dict())
    for w in res.warnings:  # shown after a success only (conecal.cli.main)
        warnings.warn(w, RuntimeWarning, stacklevel=1)
    with OutputSet() as outs:
        outs.add(args.output, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    _print_detection(args.output, res.measurements)
    return 0


def _add_detect(sub) -> None:
    s = sub.add_parser("detect", help="find, localise and label the markers of a scan: a measurements file",
                       description="Detect the markers in a conecal/scan@1 scan: geometry-free localisers (centroids, the "
                                   "paper's cone line fit) and a first calibration, then the model fit of every shadow. "
                                   "Writes conecal/measurements@1 with per-marker precision and quality flags.")
    s.add_argument("scan", help="scan manifest or its folder")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--localiser", choices=("model", "baseline"), default="model",
                   help="model (default): two passes with the model fit; baseline: centroids / line fits only")
    s.add_argument("--quiet", action="store_true")
    s.add_argument("--allow-outside", action="store_true", help="let the manifest name images outside its folder")
    s.set_defaults(func=cmd_detect)


def register(sub) -> None:
    """Add ``calibrate`` and ``detect`` to the subparsers."""
    _add_calibrate(sub)
    _add_detect(sub)
