"""Object scans on an offset detector: where the cost's minimum along gamma lies, per level, and its curvature.

One of `bench_object_scan.py`'s half-fan scans (seed 2: 180 views of 256 x 256, 0.4 mm pixels, the
axis 10 % of the width from the left edge), with no noise and with Poisson noise at I0 = 1e4. With
everything else at the truth, the cost ``C = sum r^2`` is evaluated at gamma = truth and truth +- 0.05
or 0.1 deg on the levels 1/4, 1/2 and 1 (full resolution); the script prints the parabola's vertex (how
far the cost's minimum lies from the truth: the method's own bias there), the cost's curvature, and
Gauss-Newton's curvature ``2 J^T J`` from the same residuals (``J`` by central differences). A second
table leaves out of the residual the short side and the overlap (u < 15 mm): where the bias comes from.

    python benchmarks/bench_object_levels.py [--seed 2] [--finest 1] [--corrections | --frozen]

With ``--corrections`` instead: the profile on the level 1/2 after one, two and three iterative-FDK steps.
With ``--frozen``: the profile with the iterative-FDK steps taken once, at the truth or a little off it,
and reused at every point (``freeze_correction``), against the steps taken afresh.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from bench_object_scan import SEARCH, simulate, truth_and_start
from conecal.calibration.object_scan_cost import (build_level, canonical_of_pixels, freeze_correction, geometry_of_search, residual,
                                                  search_start)
from conecal.imaging.objects import project_object, random_object
from conecal.model.detector import DetectorGrid
from conecal.model.parameters import OMEGA_NAMES
from provenance import describe


def profile(y, angles, det, truth, f, step_deg, u_min_mm=None, corrections=1, frozen_at=None, z_oversample=1):
    """(vertex deg, cost curvature per deg^2, Gauss-Newton's per deg^2) of the cost along gamma at the truth.

    ``frozen_at``: (gamma offset deg, uc offset mm) of the geometry where the iterative-FDK steps are
    taken once and reused (``freeze_correction``); None: every reconstruction takes its own."""
    om = {k: float(v) for k, v in zip(OMEGA_NAMES, truth.omega)}
    x0 = search_start(om, SEARCH)
    lv = build_level(y, det, truth, np.radians(angles), f, 60, z_oversample)
    lv.corrections = corrections
    if frozen_at is not None:
        xf = x0.copy()
        xf[1] += math.radians(frozen_at[0])
        xf[2] += frozen_at[1]
        freeze_correction(lv, geometry_of_search(om, SEARCH, xf))
    if u_min_mm is not None:
        r, c = np.mgrid[0:lv.det.shape[0], 0:lv.det.shape[1]].astype(float)
        u, _ = canonical_of_pixels(truth, lv.det, r, c)
        lv.mask = lv.mask * (u >= u_min_mm)
    res = {}
    for d in (-step_deg, 0.0, step_deg):
        x = x0.copy()
        x[1] += math.radians(d)
        res[d] = residual(lv, geometry_of_search(om, SEARCH, x))
    cm, c0, cp = (float(np.sum(res[d] ** 2)) for d in (-step_deg, 0.0, step_deg))
    curv = (cp - 2 * c0 + cm) / step_deg ** 2
    J = (res[step_deg] - res[-step_deg]) / (2 * step_deg)
    return -(cp - cm) / (2 * step_deg) / curv, curv, 2 * float(np.sum(J * J))


def noisy_model(y, angles, det, truth, start, f=2, corrections=3):
    """The model of the cost Newton's steps take on the finest level, on the noisy scan at the truth moved by the
    coarse level's typical error (gamma +0.06 deg, the centre of rotation +0.2 mm): gradient and curvature along
    gamma and the centre of rotation from the full reconstructions, from the frozen iterative-FDK sum, and from
    that sum smoothed over 1 and 2 voxels."""
    from scipy.ndimage import gaussian_filter

    from conecal.calibration.object_scan_steps import STEP

    names = ("gamma_rad", "uc_mm")
    om = {k: float(v) for k, v in zip(OMEGA_NAMES, start.omega)}
    om["vc_hold_mm"] = float(search_start({k: float(v) for k, v in zip(OMEGA_NAMES, truth.omega)}, ("vc_mm",))[0])
    x = search_start({k: float(v) for k, v in zip(OMEGA_NAMES, truth.omega)}, names) + [math.radians(0.06), 0.2]
    lv = build_level(y, det, geometry_of_search(om, names, x), np.radians(angles), f, 60, 1)
    lv.corrections = corrections
    h = np.array([STEP["gamma_rad"], STEP["uc_mm"] * lv.det.pitch_col])

    def model():
        c0 = float(np.sum(residual(lv, geometry_of_search(om, names, x)) ** 2))
        out = []
        for i in range(2):
            cs = []
            for sign in (1, -1):
                xi = x.copy()
                xi[i] += sign * h[i]
                cs.append(float(np.sum(residual(lv, geometry_of_search(om, names, xi)) ** 2)))
            out += [(cs[0] - cs[1]) / (2 * h[i]), (cs[0] - 2 * c0 + cs[1]) / h[i] ** 2]
        return out

    print(f"\n== the same scan with Poisson noise (I0 1e4), level 1/{f}, {corrections} steps: the cost's model at the truth "
          f"moved by gamma +0.06 deg and the centre of rotation +0.2 mm (differences of {math.degrees(h[0]):.2f} deg, "
          f"{h[1]:.2f} mm; gradient per rad and per mm, curvature per rad^2 and per mm^2)")
    print("reconstructions                      gamma: gradient  curvature     centre: gradient  curvature")
    rows = [("full (every one its own steps)", model())]
    freeze_correction(lv, geometry_of_search(om, names, x))
    raw = lv.frozen
    rows.append(("frozen sum", model()))
    for sigma in (1.0, 2.0):
        lv.frozen = gaussian_filter(raw, sigma)
        rows.append((f"frozen sum smoothed {sigma:.0f} voxel(s)", model()))
    for name, (gg, cg, gu, cu) in rows:
        print(f"  {name:34s} {gg:10.4g} {cg:10.4g}         {gu:10.4g} {cu:10.4g}   (ratio to full: {gg / rows[0][1][0]:.2f} "
              f"{cg / rows[0][1][1]:.2f} {gu / rows[0][1][2]:.2f} {cu / rows[0][1][3]:.2f})", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--finest", type=int, default=1, help="the finest level's downsampling factor")
    ap.add_argument("--corrections", action="store_true",
                    help="instead: the same profile on the level 1/2 after 1, 2 and 3 iterative-FDK steps")
    ap.add_argument("--frozen", action="store_true",
                    help="instead: the profile on the level 1/2 with the iterative-FDK steps taken once, at the truth "
                         "or off it, and reused for every point")
    ap.add_argument("--z-oversample", type=int, default=1, help="slices per pixel at the axis (with --corrections; "
                    "conecal takes 2 on an offset detector)")
    args = ap.parse_args(argv)
    print(f"$ python benchmarks/bench_object_levels.py --seed {args.seed} --finest {args.finest}"
          + (" --corrections" if args.corrections else "") + (" --frozen" if args.frozen else "")
          + (f" --z-oversample {args.z_oversample}" if args.z_oversample != 1 else ""))
    print(describe())
    det = DetectorGrid.centred((256, 256), 0.4)
    angles = np.arange(180) * 2.0
    rng = np.random.default_rng(args.seed)
    g, start = truth_and_start("half", det, rng)
    fov = 0.5 * 256 * 0.4 * 300 / g.D_mm
    obj = random_object(1.6 * fov, 1.2 * fov, seed=args.seed)  # as bench_object_scan.py's half fan
    noisy = simulate(g, det, obj, angles, rng)
    clean = np.stack([-np.log(np.maximum(project_object(obj, g, det, a, 2), 1e-4)) for a in angles]).astype(np.float32)
    if args.frozen:
        print(f"\n== half fan, seed {args.seed}, no noise, level 1/2 (0.8 mm): the cost along gamma at the truth (+-0.1 deg), "
              "the iterative-FDK steps taken in every reconstruction or once (frozen) at a centre and reused")
        print("steps  frozen at (gamma deg, uc mm)   minimum at (deg)   curvature C''   Gauss-Newton 2 J^T J")
        for k, at in ((3, None), (3, (0.0, 0.0)), (3, (0.2, 0.0)), (3, (-0.2, 0.0)), (3, (0.0, 0.4)), (6, (0.0, 0.0)),
                      (6, (0.2, 0.0))):
            v, c, gn = profile(clean, angles, det, g, 2, 0.1, corrections=k, frozen_at=at)
            where = "not frozen" if at is None else f"{at[0]:+.1f}, {at[1]:+.1f}"
            print(f"  {k}    {where:28s}   {v:+.4f}            {c:10.4g}     {gn:12.4g}", flush=True)
        noisy_model(noisy, angles, det, g, start)
        return
    if args.corrections:
        print(f"\n== half fan, seed {args.seed}, no noise, level 1/2 (0.8 mm): the cost along gamma at the truth after "
              f"k iterative-FDK steps in every reconstruction, {args.z_oversample} slice(s) per pixel at the axis")
        for k in (1, 2, 3):
            v, c, gn = profile(clean, angles, det, g, 2, 0.1, corrections=k, z_oversample=args.z_oversample)
            print(f"  {k} step(s): minimum at {v:+.4f} deg, curvature {c:.4g}, Gauss-Newton's {gn:.4g}")
        return
    print(f"\n== half fan, seed {args.seed}: the cost along gamma at the truth (everything else true)")
    print("data      level (px mm)  gamma offsets   minimum at (deg)   curvature C''   Gauss-Newton 2 J^T J   ratio")
    levels = [f for f in (4, 2, 1) if f >= args.finest]
    for name, y in (("no noise", clean), ("I0 1e4", noisy)):
        for f in levels if name == "no noise" else levels[:2]:
            step = 0.1 if f >= 2 else 0.05
            v, c, gn = profile(y, angles, det, g, f, step)
            print(f"{name:9s} 1/{f} ({0.4 * f:.1f})     +-{step:.2f} deg      {v:+.4f}            {c:10.4g}     "
                  f"{gn:12.4g}         {gn / c:5.2f}")
    print("\n== the same, no noise, level 1/2, without the short side and the overlap (u < 15 mm) in the residual")
    v, c, gn = profile(clean, angles, det, g, 2, 0.1, u_min_mm=15.0)
    print(f"  minimum at {v:+.4f} deg, curvature {c:.4g}, Gauss-Newton's {gn:.4g}")


if __name__ == "__main__":
    main()
