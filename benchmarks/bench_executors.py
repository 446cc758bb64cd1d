"""The per-image stages on a Dask cluster against conecal's own pool, and the cost of one image on one core.

1. A simulated scan of 3600 views (a helix of balls; smaller images than a lab's, see the
   options; pixels of 4 x 4 rays, as the model fit assumes), written to disk image by image as
   rendered (never all in memory), is calibrated by :func:`conecal.calibrate_scan` five times:
   on conecal's pool of two processes, on a Dask ``LocalCluster`` of two worker processes (one
   thread each) with :data:`conecal.parallel.DASK_WORKER_CONFIG`, on the pool, on a
   ``LocalCluster`` with Dask's defaults, and on the pool (each Dask run bracketed by pool runs:
   a shared machine's load drifts), after a warm-up run on the pool that is not counted (at
   commit 5eb1de6 the pool's first run read and found the markers in 11.6 s, its later runs in
   6.1 and 5.3 s, which flattered Dask); each Dask run starts a fresh cluster and warms it with a
   calibration of a 36-view scan, not counted (its workers import conecal and load numba's
   kernels, as a long-lived cluster has and the pool's forked workers inherit; the output gives
   its time, the fresh cluster's extra cost): the wall times per stage,
   the ratio of each Dask run's to its bracketing pool runs' mean, the processor time of the
   workers and of this process (the caller, and a ``LocalCluster``'s scheduler), the workers'
   minor page faults, the peak memory (RSS) of each worker, and whether the geometries agree to
   the last bit.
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
from conecal.parallel import DASK_WORKER_CONFIG, process_pool

TRUTH = ScannerGeometry.from_deg(beta_deg=0.3, gamma_deg=-0.6, source_mm=(250.0, 0.8), detector_ref_mm=(-450.0, 0.4, -0.3))
SETTINGS = ImageSettings(I0=3e4, blur_px=0.6, supersample=4)  # as the model fit assumes (a real pixel)
DETECTOR_MM = 204.8  # the detector's width: the pixels' pitch follows from their number


def simulate(folder: Path, n_px: int, n_views: int, n_balls: int) -> str:
    """A helix scan written to ``folder``; returns its manifest."""
    det = DetectorGrid.centred((n_px, n_px), DETECTOR_MM / n_px)
    spec = helix(n_balls, radius_mm=12.0, height_mm=40.0, ball_radius_mm=max(0.5, 2.0 * DETECTOR_MM / n_px))
    return simulate_phantom_scan(folder, TRUTH, det, spec, (0.6, -0.4, 0.3), np.eye(3),
                                 np.arange(n_views) * 360.0 / n_views, settings=SETTINGS, seed=7, workers=2)["manifest"]


def _state() -> tuple:
    """This process's pid, peak resident memory (MB), processor time (s, user and system), minor page faults and
    resident memory now (MB); run in a worker, the worker's.

    The peak is the kernel's high-water mark of this process image (``VmHWM``), not ``ru_maxrss``: a
    spawned worker (a Dask nanny's: fork, then exec) inherits in ``ru_maxrss`` the resident memory
    of the process it was forked from, here this benchmark's (400-600 MB by then)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    status = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    mb = {k: int(status[k].split()[0]) / 1024.0 for k in ("VmHWM", "VmRSS")}
    return os.getpid(), mb["VmHWM"], r.ru_utime + r.ru_stime, r.ru_minflt, mb["VmRSS"]


def _slow_state(_):
    time.sleep(0.05)  # long enough for the other worker to take the next task
    return _state()


def pool_state(pool, n_workers: int) -> dict:
    """pid -> (peak RSS in MB, processor time in s, minor faults, RSS now in MB) of each of a pool's workers, asked
    until every one answered."""
    seen: dict = {}
    while len(seen) < n_workers:
        for pid, *rest in pool.map(_slow_state, range(4 * n_workers)):
            seen[pid] = rest
    return seen


def _run(manifest: str, executor, state) -> dict:
    """One calibration on ``executor``: its result, wall time, this process's processor time, and what its
    workers used (``state()`` before and after: pid -> (peak MB, processor s, faults))."""
    before = state()
    t0, c0 = time.perf_counter(), time.process_time()
    cal = calibrate_scan(manifest, executor=executor, progress=False)
    wall, caller = time.perf_counter() - t0, time.process_time() - c0
    after = state()
    return {"cal": cal, "wall": wall, "caller": caller, "cpu": sum(after[p][1] - before[p][1] for p in after),
            "faults": sum(after[p][2] - before[p][2] for p in after), "peak": sorted(v[0] for v in after.values()),
            "now": sorted(v[3] for v in after.values())}


def _dask_run(manifest: str, config: dict, warm_manifest: str) -> dict:
    """One calibration on a fresh LocalCluster of two worker processes (one thread each) under ``config``, after
    a warm-up calibration of the small scan ``warm_manifest`` on it (not counted: the workers' imports and numba's
    kernels, which a long-lived cluster has, and the pool's forked workers inherit)."""
    import dask
    import distributed

    t0 = time.perf_counter()
    with dask.config.set(config), distributed.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None, silence_logs=40) as cluster, \
            distributed.Client(cluster) as client:
        start = time.perf_counter() - t0
        t1 = time.perf_counter()
        calibrate_scan(warm_manifest, executor=client.get_executor(), progress=False)
        warm = time.perf_counter() - t1
        out = _run(manifest, client.get_executor(), lambda: {p: rest for p, *rest in client.run(_state).values()})
    return {**out, "start": start, "warm": warm}


def executors(manifest: str, n_views: int, warm_manifest: str) -> None:
    """Part 1: the same scan on conecal's pool, on a LocalCluster with :data:`DASK_WORKER_CONFIG`, on the pool, on a
    LocalCluster with Dask's defaults, on the pool (each Dask run bracketed by pool runs: on a shared machine the
    load drifts), after a warm-up run on the pool, not counted. The tuned cluster comes first: a cluster's nanny
    leaves ``MALLOC_TRIM_THRESHOLD_`` in this process's environment, which every later cluster's workers inherit."""
    runs, names = [], ["pool", "Dask tuned", "pool", "Dask default", "pool"]
    with process_pool(2) as pool:
        warm = _run(manifest, pool, lambda: pool_state(pool, 2))
        print(f"  a warm-up run on the pool first, not counted: {warm['wall']:.2f} s (read_find "
              f"{warm['cal'].seconds['read_find']:.2f} s, localise {warm['cal'].seconds['localise']:.2f} s); each "
              "Dask run below on a fresh cluster, warmed by a calibration of a 36-view scan (not counted)")
        for name in names:
            if name == "pool":
                runs.append(_run(manifest, pool, lambda: pool_state(pool, 2)))
            else:
                runs.append(_dask_run(manifest, DASK_WORKER_CONFIG if name == "Dask tuned" else {}, warm_manifest))
    _table(names, runs, n_views)


def _table(names: list, runs: list, n_views: int) -> None:
    """Print the runs: stage times, totals, the ratios, processor time, page faults, memory, the geometry."""
    print("  " + f"{'stage':24s}" + "".join(f"{n:>13s}" for n in names))
    for k in runs[0]["cal"].seconds:
        print("  " + f"{k:24s}" + "".join(f"{r['cal'].seconds[k]:13.2f}" for r in runs))
    print("  " + f"{'total':24s}" + "".join(f"{r['wall']:13.2f}" for r in runs))
    print("  " + f"{'workers processor (s)':24s}" + "".join(f"{r['cpu']:13.1f}" for r in runs))
    print("  " + f"{'caller processor (s)':24s}" + "".join(f"{r['caller']:13.1f}" for r in runs))
    print("  " + f"{'workers page faults':24s}" + "".join(f"{r['faults'] / 1e3:12.0f}k" for r in runs))
    for key, what in (("peak", "peak RSS per worker (MB)"), ("now", "RSS after, per worker")):
        print("  " + f"{what:24s}" + "".join(f"{'/'.join(f'{x:.0f}' for x in r[key]):>13s}" for r in runs))
    for k in (1, 3):
        mean = (runs[k - 1]["wall"] + runs[k + 1]["wall"]) / 2
        cpu = (runs[k - 1]["cpu"] + runs[k + 1]["cpu"]) / 2
        print(f"  {names[k]} / pool = {runs[k]['wall'] / mean:.3f} wall (the bracketing pool runs' mean; goal <= 1.2), "
              f"{runs[k]['cpu'] / cpu:.3f} workers' processor time; the cluster's start (not counted) "
              f"{runs[k]['start']:.1f} s, its warm-up calibration of 36 views (not counted) {runs[k]['warm']:.1f} s")
    print(f"  this process's peak RSS {_state()[1]:.0f} MB")
    ours = runs[0]["cal"]
    same = all(np.array_equal(np.asarray(ours.geometry.omega), np.asarray(r["cal"].geometry.omega)) for r in runs)
    n = sum(len(v.markers) for v in ours.measurements.views)
    print(f"  {n} markers in {len(ours.measurements.views)} of {n_views} views; the same geometry from the "
          f"{len(runs)} runs, to the last bit: {same}; D error {ours.geometry.D_mm - TRUTH.D_mm:+.4f} mm "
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
        executors(manifest, args.views, simulate(Path(tmp) / "warm_cluster", args.pixels, 36, args.balls))
        print("\n== one core, per image (so N images on M cores: N x per image / M + per scan)")
        calibrate_scan(simulate(Path(tmp) / "warm", 256, 12, 12), workers=1, progress=False)  # numba's kernels loaded
        for n_px in (1024, 2048):
            one_core(Path(tmp), n_px)


if __name__ == "__main__":
    main()
