"""``conecal simulate-markers`` and ``conecal simulate-scan``: data without a scanner."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from conecal.cli.common import (add_geometry_options, add_placement_options, angles, finite_float, float_list,
                                geometry_from_args, int_range, orientation_matrix, refuse_overwrite, seed, shape)
from conecal.errors import ConecalError
from conecal.imaging.simulate import phantom_points, simulate_phantom_scan, simulate_scan
from conecal.io.formats import geometry_to_dict
from conecal.io.jsonfile import read_json, to_json_text
from conecal.io.safe import OutputSet, new_folder
from conecal.measurements import simulate_markers
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.markers import ImageSettings, Marker
from conecal.model.parameters import OMEGA_NAMES
from conecal.model.phantoms import Octahedron, PointPhantom
from conecal.parallel import default_workers

__all__ = ["register", "cmd_simulate_markers", "cmd_simulate_scan", "MAX_SIMULATED_RAYS"]

#: The most rays (pixels times supersampling squared) of one simulated image.
MAX_SIMULATED_RAYS = 4e8


def _truth_text(g, extra: dict) -> str:
    d = geometry_to_dict(g)
    for k, v in extra.items():
        d.setdefault(k, v)
    return to_json_text(d)


def _phantom_points(args, angles_deg):
    """(phantom, points, angles, truth extras) of the simulate-markers options."""
    if args.phantom == "octahedron":
        if args.delta_mm <= 0:
            raise ConecalError("--delta-mm must be positive")
        ph = Octahedron(args.delta_mm)
        A = orientation_matrix(args)
        pts = ph.points_mm(args.center_mm, A)
        extra = {"phantom_center_mm": list(args.center_mm), "phantom_orientation": A.tolist()}
        return ph, pts, np.array([0.0, 180.0]) if angles_deg is None else angles_deg, extra
    if args.radius_mm <= 0:
        raise ConecalError("--radius-mm must be positive")
    ph = PointPhantom(args.radius_mm)
    pts = ph.points_mm(args.z_mm, math.radians(args.angle0_deg))
    extra = {"phantom_center_mm": [0.0, 0.0, args.z_mm], "point_mm": pts["p"].tolist()}
    return ph, pts, np.array([0.0, 90.0, 180.0, 270.0]) if angles_deg is None else angles_deg, extra


def _shifts(args, n_views: int, extra: dict):
    if not args.shifts_mm:
        return None, None
    shifts = np.array(args.shifts_mm)
    if shifts.size != n_views:
        raise ConecalError(f"--shifts-mm has {shifts.size} values for {n_views} angles; give one per view")
    e = np.array(args.shift_direction)
    if np.linalg.norm(e) == 0:
        raise ConecalError("--shift-direction must not be zero")
    e = e / np.linalg.norm(e)
    extra["shift_direction"] = e.tolist()
    return shifts, e


def cmd_simulate_markers(args) -> int:
    """Run ``conecal simulate-markers``."""
    refuse_overwrite([args.output, args.truth], [args.geometry])
    g = geometry_from_args(args)
    ph, pts, angles_deg, extra = _phantom_points(args, args.angles_deg)
    shifts, e = _shifts(args, angles_deg.size, extra)
    if args.noise_mm < 0:
        raise ConecalError("--noise-mm must not be negative")
    m = simulate_markers(g, ph, pts, angles_deg, shifts_mm=shifts, shift_direction=e, noise_mm=args.noise_mm,
                         rng=args.seed)
    text = to_json_text(m.to_dict())
    truth = _truth_text(g, {"method": "truth (simulation)", **extra}) if args.truth else None
    with OutputSet() as outs:
        outs.add(args.output, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
        if truth:
            outs.add(args.truth, lambda tmp: Path(tmp).write_text(truth, encoding="utf-8"))
    print(f"wrote {args.output}: {len(m.views)} views of the {ph.kind} phantom, noise {args.noise_mm:g} mm")
    if args.truth:
        print(f"wrote {args.truth}: the true geometry")
    return 0


def _add_simulate_markers(sub) -> None:
    s = sub.add_parser("simulate-markers", help="project a phantom through a geometry to a measurements file",
                       description="Write a conecal/measurements@1 file of simulated marker positions.",
                       epilog="example: conecal simulate-markers --angles-deg 0,180 --noise-mm 0.01 --seed 3 -o meas.json")
    add_geometry_options(s)
    ph = s.add_argument_group("phantom")
    ph.add_argument("--phantom", choices=("octahedron", "point"), default="octahedron")
    add_placement_options(s, ph)
    ph.add_argument("--radius-mm", type=finite_float("--radius-mm"), default=40.0, help="point phantom: distance from the rotation axis")
    ph.add_argument("--z-mm", type=finite_float("--z-mm"), default=10.0, help="point phantom: height above the central plane")
    ph.add_argument("--angle0-deg", type=finite_float("--angle0-deg"), default=0.0, help="point phantom: azimuth at stage angle 0")
    s.add_argument("--angles-deg", type=angles(), help="stage angles: 0,180 or start:stop:step (default 0,180; point: "
                   "0,90,180,270)")
    s.add_argument("--shifts-mm", type=float_list(None, "--shifts-mm"),
                   help="shift of the phantom per view along --shift-direction (comma list)")
    s.add_argument("--shift-direction", type=float_list(3, "--shift-direction"), default="0,0,1", metavar="EX,EY,EZ",
                   help="direction of the shift (default 0,0,1)")
    s.add_argument("--noise-mm", type=finite_float("--noise-mm"), default=0.0, help="Gaussian noise on u and v, standard deviation in mm")
    s.add_argument("--seed", type=seed, default=None, help="random seed")
    s.add_argument("-o", "--output", required=True, help="measurements file to write")
    s.add_argument("--truth", help="also write the true geometry to this file")
    s.set_defaults(func=cmd_simulate_markers)


def _marker(args) -> Marker:
    radius = args.marker_radius_mm
    if args.marker == "cone":
        return Marker(kind="cone", radius_mm=2.0 if radius is None else radius, height_mm=args.marker_height_mm,
                      mu_per_mm=args.mu_per_mm)
    return Marker(kind="ball", radius_mm=1.0 if radius is None else radius, height_mm=8.0, mu_per_mm=args.mu_per_mm)


def _settings(args) -> ImageSettings:
    if args.i0 <= 0 or args.blur_px < 0 or args.supersample < 1:
        raise ConecalError("--i0 must be positive, --blur-px not negative, --supersample at least 1")
    if args.dark < 0 or args.gain_sigma < 0:
        raise ConecalError("--dark and --gain-sigma must not be negative")
    return ImageSettings(I0=args.i0, blur_px=args.blur_px, supersample=args.supersample,
                         focal_spot_mm=args.focal_spot_mm, dark=args.dark, gain_sigma=args.gain_sigma)


def cmd_simulate_scan(args) -> int:
    """Run ``conecal simulate-scan``.

    The scan is written into a temporary folder renamed into place when complete
    (:func:`conecal.imaging.simulate.simulate_scan`); the truth file is staged first and put in
    place only with the scan.
    """
    refuse_overwrite([args.output, args.truth], [args.geometry])
    g = geometry_from_args(args)
    det = DetectorGrid.centred(args.shape, tuple(args.pixel_pitch_mm))
    if args.object:
        return _simulate_object(args, g, det)
    if det.shape[0] * det.shape[1] * args.supersample ** 2 > MAX_SIMULATED_RAYS:
        raise ConecalError(f"{det.shape[0]} x {det.shape[1]} pixels at --supersample {args.supersample} is more than "
                           f"{MAX_SIMULATED_RAYS:.0e} rays per image; give a smaller --shape or --supersample")
    mk, settings = _marker(args), _settings(args)
    if args.delta_mm <= 0:
        raise ConecalError("--delta-mm must be positive")
    A, c = orientation_matrix(args), list(args.center_mm)
    out = new_folder(args.output)
    layout = None if args.layout == "auto" else args.layout == "one-per-image"
    flat = args.flat or args.dark > 0 or args.gain_sigma > 0
    if args.phantom:  # any phantom from its description (conecal phantom ... -o PHANTOM.json)
        spec = read_json(args.phantom, "phantom file")
        points = {lab: list(map(float, p)) for lab, p in phantom_points(spec, c, A)[1].items()}
    else:
        spec = None
        points = {lab: p.tolist() for lab, p in Octahedron(args.delta_mm).points_mm(c, A).items()}
    with OutputSet() as outs:
        if args.truth:
            text = _truth_text(g, {"method": "truth (simulation)", "phantom_center_mm": c,
                                   "phantom_orientation": A.tolist(), "points_mm": points})
            outs.add(args.truth, lambda f: Path(f).write_text(text, encoding="utf-8"))
        if spec is not None:
            truth = simulate_phantom_scan(out, g, det, spec, c, A, args.angles_deg, settings=settings, flat=flat,
                                          one_marker_per_image=layout, seed=args.seed, progress=not args.quiet,
                                          workers=default_workers())
        else:
            truth = simulate_scan(out, g, det, args.delta_mm, mk, c, A, args.angles_deg, settings=settings, flat=flat,
                                  one_marker_per_image=layout, seed=args.seed, progress=not args.quiet)
    print(f"wrote {truth['manifest']} and {len(list(out.glob('*.tif')))} TIFF images")
    if args.truth:
        print(f"wrote {args.truth}: the true geometry")
    return 0


def _nominal_with_error(g, det, err) -> ScannerGeometry:
    """The truth moved by (dPu px, dPv px, dbeta deg, dgamma deg): what a user would start from.

    The detector is tilted (beta) and turned (gamma) about the point where the central ray meets it,
    as a flat panel tilts about its mount, so that a tilt leaves the central plane's row where it was; then
    that point moves by dPu columns and dPv rows. (A tilt about the principal point would also move the
    central plane's row by D tan(dbeta): 5 mm for 0.5 deg at D = 600 mm.)"""
    from conecal.calibration.object_scan_cost import omega_of_search, search_start

    du, dv, db, dg = err
    om = dict(zip(OMEGA_NAMES, map(float, g.omega)))
    names = ("uc_mm", "vc_mm", "beta_rad", "gamma_rad")
    x = search_start(om, names) + [du * det.pitch_col, dv * det.pitch_row, math.radians(db), math.radians(dg)]
    return ScannerGeometry.from_omega(**omega_of_search(om, names, x))


def _simulate_object(args, g, det) -> int:
    """``simulate-scan --object``: an object of ellipsoids, no markers (a scan for object-scan calibration)."""
    from conecal.imaging.objects import random_object, shepp_logan_3d, simulate_object_scan

    out = new_folder(args.output)
    F = g.source
    sod = float(math.hypot(F[0], F[1]))
    half_width = 0.5 * min(det.shape[0] * det.pitch_row, det.shape[1] * det.pitch_col) * sod / g.D_mm
    radius = args.object_radius_mm or 0.7 * half_width
    if not 0 < radius < sod:
        raise ConecalError(f"--object-radius-mm must be positive and below the source-axis distance {sod:.1f} mm")
    half_height = 0.5 * det.shape[0] * det.pitch_row * sod / g.D_mm
    obj = (shepp_logan_3d(radius / 0.92, mu_per_mm=0.01) if args.object == "shepp-logan"
           else random_object(radius, 0.9 * half_height, seed=args.seed))
    nominal = _nominal_with_error(g, det, args.nominal_error)
    with OutputSet() as outs:
        if args.truth:
            text = _truth_text(g, {"method": "truth (simulation)", "object": [e.to_dict() for e in obj]})
            outs.add(args.truth, lambda f: Path(f).write_text(text, encoding="utf-8"))
        truth = simulate_object_scan(out, g, det, obj, args.angles_deg, nominal=nominal, I0=args.i0,
                                     blur_px=args.blur_px, supersample=min(args.supersample, 2), seed=args.seed,
                                     progress=not args.quiet)  # one process: the projector uses both cores
    print(f"wrote {truth['manifest']} and {len(args.angles_deg) + 1} TIFF images (an object of {len(obj)} ellipsoids)")
    if args.truth:
        print(f"wrote {args.truth}: the true geometry")
    return 0


def _add_simulate_scan(sub) -> None:
    s = sub.add_parser("simulate-scan", help="simulate X-ray images of a marker phantom: a scan folder",
                       description="Write a conecal/scan@1 folder (TIFF projections + scan.json) of an octahedron of cones "
                                   "(one cone per image, as with the paper's translation stage) or balls (all six in each "
                                   "image), or of any phantom (--phantom: a helix, a column, a ring, two balls, ..., in "
                                   "their plastic holder): Beer-Lambert through exact chord lengths, supersampled pixels, Gaussian blur, "
                                   "Poisson noise. The truth goes to a separate file (--truth).")
    add_geometry_options(s)
    s.add_argument("-o", "--output", required=True, help="folder to create")
    s.add_argument("--truth", help="write the true geometry and phantom here")
    s.add_argument("--phantom", help="any phantom, from its description (conecal phantom ... -o PHANTOM.json; its "
                                     "marker and holder included); default: the octahedron of --delta-mm")
    s.add_argument("--marker", choices=("cone", "ball"), default="cone")
    s.add_argument("--layout", choices=("auto", "one-per-image", "all-in-one"), default="auto",
                   help="auto: one cone per image, all balls in one image")
    s.add_argument("--marker-radius-mm", type=finite_float("--marker-radius-mm"), help="cone base radius (2) or ball radius (1)")
    s.add_argument("--marker-height-mm", type=finite_float("--marker-height-mm"), default=8.0, help="cone height (default 8)")
    s.add_argument("--mu-per-mm", type=finite_float("--mu-per-mm"), default=0.2, help="marker attenuation (default 0.2 /mm)")
    add_placement_options(s)
    s.add_argument("--angles-deg", type=angles(), default="0,180")
    s.add_argument("--shape", type=shape, default="1536,1536", help="detector ROWS,COLS (default 1536,1536)")
    s.add_argument("--pixel-pitch-mm", type=float_list(None, "--pixel-pitch-mm"), default="0.1")
    s.add_argument("--i0", type=finite_float("--i0"), default=1e4, help="photons per unattenuated pixel (default 1e4)")
    s.add_argument("--blur-px", type=finite_float("--blur-px"), default=0.5, help="Gaussian detector blur sigma in pixels (default 0.5)")
    s.add_argument("--supersample", type=int_range("--supersample", 1, 32), default=4, help="sub-pixel rays per pixel side (default 4)")
    s.add_argument("--focal-spot-mm", type=finite_float("--focal-spot-mm"), default=0.0, help="Gaussian focal spot FWHM (default 0)")
    s.add_argument("--flat", action="store_true", help="also write an open-beam image")
    s.add_argument("--dark", type=finite_float("--dark"), default=0.0, help="dark level added to every pixel; writes dark.tif")
    s.add_argument("--gain-sigma", type=finite_float("--gain-sigma"), default=0.0,
                   help="relative pixel gain variation (e.g. 0.05); the flat field records it")
    s.add_argument("--seed", type=seed, default=None)
    s.add_argument("--quiet", action="store_true")
    o = s.add_argument_group("an ordinary object instead of markers (for object-scan calibration)")
    o.add_argument("--object", choices=("ellipsoids", "shepp-logan"), help="an object of random ellipsoids, or a 3D "
                   "Shepp-Logan head; the manifest's phantom is {\"kind\": \"none\"}")
    o.add_argument("--object-radius-mm", type=finite_float("--object-radius-mm"),
                   help="the object's radius (default: 0.7 of what the detector sees at the axis)")
    o.add_argument("--nominal-error", type=float_list(4, "--nominal-error"), default="0,0,0,0",
                   metavar="DPU_PX,DPV_PX,DBETA_DEG,DGAMMA_DEG",
                   help="the manifest's nominal geometry: the truth's detector tilted by DBETA and turned by DGAMMA about "
                   "the point where the central ray meets it, that point then moved by DPU and DPV pixels "
                   "(default 0,0,0,0)")
    s.set_defaults(func=cmd_simulate_scan)


def register(sub) -> None:
    """Add ``simulate-markers`` and ``simulate-scan`` to the subparsers."""
    _add_simulate_markers(sub)
    _add_simulate_scan(sub)
