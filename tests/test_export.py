"""Exports round-trip: a point projected through each toolkit's geometry lands where conecal puts it."""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conecal.model.detector import DetectorGrid
from conecal.toolkits.export import (astra_vectors, cil_vectors, export, import_astra, import_rtk, pixel_matrices,
                            pose_from_pixel_matrix, tigre_parameters, R_conecal2rtk)
from conecal.model.section7 import section7_geometry

from conftest import random_geometry

TOL_PX = 1e-6


def setups(rng, n=5):
    out = [(section7_geometry(), DetectorGrid(shape=(1536, 1536), pixel_pitch_mm=0.1, reference_px=(767.5, 767.5)))]
    for _ in range(n):
        g = random_geometry(rng)
        shape = (int(rng.integers(50, 400)), int(rng.integers(50, 400)))
        pitch = (rng.uniform(0.05, 0.5), rng.uniform(0.05, 0.5))
        ref = (rng.uniform(0, shape[0]), rng.uniform(0, shape[1]))
        out.append((g, DetectorGrid(shape=shape, pixel_pitch_mm=pitch, reference_px=ref)))
    return out


def conecal_px(g, det, pts, angles_deg):
    return det.uv_to_px(g.project(pts, np.radians(angles_deg)))  # (V, N, 2) as (row, col)


def ray_plane(src, origin, e1, e2, p):
    """Intersect the ray src -> p with the plane origin + a e1 + b e2; return (a, b)."""
    n = np.cross(e1, e2)
    t = ((origin - src) @ n) / ((p - src) @ n)
    x = src + t * (p - src) - origin
    G = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
    return np.linalg.solve(G, [x @ e1, x @ e2])


def test_detector_grid_convention():
    det = DetectorGrid(shape=(10, 20), pixel_pitch_mm=(0.2, 0.1), reference_px=(4.0, 5.0))
    np.testing.assert_allclose(det.px_to_uv(4.0, 5.0), [0, 0])
    np.testing.assert_allclose(det.px_to_uv(3.0, 6.0), [0.1, 0.2])  # one row up: +v; one column right: +u
    np.testing.assert_allclose(det.uv_to_px(det.px_to_uv(2.5, 7.25)), [2.5, 7.25])


@pytest.fixture
def pts(rng):
    return rng.uniform(-15, 15, (6, 3))


def test_matrices_round_trip(rng, pts):
    angles = np.array([0.0, 33.0, 90.0, 200.0, 359.0])
    for g, det in setups(rng):
        M = pixel_matrices(g, det, angles)
        assert M.shape == (angles.size, 3, 4)
        h = np.einsum("vij,nj->vni", M, np.hstack([pts, np.ones((len(pts), 1))]))
        colrow = h[..., :2] / h[..., 2:]
        ref = conecal_px(g, det, pts, angles)
        np.testing.assert_allclose(colrow[..., ::-1], ref, atol=TOL_PX)
        for k, a in enumerate(angles):
            back = pose_from_pixel_matrix(M[k], det)
            want = g.pose(math.radians(a))
            np.testing.assert_allclose(back.source_mm, want.source_mm, atol=1e-7)
            np.testing.assert_allclose(back.u_axis, want.u_axis, atol=1e-9)
            np.testing.assert_allclose(back.detector_origin_mm, want.detector_origin_mm, atol=1e-7)


def test_astra_documented_formula(rng, pts):
    angles = np.array([0.0, 45.0, 170.0, 300.0])
    for g, det in setups(rng):
        V = astra_vectors(g, det, angles)
        nr, nc = det.shape
        ref = conecal_px(g, det, pts, angles)
        for k in range(len(angles)):
            src, d, u, v = V[k, :3], V[k, 3:6], V[k, 6:9], V[k, 9:]
            for n, p in enumerate(pts):
                # ASTRA: pixel (i, j) centre = d + (j - nc/2 + 0.5) u + (i - nr/2 + 0.5) v
                a, b = ray_plane(src, d, u, v, p)
                col, row = a + nc / 2 - 0.5, b + nr / 2 - 0.5
                np.testing.assert_allclose([row, col], ref[k, n], atol=TOL_PX)
        geom, ang, spread = import_astra(V, det)
        assert geom.isclose(g, atol_mm=1e-7, atol_rad=1e-10)
        np.testing.assert_allclose(ang, angles - angles[0], atol=1e-8)


def test_cil_documented_formula(rng, pts):
    angles = np.array([0.0, 60.0, 181.0])
    for g, det in setups(rng):
        c = cil_vectors(g, det, angles)
        nx, ny = c["panel"]["num_pixels"]
        sx, sy = c["panel"]["pixel_size"]
        ref = conecal_px(g, det, pts, angles)
        for k in range(len(angles)):
            src, cen = c["source_position_set"][k], c["detector_position_set"][k]
            x, y = c["detector_direction_x_set"][k], c["detector_direction_y_set"][k]
            for n, p in enumerate(pts):
                # CIL, origin top-left: pixel (row r, col c) at centre + (c - (nx-1)/2) sx x + ((ny-1)/2 - r) sy y
                a, b = ray_plane(src, cen, sx * x, sy * y, p)
                col, row = a + (nx - 1) / 2, (ny - 1) / 2 - b
                np.testing.assert_allclose([row, col], ref[k, n], atol=TOL_PX)


def _tigre_pixel(t, k, p):
    """TIGRE's documented geometry (computeDeltas): project p to (row iv, column iu)."""
    nV, nU = t["nDetector"]
    dV, dU = t["dDetector"]
    roll, pitch, yaw = t["rotDetector"]
    R = Rotation.from_euler("ZYX", [roll, pitch, yaw]).as_matrix()
    a = t["angles"][k]
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    def pixel(iu, iv):
        q = R @ np.array([0.0, dU * (iu - nU / 2 + 0.5), dV * (nV / 2 - 0.5 - iv)])
        q = q + np.array([-(t["DSD"] - t["DSO"]), t["offDetector"][1], t["offDetector"][0]])
        return Rz @ q - np.array(t["offOrigin"])

    S = Rz @ np.array([t["DSO"], 0.0, 0.0]) - np.array(t["offOrigin"])
    o = pixel(0, 0)
    a_, b_ = ray_plane(S, o, pixel(1, 0) - o, pixel(0, 1) - o, p)
    return b_, a_


def test_tigre_documented_formula(rng, pts):
    angles = np.array([0.0, 90.0, 233.0])
    for g, det in setups(rng):
        t = tigre_parameters(g, det, angles)
        ref = conecal_px(g, det, pts, angles)
        for k in range(len(angles)):
            for n, p in enumerate(pts):
                np.testing.assert_allclose(_tigre_pixel(t, k, p), ref[k, n], atol=TOL_PX)


def test_rtk_through_itk(tmp_path, rng, pts):
    from conecal.toolkits._itk import load_itk_rtk

    itk, rtk = load_itk_rtk()

    angles = np.array([0.0, 20.0, 135.0, 270.0])
    for g, det in setups(rng, n=3):
        files = export(g, det, angles, "rtk", tmp_path / "geo.xml")
        xml = tmp_path / "geo.xml"
        assert xml in files
        r = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
        r.SetFilename(str(xml))
        r.GenerateOutputInformation()
        geo = r.GetOutputObject()
        side = json.loads((tmp_path / "geo.conecal.json").read_text())
        ox, oy, _ = side["rtk"]["projections"]["origin"]
        ref = conecal_px(g, det, pts, angles)
        for k in range(len(angles)):
            M = np.array(itk.array_from_matrix(geo.GetMatrix(k)))
            h = np.hstack([pts @ R_conecal2rtk.T, np.ones((len(pts), 1))]) @ M.T
            xy = h[:, :2] / h[:, 2:]
            col, row = (xy[:, 0] - ox) / det.pitch_col, (xy[:, 1] - oy) / det.pitch_row
            np.testing.assert_allclose(np.stack([row, col], 1), ref[k], atol=TOL_PX)
        geom, ang, spread = import_rtk(xml, det)
        assert geom.isclose(g, atol_mm=1e-6, atol_rad=1e-9)
        np.testing.assert_allclose(ang, angles, atol=1e-7)


def test_export_files_and_errors(tmp_path):
    from conecal.errors import ConecalError

    g = section7_geometry()
    det = DetectorGrid.centred((64, 80), 0.5)
    for target, suffixes in (("matrices", [".npy"]), ("astra", [".npy", ".txt"]), ("tigre", [".json"]),
                             ("cil", [".json"])):
        files = export(g, det, [0, 90], target, tmp_path / f"{target}.out")
        assert [f.suffix for f in files[:-1]] == suffixes and all(f.exists() for f in files)
    assert np.load(tmp_path / "matrices.npy").shape == (2, 3, 4)
    with pytest.raises(ConecalError, match="unknown export target"):
        export(g, det, [0], "octave", tmp_path / "x")
    with pytest.raises(ConecalError, match="no stage angles"):
        export(g, det, [], "astra", tmp_path / "x")


# -- RTK's XML read without itk (compare was > 60 s, loading itk-rtk; issue 13) -----------------------------------
def test_rtk_matrix_is_rtks(rng):
    """conecal's reading of RTK's parameters gives RTK's own matrices, offsets and tilts included."""
    from conecal.toolkits._itk import load_itk_rtk
    from conecal.toolkits.export import rtk_matrix

    itk, rtk = load_itk_rtk()
    geo = rtk.ThreeDCircularProjectionGeometry.New()
    params = [dict(sid=rng.uniform(50, 1000), sdd=rng.uniform(100, 2000) * rng.choice([-1, 1]),
                   gantry=rng.uniform(-400, 400), projection_x=rng.uniform(-20, 20), projection_y=rng.uniform(-20, 20),
                   out_of_plane=rng.uniform(-30, 30), in_plane=rng.uniform(-30, 30), source_x=rng.uniform(-20, 20),
                   source_y=rng.uniform(-20, 20)) for _ in range(12)]
    for d in params:
        geo.AddProjection(d["sid"], d["sdd"], d["gantry"], d["projection_x"], d["projection_y"], d["out_of_plane"],
                          d["in_plane"], d["source_x"], d["source_y"])
    for k, d in enumerate(params):
        np.testing.assert_allclose(rtk_matrix(**d), np.array(itk.array_from_matrix(geo.GetMatrix(k))), atol=1e-9)


_RTK_HEAD = '<?xml version="1.0"?>\n<RTKThreeDCircularGeometry version="{v}">\n'
_RTK_ONE = ("<SourceToIsocenterDistance>1000</SourceToIsocenterDistance>"
            "<SourceToDetectorDistance>{sdd}</SourceToDetectorDistance><Projection><GantryAngle>{a}</GantryAngle>"
            "{extra}<Matrix>{m}</Matrix></Projection>\n")


def _rtk_file(tmp_path, v="3", sdd=1500.0, a="10", extra="", matrix=None):
    from conecal.toolkits.export import rtk_matrix

    m = rtk_matrix(sid=1000.0, sdd=sdd, gantry=10.0) if matrix is None else matrix
    text = _RTK_HEAD.format(v=v) + _RTK_ONE.format(sdd=sdd, a=a, extra=extra, m=" ".join(f"{x:.15g}" for x in
                                                                                         np.ravel(m)))
    p = tmp_path / "g.xml"
    p.write_text(text + "</RTKThreeDCircularGeometry>\n")
    return p


def test_rtk_xml_read_as_rtk_reads_it(tmp_path):
    from conecal.toolkits.export import rtk_matrix, rtk_xml_matrices

    np.testing.assert_allclose(rtk_xml_matrices(_rtk_file(tmp_path))[0], rtk_matrix(sid=1000, sdd=1500, gantry=10))
    np.testing.assert_allclose(rtk_xml_matrices(_rtk_file(tmp_path, v="2"))[0], rtk_matrix(sid=1000, sdd=1500, gantry=10))


@pytest.mark.parametrize("kw, text", [
    ({"v": "4"}, "versions 2 and 3"),
    ({"sdd": 0.0}, "parallel-beam"),
    ({"extra": "<RadiusCylindricalDetector>800</RadiusCylindricalDetector>"}, "cylindrical"),
    ({"a": "1_0"}, "not a finite number"),
    ({"a": "nan"}, "not a finite number"),
    ({"matrix": np.zeros((3, 4))}, "disagree"),
    ({"matrix": np.zeros(11)}, "12 finite numbers"),
])
def test_rtk_xml_refused(tmp_path, kw, text):
    from conecal.errors import ConecalError
    from conecal.toolkits.export import rtk_xml_matrices

    with pytest.raises(ConecalError, match=text):
        rtk_xml_matrices(_rtk_file(tmp_path, **kw))


def test_swig_warning_at_shutdown_is_silenced(tmp_path):
    """itk's SWIG modules warn when the interpreter shuts down (``sys:1: DeprecationWarning: builtin type
    swigvarlink ...``), after a catch_warnings block (the CLI's, pytest's) has set "always": the filter
    load_itk_rtk installs holds then. The shutdown warning is played by an object destroyed at exit (itk itself
    takes a minute to load)."""
    import subprocess
    import sys

    script = tmp_path / "late.py"
    script.write_text(
        "import atexit, sys, types, warnings, _warnings\n"
        "fake = types.ModuleType('itk')\n"
        "fake.RTK = types.ModuleType('itk.RTK')\n"
        "sys.modules['itk'], sys.modules['itk.RTK'] = fake, fake.RTK\n"
        "class Late:\n"
        "    def __del__(self, warn=_warnings.warn):\n"
        "        warn('builtin type swigvarlink has no __module__ attribute', DeprecationWarning)\n"
        "fake.late = Late()\n"
        "import conecal.toolkits._itk as k\n"
        "warnings.simplefilter('error')\n"
        "with warnings.catch_warnings(record=True):\n"  # the command line's block: loaded inside it
        "    warnings.simplefilter('always')\n"
        "    k.load_itk_rtk()\n"
        "    warnings.warn('seen', UserWarning)\n"
        "with warnings.catch_warnings():\n"  # loaded in an inner block, the last list checked lacks the filter
        "    k.load_itk_rtk()\n"
        "with warnings.catch_warnings(record=True):\n"
        "    warnings.simplefilter('always')\n"
        "    warnings.warn('seen', UserWarning)\n"
        "if sys.argv[1] == 'without':\n"
        "    atexit.unregister(k._ignore_at_shutdown)\n")
    runs = {how: subprocess.run([sys.executable, str(script), how], capture_output=True, text=True)
            for how in ("with", "without")}
    assert runs["with"].returncode == 0 and runs["with"].stderr == ""
    assert "swigvarlink" in runs["without"].stderr  # the play shows the warning when the exit filter is missing
