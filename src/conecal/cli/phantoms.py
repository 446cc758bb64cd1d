"""``conecal phantom``: write a phantom description (helix, column, ring, two balls, octahedron)."""

from __future__ import annotations

from pathlib import Path

from conecal.cli.common import int_range, nonnegative_float, positive_float
from conecal.io.jsonfile import write_json_atomic
from conecal.model.designs import DESIGNS, holder

__all__ = ["register", "cmd_phantom"]

DESCRIPTION = """\
Write a phantom description: the "phantom" object of a conecal/scan@1 manifest, in its own file
(conecal simulate-scan --phantom and conecal scan-from --phantom take it). Balls are labelled
b00, b01, ... (the helix and the column from the bottom up). --holder-radius-mm adds the
plastic cylinder the balls sit in, which simulated scans draw as a smooth background."""


def cmd_phantom(args) -> int:
    """Build the design and write it."""
    opts = {"ball_radius_mm": args.ball_radius_mm, "mu_per_mm": args.mu_per_mm}
    if args.design == "helix":
        spec = DESIGNS["helix"](args.n or 12, radius_mm=args.radius_mm, height_mm=args.height_mm, turns=args.turns, **opts)
    elif args.design == "column":
        spec = DESIGNS["column"](args.n or 8, spacing_mm=args.spacing_mm, offset_mm=args.offset_mm, **opts)
    elif args.design == "ring":
        spec = DESIGNS["ring"](args.n or 8, radius_mm=args.radius_mm, **opts)
    elif args.design == "two-balls":
        spec = DESIGNS["two-balls"](distance_mm=args.distance_mm, offset_mm=args.offset_mm, **opts)
    else:
        spec = DESIGNS["octahedron"](delta_mm=args.delta_mm, marker=args.marker, marker_radius_mm=args.ball_radius_mm,
                                     mu_per_mm=args.mu_per_mm)
    if args.holder_radius_mm:
        spec = holder(spec, radius_mm=args.holder_radius_mm, height_mm=args.holder_height_mm or 2 * args.height_mm,
                      mu_per_mm=args.holder_mu_per_mm)
    write_json_atomic(Path(args.output), spec)
    if not args.quiet:
        n = len(spec.get("points_mm", {})) or 6
        print(f"wrote {args.output}: {args.design}, {n} markers")
    return 0


def register(sub) -> None:
    """Add ``phantom`` to the subparsers."""
    s = sub.add_parser("phantom", help="write a phantom description (helix, column, ring, two-balls, octahedron)",
                       description=DESCRIPTION)
    s.add_argument("design", choices=sorted(DESIGNS), help="the phantom's design")
    s.add_argument("-o", "--output", required=True, help="the phantom file (JSON)")
    s.add_argument("--n", type=int_range("--n", 2, 1000), help="number of balls (helix 12, column 8, ring 8)")
    s.add_argument("--radius-mm", type=positive_float("--radius-mm"), default=20.0, help="helix or ring radius (20)")
    s.add_argument("--height-mm", type=positive_float("--height-mm"), default=60.0, help="helix height (60)")
    s.add_argument("--turns", type=positive_float("--turns"), default=1.0, help="helix turns (1)")
    s.add_argument("--spacing-mm", type=positive_float("--spacing-mm"), default=8.0, help="column spacing (8)")
    s.add_argument("--offset-mm", type=nonnegative_float("--offset-mm"), default=15.0,
                   help="column / two balls: distance of their line from the phantom's axis (15)")
    s.add_argument("--distance-mm", type=positive_float("--distance-mm"), default=40.0, help="two balls: distance (40)")
    s.add_argument("--delta-mm", type=positive_float("--delta-mm"), default=40.0, help="octahedron half-diagonal (40)")
    s.add_argument("--marker", choices=("ball", "cone"), default="ball", help="octahedron markers (ball)")
    s.add_argument("--ball-radius-mm", type=positive_float("--ball-radius-mm"), default=1.0, help="ball radius (1)")
    s.add_argument("--mu-per-mm", type=positive_float("--mu-per-mm"), default=0.5, help="ball attenuation (0.5 /mm)")
    s.add_argument("--holder-radius-mm", type=positive_float("--holder-radius-mm"), help="plastic cylinder radius")
    s.add_argument("--holder-height-mm", type=positive_float("--holder-height-mm"), help="its height (2 x --height-mm)")
    s.add_argument("--holder-mu-per-mm", type=positive_float("--holder-mu-per-mm"), default=0.02,
                   help="its attenuation (PMMA: 0.02 /mm)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_phantom)
