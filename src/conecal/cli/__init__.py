"""The ``conecal`` command line: a thin layer over the library.

Run ``conecal --help`` or ``conecal COMMAND --help``. Every error caused by the input prints
one line ``conecal: error: ...`` and exits with status 2; nothing is written half.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from conecal import __version__
from conecal.errors import ConecalError

EPILOG = """\
typical session:
  conecal demo                                   # the paper's section 7, simulated end to end
  conecal detect SCAN -o meas.json               # markers from a folder of TIFFs + scan.json
  conecal calibrate meas.json -o geometry.json   # analytic start, least-squares refinement, std
  conecal export geometry.json --to rtk --scan SCAN -o geometry.xml
  conecal adjust geometry.json --scan SCAN       # what to move on the scanner

without a scanner at hand:
  conecal simulate-scan -o scan --truth truth.json
  conecal simulate-markers -o meas.json --angles-deg 0:360:10 --noise-mm 0.01 --seed 1

conventions (docs/conventions.md): z is the rotation axis, the stage angle is an active
right-handed rotation of the object about +z; (u, v) in mm with origin at the detector
reference point, u along the rows and v along the columns, u right and v up seen from the source.
"""


def _floats(text: str, n: int | None = None, what: str = "value") -> list[float]:
    try:
        vals = [float(x) for x in text.replace(";", ",").split(",") if x.strip()]
    except ValueError:
        raise ConecalError(f"cannot read {what} {text!r}: give comma-separated numbers") from None
    if n is not None and len(vals) != n:
        raise ConecalError(f"{what} needs {n} comma-separated numbers, got {text!r}")
    if not all(math.isfinite(v) for v in vals):
        raise ConecalError(f"{what} must be finite numbers, got {text!r}")
    return vals


def parse_angles(text: str) -> np.ndarray:
    """Angles in degrees: a comma list ``0,90,180`` or ``start:stop:step`` (stop excluded)."""
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise ConecalError(f"cannot read angles {text!r}: use start:stop:step, e.g. 0:360:10")
        a, b, s = _floats(",".join(parts), 3, "angles")
        if s == 0 or (b - a) / s <= 0:
            raise ConecalError(f"angles {text!r} give no views: the step must go from start towards stop")
        return np.arange(a, b - 1e-9 * s, s)
    vals = np.array(_floats(text, None, "angles"))
    if vals.size == 0:
        raise ConecalError("no angles given")
    return vals


def _add_geometry_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scanner geometry (default: the paper's section 7 setup)")
    g.add_argument("--geometry", metavar="FILE", help="a conecal/geometry@1 file; overrides the options below")
    g.add_argument("--beta-deg", type=float, default=-5.0, help="detector tilt about y (default -5)")
    g.add_argument("--gamma-deg", type=float, default=4.0, help="detector rotation about its normal (default 4)")
    g.add_argument("--source-mm", default="101,1", metavar="FX,FY", help="source (Fx, Fy), Fz = 0 (default 101,1)")
    g.add_argument("--detector-ref-mm", default="-50,0,0", metavar="RX,RY,RZ",
                   help="detector reference point in Oxyz (default -50,0,0)")


def _add_placement_options(p, group=None) -> None:
    g = group or p
    g.add_argument("--delta-mm", type=float, default=40.0, help="octahedron: half the distance between opposite vertices")
    g.add_argument("--center-mm", default="1,-2,3", metavar="X,Y,Z", help="octahedron centre at stage angle 0")
    g.add_argument("--orientation-deg", default="30,20", metavar="A1,A2",
                   help="octahedron orientation: rotation about h by A1, then about t by A2 (section 7)")


def _geometry_from_args(args):
    from conecal.io.formats import load_geometry
    from conecal.model.geometry import ScannerGeometry

    if args.geometry:
        return load_geometry(args.geometry)[0]
    return ScannerGeometry.from_deg(beta_deg=args.beta_deg, gamma_deg=args.gamma_deg,
                                    source_mm=_floats(args.source_mm, 2, "--source-mm"),
                                    detector_ref_mm=_floats(args.detector_ref_mm, 3, "--detector-ref-mm"))


# -- commands -------------------------------------------------------------------------------------
def cmd_simulate_markers(args) -> int:
    from conecal.io.formats import save_measurements, save_geometry
    from conecal.model.phantoms import Octahedron, PointPhantom, rotation_h_then_t
    from conecal.measurements import simulate_markers

    g = _geometry_from_args(args)
    angles = parse_angles(args.angles_deg) if args.angles_deg else None
    if args.phantom == "octahedron":
        if args.delta_mm <= 0:
            raise ConecalError("--delta-mm must be positive")
        ph = Octahedron(args.delta_mm)
        a1, a2 = _floats(args.orientation_deg, 2, "--orientation-deg")
        A = rotation_h_then_t(math.radians(a1), math.radians(a2))
        center = _floats(args.center_mm, 3, "--center-mm")
        pts = ph.points_mm(center, A)
        angles = np.array([0.0, 180.0]) if angles is None else angles
        truth_extra = {"phantom_center_mm": center, "phantom_orientation": A.tolist()}
    else:
        if args.radius_mm <= 0:
            raise ConecalError("--radius-mm must be positive")
        ph = PointPhantom(args.radius_mm)
        pts = ph.points_mm(args.z_mm, math.radians(args.angle0_deg))
        angles = np.array([0.0, 90.0, 180.0, 270.0]) if angles is None else angles
        truth_extra = {"phantom_center_mm": [0.0, 0.0, args.z_mm], "point_mm": pts["p"].tolist()}
    shifts = None
    e = None
    if args.shifts_mm:
        shifts = np.array(_floats(args.shifts_mm, None, "--shifts-mm"))
        if shifts.size != angles.size:
            raise ConecalError(f"--shifts-mm has {shifts.size} values for {angles.size} angles; give one per view")
        e = np.array(_floats(args.shift_direction, 3, "--shift-direction"))
        if np.linalg.norm(e) == 0:
            raise ConecalError("--shift-direction must not be zero")
        e = e / np.linalg.norm(e)
        truth_extra["shift_direction"] = e.tolist()
    if args.noise_mm < 0:
        raise ConecalError("--noise-mm must not be negative")
    m = simulate_markers(g, ph, pts, angles, shifts_mm=shifts, shift_direction=e, noise_mm=args.noise_mm, rng=args.seed)
    save_measurements(args.output, m)
    print(f"wrote {args.output}: {len(m.views)} views of the {ph.kind} phantom, noise {args.noise_mm:g} mm")
    if args.truth:
        save_geometry(args.truth, g, {"method": "truth (simulation)", **truth_extra})
        print(f"wrote {args.truth}: the true geometry")
    return 0


def _print_summary(r, out=None) -> None:
    out = out or sys.stdout
    print(f"method: {r.method}", file=out)
    std = getattr(r, "std", None)

    def pm(key, i=None):
        if not std:
            return ""
        v = std[key] if i is None else std[key][i]
        return f" +/- {v:.4f}"

    if r.geometry is not None:
        g = r.geometry
        F, R = g.source, g.detector_ref
        print(f"  beta  = {g.beta_deg:10.5f}{pm('beta_deg')} deg", file=out)
        print(f"  gamma = {g.gamma_deg:10.5f}{pm('gamma_deg')} deg", file=out)
        print(f"  D     = {g.D_mm:10.4f}{pm('sdd_mm')} mm", file=out)
        print(f"  Pu    = {g.Pu_mm:10.4f}{pm('principal_point_mm', 0)} mm   Pv = {g.Pv_mm:10.4f}{pm('principal_point_mm', 1)} mm",
              file=out)
        print(f"  F     = ({F[0]:.4f}{pm('source_mm', 0)}, {F[1]:.4f}{pm('source_mm', 1)}, 0) mm", file=out)
        print(f"  R     = ({R[0]:.4f}{pm('detector_ref_mm', 0)}, {R[1]:.4f}{pm('detector_ref_mm', 1)}, "
              f"{R[2]:.4f}{pm('detector_ref_mm', 2)}) mm", file=out)
        c = r.phantom_center_mm
        print(f"  phantom centre p0 = ({c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}) mm", file=out)
        if r.shift_direction is not None:
            e = r.shift_direction
            print(f"  shift direction e = ({e[0]:.5f}, {e[1]:.5f}, {e[2]:.5f})", file=out)
    else:
        for k, p in enumerate(r.poses):
            print(f"  view {k}: D = {p.D_mm:.4f} mm, P = ({p.principal_point_mm[0]:.4f}, {p.principal_point_mm[1]:.4f}) mm,"
                  f" tau0 = {p.tau0:.4f}", file=out)
    print(f"quality: RMS reprojection error {r.rms_mm:.5f} mm over {sum(len(v) for v in r.residuals)} markers", file=out)
    if std:
        print(f"  noise estimated from the residuals: {r.sigma_mm:.5f} mm per coordinate ({r.dof} degrees of freedom);"
              " +/- is one standard deviation", file=out)
        if r.outliers:
            print("  outliers left out: " + ", ".join(f"view {o['view']} {o['label']} ({o['residual_mm']:.3f} mm)"
                                                     for o in r.outliers[:10]) + (" ..." if len(r.outliers) > 10 else ""),
                  file=out)
    for name, vals in getattr(r, "spread", {}).items():
        a = np.asarray(vals, dtype=float)
        if a.size > 1:
            print(f"  redundant estimates of {name}: spread {np.ptp(a):.5f}", file=out)
    for w in r.warnings:
        print(f"warning: {w}", file=out)


def _measurements_or_scan(path, progress=True):
    """A measurements file, or a scan manifest (or its folder) whose markers are detected first."""
    from pathlib import Path

    from conecal.io.formats import load_measurements
    from conecal.io.jsonfile import read_json

    p = Path(path)
    fmt = None
    if p.is_dir() and (p / "scan.json").is_file():
        fmt = "conecal/scan@1"
    elif p.is_file() and p.suffix == ".json":
        try:
            fmt = read_json(p).get("format")
        except ConecalError:
            fmt = None
    if fmt == "conecal/scan@1":
        from conecal.calibrate.from_images import detect_scan

        res = detect_scan(p, progress=progress)
        for w in res.warnings:
            print(f"warning: {w}", file=sys.stderr)
        return res.measurements
    return load_measurements(p)


def cmd_calibrate(args) -> int:
    from conecal.io.jsonfile import write_json_atomic
    from conecal.calibrate.pipeline import calibrate_best

    m = _measurements_or_scan(args.measurements, progress=not getattr(args, "quiet", False))
    opts = {}
    if args.fix:
        opts["fixed"] = tuple(x.strip() for x in args.fix.split(",") if x.strip())
    if args.no_robust:
        opts["robust"] = False
    if args.bundle:
        opts["bundle"] = True
        if args.known_distance:
            parts = args.known_distance.split(",")
            if len(parts) != 3:
                raise ConecalError("--known-distance needs LABEL_A,LABEL_B,DISTANCE_MM, e.g. +t,-t,80")
            opts["known_distance"] = (parts[0], parts[1], _floats(parts[2], 1, "--known-distance")[0])
    if opts and args.method not in ("auto", "refine"):
        raise ConecalError("--fix, --no-robust and --bundle apply to the refinement; drop --method or use --method refine")
    r = calibrate_best(m, args.method, **opts)
    if isinstance(r, list):  # per-view poses
        d = {"format": "conecal/poses@1", "method": "per-view refined poses", "per_view_poses": r}
        for k, p in enumerate(r):
            print(f"view {k} ({p['angle_deg']:g} deg): D = {p['sdd_mm']:.4f} +/- {p['std']['sdd_mm']:.4f} mm, "
                  f"P = ({p['principal_point_mm'][0]:.4f}, {p['principal_point_mm'][1]:.4f}) mm, RMS {p['rms_mm']:.5f} mm")
    else:
        d = r.to_dict()
        _print_summary(r)
    d["source_measurements"] = str(args.measurements)
    if args.output:
        write_json_atomic(args.output, d)
        print(f"wrote {args.output}")
    if args.report:
        if isinstance(r, list):
            raise ConecalError("--report draws a calibrated geometry; the per-view method has none")
        from conecal.report.figures import calibration_report

        calibration_report(r, m, args.report, _detector_of(args.measurements))
        print(f"wrote {args.report}")
    return 0


def _detector_of(path):
    """The detector of a scan manifest, or None for a measurements file."""
    from conecal.io.scan import load_scan_header

    try:
        return load_scan_header(path)["detector"]
    except ConecalError:
        return None


def cmd_project(args) -> int:
    from conecal.io.formats import load_geometry
    from conecal.io.jsonfile import write_json_atomic

    g = load_geometry(args.geometry)[0]
    if args.points_file:
        pts = np.loadtxt(args.points_file, delimiter=",", ndmin=2)
    elif args.points:
        pts = np.array([_floats(p, 3, "a point") for p in args.points.split(";") if p.strip()])
    else:
        raise ConecalError("give the points with --points x,y,z[;x,y,z...] or --points-file FILE.csv")
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ConecalError("points must be rows of three finite numbers x, y, z in mm")
    angles = parse_angles(args.angles_deg)
    uv = g.project(pts, np.radians(angles))
    rows = []
    print(f"{'angle_deg':>10s} {'point':>6s} {'x':>10s} {'y':>10s} {'z':>10s} {'u_mm':>12s} {'v_mm':>12s}")
    for k, a in enumerate(angles):
        for i, p in enumerate(pts):
            print(f"{a:10.3f} {i:6d} {p[0]:10.4f} {p[1]:10.4f} {p[2]:10.4f} {uv[k, i, 0]:12.6f} {uv[k, i, 1]:12.6f}")
            rows.append({"angle_deg": float(a), "point": i, "xyz_mm": p.tolist(), "uv_mm": uv[k, i].tolist()})
    if args.output:
        write_json_atomic(args.output, {"format": "conecal/projections@1", "projections": rows})
    return 0


def cmd_demo(args) -> int:
    import tempfile

    from conecal.model.detector import DetectorGrid
    from conecal.model.markers import ImageSettings, Marker
    from conecal.model.phantoms import Octahedron
    from conecal.calibrate.refine.fit import refine
    from conecal.model.parameters import std_by_parameter
    from conecal.report.figures import parameter_table
    from conecal.calibrate.from_images import detect_scan
    from conecal.imaging.simulate import simulate_scan
    from conecal.measurements import simulate_markers
    from conecal.model.section7 import section7_geometry, section7_octahedron_pose
    from conecal.calibrate.analytic import calibrate

    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    extra = lambda r: {"x0_mm": (c[0], r.phantom_center_mm[0]), "y0_mm": (c[1], r.phantom_center_mm[1]),  # noqa: E731
                       "z0_mm": (c[2], r.phantom_center_mm[2])}
    print("conecal demo: the paper's section 7 scanner, simulated end to end")
    print(f"  truth: F = (101, 1, 0) mm, R = (-50, 0, 0) mm, beta = -5 deg, gamma = 4 deg, D = {g.D_mm:.3f} mm")
    print(f"  phantom: octahedron, Delta = 40 mm, centre {tuple(c.tolist())} mm, rotated 30 deg about h then 20 deg about t")
    if args.seeds > 1:
        return _demo_many_seeds(args, g, c, A)
    if args.markers_only:
        print(f"  markers: views at 0 and 180 deg, Gaussian noise {args.noise_mm:g} mm (= {args.noise_mm / 0.1:g} px), "
              f"seed {args.seed}")
        m = simulate_markers(g, ph, ph.points_mm(c, A), [0.0, 180.0], noise_mm=args.noise_mm, rng=args.seed)
    else:
        det = DetectorGrid.centred((1536, 1536), 0.1)
        mk = Marker("cone", 2.0, 8.0, 0.2)
        print(f"  images, as the paper: a cone (8 mm high, 2 mm base radius) at each vertex, views at 0 and 180 deg, "
              f"1536 x 1536 pixels of 0.1 mm, I0 = {args.i0:g} photons, blur 0.5 px, Poisson noise, seed {args.seed}")
        with tempfile.TemporaryDirectory(prefix="conecal-demo-") as tmp:
            simulate_scan(tmp, g, det, 40.0, mk, c, A, [0.0, 180.0], settings=ImageSettings(I0=args.i0, blur_px=0.5),
                          seed=args.seed, progress=not args.quiet)
            res = detect_scan(tmp, progress=not args.quiet)
        m = res.measurements
        line = calibrate(res.first_pass, "two-view")
        print("\n1. the paper's way: cone apex from two straight edges (eqs. 58-59), the two-view formulas:\n")
        print(parameter_table(g, line.geometry, extra_rows=extra(line)))
        print("\n2. conecal's default localiser (model fit of the whole cone shadow), the two-view formulas:\n")
    r = calibrate(m, "two-view")
    print(parameter_table(g, r.geometry, extra_rows=extra(r)))
    ref = refine(m)
    print("\n" + ("3" if not args.markers_only else "2") + ". the same markers, refined by least squares, with one standard "
          "deviation:\n")
    std = std_by_parameter(ref.std)
    print(parameter_table(g, ref.geometry, std=std, extra_rows=extra(ref)))
    print()
    _print_summary(ref)
    print("\nThe paper's residuals come from one noisy run; expect residuals of the same size or smaller, not the same "
          "values. More views shrink every error: conecal calibrate refines over all of them.")
    return 0


def _demo_many_seeds(args, g, c, A) -> int:
    """The section 7 setup from cone images over several seeds: RMS residuals beside the paper's."""
    import tempfile

    from conecal.model.detector import DetectorGrid
    from conecal.model.markers import ImageSettings, Marker
    from conecal.report.figures import PAPER_RESIDUALS
    from conecal.calibrate.from_images import detect_scan
    from conecal.imaging.simulate import simulate_scan
    from conecal.calibrate.analytic import calibrate

    det = DetectorGrid.centred((1536, 1536), 0.1)
    truth = g.parameters()
    res = {"paper line fit": [], "conecal model fit": []}
    print(f"  cone images at I0 = {args.i0:g}, blur 0.5 px, views at 0 and 180 deg; {args.seeds} seeds "
          f"(from {args.seed}), the two-view formulas")
    seeds = range(args.seed, args.seed + args.seeds)
    if not args.quiet:
        from tqdm import tqdm

        seeds = tqdm(seeds, desc="seeds", unit="seed")
    for seed in seeds:
        with tempfile.TemporaryDirectory(prefix="conecal-demo-") as tmp:
            simulate_scan(tmp, g, det, 40.0, Marker("cone", 2.0, 8.0, 0.2), c, A, [0.0, 180.0],
                          settings=ImageSettings(I0=args.i0, blur_px=0.5), seed=seed)
            d = detect_scan(tmp)
        for name, m in (("paper line fit", d.first_pass), ("conecal model fit", d.measurements)):
            est = calibrate(m, "two-view").geometry.parameters()
            res[name].append([est[k] - truth[k] for k in truth])
    print(f"\nRMS residual over {args.seeds} seeds (mm, deg):\n")
    print(f"{'':>20s} " + " ".join(f"{k:>10s}" for k in truth))
    for name, e in res.items():
        print(f"{name:>20s} " + " ".join(f"{x:10.4f}" for x in np.sqrt(np.mean(np.square(e), 0))))
    print(f"{'paper (one run)':>20s} " + " ".join(f"{abs(PAPER_RESIDUALS[k]):10.4f}" for k in truth))
    return 0


def cmd_montecarlo(args) -> int:
    from conecal.uncertainty.montecarlo import two_view_noise_study

    noise = _floats(args.noise_mm, None, "--noise-mm")
    if args.trials < 2:
        raise ConecalError("--trials must be at least 2")
    st = two_view_noise_study(noise, trials=args.trials, seed=args.seed, progress=not args.quiet)
    print(f"two-view method, section 7 setup, {args.trials} trials per noise level: RMS error (deg or mm)")
    print(st.table())
    return 0


def cmd_plan(args) -> int:
    from conecal.model.phantoms import Octahedron, rotation_h_then_t
    from conecal.uncertainty.plan import format_plan, predict_accuracy, suggest_placement

    g = _geometry_from_args(args)
    if args.delta_mm <= 0 or args.noise_mm <= 0:
        raise ConecalError("--delta-mm and --noise-mm must be positive")
    angles = parse_angles(args.angles_deg) if args.angles_deg else np.arange(args.views) * 360.0 / args.views
    a1, a2 = _floats(args.orientation_deg, 2, "--orientation-deg")
    A = rotation_h_then_t(math.radians(a1), math.radians(a2))
    c = np.array(_floats(args.center_mm, 3, "--center-mm"))
    pred = predict_accuracy(g, args.delta_mm, c, A, args.noise_mm, angles)
    print(f"planned setup: octahedron Delta = {args.delta_mm:g} mm at {tuple(c.tolist())} mm, orientation "
          f"({a1:g}, {a2:g}) deg, marker noise {args.noise_mm:g} mm, {angles.size} views")
    print(f"  |p0| = {pred['center_norm_mm']:.1f} mm, distance of p0 from the line FP = {pred['distance_to_FP_mm']:.1f} mm")
    print("predicted accuracy (one standard deviation; paper bound for a maximal marker error of 3 sigma):")
    print(format_plan(pred))
    if not args.no_search:
        half = args.detector_half_size_mm
        if half is None:
            P = np.array(list(Octahedron(args.delta_mm).points_mm(c, A).values()))
            half = 1.1 * float(np.abs(g.project(P, np.radians(angles))).max())
            print(f"\n(no --detector-half-size-mm: the search keeps every vertex within |u|, |v| <= {half:.1f} mm, "
                  "10 % more than this placement uses)")
        ranked = suggest_placement(g, args.delta_mm, args.noise_mm, angles, detector_half_size_mm=half)
        if not ranked:
            print("no placement in the search grid keeps the phantom in the field of view; try a smaller --delta-mm")
            return 0
        from conecal.uncertainty.plan import _score

        mine = _score(pred["crlb_all_views"], g.D_mm)
        best = ranked[0]
        print(f"\nplacement search ({len(ranked)} placements; score = RMS of the CRLB of Fx, Fy, D, Pu, Pv and of "
              "beta, gamma times D, in mm):")
        print(f"  this placement: score {mine:.5f} mm")
        for r in ranked[:5]:
            cc = ", ".join(f"{x:.1f}" for x in r["center_mm"])
            print(f"  centre ({cc}) mm, orientation ({r['alpha1_deg']:g}, {r['alpha2_deg']:g}) deg: score "
                  f"{r['score_mm']:.5f} mm, |p0| {r['center_norm_mm']:.1f} mm, {r['distance_to_FP_mm']:.1f} mm from FP")
        if best["score_mm"] < 0.9 * mine:
            print(f"suggestion: move the phantom centre to ({', '.join(f'{x:.1f}' for x in best['center_mm'])}) mm with "
                  f"orientation ({best['alpha1_deg']:g}, {best['alpha2_deg']:g}) deg: predicted errors "
                  f"{mine / best['score_mm']:.2f} times smaller")
        else:
            print("suggestion: this placement is within 10 % of the best one found")
    return 0


def _detector_from_args(args, required=True):
    from conecal.model.detector import DetectorGrid
    from conecal.io.scan import load_scan_header

    if getattr(args, "scan", None):
        return load_scan_header(args.scan)["detector"]
    if args.shape:
        shape = [int(x) for x in _floats(args.shape, 2, "--shape")]
        pitch = _floats(args.pixel_pitch_mm, None, "--pixel-pitch-mm")
        if args.reference_px:
            ref = _floats(args.reference_px, 2, "--reference-px")
            return DetectorGrid(shape=tuple(shape), pixel_pitch_mm=tuple(pitch), reference_px=tuple(ref))
        return DetectorGrid.centred(tuple(shape), tuple(pitch))
    if required:
        raise ConecalError("give the detector with --scan SCAN.json, or --shape ROWS,COLS --pixel-pitch-mm P "
                           "[--reference-px R,C] (default: the reference point at the centre)")
    return None


def _add_detector_options(s):
    d = s.add_argument_group("detector (from a scan manifest or options)")
    d.add_argument("--scan", help="a conecal/scan@1 manifest: detector and stage angles")
    d.add_argument("--shape", help="detector shape ROWS,COLS")
    d.add_argument("--pixel-pitch-mm", default="0.1", help="pixel pitch, or PITCH_ROW,PITCH_COL (default 0.1)")
    d.add_argument("--reference-px", help="pixel position ROW,COL of the detector reference point (default: centre)")


def _load_any_geometry(path, det):
    """A conecal geometry file, an RTK XML file or ASTRA vectors (.npy / .txt)."""
    from pathlib import Path

    from conecal.toolkits.export import import_astra, import_rtk
    from conecal.io.formats import load_geometry

    p = Path(path)
    if p.suffix.lower() == ".xml":
        if det is None:
            raise ConecalError(f"{p}: reading an RTK geometry needs the detector (--scan or --shape)")
        g, angles, spread = import_rtk(p, det)
        return g, f"RTK XML, {len(angles)} views, non-circularity {max(spread.values()):.2g}"
    if p.suffix.lower() in (".npy", ".txt"):
        if det is None:
            raise ConecalError(f"{p}: reading ASTRA vectors needs the detector (--scan or --shape)")
        g, angles, spread = import_astra(p, det)
        return g, f"ASTRA vectors, {len(angles)} views"
    return load_geometry(p)[0], "conecal geometry"


def cmd_export(args) -> int:
    from conecal.toolkits.export import export
    from conecal.io.formats import load_geometry
    from conecal.io.scan import load_scan_header

    g = load_geometry(args.geometry)[0]
    det = _detector_from_args(args)
    if args.angles_deg:
        angles = parse_angles(args.angles_deg)
    elif args.scan:
        angles = np.array(load_scan_header(args.scan)["angles_deg"])
    else:
        raise ConecalError("give the stage angles with --angles-deg (e.g. 0:360:1) or --scan")
    files = export(g, det, angles, args.to, args.output)
    for f in files:
        print(f"wrote {f}")
    return 0


def cmd_compare(args) -> int:
    from conecal.report.adjust import compare_geometries

    det = _detector_from_args(args, required=False)
    a, da = _load_any_geometry(args.a, det)
    b, db = _load_any_geometry(args.b, det)
    if det is None:
        from conecal.model.detector import DetectorGrid

        det = DetectorGrid.centred((1536, 1536), 0.1)
        print("(no detector given: effects in pixels are for a 1536 x 1536 detector of 0.1 mm pixels)")
    c = compare_geometries(a, b, det)
    print(f"A: {args.a} ({da})\nB: {args.b} ({db})")
    print(f"{'parameter':>10s} {'A':>12s} {'B':>12s} {'B - A':>12s} {'effect (px)':>12s}")
    eff = {"beta_deg": "beta_rad", "gamma_deg": "gamma_rad"}
    for k, d in c["difference"].items():
        e = c["effect_of_each_px"].get(eff.get(k, k))
        print(f"{k:>10s} {c['a'][k]:12.5f} {c['b'][k]:12.5f} {d:12.5f} {(f'{e:12.3f}' if e is not None else '')}")
    t = c["total"]
    print(f"together: points at the detector edge move by up to {t['max_px']:.3f} px (RMS {t['rms_px']:.3f} px) "
          "between A and B over a full turn")
    return 0


def cmd_adjust(args) -> int:
    from conecal.report.adjust import adjustment_plan, format_adjustment
    from conecal.io.formats import load_geometry

    g, obj = load_geometry(args.geometry)
    det = _detector_from_args(args, required=False)
    if det is None:
        from conecal.model.detector import DetectorGrid

        det = DetectorGrid.centred((1536, 1536), 0.1)
        print("(no detector given: a 1536 x 1536 detector of 0.1 mm pixels, reference point at its centre)")
    steps = adjustment_plan(g, det, args.tolerance_px, obj.get("std"))
    print(f"to align the scanner of {args.geometry} (ideal: beta = gamma = 0, source on the line through the axis "
          "perpendicular to the detector, that line through the detector centre):")
    print(format_adjustment(steps, args.tolerance_px))
    return 0


def cmd_reconstruct(args) -> int:
    from conecal.model.detector import DetectorGrid
    from conecal.model.phantoms import Octahedron
    from conecal.toolkits.reconstruct import reconstruction_check, save_slices
    from conecal.calibrate.refine.fit import refine
    from conecal.measurements import simulate_markers
    from conecal.model.section7 import section7_octahedron_pose

    if args.size < 8 or args.views < 8 or args.detector_pixels < 8:
        raise ConecalError("--size, --views and --detector-pixels must be at least 8")
    g = _geometry_from_args(args)
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    m = simulate_markers(g, ph, ph.points_mm(c, A), np.arange(args.calibration_views) * 360.0 / args.calibration_views,
                         noise_mm=args.noise_mm, rng=args.seed)
    cal = refine(m)
    print(f"calibrated from {args.calibration_views} simulated octahedron views with {args.noise_mm:g} mm marker noise: "
          f"RMS residual {cal.rms_mm:.4f} mm")
    det = DetectorGrid.centred((args.detector_pixels, args.detector_pixels), args.detector_size_mm / args.detector_pixels)
    angles = np.arange(args.views) * 360.0 / args.views
    print(f"reconstructing {args.size}^3 voxels from {args.views} projections of {args.detector_pixels}^2 pixels "
          "(RTK: analytic Shepp-Logan projector, CPU FDK) ...", flush=True)
    chk = reconstruction_check(g, det, angles, size=args.size, calibrated=cal.geometry,
                               progress=lambda n: print(f"  FDK with the {n} geometry", flush=True))
    print(f"{'geometry':>12s} {'RMSE':>10s} {'vs perfect':>11s}")
    for k, v in chk.rmse.items():
        print(f"{k:>12s} {v:10.5f} {v / chk.rmse['perfect']:10.3f}x")
    print("times (s): " + ", ".join(f"{k} {v:.2f}" for k, v in chk.seconds.items()))
    if args.output:
        save_slices(chk, args.output)
        print(f"wrote {args.output}")
    return 0


def cmd_simulate_scan(args) -> int:
    from pathlib import Path

    from conecal.model.detector import DetectorGrid
    from conecal.io.formats import save_geometry
    from conecal.model.markers import ImageSettings, Marker
    from conecal.model.phantoms import rotation_h_then_t
    from conecal.imaging.simulate import simulate_scan

    g = _geometry_from_args(args)
    shape = [int(x) for x in _floats(args.shape, 2, "--shape")]
    det = DetectorGrid.centred(tuple(shape), tuple(_floats(args.pixel_pitch_mm, None, "--pixel-pitch-mm")))
    if args.marker == "cone":
        mk = Marker("cone", args.marker_radius_mm or 2.0, args.marker_height_mm, args.mu_per_mm)
    else:
        mk = Marker("ball", args.marker_radius_mm or 1.0, 8.0, args.mu_per_mm)
    if args.i0 <= 0 or args.blur_px < 0 or args.supersample < 1:
        raise ConecalError("--i0 must be positive, --blur-px not negative, --supersample at least 1")
    a1, a2 = _floats(args.orientation_deg, 2, "--orientation-deg")
    A = rotation_h_then_t(math.radians(a1), math.radians(a2))
    c = _floats(args.center_mm, 3, "--center-mm")
    angles = parse_angles(args.angles_deg)
    out = Path(args.output)
    if out.exists() and any(out.iterdir()):
        raise ConecalError(f"{out} exists and is not empty; give a new folder")
    if args.dark < 0 or args.gain_sigma < 0:
        raise ConecalError("--dark and --gain-sigma must not be negative")
    settings = ImageSettings(I0=args.i0, blur_px=args.blur_px, supersample=args.supersample,
                             focal_spot_mm=args.focal_spot_mm, dark=args.dark, gain_sigma=args.gain_sigma)
    truth = simulate_scan(out, g, det, args.delta_mm, mk, c, A, angles, settings=settings,
                          flat=args.flat or args.dark > 0 or args.gain_sigma > 0,
                          one_marker_per_image=None if args.layout == "auto" else args.layout == "one-per-image",
                          seed=args.seed, progress=not args.quiet)
    print(f"wrote {truth['manifest']} and {len(list(out.glob('*.tif')))} TIFF images")
    if args.truth:
        save_geometry(args.truth, g, {"method": "truth (simulation)", "phantom_center_mm": c,
                                      "phantom_orientation": A.tolist(), "points_mm": truth["points_mm"]})
        print(f"wrote {args.truth}: the true geometry")
    return 0


def cmd_detect(args) -> int:
    from conecal.io.formats import save_measurements
    from conecal.calibrate.from_images import detect_scan

    res = detect_scan(args.scan, progress=not args.quiet, passes=1 if args.localiser == "baseline" else None)
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    m = res.measurements
    save_measurements(args.output, m)
    n = sum(len(v.markers) for v in m.views)
    flagged = [(k, lab, q["flags"]) for k, v in enumerate(m.views) for lab, q in v.extra.get("quality", {}).items()
               if q.get("flags")]
    stds = [q["std_px"] for v in m.views for q in v.extra.get("quality", {}).values() if q.get("std_px")
            and q["std_px"][0] is not None]
    print(f"wrote {args.output}: {n} markers in {len(m.views)} views")
    if stds:
        s = np.array(stds, dtype=float)
        print(f"  localisation precision (model fit): median {np.median(s[:, 0]):.3f} px (rows), "
              f"{np.median(s[:, 1]):.3f} px (columns)")
    for k, lab, fl in flagged[:20]:
        print(f"  view {k} {lab}: {'; '.join(fl)}")
    return 0


def cmd_conventions_figure(args) -> int:
    from conecal.report.figures import conventions_figure

    conventions_figure(args.output)
    print(f"wrote {args.output}")
    return 0


# -- parser -----------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="conecal",
        description="Determine the geometry of a cone-beam CT scanner from projections of a calibration phantom "
                    "(Tischenko, Saeid Nezhad and Hoeschen 2019).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"conecal {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("demo", help="the paper's section 7 setup end to end on simulated images (no files needed)",
                       description="Simulate the paper's section 7 scanner and cone images at the octahedron's vertices, "
                                   "detect the apexes (the paper's line fit and conecal's model fit), calibrate, and print "
                                   "true value, estimate and residual for every parameter beside the paper's Tables 1-3.")
    s.add_argument("--markers-only", action="store_true",
                   help="skip the images: simulate marker positions with Gaussian noise (fast)")
    s.add_argument("--noise-mm", type=float, default=0.01, help="with --markers-only: marker noise in mm (default 0.01)")
    s.add_argument("--i0", type=float, default=1e4, help="photons per unattenuated pixel (default 1e4)")
    s.add_argument("--seed", type=int, default=2019, help="random seed (default 2019)")
    s.add_argument("--seeds", type=int, default=1,
                   help="run this many seeds and print the RMS residuals beside the paper's (10 take a few minutes)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("simulate-markers", help="project a phantom through a geometry to a measurements file",
                       description="Write a conecal/measurements@1 file of simulated marker positions.",
                       epilog="example: conecal simulate-markers --angles-deg 0,180 --noise-mm 0.01 --seed 3 -o meas.json")
    _add_geometry_options(s)
    ph = s.add_argument_group("phantom")
    ph.add_argument("--phantom", choices=("octahedron", "point"), default="octahedron")
    _add_placement_options(s, ph)
    ph.add_argument("--radius-mm", type=float, default=40.0, help="point phantom: distance from the rotation axis")
    ph.add_argument("--z-mm", type=float, default=10.0, help="point phantom: height above the central plane")
    ph.add_argument("--angle0-deg", type=float, default=0.0, help="point phantom: azimuth at stage angle 0")
    s.add_argument("--angles-deg", help="stage angles: 0,180 or start:stop:step (default 0,180; point: 0,90,180,270)")
    s.add_argument("--shifts-mm", help="shift of the phantom per view along --shift-direction (comma list)")
    s.add_argument("--shift-direction", default="0,0,1", metavar="EX,EY,EZ", help="direction of the shift (default 0,0,1)")
    s.add_argument("--noise-mm", type=float, default=0.0, help="Gaussian noise on u and v, standard deviation in mm")
    s.add_argument("--seed", type=int, default=None, help="random seed")
    s.add_argument("-o", "--output", required=True, help="measurements file to write")
    s.add_argument("--truth", help="also write the true geometry to this file")
    s.set_defaults(func=cmd_simulate_markers)

    s = sub.add_parser("calibrate", help="determine the geometry from a measurements file or a scan",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Calibrate from a conecal/measurements@1 file.\n\n"
                                   "By default (--method auto) the paper's analytic solution is refined by least squares\n"
                                   "over every marker of every view, with outlier markers found and left out, and every\n"
                                   "parameter gets a standard deviation. The analytic start follows from the phantom and\n"
                                   "views: two-view (octahedron, views 180 deg apart), per-view poses (octahedron or point\n"
                                   "set at any angles), beta-zero (point phantom, section 5; beta held at 0).\n"
                                   "--method two-view|single-view|beta-zero gives the paper's formulas alone;\n"
                                   "--method per-view refines the pose of each view on its own (section 8).")
    s.add_argument("measurements", help="conecal/measurements@1 file, or a conecal/scan@1 manifest (or its folder): "
                   "the markers are then detected in the images first")
    s.add_argument("-o", "--output", help="geometry file to write (conecal/geometry@1)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--report", metavar="PNG", help="also draw a one-page report: residuals on the detector and per "
                   "view, parameters with their uncertainty")
    s.add_argument("--method", default="auto", choices=("auto", "refine", "two-view", "single-view", "beta-zero", "per-view"))
    s.add_argument("--fix", metavar="NAMES", help="parameters held at their analytic value, e.g. beta_rad or "
                   "beta_rad,gamma_rad (names: beta_rad gamma_rad Fx_mm Fy_mm D_mm Pu_mm Pv_mm x0_mm y0_mm z0_mm)")
    s.add_argument("--no-robust", action="store_true", help="plain least squares, no outlier rejection")
    s.add_argument("--bundle", action="store_true", help="also fit the phantom's own point coordinates (bundle adjustment)")
    s.add_argument("--known-distance", metavar="A,B,MM", help="with --bundle: the distance that fixes the scale "
                   "(default: the nominal distance of the phantom's first two points)")
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("project", help="project 3D points through a geometry",
                       description="Print (u, v) in mm of object points (Oxyz at stage angle 0) at the given stage angles.")
    s.add_argument("geometry", help="conecal/geometry@1 file")
    s.add_argument("--points", help="points x,y,z in mm separated by ';', e.g. '0,0,0;10,0,5'")
    s.add_argument("--points-file", help="CSV file with one point x,y,z per line")
    s.add_argument("--angles-deg", default="0", help="stage angles: comma list or start:stop:step (default 0)")
    s.add_argument("-o", "--output", help="also write the projections as JSON")
    s.set_defaults(func=cmd_project)

    s = sub.add_parser("montecarlo", help="how marker noise propagates into every parameter (two-view method)",
                       description="Monte Carlo of the two-view method on the section 7 setup.")
    s.add_argument("--noise-mm", default="0.005,0.01,0.02,0.05", help="noise levels (comma list, mm)")
    s.add_argument("--trials", type=int, default=200)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_montecarlo)

    s = sub.add_parser("plan", help="predict the accuracy of a planned calibration and suggest a better placement",
                       description="Predict every parameter's accuracy for a planned octahedron calibration: the paper's "
                                   "two-view formulas (first order), the paper's bounds (47)-(57), and the Cramer-Rao bound "
                                   "for two and for all views; then search for a better phantom placement.")
    _add_geometry_options(s)
    _add_placement_options(s)
    s.add_argument("--noise-mm", type=float, default=0.01, help="marker noise, standard deviation (default 0.01)")
    s.add_argument("--views", type=int, default=360, help="number of views over a full turn (default 360)")
    s.add_argument("--angles-deg", help="explicit stage angles instead of --views")
    s.add_argument("--detector-half-size-mm", type=float, help="keep every vertex within this |u|, |v| of R")
    s.add_argument("--no-search", action="store_true", help="skip the placement search")
    s.set_defaults(func=cmd_plan)

    s = sub.add_parser("export", help="write a geometry for RTK, ASTRA, TIGRE, CIL or as projection matrices",
                       description="Export a conecal geometry for a reconstruction toolkit, for the projection images as "
                                   "stored (row 0 first; no flipping needed). See docs/interop.md.",
                       epilog="example: conecal export geometry.json --to rtk --scan scan.json -o geometry.xml")
    s.add_argument("geometry", help="conecal/geometry@1 file")
    s.add_argument("--to", required=True, choices=("rtk", "astra", "tigre", "cil", "matrices"))
    s.add_argument("-o", "--output", required=True, help="output file (its suffix is set per toolkit)")
    s.add_argument("--angles-deg", help="stage angles: comma list or start:stop:step (default: the scan's)")
    _add_detector_options(s)
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("compare", help="compare two geometries (conecal JSON, RTK XML or ASTRA vectors)",
                       description="Print the parameter differences of two geometries and what they mean in pixels at "
                                   "the detector edge.")
    s.add_argument("a")
    s.add_argument("b")
    _add_detector_options(s)
    s.set_defaults(func=cmd_compare)

    s = sub.add_parser("adjust", help="what to move on the scanner to reach the ideal alignment",
                       description="Turn a calibrated geometry into adjustment steps for a technician, with the effect of "
                                   "each residual misalignment in detector pixels.")
    s.add_argument("geometry")
    s.add_argument("--tolerance-px", type=float, default=0.25,
                   help="misalignments whose effect at the detector edge is below this are left (default 0.25 px)")
    _add_detector_options(s)
    s.set_defaults(func=cmd_adjust)

    s = sub.add_parser("reconstruct", help="show what calibration does to an FDK reconstruction (paper's figs. 2-3)",
                       description="Simulate Shepp-Logan projections through the misaligned scanner (RTK), calibrate the "
                                   "scanner from simulated marker views, and reconstruct with FDK using the perfect, the "
                                   "nominal and the calibrated geometry; print the RMSE of each and save central slices.")
    _add_geometry_options(s)
    s.add_argument("--size", type=int, default=64, help="volume size in voxels per side (default 64)")
    s.add_argument("--views", type=int, default=180, help="projections over a full turn (default 180)")
    s.add_argument("--detector-pixels", type=int, default=96, help="detector pixels per side (default 96)")
    s.add_argument("--detector-size-mm", type=float, default=153.6, help="detector side length (default 153.6)")
    s.add_argument("--calibration-views", type=int, default=36, help="octahedron views for the calibration")
    s.add_argument("--noise-mm", type=float, default=0.01, help="marker noise of the calibration (default 0.01)")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("-o", "--output", default="reconstruction.png", help="PNG of the central slices")
    s.set_defaults(func=cmd_reconstruct)

    s = sub.add_parser("simulate-scan", help="simulate X-ray images of a marker phantom: a scan folder",
                       description="Write a conecal/scan@1 folder (TIFF projections + scan.json) of an octahedron of cones "
                                   "(one cone per image, as with the paper's translation stage) or balls (all six in each "
                                   "image): Beer-Lambert through exact chord lengths, supersampled pixels, Gaussian blur, "
                                   "Poisson noise. The truth goes to a separate file (--truth).")
    _add_geometry_options(s)
    s.add_argument("-o", "--output", required=True, help="folder to create")
    s.add_argument("--truth", help="write the true geometry and phantom here")
    s.add_argument("--marker", choices=("cone", "ball"), default="cone")
    s.add_argument("--layout", choices=("auto", "one-per-image", "all-in-one"), default="auto",
                   help="auto: one cone per image, all balls in one image")
    s.add_argument("--marker-radius-mm", type=float, help="cone base radius (2) or ball radius (1)")
    s.add_argument("--marker-height-mm", type=float, default=8.0, help="cone height (default 8)")
    s.add_argument("--mu-per-mm", type=float, default=0.2, help="marker attenuation (default 0.2 /mm)")
    _add_placement_options(s)
    s.add_argument("--angles-deg", default="0,180")
    s.add_argument("--shape", default="1536,1536", help="detector ROWS,COLS (default 1536,1536)")
    s.add_argument("--pixel-pitch-mm", default="0.1")
    s.add_argument("--i0", type=float, default=1e4, help="photons per unattenuated pixel (default 1e4)")
    s.add_argument("--blur-px", type=float, default=0.5, help="Gaussian detector blur sigma in pixels (default 0.5)")
    s.add_argument("--supersample", type=int, default=4, help="sub-pixel rays per pixel side (default 4)")
    s.add_argument("--focal-spot-mm", type=float, default=0.0, help="Gaussian focal spot FWHM (default 0)")
    s.add_argument("--flat", action="store_true", help="also write an open-beam image")
    s.add_argument("--dark", type=float, default=0.0, help="dark level added to every pixel; writes dark.tif")
    s.add_argument("--gain-sigma", type=float, default=0.0,
                   help="relative pixel gain variation (e.g. 0.05); the flat field records it")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_simulate_scan)

    s = sub.add_parser("detect", help="find, localise and label the markers of a scan: a measurements file",
                       description="Detect the markers in a conecal/scan@1 scan: geometry-free localisers (centroids, the "
                                   "paper's cone line fit) and a first calibration, then the model fit of every shadow. "
                                   "Writes conecal/measurements@1 with per-marker precision and quality flags.")
    s.add_argument("scan", help="scan manifest or its folder")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--localiser", choices=("model", "baseline"), default="model",
                   help="model (default): two passes with the model fit; baseline: centroids / line fits only")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_detect)

    s = sub.add_parser("conventions-figure", help="draw the frames and angles of the conventions to a PNG")
    s.add_argument("-o", "--output", default="conventions.png")
    s.set_defaults(func=cmd_conventions_figure)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except ConecalError as exc:
        print(f"conecal: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"conecal: error: {exc.strerror or exc}: {getattr(exc, 'filename', '') or ''}".rstrip(": "), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("conecal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
