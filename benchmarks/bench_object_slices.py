"""Why an offset detector's reconstructions have slices half a pixel high: the cost along gamma on a Shepp-Logan
half fan, with slices a pixel and half a pixel high, on the coarse and the fine level.

The scan is the one of ``bench_object_chain.py`` (``conecal simulate-scan --object shepp-logan``, 180 views of
256 x 256, 0.4 mm pixels, the axis 30 % of the width from the left edge, Poisson noise at I0 = 1e4). Everything
but gamma is the truth's (beta too, or beta 0.5 deg off as the chain's nominal holds it); the cost is
``sum r^2`` with the residual of ``conecal.calibration.object_scan_cost.residual``.

    python benchmarks/bench_object_slices.py
"""

from __future__ import annotations

import math
from pathlib import Path
import tempfile
import time

import numpy as np

from conecal.calibration.object_scan_cost import build_level, geometry_of_search, residual, search_start
from conecal.imaging.projections import scan_line_integrals
from conecal.io.scan import load_scan
from conecal.model.parameters import OMEGA_NAMES
from bench_object_chain import TRUTH, simulate_chain_scan
from provenance import describe

NAMES = ("gamma_rad", "uc_mm", "vc_mm", "beta_rad")


def profile(images, angles, det, truth, f, corrections, z_oversample, offsets_deg, dbeta_deg=0.0):
    om = {k: float(v) for k, v in zip(OMEGA_NAMES, truth.omega)}
    x0 = search_start(om, NAMES)
    x0[3] += math.radians(dbeta_deg)
    lv = build_level(images, det, truth, np.radians(angles), f, 60, z_oversample=z_oversample)
    lv.corrections = corrections
    costs = []
    for d in offsets_deg:
        x = x0.copy()
        x[0] += math.radians(d)
        r = residual(lv, geometry_of_search(om, NAMES, x))
        costs.append(float(np.sum(r * r)))
    c = np.array(costs)
    i = int(np.argmin(c))
    if 0 < i < len(c) - 1:  # the vertex of the parabola through the lowest point and its neighbours
        a, b, e = c[i - 1], c[i], c[i + 1]
        h = offsets_deg[i + 1] - offsets_deg[i]
        vertex = f"{offsets_deg[i] + 0.5 * h * (a - e) / (a - 2 * b + e):+.3f} deg"
    else:
        vertex = "none inside the range (lowest at its end)"
    return lv.volume.shape, costs, vertex


def main() -> None:
    print("$ python benchmarks/bench_object_slices.py")
    print(describe())
    truth = TRUTH
    with tempfile.TemporaryDirectory(prefix="conecal-slices-") as tmp:
        scan = load_scan(simulate_chain_scan(Path(tmp)))
        images, angles = scan_line_integrals(scan)
    det = scan.detector
    coarse = [-1.2, -0.9, -0.6, -0.3, 0.0, 0.3, 0.6]
    fine = [-0.6, -0.4, -0.2, 0.0, 0.2, 0.4]
    print("\nthe cost along gamma (offset from the truth, deg), everything else the truth's")
    print("level (pixel)   steps  slices per pixel  beta   volume            vertex of the lowest three      costs")
    for f, corr, zo, db, offs in ((4, 1, 1, 0.0, coarse), (4, 3, 1, 0.0, coarse), (4, 1, 2, 0.0, coarse),
                                  (4, 3, 2, 0.0, coarse), (2, 3, 1, 0.0, fine), (2, 3, 2, 0.0, fine),
                                  (2, 1, 2, 0.0, fine), (2, 3, 2, 0.5, fine)):
        t0 = time.perf_counter()
        shape, costs, vertex = profile(images, angles, det, truth, f, corr, zo, offs, db)
        print(f"1/{f} ({0.4 * f:.1f} mm)    {corr}      {zo}                 {'+0.5' if db else 'true'}  "
              f"{str(shape):17s} {vertex:31s} " + " ".join(f"{d:+.1f}:{c:.5g}" for d, c in zip(offs, costs))
              + f"   ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
