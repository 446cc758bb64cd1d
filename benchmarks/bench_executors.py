"""The per-image stages on a Dask cluster against conecal's own pool, and the cost of one image on one core.

1. A simulated scan of 3600 views (a helix of balls; smaller images than a lab's, see the
   options), written to disk image by image as rendered (never all in memory), is calibrated
   by :func:`conecal.calibrate_scan` on conecal's pool of two processes, on a Dask
   ``LocalCluster`` of two worker processes (one thread each), and on the pool again (the pool
   runs bracket the Dask run: a shared machine's load drifts): the wall times, the ratio of
   Dask's to the pool's mean, the peak memory (RSS) of each worker, and whether the geometries
   agree to the last bit.
2. Scans of 1024 x 1024 and 2048 x 2048 images (12 views, 12 balls) calibrated on one core:
   the time per image of the per-image stages (read and find, model fit) and the time of the
   per-scan stages (track and label, calibrations), so that the cost of N images on M
   cores reads off as ``N * per_image / M + per_scan``.

    python benchmarks/bench_executors.py                   # as stored in docs/benchmarks/executors.txt
                                                           # (3600 views of 128 x 128, 4 balls: a shared 2-core machine)
    python benchmarks/bench_executors.py --views 360       # quicker
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import resource
import tempfile
import time

import numpy as np
from provenance import describe

from conecal.calibration.scan_calibration import calibrate_scan
from conecal.imaging.simulate import simulate_phantom_scan
from conecal.model.designs import helix
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.markers import ImageSettings
from conecal.parallel import process_pool

TRUTH = ScannerGeometry.from_deg(beta_deg=0.3, gamma_deg=-0.6, source_mm=(250.0, 0.8), detector_ref_mm=(-450.0, 0.4, -0.3))
SETTINGS = ImageSettings(I0=3e4, blur_px=0.6, supersample=1)
DETECTOR_MM = 204.8  # the detector's width: the pixels' pitch follows from their number


def simulate(folder: Path, n_px: int, n_views: int, n_balls: int) -> str:
    """A helix scan written to ``folder``; returns its manifest."""
    det = DetectorGrid.centred((n_px, n_px), DETECTOR_MM / n_px)
    spec = helix(n_balls, radius_mm=12.0, height_mm=40.0, ball_radius_mm=max(0.5, 2.0 * DETECTOR_MM / n_px))
    return simulate_phantom_scan(folder, TRUTH, det, spec, (0.6, -0.4, 0.3), np.eye(3),
                                 np.arange(n_views) * 360.0 / n_views, settings=SETTINGS, seed=7, workers=2)["manifest"]


def _peak_rss_mb() -> float:
    """This process's peak resident memory (MB); run in a worker, the worker's."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_s() -> float:
    """The processor time this process has used (s), user and system: a worker's, run in one."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _pid_peak_cpu(_):
    time.sleep(0.05)  # long enough for the other worker to take the next task
    return os.getpid(), _peak_rss_mb(), _cpu_s()


def pool_state(pool, n_workers: int) -> dict:
    """pid -> (peak RSS in MB, processor time in s) of each of a pool's workers, asked until every one answered."""
    seen: dict = {}
    while len(seen) < n_workers:
        for pid, mb, cpu in pool.map(_pid_peak_cpu, range(4 * n_workers)):
            seen[pid] = (mb, cpu)
    return seen


def executors(manifest: str, n_views: int) -> None:
    """Part 1: the same scan on conecal's pool, on a Dask LocalCluster, and on the pool again (the two pool runs
    bracket the Dask run in time: on a shared machine the load drifts)."""
    import distributed

    with process_pool(2) as pool:
        cpu0 = sum(c for _, c in pool_state(pool, 2).values())
        t0 = time.perf_counter()
        ours = calibrate_scan(manifest, executor=pool, progress=False)
        t_pool = [time.perf_counter() - t0]
        cpu1 = sum(c for _, c in pool_state(pool, 2).values())
        t0 = time.perf_counter()
        with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None,
                                      silence_logs=40) as cluster, distributed.Client(cluster) as client:
            t_start = time.perf_counter() - t0
            dcpu0 = sum(client.run(_cpu_s).values())
            t0 = time.perf_counter()
            dask = calibrate_scan(manifest, executor=client.get_executor(), progress=False)
            t_dask = time.perf_counter() - t0
            dcpu = sum(client.run(_cpu_s).values()) - dcpu0
            peaks_dask = sorted(client.run(_peak_rss_mb).values())
        t0 = time.perf_counter()
        again = calibrate_scan(manifest, executor=pool, progress=False)
        t_pool.append(time.perf_counter() - t0)
        state = pool_state(pool, 2)
        cpu2 = sum(c for _, c in state.values())
        peaks_pool = [mb for mb, _ in state.values()]
    same = all(np.array_equal(np.asarray(ours.geometry.omega), np.asarray(x.geometry.omega)) for x in (dask, again))
    print(f"  {'stage':24s} {'pool (s)':>9s} {'Dask (s)':>9s} {'pool (s)':>9s}")
    for k in ours.seconds:
        print(f"  {k:24s} {ours.seconds[k]:9.2f} {dask.seconds[k]:9.2f} {again.seconds[k]:9.2f}")
    mean_pool = sum(t_pool) / 2
    print(f"  {'total':24s} {t_pool[0]:9.2f} {t_dask:9.2f} {t_pool[1]:9.2f}   Dask / pool = {t_dask / mean_pool:.3f} "
          "(the pool's mean; goal <= 1.2)")
    print(f"  the workers' processor time: pool {cpu1 - cpu0:.1f} s, Dask {dcpu:.1f} s, pool {cpu2 - cpu1:.1f} s "
          "(the work done, whatever the machine's load)")
    print(f"  the cluster's start (not counted): {t_start:.1f} s")
    print(f"  peak memory per worker (RSS): pool {', '.join(f'{x:.0f}' for x in peaks_pool)} MB; "
          f"Dask {', '.join(f'{x:.0f}' for x in peaks_dask)} MB; this process {_peak_rss_mb():.0f} MB")
    n = sum(len(v.markers) for v in ours.measurements.views)
    print(f"  {n} markers in {len(ours.measurements.views)} of {n_views} views; the same geometry from the three runs, "
          f"to the last bit: {same}; D error {ours.geometry.D_mm - TRUTH.D_mm:+.4f} mm "
          f"(std {ours.result.std['sdd_mm']:.4f} mm)")


def one_core(folder: Path, n_px: int) -> None:
    """Part 2: the time per image on one core."""
    views, balls = 12, 12
    manifest = simulate(folder / f"px{n_px}", n_px, views, balls)
    cal = calibrate_scan(manifest, workers=1, progress=False)
    s = cal.seconds
    per_image = (s["read_find"] + s["localise"]) / views
    per_scan = s["track_label"] + s["calibrate_first"] + s["calibrate"]
    print(f"  {n_px} x {n_px} ({balls} balls, {views} views): {per_image:.3f} s per image (read + find "
          f"{s['read_find'] / views:.3f} s, model fit {s['localise'] / views:.3f} s = "
          f"{s['localise'] / (views * balls) * 1e3:.1f} ms per marker); per scan {per_scan:.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=3600)
    ap.add_argument("--pixels", type=int, default=128, help="image side of the many-view scan (default 128)")
    ap.add_argument("--balls", type=int, default=4)
    args = ap.parse_args()
    print(describe())
    with tempfile.TemporaryDirectory(prefix="conecal-bench-") as tmp:
        t0 = time.perf_counter()
        manifest = simulate(Path(tmp) / "many", args.pixels, args.views, args.balls)
        print(f"\n== {args.views} views of {args.pixels} x {args.pixels} pixels, {args.balls} balls, two workers "
              f"(simulation {time.perf_counter() - t0:.0f} s, not counted)")
        executors(manifest, args.views)
        print("\n== one core, per image (so N images on M cores: N x per image / M + per scan)")
        calibrate_scan(simulate(Path(tmp) / "warm", 256, 12, 12), workers=1, progress=False)  # numba's kernels loaded
        for n_px in (1024, 2048):
            one_core(Path(tmp), n_px)


if __name__ == "__main__":
    main()
