"""The shared report (report/html.py) and the calibration history (report/history.py)."""

from __future__ import annotations

import base64
import copy
import html.parser
import json
import re
import multiprocessing as mp
import os
import signal
import sqlite3
import time

import numpy as np
import pytest

from conecal.errors import ConecalError
from conecal.io.formats import geometry_from_dict, geometry_to_dict, save_measurements
from conecal.io.images import write_tiff
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.report import history as H
from conecal.report.data import report_data
from conecal.report.html import SECTIONS, write_report
from conecal.report.precision import correlation_of

# a 96 x 96 detector of 1.6 mm pixels covers the section 7 scanner's 153.6 mm: small images, fast tests
DET = DetectorGrid.centred((96, 96), 1.6)
ANGLES = np.arange(0.0, 360.0, 30.0)


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    """A refined calibration of 12 simulated views with one outlier, its measurements and a scan."""
    from conecal.calibration.pipeline import calibrate_best
    from conecal.measurements import simulate_markers

    d = tmp_path_factory.mktemp("calib")
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    pts = ph.points_mm(c, A)
    m = simulate_markers(g, ph, pts, ANGLES, noise_mm=0.02, rng=3)
    v = m.views[4]
    v.markers["+s"] = v.markers["+s"] + np.array([0.8, -0.5])  # one outlier
    for view in m.views:  # localisation precision as conecal detect writes it
        view.extra["quality"] = {lab: {"std_px": [0.03, 0.04], "flags": []} for lab in view.markers}
    r = calibrate_best(m)
    gd = r.to_dict()
    gd["warnings"] = list(gd.get("warnings", [])) + ["<b>evil</b> & co"]
    meas_path = save_measurements(d / "meas.json", m)
    geom_path = d / "geometry.json"
    geom_path.write_text(json.dumps(gd))
    # a scan: one image per view with dark shadows at the markers
    rr, cc = np.mgrid[0:96, 0:96]
    images = []
    for k, a in enumerate(ANGLES):
        img = np.full((96, 96), 1000.0)
        for uv in m.views[k].markers.values():
            pr, pc = DET.uv_to_px(uv)
            img -= 400 * np.exp(-((rr - pr) ** 2 + (cc - pc) ** 2) / 2.0)
        images.append({"file": write_tiff(d / f"v{k:03d}.tif", img), "angle_deg": float(a)})
    nominal = geometry_to_dict(ScannerGeometry.from_deg(beta_deg=-5.0, gamma_deg=4.0, source_mm=(101.0, 1.0),
                                                        detector_ref_mm=(-50.0, 0.0, 0.0)))
    scan = {"format": "conecal/scan@1", "detector": DET.to_spec(), "phantom": {"kind": "octahedron", "delta_mm": 40.0,
            "marker": "ball"}, "images": images, "nominal": nominal}
    scan_path = d / "scan.json"
    scan_path.write_text(json.dumps(scan))
    return {"dir": d, "geometry": gd, "geometry_path": geom_path, "meas": m, "meas_path": meas_path,
            "scan_path": scan_path, "truth": g}


class _Parser(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.ids, self.imgs, self.urls, self.scripts, self.svgs = [], [], [], 0, 0
        self.section = None
        self.figures = {}

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.append(a["id"])
        if tag == "section":
            self.section = a.get("id")
        if tag == "img":
            self.imgs.append(a.get("src", ""))
            self.figures.setdefault(self.section, 0)
            self.figures[self.section] += 1
        if tag == "svg":
            self.svgs += 1
        if tag == "script":
            self.scripts += 1
        for k in ("src", "href", "data", "action", "poster"):
            if k in a:
                self.urls.append(a[k])


def _parse(text):
    p = _Parser()
    p.feed(text)
    p.close()
    return p


def _previous(gd, dgamma=0.05):
    prev = copy.deepcopy(gd)
    g = geometry_from_dict(gd)
    g2 = ScannerGeometry.from_deg(beta_deg=g.beta_deg, gamma_deg=g.gamma_deg + dgamma, source_mm=g.source[:2],
                                  detector_ref_mm=g.detector_ref)
    prev.update(geometry_to_dict(g2))
    return prev


def test_html_report_every_section_and_figure_embedded(calibration, tmp_path):
    db = tmp_path / "calib.sqlite"
    for k in range(3):
        H.record(db, "lab-ct", calibration["geometry"], time_utc=f"2024-01-0{k + 1}T10:00:00+00:00",
                 detector=DET)
    prev = tmp_path / "previous.json"
    prev.write_text(json.dumps(_previous(calibration["geometry"])))
    out = write_report(tmp_path / "report.html", calibration["geometry_path"], measurements=calibration["meas_path"],
                       scan=calibration["scan_path"], compare=prev, history=db, scanner="lab-ct",
                       command=["conecal", "report", "<script>alert(1)</script>"],
                       inputs=[calibration["geometry_path"]])
    text = out.read_text(encoding="utf-8")
    p = _parse(text)
    assert set(SECTIONS) <= set(p.ids)
    # every figure embedded, and where it belongs
    assert p.imgs and all(s.startswith("data:image/png;base64,") for s in p.imgs)
    for s in p.imgs:
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    for sec in ("residuals", "per-view", "correlation", "tracks", "history"):
        assert p.figures.get(sec) == 1, sec
    # no external reference, no script at all (escaped command line included)
    assert p.scripts == 0
    assert not any(u.lower().startswith(("http://", "https://", "//")) for u in p.urls)
    assert "http://" not in text.replace("data:image", "") and "https://" not in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    assert "&lt;b&gt;evil&lt;/b&gt; &amp; co" in text
    # content: verdict with the threshold named, localisation, outlier, comparison, provenance hash
    assert "RMS &lt; 0.1 px" in text and "worst &lt; 0.5 px" in text
    assert "median 0.035 px" in text
    assert "+s" in text and "1 marker(s) left out" in text
    assert "value - nominal" in text and "value - previous" in text
    from conecal.report.history import file_sha256

    assert file_sha256(calibration["geometry_path"]) in text
    assert file_sha256(calibration["scan_path"]) in text


def test_report_data_verdict_comparison_and_correlation(calibration):
    gd = calibration["geometry"]
    d = report_data(gd, measurements=calibration["meas"], detector=DET, compare=_previous(gd))
    assert d["unit"] == "px" and len(d["outliers"]) == 1
    assert d["verdict"]["status"] == "good", d["verdict"]
    assert {c["name"] for c in d["verdict"]["checks"]} >= {"RMS residual", "worst residual"}
    gamma = next(r for r in d["parameters"] if r["parameter"] == "gamma_deg")
    assert gamma["refs"][0]["difference"] == pytest.approx(-0.05, abs=1e-9)
    assert gamma["refs"][0]["effect_px"] > 0.05  # 0.05 deg over a 48-pixel half width
    assert d["references"][0]["total_px"] > 0.05
    # a tighter detector makes the same residuals too large
    fine = report_data(gd, measurements=calibration["meas"], detector=DetectorGrid.centred((3072, 3072), 0.05))
    assert fine["verdict"]["status"] == "not good enough"
    # without a detector: no verdict in pixels, said so
    none = report_data(gd)
    assert none["verdict"]["status"] == "unknown" and none["adjustment"] is None
    R, names, pairs = correlation_of(gd)
    assert R.shape == (len(names),) * 2 and np.allclose(np.diag(R), 1.0)
    assert "Fz_mm" not in names  # zero variance left out
    assert pairs and all(abs(r) > 0.99 for _, _, r in pairs)  # this fit has such pairs: none would pass vacuously
    given = dict(gd, correlation={"names": ["beta_deg", "gamma_deg"], "matrix": [[1.0, -0.995], [-0.995, 1.0]]})
    assert correlation_of(given)[2] == [("beta_deg", "gamma_deg", -0.995)]


def test_png_pdf_and_bad_extension(calibration, tmp_path):
    gd = geometry_to_dict(section7_geometry())
    gd["per_marker_residuals_mm"] = [{"+t": [0.001, 0.0], "-t": [0.0, -0.002]}, {"+t": [0.0005, 0.001]}]
    png = write_report(tmp_path / "r.png", gd, detector=DET)
    assert png.read_bytes()[:4] == b"\x89PNG"
    pdf = write_report(tmp_path / "r.pdf", geometry_to_dict(section7_geometry()), detector=DET,
                       inputs=[calibration["meas_path"]])
    assert pdf.read_bytes()[:5] == b"%PDF-"
    with pytest.raises(ConecalError, match="extension"):
        write_report(tmp_path / "r.docx", gd)
    assert not (tmp_path / "r.docx").exists()


# -- history ----------------------------------------------------------------------------------------


def _geometry(beta=-5.0, gamma=4.0):
    d = geometry_to_dict(ScannerGeometry.from_deg(beta_deg=beta, gamma_deg=gamma, source_mm=(101.0, 1.0),
                                                  detector_ref_mm=(-50.0, 0.0, 0.0)))
    d["rms_reprojection_mm"] = 0.004
    return d


def _writer(db, name, n, pad):
    gd = _geometry()
    if pad:
        gd["padding"] = "x" * pad
    for i in range(n):
        H.record(db, "ct", gd, command=f"{name} {i}")


def test_two_concurrent_writers_lose_nothing(tmp_path):
    db = tmp_path / "calib.sqlite"
    ctx = mp.get_context("fork")
    ps = [ctx.Process(target=_writer, args=(db, f"w{k}", 50, 0)) for k in range(2)]
    for p in ps:
        p.start()
    for p in ps:
        p.join(60)
        assert p.exitcode == 0
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    cmds = {r[0] for r in con.execute("SELECT command FROM calibrations")}
    con.close()
    assert cmds == {f"w{k} {i}" for k in range(2) for i in range(50)}
    assert len(H.list_calibrations(db)) == 100


def _wal_ends_mid_transaction(wal) -> bool:
    """True when the write-ahead log ends in frames of a transaction that never committed.

    Frames of the log's current generation carry its salts; a commit frame has the database's
    size in pages in bytes 4-8 of its header, every other frame 0 there. (Read before any
    connection opens the database again: the last one to close checkpoints and deletes the log.)
    """
    data = wal.read_bytes() if wal.exists() else b""
    if len(data) < 32:
        return False
    page = int.from_bytes(data[8:12], "big")
    salts = data[16:24]
    last_commit, n = -1, 0
    for k, off in enumerate(range(32, len(data) - 24 - page + 1, 24 + page)):
        if data[off + 8:off + 16] != salts:
            break
        n = k + 1
        if int.from_bytes(data[off + 4:off + 8], "big"):
            last_commit = k
    return n > last_commit + 1


def _writer_killed_mid_write(db, whole, pad):
    """Write ``whole`` records, then one that SIGKILLs its own process during the write.

    The kill comes from the connection's progress handler once the open transaction has spilled
    pages into the write-ahead log: the INSERT has begun writing and nothing has committed.
    """
    _writer(db, "k", whole, pad)
    wal = f"{db}-wal"
    real = H.connect

    def connect(*args, **kw):
        con = real(*args, **kw)
        start = os.path.getsize(wal) if os.path.exists(wal) else 0

        def handler():
            if con.in_transaction and os.path.exists(wal) and os.path.getsize(wal) > start:
                os.kill(os.getpid(), signal.SIGKILL)
            return 0

        con.set_progress_handler(handler, 1)
        return con

    H.connect = connect  # in this forked process only
    _writer(db, "dies", 1, pad)


def test_killed_writer_leaves_a_valid_database(tmp_path):
    db = tmp_path / "calib.sqlite"
    H.record(db, "ct", _geometry())  # the schema exists before the writer starts
    ctx = mp.get_context("fork")
    p = ctx.Process(target=_writer_killed_mid_write, args=(db, 3, 3_000_000))  # 3 MB rows spill into the log
    p.start()
    p.join(60)
    assert p.exitcode == -signal.SIGKILL
    assert _wal_ends_mid_transaction(tmp_path / "calib.sqlite-wal")  # the kill landed mid-write
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    recs = H.list_calibrations(db)
    assert [r["command"] for r in recs[1:]] == ["k 0", "k 1", "k 2"]  # the killed record is not there
    for r in recs:  # every row whole: its columns agree with its stored geometry
        g = geometry_from_dict(r["geometry"])
        assert r["beta_deg"] == pytest.approx(g.beta_deg) and r["D_mm"] == pytest.approx(g.D_mm)
        assert r["inputs"] == [] and r["time_utc"]
    H.record(db, "ct", _geometry())  # and it takes the next record
    assert len(H.list_calibrations(db)) == len(recs) + 1


def test_history_lists_and_flags_drift(tmp_path, capsys):
    db = tmp_path / "calib.sqlite"
    gammas = (4.0, 4.001, 4.3, 4.3005)
    for k, gm in enumerate(gammas):
        gd = _geometry(gamma=gm)
        gd["std"] = {"beta_deg": 0.001, "gamma_deg": 0.0005, "source_mm": [0.01, 0.01, 0.0],
                     "detector_ref_mm": [0.01, 0.01, 0.01], "sdd_mm": 0.02, "principal_point_mm": [0.01, 0.01],
                     "phantom_center_mm": [0.0, 0.0, 0.0]}
        H.record(db, "lab-ct", gd, time_utc=f"2024-03-{k + 1:02d}T09:00:00+00:00", inputs=[__file__])
    H.record(db, "other", _geometry(gamma=9.0), time_utc="2024-03-02T09:00:00+00:00")
    recs = H.list_calibrations(db, "lab-ct")
    assert [r["gamma_deg"] for r in recs] == pytest.approx(gammas)
    assert recs[0]["std"]["gamma_deg"] == 0.0005 and recs[0]["inputs"][0]["sha256"]
    # no detector anywhere: said so, nothing flagged
    f0 = H.drift_flags(recs, 0.25)
    assert [f["exceeds"] for f in f0] == [None, None, None]
    assert "no detector" in H.format_history(recs, f0)
    flags = H.drift_flags(recs, 0.25, DET)
    assert [f["exceeds"] for f in flags] == [False, True, False]
    assert flags[1]["largest"][0] == "gamma_deg" and flags[1]["detector_source"] == "option"
    text = H.format_history(recs, flags, 0.25)
    assert "DRIFT > 0.25 px (gamma_deg)" in text
    # the other scanner is not compared with lab-ct
    assert len(H.drift_flags(H.list_calibrations(db), 0.25, DET)) == 3
    # a detector stored with the record is used first
    H.record(db, "det", _geometry(), detector=DET, time_utc="2024-01-01T00:00:00+00:00")
    H.record(db, "det", _geometry(gamma=4.3), detector=DET.to_spec(), time_utc="2024-01-02T00:00:00+00:00")
    f = H.drift_flags(H.list_calibrations(db, "det"))
    assert f[0]["exceeds"] is True and f[0]["detector_source"] == "record"


def test_history_schema_version_checked(tmp_path):
    db = tmp_path / "calib.sqlite"
    H.record(db, "ct", _geometry())
    con = sqlite3.connect(db)
    assert con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0] == str(H.SCHEMA_VERSION)
    con.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with pytest.raises(ConecalError, match="newer"):
        H.list_calibrations(db)
    with pytest.raises(ConecalError, match="no such history"):
        H.list_calibrations(tmp_path / "missing.sqlite")
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(ConecalError):
        H.record(tmp_path / "junk.sqlite", "ct", _geometry())
    with pytest.raises(ConecalError, match="scanner"):
        H.record(db, " ", _geometry())


# -- command line -----------------------------------------------------------------------------------


def test_cli_calibrate_report_history(calibration, tmp_path, capsys):
    from conecal.cli import main

    db, rep, geo = tmp_path / "calib.sqlite", tmp_path / "cal.html", tmp_path / "geometry.json"
    assert main(["calibrate", str(calibration["meas_path"]), "-o", str(geo), "--report", str(rep), "--history", str(db),
                 "--scanner", "lab-ct", "--quiet"]) == 0
    p = _parse(rep.read_text(encoding="utf-8"))
    assert set(SECTIONS) <= set(p.ids) and p.scripts == 0
    assert "conecal calibrate" in rep.read_text(encoding="utf-8")
    assert main(["calibrate", str(calibration["meas_path"]), "--history", str(db), "--quiet"]) == 2  # no --scanner
    # a second calibration, drifted in gamma, then the history with a detector from the options
    drifted = _previous(json.loads(geo.read_text()), dgamma=0.5)
    H.record(db, "lab-ct", drifted)
    capsys.readouterr()
    assert main(["history", str(db), "--scanner", "lab-ct", "--plot", str(tmp_path / "drift.png"),
                 "--shape", "96,96", "--pixel-pitch-mm", "1.6"]) == 0
    out = capsys.readouterr().out
    assert "1 change(s) beyond 0.25 px" in out and (tmp_path / "drift.png").is_file()
    assert main(["history", str(db)]) == 0
    assert "not judged: no detector" in capsys.readouterr().out
    assert main(["report", str(geo), "-o", str(tmp_path / "r.docx")]) == 2
    assert main(["report", str(geo), "--scanner", "lab-ct", "-o", str(tmp_path / "r.html")]) == 2  # no --history


# -- a database conecal did not write, or cannot write (issue 13) -------------------------------------------------
def _bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _newer(db):
    H.record(db, "ct", _geometry())
    con = sqlite3.connect(db)
    con.execute("PRAGMA journal_mode = DELETE")  # as a newer conecal might leave it
    con.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    con.commit()
    con.close()


def _other_schema(db):
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE photos (id INTEGER PRIMARY KEY, name TEXT)")
    con.commit()
    con.close()


@pytest.mark.parametrize("make, text", [(_newer, "newer"), (_other_schema, "not a conecal calibration history")])
def test_a_refused_database_is_left_as_it_was(tmp_path, make, text):
    """Refusing a database writes nothing to it: not a table, not the switch to WAL, no -wal or -shm file."""
    db = tmp_path / "calib.sqlite"
    make(db)
    before = _bytes(tmp_path)
    for call in (lambda: H.record(db, "ct", _geometry()), lambda: H.list_calibrations(db),
                 lambda: H.check_history(db)):
        with pytest.raises(ConecalError, match=text):
            call()
        assert _bytes(tmp_path) == before


def _edit(db, sql):
    H.record(db, "ct", _geometry())
    con = sqlite3.connect(db)
    con.execute(sql)
    con.commit()
    con.close()


@pytest.mark.parametrize("sql, text", [
    ("UPDATE calibrations SET geometry_json = '{not json'", "geometry_json is not JSON"),
    ("UPDATE calibrations SET geometry_json = '[1, 2]'", "geometry_json holds a JSON list"),
    ("UPDATE calibrations SET beta_deg = 'abc'", "beta_deg holds 'abc'"),
    ("UPDATE calibrations SET std_D_mm = 'x'", "std_D_mm holds 'x'"),
    ("UPDATE calibrations SET time_utc = x'41'", "time_utc holds b'A'"),
    ("ALTER TABLE calibrations DROP COLUMN command", "no column 'command'"),
])
def test_a_row_changed_outside_conecal_is_one_line(tmp_path, sql, text):
    db = tmp_path / "calib.sqlite"
    _edit(db, sql)
    with pytest.raises(ConecalError, match=text) as exc:
        H.list_calibrations(db)
    assert "\n" not in str(exc.value)


def test_a_lock_held_past_the_timeout_is_one_line(tmp_path, monkeypatch):
    db = tmp_path / "calib.sqlite"
    H.record(db, "ct", _geometry())
    monkeypatch.setattr(H, "BUSY_TIMEOUT_S", 0.1)
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        t0 = time.time()
        with pytest.raises(ConecalError, match="locked by another process for more than 0.1 s"):
            H.record(db, "ct", _geometry())
        assert time.time() - t0 < 10
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert len(H.list_calibrations(db)) == 1


def test_a_read_only_database_is_named_read_only(tmp_path, monkeypatch):
    """SQLite opens a file it may not write read-only; the write then fails as "readonly" (root may write
    anything, so the test opens the file the way SQLite does for another user)."""
    db = tmp_path / "calib.sqlite"
    H.record(db, "ct", _geometry())
    con = sqlite3.connect(db)
    con.execute("PRAGMA journal_mode = DELETE")
    con.close()
    real = sqlite3.connect
    monkeypatch.setattr(H.sqlite3, "connect", lambda path, **kw: real(f"file:{path}?mode=ro", uri=True, **kw))
    before = _bytes(tmp_path)
    with pytest.raises(ConecalError, match="read-only") as exc:
        H.record(db, "ct", _geometry())
    assert "damaged" not in str(exc.value) and _bytes(tmp_path) == before
    assert len(H.list_calibrations(db)) == 1  # reading needs no write


def test_control_characters_never_reach_the_html(tmp_path, capsys):
    """NUL, ESC, BEL from a geometry's warnings, a file name and the command line are shown as \\x00, never raw."""
    from conecal.cli import main

    gd = _geometry()
    gd["warnings"] = ["bad\x00byte \x1b[31mred\x1b[0m bell\x07 \x85"]
    geo = tmp_path / "ge\x1bo.json"
    geo.write_text(json.dumps(gd))
    out = tmp_path / "r.html"
    assert main(["report", str(geo), "-o", str(out)]) == 0, capsys.readouterr().err
    text = out.read_text(encoding="utf-8")
    assert not re.search("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f]", text)
    assert "bad\\x00byte \\x1b[31mred" in text and "bell\\x07" in text and "ge\\x1bo.json" in text
