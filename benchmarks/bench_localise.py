"""Marker localisation: bias and RMS error of each localiser next to the Cramer-Rao bound; the
section 7 setup from cone images over ten seeds; detection time per image.

Run: python benchmarks/bench_localise.py [--trials 30] [--seeds 10]
"""

import argparse
import math
import tempfile
import time

import numpy as np

from conecal.imaging.localise import attenuation, ball_centroid, cone_line_fit, find_blobs, fit_marker, marker_crlb
from conecal.model.detector import DetectorGrid
from conecal.imaging.render import simulate_image
from conecal.model.markers import ImageSettings, Marker
from conecal.model.parameters import PARAMETERS, parameter_vector
from conecal.uncertainty.plan import two_view_std
from conecal.model.phantoms import Octahedron
from conecal.calibration.from_images import detect_scan
from conecal.imaging.simulate import simulate_scan
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.calibration.analytic import calibrate


def localiser_table(trials):
    g = section7_geometry()
    det = DetectorGrid.centred((1536, 1536), 0.1)
    pose = g.pose(0.3)
    print("single markers at random places in the section 7 field of view; 0.1 mm pixels, 4x4 supersampling, "
          "blur 0.5 px, Poisson noise")
    print(f"{'marker':>6s} {'I0':>7s} {'localiser':>22s} {'bias row':>9s} {'bias col':>9s} {'RMS (px)':>9s} "
          f"{'CRLB (px)':>10s} {'RMS/CRLB':>9s} {'std/RMS':>8s} {'s/image':>8s}")
    for kind in ("ball", "cone"):
        mk = Marker(kind, 1.0 if kind == "ball" else 2.0, 8.0, 0.2)
        for I0 in (1e3, 1e4, 1e5):
            rng = np.random.default_rng(int(I0) + (0 if kind == "ball" else 7))
            base, fit, std, crl = [], [], [], []
            tb = tf = 0.0
            for _ in range(trials):
                pt = rng.uniform(-30, 30, 3)
                img = simulate_image(g, det, [(mk, pt)], 0.3, settings=ImageSettings(I0=I0), rng=rng)
                truth = det.uv_to_px(pose.project(pt[None])[0])
                t0 = time.perf_counter()
                p, I0e = attenuation(img)
                b = find_blobs(p, I0e)[0]
                loc = ball_centroid(p, b) if kind == "ball" else cone_line_fit(p, b)
                t1 = time.perf_counter()
                s = np.linalg.norm(pt - pose.source_mm) / np.linalg.norm(
                    det.pixel_position(pose, loc.row, loc.col) - pose.source_mm)
                f = fit_marker(img, I0e, pose, det, mk, (loc.row, loc.col), s)
                t2 = time.perf_counter()
                tb += t1 - t0
                tf += t2 - t0
                base.append([loc.row - truth[0], loc.col - truth[1]])
                fit.append([f.row - truth[0], f.col - truth[1]])
                std.append(math.hypot(*f.std_px))
                crl.append(marker_crlb(pose, det, mk, pt, I0)["radial_px"])
            c = float(np.sqrt(np.mean(np.square(crl))))
            for name, e, t in ((loc.method, np.array(base), tb), ("model fit", np.array(fit), tf)):
                rms = float(np.sqrt((e**2).sum(1).mean()))
                sr = f"{np.sqrt(np.mean(np.square(std))) / rms:8.2f}" if name == "model fit" else f"{'':8s}"
                print(f"{kind:>6s} {I0:7.0e} {name:>22s} {e[:, 0].mean():9.4f} {e[:, 1].mean():9.4f} {rms:9.4f} "
                      f"{c:10.4f} {rms / c:9.2f} {sr} {t / trials:8.3f}")


def section7_from_images(seeds):
    g = section7_geometry()
    det = DetectorGrid.centred((1536, 1536), 0.1)
    c, A = section7_octahedron_pose()
    truth = parameter_vector(g, c)
    err = {"line fit": [], "model fit": []}
    prec, times = [], []
    for seed in range(seeds):
        with tempfile.TemporaryDirectory() as tmp:
            simulate_scan(tmp, g, det, 40.0, Marker("cone", 2.0, 8.0), c, A, [0, 180],
                          settings=ImageSettings(I0=1e4, blur_px=0.5), seed=seed)
            t0 = time.perf_counter()
            res = detect_scan(tmp)
            times.append((time.perf_counter() - t0) / 12)
        for name, m in (("line fit", res.first_pass), ("model fit", res.measurements)):
            r = calibrate(m, "two-view")
            err[name].append(parameter_vector(r.geometry, r.phantom_center_mm) - truth)
        prec += [q["std_px"] for v in res.measurements.views for q in v.extra["quality"].values()]
    sp = np.sqrt(np.mean(np.square(np.array(prec, dtype=float)), 0))  # RMS reported std: rows, columns (px)
    sig_uv = (float(sp[1]) * 0.1, float(sp[0]) * 0.1)  # u along the columns, v along the rows (mm)
    pred = two_view_std(g, Octahedron(40.0), c, A, sig_uv)
    print(f"\nsection 7 from cone images (I0 = 1e4, 0.1 mm pixels, blur 0.5 px), two-view formulas, {seeds} seeds:")
    print(f"{'':>22s} " + " ".join(f"{p:>9s}" for p in PARAMETERS))
    for name, e in err.items():
        print(f"{'RMS, ' + name:>22s} " + " ".join(f"{x:9.4f}" for x in np.sqrt(np.mean(np.square(e), 0))))
    print(f"{'implied by precision':>22s} " + " ".join(f"{x:9.4f}" for x in pred))
    print(f"{'paper (one run)':>22s}      0.005     0.008     0.013    0.0007     0.003     0.016     0.106"
          "     0.003     0.004     0.113")
    print(f"reported localisation precision of the model fit: {sp[1]:.4f} px across the cone axis (u), "
          f"{sp[0]:.4f} px along it (v); detection time {np.mean(times):.2f} s per image (all passes)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--seeds", type=int, default=10)
    a = ap.parse_args()
    if a.trials > 0:
        localiser_table(a.trials)
    section7_from_images(a.seeds)


if __name__ == "__main__":
    main()
