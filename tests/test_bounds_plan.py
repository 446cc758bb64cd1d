"""The paper's error bounds (section 6) hold in trials; planning predicts what the solvers do."""

import numpy as np
import pytest

from conecal.uncertainty.bounds import paper_bounds
from conecal.cli import main
from conecal.model.parameters import PARAMETERS, parameter_vector
from conecal.model.phantoms import Octahedron
from conecal.uncertainty.plan import predict_accuracy, suggest_placement
from conecal.measurements import simulate_markers
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.calibration.analytic import calibrate

from conftest import random_geometry, random_octahedron_pose


def test_paper_bounds_hold_in_trials(rng):
    checked = 0
    for _ in range(10):
        g = random_geometry(rng)
        ph, c, A = random_octahedron_pose(rng, g)
        pts = ph.points_mm(c, A)
        m0 = simulate_markers(g, ph, pts, [0, 180])
        for _ in range(15):
            sig = 1e-4 * g.D_mm
            m = simulate_markers(g, ph, pts, [0, 180], noise_mm=sig, rng=rng)
            dm = max(np.abs(v.markers[k] - w.markers[k]).max() for v, w in zip(m.views, m0.views) for k in v.markers)
            r = calibrate(m, "two-view")
            b = paper_bounds(g, ph, c, A, dm)
            e = r.geometry
            assert abs(e.D_mm - g.D_mm) <= b["D_mm"]
            assert abs(e.Pu_mm - g.Pu_mm) <= b["Pu_mm"]
            assert abs(e.Pv_mm - g.Pv_mm) <= b["Pv_mm"]
            assert abs(e.gamma_deg - g.gamma_deg) <= b["gamma_deg"]
            assert abs(e.beta_deg - g.beta_deg) <= b["beta_deg"]
            checked += 1
    assert checked == 150


def test_bounds_scale_with_delta_m():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    b1 = paper_bounds(g, Octahedron(40.0), c, A, 0.01)
    b2 = paper_bounds(g, Octahedron(40.0), c, A, 0.02)
    assert b2["D_mm"] == pytest.approx(2 * b1["D_mm"], rel=1e-9)
    # a bigger phantom gives smaller bounds (the paper's delta / Delta)
    assert paper_bounds(g, Octahedron(20.0), c, A, 0.01)["D_mm"] > b1["D_mm"]


def test_predicted_two_view_std_matches_monte_carlo():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    pred = predict_accuracy(g, 40.0, c, A, 0.01, np.arange(0, 360, 30.0))
    ph = Octahedron(40.0)
    rng = np.random.default_rng(8)
    truth = parameter_vector(g, c)
    errs = np.array([parameter_vector(r.geometry, r.phantom_center_mm) - truth for r in (
        calibrate(simulate_markers(g, ph, ph.points_mm(c, A), [0, 180], noise_mm=0.01, rng=rng)) for _ in range(300))])
    ratio = errs.std(0) / pred["two_view_std"]
    assert np.all((ratio > 0.85) & (ratio < 1.15)), dict(zip(PARAMETERS, ratio))
    assert np.all(pred["crlb_all_views"] < pred["crlb_two_views"])
    assert np.all(pred["crlb_two_views"] <= pred["two_view_std"] * 1.02)  # the formulas cannot beat the bound


def test_placement_search_respects_the_detector():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    angles = np.arange(0, 360, 30.0)
    ranked = suggest_placement(g, 30.0, 0.01, angles, detector_half_size_mm=70.0, n_grid=3)
    assert ranked and all(a["score_mm"] <= b["score_mm"] for a, b in zip(ranked, ranked[1:]))
    ph = Octahedron(30.0)
    for r in ranked[:5]:
        from conecal.model.phantoms import rotation_h_then_t
        import math

        A = rotation_h_then_t(math.radians(r["alpha1_deg"]), math.radians(r["alpha2_deg"]))
        uv = g.project(np.array(list(ph.points_mm(r["center_mm"], A).values())), np.radians(angles))
        assert np.abs(uv).max() <= 70.0
    # without the detector limit, a phantom closer to the source (larger magnification) is better
    free = suggest_placement(g, 30.0, 0.01, angles, n_grid=3)
    assert free[0]["center_mm"][0] > 0


def test_plan_cli(capsys):
    assert main(["plan", "--views", "36", "--no-search"]) == 0
    out = capsys.readouterr().out
    assert "CRLB 36 views" in out and "paper bound" in out
