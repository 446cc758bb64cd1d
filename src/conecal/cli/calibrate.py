"""``conecal calibrate`` and ``conecal detect``: markers to geometry, images to markers."""

from __future__ import annotations

import argparse
from pathlib import Path
import warnings

import numpy as np

from conecal.calibration.from_images import detect_scan
from conecal.calibration.pipeline import METHODS, negate_angles
from conecal.calibration.refine.per_view import PerViewResult
from conecal.calibration.scan_calibration import calibrate_measurements, calibrate_scan, parse_fix
from conecal.cli.common import add_executor_options, executor_of, positive_float, refuse_overwrite, warn
from conecal.cli.object_scan import write_object_calibration
from conecal.errors import ConecalError
from conecal.io.formats import measurements_from_dict
from conecal.io.jsonfile import read_json, to_json_text
from conecal.io.safe import OutputSet
from conecal.io.text import read_number
from conecal.io.scan import SCAN_FORMAT, Scan, load_scan
from conecal.report.summary import format_summary
from conecal.report.history import check_history
from conecal.cli.report import add_history_options, calibrate_command, check_report_name, record_calibration, report_writer

__all__ = ["register", "cmd_calibrate", "cmd_detect", "parse_fix"]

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
--method per-view refines the pose of each view on its own (section 8).

A scan's images are read and fitted by every core of this machine (--workers N), or by the
workers of a Dask cluster (--scheduler ADDRESS; pip install 'conecal[dask]'), which read
the images from their paths: they must see the scan's folder."""


def _read_input(args):
    """The scan (a manifest or its folder) or the measurements file ``args.measurements``, read once."""
    p = Path(args.measurements)
    if p.is_dir() and not (p / "scan.json").is_file():
        raise ConecalError(f"{p}: a directory without scan.json; give a measurements file, a scan manifest or the "
                           "folder that holds scan.json")
    if p.is_dir():
        return load_scan(p, allow_outside=args.allow_outside)
    obj = read_json(p, "measurements file")
    if obj.get("format") == SCAN_FORMAT:
        return load_scan(p, allow_outside=args.allow_outside, manifest=obj)
    return measurements_from_dict(obj, str(p))


def _refine_kwargs(args) -> dict:
    """The refinement's options of the command line (``calibrate_scan``'s and ``calibrate_measurements``'s)."""
    opts = {}
    if args.no_robust:
        opts["robust"] = False
    if args.bundle:
        opts["bundle"] = True
    if args.known_distance:
        opts["known_distance"] = args.known_distance
    return opts


def _print_poses(r) -> None:
    for k, p in enumerate(r.poses):
        print(f"view {k} ({p['angle_deg']:g} deg): D = {p['sdd_mm']:.4f} +/- {p['std']['sdd_mm']:.4f} mm, "
              f"P = ({p['principal_point_mm'][0]:.4f}, {p['principal_point_mm'][1]:.4f}) mm, RMS {p['rms_mm']:.5f} mm")


def _calibrated(args, source):
    """(measurements, result, file dict, problem, scan) of a scan or a measurements file; for an object scan its
    :class:`ScanCalibration`, which :func:`write_object_calibration` writes."""
    if isinstance(source, Scan):
        with executor_of(args) as executor:
            cal = calibrate_scan(source, fix=args.fix, start=args.start, free=args.free or (), held_std=args.held_std,
                                 executor=executor, workers=args.workers, progress=not args.quiet, method=args.method,
                                 negate_angles=args.negate_angles, max_rms_mm=args.max_rms_mm, force=args.force,
                                 **_refine_kwargs(args))
        if cal.measurements is None:
            return cal
        said = (cal.detection.warnings if cal.detection else []) + list(cal.extra.get("file_warnings", []))
        for w in dict.fromkeys(said):  # shown after a success only (conecal.cli.main): a failure is one line
            warnings.warn(w, RuntimeWarning, stacklevel=1)
        return cal.measurements, cal.result, cal.to_dict(), cal.problem, cal.scan
    if args.start or args.free or args.held_std or args.scheduler:
        raise ConecalError("--start, --free, --held-std and --scheduler apply to scans (a conecal/scan@1 manifest or "
                           "its folder), not to a measurements file")
    meas = negate_angles(source) if args.negate_angles else source
    m, r, problem = calibrate_measurements(meas, method=args.method, fix=args.fix, max_rms_mm=args.max_rms_mm,
                                           force=args.force, **_refine_kwargs(args))
    return m, r, r.to_dict(), problem, None


def cmd_calibrate(args) -> int:
    """Run ``conecal calibrate``."""
    refuse_overwrite([args.output, args.report], [args.measurements])
    if args.report:
        check_report_name(args.report, "--report")
    if bool(args.history) != bool(args.scanner):
        raise ConecalError("--history DB and --scanner NAME go together: the history is kept per scanner")
    if args.history:
        check_history(args.history)  # before the calibration runs: a history it cannot record in stops it here
    out = _calibrated(args, _read_input(args))
    if not isinstance(out, tuple):  # an ordinary object: the projections' own consistency
        return write_object_calibration(args, out)
    m, r, d, problem, scan = out
    per_view = isinstance(r, PerViewResult)
    if per_view and (args.report or args.history):
        raise ConecalError("--report and --history need a calibrated geometry; the per-view method has none")
    if per_view:
        _print_poses(r)
    else:
        print(format_summary(r))
        if problem:
            warn(f"{problem}; written anyway (--force)")
    d["source_measurements"] = str(args.measurements)
    det = scan.detector if scan is not None else None
    with OutputSet() as outs:
        if args.output:
            text = to_json_text(d)
            outs.add(args.output, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
        if args.report:
            outs.add(args.report, report_writer(args.report, d, result=r, measurements=m, scan=scan,
                                                detector=det, command=calibrate_command(args),
                                                inputs=[args.measurements], history=args.history, scanner=args.scanner))
        if args.history:  # the last step before the outputs are put in place: a failure leaves none of them
            record_calibration(args, d, inputs=[args.measurements], command=calibrate_command(args), detector=det)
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
    s.add_argument("--method", default="auto", choices=METHODS)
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
    s.add_argument("--start", metavar="GEOM", help="scans: the starting geometry (a conecal/geometry@1 file, e.g. last "
                   "week's phantom calibration); default: the manifest's nominal. An object scan's calibration starts "
                   "there; a phantom scan's labels its markers' tracks with it")
    s.add_argument("--free", metavar="NAME,...", help="object scans: also fit beta_deg and/or Pv_mm (held by default: an "
                   "object's projections give them only through the cone-beam parallax; see docs/object-scans.md)")
    s.add_argument("--held-std", metavar="NAME=STD,...", help="object scans: how far a held beta_deg or Pv_mm may be off "
                   "(one std, deg or mm), e.g. beta_deg=0.2; the fitted parameters' std include what it moves them by "
                   "(default: the --start file's own std, else 0.5 deg and 1 mm)")
    add_executor_options(s)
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
    scan = load_scan(args.scan, allow_outside=args.allow_outside)
    with executor_of(args) as executor:
        res = detect_scan(scan, progress=not args.quiet, passes=1 if args.localiser == "baseline" else None,
                          executor=executor, workers=args.workers)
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
    add_executor_options(s)
    s.set_defaults(func=cmd_detect)


def register(sub) -> None:
    """Add ``calibrate`` and ``detect`` to the subparsers."""
    _add_calibrate(sub)
    _add_detect(sub)
