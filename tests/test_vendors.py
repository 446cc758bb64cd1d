"""Scanner files in and out: Nikon .xtekct, Bruker SkyScan .log, NXtomo, TIFF folders (tests/fixtures built here).

The fixture files follow the formats' public descriptions (CIL's NikonDataReader and TIGRE's
loaders for .xtekct, _ctdata.txt and .ang; SkyScan .log files as posted by users; the nxtomo
package for NXtomo). The angle direction and the mirror of the Nikon mapping are checked against
CIL's own geometry model, written out independently below.
"""

import hashlib
import json
import math
import os
from pathlib import Path
import shutil

import numpy as np
import pytest
import tifffile
from hypothesis import given, settings, strategies as st

from conecal.io.vendors import VendorFormatError, scan_from, scan_from_bruker, scan_from_nikon, scan_from_tiffs
from conecal.io.vendors.frames import edge_displacement_px, project_px
from conecal.errors import FormatError
from conecal.io.images import read_image
from conecal.io.scan import load_scan
from conecal.io.vendors.nikon import nikon_geometry, nikon_keys_from_geometry, read_xtekct
from conecal.io.vendors.tiffs import parse_angles
from conecal.toolkits.nikon import export_nikon

ROWS, COLS = 6, 8


def _tifs(folder, names, shape=(ROWS, COLS)):
    for i, n in enumerate(names):
        tifffile.imwrite(folder / n, np.full(shape, 1000 + i, np.uint16))


XTEKCT = """[XTekCT]
Name=part
VoxelsX=8
VoxelSizeX=0.05
SrcToObject={sod}
SrcToDetector={sdd}
MaskRadius=10
DetectorPixelsX={cols}
DetectorPixelsY={rows}
DetectorPixelSizeX={pc}
DetectorPixelSizeY={pr}
DetectorOffsetX={dx}
DetectorOffsetY={dy}
CentreOfRotationTop=0
CentreOfRotationBottom=0
WhiteLevel=60000
Projections={n}
InitialAngle={init}
AngularStep={step}
ObjectOffsetX={ox}
ObjectTilt={tilt}
ObjectRoll={roll}
InputSeparator=_
InputDigits=4
InputFolderName=
Units=mm

[Xrays]
XraykV=120
"""


def nikon_scan(folder, *, n=4, sod=100.0, sdd=800.0, dx=0.0, dy=0.0, ox=0.0, tilt=0.0, roll=0.0, init=0.0,
               step=90.0, pr=0.2, pc=0.2, text=None):
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "part.xtekct"
    p.write_text(text or XTEKCT.format(sod=sod, sdd=sdd, cols=COLS, rows=ROWS, pc=pc, pr=pr, dx=dx, dy=dy, n=n,
                                       init=init, step=step, ox=ox, tilt=tilt, roll=roll))
    _tifs(folder, [f"part_{k:04d}.tif" for k in range(1, n + 1)])
    return p


# --------------------------------------------------------------------------------------------- Nikon


def test_nikon_manifest(tmp_path):
    p = nikon_scan(tmp_path / "scan", init=10.0, step=90.0)
    m = scan_from_nikon(p, manifest_dir=tmp_path)
    json.dumps(m, allow_nan=False)
    assert m["format"] == "conecal/scan@1"
    assert m["detector"] == {"shape": [ROWS, COLS], "pixel_pitch_mm": [0.2, 0.2],
                             "reference_px": [(ROWS - 1) / 2, (COLS - 1) / 2]}
    assert [im["file"] for im in m["images"]] == [f"scan/part_{k:04d}.tif" for k in range(1, 5)]
    # conecal's angle is the Nikon angle itself (in conecal's mirror world)
    assert [im["angle_deg"] for im in m["images"]] == [10.0, 100.0, 190.0, 280.0]
    assert m["acquisition"]["I0"] == 60000 and m["flat"] is None and m["vendor"]["mirrored"] is True
    g = m["nominal"]
    assert g["format"] == "conecal/geometry@1"
    assert g["beta_deg"] == pytest.approx(0) and g["gamma_deg"] == pytest.approx(0)
    assert g["source_mm"] == pytest.approx([100.0, 0.0, 0.0])
    assert g["detector_ref_mm"] == pytest.approx([-700.0, 0.0, 0.0])
    assert g["sdd_mm"] == pytest.approx(800.0) and g["principal_point_mm"] == pytest.approx([0.0, 0.0])


def test_nikon_offsets_signs(tmp_path):
    """DetectorOffsetX moves the detector along the columns: the principal point moves to lower columns."""
    m = scan_from_nikon(nikon_scan(tmp_path, dx=1.0, dy=0.5, ox=0.3))
    g = m["nominal"]
    assert g["principal_point_mm"] == pytest.approx([-1.0, -0.5])
    # the axis lies ObjectOffsetX along the columns from the source's central ray: Fy = -ObjectOffsetX
    assert g["source_mm"][1] == pytest.approx(-0.3)


def _cil_pixel(keys, shape, pitch, w0, theta_n):
    """CIL's model of a Nikon scan (NikonDataReader), independent of conecal's mapping.

    CIL frame: source (0, -SOD, 0), beam +y, z up; axis through (-ObjectOffsetX, 0, 0) along
    R_x(-tilt) R_y(roll) z; detector centre (-DetectorOffsetX, SDD - SOD, DetectorOffsetY), panel
    directions x and z, origin top-right; CIL angle 180 - theta_n, anticlockwise about the axis.
    """
    sod, sdd = keys["SrcToObject"], keys["SrcToDetector"]
    t, r = math.radians(-keys["ObjectTilt"]), math.radians(keys["ObjectRoll"])
    tilt_m = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    roll_m = np.array([[math.cos(r), 0, math.sin(r)], [0, 1, 0], [-math.sin(r), 0, math.cos(r)]])
    a = tilt_m @ roll_m @ np.array([0.0, 0.0, 1.0])
    A = np.array([-keys["ObjectOffsetX"], 0.0, 0.0])
    S = np.array([0.0, -sod, 0.0])
    ang = math.radians(-theta_n)  # CIL angle (180 - theta_n) relative to theta_n = 0
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    Rot = np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
    w = A + Rot @ (w0 - A)
    d = w - S
    lam = (sdd - 0.0) / d[1]
    hit = S + lam * d
    cx, cz = -keys["DetectorOffsetX"], keys["DetectorOffsetY"]
    n_r, n_c = shape
    col = (n_c - 1) / 2 - (hit[0] - cx) / pitch[1]
    row = (n_r - 1) / 2 - (hit[2] - cz) / pitch[0]
    return np.array([row, col]), S, A, a


@pytest.mark.parametrize("tilt,roll", [(0.0, 0.0), (2.0, -3.0)])
def test_nikon_angle_direction_and_mirror_match_cil(tmp_path, tilt, roll):
    """A point near the source, tracked over a turn: CIL's pixels == conecal's (nominal geometry)."""
    keys = {"SrcToObject": 120.0, "SrcToDetector": 700.0, "DetectorOffsetX": 2.5, "DetectorOffsetY": -1.5,
            "ObjectOffsetX": 0.8, "ObjectTilt": tilt, "ObjectRoll": roll}
    shape, pitch = (600, 800), (0.2, 0.25)
    m = scan_from_nikon(nikon_scan(tmp_path, sod=120.0, sdd=700.0, dx=2.5, dy=-1.5, ox=0.8, tilt=tilt, roll=roll,
                                   pr=0.2, pc=0.25, text=XTEKCT.format(
                                       sod=120.0, sdd=700.0, cols=800, rows=600, pc=0.25, pr=0.2, dx=2.5, dy=-1.5,
                                       n=4, init=0, step=90, ox=0.8, tilt=tilt, roll=roll).replace(
                                       "DetectorPixelsX=800", "DetectorPixelsX=8").replace(
                                       "DetectorPixelsY=600", "DetectorPixelsY=6")))
    g = nikon_geometry(src_to_object=120.0, src_to_detector=700.0, detector_offset_mm=(2.5, -1.5),
                       object_offset_x=0.8, object_tilt_deg=tilt, object_roll_deg=roll, shape=shape,
                       pixel_pitch_rc=pitch)
    assert m["vendor"]["values"]["ObjectTilt"] == tilt
    _, S, A, a = _cil_pixel(keys, shape, pitch, np.zeros(3), 0.0)
    O = A + ((S - A) @ a) * a  # foot of the source on the axis
    toward = (S - O) / np.linalg.norm(S - O)
    r = 30.0
    w0 = O + r * toward + 5.0 * a  # 30 mm from the axis toward the source, 5 mm up the axis
    F = np.array(g["source_mm"])
    p = r * np.array([F[0], F[1], 0.0]) / math.hypot(F[0], F[1]) + np.array([0.0, 0.0, 5.0])
    ref = ((shape[0] - 1) / 2, (shape[1] - 1) / 2)
    for theta in (0.0, 30.0, 90.0, 200.0):
        cil = _cil_pixel(keys, shape, pitch, w0, theta)[0]
        ours = project_px(g, [p], theta, ref, pitch)[0]
        np.testing.assert_allclose(ours, cil, atol=1e-7)
    # and the point moves towards higher columns as the Nikon angle grows (CIL: clockwise from above)
    assert _cil_pixel(keys, shape, pitch, w0, 5.0)[0][1] > _cil_pixel(keys, shape, pitch, w0, 0.0)[0][1]


def test_nikon_ctdata_and_ang_files(tmp_path):
    p = nikon_scan(tmp_path / "a", step=90.0)
    (tmp_path / "a" / "_ctdata.txt").write_text("Projection\tAngle\tTime\nheader\n\n1\t0.0\t1\n2\t90.1\t2\n3\t180.0\t3\n"
                                                "4\t269.9\t4\n")
    m = scan_from_nikon(p)
    assert [im["angle_deg"] for im in m["images"]] == [0.0, 90.1, 180.0, 269.9]
    assert m["vendor"]["angle_source"] == "_ctdata.txt"
    # an .ang file counting the other way round (as TIGRE's and CIL's readers expect) is negated
    p = nikon_scan(tmp_path / "b", step=90.0)
    (tmp_path / "b" / "part.ang").write_text("Proj\tAngle(deg)\n1:\t000.000\n2:\t-090.000\n3:\t-180.000\n4:\t-270.000\n")
    m = scan_from_nikon(p)
    assert [im["angle_deg"] for im in m["images"]] == [0.0, 90.0, 180.0, 270.0]
    # a file that contradicts AngularStep is refused, naming both
    p = nikon_scan(tmp_path / "c", step=45.0)
    (tmp_path / "c" / "part.ang").write_text("Angles\n1: 0.0\n2: 90.0\n3: 180.0\n4: 270.0\n")
    with pytest.raises(VendorFormatError, match="AngularStep"):
        scan_from_nikon(p)
    # wrong count
    p = nikon_scan(tmp_path / "d")
    (tmp_path / "d" / "_ctdata.txt").write_text("h\nh\nh\n1\t0\n2\t90\n")
    with pytest.raises(VendorFormatError, match="Projections"):
        scan_from_nikon(p)


@pytest.mark.parametrize("edit,key", [
    (lambda t: t.replace("SrcToObject=100.0\n", ""), "SrcToObject"),
    (lambda t: t.replace("DetectorPixelSizeX=0.2", "DetectorPixelSizeX=-0.2"), "DetectorPixelSizeX"),
    (lambda t: t.replace("SrcToDetector=800.0", "SrcToDetector=nan"), "SrcToDetector"),
    (lambda t: t.replace("SrcToDetector=800.0", "SrcToDetector=50"), "SrcToObject"),
    (lambda t: t.replace("Projections=4", "Projections=5"), "Projections"),
    (lambda t: t.replace("Projections=4", "Projections=200000"), "Projections"),
    (lambda t: t.replace("DetectorPixelsX=8", "DetectorPixelsX=9"), "DetectorPixels"),
    (lambda t: t.replace("AngularStep=90.0\n", ""), "AngularStep"),
    (lambda t: t + "[XTekCT]\nSrcToObject=99\n", "SrcToObject"),
    (lambda t: t.replace("[XTekCT]", "[Other]"), "XTekCT"),
])
def test_nikon_errors_name_the_key(tmp_path, edit, key):
    text = XTEKCT.format(sod=100.0, sdd=800.0, cols=COLS, rows=ROWS, pc=0.2, pr=0.2, dx=0, dy=0, n=4, init=0.0,
                         step=90.0, ox=0, tilt=0, roll=0)
    p = nikon_scan(tmp_path, text=edit(text))
    with pytest.raises(VendorFormatError, match=key) as exc:
        scan_from_nikon(p)
    assert "\n" not in str(exc.value)


def _random_nikon_keys(rng):
    sod = rng.uniform(30, 400)
    return {"SrcToObject": sod, "SrcToDetector": sod * rng.uniform(1.5, 8), "DetectorOffsetX": rng.uniform(-20, 20),
            "DetectorOffsetY": rng.uniform(-20, 20), "ObjectOffsetX": rng.uniform(-3, 3),
            "ObjectTilt": rng.uniform(-5, 5), "ObjectRoll": rng.uniform(-5, 5)}


def _geometry_of(keys, shape=(ROWS, COLS), pitch=(0.2, 0.2), reference_px=None):
    return nikon_geometry(src_to_object=keys["SrcToObject"], src_to_detector=keys["SrcToDetector"],
                          detector_offset_mm=(keys["DetectorOffsetX"], keys["DetectorOffsetY"]),
                          object_offset_x=keys["ObjectOffsetX"], object_tilt_deg=keys["ObjectTilt"],
                          object_roll_deg=keys["ObjectRoll"], shape=shape, pixel_pitch_rc=pitch,
                          reference_px=reference_px)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), r=st.floats(-50, 50), c=st.floats(-50, 50))
def test_nikon_keys_hold_every_parameter(seed, r, c):
    """xtekct keys <-> conecal geometry is one to one (any reference pixel)."""
    keys = _random_nikon_keys(np.random.default_rng(seed))
    g = _geometry_of(keys, reference_px=(r, c))
    back = nikon_keys_from_geometry(g, shape=(ROWS, COLS), pixel_pitch_rc=(0.2, 0.2), reference_px=(r, c))
    for k, v in keys.items():
        assert back[k] == pytest.approx(v, abs=1e-9), k


def test_nikon_export_round_trip(tmp_path):
    """Write the calibrated values into the template, read the copy back: the same geometry."""
    rng = np.random.default_rng(3)
    p = nikon_scan(tmp_path / "scan")
    truth = _geometry_of(_random_nikon_keys(rng))
    out = tmp_path / "scan" / "corrected.xtekct"
    rep = export_nikon(truth, p, out)
    assert rep["not_held"] == [] and rep["cost_px"] < 1e-6
    text = out.read_text()
    assert "[Xrays]\nXraykV=120" in text and "MaskRadius=10" in text  # the rest copied unchanged
    back = scan_from_nikon(out)["nominal"]
    for k in ("beta_deg", "gamma_deg", "sdd_mm"):
        assert back[k] == pytest.approx(truth[k], abs=1e-8)
    for k in ("source_mm", "detector_ref_mm", "principal_point_mm"):
        np.testing.assert_allclose(back[k], truth[k], atol=1e-7)


def test_nikon_export_reports_what_the_template_cannot_hold(tmp_path):
    """An old-style template (no ObjectOffsetX/Tilt/Roll): offset and roll go to CentreOfRotationTop/Bottom,
    the tilt is reported with its cost at the detector edge."""
    text = XTEKCT.format(sod=100.0, sdd=800.0, cols=COLS, rows=ROWS, pc=0.2, pr=0.2, dx=0, dy=0, n=4, init=0.0,
                         step=90.0, ox=0, tilt=0, roll=0)
    for k in ("ObjectOffsetX", "ObjectTilt", "ObjectRoll"):
        text = text.replace(f"{k}=0\n", "")
    p = nikon_scan(tmp_path / "scan", text=text)
    keys = {"SrcToObject": 100.0, "SrcToDetector": 800.0, "DetectorOffsetX": 0.4, "DetectorOffsetY": -0.2,
            "ObjectOffsetX": 0.3, "ObjectTilt": 1.0, "ObjectRoll": 0.5}
    truth = _geometry_of(keys)
    rep = export_nikon(truth, p, tmp_path / "out.xtekct")
    assert [x["key"] for x in rep["not_held"]] == ["ObjectTilt"]
    back = scan_from_nikon(nikon_scan(tmp_path / "scan2", text=(tmp_path / "out.xtekct").read_text()))["nominal"]
    assert back["gamma_deg"] == pytest.approx(truth["gamma_deg"], abs=0.02)  # roll held by the CoR pair
    assert back["beta_deg"] == pytest.approx(0.0, abs=1e-9)
    # the reported cost is the edge displacement of the geometry read back
    cost = edge_displacement_px(truth, back, (ROWS, COLS), ((ROWS - 1) / 2, (COLS - 1) / 2), (0.2, 0.2))
    assert rep["cost_px"] == pytest.approx(cost, rel=1e-6) and cost > 0
    assert rep["not_held"][0]["cost_px"] == pytest.approx(cost, rel=1e-3)
    # with add_missing_keys the three keys are appended and everything is held
    rep2 = export_nikon(truth, p, tmp_path / "out2.xtekct", add_missing_keys=True)
    assert rep2["not_held"] == [] and rep2["cost_px"] < 1e-6 and set(rep2["added"]) == {"ObjectOffsetX",
                                                                                           "ObjectTilt", "ObjectRoll"}


def test_edge_cost_matches_hand_estimates():
    """Costs at the detector edge: an axis offset d costs 2 d M / pitch (half a turn), a detector offset
    of one pixel one pixel, a 1 deg axis tilt (the field's top edge 40 mm up the axis swinging
    2 x 40 sin(1 deg) mm along and across the beam) about 25-30 px at magnification 5."""
    base = {"SrcToObject": 200.0, "SrcToDetector": 1000.0, "DetectorOffsetX": 0.0, "DetectorOffsetY": 0.0,
            "ObjectOffsetX": 0.0, "ObjectTilt": 0.0, "ObjectRoll": 0.0}
    shape, pitch = (2000, 2000), (0.2, 0.2)
    ref = ((shape[0] - 1) / 2, (shape[1] - 1) / 2)
    h = _geometry_of(base, shape, pitch)

    def cost(**kw):
        return edge_displacement_px(_geometry_of(dict(base, **kw), shape, pitch), h, shape, ref, pitch)

    assert cost(DetectorOffsetX=0.2) == pytest.approx(1.0, rel=1e-6)
    assert cost(ObjectOffsetX=0.1) == pytest.approx(2 * 0.1 * 5 / 0.2, rel=0.1)
    assert 20 < cost(ObjectTilt=1.0) < 35


# --------------------------------------------------------------------------------------------- Bruker

LOG = """[System]
Scanner=SkyScan1275
Camera Pixel Size (um)=75.0
Camera X/Y Ratio=1.0000
[Acquisition]
Data Directory=D:\\Results\\x
Filename Prefix=grain
Number Of Files=  {n}
Number Of Rows= {rows}
Number Of Columns= {cols}
Filename Index Length=4
Camera binning={binning}
Image Rotation=0.0000
Optical Axis (line)=  {axis}
Object to Source (mm)=50.0
Camera to Source (mm)=250.0
Image Pixel Size (um)=30.000
Image Format=TIFF
Depth (bits)=16
Reference Intensity=58000
Rotation Step (deg)=0.600
Use 360 Rotation=YES
Flat Field Correction=ON
Rotation Direction={direction}
"""


def bruker_scan(folder, *, n=3, direction="CC", binning="2x2", axis=2):
    folder.mkdir(exist_ok=True)
    p = folder / "grain.log"
    p.write_text(LOG.format(n=n, rows=ROWS, cols=COLS, binning=binning, axis=axis, direction=direction))
    _tifs(folder, [f"grain{k:04d}.tif" for k in range(n)])
    return p


def test_bruker_manifest(tmp_path):
    m = scan_from_bruker(bruker_scan(tmp_path))
    assert m["detector"]["pixel_pitch_mm"] == pytest.approx([0.15, 0.15])  # 75 um x binning 2
    assert [im["file"] for im in m["images"]] == ["grain0000.tif", "grain0001.tif", "grain0002.tif"]
    # CC: the source at +k step (TIGRE's and ASTRA's readers), the object at -k step
    assert [im["angle_deg"] for im in m["images"]] == pytest.approx([0.0, -0.6, -1.2])
    assert m["vendor"]["sense_assumed"] is True
    assert m["acquisition"]["I0"] == 58000
    g = m["nominal"]
    assert g["sdd_mm"] == pytest.approx(250.0) and g["source_mm"] == pytest.approx([50.0, 0.0, 0.0])
    # the central ray meets row 2 (Optical Axis); the reference (centre) row is 2.5: Pv = +0.5 pitch
    assert g["principal_point_mm"] == pytest.approx([0.0, 0.5 * 0.15])
    cw = scan_from_bruker(bruker_scan(tmp_path / "cw", direction="CW"))
    assert [im["angle_deg"] for im in cw["images"]] == pytest.approx([0.0, 0.6, 1.2])


@pytest.mark.parametrize("edit,key", [
    (lambda t: t.replace("Object to Source (mm)=50.0\n", ""), "Object to Source"),
    (lambda t: t.replace("Number Of Files=  3", "Number Of Files=  4"), "Number Of Files"),
    (lambda t: t.replace("Rotation Direction=CC", "Rotation Direction=UP"), "Rotation Direction"),
    (lambda t: t.replace("Camera binning=2x2", "Camera binning=two"), "Camera binning"),
    (lambda t: t.replace("Optical Axis (line)=  2", "Optical Axis (line)=  60"), "Optical Axis"),
])
def test_bruker_errors_name_the_key(tmp_path, edit, key):
    p = bruker_scan(tmp_path)
    p.write_text(edit(p.read_text()))
    with pytest.raises(VendorFormatError, match=key.replace("(", r"\(")):
        scan_from_bruker(p)


# --------------------------------------------------------------------------------------------- NXtomo


def nxtomo_scan(path, *, lr=False):
    import pint
    from nxtomo.application.nxtomo import NXtomo

    ureg = pint.get_application_registry()
    nx = NXtomo()
    keys = [2, 1, 0, 0, 0, 0, 1]
    nx.instrument.detector.data = np.arange(len(keys) * ROWS * COLS, dtype=np.uint16).reshape(len(keys), ROWS, COLS)
    nx.instrument.detector.image_key_control = keys
    nx.instrument.detector.x_pixel_size = nx.instrument.detector.y_pixel_size = 1e-4 * ureg.meter
    nx.instrument.detector.distance = 0.4 * ureg.meter
    nx.instrument.source.distance = 0.1 * ureg.meter
    nx.instrument.detector.x_rotation_axis_pixel_position = 1.5
    if lr:
        nx.instrument.detector.set_transformation_from_lr_flipped(True)
    nx.sample.rotation_angle = np.array([0, 0, 0, 90, 180, 270, 270.0]) * ureg.degree
    nx.save(file_path=str(path), data_path="entry0000")
    return path


def test_nxtomo_manifest(tmp_path):
    from conecal.io.vendors import scan_from_nxtomo

    p = nxtomo_scan(tmp_path / "scan.nx")
    m = scan_from(p)
    assert m["vendor"]["kind"] == "nxtomo"
    assert [im["frame"] for im in m["images"]] == [2, 3, 4, 5]
    assert [im["angle_deg"] for im in m["images"]] == [0, 90, 180, 270]
    assert m["images"][0]["file"] == "scan.nx" and m["images"][0]["dataset"] == "/entry0000/instrument/detector/data"
    assert m["flat"]["frames"] == [1, 6] and m["dark"]["frames"] == [0]
    assert m["detector"]["pixel_pitch_mm"] == pytest.approx([0.1, 0.1])
    g = m["nominal"]
    assert g["sdd_mm"] == pytest.approx(500.0)
    # the axis projects 1.5 px right of the centre: F lies -1.5 px x (100/500) x 0.1 mm along u
    assert g["source_mm"] == pytest.approx([100.0, -1.5 * 0.1 * 100 / 500, 0.0])
    m2 = scan_from_nxtomo(nxtomo_scan(tmp_path / "lr.nx", lr=True))
    assert [im["angle_deg"] for im in m2["images"]] == [0, -90, -180, -270] and m2["vendor"]["mirrored"]


# --------------------------------------------------------------------------------------------- TIFFs


def test_tiff_folder_and_stack(tmp_path):
    _tifs(tmp_path, ["p1.tif", "p10.tif", "p2.tif", "flat.tif"])
    m = scan_from(tmp_path, angles_deg="0:360:120", pixel_pitch_mm=0.1, manifest_dir=tmp_path.parent)
    assert [im["file"] for im in m["images"]] == [f"{tmp_path.name}/p{k}.tif" for k in (1, 2, 10)]
    assert [im["angle_deg"] for im in m["images"]] == [0, 120, 240]
    assert m["flat"] == f"{tmp_path.name}/flat.tif" and m["nominal"] is None
    stack = tmp_path / "stack" / "all.tif"
    stack.parent.mkdir()
    tifffile.imwrite(stack, np.zeros((3, ROWS, COLS), np.float32), photometric="minisblack")
    m = scan_from_tiffs(stack, angles_deg=[0, 1, 2], pixel_pitch_mm=[0.1, 0.2], reference_px="2,3")
    assert [im["page"] for im in m["images"]] == [0, 1, 2] and m["detector"]["reference_px"] == [2.0, 3.0]
    with pytest.raises(VendorFormatError, match="angles"):
        scan_from_tiffs(stack, angles_deg=[0, 1], pixel_pitch_mm=0.1)
    with pytest.raises(VendorFormatError, match="pixel_pitch_mm"):
        scan_from_tiffs(stack, angles_deg=[0, 1, 2], pixel_pitch_mm=0)
    with pytest.raises(VendorFormatError, match="TIFF sources only"):
        scan_from(nikon_scan(tmp_path / "nk"), angles_deg=[0])


@given(st.lists(st.floats(-36000, 36000), min_size=1, max_size=50))
def test_parse_angles_lists(values):
    assert parse_angles(",".join(repr(v) for v in values)) == pytest.approx(values)
    assert parse_angles(" ".join(repr(v) for v in values)) == pytest.approx(values)


@pytest.mark.parametrize("bad", ["nan", "inf", "1e999", "abc", "", " ", "1_80", "0x10", "36001"])
def test_parse_angles_refuses_non_numbers(bad):
    """Every bad entry, the empty one ("1,,2": not two views) included, is refused with a message naming it."""
    with pytest.raises(VendorFormatError, match=r"angles_deg\[1\]|beyond"):
        parse_angles(f"1,{bad},2")


def test_nikon_export_through_the_cli(tmp_path, capsys):
    """conecal scan-from, then conecal export --to nikon --template: the vendor's file with the geometry."""
    from conecal.cli import main
    from conecal.io.formats import geometry_from_dict
    from conecal.io.jsonfile import write_json_atomic

    p = nikon_scan(tmp_path / "scan", sod=120.0, sdd=700.0, dx=0.4, dy=-0.2, ox=0.1)
    assert main(["scan-from", str(p), "-o", str(tmp_path / "scan" / "scan.json"), "--quiet"]) == 0
    man = json.loads((tmp_path / "scan" / "scan.json").read_text())
    write_json_atomic(tmp_path / "geo.json", {"format": "conecal/geometry@1", **{k: v for k, v in man["nominal"].items()
                                                                                if k != "format"}})
    out = tmp_path / "corrected.xtekct"
    assert main(["export", str(tmp_path / "geo.json"), "--to", "nikon", "--template", str(p), "--scan",
                 str(tmp_path / "scan" / "scan.json"), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and out.is_file()
    back = scan_from_nikon(nikon_scan(tmp_path / "scan2", text=out.read_text()))["nominal"]
    assert geometry_from_dict(back).isclose(geometry_from_dict(man["nominal"]), atol_mm=1e-6, atol_rad=1e-9)
    # the template itself is never the output
    assert main(["export", str(tmp_path / "geo.json"), "--to", "nikon", "--template", str(p), "-o", str(p)]) == 2


# --------------------------------------------------------------------------------------------- real layouts

def ctdata(angles, n_header=None, newline="\r\n"):
    """A ``_ctdata.txt`` as Nikon's XT software writes it: three header lines (the second of them numbers),
    then ``number<TAB>angle<TAB>time`` rows with zero-padded angles."""
    n_header = len(angles) if n_header is None else n_header
    head = ["Projections\tFrames\tExposure(ms)", f"{n_header}\t1\t708.00", "Projection\tAngle(deg)\tTime(s)"]
    rows = [f"{k + 1}\t{a:08.4f}\t{2.8319 + 0.708 * k:08.4f}" for k, a in enumerate(angles)]
    return newline.join(head + rows) + newline


def test_nikon_ctdata_as_the_xt_software_writes_it(tmp_path):
    """The header's number line is no projection row; one more row and TIFF than Projections (the 360 deg
    repeat) are accepted, left out and noted."""
    p = nikon_scan(tmp_path, n=4, step=90.0)
    _tifs(tmp_path, ["part_0005.tif"])
    (tmp_path / "part_ctdata.txt").write_bytes(ctdata([0.0342, 90.0342, 180.0342, 270.0342, 360.0342],
                                                      n_header=4).encode())
    m = scan_from_nikon(p)
    assert [im["angle_deg"] for im in m["images"]] == pytest.approx([0.0342, 90.0342, 180.0342, 270.0342])
    assert [im["file"] for im in m["images"]] == [f"part_{k:04d}.tif" for k in range(1, 5)]
    notes = " | ".join(m["vendor"]["notes"])
    assert "row 5 (360.034 deg) repeats the first view" in notes and "part_0005.tif (projection 5" in notes


def test_bruker_360_repeat_is_left_out_with_a_note(tmp_path):
    p = bruker_scan(tmp_path, n=5)
    p.write_text(p.read_text().replace("Rotation Step (deg)=0.600", "Rotation Step (deg)=90.0"))
    m = scan_from_bruker(p)
    assert [im["angle_deg"] for im in m["images"]] == pytest.approx([0.0, -90.0, -180.0, -270.0])
    assert any("grain0004.tif (file 4) repeats the first view" in n for n in m["vendor"]["notes"])
    _tifs(tmp_path, ["grain0005.tif"])
    m = scan_from_bruker(p)
    assert len(m["images"]) == 4 and any("1 TIFF file(s) numbered beyond Number Of Files = 5 (grain0005.tif)" in n
                                         for n in m["vendor"]["notes"])


def test_nikon_tiffs_beyond_projections_are_noted(tmp_path):
    p = nikon_scan(tmp_path, n=4, step=45.0)  # no full turn: the 5th TIFF is no repeat
    _tifs(tmp_path, ["part_0005.tif", "part_0006.tif"])
    m = scan_from_nikon(p)
    assert len(m["images"]) == 4
    assert any("2 TIFF file(s) numbered outside 1..Projections = 4 (part_0005.tif, ...) left out" in n
               for n in m["vendor"]["notes"])
    # a full turn without an angle file: the 5th TIFF is the repeat at 360 deg
    p = nikon_scan(tmp_path / "turn", n=4, step=90.0)
    _tifs(tmp_path / "turn", ["part_0005.tif"])
    assert any("part_0005.tif (projection 5, one more than Projections = 4) repeats the first view" in n
               for n in scan_from_nikon(p)["vendor"]["notes"])


def test_nikon_latin1_name_is_read(tmp_path):
    """Windows software writes its code page: Name=pr\xe9 names the projections pr\xe9_NNNN.tif."""
    text = XTEKCT.format(sod=100.0, sdd=800.0, cols=COLS, rows=ROWS, pc=0.2, pr=0.2, dx=0, dy=0, n=4, init=0.0,
                         step=90.0, ox=0, tilt=0, roll=0).replace("Name=part", "Name=pr\xe9")
    (tmp_path / "s.xtekct").write_bytes(text.encode("latin-1"))
    _tifs(tmp_path, [f"pr\xe9_{k:04d}.tif" for k in range(1, 5)])
    assert scan_from_nikon(tmp_path / "s.xtekct")["images"][0]["file"] == "pr\xe9_0001.tif"


AXITOM = Path(__file__).parent / "data" / "axitom"


def test_axitom_fixture_is_the_published_file():
    notice = (AXITOM / "LICENSE").read_text()
    assert "MIT License" in notice
    for name in ("radiogram.xtekct", "radiogram.tif"):
        digest = hashlib.sha256((AXITOM / name).read_bytes()).hexdigest()
        assert f"{name:<17}{digest}" in notice.replace("sha256 ", "")


def test_axitom_nikon_xth_key_file(tmp_path):
    """The real .xtekct of a Nikon XT H (axitom): its folder holds one projection of 3142 (renamed by axitom):
    one line naming the count, the expected names and the TIFF that is there. With the 3142 projections
    present (here links to a copy of the one image) the manifest has the detector of DetectorPixelsX/Y (RegionPixelsX
    is the reconstruction region: 2000 > 1500 columns) and the key file's geometry and angles."""
    with pytest.raises(VendorFormatError) as exc:
        scan_from(AXITOM / "radiogram.xtekct", manifest_dir=tmp_path)
    msg = str(exc.value)
    assert "Projections = 3142 but 0 of the TIFF files 'SNO20160626_R20_00_025Cu_NNNN.tif'" in msg
    assert "radiogram.tif" in msg and "\n" not in msg
    shutil.copy(AXITOM / "radiogram.xtekct", tmp_path / "radiogram.xtekct")
    shutil.copy(AXITOM / "radiogram.tif", tmp_path / "image.tif")
    for k in range(1, 3143):
        os.symlink("image.tif", tmp_path / f"SNO20160626_R20_00_025Cu_{k:04d}.tif")
    m = scan_from(tmp_path / "radiogram.xtekct")
    assert m["detector"]["shape"] == [2000, 1500] and m["detector"]["pixel_pitch_mm"] == [0.2, 0.2]
    assert len(m["images"]) == 3142
    assert m["images"][1]["angle_deg"] == pytest.approx(3.36500000953674 + 0.11457670273711)
    assert m["images"][-1]["angle_deg"] - m["images"][0]["angle_deg"] == pytest.approx(360.0 - 0.11457670273711,
                                                                                        abs=1e-6)
    g = m["nominal"]
    assert g["sdd_mm"] == pytest.approx(1127.464) and g["source_mm"] == pytest.approx([76.7511959075928, 0, 0])
    assert any("floating-point" in n for n in m["vendor"]["notes"])
    # the one real image reads through the manifest (all 3142 are one file here: load_scan refuses that)
    one = {**m, "phantom": {"kind": "octahedron", "delta_mm": 20.0}}
    (tmp_path / "scan.json").write_text(json.dumps(one))
    with pytest.raises(FormatError, match="image 1 is image 0 again"):
        load_scan(tmp_path / "scan.json")
    (tmp_path / "scan.json").write_text(json.dumps({**one, "images": m["images"][:1]}))
    scan = load_scan(tmp_path / "scan.json")
    img = read_image(scan.images[0].file, (2000, 1500))
    assert 0.6 < img.min() and img.max() <= 1.0


# --------------------------------------------------------------------------------------------- Nikon export bytes

def test_nikon_export_copies_every_byte_it_does_not_change(tmp_path):
    """A Latin-1, CRLF template comes back byte for byte except the values of the geometry keys."""
    text = XTEKCT.format(sod=100.0, sdd=800.0, cols=COLS, rows=ROWS, pc=0.2, pr=0.2, dx=0, dy=0, n=4, init=0.0,
                         step=90.0, ox=0, tilt=0, roll=0).replace("Name=part", "Name=pr\xe9")
    raw = text.replace("\n", "\r\n").encode("latin-1")
    (tmp_path / "t.xtekct").write_bytes(raw)
    keys = {"SrcToObject": 101.5, "SrcToDetector": 799.0, "DetectorOffsetX": 0.4, "DetectorOffsetY": -0.2,
            "ObjectOffsetX": 0.3, "ObjectTilt": 0.5, "ObjectRoll": -0.25}
    export_nikon(_geometry_of(keys), tmp_path / "t.xtekct", tmp_path / "out.xtekct")
    out = (tmp_path / "out.xtekct").read_bytes()
    a, b = raw.split(b"\r\n"), out.split(b"\r\n")
    assert len(a) == len(b) and b"\n" not in out.replace(b"\r\n", b"")
    changed = {x.split(b"=")[0].decode() for x, y in zip(a, b) if x != y}
    assert changed <= set(keys) | {"CentreOfRotationTop", "CentreOfRotationBottom"} and "SrcToObject" in changed
    assert b"Name=pr\xe9\r\n" in out
    back = read_xtekct(tmp_path / "out.xtekct")
    for k, v in keys.items():
        assert float(back.get(k, "xtekct")) == pytest.approx(v, abs=1e-9)


def test_nikon_export_never_writes_through_a_planted_symlink(tmp_path):
    p = nikon_scan(tmp_path / "scan")
    victim = tmp_path / "victim"
    victim.write_text("keep me")
    os.symlink(victim, tmp_path / ".out.xtekct.tmp")
    export_nikon(_geometry_of(_random_nikon_keys(np.random.default_rng(1))), p, tmp_path / "out.xtekct")
    assert victim.read_text() == "keep me" and not (tmp_path / "out.xtekct").is_symlink()
    # the template's own geometry written back: the copy is the template, byte for byte
    export_nikon(scan_from_nikon(p)["nominal"], p, tmp_path / "same.xtekct")
    assert (tmp_path / "same.xtekct").read_bytes() == p.read_bytes()
    assert read_xtekct(tmp_path / "out.xtekct").get("SrcToObject", "xtekct") is not None


# --------------------------------------------------------------------------------------------- manifests written elsewhere

def test_manifest_written_elsewhere_records_the_data_root(tmp_path, capsys):
    p = nikon_scan(tmp_path / "share" / "scan")
    (tmp_path / "work").mkdir()
    m = scan_from(p, phantom={"kind": "octahedron", "delta_mm": 20.0}, manifest_dir=tmp_path / "work")
    assert m["data_root"] == str((tmp_path / "share" / "scan").resolve())
    assert m["images"][0]["file"] == "part_0001.tif" and m["vendor"]["file"] == "part.xtekct"
    (tmp_path / "work" / "scan.json").write_text(json.dumps(m))
    scan = load_scan(tmp_path / "work" / "scan.json")
    assert scan.images[3].file == tmp_path.resolve() / "share" / "scan" / "part_0004.tif"
    # the command says where the files are named from
    from conecal.cli import main

    assert main(["scan-from", str(p), "-o", str(tmp_path / "work" / "cli.json")]) == 0
    assert f"note: the images are named relative to data_root {m['data_root']}" in capsys.readouterr().out
    # a manifest in the data's folder, or above it, names the files relative to itself (no data_root)
    assert "data_root" not in scan_from(p, manifest_dir=tmp_path)
    assert scan_from(p, manifest_dir=tmp_path)["images"][0]["file"] == "share/scan/part_0001.tif"


# --------------------------------------------------------------------------------------------- the contract table

def _xtekct(tmp, edit=lambda t: t, n=4, step=90.0):
    text = XTEKCT.format(sod=100.0, sdd=800.0, cols=COLS, rows=ROWS, pc=0.2, pr=0.2, dx=0, dy=0, n=n, init=0.0,
                         step=step, ox=0, tilt=0, roll=0)
    return nikon_scan(tmp / "scan", n=n, text=edit(text))


def _with(path, name, data):
    (path.parent / name).write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


def _outside_link(tmp):
    p = _xtekct(tmp)
    (tmp / "secret").mkdir()
    tifffile.imwrite(tmp / "secret" / "x.tif", np.ones((ROWS, COLS), np.uint16))
    os.remove(p.parent / "part_0002.tif")
    os.symlink(tmp / "secret" / "x.tif", p.parent / "part_0002.tif")
    return p


def _name_outside(tmp):
    p = _xtekct(tmp, lambda t: t.replace("Name=part", "Name=../outside"))
    (tmp / "outside_0001.tif").write_bytes(b"")
    return p


def _input_folder_outside(tmp):
    p = _xtekct(tmp, lambda t: t.replace("InputFolderName=", "InputFolderName=../other"))
    (tmp / "other").mkdir()
    _tifs(tmp / "other", [f"part_{k:04d}.tif" for k in range(1, 5)])
    return p


def _manifest(tmp, **top):
    """A scan manifest in tmp/work naming the TIFFs of tmp/data through ``top`` keys (data_root, images)."""
    (tmp / "data").mkdir()
    _tifs(tmp / "data", ["a.tif", "b.tif"])
    (tmp / "work").mkdir()
    man = {"format": "conecal/scan@1", "detector": {"shape": [ROWS, COLS], "pixel_pitch_mm": 0.1,
                                                      "reference_px": [2.5, 3.5]},
           "phantom": {"kind": "octahedron", "delta_mm": 20.0},
           "images": [{"file": "a.tif", "angle_deg": 0.0}, {"file": "b.tif", "angle_deg": 180.0}]}
    man.update(top)
    (tmp / "work" / "scan.json").write_text(json.dumps(man))
    return ["calibrate", str(tmp / "work" / "scan.json")]


def _hdf5_escape(tmp, how):
    """An NXtomo file whose detector data is an external link or a virtual dataset into a file elsewhere."""
    import h5py

    (tmp / "scan").mkdir()
    p = nxtomo_scan(tmp / "scan" / "scan.nx")
    with h5py.File(tmp / "elsewhere.h5", "w") as g:
        g["data"] = np.ones((7, ROWS, COLS), np.uint16)
    with h5py.File(p, "a") as f:
        grp = f["entry0000/instrument/detector"]
        del grp["data"]
        if how == "external":
            grp["data"] = h5py.ExternalLink("../elsewhere.h5", "/data")
        else:
            layout = h5py.VirtualLayout(shape=(7, ROWS, COLS), dtype=np.uint16)
            layout[:] = h5py.VirtualSource(str(tmp / "elsewhere.h5"), "data", shape=(7, ROWS, COLS))
            grp.create_virtual_dataset("data", layout)
    return ["scan-from", str(p), "-o", str(tmp / "scan.json")]


def _loop(tmp):
    d = tmp / "tiffs"
    d.mkdir()
    _tifs(d, ["p1.tif", "p2.tif"])
    os.symlink("loop.tif", d / "loop.tif")
    return _manifest(tmp, images=[{"file": "../tiffs/loop.tif", "angle_deg": 0.0},
                                  {"file": "../tiffs/p2.tif", "angle_deg": 90.0}])


def _twice(tmp, edit):
    """A manifest of three TIFFs edited by ``edit(manifest)``: an image listed twice, a flat among the images, ..."""
    argv = _manifest(tmp)
    tifffile.imwrite(tmp / "data" / "c.tif", np.full((ROWS, COLS), 7, np.uint16))
    man = json.loads((tmp / "work" / "scan.json").read_text())
    man["data_root"] = str(tmp / "data")
    edit(man)
    (tmp / "work" / "scan.json").write_text(json.dumps(man))
    return argv


def _broken_link_folder(tmp):
    d = tmp / "tiffs"
    d.mkdir()
    _tifs(d, ["p1.tif", "p2.tif"])
    os.symlink("p3_moved.tif", d / "p3.tif")
    return ["scan-from", str(d), "--pixel-pitch-mm", "0.1", "--angles-deg", "0,90,180", "-o", str(tmp / "s.json")]


# name: (setup(tmp) -> argv, text expected in the one stderr line)
VENDOR_ROWS = {
    "AngularStep=1e308": (lambda t: ["scan-from", str(_xtekct(t, step=1e308)), "-o", str(t / "s.json")],
                          "AngularStep = 1e+308"),
    "Rotation Step 1e308": (lambda t: ["scan-from", str(_with(bruker_scan(t / "b"), "grain.log", LOG.format(
        n=3, rows=ROWS, cols=COLS, binning="2x2", axis=2, direction="CC").replace("=0.600", "=1e308"))),
        "-o", str(t / "s.json")], "Rotation Step (deg) = 1e+308"),
    "--angles-deg huge range": (lambda t: (_tifs(t, ["a.tif"]), ["scan-from", str(t), "--pixel-pitch-mm", "0.1",
                                                                 "--angles-deg=-1e308:1e308:1e306", "-o",
                                                                 str(t / "s.json")])[1], "within 36000"),
    "--angles-deg 0,,90": (lambda t: (_tifs(t, ["a.tif", "b.tif"]), ["scan-from", str(t), "--pixel-pitch-mm", "0.1",
                                                                     "--angles-deg", "0,,90", "-o",
                                                                     str(t / "s.json")])[1], "angles_deg[1]"),
    "--angles-deg 1_80": (lambda t: (_tifs(t, ["a.tif"]), ["scan-from", str(t), "--pixel-pitch-mm", "0.1",
                                                           "--angles-deg", "1_80", "-o", str(t / "s.json")])[1],
                          "'1_80'"),
    "Name=../outside": (lambda t: ["scan-from", str(_name_outside(t)), "-o", str(t / "s.json")], "holds a path"),
    "projection symlinked outside": (lambda t: ["scan-from", str(_outside_link(t)), "-o", str(t / "s.json")],
                                     "lies outside the scan's folder"),
    "InputFolderName=../other": (lambda t: ["scan-from", str(_input_folder_outside(t)), "-o", str(t / "s.json")],
                                 "InputFolderName"),
    "_ctdata.txt two angles swapped": (lambda t: ["scan-from", str(_with(_xtekct(t, n=6, step=60.0), "part_ctdata.txt",
                                                                         ctdata([0, 60, 180, 120, 240, 300]))),
                                                  "-o", str(t / "s.json")], "rows swapped"),
    "_ctdata.txt one more row, no repeat": (lambda t: ["scan-from", str(_with(_xtekct(t), "part_ctdata.txt",
                                                                              ctdata([0, 90, 180, 270, 300]))),
                                                       "-o", str(t / "s.json")], "lists 5 angles but Projections = 4"),
    "axitom key file, one image of 3142": (lambda t: ["scan-from", str(AXITOM / "radiogram.xtekct"), "-o",
                                                      str(t / "s.json")], "Projections = 3142 but 0"),
    "data_root /": (lambda t: _manifest(t, data_root="/"), "not a scan folder"),
    "data_root relative": (lambda t: _manifest(t, data_root="data"), "absolute path"),
    "data_root escaped with ..": (lambda t: _manifest(t, data_root=str(t / "data"), images=[
        {"file": "../work/scan.json", "angle_deg": 0.0}, {"file": "b.tif", "angle_deg": 90.0}]),
        "outside the manifest's folder (or its data_root)"),
    "no data_root: ../ refused": (lambda t: _manifest(t, images=[{"file": "../data/a.tif", "angle_deg": 0.0},
                                                                 {"file": "../data/b.tif", "angle_deg": 90.0}]),
                                  "outside the manifest's folder (or its data_root)"),
    "symlink loop": (lambda t: _loop(t), "cannot be resolved"),
    "TIFF folder with a broken link": (_broken_link_folder, "broken symlink"),
    "an image listed twice": (lambda t: _twice(t, lambda m: m["images"].append({"file": "a.tif", "angle_deg": 90.0})),
                              "is image 0 again"),
    "one view in two files": (lambda t: _twice(t, lambda m: m["images"].append({"file": "c.tif", "angle_deg": 180.0})),
                              "images 1 and 2 are the same view"),
    "a flat listed as a projection": (lambda t: _twice(t, lambda m: m.update(flat="b.tif")),
                                      "the flat image"),
    "HDF5 external link outside": (lambda t: _hdf5_escape(t, "external"), "outside its folder"),
    "HDF5 virtual dataset outside": (lambda t: _hdf5_escape(t, "virtual"), "outside its folder"),
}


def _files(tmp):
    return {os.path.relpath(os.path.join(r, f), tmp): os.lstat(os.path.join(r, f)).st_mtime_ns
            for r, ds, fs in os.walk(tmp) for f in fs}


@pytest.mark.parametrize("case", list(VENDOR_ROWS))
def test_vendor_contract(tmp_path, capsys, case):
    """Each hostile or mistaken scanner file: exit 2, one line naming the problem, no traceback, nothing written."""
    from conecal.cli import main

    setup, text = VENDOR_ROWS[case]
    argv = setup(tmp_path)
    before = _files(tmp_path)
    capsys.readouterr()
    code = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, (case, err)
    assert lines[0].startswith("conecal: ") and text in lines[0], (case, lines[0])
    assert _files(tmp_path) == before, case


def test_nxtomo_package_log_stays_off_stderr(tmp_path, capsys):
    """A file without a NeXus version: the nxtomo package logs "Unable to find nexus version"; conecal keeps that
    off stderr (a note in the manifest), and an error after it is still the one line."""
    import h5py

    from conecal.cli import main

    p = nxtomo_scan(tmp_path / "scan.nx")
    with h5py.File(p, "a") as f:
        f["entry0000"].attrs.pop("version", None)
    capsys.readouterr()
    assert main(["scan-from", str(p), "-o", str(tmp_path / "scan.json")]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "note: nxtomo: Unable to find nexus version" in out
    with h5py.File(p, "a") as f:
        del f["entry0000/instrument/source/distance"]
    assert main(["scan-from", str(p), "-o", str(tmp_path / "scan2.json")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "parallel-beam" in err


SKYSCAN = Path(__file__).parent / "data" / "skyscan"


def test_bruker_skyscan1278_log_as_written(tmp_path):
    """A real SkyScan1278 log (Latin-1, CRLF; tests/data/skyscan/NOTICE): 360 projections of 1 deg over a full
    turn (no repeat to leave out), a cropped detector noted, the distances and pitch as the log says."""
    shutil.copy(SKYSCAN / "Pup16_6mT_.log", tmp_path / "Pup16_6mT_.log")
    tifffile.imwrite(tmp_path / "image.tif", np.full((1944, 860), 40000, np.uint16))
    for k in range(360):
        os.symlink("image.tif", tmp_path / f"Pup16_6mT_{k:08d}.tif")
    m = scan_from(tmp_path / "Pup16_6mT_.log")
    assert m["detector"]["shape"] == [1944, 860] and m["detector"]["pixel_pitch_mm"] == pytest.approx([0.075, 0.075])
    assert len(m["images"]) == 360 and m["images"][0]["file"] == "Pup16_6mT_00000000.tif"
    assert m["images"][359]["angle_deg"] == pytest.approx(-359.0)  # CC: the object at -k step
    g = m["nominal"]
    assert g["sdd_mm"] == pytest.approx(286.0) and g["source_mm"] == pytest.approx([200.0, 0.0, 0.0])
    # the central ray on row Optical Axis (line) = 964; the reference row is the centre, 971.5
    assert g["principal_point_mm"][1] == pytest.approx((971.5 - 964) * 0.075)
    notes = " | ".join(m["vendor"]["notes"])
    assert "Partial Width = 56%, Image crop origin X = 338: a cropped detector" in notes
    assert "repeats the first view" not in notes and "Image Pixel Size" not in notes


def test_nxtomo_virtual_dataset_inside_the_folder_is_read(tmp_path):
    """As ESRF's NXtomo files do: the detector data a virtual dataset of frames stored in another file of the
    scan's folder: accepted, and the frames read through it."""
    import h5py

    p = nxtomo_scan(tmp_path / "scan.nx")
    frames = np.arange(7 * ROWS * COLS, dtype=np.uint16).reshape(7, ROWS, COLS) + 100
    with h5py.File(tmp_path / "frames_0000.h5", "w") as g:
        g["data"] = frames
    with h5py.File(p, "a") as f:
        grp = f["entry0000/instrument/detector"]
        del grp["data"]
        layout = h5py.VirtualLayout(shape=frames.shape, dtype=np.uint16)
        layout[:] = h5py.VirtualSource("frames_0000.h5", "data", shape=frames.shape)
        grp.create_virtual_dataset("data", layout)
    m = scan_from(p, phantom={"kind": "octahedron", "delta_mm": 20.0})
    (tmp_path / "scan.json").write_text(json.dumps(m))
    scan = load_scan(tmp_path / "scan.json")
    np.testing.assert_array_equal(read_image(scan.images[1].file, (ROWS, COLS)), frames[3])
