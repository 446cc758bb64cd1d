"""``conecal montecarlo`` and ``conecal plan``: how noise propagates, and where to put the phantom."""

from __future__ import annotations

import numpy as np

from conecal.cli.common import (MAX_VIEWS, add_geometry_options, add_placement_options, angles, finite_float,
                                float_list, geometry_from_args, int_range, orientation_matrix, positive_float, seed)
from conecal.errors import ConecalError
from conecal.model.phantoms import Octahedron
from conecal.uncertainty.montecarlo import two_view_noise_study
from conecal.uncertainty.plan import placement_score, format_plan, predict_accuracy, suggest_placement

__all__ = ["register", "cmd_montecarlo", "cmd_plan"]


def cmd_montecarlo(args) -> int:
    """Run ``conecal montecarlo``."""
    if args.trials < 2:
        raise ConecalError("--trials must be at least 2")
    if any(n < 0 for n in args.noise_mm) or not args.noise_mm:
        raise ConecalError("--noise-mm needs noise levels >= 0 mm")
    st = two_view_noise_study(args.noise_mm, trials=args.trials, seed=args.seed, progress=not args.quiet)
    print(f"two-view method, section 7 setup, {args.trials} trials per noise level: RMS error (deg or mm)")
    print(st.table())
    return 0


def _plan_angles(args) -> np.ndarray:
    if args.angles_deg is not None:
        return args.angles_deg
    if not 2 <= args.views <= MAX_VIEWS:
        raise ConecalError(f"--views {args.views}: a plan needs at least 2 views (one view does not determine the "
                           f"geometry) and at most {MAX_VIEWS}")
    return np.arange(args.views) * 360.0 / args.views


def _print_search(args, g, pred, c, A, angles_deg) -> None:
    half = args.detector_half_size_mm
    if half is None:
        P = np.array(list(Octahedron(args.delta_mm).points_mm(c, A).values()))
        half = 1.1 * float(np.abs(g.project(P, np.radians(angles_deg))).max())
        print(f"\n(no --detector-half-size-mm: the search keeps every vertex within |u|, |v| <= {half:.1f} mm, "
              "10 % more than this placement uses)")
    ranked = suggest_placement(g, args.delta_mm, args.noise_mm, angles_deg, detector_half_size_mm=half)
    if not ranked:
        print("no placement in the search grid keeps the phantom in the field of view; try a smaller --delta-mm")
        return
    mine = placement_score(pred["crlb_all_views"], g.D_mm)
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


def cmd_plan(args) -> int:
    """Run ``conecal plan``."""
    g = geometry_from_args(args)
    if args.delta_mm <= 0 or args.noise_mm <= 0:
        raise ConecalError("--delta-mm and --noise-mm must be positive")
    angles_deg = _plan_angles(args)
    a1, a2 = args.orientation_deg
    A = orientation_matrix(args)
    c = np.array(args.center_mm)
    pred = predict_accuracy(g, args.delta_mm, c, A, args.noise_mm, angles_deg)
    print(f"planned setup: octahedron Delta = {args.delta_mm:g} mm at {tuple(c.tolist())} mm, orientation "
          f"({a1:g}, {a2:g}) deg, marker noise {args.noise_mm:g} mm, {angles_deg.size} views")
    print(f"  |p0| = {pred['center_norm_mm']:.1f} mm, distance of p0 from the line FP = {pred['distance_to_FP_mm']:.1f} mm")
    print("predicted accuracy (one standard deviation; paper bound for a maximal marker error of 3 sigma):")
    print(format_plan(pred))
    if not args.no_search:
        _print_search(args, g, pred, c, A, angles_deg)
    return 0


def register(sub) -> None:
    """Add ``montecarlo`` and ``plan`` to the subparsers."""
    s = sub.add_parser("montecarlo", help="how marker noise propagates into every parameter (two-view method)",
                       description="Monte Carlo of the two-view method on the section 7 setup.")
    s.add_argument("--noise-mm", type=float_list(None, "--noise-mm"), default="0.005,0.01,0.02,0.05",
                   help="noise levels (comma list, mm)")
    s.add_argument("--trials", type=int_range("--trials", 2, 1_000_000), default=200)
    s.add_argument("--seed", type=seed, default=0)
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_montecarlo)

    s = sub.add_parser("plan", help="predict the accuracy of a planned calibration and suggest a better placement",
                       description="Predict every parameter's accuracy for a planned octahedron calibration: the paper's "
                                   "two-view formulas (first order), the paper's bounds (47)-(57), and the Cramer-Rao bound "
                                   "for two and for all views; then search for a better phantom placement.")
    add_geometry_options(s)
    add_placement_options(s)
    s.add_argument("--noise-mm", type=finite_float("--noise-mm"), default=0.01, help="marker noise, standard deviation (default 0.01)")
    s.add_argument("--views", type=int_range("--views", -2**31, 2**31), default=360, help="number of views over a full turn (default 360)")
    s.add_argument("--angles-deg", type=angles(), help="explicit stage angles instead of --views")
    s.add_argument("--detector-half-size-mm", type=positive_float("--detector-half-size-mm"), help="keep every vertex within this |u|, |v| of R")
    s.add_argument("--no-search", action="store_true", help="skip the placement search")
    s.set_defaults(func=cmd_plan)
