"""Solve time per view and per calibration of the analytic methods (prints a table).

Run: python benchmarks/bench_solve.py
"""

import time

import numpy as np
from provenance import describe

from conecal.model.phantoms import Octahedron, PointPhantom
from conecal.model.geometry import ScannerGeometry
from conecal.measurements import simulate_markers
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.calibration.analytic import calibrate, single_view_pose, view_coefficients


def best_time(fn, repeat=5, number=200):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return min(times)


def main():
    print("bench_solve.py:", describe())
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    m2 = simulate_markers(g, ph, ph.points_mm(c, A), [0, 180], noise_mm=0.01, rng=0)
    m36 = simulate_markers(g, ph, ph.points_mm(c, A), np.arange(0, 360, 10.0), noise_mm=0.01, rng=0)
    g0 = ScannerGeometry.from_deg(beta_deg=0, gamma_deg=4, source_mm=(101, 1), detector_ref_mm=(-50, 0, 0))
    pp = PointPhantom(40.0)
    p4 = simulate_markers(g0, pp, pp.points_mm(10, 0.3), [0, 90, 180, 270], noise_mm=0.01, rng=0)
    p36 = simulate_markers(g0, pp, pp.points_mm(10, 0.3), np.arange(0, 360, 10.0), noise_mm=0.01, rng=0)
    rows = [
        ("one view: coefficients (eqs. 34-37) + pose (12-15, 25)", lambda: single_view_pose(view_coefficients(ph, m2.views[0])), 1),
        ("two-view calibration, 2 views (incl. residuals)", lambda: calibrate(m2), 2),
        ("two-view calibration, 36 views = 18 pairs", lambda: calibrate(m36), 36),
        ("beta-zero, 4 views (eqs. 38-45)", lambda: calibrate(p4), 4),
        ("beta-zero, 36 views (eq. 46 fit)", lambda: calibrate(p36), 36),
    ]
    print(f"{'task':58s} {'per call (ms)':>14s} {'per view (ms)':>14s}")
    for name, fn, nv in rows:
        t = best_time(fn, number=50)
        print(f"{name:58s} {t * 1e3:14.3f} {t * 1e3 / nv:14.3f}")


if __name__ == "__main__":
    main()
