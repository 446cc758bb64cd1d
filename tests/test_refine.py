"""The least-squares refinement: exact without noise, efficient, honest and robust with noise."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conecal.errors import ConecalError
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron, PointPhantom, PointSet
from conecal.calibration.refine.per_view import refine_per_view
from conecal.uncertainty.crlb import crlb
from conecal.measurements import simulate_markers
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.calibration.pipeline import calibrate_best

from conftest import random_geometry, random_octahedron_pose

KEYS = ("beta_deg", "gamma_deg", "source_mm", "detector_ref_mm", "sdd_mm", "principal_point_mm", "phantom_center_mm")


def values(r):
    g = r.geometry
    return np.concatenate([[g.beta_deg, g.gamma_deg], g.source[:2], g.detector_ref, [g.D_mm], g.principal_point_mm,
                           r.phantom_center_mm])


def truth_values(g, c):
    return np.concatenate([[g.beta_deg, g.gamma_deg], g.source[:2], g.detector_ref, [g.D_mm], g.principal_point_mm, c])


def stds(r):
    s = r.std
    return np.concatenate([[s["beta_deg"], s["gamma_deg"]], s["source_mm"][:2], s["detector_ref_mm"], [s["sdd_mm"]],
                           s["principal_point_mm"], s["phantom_center_mm"]])


def test_noiseless_any_angles(rng):
    for _ in range(30):
        g = random_geometry(rng)
        ph, c, A = random_octahedron_pose(rng, g)
        angles = np.sort(rng.uniform(0, 360, rng.integers(3, 12)))
        r = calibrate_best(simulate_markers(g, ph, ph.points_mm(c, A), angles), "refine")
        np.testing.assert_allclose(values(r), truth_values(g, c), atol=1e-7 * g.D_mm)
        assert r.rms_mm < 1e-8 and not r.outliers


def test_noiseless_shift_and_point_set_and_point(rng):
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    e = np.array([0.02, -0.03, 1.0]) / np.linalg.norm([0.02, -0.03, 1.0])
    m = simulate_markers(g, ph, ph.points_mm(c, A), [0, 60, 130, 200, 0, 90], shifts_mm=[0, 0, 0, 0, 10, -15],
                         shift_direction=e)
    r = calibrate_best(m, "refine")
    np.testing.assert_allclose(r.shift_direction, e, atol=1e-9)
    assert "shift_direction" in r.std
    # a helix of 10 balls, any angles, start from DLT poses (eq. 31)
    t = np.linspace(0, 2 * np.pi, 10)
    helix = PointSet({f"b{i}": [15 * math.cos(a), 15 * math.sin(a), -20 + 4 * a] for i, a in enumerate(t)})
    pts = helix.points_mm([2.0, 1.0, 0.0], Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix())
    r = calibrate_best(simulate_markers(g, helix, pts, np.arange(0, 360, 20.0)))
    assert r.geometry.isclose(g, atol_mm=1e-7, atol_rad=1e-9)
    # the point phantom of section 5, beta held at 0
    g0 = ScannerGeometry.from_deg(beta_deg=0, gamma_deg=3, source_mm=(101, 2), detector_ref_mm=(-50, 1, -3))
    pp = PointPhantom(30.0)
    r = calibrate_best(simulate_markers(g0, pp, pp.points_mm(12.0, 0.4), np.arange(0, 360, 30.0)), "refine")
    assert r.geometry.isclose(g0, atol_mm=1e-7, atol_rad=1e-9) and "beta_rad" in r.fixed


def test_two_balls_at_different_heights_noiseless(rng):
    """Noo et al. (2000): two balls; the start assumes beta = 0, the refinement frees it."""
    ph = PointSet({"a": [0.0, 0.0, -12.0], "b": [0.0, 0.0, 12.0]})
    for _ in range(5):
        g = random_geometry(rng, max_angle_deg=8.0)
        A = Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix()
        c = rng.uniform(-0.15, 0.15, 3) * g.source_mm[0]
        pts = ph.points_mm(c, A)
        r = calibrate_best(simulate_markers(g, ph, pts, np.arange(0, 360, 10.0)), "refine")
        assert r.geometry.isclose(g, atol_mm=1e-6 * g.D_mm, atol_rad=1e-8), (r.geometry, g)
        assert "rot_z" in r.fixed  # the turn about the line through two points is not seen
    # with noise the uncertainty is honest (beta is weakly determined by two balls)
    g = section7_geometry()
    pts = ph.points_mm([20.0, 10.0, 1.0], np.eye(3))
    r = calibrate_best(simulate_markers(g, ph, pts, np.arange(0, 360, 10.0), noise_mm=0.01, rng=4), "refine")
    assert abs(r.geometry.beta_deg - g.beta_deg) < 4 * r.std["beta_deg"]


def test_per_view_refinement_noiseless():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    out = refine_per_view(simulate_markers(g, ph, ph.points_mm(c, A), [0, 33]))
    for p, ang in zip(out.poses, (0, 33)):
        assert p["sdd_mm"] == pytest.approx(g.D_mm, rel=1e-9)
        truth = g.pose(math.radians(ang)).transformed(A.T, -A.T @ c)
        np.testing.assert_allclose(p["source_in_phantom_mm"], truth.source_mm, atol=1e-7)


def test_crlb_efficiency_and_coverage_small_monte_carlo():
    """36 views, 0.01 mm noise: the refined fit reaches the Cramer-Rao bound, its 95 % intervals hold."""
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    angles = np.arange(0, 360, 10.0)
    bound = crlb(g, ph, angles_deg=angles, noise_mm=0.01, center_mm=c, R_phantom2scanner=A)["std"]
    b = np.concatenate([[bound["beta_deg"], bound["gamma_deg"]], bound["source_mm"][:2], bound["detector_ref_mm"],
                        [bound["sdd_mm"]], bound["principal_point_mm"], bound["phantom_center_mm"]])
    rng = np.random.default_rng(7)
    truth = truth_values(g, c)
    errs, inside, inside_D = [], [], []
    for _ in range(120):
        r = calibrate_best(simulate_markers(g, ph, ph.points_mm(c, A), angles, noise_mm=0.01, rng=rng), "refine")
        err = values(r) - truth
        errs.append(err)
        inside.append(np.abs(err) <= r.t95 * stds(r))
        lo, hi = r.interval95("sdd_mm")  # the reported interval, against the true D
        inside_D.append(lo <= g.D_mm <= hi)
    errs = np.array(errs)
    ratio = errs.std(0) / b
    assert np.all((ratio > 0.8) & (ratio < 1.2)), ratio  # sampling spread of 120 trials: about 6 %
    cover = np.mean(inside)
    assert 0.92 <= cover <= 0.98, cover
    # 120 trials at 95 % coverage: 108-119 inside but for 1 % of seeds (binomial)
    assert 108 <= sum(inside_D) <= 119, sum(inside_D)


def test_outliers_are_flagged_and_harmless():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    angles = np.arange(0, 360, 10.0)
    rng = np.random.default_rng(11)
    clean, dirty, flagged = [], [], []
    for _ in range(8):
        seed = int(rng.integers(1 << 30))
        m0 = simulate_markers(g, ph, ph.points_mm(c, A), angles, noise_mm=0.01, rng=seed)
        m1 = simulate_markers(g, ph, ph.points_mm(c, A), angles, noise_mm=0.01, rng=seed, outliers=(0.05, 1.0, 5.0))
        r0, r1 = calibrate_best(m0, "refine"), calibrate_best(m1, "refine")
        clean.append(values(r0) - truth_values(g, c))
        dirty.append(values(r1) - truth_values(g, c))
        moved = {(k, lab) for k, (v0, v1) in enumerate(zip(m0.views, m1.views)) for lab in v0.markers
                 if np.linalg.norm(v0.markers[lab] - v1.markers[lab]) > 0.5}
        got = {(o["view"], o["label"]) for o in r1.outliers}
        assert moved <= got and len(got - moved) <= 2
        flagged.append(len(moved))
    assert sum(flagged) > 40
    rc, rd = np.sqrt(np.mean(np.square(clean), 0)), np.sqrt(np.mean(np.square(dirty), 0))
    assert np.all(rd <= 1.5 * rc + 1e-4), rd / rc


def test_fixed_parameters():
    g = ScannerGeometry.from_deg(beta_deg=0, gamma_deg=4, source_mm=(101, 1), detector_ref_mm=(-50, 0, 0))
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    m = simulate_markers(g, ph, ph.points_mm(c, A), np.arange(0, 360, 45.0), noise_mm=0.01, rng=2)
    r = calibrate_best(m, "refine", fixed=("beta_rad",), fixed_values={"beta_rad": 0.0})
    assert r.geometry.beta_rad == 0.0 and r.std["beta_deg"] is None  # held, not measured with std 0
    d = r.to_dict()
    assert d["fixed_parameters"] == ["beta_deg"] and d["std"]["beta_deg"] is None and d["ci95_halfwidth"]["beta_deg"] is None
    (h,) = r.held
    assert h["parameter"] == "beta_deg" and h["held_by"] == "caller" and h["testable"] and not h["contradicted"]
    assert abs(h["freed_value"]) < 4 * h["freed_std"]  # the truth is 0: the data agree
    assert not any("beta_deg" in w for w in r.warnings)  # the caller's own hold, not contradicted: nothing to say
    free = calibrate_best(m, "refine")
    assert r.std["sdd_mm"] / r.sigma_mm <= free.std["sdd_mm"] / free.sigma_mm * 1.0001  # a constraint only helps
    with pytest.raises(ConecalError, match="cannot hold"):
        calibrate_best(m, "refine", fixed=("nonsense",))


def test_bundle_adjustment_recovers_phantom_errors():
    """A phantom made to a tolerance: 0.05 mm errors in its vertices, found by bundle adjustment."""
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    rng = np.random.default_rng(5)
    err = rng.normal(0, 0.05, (6, 3))
    err[0] = 0  # keep the known distance +t/-t exact
    err[1] = 0
    true_q = ph.offsets_mm + err
    pts = {lab: c + A @ q for lab, q in zip(ph.labels, true_q)}
    m = simulate_markers(g, ph, pts, np.arange(0, 360, 5.0), noise_mm=0.005, rng=rng)
    plain = calibrate_best(m, "refine")
    ba = calibrate_best(m, "refine", bundle=True, known_distance=("+t", "-t", 80.0))
    assert ba.phantom_deviation_mm["rms_mm"] == pytest.approx(np.sqrt((err**2).sum(1).mean()), rel=0.35)
    e_plain = abs(plain.geometry.D_mm - g.D_mm) + abs(plain.geometry.Pv_mm - g.Pv_mm)
    e_ba = abs(ba.geometry.D_mm - g.D_mm) + abs(ba.geometry.Pv_mm - g.Pv_mm)
    assert e_ba < e_plain
    assert ba.rms_mm < 0.5 * plain.rms_mm


def test_too_few_observations():
    ph = PointPhantom(30.0)
    g0 = ScannerGeometry.from_deg(beta_deg=0, gamma_deg=3, source_mm=(101, 2), detector_ref_mm=(-50, 1, -3))
    m = simulate_markers(g0, ph, ph.points_mm(12.0, 0.4), [0, 90, 180, 270])
    with pytest.raises(ConecalError, match="free parameters"):
        calibrate_best(m, "refine", robust=False)


def test_held_parameter_contradicted_by_the_data_is_said():
    """Holding beta at 0 on a scanner tilted by -5 deg: the data contradict it, and the warning says so."""
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    m = simulate_markers(section7_geometry(), ph, ph.points_mm(c, A), np.arange(0, 360, 45.0), noise_mm=0.01, rng=2)
    r = calibrate_best(m, "refine", fixed=("beta_rad",), fixed_values={"beta_rad": 0.0})
    (h,) = r.held
    assert h["contradicted"] and abs(h["freed_value"] - (-5.0)) < 0.5
    assert any("beta_deg" in w and "contradict" in w for w in r.warnings)


def test_point_phantom_holds_beta_and_says_what_it_costs():
    """Section 5 on a scanner tilted by -5 deg: beta is reported held (no std), the warning names it, and the
    price it gives (Pv per degree) explains the error of Pv."""
    g = section7_geometry()
    pp = PointPhantom(20.0)
    m = simulate_markers(g, pp, pp.points_mm(10.0, 0.3), np.arange(0, 360, 10.0), noise_mm=0.005, rng=1)
    r = calibrate_best(m)
    d = r.to_dict()
    assert d["fixed_parameters"] == ["beta_deg"] and d["std"]["beta_deg"] is None
    (h,) = d["held_parameters"]
    assert h["held_by"] == "method" and not h["testable"] and "section 5" in h["reason"]
    assert any(w.startswith("beta_deg is held at 0") and "cannot test" in w for w in r.warnings)
    # the error of Pv is what a wrong beta costs: effect per degree times the true beta
    predicted = h["effect_per_unit"]["Pv_mm"] * (0.0 - g.beta_deg)
    assert abs((r.geometry.Pv_mm - g.Pv_mm) - predicted) < 0.15 * abs(predicted)


def test_views_at_a_wrong_angle_named_with_the_angle_they_fit():
    """Two views' angles swapped: both are left out, named, and the angle each fits is the other's."""
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    angles = np.arange(0, 360, 30.0)
    m = simulate_markers(section7_geometry(), ph, ph.points_mm(c, A), angles, noise_mm=0.005, rng=3)
    views = list(m.views)
    views[2], views[5] = (type(views[2])(angle_deg=views[5].angle_deg, markers=views[2].markers),
                          type(views[5])(angle_deg=views[2].angle_deg, markers=views[5].markers))
    r = calibrate_best(type(m)(phantom=ph, views=views))
    got = {o["view"]: o for o in r.misfit_views}
    assert set(got) == {2, 5} and got[2]["swapped_with"] == 5 and got[5]["swapped_with"] == 2
    assert abs(got[2]["fits_angle_deg"] - 60.0) < 0.05 and abs(got[5]["fits_angle_deg"] - 150.0) < 0.05
    assert r.geometry.isclose(section7_geometry(), atol_mm=0.05, atol_rad=1e-3)  # left out: the rest is right
    from conecal.calibration.pipeline import diagnose_bad_fit
    assert "swapped" in diagnose_bad_fit(type(m)(phantom=ph, views=views), r)


#: Entries of the std block that are 0 by definition, not by a hold: Fz (the central plane holds the source) and,
#: for the point phantom, the circle's centre on the axis.
DEFINED_ZERO = {"source_mm[2]"}
DEFINED_ZERO_POINT = {"source_mm[2]", "phantom_center_mm[0]", "phantom_center_mm[1]"}


def _std_entries(std):
    for k, v in std.items():
        for i, x in enumerate(v if isinstance(v, list) else [v]):
            yield (f"{k}[{i}]" if isinstance(v, list) else k), x


@pytest.mark.parametrize("phantom, options", [
    (p, o) for p in ("octahedron", "point", "helix", "two balls", "column")
    for o in ({}, {"fixed": ("gamma_rad", "D_mm")}, {"bundle": True})
    if not (p == "point" and o.get("bundle"))])  # one point has no coordinates of its own to fit
def test_no_parameter_silently_held_with_std_zero(phantom, options):
    """Every phantom and option: a std of exactly 0 only where 0 is a definition; a held parameter has std None and
    is named in fixed_parameters (and, when the method holds it, in a warning)."""
    from conecal.model.parameters import STD_KEYS
    c, A = section7_octahedron_pose()
    helix = {f"b{i}": [15 * math.cos(i), 15 * math.sin(i), -20 + 5 * i] for i in range(8)}
    ph, pts = {"octahedron": lambda: (Octahedron(40.0), Octahedron(40.0).points_mm(c, A)),
               "point": lambda: (PointPhantom(20.0), PointPhantom(20.0).points_mm(10.0, 0.3)),
               "helix": lambda: (PointSet(helix), PointSet(helix).points_mm([1, 2, 3])),
               "two balls": lambda: (PointSet({"a": [0, 0, -12], "b": [3, 0, 12]}),
                                     PointSet({"a": [0, 0, -12], "b": [3, 0, 12]}).points_mm([10, 5, 1])),
               "column": lambda: (PointSet({f"b{i}": [10, 0, -20 + 6 * i] for i in range(6)}),
                                  PointSet({f"b{i}": [10, 0, -20 + 6 * i] for i in range(6)}).points_mm([1, 2, 3]))}[phantom]()
    m = simulate_markers(section7_geometry(), ph, pts, np.arange(0, 360, 20.0), noise_mm=0.005, rng=1)
    d = calibrate_best(m, **options).to_dict()
    held = set(d["fixed_parameters"])
    defined = DEFINED_ZERO_POINT if phantom == "point" else DEFINED_ZERO
    where = {(k if i is None else f"{k}[{i}]"): p for p, (k, i) in STD_KEYS.items()}
    for name, x in _std_entries(d["std"]):
        if x is None:
            assert where[name] in held, (name, held)
        else:
            assert x > 0 or name in defined, (name, x)
    for h in d["held_parameters"]:
        assert h["parameter"] in held
        if h["held_by"] == "method":
            assert any(w.startswith(f"{h['parameter']} is held") for w in d.get("warnings", []))
