"""File formats, the command line and every class of bad input."""

import json
import math
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conecal.cli import main
from conecal.io.formats import load_geometry, load_measurements, save_geometry, save_measurements
from conecal.model.phantoms import Octahedron
from conecal.measurements import simulate_markers
from conecal.model.section7 import section7_geometry, section7_octahedron_pose


def run(argv, capsys):
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture
def meas_file(tmp_path):
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    m = simulate_markers(g, ph, ph.points_mm(c, A), [0, 180], noise_mm=0.005, rng=1)
    p = tmp_path / "meas.json"
    save_measurements(p, m)
    return p


def test_measurements_round_trip(meas_file):
    m = load_measurements(meas_file)
    d = json.loads(meas_file.read_text())
    assert d["format"] == "conecal/measurements@1"
    assert d["phantom"] == {"kind": "octahedron", "delta_mm": 40.0}
    assert set(d["views"][0]["markers"]) == {"+t", "-t", "+s", "-s", "+h", "-h"}
    assert m.to_dict() == d


def test_geometry_round_trip(tmp_path):
    g = section7_geometry()
    save_geometry(tmp_path / "g.json", g, {"note": "x"})
    h, obj = load_geometry(tmp_path / "g.json")
    assert h.isclose(g, atol_mm=1e-12)
    assert obj["sdd_mm"] == pytest.approx(g.D_mm)
    assert obj["source_mm"] == [101.0, 1.0, 0.0]


def test_calibrate_writes_geometry_file(meas_file, tmp_path, capsys):
    out = tmp_path / "geom.json"
    code, text, _ = run(["calibrate", str(meas_file), "-o", str(out)], capsys)
    assert code == 0
    assert "two-view" in text and "RMS reprojection error" in text
    d = json.loads(out.read_text())
    for key in ("beta_deg", "gamma_deg", "source_mm", "detector_ref_mm", "sdd_mm", "principal_point_mm",
                "phantom_center_mm", "rms_reprojection_mm", "per_view_rms_mm", "per_marker_residuals_mm", "spread"):
        assert key in d
    assert d["format"] == "conecal/geometry@1"
    g = section7_geometry()
    assert abs(d["sdd_mm"] - g.D_mm) < 0.2
    assert len(d["per_marker_residuals_mm"]) == 2 and len(d["per_marker_residuals_mm"][0]) == 6
    h, _ = load_geometry(out)  # what calibrate writes, project reads
    code, text, _ = run(["project", str(out), "--points", "0,0,0;1,2,3", "--angles-deg", "0:360:90"], capsys)
    assert code == 0 and len(text.strip().splitlines()) == 1 + 8


def test_calibration_report(tmp_path, capsys):
    m = tmp_path / "m.json"
    assert run(["simulate-markers", "-o", str(m), "--angles-deg", "0:360:30", "--noise-mm", "0.01", "--seed", "2"],
               capsys)[0] == 0
    code, text, _ = run(["calibrate", str(m), "--report", str(tmp_path / "r.png")], capsys)
    assert code == 0 and (tmp_path / "r.png").stat().st_size > 20_000
    d = json.loads(m.read_text())
    d["views"][3]["markers"]["+s"][0] += 2.0  # a gross outlier: found, left out, drawn apart
    m.write_text(json.dumps(d))
    code, text, _ = run(["calibrate", str(m), "--report", str(tmp_path / "r2.png")], capsys)
    assert code == 0 and "view 3 +s" in text and (tmp_path / "r2.png").exists()


def test_simulate_calibrate_with_shift(tmp_path, capsys):
    m, t, g = tmp_path / "m.json", tmp_path / "t.json", tmp_path / "g.json"
    code, _, _ = run(["simulate-markers", "-o", str(m), "--truth", str(t), "--angles-deg", "0,180,0",
                      "--shifts-mm", "0,0,12", "--shift-direction", "0.05,0,1"], capsys)
    assert code == 0
    code, text, _ = run(["calibrate", str(m), "-o", str(g)], capsys)
    assert code == 0 and "shift direction" in text
    d, truth = json.loads(g.read_text()), json.loads(t.read_text())
    np.testing.assert_allclose(d["shift_direction"], truth["shift_direction"], atol=1e-9)
    np.testing.assert_allclose(d["phantom_center_mm"], truth["phantom_center_mm"], atol=1e-9)


def test_point_phantom_cli(tmp_path, capsys):
    m = tmp_path / "p.json"
    assert run(["simulate-markers", "--phantom", "point", "--beta-deg", "0", "--angles-deg", "0:360:10", "-o", str(m)], capsys)[0] == 0
    code, text, _ = run(["calibrate", str(m)], capsys)
    assert code == 0 and "rational fit" in text


def test_point_phantom_four_views_falls_back_to_analytic(tmp_path, capsys):
    m = tmp_path / "p4.json"
    assert run(["simulate-markers", "--phantom", "point", "--beta-deg", "0", "-o", str(m)], capsys)[0] == 0
    code, text, _ = run(["calibrate", str(m), "-o", str(tmp_path / "g.json")], capsys)
    assert code == 0 and "quarter-turn" in text and "no redundancy" in text


_DEMO_ROW = re.compile(r"^\s+(\w+_(?:mm|deg))\s+(-?[\d.]+)\s+(-?[\d.]+)\s+(-?[\d.]+)(?:\s+(-?[\d.]+))?(?:\s+(-?[\d.]+))?\s*$")


def _demo_tables(text):
    """The parameter tables of ``conecal demo``: a list of {name: (true, estimate, residual, std or None)}."""
    tables, cur = [], None
    for line in text.splitlines():
        if line.strip().startswith("parameter "):
            cur = {}
            tables.append(cur)
            has_std = " std " in line
            continue
        m = _DEMO_ROW.match(line) if cur is not None else None
        if m:
            true, est, res = (float(m.group(k)) for k in (2, 3, 4))
            cur[m.group(1)] = (true, est, res, float(m.group(5)) if has_std else None)
        elif cur and not line.strip():  # a blank line after the rows ends the table
            cur = None
    return tables


def _check_demo_table(table):
    g = section7_geometry()
    truth = {"D_mm": g.D_mm, "Pu_mm": g.Pu_mm, "Pv_mm": g.Pv_mm, "beta_deg": -5.0, "gamma_deg": 4.0,
             "Fx_mm": 101.0, "Fy_mm": 1.0, "Rx_mm": -50.0, "Ry_mm": 0.0, "Rz_mm": 0.0, "x0_mm": 1.0, "y0_mm": -2.0,
             "z0_mm": 3.0}
    assert set(table) == set(truth)
    for name, (true, est, res, _) in table.items():
        assert true == pytest.approx(truth[name], abs=1e-4), name  # the printed truth is the truth
        assert res == pytest.approx(est - true, abs=2e-4), name  # the residual is estimate - truth


def test_demo_markers_only_values(capsys):
    """The fast demo: the printed truth, estimate - truth, the refined residuals within 4 of their std."""
    code, text, _ = run(["demo", "--markers-only", "--quiet"], capsys)
    assert code == 0
    tables = _demo_tables(text)
    assert len(tables) == 2  # the two-view formulas, then the refined fit with std
    for t in tables:
        _check_demo_table(t)
    assert all(std is not None and abs(res) < 4 * std for _, _, res, std in tables[1].values())


def test_demo_runs(capsys):
    """The demo on images: the line fit, the model fit and the refinement, with the values they must have."""
    code, text, _ = run(["demo", "--quiet"], capsys)
    assert code == 0
    line, model, refined = _demo_tables(text)
    for t in (line, model, refined):
        _check_demo_table(t)
    # the model fit is far better than the paper's line fit: its D within 0.02 mm, Pv within 0.05 mm
    assert abs(model["D_mm"][2]) < 0.02 and abs(model["Pv_mm"][2]) < 0.05
    assert abs(line["Pv_mm"][2]) > 3 * abs(model["Pv_mm"][2])
    assert all(abs(res) < 4 * std for _, _, res, std in refined.values())


def test_help_and_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert "conecal" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    assert "measurements" in capsys.readouterr().out


def test_installed_command():
    exe = shutil.which("conecal") or os.path.join(os.path.dirname(sys.executable), "conecal")
    r = subprocess.run([exe, "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "conecal" in r.stdout


# -- bad input: one line, non-zero exit, nothing written ----------------------------------------------
def good():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    return simulate_markers(g, ph, ph.points_mm(c, A), [0, 180]).to_dict()


def _mut(fn):
    d = good()
    fn(d)
    return json.dumps(d)


BAD = {
    "malformed": ("{not json", "not valid JSON"),
    "no format": (_mut(lambda d: d.pop("format")), "no 'format'"),
    "unknown format": (_mut(lambda d: d.update(format="other/thing@1")), "other/thing@1"),
    "version": (_mut(lambda d: d.update(format="conecal/measurements@7")), "not supported"),
    "phantom kind": (_mut(lambda d: d["phantom"].update(kind="cube")), "unknown phantom kind"),
    "delta": (_mut(lambda d: d["phantom"].update(delta_mm=-4)), "must be positive"),
    "delta zero": (_mut(lambda d: d["phantom"].update(delta_mm=0)), "must be positive"),
    "missing label": (_mut(lambda d: d["views"][0]["markers"].pop("+h")), "missing marker"),
    "unknown label": (_mut(lambda d: d["views"][0]["markers"].update(q=[1, 2])), "unknown marker label"),
    "null": (_mut(lambda d: d["views"][0]["markers"].update({"+t": [None, 1.0]})), "null coordinate"),
    "nan": ('{"format": "conecal/measurements@1", "phantom": {"kind": "octahedron", "delta_mm": 40}, '
            '"views": [{"angle_deg": 0, "markers": {"+t": [NaN, 1]}}]}', "NaN"),
    "no views": (_mut(lambda d: d.update(views=[])), "no views"),
    "one ray": (_mut(lambda d: d["views"][0]["markers"].update({"-t": d["views"][0]["markers"]["+t"]})), "one ray"),
    "not pi apart": (_mut(lambda d: d["views"][1].update(angle_deg=90.0)), "turned by 180.00 deg"),
    "bad coordinate": (_mut(lambda d: d["views"][0]["markers"].update({"+t": [1.0]})), "must be [u_mm, v_mm]"),
    "angle string": (_mut(lambda d: d["views"][0].update(angle_deg="zero")), "must be a number"),
    "top level": ("[1, 2]", "JSON object"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_measurements(tmp_path, capsys, case):
    text, msg = BAD[case]
    p = tmp_path / "bad.json"
    p.write_text(text)
    out = tmp_path / "geom.json"
    code, _, err = run(["calibrate", str(p), "-o", str(out)], capsys)
    assert code == 2
    assert err.startswith("conecal: error:") and msg in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_two_view_needs_pi_pair(tmp_path, capsys):
    p = tmp_path / "m.json"
    p.write_text(_mut(lambda d: d["views"][1].update(angle_deg=90.0)))
    code, _, err = run(["calibrate", str(p), "--method", "two-view"], capsys)
    assert code == 2 and "180 deg apart" in err


def test_missing_file_and_directory(tmp_path, capsys):
    code, _, err = run(["calibrate", str(tmp_path / "nope.json")], capsys)
    assert code == 2 and "no such" in err
    code, _, err = run(["calibrate", str(tmp_path)], capsys)
    assert code == 2 and "directory" in err


def test_bad_cli_values(tmp_path, capsys):
    o = str(tmp_path / "m.json")
    for argv, msg in (
        (["simulate-markers", "-o", o, "--delta-mm", "-1"], "positive"),
        (["simulate-markers", "-o", o, "--source-mm", "1,2,3"], "needs 2"),
        (["simulate-markers", "-o", o, "--angles-deg", "0:360:-10"], "no views"),
        (["simulate-markers", "-o", o, "--beta-deg", "100"], "90 deg"),
        (["simulate-markers", "-o", str(tmp_path / "nodir" / "m.json")], "does not exist"),
        (["simulate-markers", "-o", o, "--angles-deg", "0,180", "--shifts-mm", "1"], "one per view"),
    ):
        code, _, err = run(argv, capsys)
        assert code == 2 and msg in err, (argv, err)
    assert not os.path.exists(o)


def test_bad_geometry_file(tmp_path, capsys):
    p = tmp_path / "g.json"
    p.write_text(json.dumps({"format": "conecal/geometry@1", "beta_deg": -5, "gamma_deg": 4, "source_mm": [101, 1, 0]}))
    code, _, err = run(["project", str(p), "--points", "0,0,0"], capsys)
    assert code == 2 and "detector_ref_mm" in err
    p.write_text(json.dumps({"format": "conecal/geometry@1", "beta_deg": -5, "gamma_deg": 4, "source_mm": [101, 1, 0],
                             "detector_ref_mm": [-50, 0, 0], "sdd_mm": 99.0}))
    code, _, err = run(["project", str(p), "--points", "0,0,0"], capsys)
    assert code == 2 and "contradicts" in err


def test_refuses_to_write_nan(tmp_path):
    from conecal.errors import ConecalError
    from conecal.io.jsonfile import write_json_atomic

    with pytest.raises(ConecalError, match="non-finite"):
        write_json_atomic(tmp_path / "x.json", {"a": [1.0, math.nan]})
    assert not list(tmp_path.iterdir())


def test_python_m_conecal_and_a_closed_pipe(tmp_path):
    """``python -m conecal`` is the console script; ``conecal ... | head`` ends quietly (status 1, empty stderr)."""
    r = subprocess.run([sys.executable, "-m", "conecal", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("conecal ") and r.stderr == ""
    geo = tmp_path / "g.json"
    save_geometry(geo, section7_geometry())
    with subprocess.Popen([sys.executable, "-m", "conecal", "project", str(geo), "--points", "0,0,0", "--angles-deg",
                           "0:360:0.01"], stdout=subprocess.PIPE, stderr=subprocess.PIPE) as p:
        assert p.stdout.readline().split()[0] == b"angle_deg"
        p.stdout.close()  # the reader goes away after one line of 36000 (more than a pipe holds)
        err = p.stderr.read()
        assert p.wait(timeout=120) == 1 and err == b"", err


def test_readme_python_examples_run(tmp_path, monkeypatch, capsys):
    """Every ```python block of README.md runs, after the README's own `conecal simulate-markers` line made meas.json."""
    import re
    import shlex
    import textwrap
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    blocks = [textwrap.dedent(b) for b in re.findall(r"```python\n(.*?)```", text, re.S)]
    make = next(line.strip() for line in text.splitlines() if line.strip().startswith("conecal simulate-markers"))
    assert blocks
    monkeypatch.chdir(tmp_path)
    assert main(shlex.split(make)[1:]) == 0
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {})


def test_readme_command_lines_parse():
    """Every `conecal ...` line of the README's shell blocks names a real command with real options."""
    import re
    import shlex
    from pathlib import Path

    from conecal.cli import build_parser

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    lines = [line.split("#")[0].strip() for b in re.findall(r"```sh\n(.*?)```", text, re.S) for line in b.splitlines()]
    commands = [shlex.split(line)[1:] for line in lines if line.startswith("conecal ")]
    assert len(commands) >= 10
    for argv in commands:
        args = build_parser().parse_args(argv)
        assert args.func, argv
