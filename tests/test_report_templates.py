"""The reports' HTML comes from the Jinja2 templates: every section rendered, values named by model/parameters.py, text escaped."""

from __future__ import annotations

import fnmatch
import html.parser
import tomllib
import types
from pathlib import Path

import numpy as np
import pytest

import conecal.report
from conecal.io.formats import geometry_to_dict
from conecal.model.detector import DetectorGrid
from conecal.model.parameters import ENTRY_NAMES, PARAMETERS, STD_KEYS, output_names, symbol
from conecal.model.section7 import section7_geometry
from conecal.report.data import report_data
from conecal.report.html import HISTORY_COLUMNS, SECTIONS, render_html, template_environment
from conecal.report.object_scan import object_report_html

TEMPLATES = Path(conecal.report.__file__).parent / "templates"
ROOT = Path(__file__).resolve().parents[1]


class _Tables(html.parser.HTMLParser):
    """Sections (id, h2 title) in order, and each section's tables as rows of cell texts."""

    def __init__(self):
        super().__init__()
        self.sections, self.tables, self._sec, self._cell, self._in_h2 = [], {}, None, None, False

    def handle_starttag(self, tag, attrs):
        if tag == "section":
            self._sec = dict(attrs)["id"]
            self.sections.append([self._sec, ""])
        elif tag == "h2":
            self._in_h2 = True
        elif tag == "table":
            self.tables.setdefault(self._sec, []).append([])
        elif tag == "tr":
            self.tables[self._sec][-1].append([])
        elif tag in ("td", "th"):
            self._cell = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[self._sec][-1][-1].append(self._cell)
            self._cell = None
        elif tag == "h2":
            self._in_h2 = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data
        if self._in_h2:
            self.sections[-1][1] += data


def _parsed(text):
    p = _Tables()
    p.feed(text)
    p.close()
    return p


def _geometry_dict():
    """Section 7's geometry with a phantom centre, a std block (D held), residuals and a covariance."""
    g = section7_geometry()
    gd = geometry_to_dict(g)
    gd["phantom_center_mm"] = [1.0, -2.0, 3.0]
    std = {"beta_deg": 0.01, "gamma_deg": 0.002, "source_mm": [0.03, 0.02, 0.0], "detector_ref_mm": [0.02, 0.01, 0.01],
           "sdd_mm": None, "principal_point_mm": [0.04, 0.03], "phantom_center_mm": [0.01, 0.01, 0.02]}
    gd.update(std=std, fixed_parameters=["D_mm"], method="refined least squares",
              per_marker_residuals_mm=[{"a": [0.01, -0.02], "b": [0.0, 0.01]}, {"a": [-0.01, 0.0]}],
              warnings=["<script>alert(1)</script> & \x1b[31m"])
    names = output_names()
    C = np.diag([(0.01 * (k + 1)) ** 2 for k in range(len(names))])
    C[2, 3] = C[3, 2] = 0.999 * np.sqrt(C[2, 2] * C[3, 3])  # Fx and Fy: a near-degenerate pair
    gd.update(covariance=C.tolist(), covariance_order=names)
    return g, gd


def test_every_template_is_package_data():
    """Each template file is matched by pyproject's package-data globs (so the wheel holds it)."""
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["conecal.report"]
    files = [p.relative_to(TEMPLATES.parent).as_posix() for p in TEMPLATES.rglob("*") if p.is_file()]
    assert len(files) >= len(SECTIONS) + 4
    assert all(any(fnmatch.fnmatch(f, g) and f.count("/") == g.count("/") for g in globs) for f in files), files
    assert sorted(p.stem.removesuffix(".html") for p in (TEMPLATES / "report").glob("*.html.j2")) == sorted(SECTIONS)


@pytest.fixture(scope="module")
def rendered():
    """The geometry, its dict and the report's HTML (with its figures) on a 1536^2 detector."""
    g, gd = _geometry_dict()
    return g, gd, render_html(report_data(gd, detector=DetectorGrid.centred((1536, 1536), 0.1)), command=["c", "<x>"])


def test_report_template_renders_every_section_in_order(rendered):
    text = rendered[2]
    p = _parsed(text)
    assert [sid for sid, _ in p.sections] == list(SECTIONS)
    assert all(title.strip() for _, title in p.sections)
    assert text.count("<section ") == len(SECTIONS) and text.rstrip().endswith("</html>")
    assert text.count('src="data:image/png;base64,') == 3  # residuals, per view, correlation: the sections with data


def test_report_values_and_names_come_from_parameters_py(rendered):
    g, gd, text = rendered
    p = _parsed(text)
    head, *rows = p.tables["parameters"][0]
    assert head[:3] == ["parameter", "value", "std"]
    assert [r[0] for r in rows] == list(PARAMETERS)  # every reported parameter, in the vocabulary's order
    values = dict(g.parameters(), x0_mm=1.0, y0_mm=-2.0, z0_mm=3.0)
    for name, value, std, _ in rows:
        assert value == f"{values[name]:.5f}", name
        key, i = STD_KEYS[name]
        s = gd["std"][key] if i is None else gd["std"][key][i]
        assert std == ("held" if name == "D_mm" else f"{s:.2g}"), name
    # the correlation pair is named by the vocabulary's names of the covariance entries
    pairs = p.tables["correlation"][0][1:]
    assert [r[:2] for r in pairs] == [[ENTRY_NAMES["source_mm[0]"], ENTRY_NAMES["source_mm[1]"]]]


def test_history_header_from_the_vocabulary(tmp_path):
    from conecal.report import history as H

    g, gd = _geometry_dict()
    db = tmp_path / "h.sqlite"
    H.record(db, "ct", gd, time_utc="2024-01-01T10:00:00+00:00")
    p = _parsed(render_html(report_data(gd, history=db), figures={}))
    head, row = p.tables["history"][0]
    assert head[3:3 + len(HISTORY_COLUMNS)] == [symbol(n) for n, _ in HISTORY_COLUMNS] == ["beta", "gamma", "D", "Pu", "Pv"]
    assert row[3:3 + len(HISTORY_COLUMNS)] == [format(g.parameters()[n], f) for n, f in HISTORY_COLUMNS]


def test_user_text_is_escaped_in_both_reports():
    g, gd = _geometry_dict()
    text = render_html(report_data(gd), command="conecal report '<b>'", figures={})
    assert "<script>" not in text and "&lt;script&gt;alert(1)&lt;/script&gt; &amp; \\x1b[31m" in text
    assert "\x1b" not in text and "&lt;b&gt;" in text
    res = types.SimpleNamespace(start=g, geometry=g, std={"beta_deg": 0.01}, fixed=("D_mm",), n_views=3,
                                consistency=[{"downsample": 2, "rms_start": 0.2, "rms_end": 0.1, "iterations": 4}],
                                warnings=["<img src=x onerror=alert(1)>"])
    obj = object_report_html(res, "AAAA", command="<cmd>")
    assert "<img src=x" not in obj and "&lt;img src=x onerror=alert(1)&gt;" in obj and "&lt;cmd&gt;" in obj
    rows = _parsed(obj.replace("<h2>Parameters</h2>", '<section id="p">')).tables["p"][0]
    assert [r[0] for r in rows[1:3]] == ["beta_deg", "D_mm"] and rows[2][-1] == "held" and rows[1][-1] == "fitted"
    assert template_environment().autoescape is True
