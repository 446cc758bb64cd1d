"""``conecal report`` and ``conecal history``: a report to share, and the scanner's calibration history.

Also the pieces ``conecal calibrate --report FILE --history DB --scanner NAME`` uses:
:func:`add_history_options`, :func:`check_report_name`, :func:`report_writer`,
:func:`calibrate_command` and :func:`record_calibration`.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from conecal.cli.common import (
    add_detector_options,
    detector_from_args,
    positive_float,
    refuse_overwrite,
)
from conecal.cli.figures import check_figure_name
from conecal.errors import ConecalError
from conecal.io.jsonfile import read_json
from conecal.io.scan import SCAN_FORMAT, Scan
from conecal.report.figures import calibration_report, history_figure
from conecal.report.history import (
    drift_flags,
    format_history,
    list_calibrations,
    record,
)
from conecal.report.html import write_report

__all__ = ["register", "cmd_report", "cmd_history", "add_history_options", "check_report_name", "report_writer",
           "calibrate_command", "record_calibration", "REPORT_SUFFIXES"]

#: The report's kinds, by the output's extension.
REPORT_SUFFIXES = (".html", ".htm", ".png", ".pdf")

REPORT_DESCRIPTION = """\
Write a calibration report to share: ONE self-contained HTML file (figures embedded, no
script, no external reference; opens in any browser, offline), or a one-page PNG, or a PDF
(the extension picks it). It holds the verdict (RMS and worst reprojection error in pixels
against the named thresholds: RMS < 0.1 px, worst < 0.5 px, geometry uncertainty at the
detector edge < 0.25 px), the parameters with std, 95 % intervals and the differences from the
nominal (the geometry's or the scan's "nominal") and from --compare, in their units and in
pixels at the detector edge, the residuals on the detector and per view, the outliers, the
localisation precision, the correlation matrix with the near-degenerate pairs, the adjustment
guide, the marker tracks over the scan (--scan), the history (--history) and the provenance
(version, command, inputs with their SHA-256, date). Pixels need the detector: --scan, or
--shape and --pixel-pitch-mm."""

HISTORY_DESCRIPTION = """\
List the calibrations recorded by `conecal calibrate ... --history DB --scanner NAME`, flag
the changes between consecutive calibrations of a scanner that move points at the detector
edge by more than --tolerance-px, and (--plot) draw every parameter over time with its error
bars. The detector comes from the records (calibrations made from a scan store it), else from
--scan or --shape/--pixel-pitch-mm; without one the changes cannot be given in pixels."""


def check_report_name(path, option: str = "-o") -> None:
    """Refuse a report name whose extension is not one of :data:`REPORT_SUFFIXES`.

    Examples
    --------
    >>> check_report_name("report.html")
    >>> check_report_name("report.docx")
    Traceback (most recent call last):
    ...
    conecal.errors.ConecalError: -o report.docx: a report is .html, .htm, .png or .pdf; .docx is not supported
    """
    suffix = Path(path).suffix.lower()
    if suffix not in REPORT_SUFFIXES:
        raise ConecalError(f"{option} {path}: a report is .html, .htm, .png or .pdf; {suffix or 'no extension'} is not "
                           "supported")


def add_history_options(s) -> None:
    """``--history DB`` and ``--scanner NAME`` (for ``conecal calibrate`` and ``conecal report``)."""
    h = s.add_argument_group("calibration history")
    h.add_argument("--history", metavar="DB", help="an SQLite calibration history (created when missing)")
    h.add_argument("--scanner", metavar="NAME", help="the scanner's name in the history")


def _command(args, name: str, positional=(), options=()) -> str:
    """The command line as the user typed it (else rebuilt from the parsed options), for the provenance."""
    if getattr(args, "command_line", None):
        return shlex.join(args.command_line)
    words = ["conecal", name]
    words += [str(getattr(args, p)) for p in positional]
    for opt in options:
        v = getattr(args, opt.lstrip("-").replace("-", "_"), None)
        if v is None or v is False:
            continue
        if v is True:
            words.append(opt)
        else:
            words += [opt, ",".join(format(x, "g") if isinstance(x, float) else str(x) for x in v)
                      if isinstance(v, (list, tuple)) else str(v)]
    return shlex.join(words)


def report_writer(path, geometry_dict: dict, *, result=None, measurements=None, scan=None, detector=None,
                  command=None, inputs=(), history=None, scanner=None):
    """A writer for :class:`~conecal.io.safe.OutputSet` (``writer(tmp)``) of ``calibrate --report PATH``.

    ``.png`` with the calibration ``result`` and its ``measurements``: the one-page figure of
    :func:`conecal.report.figures.calibration_report`; otherwise the shared report of
    :func:`conecal.report.html.write_report` (kind from ``path``'s extension).
    """

    check_report_name(path, "--report")
    kind = Path(path).suffix.lower()
    if scan is not None and not isinstance(scan, Scan) and not _is_scan_path(scan):
        scan = None

    def write(tmp):
        if kind == ".png" and result is not None and measurements is not None:
            import matplotlib


            with matplotlib.rc_context({"savefig.format": "png"}), open(tmp, "wb") as f:  # tmp ends in .tmp
                calibration_report(result, measurements, f, detector)
            return
        write_report(tmp, geometry_dict, measurements=measurements, scan=scan, detector=detector, command=command,
                     inputs=inputs, history=history, scanner=scanner, kind=kind)

    return write


def calibrate_command(args) -> str:
    """The ``conecal calibrate`` command line, rebuilt from its parsed options (for the provenance)."""
    return _command(args, "calibrate", ("measurements",),
                    ("--method", "--fix", "--no-robust", "--bundle", "--known-distance", "--output", "--report",
                     "--history", "--scanner"))


def _is_scan_path(p) -> bool:

    p = Path(p)
    if p.is_dir():
        return (p / "scan.json").is_file()
    try:
        return p.suffix == ".json" and read_json(p).get("format") == SCAN_FORMAT
    except ConecalError:
        return False


def record_calibration(args, geometry_dict: dict, *, inputs=(), command=None, detector=None):
    """``calibrate --history DB --scanner NAME``: record the calibration; returns the record id or None.

    Raises
    ------
    ConecalError
        ``--history`` without ``--scanner`` (or the reverse).
    """

    db, name = getattr(args, "history", None), getattr(args, "scanner", None)
    if not db and not name:
        return None
    if not db or not name:
        raise ConecalError("--history DB and --scanner NAME go together: the history is kept per scanner")
    rid = record(db, name, geometry_dict, inputs=inputs, command=command, detector=detector)
    print(f"recorded calibration {rid} of {name} in {db}")
    return rid


def cmd_report(args) -> int:
    """Run ``conecal report``."""

    check_report_name(args.output)
    inputs = [x for x in (args.geometry, args.measurements, args.scan, args.compare) if x]
    refuse_overwrite([args.output], inputs + ([args.history] if args.history else []))
    if args.scanner and not args.history:
        raise ConecalError("--scanner chooses the scanner of a history: give --history DB too")
    if args.history and not Path(args.history).is_file():
        raise ConecalError(f"{args.history}: no such history database; `conecal calibrate ... --history "
                           f"{args.history} --scanner NAME` creates it")
    det = None if args.scan else detector_from_args(args, required=False)
    command = _command(args, "report", ("geometry",),
                       ("--measurements", "--scan", "--compare", "--history", "--scanner", "--shape", "--pixel-pitch-mm",
                        "--reference-px", "--tolerance-px", "--output"))
    p = write_report(args.output, args.geometry, measurements=args.measurements, scan=args.scan, compare=args.compare,
                     detector=det, command=command, inputs=inputs, history=args.history, scanner=args.scanner,
                     tolerance_px=args.tolerance_px)
    print(f"wrote {p}")
    return 0


def cmd_history(args) -> int:
    """Run ``conecal history``."""

    if args.plot:

        check_figure_name(args.plot, "--plot")
        refuse_overwrite([args.plot], [args.db])
    det = detector_from_args(args, required=False)
    recs = list_calibrations(args.db, args.scanner)
    if args.scanner and not recs:
        raise ConecalError(f"{args.db}: no calibration of scanner {args.scanner!r} recorded")
    flags = drift_flags(recs, args.tolerance_px, det)
    print(format_history(recs, flags, args.tolerance_px))
    unknown = [f for f in flags if f["exceeds"] is None]
    drift = [f for f in flags if f["exceeds"]]
    if unknown:
        print(f"{len(unknown)} change(s) not judged: no detector stored with the records and none given "
              "(--scan, or --shape ROWS,COLS --pixel-pitch-mm P)")
    elif flags and any(f["detector_source"] == "option" for f in flags):
        print("(detector from the options for the records that store none)")
    if flags and not unknown:
        print(f"{len(drift)} change(s) beyond {args.tolerance_px:g} px at the detector edge"
              + (":" if drift else ""))
    for f in drift:
        print(f"  {f['from_time'][:19]} -> {f['to_time'][:19]} ({f['scanner']}, records {f['from_id']} -> "
              f"{f['to_id']}): {f['edge_px']:.3f} px, mostly {f['largest'][0]} ({f['largest'][1]:.3f} px alone)")
    if args.plot:
        history_figure(recs, flags, args.plot)
        print(f"wrote {args.plot}")
    return 0


def register(sub) -> None:
    """Add ``report`` and ``history`` to the subparsers."""
    s = sub.add_parser("report", help="a calibration report to share: one self-contained HTML file (or PNG, PDF)",
                       formatter_class=argparse.RawDescriptionHelpFormatter, description=REPORT_DESCRIPTION)
    s.add_argument("geometry", metavar="GEOM", help="a conecal/geometry@1 file (from conecal calibrate)")
    s.add_argument("--measurements", metavar="MEAS", help="the measurements it came from (marker positions, angles, "
                                                          "localisation precision)")
    s.add_argument("--compare", metavar="OLD", help="a previous calibration (conecal/geometry@1) to compare with")
    add_history_options(s)
    s.add_argument("--tolerance-px", type=positive_float("--tolerance-px"), default=0.25,
                   help="tolerance at the detector edge of the adjustment guide and drift flags (default 0.25)")
    add_detector_options(s)
    s.add_argument("-o", "--output", required=True, help="report.html (or .png, .pdf)")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("history", help="list a scanner's calibrations, flag the drift, plot the parameters over time",
                       formatter_class=argparse.RawDescriptionHelpFormatter, description=HISTORY_DESCRIPTION)
    s.add_argument("db", metavar="DB", help="the SQLite history (from calibrate --history)")
    s.add_argument("--scanner", metavar="NAME", help="one scanner (default: all)")
    s.add_argument("--plot", metavar="PNG", help="draw every parameter over time with its error bars")
    s.add_argument("--tolerance-px", type=positive_float("--tolerance-px"), default=0.25,
                   help="flag changes moving points at the detector edge by more than this (default 0.25)")
    add_detector_options(s)
    s.set_defaults(func=cmd_history)
