"""From images to geometry on a lab's phantom: a helix of 12 steel balls, 36 and 360 views of 1024 x 1024.

Prints, for each number of views: the wall time of each stage (read and find, track, label,
first calibration, localisation with the model fit, final calibration), the time per marker,
the localisation RMS against its Cramer-Rao bound, and the geometry errors against the truth
beside the reported standard deviations. The simulation itself is not timed.

    python benchmarks/bench_scan.py                 # 36 and 360 views
    python benchmarks/bench_scan.py --views 36      # one case
    python benchmarks/bench_scan.py --holder        # the balls in a plastic cylinder
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
import tempfile
import time

import numpy as np
from provenance import describe

from conecal.calibration.from_images import detect_scan
from conecal.calibration.pipeline import calibrate_best
from conecal.imaging.localise import marker_crlb
from conecal.imaging.simulate import simulate_phantom_scan
from conecal.io.scan import load_scan
from conecal.model.designs import helix, holder
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.markers import ImageSettings
from conecal.model.parameters import std_by_parameter
from conecal.parallel import default_workers

TRUTH = ScannerGeometry.from_deg(beta_deg=0.3, gamma_deg=-0.6, source_mm=(250.0, 0.8), detector_ref_mm=(-450.0, 0.4, -0.3))
SETTINGS = ImageSettings(I0=3e4, blur_px=0.6, supersample=2)
SHOWN = ("beta_deg", "gamma_deg", "Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm")


def _cpu_seconds() -> np.ndarray:
    """Processor time (user + system) of this process and of its finished children (the pool's workers)."""
    t = os.times()
    return np.array([t.user + t.system, t.children_user + t.children_system])


def run(n_views: int, folder: Path, with_holder: bool, workers: int) -> None:
    det = DetectorGrid.centred((1024, 1024), 0.2)
    spec = helix(12, radius_mm=12.0, height_mm=40.0, ball_radius_mm=0.5)
    if with_holder:
        spec = holder(spec, radius_mm=16.0, height_mm=50.0)
    scan_dir = folder / f"helix{n_views}"
    t0 = time.perf_counter()
    truth = simulate_phantom_scan(scan_dir, TRUTH, det, spec, (0.6, -0.4, 0.3), np.eye(3),
                                  np.arange(n_views) * 360.0 / n_views, settings=SETTINGS, seed=7, workers=workers)
    t_sim = time.perf_counter() - t0
    c0 = _cpu_seconds()
    t0 = time.perf_counter()
    res = detect_scan(truth["manifest"], workers=workers)
    t_detect = time.perf_counter() - t0
    t0 = time.perf_counter()
    r = calibrate_best(res.measurements)
    t_final = time.perf_counter() - t0
    cpu = _cpu_seconds() - c0
    n_markers = sum(len(v.markers) for v in res.measurements.views)
    tm = res.timings
    print(f"\n== {n_views} views, 12 balls, 1024 x 1024, {workers} worker(s)"
          f"{', plastic holder' if with_holder else ''} (simulation {t_sim:.1f} s, not counted)")
    rows = [("read + find (wall)", tm["read_find"]), ("  read (summed over workers)", tm["cpu_read"]),
            ("  find (summed over workers)", tm["cpu_find"]), ("track", tm.get("track", float("nan"))),
            ("label", tm.get("label", float("nan"))), ("first calibration", tm["calibrate_first"]),
            ("localise (model fit)", tm["localise"]), ("final calibration", t_final)]
    for name, sec in rows:
        print(f"  {name:28s} {sec:8.2f} s")
    total = t_detect + t_final
    print(f"  {'total':28s} {total:8.2f} s   ({1e3 * total / max(n_markers, 1):.1f} ms per marker, {n_markers} markers;"
          f" localisation {1e3 * tm['localise'] * workers / max(n_markers, 1):.1f} ms per marker per core)")
    print(f"  {'processor time':28s} {cpu.sum():8.2f} s   (this process {cpu[0]:.2f} s, the workers {cpu[1]:.2f} s; "
          f"this process + workers / {workers} = {cpu[0] + cpu[1] / workers:.2f} s: about the wall time on a machine with "
          "nothing else to do)")
    # localisation against the truth and the CRLB (a subsample of markers for the bound)
    scan = load_scan(truth["manifest"])
    err_px, crlb_px = [], []
    rng = np.random.default_rng(0)
    for v in res.measurements.views:
        a = math.radians(v.angle_deg)
        pose = TRUTH.pose(a)
        for lab, uv in v.markers.items():
            P = np.asarray(truth["points_mm"][lab])
            d = (uv - TRUTH.project(P[None], a)[0]) / np.array([det.pitch_col, det.pitch_row])
            err_px.append(d)
            if rng.random() < min(1.0, 200 / max(n_markers, 1)):
                b = marker_crlb(pose, det, scan.marker, P, SETTINGS.I0, blur_px=SETTINGS.blur_px)
                crlb_px.append([b["col_px"], b["row_px"]])
    err = np.array(err_px)
    rms = np.sqrt((err**2).mean(0))
    bound = np.sqrt((np.array(crlb_px, dtype=float) ** 2).mean(0))
    print(f"  localisation RMS (u, v)      {rms[0]:.4f} {rms[1]:.4f} px; CRLB {bound[0]:.4f} {bound[1]:.4f} px;"
          f" RMS / CRLB {rms[0] / bound[0]:.2f} {rms[1] / bound[1]:.2f}; bias {err.mean(0)[0]:+.4f} {err.mean(0)[1]:+.4f} px")
    est, true = r.geometry.parameters(), TRUTH.parameters()
    sd = std_by_parameter(r.std)
    print(f"  {'parameter':10s} {'truth':>11s} {'estimate':>11s} {'error':>9s} {'std':>8s} {'error/std':>9s}")
    for k in SHOWN:
        e = est[k] - true[k]
        print(f"  {k:10s} {true[k]:11.4f} {est[k]:11.4f} {e:+9.4f} {sd[k]:8.4f} {e / sd[k]:+9.2f}")
    if res.warnings:
        print("  warnings:", "; ".join(res.warnings[:3]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, nargs="*", default=[36, 360])
    ap.add_argument("--holder", action="store_true", help="balls in a plastic cylinder (a non-flat background)")
    ap.add_argument("--workers", type=int, default=default_workers())
    ap.add_argument("--folder", help="keep the simulated scans here (default: a temporary folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.folder) if args.folder else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        print(f"conecal scan benchmark, {os.cpu_count()} cores; bench_scan.py: {describe()}")
        for n in args.views:
            run(n, folder, args.holder, args.workers)


if __name__ == "__main__":
    main()
