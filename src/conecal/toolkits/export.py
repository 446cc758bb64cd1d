"""Hand a geometry to the reconstruction toolkits: RTK, ASTRA, TIGRE, CIL, plain matrices.

Every export is for the projection images as stored: row 0 first, the column index along the
toolkit's detector u (horizontal) axis and the row index along its v (vertical) axis, so that
the TIFF stack goes to the toolkit unflipped. The per-view poses come from
:meth:`conecal.model.geometry.ScannerGeometry.pose` (object frame = Oxyz at stage angle 0).

Frames of the toolkits (see docs/interop.md):

* ASTRA (``cone_vec``), CIL (``create_Cone3D_Flex``), TIGRE and the matrices use conecal's
  object frame: x, y, z with z the rotation axis.
* RTK's fixed frame has its rotation axis along y; conecal maps (x, y, z) -> RTK (X, Y, Z) =
  (y, z, x), a proper rotation, so that the source at stage angle 0 lies on +Z.
"""

from __future__ import annotations

import math
from pathlib import Path

from defusedxml import DefusedXmlException
import defusedxml.ElementTree as defused_et
import numpy as np

from conecal.toolkits._itk import load_itk_rtk
from conecal.model.detector import DetectorGrid
from conecal.errors import ConecalError
from conecal.io.jsonfile import to_json_text
from conecal.io.safe import OutputSet, check_outputs
from conecal.io.text import read_number
from conecal.model.geometry import ScannerGeometry, ViewPose
from conecal.model.parameters import OMEGA_NAMES

__all__ = ["TARGETS", "R_conecal2rtk", "pixel_matrices", "pose_from_pixel_matrix", "astra_vectors", "cil_vectors",
           "tigre_parameters", "rtk_geometry", "export", "read_rtk_xml", "geometry_from_poses_fixed_axis",
           "import_rtk", "import_astra", "rtk_matrix", "rtk_xml_matrices", "check_rtk_xml"]

TARGETS = ("rtk", "astra", "tigre", "cil", "matrices")

#: conecal object frame (x, y, z) -> RTK fixed frame (X, Y, Z) = (y, z, x): RTK's axis is Y.
R_conecal2rtk = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def _poses(g: ScannerGeometry, angles_deg) -> list[ViewPose]:
    return [g.pose(math.radians(a)) for a in np.atleast_1d(np.asarray(angles_deg, dtype=float))]


def _K_px(det: DetectorGrid) -> np.ndarray:
    """(u, v, 1) in mm -> (column, row, 1) in pixels."""
    r_ref, c_ref = det.reference_px
    return np.array([[1 / det.pitch_col, 0.0, c_ref], [0.0, -1 / det.pitch_row, r_ref], [0.0, 0.0, 1.0]])


def pixel_matrices(g: ScannerGeometry, det: DetectorGrid, angles_deg) -> np.ndarray:
    """Per-view 3x4 matrices: homogeneous object points (mm) -> homogeneous (column, row) pixels.

    Shape (n_views, 3, 4); the third coordinate is the depth along the viewing direction.
    """
    K = _K_px(det)
    return np.stack([K @ p.projection_matrix() for p in _poses(g, angles_deg)])


def pose_from_pixel_matrix(P, det: DetectorGrid) -> ViewPose:
    """Decompose a (column, row) pixel projection matrix back to the source and detector pose."""
    return ViewPose.from_projection_matrix(np.linalg.inv(_K_px(det)) @ np.asarray(P, dtype=float))


def astra_vectors(g: ScannerGeometry, det: DetectorGrid, angles_deg) -> np.ndarray:
    """ASTRA ``cone_vec`` rows: (src, d, u, v), 12 numbers per view.

    d is the centre of the detector, u the vector from pixel (0, 0) to (0, 1) (along a row,
    ASTRA's detector column direction) and v from (0, 0) to (1, 0) (down the image), so that
    ASTRA's projection data ``(det_row, angle, det_col)`` is the TIFF stack as stored.
    """
    rows = []
    cr, cc = det.center_px
    for p in _poses(g, angles_deg):
        rows.append(np.concatenate([p.source_mm, det.pixel_position(p, cr, cc), det.column_step(p), det.row_step(p)]))
    return np.array(rows)


def cil_vectors(g: ScannerGeometry, det: DetectorGrid, angles_deg) -> dict:
    """Source, detector centre and direction sets for CIL's ``AcquisitionGeometry.create_Cone3D_Flex``.

    Use with ``.set_panel(num_pixels=[n_cols, n_rows], pixel_size=[pitch_col, pitch_row],
    origin='top-left')``: detector_direction_x is u (along the rows), detector_direction_y is
    v (up), and the vertical index counts downwards from the top, as the images are stored.
    """
    cr, cc = det.center_px
    ps = _poses(g, angles_deg)
    return {
        "source_position_set": np.array([p.source_mm for p in ps]),
        "detector_position_set": np.array([det.pixel_position(p, cr, cc) for p in ps]),
        "detector_direction_x_set": np.array([p.u_axis for p in ps]),
        "detector_direction_y_set": np.array([p.v_axis for p in ps]),
        "panel": {"num_pixels": [det.shape[1], det.shape[0]], "pixel_size": [det.pitch_col, det.pitch_row],
                  "origin": "top-left"},
    }


def tigre_parameters(g: ScannerGeometry, det: DetectorGrid, angles_deg) -> dict:
    """TIGRE's geometry: DSD, DSO, nDetector, dDetector, offOrigin, offDetector, rotDetector, angles.

    TIGRE puts the source at (DSO, 0, 0) rotated by each angle about z, the detector centre at
    (DSO - DSD, offDetector[1], offDetector[0]) before that rotation, its u axis along +y and v
    along +z (row 0 at the top), tilted by rotDetector = (roll, pitch, yaw) as
    Rz(roll) Ry(pitch) Rx(yaw). The object frame is conecal's (the axis through the origin,
    offOrigin = 0); the stage angle theta becomes TIGRE's angle phi0 - theta, phi0 the source's
    azimuth in Oxyz.
    """
    from scipy.spatial.transform import Rotation

    F = g.source
    DSO = float(np.hypot(F[0], F[1]))
    phi0 = math.atan2(F[1], F[0])
    p0 = g.pose(0.0)
    Rm = np.array([[math.cos(-phi0), -math.sin(-phi0), 0], [math.sin(-phi0), math.cos(-phi0), 0], [0, 0, 1]])
    cr, cc = det.center_px
    C = Rm @ det.pixel_position(p0, cr, cc)
    Rdet = np.stack([Rm @ p0.normal, Rm @ p0.u_axis, Rm @ p0.v_axis], 1)  # columns: x, y, z of the tilted detector
    roll, pitch, yaw = Rotation.from_matrix(Rdet).as_euler("ZYX")
    angles = phi0 - np.radians(np.atleast_1d(np.asarray(angles_deg, dtype=float)))
    return {
        "DSD": DSO - C[0], "DSO": DSO,
        "nDetector": [det.shape[0], det.shape[1]], "dDetector": [det.pitch_row, det.pitch_col],
        "sDetector": [det.shape[0] * det.pitch_row, det.shape[1] * det.pitch_col],
        "offOrigin": [0.0, 0.0, 0.0], "offDetector": [float(C[2]), float(C[1])],
        "rotDetector": [float(roll), float(pitch), float(yaw)], "COR": 0.0,
        "angles": angles.tolist(), "mode": "cone",
        "_order": "nDetector, dDetector, sDetector and offDetector are [V, U] (rows, columns); angles and rotDetector in "
                  "radians; lengths in mm",
    }


def rtk_geometry(g: ScannerGeometry, det: DetectorGrid, angles_deg):
    """An ``rtk.ThreeDCircularProjectionGeometry`` for the projections as stored.

    The projections' physical coordinates are x = (c - (n_cols - 1) / 2) * pitch_col,
    y = (r - (n_rows - 1) / 2) * pitch_row: origin at the centre, identity direction (RTK's
    default when reading a TIFF stack with the spacing set and the origin centred). Because the
    row index runs down the image, RTK describes the detector with negative source distances.
    """
    itk, rtk = load_itk_rtk()
    geo = rtk.ThreeDCircularProjectionGeometry.New()
    T = R_conecal2rtk
    cr, cc = det.center_px
    for p in _poses(g, angles_deg):
        src = T @ p.source_mm
        d0 = T @ det.pixel_position(p, cr, cc)
        rv = T @ p.u_axis
        cv = T @ (-p.v_axis)
        ok = geo.AddProjection(itk.Point[itk.D, 3](src.tolist()), itk.Point[itk.D, 3](d0.tolist()),
                               itk.Vector[itk.D, 3](rv.tolist()), itk.Vector[itk.D, 3](cv.tolist()))
        if not ok:
            raise ConecalError("RTK refused a projection of this geometry")
    return geo


def rtk_projection_frame(det: DetectorGrid) -> dict:
    """Origin and spacing of the projection images that go with :func:`rtk_geometry`."""
    cr, cc = det.center_px
    return {"origin": [-cc * det.pitch_col, -cr * det.pitch_row, 0.0], "spacing": [det.pitch_col, det.pitch_row, 1.0],
            "direction": "identity", "size": [det.shape[1], det.shape[0]]}


def export(g: ScannerGeometry, det: DetectorGrid, angles_deg, target: str, out, *, inputs=()) -> list[Path]:
    """Write the geometry for a toolkit. Returns the files written.

    Parameters
    ----------
    g : ScannerGeometry
    det : DetectorGrid
    angles_deg : array_like
        The stage angles of the projections.
    target : {"rtk", "astra", "tigre", "cil", "matrices"}
    out : str or Path
        A file name whose suffix is replaced per file (``.xml`` for RTK, ``.npy`` and ``.txt``
        for ASTRA vectors, ``.json`` for TIGRE and CIL, ``.npy`` for matrices); a JSON sidecar
        ``<out>.conecal.json`` records the detector, the angles and the conventions.
    inputs : sequence of path, optional
        Files the outputs must not overwrite (the geometry file, the scan manifest).

    Returns
    -------
    list of Path

    Raises
    ------
    ConecalError
        For an unknown target, no angles, an output over an input or over another output, or an
        output that cannot be written; then no file is written at all.
    """
    if target not in TARGETS:
        raise ConecalError(f"unknown export target {target!r}; choose one of {', '.join(TARGETS)}")
    angles = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    if angles.size == 0:
        raise ConecalError("no stage angles to export; give --angles-deg or a scan")
    out = Path(out)
    base = out.with_suffix("") if out.suffix else out
    files, side = _export_content(g, det, angles, target, base)
    sidecar = base.with_name(base.name + ".conecal.json")
    files.append((sidecar, _json_writer(side)))
    check_outputs([p for p, _ in files], inputs)
    with OutputSet() as outs:
        for path, writer in files:
            outs.add(path, writer)
    return [p for p, _ in files]


def _json_writer(obj: dict):
    text = to_json_text(obj)
    return lambda tmp: Path(tmp).write_text(text, encoding="utf-8")


def _export_content(g, det, angles, target, base) -> tuple[list, dict]:
    """[(path, writer)] of the toolkit's files, and the sidecar's content."""
    side = {"format": "conecal/export@1", "target": target, "detector": det.to_spec(), "angles_deg": angles.tolist(),
            "frame": "conecal object frame (Oxyz at stage angle 0, z = rotation axis)"}
    if target == "matrices":
        side["maps"] = "homogeneous object points (mm) -> homogeneous (column, row) pixels of the stored images"
        return [(base.with_suffix(".npy"), _npy_writer(pixel_matrices(g, det, angles)))], side
    if target == "astra":
        V = astra_vectors(g, det, angles)
        side["astra"] = {"geometry": "cone_vec", "det_row_count": det.shape[0], "det_col_count": det.shape[1],
                         "projection_data_order": "(det_row, angle, det_col)",
                         "columns": "srcX srcY srcZ dX dY dZ uX uY uZ vX vY vZ"}
        return [(base.with_suffix(".npy"), _npy_writer(V)), (base.with_suffix(".txt"), _txt_writer(V))], side
    if target == "tigre":
        return [(base.with_suffix(".json"), _json_writer({"format": "conecal/tigre@1",
                                                          **tigre_parameters(g, det, angles)}))], side
    if target == "cil":
        cv = cil_vectors(g, det, angles)
        obj = {"format": "conecal/cil@1", **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in cv.items()}}
        return [(base.with_suffix(".json"), _json_writer(obj))], side
    _, rtk = load_itk_rtk()
    geo = rtk_geometry(g, det, angles)

    def write_xml(tmp):
        w = rtk.ThreeDCircularProjectionGeometryXMLFileWriter.New()
        w.SetFilename(str(tmp))
        w.SetObject(geo)
        w.WriteFile()

    side["rtk"] = {"projections": rtk_projection_frame(det),
                   "frame": "RTK (X, Y, Z) = conecal (y, z, x); rotation axis along Y"}
    return [(base.with_suffix(".xml"), write_xml)], side


def _npy_writer(arr: np.ndarray):
    if not np.all(np.isfinite(arr)):
        raise ConecalError("refusing to write non-finite numbers")

    def write(tmp):
        with open(tmp, "wb") as f:
            np.save(f, arr)

    return write


def _txt_writer(arr: np.ndarray):
    if not np.all(np.isfinite(arr)):
        raise ConecalError("refusing to write non-finite numbers")
    return lambda tmp: np.savetxt(tmp, arr, fmt="%.12g")


# -- import -----------------------------------------------------------------------------------
#: The largest RTK XML file read (bytes): about 100000 projections.
MAX_XML_BYTES = 256 * 1024 * 1024


def check_rtk_xml(path):
    """Parse an XML file safely: no entity declarations (billion laughs), no external references.

    Returns
    -------
    xml.etree.ElementTree.Element
        The root element, ``<RTKThreeDCircularGeometry>``.

    Raises
    ------
    ConecalError
        For a file that is too large, not well-formed, declares a DTD or entities, or whose root
        is not an RTK geometry.
    """
    p = Path(path)
    size = p.stat().st_size
    if size > MAX_XML_BYTES:
        raise ConecalError(f"{p}: {size} bytes is larger than an RTK geometry of {MAX_XML_BYTES} bytes; not read")
    try:
        root = defused_et.parse(p, forbid_dtd=False, forbid_entities=True, forbid_external=True).getroot()
    except DefusedXmlException:
        raise ConecalError(f"{p}: the XML declares entities or external references; an RTK geometry has none (refused for "
                           "safety)") from None
    except (defused_et.ParseError, UnicodeDecodeError, ValueError) as exc:
        raise ConecalError(f"{p}: not well-formed XML ({type(exc).__name__}); give an RTK geometry file") from None
    if root.tag != "RTKThreeDCircularGeometry":
        raise ConecalError(f"{p}: the XML's root is <{root.tag[:40]}>, not <RTKThreeDCircularGeometry>; "
                           "give an RTK geometry file")
    return root


def read_rtk_xml(path):
    """Read an RTK geometry XML file with itk-rtk (an ``rtk.ThreeDCircularProjectionGeometry``)."""
    _, rtk = load_itk_rtk()

    p = Path(path)
    if not p.is_file():
        raise ConecalError(f"{p}: no such RTK geometry file")
    check_rtk_xml(p)
    r = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
    r.SetFilename(str(p))
    try:
        r.GenerateOutputInformation()
    except RuntimeError as exc:
        raise ConecalError(f"{p}: not a readable RTK geometry ({str(exc).splitlines()[-1][:120]})") from None
    return r.GetOutputObject()


#: The per-projection parameters of an RTK geometry file (lower case; RTK compares names without
#: case). A value given at the top level, or in an earlier projection, holds until it is given again.
_RTK_PARAMETERS = {"gantryangle": "gantry", "angle": "gantry", "outofplaneangle": "out_of_plane",
                   "inplaneangle": "in_plane", "sourcetoisocenterdistance": "sid", "sourcetodetectordistance": "sdd",
                   "sourceoffsetx": "source_x", "sourceoffsety": "source_y", "projectionoffsetx": "projection_x",
                   "projectionoffsety": "projection_y"}
#: RTK's tolerance between a file's <Matrix> and the one its parameters give.
_RTK_MATRIX_TOL = 0.001


def _rtk_number(elem, src) -> float:
    text = (elem.text or "").strip()
    try:
        return read_number(text, elem.tag)
    except ConecalError:
        raise ConecalError(f"{src}: <{elem.tag}> holds {text[:40]!r}, not a finite number; fix the RTK geometry file") from None


def rtk_matrix(*, sid, sdd, gantry, out_of_plane=0.0, in_plane=0.0, source_x=0.0, source_y=0.0, projection_x=0.0,
               projection_y=0.0) -> np.ndarray:
    """The 3x4 projection matrix RTK makes of one projection's parameters (angles in degrees, lengths in mm).

    As ``rtk::ThreeDCircularProjectionGeometry::AddProjection``: the detector offset, the
    magnification by the source to detector distance, the source offset and the rotation
    ``Rz(-in_plane) Rx(-out_of_plane) Ry(-gantry)``, in RTK's fixed frame (axis along Y).
    """
    def rot(axis, a):
        c, s = math.cos(a), math.sin(a)
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        R = np.eye(3)
        R[i, i] = R[j, j] = c
        R[i, j], R[j, i] = -s, s
        return R

    R = np.eye(4)
    R[:3, :3] = rot(2, -math.radians(in_plane)) @ rot(0, -math.radians(out_of_plane)) @ rot(1, -math.radians(gantry))
    source = np.eye(4)
    source[:2, 3] = -source_x, -source_y
    magnify = np.array([[-sdd, 0.0, 0.0, 0.0], [0.0, -sdd, 0.0, 0.0], [0.0, 0.0, 1.0, -sid]])
    shift = np.array([[1.0, 0.0, source_x - projection_x], [0.0, 1.0, source_y - projection_y], [0.0, 0.0, 1.0]])
    return shift @ magnify @ source @ R


def rtk_xml_matrices(path) -> np.ndarray:
    """The projection matrices of an RTK geometry XML file, as RTK computes them, without loading itk.

    Reads the file as ``rtk::ThreeDCircularProjectionGeometryXMLFileReader`` does: version 2 or
    3; values and the ``<Matrix>`` carried over from the top level and earlier projections (the
    matrix starts as zeros); each projection's parameters must give its matrix within RTK's
    0.001. It refuses what conecal cannot model: a parallel-beam projection and a cylindrical
    detector.

    Returns
    -------
    ndarray of shape (n_projections, 3, 4)
        RTK fixed-frame points (mm) -> homogeneous detector coordinates (mm).

    Raises
    ------
    ConecalError
        One line naming the file, the element and the fix.
    """
    p = Path(path)
    if not p.is_file():
        raise ConecalError(f"{p}: no such RTK geometry file")
    root = check_rtk_xml(p)
    if root.get("version") not in ("2", "3"):
        raise ConecalError(f"{p}: RTK geometry version {root.get('version')!r}; RTK and conecal read versions 2 and 3 "
                           "(write the file again with a current RTK)")
    values = dict.fromkeys(_RTK_PARAMETERS.values(), 0.0)
    given = [np.zeros((3, 4)), False]  # the last <Matrix>, and whether the current projection has its own
    matrices = []

    def visit(elem):
        for child in elem:
            visit(child)
        tag = elem.tag.lower()
        if tag in _RTK_PARAMETERS:
            values[_RTK_PARAMETERS[tag]] = _rtk_number(elem, p)
        elif tag == "radiuscylindricaldetector" and _rtk_number(elem, p) != 0:
            raise ConecalError(f"{p}: a cylindrical detector (RadiusCylindricalDetector); conecal models flat detectors")
        elif tag == "matrix":
            given[:] = _rtk_given_matrix(elem, p), True
        elif tag == "projection":
            matrices.append(_rtk_projection(values, given, p, len(matrices)))
            given[1] = False

    visit(root)
    return np.array(matrices).reshape(-1, 3, 4)


def _rtk_given_matrix(elem, src) -> np.ndarray:
    try:
        m = np.array([float(x) for x in (elem.text or "").split()])
    except ValueError:
        m = np.zeros(0)
    if m.size != 12 or not np.all(np.isfinite(m)):
        raise ConecalError(f"{src}: a <Matrix> that is not 12 finite numbers; fix the RTK geometry file")
    return m.reshape(3, 4)


def _rtk_projection(values: dict, given: list, src, k: int) -> np.ndarray:
    if values["sdd"] == 0:
        raise ConecalError(f"{src}: projection {k} is parallel-beam (SourceToDetectorDistance 0); conecal models cone "
                           "beams")
    M = rtk_matrix(**values)
    off = float(np.max(np.abs(given[0] - M)))
    if off > _RTK_MATRIX_TOL:
        which = "its <Matrix>" if given[1] else "the last <Matrix> given (it has none of its own)"
        raise ConecalError(f"{src}: projection {k}: its parameters and {which} disagree by {off:.3g}; RTK refuses "
                           "this file too: write it again with RTK or conecal export")
    return M


def geometry_from_poses_fixed_axis(poses: list[ViewPose]) -> tuple[ScannerGeometry, np.ndarray, dict]:
    """A circular geometry from per-view poses in a frame whose rotation axis is z.

    Each pose is turned about z into the paper's frame (x perpendicular to l); the turn is the
    view's stage angle. Returns the mean geometry, the stage angles (deg, the first one 0) and
    the spread of each parameter over the views (a measure of how circular the scan is).
    """
    gs, angles, heights = [], [], []
    for p in poses:
        gk, frame = ScannerGeometry.from_pose(p)
        gs.append(gk)
        R = frame.R_user2paper
        angles.append(math.degrees(math.atan2(R[1, 0], R[0, 0])))  # R = Rz(theta)
        heights.append(-frame.t_mm[2])  # the source's height in the given frame
    om = np.array([g.omega for g in gs])
    a = np.unwrap(np.radians(angles))
    a = np.degrees(a - a[0])
    mean = ScannerGeometry.from_omega_vector(om.mean(0))
    spread = {n: float(np.ptp(om[:, i])) for i, n in enumerate(OMEGA_NAMES)}
    spread["source_height_mm"] = float(np.ptp(heights))
    return mean, a, spread


def import_rtk(path, det: DetectorGrid):
    """Read an RTK XML geometry into conecal's model (for the projections' frame of :func:`rtk_projection_frame`).

    The file is read by :func:`rtk_xml_matrices`, without itk: loading itk-rtk takes longer
    than the whole comparison.
    """
    matrices = rtk_xml_matrices(path)
    if len(matrices) == 0:
        raise ConecalError(f"{path}: the RTK geometry has no projections")
    cr, cc = det.center_px
    # RTK physical (x, y) -> pixel (col, row) with the centred origin
    K = np.array([[1 / det.pitch_col, 0, cc], [0, 1 / det.pitch_row, cr], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R_conecal2rtk
    poses = []
    for M in matrices:
        P_px = K @ M @ T  # conecal object point -> pixel
        poses.append(pose_from_pixel_matrix(P_px, det))
    return geometry_from_poses_fixed_axis(poses)


def import_astra(vectors, det: DetectorGrid):
    """Read ASTRA ``cone_vec`` rows (array of shape (n, 12) or a .npy/.txt file) into conecal's model."""
    V = vectors
    if isinstance(vectors, (str, Path)):
        p = Path(vectors)
        if not p.is_file():
            raise ConecalError(f"{p}: no such file of ASTRA vectors")
        V = np.load(p) if p.suffix == ".npy" else np.loadtxt(p, ndmin=2)
    V = np.atleast_2d(np.asarray(V, dtype=float))
    if V.shape[1] != 12:
        raise ConecalError(f"ASTRA cone_vec rows have 12 numbers, got {V.shape[1]}")
    cr, cc = det.center_px
    poses = []
    for row in V:
        src, d, u, v = row[:3], row[3:6], row[6:9], row[9:12]
        u_axis = u / np.linalg.norm(u)
        v_axis = -v / np.linalg.norm(v)
        r_ref, c_ref = det.reference_px
        R = d + (c_ref - cc) * u + (r_ref - cr) * v
        poses.append(ViewPose(source_mm=src, detector_origin_mm=R, u_axis=u_axis, v_axis=v_axis))
    return geometry_from_poses_fixed_axis(poses)
