"""A calibration report to share: one self-contained HTML file (or a PNG page, or a PDF).

:func:`write_report` gathers the report's data (:func:`conecal.report.data.report_data`, where
the verdict and its thresholds are explained) and writes it. The HTML is rendered from the
Jinja2 templates of ``conecal/report/templates/`` (``report.html.j2``, one template per section
under ``report/``); it holds every figure as an embedded PNG (``data:image/png;base64``), inline
CSS and no script, and refers to nothing outside itself: it opens in any browser, offline, as an
e-mail attachment. Every value is escaped (autoescape), and control characters (NUL, ESC, BEL,
...: HTML allows none of them) are shown as ``\\x1b``. The PNG page and the PDF are
:mod:`conecal.report.pages`.

Examples
--------
>>> import tempfile, os
>>> from conecal.io.formats import geometry_to_dict
>>> from conecal.model.section7 import section7_geometry
>>> from conecal.report.html import write_report
>>> p = write_report(os.path.join(tempfile.mkdtemp(), "r.html"), geometry_to_dict(section7_geometry()))
>>> p.read_text().startswith("<!DOCTYPE html>")
True
"""

from __future__ import annotations

import base64
import datetime as _dt
import functools
import platform
import shlex
from pathlib import Path

from jinja2 import Environment, PackageLoader, StrictUndefined
from markupsafe import Markup

from conecal import __version__
from conecal.errors import ConecalError
from conecal.io.safe import write_text_atomic
from conecal.io.text import visible_controls
from conecal.model.parameters import symbol, unit
from conecal.report.data import THRESHOLDS, format_number, report_data, verdict_sentence
from conecal.report.figures import figure_png, section_figures
from conecal.report.history import hash_inputs
from conecal.report.pages import write_pdf, write_png
from conecal.report.precision import DEGENERATE_R

__all__ = ["SECTIONS", "HISTORY_COLUMNS", "template_environment", "render_html", "write_report"]

#: The sections of the HTML report, by element id, in order (each is the template ``report/<id>.html.j2``).
SECTIONS = ("verdict", "parameters", "residuals", "per-view", "outliers", "localisation", "correlation", "adjustment",
            "tracks", "history", "provenance")

#: The parameters of the history table, with their number formats.
HISTORY_COLUMNS = (("beta_deg", ".4f"), ("gamma_deg", ".4f"), ("D_mm", ".3f"), ("Pu_mm", ".3f"), ("Pv_mm", ".3f"))


def _shown(value):
    """Every value a template prints: control characters made visible (autoescape then escapes it)."""
    return value if isinstance(value, Markup) else visible_controls(str(value))


def _num(x, spec: str = ".4g"):
    """The templates' ``num`` filter: a number formatted, or a dash for None and non-finite numbers."""
    text = format_number(x, spec, none=None)
    return Markup("&mdash;") if text is None else text


@functools.cache
def template_environment() -> Environment:
    """The Jinja2 environment of the reports' templates: autoescape on, filters ``num``, ``symbol``, ``unit``.

    Examples
    --------
    >>> env = template_environment()
    >>> env.from_string("{{ x }} {{ y|num('.2f') }} {{ z|num }}").render(x="<b>", y=1.234, z=None)
    '&lt;b&gt; 1.23 &mdash;'
    """
    env = Environment(loader=PackageLoader("conecal.report", "templates"), autoescape=True, trim_blocks=True,
                      lstrip_blocks=True, keep_trailing_newline=True, undefined=StrictUndefined, finalize=_shown)
    env.filters.update(num=_num, symbol=symbol, unit=unit)
    return env


def render_html(d: dict, *, command=None, inputs=(), figures=None, title: str | None = None) -> str:
    """The report's HTML text from :func:`conecal.report.data.report_data` (figures embedded as base64 PNG).

    Parameters
    ----------
    d : dict
        From :func:`~conecal.report.data.report_data`.
    command : str or list of str, optional
        The command line, for the provenance.
    inputs : iterable of paths
        Listed with their SHA-256 in the provenance.
    figures : dict, optional
        Matplotlib figures by section id; default :func:`conecal.report.figures.section_figures`.
    title : str, optional
        Default: ``conecal calibration report: <status>``.

    Examples
    --------
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> text = render_html(report_data(geometry_to_dict(section7_geometry())))
    >>> '<section id="verdict">' in text and "<script" not in text
    True
    """
    figs = section_figures(d) if figures is None else figures
    images = {k: base64.b64encode(figure_png(f, 90)).decode("ascii") for k, f in figs.items()}
    status, sentence = verdict_sentence(d)
    if isinstance(command, (list, tuple)):
        command = shlex.join(str(x) for x in command)
    h = d["history"]
    context = {"d": d, "status": status, "sentence": sentence, "images": images, "sections": SECTIONS,
               "thresholds": THRESHOLDS, "degenerate_r": DEGENERATE_R, "history_columns": HISTORY_COLUMNS,
               "flag_of": {f["to_id"]: f for f in h["flags"]} if h is not None else {},
               "command": command, "inputs": hash_inputs(inputs), "version": __version__,
               "python_version": platform.python_version(),
               "written": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
               "title": title or f"conecal calibration report: {status}"}
    return template_environment().get_template("report.html.j2").render(context)


def write_report(path, geometry_dict, *, measurements=None, scan=None, compare=None, detector=None, command=None,
                 inputs=(), history=None, scanner=None, tolerance_px: float = 0.25, kind: str | None = None):
    """Write a calibration report; the extension picks the kind: ``.html``, ``.png`` or ``.pdf``.

    Parameters
    ----------
    path : str or Path
        ``.html`` / ``.htm``: one self-contained HTML file (figures embedded, no script, no
        external reference); ``.png``: a one-page figure (residuals, per view, correlation,
        parameters); ``.pdf``: several pages (summary, adjustment guide, every figure, provenance).
    geometry_dict : dict or path
        A ``conecal/geometry@1`` object.
    measurements, scan, compare, detector, history, scanner, tolerance_px
        See :func:`conecal.report.data.report_data`. Paths given here are added to ``inputs``.
    command : str or list of str, optional
        The command line, for the provenance.
    kind : {".html", ".htm", ".png", ".pdf"}, optional
        Overrides the extension (to write a temporary file of another name).
    inputs : iterable of paths
        Input files listed with their SHA-256 in the provenance.

    Returns
    -------
    Path
        The file written (atomically).

    Examples
    --------
    >>> import tempfile, os
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> from conecal.model.detector import DetectorGrid
    >>> p = write_report(os.path.join(tempfile.mkdtemp(), "r.html"), geometry_to_dict(section7_geometry()),
    ...                  detector=DetectorGrid.centred((1536, 1536), 0.1))
    >>> "Adjustment guide" in p.read_text()
    True
    """
    p = Path(path)
    kind = (kind or p.suffix).lower()
    if kind not in (".html", ".htm", ".png", ".pdf"):
        raise ConecalError(f"{p}: the report's extension picks its kind: .html, .png or .pdf (not {kind or 'none'!r})")
    names = [str(x) for x in inputs or ()]
    for x in (geometry_dict, measurements, scan, compare):
        if isinstance(x, (str, Path)) and str(x) not in names:
            names.append(str(x))
    d = report_data(geometry_dict, measurements=measurements, scan=scan, compare=compare, detector=detector,
                    history=history, scanner=scanner, tolerance_px=tolerance_px)
    if kind in (".html", ".htm"):
        return write_text_atomic(p, render_html(d, command=command, inputs=names))
    if kind == ".png":
        write_png(p, d, command)
    else:
        write_pdf(p, d, command, names)
    return p
