"""Reconstruction time and memory on this machine: RTK analytic projections + CPU FDK.

Run: python benchmarks/bench_reconstruct.py [--sizes 128,256]
Each size runs in its own process, so the peak memory (max RSS) is that size's own.
"""

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
import numpy as np
from conecal.model.detector import DetectorGrid
from conecal.toolkits.reconstruct import reconstruction_check
from conecal.model.section7 import section7_geometry
n = int(sys.argv[1])
det = DetectorGrid.centred((int(1.5 * n), int(1.5 * n)), 153.6 / int(1.5 * n))
angles = np.arange(0, 360, 360.0 / max(180, n))
from conecal.toolkits._itk import load_itk_rtk
load_itk_rtk()
reconstruction_check(section7_geometry(), DetectorGrid.centred((16, 16), 9.6), angles[:4], size=8)  # warm-up: lazy loading
t = time.perf_counter()
chk = reconstruction_check(section7_geometry(), det, angles, size=n)
total = time.perf_counter() - t
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"size": n, "views": len(angles), "detector": det.shape, "seconds": chk.seconds, "total_s": total,
                  "max_rss_mb": rss, "rmse": chk.rmse}))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="128,256")
    args = ap.parse_args()
    print(f"{'size':>6s} {'views':>6s} {'detector':>10s} {'projections s':>14s} {'FDK s (one)':>12s} {'total s':>8s} "
          f"{'peak RSS MB':>12s}")
    for n in (int(x) for x in args.sizes.split(",")):
        out = subprocess.run([sys.executable, "-c", CHILD, str(n)], capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        det = f"{r['detector'][0]}x{r['detector'][1]}"
        print(f"{n:6d} {r['views']:6d} {det:>10s} {r['seconds']['projections']:14.2f} "
              f"{r['seconds']['fdk_perfect']:12.2f} {r['total_s']:8.2f} {r['max_rss_mb']:12.0f}")


if __name__ == "__main__":
    main()
