"""Object scans: the consistency cost along one parameter at a time, everything else at the truth.

Why conecal holds Pv and beta by default, and what FDK's filter direction and one iterative-FDK step do: if the cost's optimum
along a parameter lies away from the truth by more than the data's noise allows, fitting it
makes the geometry worse. For each parameter the script prints the cost's rise (RMS of data
minus reprojection, times 1e4) at a few offsets from the truth and the vertex of the parabola
through them: the offset where the cost is lowest.

    python benchmarks/bench_object_cost.py
"""

from __future__ import annotations

import math

import numpy as np

from bench_object_scan import simulate
from conecal.calibration.object_scan_cost import build_level, geometry_of_search, residual, search_start
from conecal.imaging.objects import random_object
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import OMEGA_NAMES
from provenance import describe

SEARCH = ("beta_rad", "gamma_rad", "uc_mm", "vc_mm")


def scan_cost(y, angles, det, truth, f, steps, z_oversample, corrections=1, filter_along="canonical", vc_off=0.7):
    om = {k: float(v) for k, v in zip(OMEGA_NAMES, truth.omega)}
    x0 = search_start(om, SEARCH)
    lv = build_level(y, det, geometry_of_search(om, SEARCH, x0 + [0, 0, 0, vc_off]), np.radians(angles), f, 60, z_oversample)
    lv.corrections, lv.filter_along = corrections, filter_along

    def cost(x):
        r = residual(lv, geometry_of_search(om, SEARCH, x))
        return float(np.sqrt(np.mean(r[:, lv.mask > 0] ** 2)))

    c0 = cost(x0)
    for name, (offsets, unit, scale) in steps.items():
        i = SEARCH.index(name)
        rise = []
        for d in offsets:
            x = x0.copy()
            x[i] += d * scale
            rise.append((cost(x) - c0) * 1e4)
        a, b, _ = np.polyfit(np.r_[offsets, 0.0], np.r_[rise, 0.0], 2)
        print(f"  {name:9s} offsets {offsets} {unit}: cost rise x 1e4 {np.round(rise, 3).tolist()}; "
              f"lowest at {-b / (2 * a):+.3f} {unit}, curvature {a:.3g}" if a > 0
              else f"  {name}: no minimum near the truth")


def main():
    print("$ python benchmarks/bench_object_cost.py")
    print(describe())
    angles = np.arange(180) * 2.0
    det = DetectorGrid.centred((256, 256), 0.4)
    truth = ScannerGeometry.from_omega(beta_rad=math.radians(-0.7), gamma_rad=math.radians(0.8), Fx_mm=300,
                                       Fy_mm=1.5, D_mm=600, Pu_mm=1.2, Pv_mm=-0.9)
    y = simulate(truth, det, random_object(22.0, 30.0, seed=1), angles, np.random.default_rng(0))
    print("\n== full fan, 180 views of 256 x 256, level 1/4 (1.6 mm pixels), the level built 0.7 mm off in vc")
    scan_cost(y, angles, det, truth, 4, {"vc_mm": ([-2.0, -0.5, 0.5, 2.0], "mm", 1.0),
                                         "beta_rad": ([-2.0, 2.0], "deg", math.pi / 180)}, 4)
    half = ScannerGeometry.from_omega(beta_rad=math.radians(-0.7), gamma_rad=math.radians(0.8), Fx_mm=300,
                                      Fy_mm=1.0, D_mm=600, Pu_mm=-30.0, Pv_mm=-0.9)
    det_h = DetectorGrid.centred((48, 64), 1.6)
    angles_h = np.arange(120) * 3.0
    y_h = simulate(half, det_h, random_object(35.0, 18.0, seed=6), angles_h, np.random.default_rng(7))
    print("\n== half fan (axis 14 px from the left edge), 120 views of 48 x 64, 1.6 mm pixels, full resolution")
    scan_cost(y_h, angles_h, det_h, half, 1, {"gamma_rad": ([-0.8, -0.4, 0.4, 0.8], "deg", math.pi / 180)}, 1)
    # what the filter's direction and the iterative-FDK step each do, on a noise-free half-fan scan
    n = 96
    det_n = DetectorGrid.centred((n, n), 0.4 * 256 / n)
    width = n * det_n.pitch_col
    fov = 0.25 * width
    half_n = ScannerGeometry.from_omega(beta_rad=math.radians(-0.5), gamma_rad=math.radians(0.8), Fx_mm=300,
                                        Fy_mm=1.0, D_mm=600, Pu_mm=-0.4 * width, Pv_mm=-0.9)
    angles_n = np.arange(180) * 2.0
    y_n = simulate(half_n, det_n, random_object(1.6 * fov, 1.2 * fov, seed=0), angles_n, np.random.default_rng(0), I0=1e9)
    for corrections, along, what in ((0, "rows", "FDK filtering along the detector's rows, no correction step"),
                                     (0, "canonical", "the filter along the canonical rows, no correction step"),
                                     (1, "canonical", "the filter along the canonical rows and one iterative-FDK step")):
        print(f"\n== half fan, 180 views of {n} x {n}, {det_n.pitch_col:.2f} mm pixels, no noise, true gamma 0.8 deg: "
              f"{what}")
        scan_cost(y_n, angles_n, det_n, half_n, 1, {"gamma_rad": ([-0.6, 0.6], "deg", math.pi / 180),
                                                    "uc_mm": ([-0.5, 0.5], "px", det_n.pitch_col)}, 1,
                  corrections=corrections, filter_along=along, vc_off=0.0)


if __name__ == "__main__":
    main()
