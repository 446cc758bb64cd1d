"""``conecal calibrate`` on an object scan (a manifest whose phantom is ``{"kind": "none"}``)."""

from __future__ import annotations

from pathlib import Path

from conecal.model.parameters import reported_name
from conecal.cli.common import warn
from conecal.errors import ConecalError
from conecal.io.formats import GEOMETRY_FORMAT
from conecal.io.jsonfile import read_json, to_json_text
from conecal.io.safe import OutputSet
from conecal.io.scan import SCAN_FORMAT

__all__ = ["is_object_scan", "write_object_calibration", "format_object_summary"]


def is_object_scan(path) -> bool:
    """Whether ``path`` is a scan manifest (or its folder) of an object without markers."""
    p = Path(path)
    if p.is_dir():
        p = p / "scan.json"
    if not (p.is_file() and p.suffix == ".json"):
        return False
    try:
        obj = read_json(p)
    except ConecalError:
        return False
    ph = obj.get("phantom") if isinstance(obj, dict) else None
    return obj.get("format") == SCAN_FORMAT and isinstance(ph, dict) and ph.get("kind") == "none"


def format_object_summary(res) -> str:
    """The parameters found, their std, the start, and what was held (one line each)."""
    start = res.start.parameters()
    end = res.geometry.parameters()
    lines = [f"object scan: {res.n_views} views, consistency (RMS of data minus reprojection) "
             + ", ".join(f"{c['rms_start']:.4g} -> {c['rms_end']:.4g} at 1/{c['downsample']}" for c in res.consistency)]
    for name, sd in res.std.items():
        lines.append(f"  {name:10s} {end[name]:+11.4f} +/- {sd:.4f}   (start {start[name]:+.4f})")
    for n in res.fixed:
        k = reported_name(n)
        lines.append(f"  {k:10s} {end[k]:+11.4f}   held")
    return "\n".join(lines)


def write_object_calibration(args, cal) -> int:
    """Write what :func:`conecal.calibration.scan_calibration.calibrate_scan` found for an object scan (``-o``,
    ``--report``, ``--history``)."""
    res = cal.result
    for w in res.warnings:
        warn(w)
    print(format_object_summary(res))
    d = {"format": GEOMETRY_FORMAT, **res.to_dict(), "source_measurements": str(args.measurements)}
    from conecal.cli.report import calibrate_command, record_calibration  # the report floor's writers

    with OutputSet() as outs:
        if args.output:
            text = to_json_text(d)
            outs.add(args.output, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
        if args.report:
            from conecal.report.object_scan import object_report_writer

            outs.add(args.report, object_report_writer(args.report, res, cal.scan, cal.extra["angles_deg"],
                                                        cal.extra["line_integrals"], command=calibrate_command(args)))
    for f in (args.output, args.report):
        if f:
            print(f"wrote {f}")
    if args.history:
        record_calibration(args, d, inputs=[args.measurements], command=calibrate_command(args),
                           detector=cal.scan.detector)
    return 0
