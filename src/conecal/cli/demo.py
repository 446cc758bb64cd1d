"""``conecal demo``: the paper's section 7 experiment (:mod:`conecal.report.demo`), printed."""

from __future__ import annotations

from conecal.cli.common import int_range, nonnegative_float, positive_float, seed
from conecal.report.demo import section7_demo, section7_many_seeds

__all__ = ["register", "cmd_demo"]


def cmd_demo(args) -> int:
    """Run ``conecal demo``."""
    if args.seeds > 1:
        blocks = section7_many_seeds(seeds=args.seeds, seed=args.seed, i0=args.i0, progress=not args.quiet)
    else:
        blocks = section7_demo(markers_only=args.markers_only, noise_mm=args.noise_mm, i0=args.i0, seed=args.seed,
                               progress=not args.quiet)
    for block in blocks:
        print(block, flush=True)
    return 0


def register(sub) -> None:
    """Add ``demo`` to the subparsers."""
    s = sub.add_parser("demo", help="the paper's section 7 setup end to end on simulated images (no files needed)",
                       description="Simulate the paper's section 7 scanner and cone images at the octahedron's vertices, "
                                   "detect the apexes (the paper's line fit and conecal's model fit), calibrate, and print "
                                   "true value, estimate and residual for every parameter beside the paper's Tables 1-3.")
    s.add_argument("--markers-only", action="store_true",
                   help="skip the images: simulate marker positions with Gaussian noise (fast)")
    s.add_argument("--noise-mm", type=nonnegative_float("--noise-mm", 10.0), default=0.01,
                   help="with --markers-only: marker noise in mm (default 0.01)")
    s.add_argument("--i0", type=positive_float("--i0", 1e15), default=1e4,
                   help="photons per unattenuated pixel (default 1e4)")
    s.add_argument("--seed", type=seed, default=2019, help="random seed (default 2019)")
    s.add_argument("--seeds", type=int_range("--seeds", 1, 1000), default=1,
                   help="run this many seeds and print the RMS residuals beside the paper's (10 take a few minutes)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=cmd_demo)
