"""A phantom whose coordinates are not known (issue 9, items 3 and 4).

The scanner and the points are fitted together from the markers' tracks; one scale (a known
distance, a marker's orbit radius, or the source-to-axis distance) fixes what images cannot.
The covariance says when two parameters are nearly inseparable (a column of balls lets its
tilt mimic beta), and the result says so.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conecal.calibration.pipeline import calibrate_best
from conecal.calibration.refine.model import correlation_analysis
from conecal.calibration.start import start_unknown_points, triangulate
from conecal.errors import ConecalError, FormatError
from conecal.io.formats import load_measurements, measurements_from_dict, parse_phantom, save_measurements
from conecal.io.jsonfile import write_json_atomic
from conecal.measurements import simulate_markers
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import std_by_parameter
from conecal.model.phantoms import Octahedron, PhantomScale, PointSet, UnknownPointSet
from conecal.model.section7 import section7_geometry, section7_octahedron_pose

SCANNER = ("beta_deg", "gamma_deg", "Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm")


def _column(n=8, radius=15.0, azimuth=0.3, tilt_deg=0.3, z_first=-21.0, step=6.0):
    """Balls on a line tilted by ``tilt_deg`` from the rotation axis (in the x-z plane)."""
    t = math.tan(math.radians(tilt_deg))
    return {f"b{k}": np.array([radius * math.cos(azimuth) + (z_first + step * k) * t, radius * math.sin(azimuth),
                               z_first + step * k]) for k in range(n)}


def _helix(n=12, radius=15.0, turn=0.6, pitch=4.0):
    return {f"h{k}": np.array([radius * math.cos(k * turn), radius * math.sin(k * turn), -22.0 + pitch * k])
            for k in range(n)}


def _scales(pts):
    a, b = list(pts)[0], list(pts)[-1]
    g = section7_geometry()
    return [{"distance_mm": float(np.linalg.norm(pts[a] - pts[b])), "labels": [a, b]},
            {"orbit_radius_mm": float(np.hypot(*pts[a][:2])), "label": a},
            {"source_axis_mm": float(np.hypot(*g.source_mm))}]


def _z_scores(r, g, pts):
    est, sd = r.geometry.parameters(), std_by_parameter(r.std)
    zg = {k: (est[k] - g.parameters()[k]) / sd[k] for k in SCANNER if sd[k] > 0}
    zp = np.concatenate([(r.phantom_points_mm[k] - p) / np.asarray(r.phantom_points_std_mm[k]) for k, p in pts.items()])
    return zg, zp


@pytest.mark.parametrize("scale_index", [0, 1, 2], ids=["distance", "orbit_radius", "source_axis"])
def test_tilted_column_unknown_coordinates_each_scale(scale_index):
    """A column of 8 balls, 0.3 deg off the axis, coordinates unknown, beta held at its true value."""
    g = section7_geometry()
    pts = _column()
    scale = _scales(pts)[scale_index]
    ph = UnknownPointSet(scale, labels=list(pts))
    m = simulate_markers(g, ph, pts, np.arange(0, 360, 3.0), noise_mm=0.005, rng=11 + scale_index)
    r = calibrate_best(m, fixed=("beta_rad",), fixed_values={"beta_rad": g.beta_rad})
    assert r.converged and r.sigma_mm == pytest.approx(0.005, rel=0.1)
    zg, zp = _z_scores(r, g, pts)
    assert set(zg) == set(SCANNER) - {"beta_deg"}
    assert max(abs(z) for z in zg.values()) < 3, zg
    assert np.max(np.abs(zp)) < 4 and 0.4 < np.sqrt(np.mean(zp**2)) < 1.6
    sc = ph.scale
    assert sc.value_of(r.geometry.source_mm, r.phantom_points_mm) == pytest.approx(sc.value_mm, abs=1e-6)
    # the phantom frame is the object frame at stage angle 0
    assert np.allclose(r.phantom_center_mm, 0) and np.allclose(r.R_phantom2scanner, np.eye(3))
    assert "beta_rad" in r.fixed and "x0_mm" not in r.fixed
    assert r.degenerate_parameters == [] and not any("near-degenerate" in w for w in r.warnings)
    assert r.std["sdd_mm"] < 0.02 and r.std["principal_point_mm"][1] < 0.005


def test_helix_unknown_coordinates_beta_free_is_weak_and_said():
    """A helix: every parameter within 3 std of the truth; beta and Pv nearly inseparable (said)."""
    g = section7_geometry()
    pts = _helix()
    ph = UnknownPointSet(_scales(pts)[2])
    ph = ph.with_labels(list(pts))
    m = simulate_markers(g, ph, pts, np.arange(0, 360, 5.0), noise_mm=0.005, rng=3)
    r = calibrate_best(m, "refine")
    zg, zp = _z_scores(r, g, pts)
    assert max(abs(z) for z in zg.values()) < 3, zg
    assert np.max(np.abs(zp)) < 4
    [group] = r.degenerate_parameters
    assert set(group["parameters"]) == {"beta_deg", "Pv_mm"} and group["max_abs_correlation"] > 0.999
    [w] = [w for w in r.warnings if "near-degenerate" in w]
    assert "beta_deg" in w and "Pv_mm" in w and "--fix beta_deg=0" in w


def test_two_balls_near_degeneracy_warning():
    """Two balls on a line: its tilt mimics beta; corr(beta, Pv) ~ 0.99997, named with the remedy."""
    g = section7_geometry()
    pts = {"a": np.array([15.0, 3.0, -15.0]), "b": np.array([15.0, 3.0, 15.0])}
    m = simulate_markers(g, PointSet(pts), pts, np.arange(0, 360, 2.0), noise_mm=0.005, rng=2)
    r = calibrate_best(m, "refine")
    [w] = [w for w in r.warnings if "near-degenerate" in w]
    assert "beta_deg" in w and "Pv_mm" in w and "line" in w and "--fix beta_deg=0" in w
    d = r.to_dict()
    [group] = d["degenerate_parameters"]
    assert set(group["parameters"]) == {"beta_deg", "Pv_mm"}
    order, C = d["correlation"]["order"], np.array(d["correlation"]["matrix"])
    assert abs(C[order.index("beta_deg"), order.index("Pv_mm")]) > 0.9999
    assert group["std"]["Pv_mm"] > 0.05
    json.dumps(d)  # writable as it is
    held = calibrate_best(m, "refine", fixed=("beta_rad",), fixed_values={"beta_rad": g.beta_rad})
    assert held.degenerate_parameters == [] and held.std["principal_point_mm"][1] < 0.2 * group["std"]["Pv_mm"]


def test_octahedron_is_not_degenerate():
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    m = simulate_markers(g, ph, ph.points_mm(c, A), np.arange(0, 360, 10.0), noise_mm=0.005, rng=4)
    r = calibrate_best(m, "refine")
    assert r.degenerate_parameters == [] and r.to_dict()["degenerate_parameters"] == []
    assert r.to_dict()["correlation"]["order"][:7] == list(SCANNER)


def test_correlation_analysis_pairs_and_groups():
    cov = np.diag([1.0, 4.0, 9.0, 1.0])
    cov[0, 1] = cov[1, 0] = 0.99995 * 2.0
    out = correlation_analysis(cov, ["a", "b", "c", "d"])
    assert out["groups"] == [["a", "b"]] and out["pairs"][0][:2] == ["a", "b"]
    assert out["vif"]["a"] == pytest.approx(1 / (1 - 0.99995**2), rel=1e-6) and out["vif"]["c"] == pytest.approx(1)
    assert set(out["weakest"]["components"]) == {"a", "b"}
    assert correlation_analysis(np.eye(2), ["x", "y"])["groups"] == []


def test_start_and_triangulation():
    g = section7_geometry()
    pts = _helix(6)
    ph = UnknownPointSet({"source_axis_mm": float(np.hypot(*g.source_mm))}, labels=list(pts))
    m = simulate_markers(g, ph, pts, np.arange(0, 360, 10.0))
    X = triangulate(g, m)
    assert all(np.allclose(X[k], pts[k], atol=1e-9) for k in pts)
    init = start_unknown_points(m)  # beta = 0 assumed: close, not exact
    assert init["geometry"].D_mm == pytest.approx(g.D_mm, abs=2.0)
    assert max(np.linalg.norm(init["points_mm"][k] - pts[k]) for k in pts) < 2.0


def test_too_few_views_for_the_start():
    g = section7_geometry()
    pts = _column(3)
    ph = UnknownPointSet({"source_axis_mm": 100.0}, labels=list(pts))
    m = simulate_markers(g, ph, pts, [0.0, 90.0, 180.0])
    with pytest.raises(ConecalError, match="five or more"):
        start_unknown_points(m)


# --- the phantom spec ------------------------------------------------------------------------

def _meas_dict(phantom):
    g = ScannerGeometry.from_deg(beta_deg=0.0, gamma_deg=1.0, source_mm=(100.0, 0.0), detector_ref_mm=(-50.0, 0, 0))
    pts = {"a": np.array([10.0, 0, -5]), "b": np.array([10.0, 0, 5])}
    m = simulate_markers(g, PointSet(pts), pts, [0.0, 90.0])
    d = m.to_dict()
    d["phantom"] = phantom
    return d


@pytest.mark.parametrize("scale", [{"distance_mm": 10.0, "labels": ["a", "b"]}, {"orbit_radius_mm": 10.0, "label": "b"},
                                   {"source_axis_mm": 100.0}])
def test_spec_round_trip(tmp_path, scale):
    spec = {"kind": "points", "coordinates": "unknown", "scale": scale}
    m = measurements_from_dict(_meas_dict(spec))
    ph = m.phantom
    assert isinstance(ph, UnknownPointSet) and not ph.coordinates_known and ph.labels == ("a", "b")
    assert ph.to_spec() == spec
    m2 = load_measurements(save_measurements(tmp_path / "m.json", m))
    assert m2.phantom == ph or (m2.phantom.to_spec() == spec and m2.phantom.labels == ph.labels)
    # a rough guess of the points: kept, and its labels are the phantom's
    guess = {**spec, "points_mm": {"a": [10.0, 0.0, -5.0], "b": [10.0, 0.0, 5.2]}}
    g2 = measurements_from_dict(_meas_dict(guess)).phantom
    assert g2.to_spec() == guess and g2.labels == ("a", "b")
    # the scan manifest's phantom object: extra keys of the marker are allowed, labels come later
    sp = parse_phantom({**spec, "marker": "ball", "marker_radius_mm": 1.0}, "scan.json")
    assert isinstance(sp, UnknownPointSet) and sp.labels == () and sp.with_labels(["a", "b"]).labels == ("a", "b")


@pytest.mark.parametrize("scale, message", [
    (None, "needs one 'scale'"),
    ({}, "no scale given"),
    ({"distance_mm": 10.0, "labels": ["a", "b"], "source_axis_mm": 100.0}, "2 scales"),
    ({"distance_mm": -1.0, "labels": ["a", "b"]}, "positive finite"),
    ({"distance_mm": float("inf"), "labels": ["a", "b"]}, "positive finite"),
    ({"distance_mm": 10.0, "labels": ["a"]}, "two marker labels"),
    ({"distance_mm": 10.0, "labels": ["a", "a"]}, "two different labels"),
    ({"distance_mm": 10.0, "labels": ["a", "zz"]}, "'zz'"),
    ({"orbit_radius_mm": 10.0}, "needs 'label'"),
    ({"orbit_radius_mm": 10.0, "label": "q"}, "'q'"),
    ({"source_axis_mm": 100.0, "label": "a"}, "takes no label"),
    ({"source_axis_mm": "100"}, "positive finite"),
    ({"source_axis_mm": 100.0, "unit": "cm"}, "unknown key"),
])
def test_bad_scale_refused_with_one_line(scale, message):
    spec = {"kind": "points", "coordinates": "unknown"}
    if scale is not None:
        spec["scale"] = scale
    with pytest.raises(FormatError, match=message) as exc:
        measurements_from_dict(_meas_dict(spec), "m.json")
    assert "\n" not in str(exc.value) and str(exc.value).startswith("m.json: ")


def test_bad_phantom_objects_refused():
    with pytest.raises(FormatError, match="coordinates must be 'known' or 'unknown'"):
        parse_phantom({"kind": "points", "coordinates": "rough", "scale": {"source_axis_mm": 1.0}})
    with pytest.raises(FormatError, match="three numbers"):
        parse_phantom({"kind": "points", "coordinates": "unknown", "scale": {"source_axis_mm": 1.0},
                       "points_mm": {"a": [1.0, 2.0]}})
    with pytest.raises(FormatError, match="unknown marker label"):  # a guess fixes the labels
        measurements_from_dict(_meas_dict({"kind": "points", "coordinates": "unknown",
                                           "scale": {"source_axis_mm": 100.0}, "points_mm": {"a": [0, 0, 1.0]}}))
    with pytest.raises(ConecalError, match="differ"):
        UnknownPointSet({"source_axis_mm": 1.0}, {"a": [0, 0, 1.0]}, labels=["b"])
    with pytest.raises(ConecalError, match="exactly one"):
        PhantomScale.from_spec({"diameter_mm": 3.0})


def test_unknown_points_end_to_end_through_a_file(tmp_path):
    """File in (no points_mm), calibrate_best with beta held, result file out with the new keys."""
    g = section7_geometry()
    pts = _column(5, tilt_deg=0.0)
    ph = UnknownPointSet({"distance_mm": 24.0, "labels": ["b0", "b4"]}, labels=list(pts))
    m = simulate_markers(g, ph, pts, np.arange(0, 360, 6.0), noise_mm=0.005, rng=8)
    m = load_measurements(save_measurements(tmp_path / "m.json", m))
    assert "points_mm" not in json.loads((tmp_path / "m.json").read_text())["phantom"]
    r = calibrate_best(m, fixed=("beta_rad",), fixed_values={"beta_rad": g.beta_rad})
    d = r.to_dict()
    assert set(d["phantom_points_mm"]) == set(pts) and set(d["phantom_points_std_mm"]) == set(pts)
    assert "unknown" in d["method"]
    write_json_atomic(tmp_path / "geom.json", d)
    assert abs(r.geometry.D_mm - g.D_mm) < 3 * r.std["sdd_mm"]


def test_crlb_of_unknown_coordinates_names_the_degeneracy():
    """Planning: the bound of a column of unknown coordinates shows beta-Pv before any scan."""
    from conecal.uncertainty.crlb import crlb
    g = section7_geometry()
    pts = _column(tilt_deg=0.0)
    ph = UnknownPointSet({"distance_mm": 42.0, "labels": ["b0", "b7"]}, labels=list(pts))
    b = crlb(g, ph, angles_deg=np.arange(0, 360, 3.0), noise_mm=0.005, point_mm=pts)
    assert any({"beta_deg", "Pv_mm"} <= set(grp) for grp in b["correlation"]["groups"])
    held = crlb(g, ph, angles_deg=np.arange(0, 360, 3.0), noise_mm=0.005, point_mm=pts, fixed=("beta_rad",))
    assert held["std"]["principal_point_mm"][1] < 0.05 * b["std"]["principal_point_mm"][1]
