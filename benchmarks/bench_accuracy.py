"""Accuracy of the paper's two-view formulas, the refined fit, a per-view DLT baseline and the CRLB.

Section 7 setup; 2, 36 and 360 views over a full turn; marker noise 0.005-0.05 mm; the same
simulated data for every method. Prints RMS errors, the refined fit's variance relative to the
Cramer-Rao bound, the coverage of its 95 % intervals, and whether the paper's bounds hold.
Saves docs/accuracy.png (error vs noise and vs number of views).

Run: python benchmarks/bench_accuracy.py [--seeds 200] [--plot docs/accuracy.png]
"""

import argparse
import math
import time

import numpy as np
from tqdm import tqdm

from conecal.uncertainty.bounds import paper_bounds
from conecal.errors import ConecalError
from conecal.model.parameters import PARAMETERS, parameter_vector, std_vector
from conecal.model.phantoms import Octahedron
from conecal.calibration.pipeline import calibrate_best
from conecal.uncertainty.crlb import crlb
from conecal.measurements import simulate_markers
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.calibration.analytic import calibrate
from conecal.calibration.coefficients import linear_coefficients
from conecal.calibration.poses import geometry_from_poses
from conecal.calibration.section3 import single_view_pose, two_view_geometry
from conecal.model.geometry import rot_z


def dlt_baseline(meas, ph):
    """A camera-calibration user's way: a DLT per view (eq. 31), decomposed, then the circle fitted."""
    poses = [single_view_pose(linear_coefficients(ph.offsets_mm, v.uv(ph.labels))) for v in meas.views]
    if len(poses) == 2:
        s = two_view_geometry(poses[0], poses[1])
        return s.geometry, rot_z(-meas.views[0].angle_rad) @ s.center_mm
    g, c, _ = geometry_from_poses(poses, meas.angles_rad)
    return g, c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--views", default="2,36,360")
    ap.add_argument("--noise-mm", default="0.005,0.01,0.02,0.05")
    ap.add_argument("--plot", default=None)
    args = ap.parse_args()
    views = [int(x) for x in args.views.split(",")]
    noises = [float(x) for x in args.noise_mm.split(",")]
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    pts = ph.points_mm(c, A)
    truth = parameter_vector(g, c)
    results = {}
    t0 = time.time()
    for nv in views:
        angles = np.arange(nv) * 360.0 / nv
        for sig in noises:
            bound = std_vector(crlb(g, ph, angles_deg=angles, noise_mm=sig, center_mm=c, R_phantom2scanner=A)["std"])
            err = {m: [] for m in ("two-view", "refined", "DLT")}
            cover, bound_ok, fails = [], [], {m: 0 for m in err}
            rng = np.random.default_rng(1000 * nv + int(sig * 1e4))
            for _ in tqdm(range(args.seeds), desc=f"{nv:4d} views, noise {sig:g} mm", leave=False):
                m = simulate_markers(g, ph, pts, angles, noise_mm=sig, rng=rng)
                try:
                    a = calibrate(m, "two-view")
                    err["two-view"].append(parameter_vector(a.geometry, a.phantom_center_mm) - truth)
                except ConecalError:
                    fails["two-view"] += 1
                try:
                    r = calibrate_best(m, "refine")
                    e = parameter_vector(r.geometry, r.phantom_center_mm) - truth
                    err["refined"].append(e)
                    cover.append(np.abs(e) <= r.t95 * std_vector(r.std))
                except ConecalError:
                    fails["refined"] += 1
                try:
                    gd, cd = dlt_baseline(m, ph)
                    err["DLT"].append(parameter_vector(gd, cd) - truth)
                except ConecalError:
                    fails["DLT"] += 1
                if nv == 2:
                    m0 = simulate_markers(g, ph, pts, angles)
                    dm = max(np.abs(v.markers[k] - w.markers[k]).max() for v, w in zip(m.views, m0.views) for k in v.markers)
                    b = paper_bounds(g, ph, c, A, dm)
                    ge = a.geometry
                    bound_ok.append(all(abs(x) <= b[k] for x, k in (
                        (ge.D_mm - g.D_mm, "D_mm"), (ge.Pu_mm - g.Pu_mm, "Pu_mm"), (ge.Pv_mm - g.Pv_mm, "Pv_mm"),
                        (ge.beta_deg - g.beta_deg, "beta_deg"), (ge.gamma_deg - g.gamma_deg, "gamma_deg"))))
            rms = {k: np.sqrt(np.mean(np.square(v), 0)) for k, v in err.items()}
            var_ratio = np.var(np.array(err["refined"]), 0) / bound**2
            results[(nv, sig)] = dict(rms=rms, crlb=bound, var_ratio=var_ratio, cover=float(np.mean(cover)),
                                      bound_ok=(float(np.mean(bound_ok)) if bound_ok else None), fails=fails)
            print(f"\n=== {nv} views, marker noise {sig:g} mm, {args.seeds} seeds ===")
            print(f"{'method':>10s} " + " ".join(f"{p:>9s}" for p in PARAMETERS))
            for k in ("two-view", "DLT", "refined"):
                print(f"{k:>10s} " + " ".join(f"{x:9.5f}" for x in rms[k]) + (f"  ({fails[k]} failed)" if fails[k] else ""))
            print(f"{'CRLB':>10s} " + " ".join(f"{x:9.5f}" for x in bound))
            print(f"{'var/CRLB^2':>10s} " + " ".join(f"{x:9.3f}" for x in var_ratio)
                  + f"   (sampling spread about {math.sqrt(2 / args.seeds):.0%})")
            print(f"refined: 95 % intervals contain the truth in {np.mean(cover):.1%} of parameter-trials")
            if bound_ok:
                print(f"paper bounds (47)-(51) with delta_m = max |marker error| hold in {np.mean(bound_ok):.1%} of trials")
    print(f"\ntotal time {time.time() - t0:.0f} s")
    if args.plot:
        plot(results, views, noises, args.plot)


def plot(results, views, noises, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    show = ("D_mm", "Pv_mm", "beta_deg")
    colors = dict(zip(show, ("tab:blue", "tab:orange", "tab:green")))
    nv = max(views)
    for p in show:
        i = PARAMETERS.index(p)
        for meth, ls in (("two-view", ":"), ("DLT", "-."), ("refined", "-")):
            axes[0].loglog(noises, [results[(nv, s)]["rms"][meth][i] for s in noises], ls, color=colors[p],
                           label=f"{p} {meth}" if meth == "refined" or p == "D_mm" else None)
        axes[0].loglog(noises, [results[(nv, s)]["crlb"][i] for s in noises], "o", color=colors[p], mfc="none")
    axes[0].set_xlabel("marker noise (mm)")
    axes[0].set_ylabel("RMS error (mm or deg)")
    axes[0].set_title(f"{nv} views: dotted two-view, dash-dot DLT, solid refined, circles CRLB")
    axes[0].legend(fontsize=7)
    s0 = 0.01 if 0.01 in noises else noises[0]
    for p in show:
        i = PARAMETERS.index(p)
        for meth, ls in (("two-view", ":"), ("DLT", "-."), ("refined", "-")):
            axes[1].loglog(views, [results[(v, s0)]["rms"][meth][i] for v in views], ls, color=colors[p])
        axes[1].loglog(views, [results[(v, s0)]["crlb"][i] for v in views], "o", color=colors[p], mfc="none", label=p)
    axes[1].set_xlabel("number of views")
    axes[1].set_ylabel("RMS error (mm or deg)")
    axes[1].set_title(f"marker noise {s0:g} mm")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
