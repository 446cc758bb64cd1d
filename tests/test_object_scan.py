"""Object scans: exact ellipsoid projections, FDK on any detector, and the geometry from an object's own projections.

The data come from exact chord lengths through ellipsoids on the real, tilted detector
(conecal.imaging.objects); the calibration reconstructs and reprojects with voxels
(conecal.imaging.circular): the two share no model.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conecal.calibration.object_scan import calibrate_object
from conecal.calibration.object_scan_cost import (build_level, freeze_correction, geometry_of_search, omega_of_search,
                                                  pixel_weights, reconstruct, residual, search_start)
from conecal.cli import main
from conecal.errors import ConecalError, InconsistentDataError
from conecal.imaging.circular import Rig, Volume, fdk, filter_line_slope, forward_project, ramp_filter
from conecal.imaging.objects import Ellipsoid, line_integrals, project_object, random_object
from conecal.io.formats import save_geometry
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import OMEGA_NAMES

SEARCH = ("beta_rad", "gamma_rad", "uc_mm", "vc_mm")


def _geometry(Pu_mm=0.6, gamma_deg=0.8, beta_deg=-0.7):
    return ScannerGeometry.from_omega(beta_rad=math.radians(beta_deg), gamma_rad=math.radians(gamma_deg), Fx_mm=300.0,
                                      Fy_mm=1.0, D_mm=600.0, Pu_mm=Pu_mm, Pv_mm=-0.9)


def _moved(g, du_mm=0.0, dgamma_deg=0.0, dbeta_deg=0.0):
    """``g`` with the central ray's point moved sideways and the detector turned (a user's start)."""
    om = {k: float(v) for k, v in zip(OMEGA_NAMES, g.omega)}
    q = search_start(om, SEARCH) + [math.radians(dbeta_deg), math.radians(dgamma_deg), du_mm, 0.0]
    return ScannerGeometry.from_omega(**omega_of_search(om, SEARCH, q))


def _scan(g, det, obj, n_views, seed=0, I0=1e4):
    angles = np.arange(n_views) * 360.0 / n_views
    rng = np.random.default_rng(seed)
    t = np.stack([project_object(obj, g, det, a, 2) for a in angles])
    return (-np.log(np.maximum(rng.poisson(I0 * t) / I0, 1e-4))).astype(np.float32), angles


def _projection_rms_px(g1, g2, det, radius_mm, half_height_mm, angles):
    pts = np.random.default_rng(1).uniform(-1, 1, (2000, 3)) * [radius_mm, radius_mm, half_height_mm]
    e = np.concatenate([det.uv_to_px(g1.project(pts, math.radians(a))) - det.uv_to_px(g2.project(pts, math.radians(a)))
                        for a in angles[::8]])
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def test_chord_of_a_ball_is_exact():
    ball = Ellipsoid(center_mm=(0, 0, 0), semi_axes_mm=(10, 10, 10), mu_per_mm=1.0)
    d = np.array([0.0, 3.0, 6.0, 9.9, 10.5])
    o = np.stack([np.full_like(d, 50.0), d, np.zeros_like(d)], 1)
    p = line_integrals([ball], o, np.tile([-1.0, 0, 0], (d.size, 1)))
    np.testing.assert_allclose(p, 2 * np.sqrt(np.clip(100 - d ** 2, 0, None)), atol=1e-12)


def test_numba_projector_matches_the_chord_formula_on_a_tilted_detector():
    det = DetectorGrid.centred((24, 20), 1.6)
    g = _geometry(Pu_mm=2.0, gamma_deg=3.0, beta_deg=-4.0)
    obj = random_object(15.0, 20.0, seed=2)
    img = project_object(obj, g, det, 37.0, supersample=1)
    pose = g.pose(math.radians(37.0))
    r, c = np.mgrid[0:24, 0:20].astype(float)
    d = det.pixel_position(pose, r, c).reshape(-1, 3) - pose.source_mm
    d /= np.linalg.norm(d, axis=1)[:, None]
    ref = np.exp(-line_integrals(obj, np.broadcast_to(pose.source_mm, d.shape), d)).reshape(det.shape)
    np.testing.assert_allclose(img, ref, atol=1e-10)


def test_fdk_gives_the_density_and_its_reprojection_the_data():
    det = DetectorGrid.centred((48, 48), 1.6)
    g = _geometry(Pu_mm=0.0, gamma_deg=0.0, beta_deg=0.0)
    ball = [Ellipsoid((3.0, -2.0, 1.0), (12.0, 12.0, 12.0), 0.02)]
    angles = np.arange(90) * 4.0
    y = np.stack([-np.log(project_object(ball, g, det, a, 2)) for a in angles]).astype(np.float32)
    vol = Volume(shape=(40, 41, 41), voxel_mm=0.8, radius_mm=16.0)
    r, c = np.mgrid[0:48, 0:48].astype(float)
    u, v = det.px_to_uv(r, c)[..., 0], det.px_to_uv(r, c)[..., 1]
    w = (600 / np.sqrt(600 ** 2 + u ** 2 + v ** 2)).astype(np.float32)
    rig = Rig.of(g, det)
    x = fdk(y, rig, np.radians(angles), vol, w)
    zs, ys, xs = vol.axes()
    inside = x[np.ix_(np.abs(zs - 1.0) < 6, np.abs(ys + 2.0) < 6, np.abs(xs - 3.0) < 6)]
    assert abs(float(np.median(inside)) - 0.02) < 0.02 * 0.04
    yh = forward_project(x, vol, rig, det.shape, np.radians(angles[::9]), step_voxels=0.5)
    central = slice(12, 36)
    ratio = yh[:, central, central].sum() / y[::9, central, central].sum()
    assert abs(ratio - 1.0) < 0.02


@pytest.fixture(scope="module")
def full_fan():
    det = DetectorGrid.centred((64, 64), 1.6)
    truth = _geometry()
    obj = random_object(22.0, 25.0, seed=4)
    y, angles = _scan(truth, det, obj, 90, seed=5)
    return det, truth, y, angles


def test_object_scan_finds_the_centre_of_rotation_and_the_in_plane_rotation(full_fan):
    det, truth, y, angles = full_fan
    start = _moved(truth, du_mm=2.5 * 1.6, dgamma_deg=-0.6)
    res = calibrate_object(y, angles, det, start)
    t, e = truth.parameters(), res.geometry.parameters()
    assert _projection_rms_px(truth, start, det, 15, 20, angles) > 2.0
    assert _projection_rms_px(truth, res.geometry, det, 15, 20, angles) < 0.15
    assert abs(e["gamma_deg"] - t["gamma_deg"]) < 0.1
    for name in ("gamma_deg", "Pu_mm"):  # honest std: the error within 4 of them
        assert abs(e[name] - t[name]) < 4 * res.std[name] + 1e-9, (name, e[name] - t[name], res.std[name])
    assert set(res.fixed) == {"beta_rad", "Fx_mm", "Fy_mm", "D_mm", "Pv_mm"}
    d = res.to_dict()
    assert d["std"]["sdd_mm"] is None and d["std"]["source_mm"] == [None, None, None]
    assert d["std"]["gamma_deg"] > 0 and "beta_deg" in " ".join(d["warnings"])
    assert d["consistency"][-1]["rms_end"] < d["consistency"][0]["rms_start"]
    assert [c["corrections"] for c in d["consistency"]] == [1, 1]  # a full fan: one iterative-FDK step
    held = {h["parameter"]: h for h in d["held_parameters"]}
    assert set(held) == {"beta_deg", "Fx_mm", "Fy_mm", "D_mm", "Pv_mm"}
    assert held["D_mm"]["testable"] is False and held["D_mm"]["effect_per_unit"] is None
    assert held["beta_deg"]["testable"] and set(held["beta_deg"]["effect_per_unit"]) >= {"gamma_deg", "Pu_mm"}
    # a tilt about the central ray's point: 1 deg of it moves Pu by about D tan(1 deg) along the detector
    assert abs(held["beta_deg"]["effect_per_unit"]["Pv_mm"]) > 5.0
    assert any(w.startswith("beta_deg held at") and "1 deg off" in w for w in d["warnings"])


def test_object_scan_std_include_what_the_held_tilt_and_row_may_be_off_by(full_fan):
    """A held beta and central-plane row are uncertain: the std include their effect times their std."""
    det, truth, y, angles = full_fan
    start = _moved(truth, du_mm=2.5 * 1.6, dgamma_deg=-0.6)
    quick = dict(levels=(2,), iterations=(2,))  # the algebra holds on any level
    assumed = calibrate_object(y, angles, det, start, held_std={"beta_rad": math.radians(0.4), "Pv_mm": 0.8}, **quick)
    known = calibrate_object(y, angles, det, start, held_std={"beta_rad": 0.0, "Pv_mm": 0.0}, **quick)
    assert assumed.geometry.omega == pytest.approx(known.geometry.omega, abs=1e-12)  # the same fit, other std
    held = {h["parameter"]: h for h in assumed.held}
    assert held["beta_deg"]["assumed_std"] == pytest.approx(0.4) and held["Pv_mm"]["assumed_std"] == pytest.approx(0.8)
    assert {h["parameter"]: h["assumed_std"] for h in known.held}["beta_deg"] is None
    for name in ("gamma_deg", "Pu_mm"):
        added = (0.4 * held["beta_deg"]["effect_per_unit"][name]) ** 2 + (0.8 * held["Pv_mm"]["effect_per_unit"][name]) ** 2
        assert assumed.std[name] ** 2 == pytest.approx(known.std[name] ** 2 + added, rel=1e-6)
    assert any("include an uncertainty of 0.4 deg" in w for w in assumed.warnings)
    assert any("conditional on it" in w for w in known.warnings)
    default = calibrate_object(y, angles, det, start, levels=(4,), iterations=(1,))  # a nominal start's default
    assert {h["parameter"]: h["assumed_std"] for h in default.held}["beta_deg"] == pytest.approx(0.5)


def test_object_scan_on_an_offset_detector():
    """Half fan: the axis projects near the left edge, the object is cut off there; gamma fitted too."""
    det = DetectorGrid.centred((48, 64), 1.6)
    truth = _geometry(Pu_mm=-30.0)
    obj = random_object(35.0, 18.0, seed=6)
    y, angles = _scan(truth, det, obj, 120, seed=7)
    start = _moved(truth, du_mm=-2.5 * 1.6, dgamma_deg=0.6)
    res = calibrate_object(y, angles, det, start)
    assert res.free == ("gamma_rad", "Pu_mm") and res.warnings[0].startswith("offset detector (half fan)")
    assert _projection_rms_px(truth, start, det, 25, 12, angles) > 2.0
    assert _projection_rms_px(truth, res.geometry, det, 25, 12, angles) < 0.15  # 0.036 measured
    t, e = truth.parameters(), res.geometry.parameters()
    for name in ("gamma_deg", "Pu_mm"):
        assert abs(e[name] - t[name]) < 4 * res.std[name] + 1e-9, (name, e[name] - t[name], res.std[name])
    # the result is the cost's minimum along gamma on the finest level (Gauss-Newton used to stall short of it)
    om = {k: float(v) for k, v in zip(OMEGA_NAMES, res.geometry.omega)}
    lv = build_level(y, det, res.geometry, np.radians(angles), res.consistency[-1]["downsample"], 60)
    lv.corrections = res.consistency[-1]["corrections"]  # the cost the fit minimised
    x = search_start(om, ("gamma_rad", "uc_mm"))
    cost = {d: float(np.sum(residual(lv, geometry_of_search(om, ("gamma_rad", "uc_mm"), x + [math.radians(d), 0.0])) ** 2))
            for d in (-0.15, 0.0, 0.15)}
    assert cost[0.0] < cost[-0.15] and cost[0.0] < cost[0.15], cost
    assert [c["reconstructions"] for c in res.consistency] == [c["reconstructions"] for c in res.to_dict()["consistency"]]
    assert [c["corrections"] for c in res.consistency] == [1, 3]  # three iterative-FDK steps on the finest level


def test_frozen_correction_is_exact_at_its_geometry_and_one_fdk_elsewhere(full_fan):
    """The iterative-FDK steps taken once and reused: exact where they were taken, FDK plus that sum elsewhere."""
    det, truth, y, angles = full_fan
    lv = build_level(y, det, truth, np.radians(angles), 2, 30, 1)
    lv.corrections = 2
    full = residual(lv, truth)
    frozen = freeze_correction(lv, truth)
    assert lv.frozen is not None and lv.frozen.shape == lv.volume.shape and np.any(lv.frozen != 0)
    np.testing.assert_allclose(frozen, full, atol=1e-5)
    np.testing.assert_allclose(residual(lv, truth), full, atol=1e-5)  # the frozen sum at its own geometry
    other = _moved(truth, du_mm=0.8, dgamma_deg=0.3)
    rig = Rig.of(other, lv.det)
    with_sum = reconstruct(lv, other, rig)
    np.testing.assert_allclose(with_sum, fdk(lv.images, rig, lv.theta, lv.volume, pixel_weights(lv, other)) + lv.frozen,
                               atol=1e-6)
    lv.frozen = None
    assert not np.allclose(reconstruct(lv, other, rig), with_sum, atol=1e-4)  # its own steps differ


def test_ramp_filter_follows_the_canonical_rows_of_a_turned_detector():
    """Y = f(c) g(r - s c): filtered along the lines of slope s it is g times f filtered; the rows alone miss that."""
    s = math.tan(math.radians(3.0))
    r, c = np.mgrid[0:64, 0:96].astype(float)
    f = np.exp(-0.5 * ((c[0] - 48) / 4.0) ** 2)
    g = np.exp(-0.5 * ((r - 32 - s * (c - 48)) / 3.0) ** 2)
    exact = g * ramp_filter(f[None, None].astype(np.float32), 1.0)[0, 0]
    img = (f * g)[None].astype(np.float32)
    inner = (slice(16, 48), slice(24, 72))
    plain = ramp_filter(img, 1.0)[0][inner] - exact[inner]
    along = ramp_filter(img, 1.0, row_slope=np.full(img.shape[1:], s))[0][inner] - exact[inner]
    assert np.abs(along).max() < 0.15 * np.abs(plain).max()
    det = DetectorGrid.centred((64, 96), 1.0)
    slope = filter_line_slope(Rig.of(_geometry(gamma_deg=3.0, beta_deg=0.0), det), det.shape)
    assert abs(slope[32, 48] - s) < 1e-3 * s


@pytest.mark.parametrize("method", ["joseph", "trilinear"])
def test_forward_projectors_give_the_line_integrals_of_a_voxel_gaussian(method):
    det = DetectorGrid.centred((32, 32), 1.6)
    g = _geometry(Pu_mm=0.0, gamma_deg=1.0, beta_deg=0.5)
    vol = Volume(shape=(50, 51, 51), voxel_mm=0.8, radius_mm=20.0)
    zs, ys, xs = vol.axes()
    Z, Y, X = np.meshgrid(zs, ys, xs, indexing="ij")
    x = (np.exp(-((X - 2) ** 2 + (Y + 1) ** 2 + Z ** 2) / (2 * 3.0 ** 2))).astype(np.float32)
    th = np.radians([0.0, 37.0, 90.0, 211.0])
    p = forward_project(x, vol, Rig.of(g, det), det.shape, th, step_voxels=0.25, method=method)
    pose = g.pose(0.0)
    rr, cc = np.mgrid[0:32, 0:32].astype(float)
    d = det.pixel_position(pose, rr, cc) - pose.source_mm
    d /= np.linalg.norm(d, axis=-1)[..., None]
    ref = []
    for a in th:  # the Gaussian's line integral in closed form, along each pixel's ray (the object turned by a)
        ca, sa = math.cos(a), math.sin(a)
        R = np.array([[ca, sa, 0], [-sa, ca, 0], [0, 0, 1.0]])  # scanner frame -> object frame
        o = R @ pose.source_mm - np.array([2.0, -1.0, 0.0])
        dd = d @ R.T
        tmin = -(dd @ o)
        dist2 = np.sum(o ** 2) - tmin ** 2
        ref.append(math.sqrt(2 * math.pi) * 3.0 * np.exp(-dist2 / (2 * 3.0 ** 2)))
    ref = np.array(ref)
    assert np.abs(p - ref).max() < 0.02 * ref.max()  # 0.011 measured: the voxels' own smoothing


def test_object_scan_refuses_what_it_cannot_use(full_fan):
    det, truth, y, angles = full_fan
    with pytest.raises(InconsistentDataError, match="full turn"):
        calibrate_object(y[:45], angles[:45], det, truth)
    with pytest.raises(ConecalError, match="cannot determine"):
        calibrate_object(y, angles, det, truth, free=("D_mm",))
    with pytest.raises(ConecalError, match="angles"):
        calibrate_object(y, angles[:-1], det, truth)


def test_object_scan_command_chain(tmp_path, capsys):
    """simulate-scan --object, then calibrate with the output and the report in another folder."""
    geo = tmp_path / "truth_in.json"
    save_geometry(geo, _geometry())
    assert main(["simulate-scan", "--object", "ellipsoids", "--geometry", str(geo), "--shape", "48,48",
                 "--pixel-pitch-mm", "1.6", "--angles-deg", "0:360:5", "--supersample", "1", "--seed", "3",
                 "--nominal-error", "2,0,0,-0.5", "-o", str(tmp_path / "obj"), "--truth", str(tmp_path / "t.json"),
                 "--quiet"]) == 0
    manifest = json.loads((tmp_path / "obj" / "scan.json").read_text())
    assert manifest["phantom"] == {"kind": "none"} and "nominal" in manifest
    out = tmp_path / "elsewhere"
    out.mkdir()
    assert main(["calibrate", str(tmp_path / "obj"), "-o", str(out / "g.json"), "--report", str(out / "r.html"),
                 "--quiet"]) == 0
    d = json.loads((out / "g.json").read_text())
    assert d["format"] == "conecal/geometry@1" and d["method"] == "object-consistency"
    assert "Fx_mm" in d["fixed_parameters"] and d["free_parameters"] == ["gamma_deg", "Pu_mm"]
    html = (out / "r.html").read_text()
    assert "held" in html and "data:image/png;base64," in html
    # no nominal and no --start: one line, nothing written
    del manifest["nominal"]
    (tmp_path / "obj" / "scan.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    assert main(["calibrate", str(tmp_path / "obj"), "-o", str(out / "g2.json"), "--quiet"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--start GEOM" in err[0] and not (out / "g2.json").exists()
    # with --start: the phantom calibration of last week
    assert main(["calibrate", str(tmp_path / "obj"), "-o", str(out / "g3.json"), "--start", str(geo),
                 "--fix", "gamma_deg", "--quiet"]) == 0
    d3 = json.loads((out / "g3.json").read_text())
    assert "gamma_deg" in d3["fixed_parameters"] and d3["free_parameters"] == ["Pu_mm"]


def test_simulated_nominal_tilts_about_the_central_ray_point():
    """simulate-scan's --nominal-error tilts and turns the detector about where the central ray meets it:
    the nominal's central-plane row is the truth's unless DPV says otherwise."""
    from conecal.calibration.object_scan_cost import search_start
    from conecal.cli.simulate import _nominal_with_error
    g = _geometry(Pu_mm=-30.0)
    det = DetectorGrid.centred((64, 64), 0.4)
    names = ("uc_mm", "vc_mm", "beta_rad", "gamma_rad")
    point = lambda x: search_start({k: float(v) for k, v in zip(OMEGA_NAMES, x.omega)}, names)
    moved = point(_nominal_with_error(g, det, (2.5, -3.0, 0.5, 0.6))) - point(g)
    assert moved == pytest.approx([1.0, -1.2, math.radians(0.5), math.radians(0.6)], abs=1e-9)


def test_scan_from_without_a_phantom_is_an_object_scan(tmp_path):
    """A folder of TIFFs, scan-from into another folder (no --phantom), then calibrate with --start."""
    geo = tmp_path / "truth_in.json"
    save_geometry(geo, _geometry())
    assert main(["simulate-scan", "--object", "ellipsoids", "--geometry", str(geo), "--shape", "40,40",
                 "--pixel-pitch-mm", "1.6", "--angles-deg", "0:360:6", "--supersample", "1", "--seed", "4",
                 "-o", str(tmp_path / "sim"), "--quiet"]) == 0
    data = tmp_path / "share"
    data.mkdir()
    for f in sorted((tmp_path / "sim").glob("proj_*.tif")):
        (data / f.name).write_bytes(f.read_bytes())
    out = tmp_path / "work"
    out.mkdir()
    assert main(["scan-from", str(data), "-o", str(out / "scan.json"), "--angles-deg", "0:360:6",
                 "--pixel-pitch-mm", "1.6"]) == 0
    assert json.loads((out / "scan.json").read_text())["phantom"] == {"kind": "none"}
    assert main(["calibrate", str(out / "scan.json"), "-o", str(out / "g.json"), "--start", str(geo), "--quiet"]) == 0
    assert json.loads((out / "g.json").read_text())["method"] == "object-consistency"


def test_offset_detector_object_scan_command_chain(tmp_path):
    """A half-fan scan: calibrate writes the geometry with gamma and the centre of rotation fitted."""
    geo = tmp_path / "g.json"
    save_geometry(geo, _geometry(Pu_mm=-30.0))
    assert main(["simulate-scan", "--object", "ellipsoids", "--geometry", str(geo), "--shape", "40,64",
                 "--pixel-pitch-mm", "1.6", "--angles-deg", "0:360:6", "--supersample", "1", "--seed", "5",
                 "--object-radius-mm", "30", "--nominal-error", "2,0,0,0.5", "-o", str(tmp_path / "half"), "--quiet"]) == 0
    assert main(["calibrate", str(tmp_path / "half"), "-o", str(tmp_path / "out.json"), "--quiet"]) == 0
    d = json.loads((tmp_path / "out.json").read_text())
    assert d["free_parameters"] == ["gamma_deg", "Pu_mm"] and d["std"]["gamma_deg"] > 0
    assert abs(d["gamma_deg"] - _geometry(Pu_mm=-30.0).parameters()["gamma_deg"]) < 0.3


def test_held_std_from_the_option_or_the_start_files_std():
    """--held-std in file units -> fit units; else a phantom calibration's own std; bad input refused."""
    from conecal.calibration.scan_calibration import parse_held_std
    assert parse_held_std("beta_deg=0.2,Pv_mm=0.5") == pytest.approx({"beta_rad": math.radians(0.2), "Pv_mm": 0.5})
    phantom_std = {"beta_deg": 0.01, "principal_point_mm": [0.02, 0.03], "sdd_mm": 0.5}
    assert parse_held_std(None, phantom_std) == pytest.approx({"beta_rad": math.radians(0.01), "Pv_mm": 0.03})
    assert parse_held_std(None, {"beta_deg": None, "principal_point_mm": [0.02, None]}) == {}  # an object scan's file
    assert parse_held_std(None, None) == {}
    for bad in ("gamma_deg=0.1", "beta_deg", "beta_deg=-1"):
        with pytest.raises(ConecalError):
            parse_held_std(bad)
