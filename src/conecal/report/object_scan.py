"""The report of an object-scan calibration: what was found, what was held, and the reconstruction before and after.

Instead of marker residuals, an object scan's report shows the consistency of the projections
(the RMS of the data minus their reprojection, before and after) and the scan reconstructed
with the start and with the result side by side: a central axial slice and a vertical slice
through the axis.
"""

from __future__ import annotations

import base64
import datetime as _dt
import io
from pathlib import Path

import numpy as np

from conecal import __version__
from conecal.calibration.object_scan import preview_slices
from conecal.model.parameters import reported_name
from conecal.report.figures import pyplot
from conecal.report.html import template_environment

__all__ = ["object_report_figure", "object_report_html", "object_report_writer"]


def object_report_figure(res, images, angles_deg, det, downsample_by: int = 2):
    """A matplotlib figure: slices with the start and with the result, and the consistency per level."""
    plt = pyplot()
    before = preview_slices(images, angles_deg, det, res.start, downsample_by)
    after = preview_slices(images, angles_deg, det, res.geometry, downsample_by)
    lo, hi = np.percentile(after["axial"], [1, 99.5])
    fig, ax = plt.subplots(2, 2, figsize=(9, 8.4), layout="constrained")
    for j, (name, s) in enumerate((("start", before), ("calibrated", after))):
        ax[0, j].imshow(s["axial"], cmap="gray", vmin=lo, vmax=hi, origin="lower")
        ax[0, j].set_title(f"{name}: axial slice (central plane)")
        ax[1, j].imshow(s["vertical"], cmap="gray", vmin=lo, vmax=hi, origin="lower", aspect="auto")
        ax[1, j].set_title(f"{name}: vertical slice through the axis")
        for a in ax[:, j]:
            a.set_xticks([])
            a.set_yticks([])
    c = res.consistency[-1]
    fig.suptitle(f"object scan, {res.n_views} views: data minus reprojection RMS {c['rms_start']:.4g} -> "
                 f"{c['rms_end']:.4g} (1/{c['downsample']} resolution)")
    return fig


def _png_b64(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def object_report_html(res, figure_b64: str, *, command: str | None = None) -> str:
    """One self-contained HTML page (the figure embedded), from the template ``object_scan.html.j2``.

    Parameters
    ----------
    res : ObjectScanResult
        Its ``start`` and ``geometry``, ``std`` (by reported name), ``fixed`` (fit names),
        ``consistency`` per level, ``warnings`` and ``n_views``.
    figure_b64 : str
        The figure of :func:`object_report_figure` as base64 PNG.
    command : str, optional
        The command line, for the provenance.
    """
    start, end = res.start.parameters(), res.geometry.parameters()
    rows = [{"name": name, "start": start[name], "result": end[name], "std": sd, "held": False}
            for name, sd in res.std.items()]
    rows += [{"name": reported_name(n), "start": start[reported_name(n)], "result": end[reported_name(n)], "std": None,
              "held": True} for n in res.fixed]
    return template_environment().get_template("object_scan.html.j2").render(
        title="conecal object-scan calibration", n_views=res.n_views, rows=rows, consistency=res.consistency,
        warnings=res.warnings, figure=figure_b64, version=__version__, command=command,
        written=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"))


def object_report_writer(path, res, scan, angles_deg, images, *, command: str | None = None):
    """A writer for :class:`~conecal.io.safe.OutputSet`: ``.html`` (self-contained), ``.png`` or ``.pdf``.

    ``images`` are the line integrals the calibration used (``ScanCalibration.extra["line_integrals"]``).
    """
    kind = Path(path).suffix.lower()

    def write(tmp):
        fig = object_report_figure(res, images, angles_deg, scan.detector)
        if kind in (".png", ".pdf"):
            fig.savefig(tmp, format=kind[1:], dpi=110)
        else:
            Path(tmp).write_text(object_report_html(res, _png_b64(fig), command=command), encoding="utf-8")
        pyplot().close(fig)

    return write
