"""The input contract of the command line: every failure class of issues 8 and 13, one row each.

Each row runs ``main(argv)`` in-process and checks: a non-zero exit status (the row's), exactly
one line on stderr naming the problem, no traceback, no file written and every input untouched
(same bytes, same mode).
"""

import hashlib
import json
import math
import os
import signal
import stat
import time
import warnings

import numpy as np
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings, strategies as st

from conecal.cli import main
from conecal.errors import ConecalError, FormatError
from conecal.io import jsonfile
from conecal.io.formats import geometry_from_dict, geometry_to_dict, measurements_from_dict, save_geometry
from conecal.measurements import simulate_markers
from conecal.model.geometry import ViewPose
from conecal.model.markers import ImageSettings
from conecal.model.phantoms import Octahedron
from conecal.model.section7 import section7_geometry, section7_octahedron_pose

G = section7_geometry()
C, A = section7_octahedron_pose()
PH = Octahedron(40.0)


def _meas(tmp, angles=(0, 180), name="meas.json", negate=False, noise=0.0):
    m = simulate_markers(G, PH, PH.points_mm(C, A), [-a if negate else a for a in angles], noise_mm=noise, rng=1)
    d = m.to_dict()
    if negate:
        for v, a in zip(d["views"], angles):
            v["angle_deg"] = float(a)
    p = tmp / name
    p.write_text(json.dumps(d))
    return p


def _geom(tmp, name="geo.json"):
    p = tmp / name
    save_geometry(p, G)
    return p


def _scan(tmp, mutate=None, images=None):
    """A tiny scan folder: 8 x 8 detector, two TIFFs, manifest ``scan/scan.json``."""
    d = tmp / "scan"
    d.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        img = images[k] if images else rng.integers(100, 1000, (8, 8)).astype(np.uint16)
        tifffile.imwrite(d / f"v{k}.tif", img)
    man = {"format": "conecal/scan@1",
           "detector": {"shape": [8, 8], "pixel_pitch_mm": 0.1, "reference_px": [3.5, 3.5]},
           "phantom": {"kind": "octahedron", "delta_mm": 40.0, "marker": "ball", "marker_radius_mm": 1.0},
           "images": [{"file": f"v{k}.tif", "angle_deg": 180.0 * k} for k in range(2)]}
    if mutate:
        mutate(man)
    (d / "scan.json").write_text(json.dumps(man))
    return d


_BALLS = {}


def _ball_scan(tmp, mutate=None, images=None):
    """A small real scan (simulated): six balls in eight views, 45 deg apart, with a flat; ``scan/scan.json``.

    Simulated once per session and copied; ``images(folder)`` may rewrite its TIFFs."""
    import shutil
    import tempfile
    from conecal.imaging.simulate import simulate_scan
    from conecal.model.detector import DetectorGrid
    from conecal.model.markers import Marker

    if "dir" not in _BALLS:
        _BALLS["dir"] = os.path.join(tempfile.mkdtemp(prefix="conecal-balls-"), "scan")
        simulate_scan(_BALLS["dir"], G, DetectorGrid.centred((160, 160), 0.75), 20.0, Marker("ball", 1.5), C, A,
                      np.arange(0, 360, 45.0), seed=2, flat=True)
    d = tmp / "scan"
    shutil.copytree(_BALLS["dir"], d)
    if images:
        images(d)
    if mutate:
        man = json.loads((d / "scan.json").read_text())
        mutate(man)
        (d / "scan.json").write_text(json.dumps(man))
    return d


def _swap_angles(i, j):
    def mutate(man):
        a, b = man["images"][i], man["images"][j]
        a["angle_deg"], b["angle_deg"] = b["angle_deg"], a["angle_deg"]
    return mutate


def _flat_times(factor):
    def rewrite(d):
        f = tifffile.imread(d / "flat.tif").astype(np.float32)
        tifffile.imwrite(d / "flat.tif", (f * factor).astype(np.float32))
    return rewrite


def _copy_flat(d):
    import shutil
    shutil.copy(d / "flat.tif", d / "flatcopy.tif")


def _copy_first_image(d):
    import shutil
    shutil.copy(d / "v000.tif", d / "copy.tif")


def _bright_dark(d):
    tifffile.imwrite(d / "dark.tif", np.full((160, 160), 60000, np.uint16))


def _nan_flat(d):
    f = tifffile.imread(d / "flat.tif").astype(np.float32)
    f[::7, ::5] = np.nan
    tifffile.imwrite(d / "flat.tif", f)


def _views_copied_to_other_angles(tmp):
    """A measurements file whose last view repeats the first's markers at another angle."""
    p = _meas(tmp, angles=range(0, 360, 45), noise=0.005)
    d = json.loads(p.read_text())
    d["views"].append({**d["views"][0], "angle_deg": 200.0})
    p.write_text(json.dumps(d))
    return p


def _meas_swapped(tmp):
    """Eight views 45 deg apart, the angles of views 1 and 2 swapped."""
    p = _meas(tmp, angles=range(0, 360, 45), noise=0.005)
    d = json.loads(p.read_text())
    v = d["views"]
    v[1]["angle_deg"], v[2]["angle_deg"] = v[2]["angle_deg"], v[1]["angle_deg"]
    p.write_text(json.dumps(d))
    return p


def _calibrate_scan(t, scan):
    return ["calibrate", str(scan), "--quiet", "-o", str(t / "g.json")]


def _looped_scan(tmp):
    """The tiny scan with its second image a symbolic link to itself."""
    d = _scan(tmp)
    os.unlink(d / "v1.tif")
    os.symlink("v1.tif", d / "v1.tif")
    return d


def _write(tmp, name, text):
    p = tmp / name
    p.write_text(text) if isinstance(text, str) else p.write_bytes(text)
    return p


def _set(path, value):
    """A mutator setting ``man[path[0]][path[1]]... = value``."""
    def mutate(man):
        o = man
        for k in path[:-1]:
            o = o[k]
        o[path[-1]] = value
    return mutate


def _bomb(tmp):
    return _write(tmp, "bomb.xml", '<?xml version="1.0"?>\n<!DOCTYPE lolz [<!ENTITY lol "lol">'
                  '<!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">]>\n'
                  '<RTKThreeDCircularGeometry version="3">&lol2;</RTKThreeDCircularGeometry>\n')


def _raise_in(monkeypatch, target, exc_factory):
    def boom(*a, **k):
        raise exc_factory()
    monkeypatch.setattr(target, boom)


def _sigterm(*a, **k):
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(5)


def _read_only(monkeypatch):
    """The folders refuse new files (as a read-only folder does for a user who is not root)."""
    real_open = os.open

    def refuse(path, flags, *a, **k):
        if flags & os.O_CREAT:
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, *a, **k)

    monkeypatch.setattr(os, "open", refuse)


def _history(tmp, sql=None, journal="DELETE"):
    """A history with one record, changed by ``sql`` (as another program might), in rollback-journal mode."""
    import sqlite3

    from conecal.report.history import record

    db = tmp / "calib.sqlite"
    record(db, "ct", geometry_to_dict(G))
    con = sqlite3.connect(db)
    con.execute(f"PRAGMA journal_mode = {journal}")
    if sql:
        con.execute(sql)
    con.commit()
    con.close()
    return db


def _other_schema(tmp):
    import sqlite3

    db = tmp / "photos.sqlite"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE photos (id INTEGER PRIMARY KEY, name TEXT)")
    con.commit()
    con.close()
    return db


_HELD = []  # connections holding a lock until the test ends


def _locked_history(tmp, mp):
    import sqlite3

    from conecal.report import history

    db = _history(tmp, journal="WAL")
    mp.setattr(history, "BUSY_TIMEOUT_S", 0.1)
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    _HELD.append(holder)
    return db


def _warn_then_fail(*a, **k):
    warnings.warn("a library warning", RuntimeWarning)
    raise FormatError("meas.json: bad")


# name: (setup(tmp, monkeypatch) -> argv, text expected in the one stderr line, exit status)
ROWS = {
    # -- JSON readers -------------------------------------------------------------------------------------
    "json nested deeply (RecursionError)": (
        lambda t, mp: ["calibrate", str(_write(t, "m.json", "[" * 100_000))], "nested deeper", 2),
    "json too large": (
        lambda t, mp: (mp.setattr(jsonfile, "MAX_JSON_BYTES", 50), ["calibrate", str(_meas(t))])[1], "at most 50", 2),
    "json duplicate keys": (
        lambda t, mp: ["calibrate", str(_write(t, "m.json", '{"format": "conecal/measurements@1", "format": "x"}'))],
        "appears twice", 2),
    "json number 1e400": (
        lambda t, mp: ["project", str(_write(t, "g.json", json.dumps(geometry_to_dict(G)).replace(
            '"beta_deg": -5.0', '"beta_deg": 1e400'))), "--points", "0,0,0"], "must be finite", 2),
    "json input is a device": (lambda t, mp: ["calibrate", "/dev/zero"], "not a regular file", 2),
    # -- manifest fields ----------------------------------------------------------------------------------
    "manifest file is a number": (lambda t, mp: ["detect", str(_scan(t, _set(["images", 0, "file"], 5))), "-o",
                                                 str(t / "m.json"), "--quiet"], "must be a file name", 2),
    "manifest file is a list": (lambda t, mp: ["detect", str(_scan(t, _set(["images", 0, "file"], ["a"]))), "-o",
                                               str(t / "m.json"), "--quiet"], "must be a file name", 2),
    "manifest file is a boolean": (lambda t, mp: ["detect", str(_scan(t, _set(["images", 0, "file"], True))), "-o",
                                                  str(t / "m.json"), "--quiet"], "must be a file name", 2),
    "manifest file is null": (lambda t, mp: ["detect", str(_scan(t, _set(["images", 0, "file"], None))), "-o",
                                             str(t / "m.json"), "--quiet"], "must be a file name", 2),
    "manifest flat is a number": (lambda t, mp: ["detect", str(_scan(t, _set(["flat"], 3))), "-o", str(t / "m.json"), "--quiet"],
                                  "must be a file name", 2),
    "manifest blur_px out of range": (
        lambda t, mp: ["detect", str(_scan(t, _set(["acquisition"], {"blur_px": 1e6}))), "-o", str(t / "m.json"), "--quiet"],
        "out of range", 2),
    "manifest blur_px negative": (
        lambda t, mp: ["detect", str(_scan(t, _set(["acquisition"], {"blur_px": -3}))), "-o", str(t / "m.json"), "--quiet"],
        "out of range", 2),
    "manifest supersample a fraction": (
        lambda t, mp: ["detect", str(_scan(t, _set(["acquisition"], {"supersample": 2.5}))), "-o", str(t / "m.json"), "--quiet"],
        "acquisition.supersample must be a whole number", 2),
    "manifest pitch 1e-300": (
        lambda t, mp: ["detect", str(_scan(t, _set(["detector", "pixel_pitch_mm"], 1e-300))), "-o", str(t / "m.json"), "--quiet"],
        "out of range", 2),
    "manifest marker radius huge": (
        lambda t, mp: ["detect", str(_scan(t, _set(["phantom", "marker_radius_mm"], 1e9))), "-o", str(t / "m.json"), "--quiet"],
        "out of range", 2),
    "manifest path outside its folder": (
        lambda t, mp: (_write(t, "x.tif", b""), ["detect", str(_scan(t, _set(["images", 0, "file"], "../x.tif"))),
                                                 "-o", str(t / "m.json"), "--quiet"])[1], "outside the manifest's folder", 2),
    "manifest absolute path": (
        lambda t, mp: ["detect", str(_scan(t, _set(["images", 0, "file"], "/etc/passwd"))), "-o", str(t / "m.json"), "--quiet"],
        "outside the manifest's folder", 2),
    "manifest image a symlink loop": (lambda t, mp: ["detect", str(_looped_scan(t)), "-o", str(t / "m.json"), "--quiet"],
                                      "symlink loop", 2),
    "scan-from a folder with a symlink loop": (
        lambda t, mp: (os.unlink(_looped_scan(t) / "scan.json"),
                       ["scan-from", str(t / "scan"), "--angles-deg", "0,180", "--pixel-pitch-mm", "0.1", "-o",
                        str(t / "s.json")])[1], "symlink loop", 2),
    # -- images -------------------------------------------------------------------------------------------
    "image complex": (lambda t, mp: ["detect", str(_scan(t, images=[np.ones((8, 8), complex)] * 2)), "-o",
                                     str(t / "m.json"), "--quiet"], "complex", 2),
    "image boolean": (lambda t, mp: ["detect", str(_scan(t, images=[np.eye(8, dtype=bool)] * 2)), "-o",
                                     str(t / "m.json"), "--quiet"], "booleans", 2),
    "image negative": (lambda t, mp: ["detect", str(_scan(t, images=[np.eye(8, dtype=np.float32) - 0.5] * 2)), "-o",
                                      str(t / "m.json"), "--quiet"], "negative", 2),
    "image shape from the header": (
        lambda t, mp: (mp.setattr(tifffile, "imread", None),
                       ["detect", str(_scan(t, images=[np.ones((16, 16), np.uint16)] * 2)), "-o", str(t / "m.json"), "--quiet"])[1],
        "differs from the manifest", 2),
    # -- outputs ------------------------------------------------------------------------------------------
    "export sidecar over its input": (lambda t, mp: ["export", str(_geom(t)), "--to", "cil", "-o", str(t / "geo.xml"),
                                                     "--shape", "8,8", "--angles-deg", "0,90"], "overwrite the input", 2),
    "calibrate -o onto its input": (lambda t, mp: ["calibrate", str(_meas(t)), "-o", str(t / "meas.json")],
                                    "overwrite the input", 2),
    "detect -o onto its manifest": (lambda t, mp: ["detect", str(_scan(t)), "-o", str(t / "scan" / "scan.json"),
                                                   "--quiet"],
                                    "overwrite the input", 2),
    "two outputs the same file": (lambda t, mp: ["simulate-markers", "-o", str(t / "a.json"), "--truth",
                                                 str(t / "a.json")], "same file", 2),
    "-o onto a device node": (lambda t, mp: ["simulate-markers", "-o", "/dev/null"], "not a regular file", 2),
    "-o onto a folder": (lambda t, mp: (os.mkdir(t / "d.json"), ["simulate-markers", "-o", str(t / "d.json")])[1],
                         "not a regular file", 2),
    "-o into /proc": (lambda t, mp: ["simulate-markers", "-o", "/proc/m.json"], "cannot write /proc/m.json", 2),
    "-o into /sys": (lambda t, mp: ["simulate-markers", "-o", "/sys/m.json"], "cannot write /sys/m.json", 2),
    "-o a name too long": (lambda t, mp: ["simulate-markers", "-o", str(t / ("a" * 300 + ".json"))], "too long", 2),
    "-o into a read-only folder": (lambda t, mp: (_read_only(mp), ["simulate-markers", "-o", str(t / "m.json")])[1],
                                   "the folder", 2),
    "export into a read-only folder": (
        lambda t, mp: (g := _geom(t), _read_only(mp), ["export", str(g), "--to", "astra", "-o", str(t / "x.npy"),
                                                       "--shape", "8,8", "--angles-deg", "0,90"])[2], "cannot write", 2),
    "report into a read-only folder": (
        lambda t, mp: (g := _geom(t), _read_only(mp), ["report", str(g), "-o", str(t / "r.html")])[2], "cannot write", 2),
    "figure into a read-only folder": (
        lambda t, mp: (_read_only(mp), ["conventions-figure", "-o", str(t / "c.png")])[1], "cannot write", 2),
    "all outputs or none": (lambda t, mp: ["calibrate", str(_meas(t)), "-o", str(t / "out.json"), "--report",
                                           str(t / "nodir" / "r.png")], "does not exist", 2),
    "simulate-scan interrupted": (
        lambda t, mp: (_raise_in(mp, "conecal.imaging.simulate.write_tiff", KeyboardInterrupt),
                       ["simulate-scan", "-o", str(t / "s"), "--shape", "16,16", "--quiet", "--truth",
                        str(t / "truth.json")])[1], "interrupted", 130),
    "Ctrl-C": (lambda t, mp: (_raise_in(mp, "conecal.cli.calibrate.measurements_from_dict", KeyboardInterrupt),
                              ["calibrate", str(_meas(t)), "-o", str(t / "g.json")])[1], "interrupted", 130),
    "SIGTERM": (lambda t, mp: (mp.setattr("conecal.cli.calibrate.measurements_from_dict", _sigterm),
                               ["calibrate", str(_meas(t)), "-o", str(t / "g.json")])[1], "terminated", 143),
    # -- denial of service --------------------------------------------------------------------------------
    "XML billion laughs": (lambda t, mp: ["compare", str(_bomb(t)), str(_geom(t)), "--shape", "8,8"], "entities", 2),
    "angle list of 1e8 views": (lambda t, mp: ["project", str(_geom(t)), "--points", "0,0,0", "--angles-deg",
                                               "0:360:0.0000036"], "at most 100000", 2),
    "plan --views 10000000": (lambda t, mp: ["plan", "--views", "10000000"], "at most 100000", 2),
    "plan --views 0": (lambda t, mp: ["plan", "--views", "0"], "at least 2 views", 2),
    "plan --views 1": (lambda t, mp: ["plan", "--views", "1"], "at least 2 views", 2),
    "--shape 100000,100000": (lambda t, mp: ["simulate-scan", "-o", str(t / "s"), "--shape", "100000,100000"],
                              "at most", 2),
    "--supersample 2000": (lambda t, mp: ["simulate-scan", "-o", str(t / "s"), "--supersample", "2000"],
                           "out of range", 2),
    # -- values -------------------------------------------------------------------------------------------
    "--seed -1": (lambda t, mp: ["simulate-markers", "-o", str(t / "m.json"), "--seed", "-1"], "out of range", 2),
    "--marker-radius-mm 0": (lambda t, mp: ["simulate-scan", "-o", str(t / "s"), "--marker-radius-mm", "0"],
                             "positive", 2),
    "--shape 64.9,64.9": (lambda t, mp: ["simulate-scan", "-o", str(t / "s"), "--shape", "64.9,64.9"],
                          "whole numbers", 2),
    "--i0 nan": (lambda t, mp: ["simulate-scan", "-o", str(t / "s"), "--i0", "nan"], "finite", 2),
    "--i0 1e30": (lambda t, mp: ["simulate-scan", "-o", str(t / "s"), "--i0", "1e30"], "out of range", 2),
    "--blur-px nan": (lambda t, mp: ["simulate-scan", "-o", str(t / "s"), "--blur-px", "nan"], "finite", 2),
    "adjust --tolerance-px nan": (lambda t, mp: ["adjust", str(_geom(t)), "--tolerance-px", "nan"], "finite", 2),
    "adjust with a string std": (
        lambda t, mp: ["adjust", str(_write(t, "g.json", json.dumps({**geometry_to_dict(G),
                                                                     "std": {"beta_deg": "x"}})))],
        "std.beta_deg", 2),
    "unknown label in --known-distance": (
        lambda t, mp: ["calibrate", str(_meas(t, angles=range(0, 360, 30))), "--bundle", "--known-distance",
                       "+t,zz,80"], "unknown label", 2),
    "figure with an unsupported suffix": (lambda t, mp: ["conventions-figure", "-o", str(t / "f.gif")],
                                          "not supported", 2),
    "principal point contradicts": (
        lambda t, mp: ["project", str(_write(t, "g.json", json.dumps({**geometry_to_dict(G),
                                                                      "principal_point_mm": [9.0, 9.0]}))),
                       "--points", "0,0,0"], "contradicts", 2),
    # -- numbers as typed (issue 13) -------------------------------------------------------------------------
    "--angles-deg a huge range (OverflowError)": (
        lambda t, mp: ["project", str(_geom(t)), "--points", "0,0,0", "--angles-deg=-1e308:1e308:1e306"], "36000 deg", 2),
    "--angles-deg a step of 1e-320": (
        lambda t, mp: ["project", str(_geom(t)), "--points", "0,0,0", "--angles-deg", "0:360:1e-320"], "at most 100000", 2),
    "--angles-deg 1e308": (lambda t, mp: ["project", str(_geom(t)), "--points", "0,0,0", "--angles-deg", "1e308"],
                           "36000 deg", 2),
    "--angles-deg 1_80 (float() reads 180)": (
        lambda t, mp: ["project", str(_geom(t)), "--points", "0,0,0", "--angles-deg", "1_80"], "'1_80'", 2),
    "--angles-deg 0,,90 (an empty entry)": (
        lambda t, mp: ["project", str(_geom(t)), "--points", "0,0,0", "--angles-deg", "0,,90"], "empty entry", 2),
    "--angles-deg 0,90, (a trailing comma)": (
        lambda t, mp: ["project", str(_geom(t)), "--points", "0,0,0", "--angles-deg", "0,90,"], "empty entry", 2),
    "--points 1_0,0,0": (lambda t, mp: ["project", str(_geom(t)), "--points", "1_0,0,0"], "'1_0'", 2),
    "--seed 1_0": (lambda t, mp: ["simulate-markers", "-o", str(t / "m.json"), "--seed", "1_0"], "whole number", 2),
    "--fix beta_deg=1_0": (lambda t, mp: ["calibrate", str(_meas(t)), "--fix", "beta_deg=1_0"], "must be a number", 2),
    "--known-distance +t,-t,8_0": (lambda t, mp: ["calibrate", str(_meas(t)), "--bundle", "--known-distance",
                                                  "+t,-t,8_0"], "not a distance", 2),
    "--i0 0x10": (lambda t, mp: ["simulate-scan", "-o", str(t / "s"), "--i0", "0x10"], "'0x10'", 2),
    # -- compare's readers --------------------------------------------------------------------------------
    "compare an RTK XML of version 4": (
        lambda t, mp: ["compare", str(_write(t, "g.xml", '<?xml version="1.0"?>\n<RTKThreeDCircularGeometry version="4">'
                                                       '</RTKThreeDCircularGeometry>\n')), str(_geom(t)), "--shape", "8,8"],
        "versions 2 and 3", 2),
    "compare garbage .npy": (lambda t, mp: ["compare", str(_write(t, "v.npy", b"\x93NUMPY garbage")), str(_geom(t)),
                                            "--shape", "8,8"], "cannot read ASTRA vectors", 2),
    "compare empty .npy": (lambda t, mp: ["compare", str(_write(t, "v.npy", b"")), str(_geom(t)), "--shape", "8,8"],
                           "cannot read ASTRA vectors", 2),
    "compare upper-case .NPY of text": (
        lambda t, mp: ["compare", str(_write(t, "v.NPY", "1 2 3\n")), str(_geom(t)), "--shape", "8,8"],
        "cannot read ASTRA vectors", 2),
    "compare text of words": (lambda t, mp: ["compare", str(_write(t, "v.txt", "hello world\n")), str(_geom(t)),
                                             "--shape", "8,8"], "cannot read ASTRA vectors", 2),
    "compare text of 3 columns": (lambda t, mp: ["compare", str(_write(t, "v.txt", "1 2 3\n")), str(_geom(t)),
                                                 "--shape", "8,8"], "rows of 12", 2),
    "ragged --points-file": (lambda t, mp: ["project", str(_geom(t)), "--points-file",
                                            str(_write(t, "p.csv", "1,2,3\n4,5\n"))], "line 2", 2),
    # -- the calibration history (issue 13) -------------------------------------------------------------------
    "history of a newer schema (left unchanged)": (
        lambda t, mp: ["history", str(_history(t, "UPDATE meta SET value = '99' WHERE key = 'schema_version'"))],
        "newer", 2),
    "calibrate --history of a newer schema: nothing written": (
        lambda t, mp: ["calibrate", str(_meas(t)), "-o", str(t / "g.json"), "--history",
                       str(_history(t, "UPDATE meta SET value = '99' WHERE key = 'schema_version'")), "--scanner", "ct"],
        "newer", 2),
    "history of another schema": (lambda t, mp: ["history", str(_other_schema(t))], "not a conecal calibration history",
                                  2),
    "calibrate --history of another schema": (
        lambda t, mp: ["calibrate", str(_meas(t)), "--history", str(_other_schema(t)), "--scanner", "ct"],
        "not a conecal calibration history", 2),
    "history row geometry_json not JSON": (
        lambda t, mp: ["history", str(_history(t, "UPDATE calibrations SET geometry_json = '{x'"))], "not JSON", 2),
    "history text in a REAL column": (
        lambda t, mp: ["history", str(_history(t, "UPDATE calibrations SET D_mm = 'far'"))], "not a finite number", 2),
    "history lock held past the busy timeout": (
        lambda t, mp: ["calibrate", str(_meas(t)), "-o", str(t / "g.json"), "--history", str(_locked_history(t, mp)),
                       "--scanner", "ct"], "locked by another process", 2),
    "history is a folder": (lambda t, mp: (os.mkdir(t / "h.sqlite"), ["history", str(t / "h.sqlite")])[1],
                            "not a file", 2),
    "a file name with a newline and ESC": (lambda t, mp: ["calibrate", str(t / "a\nb\x1b[31m.json")], "b\\x1b[31m", 2),
    "report --history of a missing file": (
        lambda t, mp: ["report", str(_geom(t)), "--history", str(t / "nope.sqlite"), "--scanner", "ct", "-o",
                       str(t / "r.html")], "no such history database", 2),
    "--points-file /dev/zero (endless)": (lambda t, mp: ["project", str(_geom(t)), "--points-file", "/dev/zero"],
                                          "not a regular file", 2),
    # -- the command line itself --------------------------------------------------------------------------
    "unknown option": (lambda t, mp: ["calibrate", "x.json", "--bogus"], "unrecognized arguments", 2),
    "missing value": (lambda t, mp: ["simulate-markers"], "required", 2),
    "warnings never precede the error": (
        lambda t, mp: (mp.setattr("conecal.cli.calibrate.measurements_from_dict", _warn_then_fail),
                       ["calibrate", str(_meas(t))])[1], "meas.json: bad", 2),
    # -- results that cannot be trusted -------------------------------------------------------------------
    "reversed rotation sense": (lambda t, mp: ["calibrate", str(_meas(t, range(0, 360, 45), negate=True, noise=0.01)),
                                               "-o", str(t / "g.json")], "look reversed", 2),
    # -- issue 13: no silently wrong answer, no traceback in the calibration path --------------------------------------
    "manifest marker radius 5x too small": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, _set(["phantom", "marker_radius_mm"], 0.3))),
        "marker_radius_mm = 0.3 mm, but the model fit of", 2),
    "manifest marker radius 4x too large": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, _set(["phantom", "marker_radius_mm"], 6.0))),
        "marker_radius_mm = 6 mm", 2),
    "two images' angles swapped": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, _swap_angles(2, 3))),
        "view 2 (v003.tif) is stated at 90 deg but fits 13", 2),  # 135 deg, within its noise
    "one angle, two different images": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, lambda m: m.update(
            images=[m["images"][0], {**m["images"][4], "angle_deg": 0.0}]))), "are the same view (angle_deg 0", 2),
    "one view and a copy of the flat": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, lambda m: m.update(
            images=[m["images"][0], {"file": "flatcopy.tif", "angle_deg": 180.0}]), images=_copy_flat)),
        "the markers were found at 1 stage angle(s) (0 deg); a geometry needs views at two or more angles (left out: "
        "flatcopy.tif: 0 shadows found, 6 expected)", 2),
    "the flat listed as a projection": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, lambda m: m["images"].append(
            {"file": "flat.tif", "angle_deg": 22.5}))), "flat.tif is also listed as image 8", 2),
    "the flat as the only other projection": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, lambda m: m.update(
            images=[m["images"][0], {"file": "flat.tif", "angle_deg": 180.0}]))), "is also listed as image 1", 2),
    "one image at two angles": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, lambda m: m["images"].append(
            {"file": m["images"][1]["file"], "angle_deg": 200.0}))), "image 8 is image 1 again", 2),
    "flat of zeros": (lambda t, mp: _calibrate_scan(t, _ball_scan(t, images=_flat_times(0.0))),
                      "flat.tif: the flat field is zero or negative at 100 % of the pixels", 2),
    "flat a million times too dark": (lambda t, mp: _calibrate_scan(t, _ball_scan(t, images=_flat_times(1e-6))),
                                      "times darker than the projections' open beam", 2),
    "flat with NaN": (lambda t, mp: _calibrate_scan(t, _ball_scan(t, images=_nan_flat)), "flat.tif: the image holds NaN", 2),
    "dark brighter than the projections": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, _set(["dark"], "dark.tif"), images=_bright_dark)),
        "dark.tif: the dark field (median 60000) is as bright as the projections", 2),
    "two views' angles swapped (measurements)": (
        lambda t, mp: ["calibrate", str(_meas_swapped(t)), "-o", str(t / "g.json")],
        "view 1 is stated at 90 deg but fits 45.00 deg (the angle of view 2: swapped?)", 2),
    "a held beta that the data contradict": (
        lambda t, mp: ["calibrate", str(_meas(t, angles=range(0, 360, 30), noise=0.005)), "--fix", "beta_deg=0", "-o",
                       str(t / "g.json")], "the held beta_deg = 0 deg contradicts the data (freed: -5", 2),
    "an image copied to another angle": (
        lambda t, mp: _calibrate_scan(t, _ball_scan(t, lambda m: m["images"].append(
            {"file": "copy.tif", "angle_deg": 200.0}), images=_copy_first_image)),
        "view 5 (copy.tif) is stated at 200 deg but fits", 2),
    "a view copied to another angle": (
        lambda t, mp: ["calibrate", str(_views_copied_to_other_angles(t)), "-o", str(t / "g.json")],
        "views 0 and 8 hold identical markers at different stage angles (0 and 200 deg)", 2),
}


def _points_meas(tmp, phantom, same_markers=()):
    """A measurements file of a helix of eight balls (12 views); ``phantom`` replaces its phantom block and the
    markers of the labels ``same_markers`` are set to the first one's."""
    from conecal.model.phantoms import PointSet
    helix = {f"b{i}": [15 * math.cos(i), 15 * math.sin(i), -20 + 5 * i] for i in range(8)}
    ph = PointSet(helix)
    d = simulate_markers(G, ph, ph.points_mm([1.0, 2.0, 3.0]), np.arange(0, 360, 30.0), noise_mm=0.005, rng=1).to_dict()
    d["phantom"] = phantom(helix)
    for v in d["views"]:
        for k in same_markers:
            v["markers"][k] = v["markers"]["b0"]
    return _write(tmp, "pts.json", json.dumps(d))


ROWS.update({
    "point set of identical points": (
        lambda t, mp: ["calibrate", str(_points_meas(t, lambda h: {"kind": "points", "points_mm": {k: [1, 2, 3] for k in h}})),
                       "-o", str(t / "g.json")], "points 'b0' and 'b1' of the point set are at the same place", 2),
    "two labels, one shadow (unknown coordinates)": (
        lambda t, mp: ["calibrate", str(_points_meas(t, lambda h: {"kind": "points", "coordinates": "unknown",
                                                                   "scale": {"source_axis_mm": 100.0}}, ["b1"])),
                       "-o", str(t / "g.json")], "markers 'b0' and 'b1' are at the same place in every view", 2),
    "per-view pose of unknown coordinates": (
        lambda t, mp: ["calibrate", str(_points_meas(t, lambda h: {"kind": "points", "coordinates": "unknown",
                                                                   "scale": {"source_axis_mm": 100.0}})),
                       "--method", "per-view", "-o", str(t / "g.json")], "needs the phantom's point coordinates", 2),
})


def _files(tmp):
    """Every entry under ``tmp``: a file's mode and SHA-256, a link's target, a folder's mode."""
    out = {}
    for r, ds, fs in os.walk(tmp):
        for name in fs + ds:
            p = os.path.join(r, name)
            st = os.lstat(p)
            if stat.S_ISLNK(st.st_mode):
                out[os.path.relpath(p, tmp)] = ("link", os.readlink(p))
            elif stat.S_ISREG(st.st_mode):
                with open(p, "rb") as f:
                    out[os.path.relpath(p, tmp)] = (st.st_mode, hashlib.sha256(f.read()).hexdigest())
            else:
                out[os.path.relpath(p, tmp)] = (st.st_mode,)
    return out


@pytest.mark.parametrize("case", list(ROWS))
def test_contract(tmp_path, monkeypatch, capsys, case):
    setup, text, status = ROWS[case]
    argv = setup(tmp_path, monkeypatch)
    before = _files(tmp_path)
    capsys.readouterr()
    code = main(argv)
    err = capsys.readouterr().err
    assert code == status, (case, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, (case, err)
    assert lines[0].startswith("conecal: ") and "Traceback" not in err
    assert ".tmp" not in lines[0], ("names an internal temporary file", lines[0])
    assert text in lines[0], (case, lines[0])
    after = _files(tmp_path)
    assert after == before, (case, {k for k in before.keys() | after.keys() if before.get(k) != after.get(k)})


# -- what must work ---------------------------------------------------------------------------------------------
def test_negative_values_accepted(tmp_path, capsys):
    assert main(["simulate-markers", "-o", str(tmp_path / "m.json"), "--detector-ref-mm", "-50,0,0",
                 "--center-mm", "-1,-2,-3"]) == 0
    assert main(["project", str(_geom(tmp_path)), "--points", "-10,0,0", "--angles-deg", "-90,0"]) == 0


def test_reversed_angles_fixed_by_flag_or_forced(tmp_path, capsys):
    m = _meas(tmp_path, range(0, 360, 45), negate=True, noise=0.01)
    assert main(["calibrate", str(m), "--negate-angles", "-o", str(tmp_path / "g.json")]) == 0
    assert abs(json.loads((tmp_path / "g.json").read_text())["sdd_mm"] - G.D_mm) < 0.1
    capsys.readouterr()
    assert main(["calibrate", str(m), "--force", "-o", str(tmp_path / "f.json")]) == 0
    assert "look reversed" in capsys.readouterr().err and (tmp_path / "f.json").exists()


def test_fix_with_values(tmp_path, capsys):
    m = _meas(tmp_path, range(0, 360, 45), noise=0.005)
    assert main(["calibrate", str(m), "--fix", "beta_deg=-5,gamma_rad", "-o", str(tmp_path / "g.json")]) == 0
    assert json.loads((tmp_path / "g.json").read_text())["beta_deg"] == pytest.approx(-5.0)
    assert main(["calibrate", str(m), "--fix", "beta_deg=x"]) == 2
    assert main(["calibrate", str(m), "--fix", "nope=1"]) == 2


def test_symlink_at_a_temporary_name_is_not_followed(tmp_path, capsys):
    victim = _write(tmp_path, "victim", "keep me")
    os.symlink(victim, tmp_path / ".out.npy.tmp")
    os.symlink(victim, tmp_path / ".out.npy.tmp.npy")
    assert main(["export", str(_geom(tmp_path)), "--to", "astra", "-o", str(tmp_path / "out.npy"),
                 "--shape", "8,8", "--angles-deg", "0,90"]) == 0
    assert victim.read_text() == "keep me"
    mode = os.stat(tmp_path / "out.npy").st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask


def test_hard_link_at_the_output_is_broken_not_written_through(tmp_path, capsys):
    """``-o`` onto a hard link: the output is a new file, the other name keeps its bytes (every writer renames)."""
    geo = _geom(tmp_path)
    for argv, name in ((["simulate-markers", "-o"], "m.json"), (["report", str(geo), "-o"], "r.html"),
                       (["export", str(geo), "--to", "matrices", "--shape", "8,8", "--angles-deg", "0", "-o"], "x.npy")):
        other = _write(tmp_path, f"other-{name}", "keep me")
        os.link(other, tmp_path / name)
        assert main([*argv, str(tmp_path / name)]) == 0, capsys.readouterr().err
        assert other.read_text() == "keep me" and os.stat(other).st_nlink == 1
        assert (tmp_path / name).read_bytes() != b"keep me"


def test_a_long_name_that_fits_is_written(tmp_path, capsys):
    """The temporary name is shortened where the output's name is near the file system's limit."""
    out = tmp_path / ("a" * 245 + ".json")
    assert main(["simulate-markers", "-o", str(out)]) == 0 and out.is_file()
    assert sorted(os.listdir(tmp_path)) == [out.name]


def test_allow_outside(tmp_path, capsys):
    scan = _scan(tmp_path, _set(["images", 0, "file"], "../x.tif"))
    tifffile.imwrite(tmp_path / "x.tif", np.ones((8, 8), np.uint16))
    from conecal.io.scan import load_scan

    assert load_scan(scan, allow_outside=True).images[0].file.name == "x.tif"
    with pytest.raises(FormatError, match="outside"):
        load_scan(scan)


# -- value objects ----------------------------------------------------------------------------------------------
def test_value_objects_refuse_what_the_cli_refuses():
    p, q = G.pose(0.3), G.pose(0.3)
    assert p == q and hash(p) == hash(q) and p != G.pose(0.4) and len({p, q}) == 1
    assert isinstance(p, ViewPose)
    for kw in ({"I0": -5}, {"I0": math.nan}, {"blur_px": math.nan}, {"supersample": 2000}, {"blur_px": 1e6}):
        with pytest.raises(ConecalError):
            ImageSettings(**kw)
    from conecal.model.detector import DetectorGrid

    for shape, pitch in (((64.9, 64.9), 0.1), ((100000, 100000), 0.1), ((8, 8), 1e-300)):
        with pytest.raises(ConecalError):
            DetectorGrid.centred(shape, pitch)
    d = geometry_to_dict(G)
    d["principal_point_mm"] = [d["principal_point_mm"][0] + 1.0, d["principal_point_mm"][1]]
    with pytest.raises(FormatError, match="contradicts"):
        geometry_from_dict(d)


# -- property-based: any JSON-like input gives a result or a FormatError -----------------------------------------
_json = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True)
                     | st.text(max_size=8),
                     lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                     max_leaves=20)
_labels = st.sampled_from(["+t", "-t", "+s", "-s", "+h", "-h", "p", "q"])
_num = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**400, 10**400), st.text(max_size=3),
                 st.none(), st.booleans())
_view = st.fixed_dictionaries({"angle_deg": _num, "markers": st.dictionaries(_labels, st.lists(_num, max_size=3)
                                                                             | _json, max_size=6)},
                              optional={"shift_mm": _num, "quality": _json})
_meas_obj = st.fixed_dictionaries({"format": st.sampled_from(["conecal/measurements@1", "conecal/measurements@2", 3]),
                                   "phantom": st.one_of(_json, st.fixed_dictionaries(
                                       {"kind": st.sampled_from(["octahedron", "point", "points", "x"]),
                                        "delta_mm": _num, "radius_mm": _num})),
                                   "views": st.lists(_view, max_size=3) | _json})
_geom_obj = st.fixed_dictionaries({"format": st.just("conecal/geometry@1"), "beta_deg": _num, "gamma_deg": _num,
                                   "source_mm": st.lists(_num, max_size=4), "detector_ref_mm": st.lists(_num, max_size=4)},
                                  optional={"sdd_mm": _num, "principal_point_mm": st.lists(_num, max_size=3) | _json})
_FAST = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_FAST
@given(st.one_of(_meas_obj, _json))
def test_measurements_reader_total(obj):
    try:
        measurements_from_dict(obj, "m.json")
    except FormatError:
        pass


@_FAST
@given(st.one_of(_geom_obj, _json))
def test_geometry_reader_total(obj):
    try:
        geometry_from_dict(obj, "g.json")
    except FormatError:
        pass


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(mutation=st.tuples(st.sampled_from([("detector",), ("detector", "shape"), ("detector", "pixel_pitch_mm"),
                                            ("detector", "reference_px"), ("phantom",), ("phantom", "marker"),
                                            ("phantom", "marker_radius_mm"), ("images",), ("images", 0),
                                            ("images", 0, "file"), ("images", 0, "angle_deg"), ("images", 0, "marker"),
                                            ("flat",), ("dark",), ("acquisition",), ("format",)]),
                          st.one_of(_json, _num)))
def test_scan_reader_total(tmp_path_factory, mutation):
    from conecal.io.scan import load_scan

    tmp = tmp_path_factory.mktemp("s")
    path, value = mutation

    def mutate(man):
        o = man
        for k in path[:-1]:
            o = o[k]
        o[path[-1]] = value

    scan = _scan(tmp, mutate)
    try:
        load_scan(scan)
    except FormatError:
        pass


@pytest.mark.parametrize("text", ["1,,2", "1,2,", ",1", "1_80", "0x1p3", "1e308", "-1e308:1e308:1e306", "0:1:0"])
def test_parse_angles_refuses(text):
    from conecal.cli.common import parse_angles

    with pytest.raises(ConecalError):
        parse_angles(text)


def test_parse_angles_reads():
    from conecal.cli.common import parse_angles

    assert parse_angles(" 0, 90 ,180").tolist() == [0.0, 90.0, 180.0]
    assert parse_angles("-36000:36000:36000").tolist() == [-36000.0, 0.0]
    assert parse_angles("1e2, .5, -2.").tolist() == [100.0, 0.5, -2.0]


def test_json_text_reader_total():
    for text in ("[" * 10**5, "{" * 10**5, '{"a": ' * 40 + "1" + "}" * 40, '{"a": NaN}', "\ufeff{}", "{}" * 3):
        with pytest.raises(FormatError):
            jsonfile.parse_json_text(text)


def _commands():
    from conecal.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sorted(sub.choices)


@pytest.mark.parametrize("command", _commands())
def test_every_subcommand_bad_input_one_line(tmp_path, capsys, command):
    bad = _write(tmp_path, "bad.json", "{not json")
    for argv in ([command, "--no-such-option"], [command, str(bad), "--geometry", str(bad), "-o", str(tmp_path / "o")]):
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (argv, err)
    assert sorted(os.listdir(tmp_path)) == ["bad.json"]


def test_single_ball_reports_beta_held_not_measured(tmp_path, capsys):
    """Issue 13: one ball, a detector tilted by -5 deg: beta is held by section 5, said, never 0 +/- 0."""
    out = tmp_path / "g.json"
    assert main(["simulate-markers", "--phantom", "point", "--angles-deg", "0:360:10", "--noise-mm", "0.005",
                 "--seed", "1", "-o", str(tmp_path / "pt.json")]) == 0
    assert main(["calibrate", str(tmp_path / "pt.json"), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "beta  =    0.00000 (held, not measured) deg" in printed and "+/- 0.0000 deg" not in printed
    d = json.loads(out.read_text())
    assert d["fixed_parameters"] == ["beta_deg"] and d["std"]["beta_deg"] is None
    assert d["held_parameters"][0]["held_by"] == "method"
    assert any(w.startswith("beta_deg is held at 0 deg") for w in d["warnings"])
    # what the held beta costs, per degree, explains the principal point's error (truth: beta -5 deg, Pv -13.2 mm)
    per_deg = d["held_parameters"][0]["effect_per_unit"]["Pv_mm"]
    assert abs(d["principal_point_mm"][1] - (G.Pv_mm + 5.0 * per_deg)) < 0.5
    assert main(["adjust", str(out), "--shape", "1536,1536"]) == 0  # a held std (null) is read back


def test_duplicated_views_counted_once(tmp_path, capsys):
    """Issue 13: every view listed twice gave std / sqrt(2); a view listed twice is one measurement."""
    p = _meas(tmp_path, angles=range(0, 360, 45), noise=0.005)
    d = json.loads(p.read_text())
    d["views"] = d["views"] + [dict(v) for v in d["views"]]
    twice = _write(tmp_path, "twice.json", json.dumps(d))
    assert main(["calibrate", str(p), "-o", str(tmp_path / "once.g.json")]) == 0
    assert main(["calibrate", str(twice), "-o", str(tmp_path / "twice.g.json")]) == 0
    once, dup = (json.loads((tmp_path / f"{n}.g.json").read_text()) for n in ("once", "twice"))
    assert dup["std"]["sdd_mm"] == pytest.approx(once["std"]["sdd_mm"], rel=1e-6)
    assert dup["degrees_of_freedom"] == once["degrees_of_freedom"]
    assert any("8 view(s) listed twice" in w for w in dup["warnings"])


def test_clipped_images_flagged(tmp_path, capsys):
    """Issue 13: images clipped at a level below the open beam are said, and the markers they touch flagged."""
    def clip(d):
        for f in d.glob("v*.tif"):
            a = tifffile.imread(f)
            tifffile.imwrite(f, np.minimum(a, 9500).astype(a.dtype))

    scan = _ball_scan(tmp_path, images=clip)
    assert main(["detect", str(scan), "--quiet", "-o", str(tmp_path / "m.json")]) == 0
    err = capsys.readouterr().err
    assert "8 of 8 image(s) clipped (saturated) at 9500" in err
    m = json.loads((tmp_path / "m.json").read_text())
    flags = [f for v in m["views"] for q in v["quality"].values() for f in q["flags"]]
    assert any(f.startswith("saturated:") for f in flags)

