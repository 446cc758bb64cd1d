"""The report of an object-scan calibration: what was found, what was held, and the reconstruction before and after.

Instead of marker residuals, an object scan's report shows the consistency of the projections
(the RMS of the data minus their reprojection, before and after) and the scan reconstructed
with the start and with the result side by side: a central axial slice and a vertical slice
through the axis.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
from pathlib import Path

import numpy as np

from conecal.model.parameters import reported_name
from conecal.calibration.object_scan import preview_slices

__all__ = ["object_report_figure", "object_report_html", "object_report_writer"]


def object_report_figure(res, images, angles_deg, det, downsample_by: int = 2):
    """A matplotlib figure: slices with the start and with the result, and the consistency per level."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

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


def _clean(text) -> str:
    """Escaped for HTML, with control characters dropped."""
    return html.escape("".join(ch for ch in str(text) if ch >= " " or ch in "\t\n"))


def object_report_html(res, figure_b64: str, *, command: str | None = None) -> str:
    """One self-contained HTML page (the figure embedded)."""
    from conecal import __version__

    start, end = res.start.parameters(), res.geometry.parameters()
    rows = []
    for name, sd in res.std.items():
        rows.append(f"<tr><td>{name}</td><td>{start[name]:+.4f}</td><td>{end[name]:+.4f}</td><td>{sd:.4f}</td>"
                    "<td>fitted</td></tr>")
    for n in res.fixed:
        k = reported_name(n)
        rows.append(f"<tr><td>{k}</td><td>{start[k]:+.4f}</td><td>{end[k]:+.4f}</td><td>-</td><td>held</td></tr>")
    levels = "".join(f"<tr><td>1/{c['downsample']}</td><td>{c['rms_start']:.5g}</td><td>{c['rms_end']:.5g}</td>"
                     f"<td>{c['iterations']}</td></tr>" for c in res.consistency)
    warn = "".join(f"<li>{_clean(w)}</li>" for w in res.warnings) or "<li>none</li>"
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>conecal object-scan calibration</title>
<style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}td,th{{padding:0.2em 0.8em;text-align:right}}
table{{border-collapse:collapse}}tr:nth-child(even){{background:#f2f2f2}}</style></head><body>
<h1>Object-scan calibration</h1>
<p>The detector's pose from the projections' own consistency (no markers): {res.n_views} views.</p>
<h2>Parameters</h2>
<table><tr><th>parameter</th><th>start</th><th>result</th><th>std</th><th></th></tr>{''.join(rows)}</table>
<h2>Consistency (data minus reprojection, RMS of line integrals)</h2>
<table><tr><th>resolution</th><th>start</th><th>end</th><th>steps</th></tr>{levels}</table>
<h2>Warnings</h2><ul>{warn}</ul>
<h2>Reconstruction with the start and with the result</h2>
<img alt="slices" style="max-width:100%" src="data:image/png;base64,{figure_b64}">
<h2>Provenance</h2><p>conecal {_clean(__version__)}, {when}<br>{_clean(command or '')}</p>
</body></html>
"""


def object_report_writer(path, res, scan, angles_deg, *, command: str | None = None, images=None):
    """A writer for :class:`~conecal.io.safe.OutputSet`: ``.html`` (self-contained), ``.png`` or ``.pdf``."""
    kind = Path(path).suffix.lower()

    def write(tmp):
        from conecal.imaging.projections import scan_line_integrals

        imgs = images if images is not None else scan_line_integrals(scan)[0]
        fig = object_report_figure(res, imgs, angles_deg, scan.detector)
        if kind in (".png", ".pdf"):
            fig.savefig(tmp, format=kind[1:], dpi=110)
        else:
            Path(tmp).write_text(object_report_html(res, _png_b64(fig), command=command), encoding="utf-8")
        import matplotlib.pyplot as plt

        plt.close(fig)

    return write
