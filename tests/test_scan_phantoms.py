"""Scans of any phantom: one ball (section 5), a helix with crossings and markers leaving the detector."""

import math

import numpy as np
import pytest

from conecal.calibration.from_images import detect_scan
from conecal.calibration.point_labels import ideal_tracks, nominal_from_tracks
from conecal.calibration.pipeline import calibrate_best
from conecal.errors import ConecalError
from conecal.imaging.simulate import simulate_phantom_scan
from conecal.model.designs import helix, holder, ring, two_balls
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.markers import ImageSettings
from conecal.model.parameters import std_by_parameter

G = ScannerGeometry.from_deg(beta_deg=0.4, gamma_deg=-0.7, source_mm=(300.0, 0.6), detector_ref_mm=(-400.0, 0.3, -0.2))
SETTINGS = ImageSettings(I0=2e4, blur_px=0.5, supersample=2)


def _wrong_labels(meas, truth_points, geometry, tol_mm=0.3):
    wrong = total = 0
    for v in meas.views:
        for lab, uv in v.markers.items():
            pred = geometry.project(np.asarray(truth_points[lab])[None], math.radians(v.angle_deg))[0]
            total += 1
            wrong += np.linalg.norm(pred - uv) > tol_mm
    return wrong, total


@pytest.mark.parametrize("n_views", [4, 36])
def test_single_ball_scan_section5(tmp_path, n_views):
    g = ScannerGeometry.from_deg(beta_deg=0.0, gamma_deg=-0.7, source_mm=(300.0, 0.6), detector_ref_mm=(-400.0, 0.3, -0.2))
    det = DetectorGrid.centred((256, 256), 1.2)
    spec = {"kind": "point", "radius_mm": 20.0, "marker": "ball", "marker_radius_mm": 1.5, "marker_mu_per_mm": 0.5}
    turn = np.array([[math.cos(0.7), -math.sin(0.7), 0.0], [math.sin(0.7), math.cos(0.7), 0.0], [0.0, 0.0, 1.0]])
    truth = simulate_phantom_scan(tmp_path / "s", g, det, spec, (0.0, 0.0, 5.0), turn,  # not on the central ray at 0 deg
                                  np.arange(n_views) * 360.0 / n_views, settings=SETTINGS, seed=4)
    res = detect_scan(truth["manifest"], workers=1)
    assert len(res.measurements.views) == n_views
    P = np.asarray(truth["points_mm"]["p"])
    for v in res.measurements.views:  # the model fit finds the ball to a few hundredths of a pixel (1.2 mm)
        assert np.linalg.norm(v.markers["p"] - g.project(P[None], math.radians(v.angle_deg))[0]) < 0.04
    r = calibrate_best(res.measurements)
    if n_views == 4:  # section 5 exactly determined: the answer is exact for the data, and says it has no redundancy
        assert any("no redundancy" in w for w in r.warnings)
        return
    assert abs(r.geometry.D_mm - g.D_mm) < 3 * r.std["sdd_mm"] + 0.05
    assert abs(r.geometry.Pv_mm - g.Pv_mm) < 3 * r.std["principal_point_mm"][1] + 0.05
    assert abs(r.geometry.gamma_deg - g.gamma_deg) < 3 * r.std["gamma_deg"] + 0.005


def test_helix_full_turn_crossings_and_edges_no_wrong_label(tmp_path):
    # a narrow detector: the helix's shadows cross each other and leave the detector at the sides
    det = DetectorGrid.centred((300, 100), 1.6)
    spec = helix(12, radius_mm=40.0, height_mm=60.0, ball_radius_mm=1.0)
    truth = simulate_phantom_scan(tmp_path / "s", G, det, spec, (1.0, -0.5, 0.5), np.eye(3), np.arange(0, 360, 7.5),
                                  settings=SETTINGS, seed=2, workers=2)
    res = detect_scan(truth["manifest"], workers=2, passes=1)  # labels come from the first pass
    # a wrong label is off by the distance between two balls; centroids of touching shadows by < 1 mm
    wrong, total = _wrong_labels(res.first_pass, truth["points_mm"], G, tol_mm=1.0)
    assert wrong == 0 and total > 0.4 * 12 * 48
    assert any(x["reason"] == "edge" for x in res.left_out)  # shadows cut by the detector edge: reported
    r = calibrate_best(res.measurements)  # from centroids: the geometry within its (larger) uncertainty
    sd = std_by_parameter(r.std)
    for name in ("D_mm", "Pu_mm", "Pv_mm", "gamma_deg", "beta_deg"):
        assert abs(r.geometry.parameters()[name] - G.parameters()[name]) < 4 * sd[name], name
    assert set(res.timings) >= {"read_find", "track_label"}


def test_helix_in_a_plastic_holder(tmp_path):
    det = DetectorGrid.centred((256, 256), 1.6)
    spec = holder(helix(8, radius_mm=15.0, height_mm=40.0), radius_mm=20.0, height_mm=60.0)
    truth = simulate_phantom_scan(tmp_path / "s", G, det, spec, (0.5, 0.0, 0.0), np.eye(3), np.arange(0, 360, 10.0),
                                  settings=SETTINGS, seed=5)
    res = detect_scan(truth["manifest"], workers=1)
    wrong, total = _wrong_labels(res.measurements, truth["points_mm"], G)
    assert wrong == 0 and total >= 0.75 * 8 * 36  # shadows that merge are left out, never mislabelled


def test_ring_symmetric_design_says_so(tmp_path):
    det = DetectorGrid.centred((256, 256), 1.6)
    tilt = np.radians(25.0)  # a ring seen edge-on would put every shadow on one line
    A = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(tilt), -np.sin(tilt)], [0.0, np.sin(tilt), np.cos(tilt)]])
    truth = simulate_phantom_scan(tmp_path / "s", G, det, ring(6, radius_mm=20.0), (0.0, 0.0, 10.0), A,
                                  np.arange(0, 360, 5.0), settings=SETTINGS, seed=1)
    res = detect_scan(truth["manifest"], workers=1, passes=1)
    assert any("equivalent labellings" in w for w in res.warnings)


def test_nominal_geometry_from_one_track():
    ang = np.arange(0, 360, 10.0)
    P = np.array([[12.0, 5.0, 8.0], [-3.0, 9.0, -4.0]])
    uv = np.stack([G.project(P, math.radians(a)) for a in ang], 1)  # (2, n_views, 2)
    g = nominal_from_tracks(uv, ang)
    assert abs(g.D_mm - G.D_mm) < 1.0  # beta = 0.4 deg is assumed 0 here: a rough geometry
    ideal, sod = ideal_tracks(uv, g)
    assert ideal.shape == uv.shape and sod > 0


def test_points_outside_the_source_detector_span_refused(tmp_path):
    det = DetectorGrid.centred((64, 64), 1.0)
    with pytest.raises(ConecalError, match="between the source and the detector"):
        simulate_phantom_scan(tmp_path / "s", G, det, two_balls(offset_mm=350.0), (0.0, 0.0, 0.0), np.eye(3), [0, 90])
    assert not (tmp_path / "s").exists()


def test_column_of_unknown_coordinates_from_images(tmp_path):
    """A column of balls without a drawing, one scale (the source-to-axis distance), beta held."""
    import json

    from conecal.model.designs import column

    g = ScannerGeometry.from_deg(beta_deg=0.0, gamma_deg=-0.7, source_mm=(300.0, 0.6), detector_ref_mm=(-400.0, 0.3, -0.2))
    det = DetectorGrid.centred((256, 256), 1.6)
    tilt = 0.05  # glued a little askew
    A = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(tilt), -math.sin(tilt)], [0.0, math.sin(tilt), math.cos(tilt)]])
    truth = simulate_phantom_scan(tmp_path / "s", g, det, column(6, spacing_mm=8.0, offset_mm=15.0), (0.0, 2.0, 0.0), A,
                                  np.arange(0, 360, 10.0), settings=SETTINGS, seed=3)
    man = json.loads((tmp_path / "s" / "scan.json").read_text())
    man["phantom"] = {"kind": "points", "coordinates": "unknown", "scale": {"source_axis_mm": float(np.hypot(300, 0.6))},
                      "marker": "ball", "marker_radius_mm": 1.0, "marker_mu_per_mm": 0.5}
    (tmp_path / "s" / "scan.json").write_text(json.dumps(man))
    hold = {"fixed": ("beta_rad",), "fixed_values": {"beta_rad": 0.0}}
    res = detect_scan(tmp_path / "s", workers=1, refine_options=hold)
    assert sorted(res.measurements.phantom.labels) == [f"m{k:02d}" for k in range(6)]
    r = calibrate_best(res.measurements, **hold)
    sd = std_by_parameter(r.std)
    for name in ("D_mm", "Pu_mm", "Pv_mm", "gamma_deg"):
        assert abs(r.geometry.parameters()[name] - g.parameters()[name]) < 3 * sd[name] + 1e-3, name
    assert r.phantom_points_mm is not None and len(r.phantom_points_mm) == 6


def test_helix_images_with_swapped_angles_are_named(tmp_path):
    """Issue 13: two images' angles swapped in a helix scan: the tracker leaves all their shadows out, and the
    warnings name the two images and the likely cause (before: left out silently)."""
    import json
    det = DetectorGrid.centred((160, 160), 1.6)
    truth = simulate_phantom_scan(tmp_path / "s", G, det, helix(8, radius_mm=30.0, height_mm=50.0, ball_radius_mm=1.5),
                                  (1.0, -0.5, 0.5), np.eye(3), np.arange(0, 360, 15.0), settings=SETTINGS, seed=5)
    with open(truth["manifest"]) as f:
        man = json.load(f)
    a, b = man["images"][5], man["images"][6]
    a["angle_deg"], b["angle_deg"] = b["angle_deg"], a["angle_deg"]
    with open(truth["manifest"], "w") as f:
        json.dump(man, f)
    res = detect_scan(truth["manifest"], workers=1, passes=1)
    said = [w for w in res.warnings if w.startswith("no shadow of")]
    assert said and f"{a['file']} ({a['angle_deg']:g} deg)" in said[0] and f"{b['file']} ({b['angle_deg']:g} deg)" in said[0]
    assert {v.angle_deg for v in res.measurements.views}.isdisjoint({75.0, 90.0})


def test_point_sampled_simulation_fitted_as_simulated(tmp_path):
    """A scan simulated with one ray per pixel (``supersample=1``) is fitted with one ray per pixel (its manifest's
    ``acquisition.supersample``): before, the model fit averaged 4 x 4 rays and D came out 1.7 mm off at a std of
    1.8 mm (the misfit 50 times the noise), 3.5 std off in bench_executors' 3600 views."""
    from conecal.calibration.scan_calibration import calibrate_scan

    g = ScannerGeometry.from_deg(beta_deg=0.3, gamma_deg=-0.6, source_mm=(250.0, 0.8), detector_ref_mm=(-450.0, 0.4, -0.3))
    truth = simulate_phantom_scan(tmp_path / "s", g, DetectorGrid.centred((128, 128), 1.6),
                                  helix(4, radius_mm=12.0, height_mm=40.0, ball_radius_mm=3.2), (0.6, -0.4, 0.3), np.eye(3),
                                  np.arange(24) * 15.0, settings=ImageSettings(I0=1e6, blur_px=0.6, supersample=1), seed=5)
    cal = calibrate_scan(truth["manifest"], workers=1, progress=False)
    assert cal.scan.supersample == 1
    std = cal.result.std["sdd_mm"]
    assert std < 0.1  # what the noise allows at I0 1e6 (0.03 mm), not a misfit's
    assert abs(cal.geometry.D_mm - g.D_mm) < 3 * std
