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
