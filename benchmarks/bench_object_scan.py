"""Object scans: the geometry from an ordinary object's projections, against the truth and a baseline.

Scans of an object of ellipsoids (exact chord lengths on the real, tilted detector, 2 x 2 rays
per pixel, Poisson noise at I0 = 1e4) through a misaligned scanner; the start is the truth
moved as issue 14 says (the centre of rotation 2.5 px, gamma 0.6 deg, beta 0.8 deg as a tilt
about the central ray's point). For each seed and geometry (full fan; half fan: the axis 10 %
of the width from the left edge, the object cut off on that side) it prints the projection
error over the object's volume (RMS and worst, in pixels), the parameter errors with their
std, and the time per stage; then the same for the baseline users have today: the centre of
rotation from the registration of each view with its opposite view mirrored (phase
correlation, rows near the central plane), and gamma from how that centre changes with the row.

    python benchmarks/bench_object_scan.py [--seeds 3] [--first-seed 0] [--views 180] [--size 256] [--pitch-mm 0.4] [--kernels]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from conecal.calibration.object_scan import calibrate_object
from conecal.calibration.object_scan_cost import omega_of_search, search_start
from conecal.imaging.objects import project_object, random_object
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import OMEGA_NAMES
from provenance import describe

SEARCH = ("beta_rad", "gamma_rad", "uc_mm", "vc_mm")


def truth_and_start(kind: str, det: DetectorGrid, rng):
    width = det.shape[1] * det.pitch_col
    Pu = -0.4 * width if kind == "half" else rng.uniform(-1, 1) * 5 * det.pitch_col
    g = ScannerGeometry.from_omega(beta_rad=math.radians(rng.uniform(-1, 1)), gamma_rad=math.radians(rng.uniform(-1, 1)),
                                   Fx_mm=300.0, Fy_mm=rng.uniform(-2, 2), D_mm=600.0, Pu_mm=Pu,
                                   Pv_mm=rng.uniform(-1, 1) * 5 * det.pitch_row)
    om = {k: float(v) for k, v in zip(OMEGA_NAMES, g.omega)}
    s = rng.choice([-1.0, 1.0], 3)
    q = search_start(om, SEARCH) + [math.radians(0.8) * s[0], math.radians(0.6) * s[1], 2.5 * det.pitch_col * s[2], 0.0]
    return g, ScannerGeometry.from_omega(**omega_of_search(om, SEARCH, q))


def simulate(g, det, obj, angles, rng, I0=1e4):
    t = np.stack([project_object(obj, g, det, a, 2) for a in angles])
    return (-np.log(np.maximum(rng.poisson(I0 * t) / I0, 1e-4))).astype(np.float32)


def projection_error_px(g_true, g, det, radius_mm, half_height_mm, angles):
    """RMS and worst distance (px) between where the two geometries project points of the object's volume."""
    pts = np.random.default_rng(1).uniform(-1, 1, (4000, 3)) * [radius_mm, radius_mm, half_height_mm]
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= radius_mm]
    d = np.concatenate([np.linalg.norm(det.uv_to_px(g_true.project(pts, math.radians(a)))
                                       - det.uv_to_px(g.project(pts, math.radians(a))), axis=1) for a in angles[::6]])
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def _shift_1d(a, b):
    """Sub-pixel shift s with b(x) ~ a(x - s): cross-correlation of the profiles' slopes, a parabola through the peak."""
    da, db = np.diff(a), np.diff(b)
    n = da.size
    c = np.fft.irfft(np.fft.rfft(db, 2 * n) * np.conj(np.fft.rfft(da, 2 * n)), 2 * n)
    k = int(np.argmax(c))
    y0, y1, y2 = c[k - 1], c[k], c[(k + 1) % (2 * n)]
    s = k + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2 + 1e-30)
    return s - 2 * n if s > n else s


def baseline(y, angles, det, start):
    """Opposite views: the centre of rotation per band of rows, Pu from it, gamma from its slope with the row."""
    nv = len(angles)
    half = nv // 2
    rows = np.arange(det.shape[0])
    bands = np.array_split(rows[det.shape[0] // 6: 5 * det.shape[0] // 6], 4)
    cors, centres = [], []
    for b in bands:
        shifts = []
        for k in range(half):
            a = y[k, b].mean(axis=0)
            m = y[k + half, b].mean(axis=0)[::-1]
            shifts.append(_shift_1d(m, a))
        cors.append(0.5 * (det.shape[1] - 1 + np.median(shifts)))  # the column the mirror turns about
        centres.append(b.mean())
    cors, centres = np.array(cors), np.array(centres)
    slope, cor0 = np.polyfit(centres - det.reference_px[0], cors, 1)
    om = {k: float(v) for k, v in zip(OMEGA_NAMES, start.omega)}
    q = search_start(om, SEARCH)
    q[2] = (cor0 - det.reference_px[1]) * det.pitch_col  # where the axis meets the central row
    q[1] = math.atan(-slope * det.pitch_col / det.pitch_row)  # columns per row down: the axis's tilt
    return ScannerGeometry.from_omega(**omega_of_search(om, SEARCH, q))


def kernel_timing(n: int = 128, n_views: int = 180) -> None:
    """One FDK and one forward projection of every view, conecal's kernels against RTK's CPU filters."""
    from conecal.imaging.circular import Rig, Volume, fdk, forward_project
    from conecal.toolkits._itk import load_itk_rtk
    from conecal.toolkits.export import rtk_geometry, rtk_projection_frame

    det = DetectorGrid.centred((n, n), 0.4 * 256 / n)
    g = ScannerGeometry.from_omega(beta_rad=0.01, gamma_rad=0.01, Fx_mm=300, Fy_mm=0.5, D_mm=600, Pu_mm=0.3, Pv_mm=-0.2)
    angles = np.arange(n_views) * 360.0 / n_views
    y = np.random.default_rng(0).random((n_views, n, n), dtype=np.float32)
    s = det.pitch_col * 300 / 600
    vol = Volume((n, n, n), s, 0.5 * (n - 1) * s)
    w = np.ones(det.shape, np.float32)
    fdk(y[:2], Rig.of(g, det), np.radians(angles[:2]), vol, w)  # compile
    t0 = time.perf_counter()
    x = fdk(y, Rig.of(g, det), np.radians(angles), vol, w)
    t_fdk = time.perf_counter() - t0
    forward_project(x, vol, Rig.of(g, det), det.shape, np.radians(angles[:2]))
    t0 = time.perf_counter()
    p_joseph = forward_project(x, vol, Rig.of(g, det), det.shape, np.radians(angles))
    t_fp = time.perf_counter() - t0
    forward_project(x, vol, Rig.of(g, det), det.shape, np.radians(angles[:2]), method="trilinear")
    t0 = time.perf_counter()
    p_tri = forward_project(x, vol, Rig.of(g, det), det.shape, np.radians(angles), step_voxels=0.5, method="trilinear")
    t_tri = time.perf_counter() - t0
    differ = float(np.sqrt(np.mean((p_joseph - p_tri) ** 2)) / np.sqrt(np.mean(p_tri ** 2)))
    t0 = time.perf_counter()
    itk, rtk = load_itk_rtk()
    geo = rtk_geometry(g, det, angles)
    t_load = time.perf_counter() - t0
    IT = itk.Image[itk.F, 3]

    def source(origin, spacing, size):
        c = rtk.ConstantImageSource[IT].New()
        c.SetOrigin([float(v) for v in origin])
        c.SetSpacing([float(v) for v in spacing])
        c.SetSize([int(v) for v in size])
        c.SetConstant(0.0)
        c.Update()
        return c.GetOutput()

    pf = rtk_projection_frame(det)
    proj = itk.image_from_array(np.ascontiguousarray(y))
    proj.SetOrigin(pf["origin"])
    proj.SetSpacing(pf["spacing"])
    f = rtk.FDKConeBeamReconstructionFilter[IT].New()
    f.SetInput(0, source([-(n - 1) / 2 * s] * 3, [s] * 3, [n] * 3))
    f.SetInput(1, proj)
    f.SetGeometry(geo)
    t0 = time.perf_counter()
    f.Update()
    r_fdk = time.perf_counter() - t0
    fp = rtk.JosephForwardProjectionImageFilter[IT, IT].New()
    fp.SetInput(0, source(pf["origin"], pf["spacing"], [n, n, n_views]))
    fp.SetInput(1, f.GetOutput())
    fp.SetGeometry(geo)
    t0 = time.perf_counter()
    fp.Update()
    r_fp = time.perf_counter() - t0
    print(f"\n== kernels: {n_views} views of {n} x {n} -> {n}^3 voxels (one each; RTK's import {t_load:.1f} s not counted)")
    print(f"  FDK                 conecal {t_fdk:6.2f} s   RTK {r_fdk:6.2f} s   ratio {r_fdk / t_fdk:5.2f}")
    print(f"  forward projection  conecal {t_fp:6.2f} s   RTK {r_fp:6.2f} s   ratio {r_fp / t_fp:5.2f}"
          "   (both Joseph)")
    print(f"  conecal's trilinear samples half a voxel apart (before Joseph): {t_tri:6.2f} s, "
          f"{t_tri / t_fp:.1f} times Joseph's; the two differ by {100 * differ:.2f} % RMS (of a noise volume)")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=180)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--pitch-mm", type=float, default=0.4)
    ap.add_argument("--kinds", default="full,half")
    ap.add_argument("--kernels", action="store_true", help="also time the kernels against RTK's")
    ap.add_argument("--free", default="", help="fit parameters to free besides the defaults, e.g. beta_rad")
    ap.add_argument("--corrections", type=int, default=None, help="iterative-FDK steps per reconstruction (0: FDK alone; "
                    "default conecal's: 1, on an offset detector 3 on the finest level)")
    ap.add_argument("--levels", default="", help="downsampling factors, coarse to fine, e.g. 8,4 (default: conecal's)")
    args = ap.parse_args(argv)
    print(f"$ python benchmarks/bench_object_scan.py --seeds {args.seeds} --views {args.views} --size {args.size}"
          + (f" --pitch-mm {args.pitch_mm}" if args.pitch_mm != 0.4 else "")
          + (f" --first-seed {args.first_seed}" if args.first_seed else "")
          + (f" --kinds {args.kinds}" if args.kinds != "full,half" else "") + (f" --free {args.free}" if args.free else "") + (f" --levels {args.levels}" if args.levels else "")
          + (f" --corrections {args.corrections}" if args.corrections is not None else ""))
    print(describe())
    det = DetectorGrid.centred((args.size, args.size), args.pitch_mm)
    angles = np.arange(args.views) * 360.0 / args.views
    if args.kernels:
        kernel_timing()
    rows = []
    for kind in [k for k in args.kinds.split(",") if k]:
        print(f"\n== {kind} fan, {args.views} views of {args.size} x {args.size}, {args.pitch_mm} mm pixels")
        print("seed  start px   conecal RMS / max px   baseline RMS / max px   ratio   gamma err/std    COR err/std mm"
              "  time s (levels)")
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            rng = np.random.default_rng(seed)
            g, start = truth_and_start(kind, det, rng)
            sod = 300.0
            fov = 0.5 * args.size * args.pitch_mm * sod / g.D_mm
            R = (1.6 if kind == "half" else 0.8) * fov
            obj = random_object(R, 1.2 * fov, seed=seed)
            t0 = time.perf_counter()
            y = simulate(g, det, obj, angles, rng)
            t_sim = time.perf_counter() - t0
            res = calibrate_object(y, angles, det, start, free=tuple(x for x in args.free.split(",") if x),
                                   levels=tuple(int(x) for x in args.levels.split(",")) if args.levels else None,
                                   corrections=args.corrections)
            r0 = projection_error_px(g, start, det, 0.9 * R, fov, angles)
            r1 = projection_error_px(g, res.geometry, det, 0.9 * R, fov, angles)
            rb = projection_error_px(g, baseline(y, angles, det, start), det, 0.9 * R, fov, angles)
            t, e = g.parameters(), res.geometry.parameters()
            ge = e["gamma_deg"] - t["gamma_deg"] if "gamma_deg" in res.std else float("nan")
            gs = res.std.get("gamma_deg", float("nan"))
            # the centre of rotation: where the central ray meets the detector (Pu itself moves with the held beta)
            om = {k: float(v) for k, v in zip(OMEGA_NAMES, g.omega)}
            pe = res.central_ray["point_mm"][0] - search_start(om, ("uc_mm",))[0]
            ps = res.central_ray["std_mm"][0]
            lv = " + ".join(f"{v:.0f}" for k, v in res.seconds.items() if k.startswith("level"))
            print(f"{seed:4d}  {r0[0]:7.2f}   {r1[0]:8.3f} / {r1[1]:6.3f}       {rb[0]:8.3f} / {rb[1]:6.3f}       "
                  f"{r1[0] / rb[0]:5.2f}   {ge:+.4f}/{gs:.4f}  {pe:+.4f}/{ps:.4f}   {res.seconds['total']:5.1f} ({lv}); "
                  f"simulation {t_sim:.0f} s not counted")
            pv = next((h for h in res.held if h["parameter"] == "Pv_mm" and h.get("freed_value") is not None), None)
            if pv is not None:  # the start's central-plane row is the truth's here: what the data say of it
                print(f"      held row: the data (one step, coarsest level) put it {pv['freed_value'] - pv['value']:+.3f} "
                      f"+- {pv['freed_std']:.3f} mm from the start's (the truth's)")
            rows.append((kind, r1[0], r1[1], rb[0], not abs(ge) > 3 * gs, abs(pe) < 3 * ps, abs(ge) if ge == ge else 0.0,
                         res.seconds["total"]))
    print("\nsummary")
    for kind in [k for k in args.kinds.split(",") if k]:
        sel = [r for r in rows if r[0] == kind]
        if not sel:
            continue
        a = np.array([r[1:4] + (r[6], r[7]) for r in sel], float)
        cover = np.mean([r[4] and r[5] for r in sel])
        print(f"  {kind} fan: projection RMS median {np.median(a[:, 0]):.3f} px (worst of all {a[:, 1].max():.3f}), "
              f"baseline {np.median(a[:, 2]):.3f} px, ratio {np.median(a[:, 0] / a[:, 2]):.2f}; |gamma err| max "
              f"{a[:, 3].max():.4f} deg (nan: held); free parameters within 3 std: {100 * cover:.0f} %; time median "
              f"{np.median(a[:, 4]):.0f} s")


if __name__ == "__main__":
    main()
