"""The angle direction of every vendor reader, end to end: a simulated scan written as the vendor stores it.

One helix scan is simulated with conecal (images in conecal's convention: the view from the source,
stage angle right-handed about +z) for a scanner described by Nikon keys through CIL's geometry
model of a Nikon scan (written out here, independently of the reader). Each test then writes the
files a vendor's software would write for that scan, applying the vendor's documented convention
in reverse (docs/vendors.md):

* Nikon ``.xtekct`` + ``_ctdata.txt`` (or ``.ang``): images flipped left-right (CIL's panel origin
  is top-right), angles in Nikon's sense (CIL's anticlockwise angle is ``180 - angle``);
* Bruker SkyScan ``.log``: images as seen from the source, ``Rotation Direction`` CC in the sense of
  TIGRE's and ASTRA's readers (and CW, by reordering the same images; and a CC scan of the other
  sense, which ``conecal calibrate`` must find and say);
* a folder of TIFFs with the angles in conecal's convention;
* NXtomo: frames as seen from the source, ``rotation_angle`` right-handed about the up axis.

``scan_from`` -> manifest -> ``detect_scan`` -> ``calibrate_best`` must then give the true
geometry mapped by the documented frame map (Nikon: conecal's mirror world, where Pu and gamma
change sign), within 4 standard deviations and a small slack; and the manifest's ``nominal``
must be the geometry written into the vendor file. A wrong angle sign makes the calibration fail
or the geometry mirrored: both caught here (a negated-angle control shows it).
"""

import contextlib
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import tifffile

from conecal.calibration.from_images import detect_scan
from conecal.calibration.pipeline import calibrate_best, negate_angles
from conecal.errors import ConecalError
from conecal.imaging.simulate import simulate_phantom_scan
from conecal.io.formats import geometry_from_dict
from conecal.io.vendors import scan_from
from conecal.model.designs import helix
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry, ViewPose
from conecal.model.markers import ImageSettings
from conecal.model.parameters import std_by_parameter

SHAPE = (112, 112)  # rows, columns
PITCH = 0.9  # mm
N_VIEWS = 24
STEP = 15.0  # deg per projection, a full turn
#: the truth, as Nikon keys (mm, deg); every value off zero so that a mirror or a sign shows
NIKON = {"SrcToObject": 300.0, "SrcToDetector": 700.0, "DetectorOffsetX": 2.7, "DetectorOffsetY": -1.8,
         "ObjectOffsetX": 0.6, "ObjectTilt": 0.5, "ObjectRoll": -0.8}
NIKON_ANGLES = STEP * np.arange(N_VIEWS)  # InitialAngle = 0
SETTINGS = ImageSettings(I0=2e4, blur_px=0.5, supersample=2)
PHANTOM = helix(8, radius_mm=15.0, height_mm=30.0, ball_radius_mm=1.2)
#: parameters compared with the truth, and the slack added to 4 std (mm or deg)
SLACK = {"D_mm": 0.1, "SAD_mm": 0.1, "Pu_mm": 0.1, "Pv_mm": 0.1, "beta_deg": 0.01, "gamma_deg": 0.005}


def _rot_axis(a, t):
    a = np.asarray(a, float) / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def cil_physical_geometry(keys):
    """conecal's geometry of the physical scanner (view from the source) that Nikon keys describe.

    CIL's ``NikonDataReader`` model, written out here: source ``(0, -SOD, 0)``, beam along +y, z
    up; detector centre ``(-DetectorOffsetX, SDD - SOD, DetectorOffsetY)`` perpendicular to y, its
    panel origin top-right (columns run along -x, rows down); the rotation axis through
    ``(-ObjectOffsetX, 0, 0)`` along ``R_x(-ObjectTilt) R_y(ObjectRoll) z``; CIL's anticlockwise
    (right-handed about that axis) angle is ``180 - angle``. Seen from the source (looking along
    +y, z up) +x is to the right: the physical view has u = +x, v = +z, and the Nikon image is its
    left-right mirror.

    Returns
    -------
    ScannerGeometry
        With the reference point at the detector centre (the centre pixel).
    """
    sod, sdd = keys["SrcToObject"], keys["SrcToDetector"]
    t, r = math.radians(-keys["ObjectTilt"]), math.radians(keys["ObjectRoll"])
    a = _rot_axis([1, 0, 0], t) @ _rot_axis([0, 1, 0], r) @ np.array([0.0, 0.0, 1.0])
    pose = ViewPose(source_mm=np.array([0.0, -sod, 0.0]),
                    detector_origin_mm=np.array([-keys["DetectorOffsetX"], sdd - sod, keys["DetectorOffsetY"]]),
                    u_axis=np.array([1.0, 0.0, 0.0]), v_axis=np.array([0.0, 0.0, 1.0]))
    g, _ = ScannerGeometry.from_pose(pose, axis_point_mm=(-keys["ObjectOffsetX"], 0.0, 0.0), axis_direction=a)
    return g


def physical_angles(nikon_angles):
    """CIL's right-handed angle of each Nikon angle (``180 - angle``)."""
    return 180.0 - np.asarray(nikon_angles, float)


def _params(g: ScannerGeometry) -> dict:
    p = g.parameters()
    return {"D_mm": p["D_mm"], "SAD_mm": math.hypot(*g.source_mm[:2]), "Pu_mm": p["Pu_mm"], "Pv_mm": p["Pv_mm"],
            "beta_deg": p["beta_deg"], "gamma_deg": p["gamma_deg"]}


def mirrored(params: dict) -> dict:
    """The documented frame map of a left-right mirrored detector (Nikon): Pu and gamma change sign."""
    out = dict(params)
    out["Pu_mm"], out["gamma_deg"] = -params["Pu_mm"], -params["gamma_deg"]
    return out


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """One simulated helix scan (conecal's convention) of the scanner described by ``NIKON``."""
    g = cil_physical_geometry(NIKON)
    det = DetectorGrid.centred(SHAPE, PITCH)
    out = tmp_path_factory.mktemp("sim") / "scan"
    simulate_phantom_scan(out, g, det, PHANTOM, (0.5, -0.3, 1.0), np.eye(3), physical_angles(NIKON_ANGLES),
                                  settings=SETTINGS, flat=True, seed=7, workers=1)
    man = json.loads((out / "scan.json").read_text())
    images = [tifffile.imread(out / im["file"]) for im in man["images"]]
    return {"geometry": g, "params": _params(g), "images": images, "flat": tifffile.imread(out / man["flat"]),
            "angles": [im["angle_deg"] for im in man["images"]], "folder": out}


def _tree(folder: Path) -> dict:
    """Every file and folder under ``folder`` with its size and modification time (to see that nothing changed)."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for n in dirs + files:
            st = os.lstat(os.path.join(root, n))
            out[os.path.relpath(os.path.join(root, n), folder)] = (st.st_size, st.st_mtime_ns)
    return out


@contextlib.contextmanager
def _read_only(folder: Path):
    """The folder and its files read-only (a read-only share), restored afterwards."""
    paths = [Path(r) / n for r, ds, fs in os.walk(folder) for n in ds + fs] + [folder]
    modes = {q: os.lstat(q).st_mode for q in paths}
    try:
        for q in paths:
            os.chmod(q, modes[q] & ~0o222)
        yield
    finally:
        for q in reversed(paths):
            os.chmod(q, modes[q])


def chain(source, tmp: Path, *options) -> tuple[dict, dict]:
    """``conecal scan-from SOURCE -o elsewhere/scan.json && conecal calibrate elsewhere/scan.json``.

    The data's folder is read-only during both commands (and must be left unchanged); the manifest is
    written in another folder. Returns the manifest and the calibrated geometry file.
    """
    from conecal.cli import main

    source = Path(source)
    data = source if source.is_dir() else source.parent
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "phantom.json").write_text(json.dumps(PHANTOM))
    before = _tree(data)
    with _read_only(data):
        assert main(["scan-from", str(source), "-o", str(elsewhere / "scan.json"), "--phantom",
                     str(elsewhere / "phantom.json"), "--quiet", *options]) == 0
        assert main(["calibrate", str(elsewhere / "scan.json"), "-o", str(elsewhere / "geometry.json"),
                     "--quiet"]) == 0
    assert _tree(data) == before, "the data's folder changed"
    manifest = json.loads((elsewhere / "scan.json").read_text())
    assert manifest["data_root"] == str(data.resolve())
    return manifest, json.loads((elsewhere / "geometry.json").read_text())


def _check_against_truth(geometry: dict, expected: dict, what: str):
    sd = std_by_parameter(geometry["std"])
    got = _params(geometry_from_dict(geometry, what))
    # the source-axis distance's std: Fx's (the source is at (Fx, Fy) with |Fy| << Fx)
    sd["SAD_mm"] = sd["Fx_mm"]
    for k, slack in SLACK.items():
        assert abs(got[k] - expected[k]) < 4 * sd[k] + slack, \
            f"{what}: {k} = {got[k]:.5g}, truth {expected[k]:.5g} (std {sd[k]:.2g})"


def _check_nominal(nominal: dict, expected: dict, keys, what: str, tol=1e-6):
    got = _params(geometry_from_dict(nominal, "nominal"))
    for k in keys:
        assert abs(got[k] - expected[k]) < tol, f"{what} nominal: {k} = {got[k]:.8g}, truth {expected[k]:.8g}"


def _angles_match_content(manifest_angles, content_angles, sense: float):
    """Each image's manifest angle is its content's physical angle (times ``sense``) up to one constant."""
    d = np.asarray(manifest_angles, float) - sense * np.asarray(content_angles, float)
    d = (d - d[0] + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(d, 0.0, atol=1e-9)


# --------------------------------------------------------------------------------------------- Nikon

XTEKCT = """[XTekCT]
Name=part
SrcToObject={SrcToObject}
SrcToDetector={SrcToDetector}
DetectorPixelsX={cols}
DetectorPixelsY={rows}
DetectorPixelSizeX={pitch}
DetectorPixelSizeY={pitch}
DetectorOffsetX={DetectorOffsetX}
DetectorOffsetY={DetectorOffsetY}
CentreOfRotationTop=0
CentreOfRotationBottom=0
ObjectOffsetX={ObjectOffsetX}
ObjectTilt={ObjectTilt}
ObjectRoll={ObjectRoll}
WhiteLevel={white}
Projections={n}
InitialAngle=0
AngularStep={step}
InputSeparator=_
InputDigits=4
Units=mm

[Xrays]
XraykV=120
"""


def write_nikon(folder, sim, angle_file="ctdata"):
    """The files Nikon's software writes for the simulated scan: mirrored images, Nikon's angles."""
    folder.mkdir()
    (folder / "part.xtekct").write_text(XTEKCT.format(cols=SHAPE[1], rows=SHAPE[0], pitch=PITCH, white=SETTINGS.I0,
                                                      n=N_VIEWS, step=STEP, **NIKON))
    for k, img in enumerate(sim["images"]):
        tifffile.imwrite(folder / f"part_{k + 1:04d}.tif", np.ascontiguousarray(img[:, ::-1]))
    if angle_file == "ctdata":
        # as the XT software writes it: three header lines (the second of them numbers), 'n angle time' rows, and
        # one more view than Projections, the first again at 360 deg (its image too)
        tifffile.imwrite(folder / f"part_{N_VIEWS + 1:04d}.tif", np.ascontiguousarray(sim["images"][0][:, ::-1]))
        angles = list(NIKON_ANGLES) + [360.0]
        rows = "".join(f"{k + 1}\t{a:08.4f}\t{2.8 + 0.7 * k:08.4f}\r\n" for k, a in enumerate(angles))
        (folder / "part_ctdata.txt").write_bytes((f"Projections\tFrames\tExposure(ms)\r\n{N_VIEWS}\t1\t708.00\r\n"
                                                  "Projection\tAngle(deg)\tTime(s)\r\n" + rows).encode())
    elif angle_file == "ang":  # an .ang file counting the other way (as CIL's old reader has it)
        rows = "".join(f"{k + 1}:\t{-a:.4f}\n" for k, a in enumerate(NIKON_ANGLES))
        (folder / "part.ang").write_text("Projection\tAngle(deg)\n" + rows)
    return folder / "part.xtekct"


@pytest.fixture(scope="module")
def nikon(sim, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nikon")
    folder = tmp / "scan"
    xtekct = write_nikon(folder, sim)
    # the helix's real coordinates: the reader mirrors them
    m, geometry = chain(xtekct, tmp)
    return {"manifest": m, "geometry": geometry, "folder": folder, "xtekct": xtekct, "scan": tmp / "elsewhere"}


def test_nikon_scan_calibrates_to_the_truth_in_the_mirror_world(sim, nikon):
    """Nikon: mirrored images + Nikon's clockwise angles -> the truth with Pu and gamma negated."""
    m = nikon["manifest"]
    assert len(m["images"]) == N_VIEWS and any("repeats the first view" in n for n in m["vendor"]["notes"])
    assert m["vendor"]["mirrored"] is True and m["vendor"]["phantom_mirrored"] is True
    assert m["phantom"]["points_mm"]["b01"] == [-PHANTOM["points_mm"]["b01"][0]] + PHANTOM["points_mm"]["b01"][1:]
    # conecal's angle is the Nikon angle: in the mirror world the image content turns the other way
    _angles_match_content([im["angle_deg"] for im in m["images"]], sim["angles"], -1.0)
    expected = mirrored(sim["params"])
    _check_against_truth(nikon["geometry"], expected, "Nikon")
    # the nominal geometry is the truth written into the .xtekct, mapped the same way
    _check_nominal(m["nominal"], expected, SLACK, "Nikon")
    assert m["acquisition"]["I0"] == SETTINGS.I0
    # control: the same markers with the angles negated (what a reader with the wrong sign gives) admit no
    # scanner: the fit fails, or ends far from the noise level
    res = detect_scan(nikon["scan"] / "scan.json", workers=1)
    try:
        wrong = calibrate_best(negate_angles(res.measurements), robust=False, max_nfev=300)
    except ConecalError:
        return
    assert wrong.rms_mm > 10 * nikon["geometry"]["rms_reprojection_mm"], \
        "negated angles fit as well: the test would not catch a wrong angle sign"


def test_nikon_ang_file_and_nominal_angles_give_the_same_angles(sim, nikon, tmp_path):
    """The .ang file (counting the other way) and InitialAngle/AngularStep alone: the same angles per image."""
    ref = [im["angle_deg"] for im in nikon["manifest"]["images"]]
    m_ang = scan_from(write_nikon(tmp_path / "ang", sim, angle_file="ang"))
    assert m_ang["vendor"]["angle_source"] == "part.ang"
    np.testing.assert_allclose([im["angle_deg"] for im in m_ang["images"]], ref, atol=1e-9)
    m_none = scan_from(write_nikon(tmp_path / "none", sim, angle_file=None))
    assert m_none["vendor"]["angle_source"] == "InitialAngle/AngularStep"
    np.testing.assert_allclose([im["angle_deg"] for im in m_none["images"]], ref, atol=1e-9)


def test_nikon_export_round_trip_of_the_calibrated_geometry(sim, nikon, tmp_path, capsys):
    """``conecal export --to nikon --template``: the calibrated geometry written into a copy of the .xtekct;
    read back it is the same geometry, and its keys are the truth's keys within the calibration's uncertainty."""
    from conecal.cli import main
    from conecal.io.jsonfile import write_json_atomic

    d = nikon["geometry"]
    write_json_atomic(tmp_path / "calibrated.json", d)
    out = nikon["folder"] / "corrected.xtekct"
    assert main(["export", str(tmp_path / "calibrated.json"), "--to", "nikon", "--template", str(nikon["xtekct"]),
                 "--scan", str(nikon["scan"] / "scan.json"), "-o", str(out)]) == 0
    capsys.readouterr()
    back = geometry_from_dict(scan_from(out)["nominal"], "read back")
    assert back.isclose(geometry_from_dict(d), atol_mm=1e-6, atol_rad=1e-9)
    # the written keys against the keys the scan was made with
    from conecal.io.vendors.nikon import read_xtekct

    ini = read_xtekct(out)
    sd = std_by_parameter(d["std"])
    tol = {"SrcToDetector": 4 * sd["D_mm"] + 0.1, "DetectorOffsetX": 4 * sd["Pu_mm"] + 0.1,
           "DetectorOffsetY": 4 * sd["Pv_mm"] + 0.1, "ObjectTilt": 4 * sd["beta_deg"] + 0.01,
           "ObjectRoll": 4 * sd["gamma_deg"] + 0.005, "SrcToObject": 4 * sd["Fx_mm"] + 0.1,
           "ObjectOffsetX": 4 * sd["Fy_mm"] + 0.1}
    for k, t in tol.items():
        assert abs(float(ini.get(k, "xtekct")) - NIKON[k]) < t, f"{k} = {ini.get(k, 'xtekct')}, truth {NIKON[k]}"


# --------------------------------------------------------------------------------------------- Bruker

LOG = """[System]
Scanner=SkyScan1172
Camera Pixel Size (um)={cam_um}
CameraXYRatio=1.0000
[Acquisition]
Filename Prefix=cal_
Filename Index Length=4
Number Of Files={n}
Number Of Rows={rows}
Number Of Columns={cols}
Optical Axis (line)={axis_line}
Object to Source (mm)={sod}
Camera to Source (mm)={sdd}
Image Pixel Size (um)={img_um}
Image Format=TIFF
Camera binning=1x1
Scanning Start Angle=0
Rotation Step (deg)={step}
Rotation Direction={direction}
Reference Intensity={i0}
Flat Field Correction=ON
"""


def write_bruker(folder, sim, direction, sense=1):
    """The files SkyScan writes: images as seen from the source, angles start + k step turning ``direction``.

    As TIGRE's and ASTRA's readers take them, a CC scan puts the source at +k step: the object turns by
    -k step. The simulated physical angles are ``180 - 15 k``: a CC scan is the images in order, a CW scan
    the same images in the order that turns the other way. ``sense=-1`` writes the images of the other
    sense (what a scanner whose convention is not the readers' would give).
    """
    folder.mkdir()
    g = sim["geometry"]
    p = sim["params"]
    sod, sdd = p["SAD_mm"], p["D_mm"]
    ref_r = (SHAPE[0] - 1) / 2
    axis_line = ref_r - p["Pv_mm"] / PITCH  # the row of the central ray (the principal point)
    (folder / "cal.log").write_text(LOG.format(cam_um=PITCH * 1000, n=N_VIEWS, rows=SHAPE[0], cols=SHAPE[1],
                                               axis_line=f"{axis_line:.6f}", sod=f"{sod:.6f}", sdd=f"{sdd:.6f}",
                                               img_um=PITCH * 1000 * sod / sdd, step=STEP, direction=direction,
                                               i0=SETTINGS.I0))
    assert g.D_mm == pytest.approx(sdd)
    in_order = (direction == "CC") == (sense == 1)
    order = list(range(N_VIEWS)) if in_order else [(12 - j) % N_VIEWS for j in range(N_VIEWS)]
    for j, k in enumerate(order):
        tifffile.imwrite(folder / f"cal_{j:04d}.tif", sim["images"][k])
    return folder / "cal.log", order


def test_bruker_cc_scan_calibrates_to_the_truth(sim, tmp_path):
    """Bruker: images as seen from the source, CC -> angle_deg = -(start + k step); the truth itself (no mirror)."""
    log, order = write_bruker(tmp_path / "cc", sim, "CC")
    m = scan_from(log, phantom=PHANTOM)
    assert m["vendor"]["mirrored"] is False and m["vendor"]["sense_assumed"] is True
    assert [im["angle_deg"] for im in m["images"][:3]] == pytest.approx([0.0, -STEP, -2 * STEP])
    _angles_match_content([im["angle_deg"] for im in m["images"]], [sim["angles"][k] for k in order], 1.0)
    _, geometry = chain(log, tmp_path)
    _check_against_truth(geometry, sim["params"], "Bruker CC")
    assert not any("other rotation sense" in w for w in geometry.get("warnings", []))
    # the .log holds the distances and the central ray's row (not the tilts nor the axis's column)
    _check_nominal(m["nominal"], sim["params"], ("D_mm", "SAD_mm", "Pv_mm"), "Bruker", tol=1e-5)
    assert m["detector"]["pixel_pitch_mm"] == pytest.approx([PITCH, PITCH])


def test_bruker_cw_gives_each_image_its_physical_angle(sim, tmp_path):
    """CW: the same images, reordered to turn the other way: every image keeps its physical angle."""
    log, order = write_bruker(tmp_path / "cw", sim, "CW")
    m = scan_from(log, phantom=PHANTOM)
    _angles_match_content([im["angle_deg"] for im in m["images"]], [sim["angles"][k] for k in order], 1.0)


def test_bruker_scan_of_the_other_sense_fits_with_a_warning(sim, tmp_path, capsys):
    """A CC scan whose images turn the other way than the readers' convention: the assumed sense does not fit,
    conecal calibrate tries the other, which fits, and says so in the geometry's warnings and on stderr."""
    log, _ = write_bruker(tmp_path / "other", sim, "CC", sense=-1)
    capsys.readouterr()
    _, geometry = chain(log, tmp_path)
    assert "other rotation sense" in capsys.readouterr().err
    assert any("the bruker scan fits in the other rotation sense" in w for w in geometry["warnings"])
    _check_against_truth(geometry, sim["params"], "Bruker, the other sense")


# --------------------------------------------------------------------------------------------- TIFFs


def test_tiff_folder_scan_calibrates_to_the_truth(sim, tmp_path):
    """A folder of TIFFs, angles given in conecal's convention, a flat among them."""
    folder = tmp_path / "tiffs"
    folder.mkdir()
    for k, img in enumerate(sim["images"]):
        tifffile.imwrite(folder / f"proj{k}.tif", img)  # natural order: proj2 before proj10
    tifffile.imwrite(folder / "flat.tif", sim["flat"])
    m = scan_from(folder, phantom=PHANTOM, angles_deg=",".join(f"{a:g}" for a in sim["angles"]),
                  pixel_pitch_mm=PITCH)
    assert m["flat"] == "flat.tif" and m["nominal"] is None
    assert [im["file"] for im in m["images"]] == [f"proj{k}.tif" for k in range(N_VIEWS)]
    _, geometry = chain(folder, tmp_path, "--angles-deg=" + ",".join(f"{a:g}" for a in sim["angles"]),
                        f"--pixel-pitch-mm={PITCH}")
    _check_against_truth(geometry, sim["params"], "TIFF folder")


# --------------------------------------------------------------------------------------------- NXtomo


def write_nxtomo(path, sim, *, lr_flipped=False):
    """An NXtomo file (written with the nxtomo package): a dark, a flat, then the projections."""
    import pint
    from nxtomo.application.nxtomo import NXtomo
    from nxtomo.nxobject.nxdetector import ImageKey

    frames = [np.zeros(SHAPE), sim["flat"]] + [img[:, ::-1] if lr_flipped else img for img in sim["images"]]
    angles = [0.0, 0.0] + list(sim["angles"])  # the stage's own (physical) angle, flipped detector or not
    nx = NXtomo()
    nx.instrument.detector.data = np.stack(frames).astype(np.float32)
    nx.instrument.detector.image_key_control = ([ImageKey.DARK_FIELD, ImageKey.FLAT_FIELD]
                                                + [ImageKey.PROJECTION] * len(sim["images"]))
    ureg = pint.get_application_registry()
    nx.sample.rotation_angle = np.asarray(angles) * ureg.degree
    nx.instrument.detector.x_pixel_size = PITCH * ureg.millimeter
    nx.instrument.detector.y_pixel_size = PITCH * ureg.millimeter
    # distances along the beam (the detector normal): the Nikon keys the scan was made with
    nx.instrument.source.distance = NIKON["SrcToObject"] * ureg.millimeter
    nx.instrument.detector.distance = (NIKON["SrcToDetector"] - NIKON["SrcToObject"]) * ureg.millimeter
    # the axis's column, from the detector centre: where the axis point O of the central plane projects
    uv = sim["geometry"].project(np.zeros((1, 3)), 0.0)[0]
    nx.instrument.detector.x_rotation_axis_pixel_position = float(uv[0] / PITCH)
    if lr_flipped:
        from nxtomo.utils.transformation import DetYFlipTransformation

        nx.instrument.detector.transformations.add_transformation(DetYFlipTransformation(flip=True))
    nx.save(str(path), "entry0000")
    return path


def test_nxtomo_scan_calibrates_to_the_truth(sim, tmp_path):
    """NXtomo: frames as seen from the source, rotation_angle right-handed; the frames read inside the file."""
    folder = tmp_path / "nx"
    folder.mkdir()
    path = write_nxtomo(folder / "scan.nx", sim)
    m = scan_from(path, phantom=PHANTOM)
    assert m["vendor"]["mirrored"] is False
    assert m["images"][0]["frame"] == 2 and m["flat"]["frames"] == [1] and m["dark"]["frames"] == [0]
    _angles_match_content([im["angle_deg"] for im in m["images"]], sim["angles"], 1.0)
    _check_nominal(m["nominal"], sim["params"], ("D_mm",), "NXtomo")
    # the file holds no tilts: the source-axis distance is right up to what the 0.5 deg tilt changes (0.01 mm)
    _check_nominal(m["nominal"], sim["params"], ("SAD_mm",), "NXtomo", tol=0.02)
    nom = geometry_from_dict(m["nominal"], "nominal")
    assert nom.project(np.zeros((1, 3)), 0.0)[0][0] == pytest.approx(
        sim["geometry"].project(np.zeros((1, 3)), 0.0)[0][0], abs=1e-6)
    _, geometry = chain(path, tmp_path)
    _check_against_truth(geometry, sim["params"], "NXtomo")


def test_nxtomo_lr_flipped_detector_is_the_mirror_world(sim, tmp_path):
    """A left-right flipped detector: conecal negates rotation_angle and works in the mirror world."""
    path = write_nxtomo(tmp_path / "flipped.nx", sim, lr_flipped=True)
    m = scan_from(path)
    assert m["vendor"]["mirrored"] is True
    # the stored frames are the mirror of the physical view: in the mirror world the content turns the
    # other way round
    _angles_match_content([im["angle_deg"] for im in m["images"]], sim["angles"], -1.0)


def test_physical_geometry_is_what_the_nikon_keys_say(sim):
    """Sanity of the CIL model above: the principal point and distances follow from the keys directly."""
    p = sim["params"]
    assert p["Pu_mm"] == pytest.approx(NIKON["DetectorOffsetX"], abs=1e-9)
    assert p["Pv_mm"] == pytest.approx(-NIKON["DetectorOffsetY"], abs=1e-9)
    assert p["D_mm"] == pytest.approx(NIKON["SrcToDetector"], abs=1e-9)
    assert p["SAD_mm"] == pytest.approx(math.hypot(NIKON["SrcToObject"], NIKON["ObjectOffsetX"]), rel=1e-4)


# --------------------------------------------------------------------------------------------- images inside a file


def test_multipage_tiff_pages_are_read_as_the_images(sim, tmp_path):
    """One multi-page TIFF: {file, page} entries, each page read (with the checks) as its own image."""
    from conecal.io.images import ImageRef, read_image
    from conecal.io.scan import load_scan

    f = tmp_path / "scan.tif"
    tifffile.imwrite(f, np.stack(sim["images"]))
    m = scan_from(f, phantom=PHANTOM, angles_deg=sim["angles"], pixel_pitch_mm=PITCH)
    assert m["images"][3]["page"] == 3 and m["images"][3]["file"] == "scan.tif"
    (tmp_path / "scan.json").write_text(json.dumps(m))
    scan = load_scan(tmp_path / "scan.json")
    assert all(isinstance(im.file, ImageRef) for im in scan.images)
    assert len({im.file for im in scan.images}) == N_VIEWS  # one image per page, not one per file
    for k in (0, 7, N_VIEWS - 1):
        np.testing.assert_array_equal(read_image(scan.images[k].file, SHAPE), sim["images"][k])
    assert scan.images[7].file.name == "scan.tif[page 7]"
    with pytest.raises(ConecalError, match="page 24 does not exist"):
        read_image(ImageRef(path=f, page=N_VIEWS), SHAPE)
    with pytest.raises(ConecalError, match="differs from the manifest's detector shape"):
        read_image(ImageRef(path=f, page=0), (SHAPE[0], SHAPE[1] + 1))


def test_hdf5_frames_are_read_and_bad_entries_refused(sim, tmp_path):
    """{file, dataset, frame} entries: the frame read; flat {frames} averaged; bad entries named in one line."""
    from conecal.io.images import ImageRef, read_image
    from conecal.io.scan import load_scan

    path = write_nxtomo(tmp_path / "scan.nx", sim)
    m = scan_from(path, phantom=PHANTOM)
    (tmp_path / "scan.json").write_text(json.dumps(m))
    scan = load_scan(tmp_path / "scan.json")
    ds = m["images"][0]["dataset"]
    np.testing.assert_allclose(read_image(scan.images[5].file, SHAPE), sim["images"][5])
    np.testing.assert_allclose(read_image(scan.flat, SHAPE, allow_constant=True), sim["flat"])
    assert np.all(read_image(scan.dark, SHAPE, allow_constant=True) == 0)
    assert len({im.file for im in scan.images}) == N_VIEWS
    with pytest.raises(ConecalError, match="frame 99 does not exist"):
        read_image(ImageRef(path=path, dataset=ds, frames=(99,)), SHAPE)
    with pytest.raises(ConecalError, match="no dataset /nope"):
        read_image(ImageRef(path=path, dataset="/nope", frames=(0,)), SHAPE)
    with pytest.raises(ConecalError, match="the image is constant"):
        read_image(scan.dark, SHAPE)
    bad = {"frame without dataset": ({"frame": 2}, "no 'dataset'"),
           "page and dataset": ({"page": 0, "dataset": ds, "frame": 2}, "both a TIFF 'page'"),
           "negative frame": ({"dataset": ds, "frame": -1}, "whole number from 0"),
           "boolean frame": ({"dataset": ds, "frame": True}, "whole number from 0"),
           "frames for a projection": ({"dataset": ds, "frames": [2, 3]}, "exactly one of 'frame'"),
           "empty dataset": ({"dataset": "", "frame": 2}, "HDF5 dataset path")}
    for entry, msg in bad.values():
        m2 = json.loads(json.dumps(m))
        m2["images"][0] = {"file": "scan.nx", "angle_deg": 0.0, **entry}
        (tmp_path / "bad.json").write_text(json.dumps(m2))
        with pytest.raises(ConecalError, match=msg):
            load_scan(tmp_path / "bad.json")
    m2 = json.loads(json.dumps(m))
    m2["flat"] = {"file": "scan.nx", "dataset": ds, "frames": []}
    (tmp_path / "bad.json").write_text(json.dumps(m2))
    with pytest.raises(ConecalError, match="list of 1 to"):
        load_scan(tmp_path / "bad.json")
