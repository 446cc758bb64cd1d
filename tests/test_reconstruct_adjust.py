"""Reconstruction check (RTK FDK), comparison of geometries and the adjustment guide."""

import numpy as np
import pytest

from conecal.report.adjust import adjustment_plan, edge_displacement_px
from conecal.cli import main
from conecal.model.detector import DetectorGrid
from conecal.io.formats import save_geometry
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron
from conecal.toolkits.reconstruct import nominal_geometry, reconstruction_check, save_slices
from conecal.calibration.pipeline import calibrate_best
from conecal.measurements import simulate_markers
from conecal.model.section7 import section7_geometry, section7_octahedron_pose


def test_reconstruction_calibrated_matches_perfect(tmp_path):
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    cal = calibrate_best(simulate_markers(g, ph, ph.points_mm(c, A), np.arange(0, 360, 10.0), noise_mm=0.01, rng=3), "refine").geometry
    det = DetectorGrid.centred((96, 96), 1.6)
    chk = reconstruction_check(g, det, np.arange(0, 360, 4.0), size=64, calibrated=cal)
    r = chk.rmse
    assert r["calibrated"] <= 1.05 * r["perfect"]
    assert r["nominal"] >= 1.2 * r["perfect"]
    save_slices(chk, tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 10_000


def test_edge_displacement_is_zero_for_same_geometry_and_grows_with_gamma():
    g = section7_geometry()
    det = DetectorGrid.centred((1536, 1536), 0.1)
    assert edge_displacement_px(g, g, det)["max_px"] < 1e-9
    small = ScannerGeometry.from_omega_vector(g.omega + [0, 1e-4, 0, 0, 0, 0, 0])
    big = ScannerGeometry.from_omega_vector(g.omega + [0, 1e-3, 0, 0, 0, 0, 0])
    e1, e2 = edge_displacement_px(g, small, det)["max_px"], edge_displacement_px(g, big, det)["max_px"]
    assert e2 == pytest.approx(10 * e1, rel=0.02)
    # in-plane rotation by gamma moves the detector corners by about their distance from P times gamma
    # (the points seen at the corners in view 0 come closer to the source in other views: up to 2x)
    assert 1e-4 * 768 * np.sqrt(2) < e1 < 2 * 1e-4 * 1183


def test_adjustment_plan_directions_and_tolerance():
    g = section7_geometry()
    det = DetectorGrid.centred((1536, 1536), 0.1)
    steps = {s["parameter"]: s for s in adjustment_plan(g, det, tolerance_px=0.25)}
    assert steps["beta_deg"]["matters"] and "away from the source" in steps["beta_deg"]["action"]
    assert "clockwise" in steps["gamma_deg"]["action"] and "high" in steps["gamma_deg"]["action"]
    assert "13.198 mm down" in steps["Pv_mm"]["action"]
    # an aligned scanner: nothing to do
    ideal = nominal_geometry(g, det)
    assert not any(s.get("matters") for s in adjustment_plan(ideal, det))
    assert adjustment_plan(ideal, det)[-1]["effect_px"] < 1e-9


def test_compare_and_adjust_cli(tmp_path, capsys):
    g = section7_geometry()
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    save_geometry(a, g)
    save_geometry(b, ScannerGeometry.from_omega_vector(g.omega + [1e-4, 0, 0, 0, 0.05, 0, 0]))
    assert main(["compare", str(a), str(b), "--shape", "1536,1536"]) == 0
    out = capsys.readouterr().out
    assert "D_mm" in out and "px" in out
    assert main(["export", str(a), "--to", "rtk", "--shape", "256,256", "--pixel-pitch-mm", "0.6",
                 "--angles-deg", "0:360:45", "-o", str(tmp_path / "g.xml")]) == 0
    assert main(["compare", str(a), str(tmp_path / "g.xml"), "--shape", "256,256", "--pixel-pitch-mm", "0.6"]) == 0
    out = capsys.readouterr().out
    assert "RTK XML, 8 views" in out and "up to 0.000 px" in out
    assert main(["adjust", str(a), "--shape", "1536,1536"]) == 0
    assert "ADJUST" in capsys.readouterr().out
    assert main(["export", str(a), "--to", "astra", "-o", str(tmp_path / "v")]) == 2
    assert "detector" in capsys.readouterr().err
