"""The geometry model against an independent ray-plane intersection, and its round trips."""

import doctest
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import conecal.model.geometry
from conecal.errors import ConecalError
from conecal.model.geometry import ScannerGeometry, ViewPose, R_scanner2det, rot_z
from conecal.model.section7 import section7_geometry

from conftest import random_geometry


def ray_plane_uv(F, R, eu, ev, p):
    """Independent forward model: intersect the ray F -> p with the plane R + u eu + v ev."""
    n = np.cross(eu, ev)
    d = p - F
    t = ((R - F) @ n) / (d @ n)
    x = F + t * d
    return np.array([(x - R) @ eu, (x - R) @ ev])


def test_doctests():
    assert doctest.testmod(conecal.model.geometry).failed == 0


def test_detector_axes_as_in_notes():
    b, g = math.radians(-7), math.radians(3)
    M = R_scanner2det(b, g)
    cb, sb, cg, sg = math.cos(b), math.sin(b), math.cos(g), math.sin(g)
    np.testing.assert_allclose(M[0], [cb, 0, -sb], atol=1e-15)
    np.testing.assert_allclose(M[1], [sg * sb, cg, sg * cb], atol=1e-15)
    np.testing.assert_allclose(M[2], [cg * sb, -sg, cg * cb], atol=1e-15)
    np.testing.assert_allclose(np.cross(M[1], M[2]), M[0], atol=1e-15)  # (u, v, xi) right-handed
    # section 7's body-fixed description: (GB)^T = R_y(beta) R_x(gamma)
    Ry = Rotation.from_euler("y", b).as_matrix()
    Rx = Rotation.from_euler("x", g).as_matrix()
    np.testing.assert_allclose(M.T, Ry @ Rx, atol=1e-15)


def test_table1_values():
    g = section7_geometry()
    assert g.D_mm == pytest.approx(150.425, abs=5e-4)
    assert g.Pu_mm == pytest.approx(0.079, abs=1e-3)  # the table truncates 0.0795
    assert g.Pv_mm == pytest.approx(-13.198, abs=5e-4)
    # the convention-free check of the notes: D^2 + Pu^2 + Pv^2 = |F - R|^2
    assert g.D_mm**2 + g.Pu_mm**2 + g.Pv_mm**2 == pytest.approx(151**2 + 1, rel=1e-12)


def test_projection_matches_ray_plane_intersection(rng):
    for _ in range(200):
        g = random_geometry(rng)
        M = g.R_scanner2det
        pts = rng.uniform(-0.3, 0.3, (5, 3)) * g.source_mm[0]
        for ang in rng.uniform(-np.pi, np.pi, 3):
            uv = g.project(pts, ang)
            Rz = rot_z(ang)
            for p, q in zip(pts, uv):
                ref = ray_plane_uv(g.source, g.detector_ref, M[1], M[2], Rz @ p)
                np.testing.assert_allclose(q, ref, rtol=0, atol=1e-9 * g.D_mm)


def test_central_ray_hits_principal_point(rng):
    for _ in range(50):
        g = random_geometry(rng)
        xi = g.R_scanner2det[0]
        p = g.source - 0.4 * g.D_mm * xi
        np.testing.assert_allclose(g.project(p)[0], g.principal_point_mm, atol=1e-9)


def test_omega_round_trip(rng):
    for _ in range(300):
        g = random_geometry(rng)
        h = ScannerGeometry.from_omega_vector(g.omega)
        assert h.isclose(g, atol_mm=1e-9 * g.D_mm)
        assert eval(repr(g), {"ScannerGeometry": ScannerGeometry}) == g


def test_pose_and_projection_matrix_round_trip(rng):
    for _ in range(100):
        g = random_geometry(rng)
        ang, s = rng.uniform(-np.pi, np.pi), rng.uniform(-20, 20)
        e = rng.normal(size=3)
        e /= np.linalg.norm(e)
        pose = g.pose(ang, s, e)
        assert pose.D_mm == pytest.approx(g.D_mm, rel=1e-12)
        np.testing.assert_allclose(pose.principal_point_mm, g.principal_point_mm, atol=1e-9)
        P = g.projection_matrix(ang, s, e)
        pts = rng.uniform(-0.3, 0.3, (6, 3)) * g.source_mm[0]
        h = np.hstack([pts, np.ones((6, 1))]) @ P.T
        np.testing.assert_allclose(h[:, :2] / h[:, 2:], g.project(pts, ang, s, e), atol=1e-9 * g.D_mm)
        np.testing.assert_allclose(pose.project(pts), g.project(pts, ang, s, e), atol=1e-9 * g.D_mm)
        back = ViewPose.from_projection_matrix(-3.7 * P)  # any scale, either sign
        for name in ("source_mm", "detector_origin_mm", "u_axis", "v_axis"):
            np.testing.assert_allclose(getattr(back, name), getattr(pose, name), atol=1e-8 * g.D_mm)


@pytest.mark.parametrize("seq", ["xyz", "zyx", "ZXZ", "XYZ", "zxy", "YZX"])
def test_euler_conventions_to_paper_frame(rng, seq):
    """A geometry described in another frame with Euler angles of any convention comes back."""
    for _ in range(40):
        g = random_geometry(rng)
        phi, dz = rng.uniform(-np.pi, np.pi), rng.uniform(-30, 30)
        # the user's frame: rotated by phi about z and with its origin dz above the central plane
        R_paper2user = rot_z(phi)
        to_user = lambda x: R_paper2user @ x + np.array([0, 0, dz])  # noqa: E731
        M = g.R_scanner2det
        det_rot = np.stack([R_paper2user @ M[0], R_paper2user @ M[1], R_paper2user @ M[2]], 1)  # columns xi, u, v
        # Euler angles of the rotation taking the ideal detector (normal +x, u +y, v +z) to this one
        angles = Rotation.from_matrix(det_rot).as_euler(seq, degrees=True)
        h, frame = ScannerGeometry.from_euler(seq, angles, source_mm=to_user(g.source),
                                              detector_ref_mm=to_user(g.detector_ref), axis_point_mm=(0, 0, 5.0))
        assert h.isclose(g, atol_mm=1e-8 * g.D_mm, atol_rad=1e-10)
        np.testing.assert_allclose(frame.apply(to_user(np.array([1.0, 2.0, 3.0]))), [1, 2, 3], atol=1e-8 * g.D_mm)


def test_from_pose_with_tilted_axis(rng):
    g = random_geometry(rng)
    Rt = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()  # a user frame in which the axis is not z
    pose = g.pose().transformed(Rt, [5.0, -3.0, 2.0])
    h, frame = ScannerGeometry.from_pose(pose, axis_point_mm=[5.0, -3.0, 2.0], axis_direction=Rt @ [0, 0, 1])
    assert h.isclose(g, atol_mm=1e-8 * g.D_mm, atol_rad=1e-10)


def test_invalid_geometry_messages():
    with pytest.raises(ConecalError, match="90 deg"):
        ScannerGeometry.from_deg(beta_deg=95, gamma_deg=0, source_mm=(100, 0), detector_ref_mm=(-50, 0, 0))
    with pytest.raises(ConecalError, match="not in front"):
        ScannerGeometry.from_deg(beta_deg=0, gamma_deg=0, source_mm=(-100, 0), detector_ref_mm=(50, 0, 0))
    with pytest.raises(ConecalError, match="non-finite"):
        ScannerGeometry.from_deg(beta_deg=0, gamma_deg=0, source_mm=(float("nan"), 0), detector_ref_mm=(50, 0, 0))
    g = section7_geometry()
    with pytest.raises(ConecalError, match="behind the source"):
        g.project([[200.0, 0, 0]])
