"""A phantom whose coordinates are not known: a column of balls, beta free and beta held.

The section 7 scanner, 360 views over a full turn, Gaussian marker noise 0.005 mm; a column of
8 balls on a line parallel to the rotation axis at 15 mm from it, 6 mm apart (z = -21 ... 21 mm);
the one scale: the distance of the end balls (42 mm). Over ``--seeds`` noise seeds: the std the
fit reports (mean over the seeds) beside the Monte Carlo spread of its estimates, and the time
per fit; then corr(beta, Pv) for other point sets and the column with beta held off the truth.
Output: docs/benchmarks/unknown_points.txt.

Run: python benchmarks/bench_unknown_points.py [--seeds 20]
"""

import argparse
import math
import time

import numpy as np

from provenance import describe

from conecal.calibration.pipeline import calibrate_best
from conecal.measurements import simulate_markers
from conecal.model.parameters import std_by_parameter
from conecal.model.phantoms import PointSet, UnknownPointSet
from conecal.model.section7 import section7_geometry

ROWS = ("beta_deg", "gamma_deg", "Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm")


def column(n=8, radius=15.0, azimuth=0.3, z_first=-21.0, step=6.0):
    return {f"b{k}": np.array([radius * math.cos(azimuth), radius * math.sin(azimuth), z_first + step * k])
            for k in range(n)}


def study(seeds):
    g = section7_geometry()
    pts = column()
    a, b = "b0", "b7"
    ph = UnknownPointSet({"distance_mm": float(np.linalg.norm(pts[a] - pts[b])), "labels": [a, b]}, labels=list(pts))
    truth = g.parameters()
    truth["source_axis_mm"] = math.hypot(*g.source_mm[:2])
    out = {}
    for case, kw in (("beta free", {}), ("beta held", dict(fixed=("beta_rad",), fixed_values={"beta_rad": g.beta_rad}))):
        est, std, times = [], [], []
        for seed in range(seeds):
            m = simulate_markers(g, ph, pts, np.arange(0, 360, 1.0), noise_mm=0.005, rng=100 + seed)
            t0 = time.process_time()
            r = calibrate_best(m, **kw)
            times.append(time.process_time() - t0)
            p = r.geometry.parameters()
            s = std_by_parameter(r.std)
            F = np.asarray(r.geometry.source_mm[:2])
            p["source_axis_mm"] = float(np.hypot(*F))
            # its std to first order; the Fx-Fy covariance enters with weight Fy / |F| ~ 0.01, left out
            s["source_axis_mm"] = float(np.hypot(F[0] * s["Fx_mm"], F[1] * s["Fy_mm"]) / p["source_axis_mm"])
            est.append({k: p[k] - truth[k] for k in (*ROWS, "source_axis_mm")})
            std.append(s)
        out[case] = (est, std, times)
    return out


def _corr_beta_pv(r):
    order, C = r.correlation["order"], np.asarray(r.correlation["matrix"], dtype=float)
    return float(C[order.index("beta_deg"), order.index("Pv_mm")])


def degeneracy():
    """corr(beta, Pv) and the std of beta and Pv for other point sets (one seed each), and the
    column with beta held 0.1 deg off the truth (the mean error over 5 seeds)."""
    g = section7_geometry()
    rng = np.random.default_rng(7)
    helix = {f"h{k}": np.array([15.0 * math.cos(0.6 * k), 15.0 * math.sin(0.6 * k), -22.0 + 4.0 * k])
             for k in range(12)}
    cloud = {f"c{k}": p for k, p in enumerate(rng.uniform(-20.0, 20.0, (12, 3)))}
    two = {"a": np.array([15.0, 3.0, -15.0]), "b": np.array([15.0, 3.0, 15.0])}
    sa = {"source_axis_mm": float(np.hypot(*g.source_mm[:2]))}
    col = column()
    cases = [("column, unknown", UnknownPointSet({"distance_mm": 42.0, "labels": ["b0", "b7"]}, labels=list(col)), col),
             ("helix of 12, unknown", UnknownPointSet(sa, labels=list(helix)), helix),
             ("helix of 12, known", PointSet(helix), helix),
             ("cloud of 12 in a 40 mm cube, unknown", UnknownPointSet(sa, labels=list(cloud)), cloud),
             ("two balls, known", PointSet(two), two),
             ("two balls, unknown, their distance", UnknownPointSet({"distance_mm": 30.0, "labels": ["a", "b"]},
                                                                    labels=["a", "b"]), two)]
    print("\nbeta free, 360 views, noise 0.005 mm, one seed each:")
    print(f"{'points':>38s} {'corr(beta, Pv)':>15s} {'std beta (deg)':>15s} {'std Pv (mm)':>12s}")
    for name, ph, pts in cases:
        r = calibrate_best(simulate_markers(g, ph, pts, np.arange(0, 360, 1.0), noise_mm=0.005, rng=200))
        s = std_by_parameter(r.std)
        print(f"{name:>38s} {_corr_beta_pv(r):15.6f} {s['beta_deg']:15.2g} {s['Pv_mm']:12.2g}")
    ph = cases[0][1]
    err = []
    for seed in range(5):
        m = simulate_markers(g, ph, col, np.arange(0, 360, 1.0), noise_mm=0.005, rng=300 + seed)
        r = calibrate_best(m, fixed=("beta_rad",), fixed_values={"beta_rad": g.beta_rad + math.radians(0.1)})
        p, t = r.geometry.parameters(), g.parameters()
        err.append([p[k] - t[k] for k in ("Pv_mm", "D_mm", "Pu_mm", "Fx_mm")])
    e = np.mean(err, 0)
    print(f"column, beta held 0.1 deg off the truth (mean error over 5 seeds): Pv {e[0]:+.3f} mm, D {e[1]:+.4f} mm, "
          f"Pu {e[2]:+.4f} mm, Fx {e[3]:+.4f} mm")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    a = ap.parse_args()
    print("bench_unknown_points.py:", describe())
    out = study(a.seeds)
    print(f"column of 8 balls (15 mm from the axis, 6 mm apart), coordinates unknown, scale: the end balls' distance; "
          f"360 views, noise 0.005 mm, {a.seeds} seeds")
    print(f"{'parameter':>16s} " + " ".join(f"{c + ': ' + w:>22s}" for c in out for w in ("reported std", "MC")))
    for k in (*ROWS, "source_axis_mm"):
        cells = []
        for case, (est, std, _) in out.items():
            sd = float(np.mean([s[k] for s in std]))
            mc = float(np.std([e[k] for e in est], ddof=1)) if len(est) > 1 else float("nan")
            held = not (math.isfinite(sd) and sd > 0)  # a held parameter has no std
            cells += ["held" if held else f"{sd:.2g}", "held" if held else f"{mc:.2g}"]
        print(f"{k:>16s} " + " ".join(f"{c:>22s}" for c in cells))
    for case, (_, _, times) in out.items():
        print(f"time per fit, {case}: {np.median(times):.1f} s (median CPU, {min(times):.1f}-{max(times):.1f} s)")
    degeneracy()


if __name__ == "__main__":
    main()
