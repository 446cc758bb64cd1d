"""``conecal project``, ``export``, ``compare``, ``adjust`` and ``reconstruct``: using a geometry."""

from __future__ import annotations

from pathlib import Path
import stat
import warnings

import numpy as np

from conecal.cli.common import (MAX_VIEWS, add_detector_options, add_geometry_options, angles, detector_from_args,
                                finite_float, geometry_from_args, int_range, nonnegative_float, parse_floats,
                                refuse_overwrite, seed)
from conecal.cli.figures import check_figure_name, figure_writer
from conecal.errors import ConecalError
from conecal.io.formats import load_geometry
from conecal.io.jsonfile import read_json, to_json_text
from conecal.io.safe import OutputSet
from conecal.io.scan import load_scan_header
from conecal.measurements import simulate_markers
from conecal.model.detector import DetectorGrid
from conecal.model.phantoms import Octahedron
from conecal.model.section7 import section7_octahedron_pose
from conecal.calibration.pipeline import calibrate_best
from conecal.report.adjust import adjustment_plan, compare_geometries, format_adjustment
from conecal.toolkits.export import TARGETS, export, import_astra, import_rtk
from conecal.toolkits.nikon import export_nikon
from conecal.toolkits.reconstruct import reconstruction_check, save_slices

__all__ = ["register", "cmd_project", "cmd_export", "cmd_compare", "cmd_adjust", "cmd_reconstruct", "load_points",
           "load_any_geometry"]

#: The detector assumed when none is given.
DEFAULT_DETECTOR = ((1536, 1536), 0.1)
#: The most points ``project`` takes.
MAX_POINTS = 100_000


def load_points(args) -> np.ndarray:
    """The points of ``--points`` or ``--points-file``: rows of three finite numbers."""
    if args.points_file:
        pts = _read_points_file(args.points_file)
    elif args.points:
        pts = np.array([parse_floats(p, 3, "a point") for p in args.points.split(";") if p.strip()])
    else:
        raise ConecalError("give the points with --points x,y,z[;x,y,z...] or --points-file FILE.csv")
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0 or not np.all(np.isfinite(pts)):
        raise ConecalError("points must be rows of three finite numbers x, y, z in mm")
    if pts.shape[0] > MAX_POINTS:
        raise ConecalError(f"{pts.shape[0]} points given; at most {MAX_POINTS} are allowed")
    return pts


def _read_points_file(path) -> np.ndarray:
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ConecalError(f"{p} is not a regular file (a folder, a device or a pipe?); give a CSV text file of "
                               "points")
        if st.st_size > MAX_POINTS * 100:
            raise ConecalError(f"{p}: {st.st_size} bytes is more than {MAX_POINTS} points take; not read")
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConecalError(f"{p}: cannot read the points file ({exc.__class__.__name__}); give a CSV text file") from None
    rows = []
    for k, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            rows.append(parse_floats(line, 3, "a point"))
        except ConecalError as exc:
            raise ConecalError(f"{p} line {k}: {exc}; each line must be x,y,z in mm") from None
        if len(rows) > MAX_POINTS:
            raise ConecalError(f"{p}: more than {MAX_POINTS} points; at most {MAX_POINTS} are allowed")
    return np.array(rows, dtype=float).reshape(-1, 3)


def cmd_project(args) -> int:
    """Run ``conecal project``."""
    refuse_overwrite([args.output], [args.geometry, args.points_file])
    g = load_geometry(args.geometry)[0]
    pts = load_points(args)
    angles_deg = args.angles_deg
    if angles_deg.size * pts.shape[0] > 1_000_000:
        raise ConecalError(f"{angles_deg.size} angles x {pts.shape[0]} points is more than 1000000 projections; "
                           "give fewer")
    uv = g.project(pts, np.radians(angles_deg))
    rows = []
    print(f"{'angle_deg':>10s} {'point':>6s} {'x':>10s} {'y':>10s} {'z':>10s} {'u_mm':>12s} {'v_mm':>12s}")
    for k, a in enumerate(angles_deg):
        for i, p in enumerate(pts):
            print(f"{a:10.3f} {i:6d} {p[0]:10.4f} {p[1]:10.4f} {p[2]:10.4f} {uv[k, i, 0]:12.6f} {uv[k, i, 1]:12.6f}")
            rows.append({"angle_deg": float(a), "point": i, "xyz_mm": p.tolist(), "uv_mm": uv[k, i].tolist()})
    if args.output:
        text = to_json_text({"format": "conecal/projections@1", "projections": rows})
        with OutputSet() as outs:
            outs.add(args.output, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return 0


#: The largest file of ASTRA vectors read (bytes).
MAX_VECTOR_BYTES = 64 * 1024 * 1024


def read_astra_vectors(path) -> np.ndarray:
    """ASTRA ``cone_vec`` rows from a ``.npy`` file or a text file: an (n, 12) array of finite numbers.

    Raises
    ------
    ConecalError
        For a missing, empty, too large, unreadable or malformed file.
    """
    p = Path(path)
    if not p.is_file():
        raise ConecalError(f"{p}: no such file of ASTRA vectors")
    if p.stat().st_size > MAX_VECTOR_BYTES:
        raise ConecalError(f"{p}: larger than {MAX_VECTOR_BYTES} bytes; not read")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            V = np.load(p, allow_pickle=False) if p.suffix.lower() == ".npy" else np.loadtxt(p, ndmin=2)
    except Exception as exc:  # noqa: BLE001 - numpy's readers raise many kinds
        raise ConecalError(f"{p}: cannot read ASTRA vectors ({type(exc).__name__}); give a .npy array or a text file "
                           "of 12 numbers per line") from None
    if V.dtype.kind not in "uif" or V.ndim != 2 or V.shape[0] == 0 or V.shape[1] != 12:
        raise ConecalError(f"{p}: ASTRA cone_vec vectors are rows of 12 real numbers, got an array of shape {V.shape} "
                           f"and type {V.dtype}")
    V = V.astype(float)
    if not np.all(np.isfinite(V)):
        raise ConecalError(f"{p}: the ASTRA vectors hold NaN or infinite numbers")
    if V.shape[0] > MAX_VIEWS:
        raise ConecalError(f"{p}: {V.shape[0]} views; at most {MAX_VIEWS} are read")
    return V


def load_any_geometry(path, det):
    """A conecal geometry file, an RTK XML file or ASTRA vectors (.npy / .txt); returns (geometry, description)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".xml":
        if det is None:
            raise ConecalError(f"{p}: reading an RTK geometry needs the detector (--scan or --shape)")
        g, angles_deg, spread = import_rtk(p, det)
        return g, f"RTK XML, {len(angles_deg)} views, non-circularity {max(spread.values()):.2g}"
    if suffix in (".npy", ".txt"):
        if det is None:
            raise ConecalError(f"{p}: reading ASTRA vectors needs the detector (--scan or --shape)")
        g, angles_deg, spread = import_astra(read_astra_vectors(p), det)
        return g, f"ASTRA vectors, {len(angles_deg)} views"
    return load_geometry(p)[0], "conecal geometry"


def _export_vendor(args) -> int:
    """``conecal export --to nikon --template SCAN.xtekct``: the vendor's file with the calibrated values."""
    if not args.template:
        raise ConecalError("--to nikon needs the scan's own file: --template SCAN.xtekct")
    refuse_overwrite([args.output], [args.geometry, args.template, args.scan])
    gd = read_json(args.geometry, "geometry file")
    load_geometry(args.geometry)  # the same checks as every geometry reader
    ref = None
    if args.scan:
        ref = load_scan_header(args.scan)["detector"].reference_px
    rep = export_nikon(gd, args.template, args.output, reference_px=ref, add_missing_keys=args.add_missing_keys)
    print(f"wrote {rep['out']}: {', '.join(f'{k} = {v}' for k, v in rep['written'].items())}")
    for item in rep["not_held"]:
        print(f"not held: {item['parameter']} = {item['value']:.6g} ({item['key']}): costs {item['cost_px']:.3f} px at the "
              "detector edge")
    print(f"the file as written differs from the calibration by up to {rep['cost_px']:.3f} px at the detector edge")
    return 0


def cmd_export(args) -> int:
    """Run ``conecal export``."""
    if args.to == "nikon":
        return _export_vendor(args)
    g = load_geometry(args.geometry)[0]
    det = detector_from_args(args)
    if args.angles_deg is not None:
        angles_deg = args.angles_deg
    elif args.scan:
        angles_deg = np.array(load_scan_header(args.scan)["angles_deg"])
    else:
        raise ConecalError("give the stage angles with --angles-deg (e.g. 0:360:1) or --scan")
    files = export(g, det, angles_deg, args.to, args.output, inputs=[args.geometry, args.scan])
    for f in files:
        print(f"wrote {f}")
    return 0


def _default_detector(det, note: str) -> DetectorGrid:
    if det is not None:
        return det
    print(note)
    return DetectorGrid.centred(*DEFAULT_DETECTOR)


def cmd_compare(args) -> int:
    """Run ``conecal compare``."""
    det = detector_from_args(args, required=False)
    a, da = load_any_geometry(args.a, det)
    b, db = load_any_geometry(args.b, det)
    det = _default_detector(det, "(no detector given: effects in pixels are for a 1536 x 1536 detector of 0.1 mm pixels)")
    c = compare_geometries(a, b, det)
    print(f"A: {args.a} ({da})\nB: {args.b} ({db})")
    print(f"{'parameter':>10s} {'A':>12s} {'B':>12s} {'B - A':>12s} {'effect (px)':>12s}")
    for k, d in c["difference"].items():
        e = c["effect_of_each_px"].get(k)
        print(f"{k:>10s} {c['a'][k]:12.5f} {c['b'][k]:12.5f} {d:12.5f} {(f'{e:12.3f}' if e is not None else '')}")
    t = c["total"]
    print(f"together: points at the detector edge move by up to {t['max_px']:.3f} px (RMS {t['rms_px']:.3f} px) "
          "between A and B over a full turn")
    return 0


def cmd_adjust(args) -> int:
    """Run ``conecal adjust``."""
    g, obj = load_geometry(args.geometry)
    det = _default_detector(detector_from_args(args, required=False),
                            "(no detector given: a 1536 x 1536 detector of 0.1 mm pixels, reference point at its centre)")
    steps = adjustment_plan(g, det, args.tolerance_px, obj.get("std"))
    print(f"to align the scanner of {args.geometry} (ideal: beta = gamma = 0, source on the line through the axis "
          "perpendicular to the detector, that line through the detector centre):")
    print(format_adjustment(steps, args.tolerance_px))
    return 0


def cmd_reconstruct(args) -> int:
    """Run ``conecal reconstruct``."""
    if args.size < 8 or args.views < 8 or args.detector_pixels < 8:
        raise ConecalError("--size, --views and --detector-pixels must be at least 8")
    if args.output:
        check_figure_name(args.output)
    refuse_overwrite([args.output], [args.geometry])
    g = geometry_from_args(args)
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    m = simulate_markers(g, ph, ph.points_mm(c, A), np.arange(args.calibration_views) * 360.0 / args.calibration_views,
                         noise_mm=args.noise_mm, rng=args.seed)
    cal = calibrate_best(m, "refine")
    print(f"calibrated from {args.calibration_views} simulated octahedron views with {args.noise_mm:g} mm marker noise: "
          f"RMS residual {cal.rms_mm:.4f} mm")
    det = DetectorGrid.centred((args.detector_pixels, args.detector_pixels), args.detector_size_mm / args.detector_pixels)
    angles_deg = np.arange(args.views) * 360.0 / args.views
    print(f"reconstructing {args.size}^3 voxels from {args.views} projections of {args.detector_pixels}^2 pixels "
          "(RTK: analytic Shepp-Logan projector, CPU FDK) ...", flush=True)
    chk = reconstruction_check(g, det, angles_deg, size=args.size, calibrated=cal.geometry,
                               progress=lambda n: print(f"  FDK with the {n} geometry", flush=True))
    print(f"{'geometry':>12s} {'RMSE':>10s} {'vs perfect':>11s}")
    for k, v in chk.rmse.items():
        print(f"{k:>12s} {v:10.5f} {v / chk.rmse['perfect']:10.3f}x")
    print("times (s): " + ", ".join(f"{k} {v:.2f}" for k, v in chk.seconds.items()))
    if args.output:
        with OutputSet() as outs:
            outs.add(args.output, figure_writer(args.output, lambda f: save_slices(chk, f)))
        print(f"wrote {args.output}")
    return 0


def _add_project_export(sub) -> None:
    s = sub.add_parser("project", help="project 3D points through a geometry",
                       description="Print (u, v) in mm of object points (Oxyz at stage angle 0) at the given stage angles.")
    s.add_argument("geometry", help="conecal/geometry@1 file")
    s.add_argument("--points", help="points x,y,z in mm separated by ';', e.g. '0,0,0;10,0,5'")
    s.add_argument("--points-file", help="CSV file with one point x,y,z per line")
    s.add_argument("--angles-deg", type=angles(), default="0",
                   help="stage angles: comma list or start:stop:step (default 0)")
    s.add_argument("-o", "--output", help="also write the projections as JSON")
    s.set_defaults(func=cmd_project)

    s = sub.add_parser("export", help="write a geometry for RTK, ASTRA, TIGRE, CIL, the Nikon file or as projection matrices",
                       description="Export a conecal geometry for a reconstruction toolkit, for the projection images as "
                                   "stored (row 0 first; no flipping needed). See docs/interop.md.",
                       epilog="example: conecal export geometry.json --to rtk --scan scan.json -o geometry.xml")
    s.add_argument("geometry", help="conecal/geometry@1 file")
    s.add_argument("--to", required=True, choices=TARGETS + ("nikon",),
                   help="a toolkit, or nikon: a copy of the scan's .xtekct with the calibrated values (--template)")
    s.add_argument("--template", help="--to nikon: the scan's own .xtekct file, copied with the calibrated values")
    s.add_argument("--add-missing-keys", action="store_true",
                   help="--to nikon: append the geometry keys the template lacks (else reported as not held)")
    s.add_argument("-o", "--output", required=True, help="output file (its suffix is set per toolkit)")
    s.add_argument("--angles-deg", type=angles(), help="stage angles: comma list or start:stop:step (default: the scan's)")
    add_detector_options(s)
    s.set_defaults(func=cmd_export)


def _add_compare_adjust(sub) -> None:
    s = sub.add_parser("compare", help="compare two geometries (conecal JSON, RTK XML or ASTRA vectors)",
                       description="Print the parameter differences of two geometries and what they mean in pixels at "
                                   "the detector edge.")
    s.add_argument("a")
    s.add_argument("b")
    add_detector_options(s)
    s.set_defaults(func=cmd_compare)

    s = sub.add_parser("adjust", help="what to move on the scanner to reach the ideal alignment",
                       description="Turn a calibrated geometry into adjustment steps for a technician, with the effect of "
                                   "each residual misalignment in detector pixels.")
    s.add_argument("geometry")
    s.add_argument("--tolerance-px", type=nonnegative_float("--tolerance-px"), default=0.25,
                   help="misalignments whose effect at the detector edge is below this are left (default 0.25 px)")
    add_detector_options(s)
    s.set_defaults(func=cmd_adjust)


def _add_reconstruct(sub) -> None:
    s = sub.add_parser("reconstruct", help="show what calibration does to an FDK reconstruction (paper's figs. 2-3)",
                       description="Simulate Shepp-Logan projections through the misaligned scanner (RTK), calibrate the "
                                   "scanner from simulated marker views, and reconstruct with FDK using the perfect, the "
                                   "nominal and the calibrated geometry; print the RMSE of each and save central slices.")
    add_geometry_options(s)
    s.add_argument("--size", type=int_range("--size", 8, 512), default=64, help="volume size in voxels per side (default 64)")
    s.add_argument("--views", type=int_range("--views", 8, MAX_VIEWS), default=180, help="projections over a full turn (default 180)")
    s.add_argument("--detector-pixels", type=int_range("--detector-pixels", 8, 8192), default=96, help="detector pixels per side (default 96)")
    s.add_argument("--detector-size-mm", type=finite_float("--detector-size-mm"), default=153.6, help="detector side length (default 153.6)")
    s.add_argument("--calibration-views", type=int_range("--calibration-views", 2, MAX_VIEWS), default=36, help="octahedron views for the calibration")
    s.add_argument("--noise-mm", type=finite_float("--noise-mm"), default=0.01, help="marker noise of the calibration (default 0.01)")
    s.add_argument("--seed", type=seed, default=1)
    s.add_argument("-o", "--output", default="reconstruction.png", help="PNG of the central slices")
    s.set_defaults(func=cmd_reconstruct)


def register(sub) -> None:
    """Add ``project``, ``export``, ``compare``, ``adjust`` and ``reconstruct`` to the subparsers."""
    _add_project_export(sub)
    _add_compare_adjust(sub)
    _add_reconstruct(sub)
