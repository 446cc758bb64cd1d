"""D off by 3.5 std in bench_executors: images of point-sampled pixels fitted by a model of averaged pixels.

The model fit of a marker's shadow averages each pixel over ``supersample`` x ``supersample``
sub-pixel rays (4 x 4, the simulator's default; a real detector integrates over its pixels).
``bench_executors.py`` simulated its 3600 views with one ray per pixel (``supersample=1``, for
speed), and its D came out 0.56 mm off at a std of 0.16 mm. Here the same scan (128 x 128
pixels of 1.6 mm, a helix of 4 balls of 3.2 mm, I0 3e4, blur 0.6 px) with fewer views and
several seeds, calibrated three ways:

* ``1 ray, fit 4``: images of one ray per pixel, fitted with 4 x 4 (the manifest's
  ``acquisition.supersample`` taken out: how conecal fitted every scan before);
* ``1 ray, fit 1``: the same images, the fit averaging as the manifest says (conecal now);
* ``4 rays, fit 4``: images averaged over 4 x 4 rays, as the fit assumes.

For each: D's error, its std, their ratio, and the calibration's residual sigma (mm).

    python benchmarks/bench_point_sampled.py                 # as stored in docs/benchmarks/point_sampled.txt
    python benchmarks/bench_point_sampled.py --views 120 --seeds 2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import tempfile

import numpy as np
from provenance import describe

from conecal.calibration.scan_calibration import calibrate_scan
from conecal.imaging.simulate import simulate_phantom_scan
from conecal.model.designs import helix
from conecal.model.detector import DetectorGrid
from conecal.model.markers import ImageSettings

from bench_executors import DETECTOR_MM, TRUTH


def simulate(folder: Path, n_views: int, supersample: int, seed: int, n_px: int = 128) -> Path:
    """bench_executors' scan, with ``supersample`` rays per pixel side; returns its manifest."""
    det = DetectorGrid.centred((n_px, n_px), DETECTOR_MM / n_px)
    spec = helix(4, radius_mm=12.0, height_mm=40.0, ball_radius_mm=2.0 * DETECTOR_MM / n_px)
    settings = ImageSettings(I0=3e4, blur_px=0.6, supersample=supersample)
    return Path(simulate_phantom_scan(folder, TRUTH, det, spec, (0.6, -0.4, 0.3), np.eye(3),
                                      np.arange(n_views) * 360.0 / n_views, settings=settings, seed=seed,
                                      workers=1)["manifest"])


def without_supersample(manifest: Path) -> Path:
    """The manifest with ``acquisition.supersample`` taken out (the fit then averages 4 x 4 rays)."""
    obj = json.loads(manifest.read_text())
    obj["acquisition"].pop("supersample")
    out = manifest.with_name("scan_fit4.json")
    out.write_text(json.dumps(obj))
    return out


def row(name: str, seed: int, manifest: Path) -> float:
    """Calibrate, print one line; returns D's error in std."""
    cal = calibrate_scan(manifest, workers=1, progress=False)
    err, std = cal.geometry.D_mm - TRUTH.D_mm, cal.result.std["sdd_mm"]
    print(f"  {name:16s} {seed:4d} {err:+10.4f} {std:9.4f} {err / std:+8.2f} {cal.result.sigma_mm:10.4f}", flush=True)
    return err / std


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=360)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    print(describe())
    print(f"\n== {args.views} views of 128 x 128 pixels, 4 balls; D error = fitted - true")
    print(f"  {'images, fit':16s} {'seed':>4s} {'D err (mm)':>10s} {'std (mm)':>9s} {'err/std':>8s} {'sigma (mm)':>10s}")
    z: dict = {}
    with tempfile.TemporaryDirectory(prefix="conecal-bench-") as tmp:
        for seed in range(1, args.seeds + 1):
            one = simulate(Path(tmp) / f"ss1_{seed}", args.views, 1, seed)
            z.setdefault("1 ray, fit 4", []).append(row("1 ray, fit 4", seed, without_supersample(one)))
            z.setdefault("1 ray, fit 1", []).append(row("1 ray, fit 1", seed, one))
            four = simulate(Path(tmp) / f"ss4_{seed}", args.views, 4, seed)
            z.setdefault("4 rays, fit 4", []).append(row("4 rays, fit 4", seed, four))
    print("\n  err/std over the seeds (mean, rms; about 0 and 1 when the std is honest):")
    for name, v in z.items():
        v = np.asarray(v)
        print(f"  {name:16s} {v.mean():+.2f} {np.sqrt((v ** 2).mean()):.2f}")


if __name__ == "__main__":
    main()
