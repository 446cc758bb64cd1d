"""An object scan as a user runs it: `conecal simulate-scan` of the 3D Shepp-Logan phantom on a half fan, the
folder made read-only, then `conecal calibrate` into another folder; the result against the truth.

The scan: 180 views of 256 x 256, 0.4 mm pixels, the axis 30 % of the width from the left edge, Poisson noise
at I0 = 1e4; the manifest's nominal is the truth moved by `--nominal-error 2.5,0,0.5,0.6` (the centre of
rotation 2.5 px, beta 0.5 deg and gamma 0.6 deg, tilted and turned about the central ray's point, so the
central plane's row stays the truth's). Prints the projection error over the object's volume (start and result),
the errors of the fitted parameters with their std, the held parameters' effects and what the data say of
them, the warnings and the time.

    python benchmarks/bench_object_chain.py [--free Pv_mm] [--nominal-error 2.5,13,0.5,0.6]

``--free`` is passed to ``conecal calibrate`` (e.g. ``Pv_mm``: the central plane's row fitted too);
``--nominal-error`` to ``conecal simulate-scan`` (a second number of 13 puts the nominal's central-plane
row 13 px, 5.2 mm, from the truth's: what a nominal tilted about its principal point by 0.5 deg would do).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import stat
import subprocess
import tempfile
import time

import numpy as np

from bench_object_scan import projection_error_px
from conecal.calibration.object_scan_cost import search_start
from conecal.io.formats import geometry_from_dict, load_geometry, save_geometry
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import OMEGA_NAMES
from provenance import describe


#: The chain's scanner: the axis 30 % of the detector's width from its left edge (a half fan).
TRUTH = ScannerGeometry.from_omega(beta_rad=math.radians(-0.4), gamma_rad=math.radians(0.5), Fx_mm=300.0, Fy_mm=0.7,
                                   D_mm=600.0, Pu_mm=-0.3 * 256 * 0.4, Pv_mm=0.6)


def simulate_chain_scan(folder: Path, nominal_error: str = "0,0,0,0") -> Path:
    """``conecal simulate-scan`` of the Shepp-Logan phantom through :data:`TRUTH` into ``folder / "scan"``
    (the truth's file beside it); the images do not depend on ``nominal_error``, only the manifest's nominal."""
    save_geometry(folder / "truth.json", TRUTH)
    subprocess.run(["conecal", "simulate-scan", "--object", "shepp-logan", "--geometry", str(folder / "truth.json"),
                    "--shape", "256,256", "--pixel-pitch-mm", "0.4", "--angles-deg", "0:360:2", "--supersample", "2",
                    "--seed", "11", "--nominal-error", nominal_error, "-o", str(folder / "scan"), "--quiet"], check=True)
    return folder / "scan"


def _geometry(x):
    return x[0] if isinstance(x, tuple) else x


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--free", default="", help="passed to conecal calibrate --free")
    ap.add_argument("--nominal-error", default="2.5,0,0.5,0.6", help="passed to conecal simulate-scan")
    args = ap.parse_args()
    print("$ python benchmarks/bench_object_chain.py" + (f" --free {args.free}" if args.free else "")
          + f" --nominal-error {args.nominal_error}")
    print(describe())
    truth = TRUTH
    with tempfile.TemporaryDirectory(prefix="conecal-chain-") as tmp:
        tmp = Path(tmp)
        simulate_chain_scan(tmp, args.nominal_error)
        for root, _, files in os.walk(tmp / "scan"):
            for f in files:
                os.chmod(os.path.join(root, f), stat.S_IRUSR | stat.S_IRGRP)
        os.chmod(tmp / "scan", stat.S_IRUSR | stat.S_IXUSR)
        (tmp / "out").mkdir()
        t0 = time.perf_counter()
        run = subprocess.run(["conecal", "calibrate", str(tmp / "scan"), "-o", str(tmp / "out" / "geometry.json"),
                              "--report", str(tmp / "out" / "report.html"), "--quiet"] + (["--free", args.free] if args.free else []),
                             capture_output=True, text=True)
        wall = time.perf_counter() - t0
        os.chmod(tmp / "scan", stat.S_IRWXU)
        print(f"\nconecal calibrate: exit {run.returncode}, {wall:.0f} s (the whole command)")
        out = json.loads((tmp / "out" / "geometry.json").read_text())
        nominal = _geometry(geometry_from_dict(json.loads((tmp / "scan" / "scan.json").read_text())["nominal"]))
        result = _geometry(load_geometry(tmp / "out" / "geometry.json"))
    det = DetectorGrid.centred((256, 256), 0.4)
    fov = 0.5 * 256 * 0.4 * 300 / 600
    angles = np.arange(180) * 2.0
    for name, g in (("start (the manifest's nominal)", nominal), ("result", result)):
        rms, worst = projection_error_px(truth, g, det, 1.4 * fov, fov, angles)
        print(f"  {name:32s} projection error RMS {rms:.3f} px, worst {worst:.3f} px")
    t, e, s = truth.parameters(), result.parameters(), nominal.parameters()
    for k in out["free_parameters"]:
        print(f"  {k:10s} start {s[k] - t[k]:+.4f}, result {e[k] - t[k]:+.4f} (std {out['parameter_std'][k]:.4f})")
    vc = [float(search_start({k: float(v) for k, v in zip(OMEGA_NAMES, g.omega)}, ("vc_mm",))[0]) for g in (nominal, truth)]
    print(f"  the central plane's row (where the central ray meets the detector; held): the start's {vc[0] - vc[1]:+.3f} mm "
          "from the truth's")
    for h in out["held_parameters"]:
        if h.get("effect_per_unit"):
            print(f"  held {h['parameter']}: per {h['unit']} off, " + ", ".join(
                f"{k} {v:+.4g}" for k, v in h["effect_per_unit"].items()) + f"; assumed std {h['assumed_std']}; the data "
                  f"(one step, coarsest level) say {h['freed_value']:+.4g} +- {h['freed_std']:.3g}, contradicted: "
                  f"{h['contradicted']} (the truth {t.get(h['parameter'], float('nan')):+.4g})")
    for w in out.get("warnings", []):
        print(f"  warning: {w[:200]}")
    print(f"  seconds: {out['seconds']}")


if __name__ == "__main__":
    main()
