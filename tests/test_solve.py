"""The analytic solvers: exact on noiseless data from an independent forward model, loud on bad data."""

import math

import numpy as np
import pytest

from conecal.errors import ConecalError, DegenerateConfigurationError, InconsistentDataError
from conecal.measurements import Measurements, View
from conecal.model.geometry import ScannerGeometry, rot_z
from conecal.uncertainty.montecarlo import two_view_noise_study
from conecal.model.phantoms import Octahedron, PointPhantom, rotation_h_then_t
from conecal.measurements import simulate_markers
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.calibration.analytic import calibrate, single_view_pose, view_coefficients

from conftest import random_geometry, random_octahedron_pose


def assert_geometry_close(est, g, rel=1e-9):
    scale = g.D_mm
    err = est.omega - g.omega
    assert np.all(np.abs(err[:2]) < rel), err
    assert np.all(np.abs(err[2:]) < rel * scale), err
    assert np.all(np.abs(est.detector_ref - g.detector_ref) < rel * scale)


def test_two_view_noiseless_property(rng):
    """Hundreds of random geometries and phantom poses: every parameter to 1e-9 relative."""
    for _ in range(300):
        g = random_geometry(rng)
        ph, c, A = random_octahedron_pose(rng, g)
        a0 = rng.uniform(-180, 180)
        m = simulate_markers(g, ph, ph.points_mm(c, A), [a0, a0 + 180 * rng.choice([-1, 1])])
        r = calibrate(m)
        assert r.method == "two-view"
        assert_geometry_close(r.geometry, g)
        np.testing.assert_allclose(r.phantom_center_mm, c, atol=1e-9 * g.D_mm)
        np.testing.assert_allclose(r.R_phantom2scanner, A, atol=1e-9)
        assert r.rms_mm < 1e-9 * g.D_mm


def test_section7_noiseless():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    r = calibrate(simulate_markers(g, ph, ph.points_mm(c, A), [0, 180]))
    assert_geometry_close(r.geometry, g, rel=1e-12)
    assert r.geometry.D_mm == pytest.approx(150.4254, abs=1e-4)


def test_single_view_pose_is_exact(rng):
    for _ in range(100):
        g = random_geometry(rng)
        ph, c, A = random_octahedron_pose(rng, g)
        ang = rng.uniform(-np.pi, np.pi)
        m = simulate_markers(g, ph, ph.points_mm(c, A), [math.degrees(ang)])
        p = single_view_pose(view_coefficients(ph, m.views[0]))
        assert p.D_mm == pytest.approx(g.D_mm, rel=1e-9)
        assert p.D_values_mm[0] == pytest.approx(p.D_values_mm[1], rel=1e-9)
        np.testing.assert_allclose(p.principal_point_mm, g.principal_point_mm, atol=1e-9 * g.D_mm)
        # Theta = GB Rz(angle) A (eq. 9) and F - p0 in the detector frame (eq. 25)
        M = g.R_scanner2det
        np.testing.assert_allclose(p.Theta, M @ rot_z(ang) @ A, atol=1e-9)
        np.testing.assert_allclose(p.source_det_mm, M @ (g.source - rot_z(ang) @ c), atol=1e-9 * g.D_mm)
        # the pose in the phantom frame equals the geometry's pose expressed in Otsh
        truth = g.pose(ang).transformed(A.T, -A.T @ c)
        vp = p.pose_in_phantom
        np.testing.assert_allclose(vp.source_mm, truth.source_mm, atol=1e-8 * g.D_mm)
        np.testing.assert_allclose(vp.detector_origin_mm, truth.detector_origin_mm, atol=1e-8 * g.D_mm)
        np.testing.assert_allclose(vp.u_axis, truth.u_axis, atol=1e-9)


def test_single_view_method_from_calibrate():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    r = calibrate(simulate_markers(g, ph, ph.points_mm(c, A), [17.0]))
    assert r.method == "single-view" and r.geometry is None
    assert r.poses[0].D_mm == pytest.approx(g.D_mm, rel=1e-12)
    assert r.to_dict()["format"] == "conecal/poses@1"


def test_shift_direction(rng):
    for _ in range(50):
        g = random_geometry(rng)
        ph, c, A = random_octahedron_pose(rng, g)
        e = rng.normal(size=3) * [0.1, 0.1, 1]
        e /= np.linalg.norm(e)
        s = rng.uniform(5, 20)
        # the paper's four views, and also a single shifted view (eq. 25)
        for angles, shifts in (([0, 180, 0, 180], [0, 0, s, s]), ([40, 220, 100], [0, 0, -s])):
            m = simulate_markers(g, ph, ph.points_mm(c, A), angles, shifts_mm=shifts, shift_direction=e)
            r = calibrate(m)
            np.testing.assert_allclose(r.shift_direction, e, atol=1e-9)
            assert r.extra["shift_scale"] == pytest.approx(1.0, abs=1e-9)
            assert r.rms_mm < 1e-9 * g.D_mm


@pytest.mark.parametrize("angles", [[0, 90, 180, 270], [30, 120, 210, 300], [270, 0, 180, 90],
                                    list(np.arange(0, 360, 10.0)), [5, 47, 131, 200, 333]])
def test_beta_zero_noiseless(rng, angles):
    for _ in range(60):
        g = random_geometry(rng, beta_zero=True)
        ph = PointPhantom(rng.uniform(0.05, 0.3) * g.source_mm[0])
        z = rng.choice([-1, 1]) * rng.uniform(0.05, 0.2) * g.source_mm[0]
        pts = ph.points_mm(z, rng.uniform(-np.pi, np.pi))
        r = calibrate(simulate_markers(g, ph, pts, angles))
        assert r.method.startswith("beta-zero")
        assert_geometry_close(r.geometry, g)
        np.testing.assert_allclose(r.extra["point_mm"], pts["p"], atol=1e-9 * g.D_mm)
        np.testing.assert_allclose(r.phantom_center_mm, [0, 0, z], atol=1e-9 * g.D_mm)


def test_beta_zero_bias_when_detector_is_tilted():
    """Section 5 assumes beta = 0: a tilt of 0.1 deg biases Pv by a few tenths of a mm (notes: -0.26 mm)."""
    g7 = section7_geometry()
    g = ScannerGeometry.from_omega(beta_rad=math.radians(0.1), gamma_rad=g7.gamma_rad, Fx_mm=101, Fy_mm=1,
                                   D_mm=g7.D_mm, Pu_mm=g7.Pu_mm, Pv_mm=g7.Pv_mm)
    ph = PointPhantom(40.0)
    r = calibrate(simulate_markers(g, ph, ph.points_mm(10.0, 0.3), [0, 90, 180, 270]))
    assert 0.1 < abs(r.geometry.Pv_mm - g.Pv_mm) < 0.5
    assert any("beta = 0" in w for w in r.warnings)


def test_noise_grows_linearly_seeded_monte_carlo():
    """Two-view method on the section 7 setup at 0.01 mm noise: the sizes of the notes (D ~ 0.07 mm)."""
    st = two_view_noise_study([0.005, 0.02], trials=60, seed=3)
    names = st.parameters
    rms = dict(zip(names, st.rms[1]))
    assert 0.08 < rms["D_mm"] < 0.25  # 0.02 mm noise: about 2 x 0.07
    assert 0.02 < rms["beta_deg"] < 0.06
    ratio = st.rms[1] / st.rms[0]
    assert np.all((ratio > 2.5) & (ratio < 6.0))  # four times the noise, about four times the error


# -- bad data ------------------------------------------------------------------------------------
def _section7(angles=(0, 180), A=None, noise=0.0, **kw):
    g = section7_geometry()
    c, A0 = section7_octahedron_pose()
    ph = Octahedron(40.0)
    return simulate_markers(g, ph, ph.points_mm(c, A0 if A is None else A), angles, noise_mm=noise, rng=0, **kw)


def test_declared_angles_contradicted():
    m = _section7(angles=(0, 170))
    bad = Measurements(m.phantom, [m.views[0], View(angle_deg=180.0, markers=m.views[1].markers)])
    with pytest.raises(InconsistentDataError, match="turned by 170"):
        calibrate(bad)


def test_no_pair_pi_apart():
    m = _section7(angles=(0, 90))
    with pytest.raises(DegenerateConfigurationError, match="180 deg apart"):
        calibrate(m, "two-view")


def test_mirrored_v_axis():
    m = _section7()
    flipped = Measurements(m.phantom, [View(angle_deg=v.angle_deg, markers={k: uv * [1, -1] for k, uv in v.markers.items()})
                                       for v in m.views])
    with pytest.raises(InconsistentDataError, match="mirrored"):
        calibrate(flipped)


def test_h_axis_perpendicular_to_rotation_axis():
    A = rotation_h_then_t(math.radians(30), math.radians(87))
    with pytest.raises(DegenerateConfigurationError, match="alpha_zh"):
        calibrate(_section7(A=A))


def test_opposite_vertices_on_one_ray():
    g = section7_geometry()
    c = np.zeros(3)
    # t axis along the line from the centre to the source
    t = g.source / np.linalg.norm(g.source)
    s = np.cross([0, 0, 1.0], t)
    s /= np.linalg.norm(s)
    A = np.stack([t, s, np.cross(t, s)], 1)
    ph = Octahedron(40.0)
    m = simulate_markers(g, ph, ph.points_mm(c, A), [0, 180])
    with pytest.raises(DegenerateConfigurationError, match="one ray"):
        calibrate(m)


def test_point_on_axis_and_in_central_plane():
    g = ScannerGeometry.from_deg(beta_deg=0, gamma_deg=2, source_mm=(100, 0), detector_ref_mm=(-50, 0, 0))
    ph = PointPhantom(30.0)
    on_axis = simulate_markers(g, ph, {"p": np.array([0.0, 0.0, 10.0])}, [0, 90, 180, 270])
    with pytest.raises(DegenerateConfigurationError, match="rotation axis"):
        calibrate(on_axis)
    central = simulate_markers(g, ph, ph.points_mm(0.0, 0.2), [0, 90, 180, 270])
    with pytest.raises(DegenerateConfigurationError, match="central plane"):
        calibrate(central)


def test_beta_zero_wrong_rotation_sense():
    g = ScannerGeometry.from_deg(beta_deg=0, gamma_deg=2, source_mm=(100, 0), detector_ref_mm=(-50, 0, 0))
    ph = PointPhantom(30.0)
    m = simulate_markers(g, ph, ph.points_mm(10.0, 0.2), [0, 90, 180, 270])
    neg = Measurements(ph, [View(angle_deg=-v.angle_deg, markers=v.markers) for v in m.views])
    with pytest.raises(InconsistentDataError, match="wrong way"):
        calibrate(neg)


def test_beta_zero_declared_angles_contradicted():
    g = ScannerGeometry.from_deg(beta_deg=0, gamma_deg=2, source_mm=(100, 0), detector_ref_mm=(-50, 0, 0))
    ph = PointPhantom(30.0)
    angles = np.arange(0, 360, 20.0)
    m = simulate_markers(g, ph, ph.points_mm(10.0, 0.2), angles, noise_mm=0.002, rng=4)
    assert calibrate(m).rms_mm < 0.005  # the right angles pass with noise
    wrong = Measurements(ph, [View(angle_deg=1.1 * v.angle_deg, markers=v.markers) for v in m.views])
    with pytest.raises(InconsistentDataError, match="declared stage angles"):
        calibrate(wrong)


def test_beta_zero_view_counts():
    g = ScannerGeometry.from_deg(beta_deg=0, gamma_deg=2, source_mm=(100, 0), detector_ref_mm=(-50, 0, 0))
    ph = PointPhantom(30.0)
    with pytest.raises(DegenerateConfigurationError, match="90 deg steps"):
        calibrate(simulate_markers(g, ph, ph.points_mm(10.0, 0.2), [0, 80, 180, 270]))
    with pytest.raises(DegenerateConfigurationError, match="3 views"):
        calibrate(simulate_markers(g, ph, ph.points_mm(10.0, 0.2), [0, 90, 180]))


def test_method_phantom_mismatch():
    with pytest.raises(ConecalError, match="point phantom"):
        calibrate(_section7(), "beta-zero")
