"""From X-ray images to geometry: scans, detection, labelling, bad input."""

import json
import math

import numpy as np

from conecal.cli import main
from conecal.model.detector import DetectorGrid
from conecal.model.markers import ImageSettings, Marker
from conecal.io.scan import load_scan
from conecal.calibration.from_images import detect_scan
from conecal.imaging.simulate import simulate_scan
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.calibration.analytic import calibrate

G = section7_geometry()
DET = DetectorGrid.centred((1536, 1536), 0.1)


def test_balls_all_in_one_image_labelled_and_localised(tmp_path):
    c, A = section7_octahedron_pose()
    truth = simulate_scan(tmp_path / "s", G, DET, 40.0, Marker("ball", 1.0), c, A, [0, 90, 180, 270], seed=3)
    res = detect_scan(tmp_path / "s")
    m = res.measurements
    assert len(m.views) == 4 and all(len(v.markers) == 6 for v in m.views)
    # the labels may be a symmetry of the octahedron's, but the same physical ball in every view
    pts = {k: np.array(v) for k, v in truth["points_mm"].items()}
    phys = []
    for v in m.views:
        pred = {k: G.project(p, math.radians(v.angle_deg))[0] for k, p in pts.items()}
        phys.append({lab: min(pred, key=lambda k: np.linalg.norm(pred[k] - uv)) for lab, uv in v.markers.items()})
        err = [np.linalg.norm(pred[phys[-1][lab]] - uv) / 0.1 for lab, uv in v.markers.items()]
        assert max(err) < 0.08  # pixels
    assert all(p == phys[0] for p in phys)
    r = calibrate(m)
    assert abs(r.geometry.D_mm - G.D_mm) < 0.05


def test_flat_dark_and_gain(tmp_path):
    """A detector with 5 % pixel gains and a dark level: the flat and dark fields correct them."""
    c, A = section7_octahedron_pose()
    truth = simulate_scan(tmp_path / "s", G, DET, 40.0, Marker("ball", 1.0), c, A, [0, 180], seed=3, flat=True,
                          settings=ImageSettings(I0=1e4, dark=100.0, gain_sigma=0.05))
    d = json.loads((tmp_path / "s" / "scan.json").read_text())
    assert d["flat"] == "flat.tif" and d["dark"] == "dark.tif"
    res = detect_scan(tmp_path / "s")
    pts = {k: np.array(v) for k, v in truth["points_mm"].items()}
    err = [min(np.linalg.norm(G.project(p, math.radians(v.angle_deg))[0] - uv) for p in pts.values()) / 0.1
           for v in res.measurements.views for uv in v.markers.values()]
    assert np.sqrt(np.mean(np.square(err))) < 0.03


def test_cone_scan_to_geometry(tmp_path):
    """The section 7 setup from cone images: the model fit removes the line fit's bias in Pv and Rz."""
    c, A = section7_octahedron_pose()
    simulate_scan(tmp_path / "s", G, DET, 40.0, Marker("cone", 2.0, 8.0), c, A, [0, 180],
                  settings=ImageSettings(I0=1e4, blur_px=0.5), seed=11)
    res = detect_scan(tmp_path / "s")
    line = calibrate(res.first_pass, "two-view").geometry
    model = calibrate(res.measurements, "two-view").geometry
    assert abs(model.Pv_mm - G.Pv_mm) < 0.03 and abs(model.detector_ref[2]) < 0.03
    assert abs(model.Pv_mm - G.Pv_mm) < abs(line.Pv_mm - G.Pv_mm)
    q = res.measurements.views[0].extra["quality"]["+t"]
    assert q["method"] == "cone model fit" and q["std_px"][0] < 0.1


def _scan(tmp_path, **kw):
    c, A = section7_octahedron_pose()
    det = DetectorGrid.centred((256, 256), 0.6)
    simulate_scan(tmp_path / "s", G, det, 40.0, Marker("ball", 1.5), c, A, [0, 180], seed=1, **kw)
    return tmp_path / "s"


def _edit(path, fn):
    p = path / "scan.json"
    d = json.loads(p.read_text())
    fn(d)
    p.write_text(json.dumps(d))


def _expect(capsys, folder, msg, out):
    code = main(["detect", str(folder), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and msg in err, err
    assert not out.exists()


def test_scan_bad_input(tmp_path, capsys):
    import tifffile

    s = _scan(tmp_path)
    out = tmp_path / "m.json"
    assert main(["detect", str(s), "-o", str(out), "--quiet"]) == 0 and out.exists()
    out.unlink()
    (s / "v001.tif").rename(s / "moved.tif")
    _expect(capsys, s, "missing", out)
    (s / "moved.tif").rename(s / "v001.tif")
    good = (s / "v000.tif").read_bytes()
    (s / "v000.tif").write_bytes(b"not a tiff")
    _expect(capsys, s, "cannot read the image", out)
    tifffile.imwrite(s / "v000.tif", np.zeros((100, 100), np.uint16))
    _expect(capsys, s, "differs from the manifest", out)
    tifffile.imwrite(s / "v000.tif", np.full((256, 256), 7, np.uint16))
    _expect(capsys, s, "constant", out)
    a = np.ones((256, 256), np.float32)
    a[3, 3] = np.nan
    tifffile.imwrite(s / "v000.tif", a)
    _expect(capsys, s, "NaN", out)
    (s / "v000.tif").write_bytes(good)
    _edit(s, lambda d: d["images"][0].update(marker="+q"))
    _expect(capsys, s, "not a label", out)
    _edit(s, lambda d: (d["images"][0].pop("marker"), d["phantom"].update(marker="pyramid")))
    _expect(capsys, s, "must be 'cone' or 'ball'", out)
    _edit(s, lambda d: (d["phantom"].update(marker="ball"), d.update(format="conecal/scan@9")))
    _expect(capsys, s, "not supported", out)
    _edit(s, lambda d: (d.update(format="conecal/scan@1"), d["detector"].update(shape=[256])))
    _expect(capsys, s, "detector.shape", out)


def test_marker_partly_off_the_detector_is_flagged(tmp_path):
    c, A = section7_octahedron_pose()
    det = DetectorGrid(shape=(1536, 1536), pixel_pitch_mm=0.1, reference_px=(767.5, 767.5))
    simulate_scan(tmp_path / "s", G, det, 40.0, Marker("ball", 1.0), c, A, [0, 90, 180, 270], seed=2)
    # crop the detector: the images keep rows 0-1259 and a ball near the bottom edge is cut
    import tifffile

    from conecal.io.images import write_tiff as _write_tiff

    d = json.loads((tmp_path / "s" / "scan.json").read_text())
    for im in d["images"]:
        a = tifffile.imread(tmp_path / "s" / im["file"]).astype(float)
        _write_tiff(tmp_path / "s" / im["file"], a[:1260])
    d["detector"]["shape"] = [1260, 1536]
    (tmp_path / "s" / "scan.json").write_text(json.dumps(d))
    res = detect_scan(tmp_path / "s", passes=1)
    flags = [f for v in res.measurements.views for q in v.extra["quality"].values() for f in q["flags"]]
    assert any("off the detector" in f for f in flags) or any("shadows found" in w for w in res.warnings)


def test_simulate_scan_cli_and_calibrate_from_scan(tmp_path, capsys):
    out = tmp_path / "scan"
    assert main(["simulate-scan", "-o", str(out), "--marker", "ball", "--shape", "512,512", "--pixel-pitch-mm", "0.3",
                 "--truth", str(tmp_path / "t.json"), "--seed", "4", "--quiet", "--angles-deg", "0,90,180,270"]) == 0
    assert load_scan(out).marker.kind == "ball"
    assert main(["calibrate", str(out / "scan.json"), "-o", str(tmp_path / "g.json"), "--quiet"]) == 0
    d = json.loads((tmp_path / "g.json").read_text())
    assert abs(d["sdd_mm"] - G.D_mm) < 0.2 and "std" in d
    assert main(["simulate-scan", "-o", str(out), "--quiet"]) == 2  # not empty: refuse to overwrite
    assert "not empty" in capsys.readouterr().err
