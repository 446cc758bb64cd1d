"""The shared report as a one-page PNG or a PDF of several pages (the HTML is :mod:`conecal.report.html`).

Both draw from :func:`conecal.report.data.report_data` with the figures of
:mod:`conecal.report.figures`; the text pages hold the summary of :func:`summary_lines`.
"""

from __future__ import annotations

import datetime as _dt
import shlex
import textwrap

from conecal import __version__
from conecal.io.safe import write_atomic
from conecal.report import figures as F
from conecal.report.data import verdict_sentence
from conecal.report.history import hash_inputs
from conecal.report.precision import DEGENERATE_R

__all__ = ["summary_lines", "write_png", "write_pdf"]


def summary_lines(d: dict, command=None) -> list[str]:
    """The report's summary as lines of text: the verdict, the parameters, the near-degenerate pairs.

    Examples
    --------
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> from conecal.report.data import report_data
    >>> summary_lines(report_data(geometry_to_dict(section7_geometry())))[3].split()
    ['parameter', 'value', 'std']
    """
    _, sentence = verdict_sentence(d)
    lines = textwrap.wrap(sentence, 70) + [""]
    lines.append(f"{'parameter':>10s} {'value':>12s} {'std':>9s}"
                 + "".join(f" {('- ' + r['name'])[:11]:>11s} {'px':>6s}" for r in d["references"]))
    for r in d["parameters"]:
        s = f"{r['parameter']:>10s} {r['value']:12.5f} {(format(r['std'], '9.2g') if r['std'] is not None else ''):>9s}"
        for x in r["refs"]:
            s += (f" {(format(x['difference'], '+11.5f') if x['difference'] is not None else ''):>11s}"
                  f" {(format(x['effect_px'], '6.3f') if x['effect_px'] is not None else ''):>6s}")
        lines.append(s)
    c = d["correlation"]
    if c and c["pairs"]:
        lines += ["", f"near-degenerate pairs (|r| > {DEGENERATE_R:g}):"]
        lines += [f"  {a} ~ {b}: r = {v:+.4f}" for a, b, v in c["pairs"][:6]]
    if d["outliers"]:
        lines += ["", f"outliers left out: {len(d['outliers'])}"]
    if command:
        lines += ["", "command: " + (shlex.join(map(str, command)) if isinstance(command, (list, tuple)) else command)]
    return lines


def write_png(path, d: dict, command=None) -> None:
    """One page: the residual arrows, the residual per view, the correlation and the summary."""
    plt = F.pyplot()
    fig = plt.figure(figsize=(17, 10), layout="constrained")
    gs = fig.add_gridspec(2, 3, width_ratios=[1.3, 1.0, 1.0])
    r = d["residuals"]
    ax = fig.add_subplot(gs[:, 0])
    if len(r["vectors"]):
        F.draw_residual_arrows(ax, r["positions"], r["vectors"], r["angles"],
                               r["outlier_positions"] if r["positions"] is not None else None, detector=d["detector"],
                               principal_point=F.drawn_principal_point(d), unit=d["unit"])
    else:
        ax.axis("off")
    ax = fig.add_subplot(gs[0, 1])
    if d["per_view"]["rms"]:
        F.draw_per_view(ax, d["per_view"]["angles"], d["per_view"]["rms"], d["per_view"]["outlier_angles"]
                        if d["per_view"]["angles"] else (), unit=d["unit"])
    else:
        ax.axis("off")
    ax = fig.add_subplot(gs[1, 1])
    if d["correlation"] is not None:
        F.draw_correlation(ax, d["correlation"]["matrix"], d["correlation"]["names"], DEGENERATE_R)
    else:
        ax.axis("off")
    ax = fig.add_subplot(gs[:, 2])
    ax.axis("off")
    ax.text(0, 1, "\n".join(summary_lines(d, command)), va="top", family="monospace", fontsize=8)
    fig.suptitle(f"conecal calibration report: {d['verdict']['status']}")
    F.save_figure(fig, path)


def write_pdf(path, d: dict, command=None, inputs=()) -> None:
    """Pages: the summary, the adjustment guide, every figure, the provenance (written atomically)."""
    from matplotlib.backends.backend_pdf import PdfPages

    plt = F.pyplot()
    figs = F.section_figures(d)

    def text_page(lines, title):
        fig = plt.figure(figsize=(8.27, 11.69))
        fig.text(0.06, 0.96, title, fontsize=13, va="top")
        fig.text(0.06, 0.93, "\n".join(lines), va="top", family="monospace", fontsize=7)
        return fig

    def writer(tmp):
        with PdfPages(tmp) as pdf:
            pages = [text_page(summary_lines(d, command), "conecal calibration report")]
            if d["adjustment"] is not None:
                lines = []
                for ln in d["adjustment"]["text"].splitlines():
                    lines += textwrap.wrap(ln, 110, subsequent_indent="     ") or [""]
                pages.append(text_page(lines, "adjustment guide"))
            pages += [figs[k] for k in ("residuals", "per-view", "correlation", "tracks", "history") if k in figs]
            prov = [f"conecal {__version__}", f"written {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}",
                    ""] + [f"{i.get('path')}  sha256 {i.get('sha256')}" for i in hash_inputs(inputs)]
            pages.append(text_page(prov, "provenance"))
            for f in pages:
                pdf.savefig(f)
                plt.close(f)

    write_atomic(path, writer)
