"""Marker localisation: bias and RMS error of each localiser next to the Cramer-Rao bound and the
model fit's time per marker; the centre's bias on a non-flat background (a gradient, a plastic
cylinder) with each background model; the section 7 setup from cone images over ten seeds;
detection time per image.

Run: python benchmarks/bench_localise.py [--trials 30] [--seeds 10] [--no-background]
"""

import argparse
import math
import tempfile
import time

import numpy as np

from provenance import describe

from scipy.ndimage import gaussian_filter

from conecal.imaging.localise import (attenuation, ball_centroid, cone_line_fit, find_blobs, fit_marker, fit_window,
                                      marker_crlb)
from conecal.imaging.render import render_patch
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
          "blur 0.5 px, Poisson noise; the model fit with its default quadratic background")
    print("CRLB: of the fitted model (quadratic background); CRLB0: of a known flat background; "
          "ms/fit: the model fit alone (CPU time, one core)")
    # the first fit compiles numba's kernels (or loads them from its cache): not in the times
    warm = Marker("ball", 1.0, 8.0, 0.2), Marker("cone", 2.0, 8.0, 0.2)
    for mk in warm:
        pt = np.array([1.0, 2.0, 3.0])
        img = simulate_image(g, det, [(mk, pt)], 0.3, noise=False)
        fit_marker(img, 1e4, pose, det, mk, det.uv_to_px(pose.project(pt[None])[0]), 0.66)
    print(f"{'marker':>6s} {'I0':>7s} {'localiser':>22s} {'bias row':>9s} {'bias col':>9s} {'RMS (px)':>9s} "
          f"{'CRLB (px)':>10s} {'RMS/CRLB':>9s} {'RMS/CRLB0':>9s} {'std/RMS':>8s} {'ms/fit':>7s}")
    for kind in ("ball", "cone"):
        mk = Marker(kind, 1.0 if kind == "ball" else 2.0, 8.0, 0.2)
        for I0 in (1e3, 1e4, 1e5):
            rng = np.random.default_rng(int(I0) + (0 if kind == "ball" else 7))
            base, fit, std, crl, crl0 = [], [], [], [], []
            tb = tf = 0.0
            for _ in range(trials):
                pt = rng.uniform(-30, 30, 3)
                img = simulate_image(g, det, [(mk, pt)], 0.3, settings=ImageSettings(I0=I0), rng=rng)
                truth = det.uv_to_px(pose.project(pt[None])[0])
                t0 = time.process_time()
                p, I0e = attenuation(img)
                b = find_blobs(p, I0e)[0]
                loc = ball_centroid(p, b) if kind == "ball" else cone_line_fit(p, b)
                t1 = time.process_time()
                s = np.linalg.norm(pt - pose.source_mm) / np.linalg.norm(
                    det.pixel_position(pose, loc.row, loc.col) - pose.source_mm)
                f = fit_marker(img, I0e, pose, det, mk, (loc.row, loc.col), s)
                t2 = time.process_time()
                tb += t1 - t0
                tf += t2 - t1
                base.append([loc.row - truth[0], loc.col - truth[1]])
                fit.append([f.row - truth[0], f.col - truth[1]])
                std.append(math.hypot(*f.std_px))
                crl.append(marker_crlb(pose, det, mk, pt, I0)["radial_px"])
                crl0.append(marker_crlb(pose, det, mk, pt, I0, background="none")["radial_px"])
            c = float(np.sqrt(np.mean(np.square(crl))))
            c0 = float(np.sqrt(np.mean(np.square(crl0))))
            for name, e, t in ((loc.method, np.array(base), tb), ("model fit", np.array(fit), tf)):
                rms = float(np.sqrt((e**2).sum(1).mean()))
                sr = f"{np.sqrt(np.mean(np.square(std))) / rms:8.2f}" if name == "model fit" else f"{'':8s}"
                print(f"{kind:>6s} {I0:7.0e} {name:>22s} {e[:, 0].mean():9.4f} {e[:, 1].mean():9.4f} {rms:9.4f} "
                      f"{c:10.4f} {rms / c:9.2f} {rms / c0:9.2f} {sr} {1000 * t / trials:7.1f}")


def ball_on_background(g, det, pose, mk, pt, I0, bg_att, *, blur=0.5, half=40, rng=None):
    """An image of one ball whose rays also cross a smooth background attenuation bg_att(rows, cols).

    The ball's transmission (4 x 4 sub-pixel rays) times exp(-bg_att), then the detector blur:
    the holder's attenuation adds to the ball's along each ray, before the blur. Noise-free
    unless ``rng`` is given.
    """
    rc = det.uv_to_px(pose.project(pt[None])[0])
    r0, c0 = int(rc[0]) - half, int(rc[1]) - half
    n = 2 * half + 1
    m = int(math.ceil(4 * blur)) + 1
    rows, cols = np.arange(r0 - m, r0 + n + m), np.arange(c0 - m, c0 + n + m)
    T = render_patch(pose, det, [(mk, pt)], rows, cols, I0=1.0, supersample=4)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    lam = gaussian_filter(I0 * T * np.exp(-bg_att(rr, cc)), blur, mode="nearest")[m:-m, m:-m]
    img = np.full(det.shape, float(I0))
    img[r0:r0 + n, c0:c0 + n] = rng.poisson(lam) if rng is not None else lam
    return img, rc


def gradient_background(rc, total=0.2, width=40.0, angle=0.6):
    """Attenuation changing by ``total`` over ``width`` px (the fit's window) along a direction."""
    e = (math.sin(angle), math.cos(angle))
    return lambda r, c: total * ((r - rc[0]) * e[0] + (c - rc[1]) * e[1]) / width


def cylinder_background(rc, x_frac, radius_px=300.0, mu_px=0.00134):
    """A plastic cylinder along the image's columns (the rotation axis), its axis ``x_frac`` of its
    radius to the left of the ball: attenuation 2 mu sqrt(R^2 - x^2) (mu_px: mu times the pixel in
    the object; 300 px and 0.00134 are a 20 mm PMMA-like holder with mu 0.02 / mm at 1.5 x)."""
    ca = rc[1] - x_frac * radius_px
    return lambda r, c: 2 * mu_px * np.sqrt(np.clip(radius_px ** 2 - (c - ca) ** 2, 0, None))


def background_table(trials):
    g = section7_geometry()
    det = DetectorGrid.centred((1536, 1536), 0.1)
    pose = g.pose(0.3)
    mk = Marker("ball", 1.0, 8.0, 0.2)
    pt = np.array([5.0, -3.0, 10.0])
    models = ("none", "plane", "quadratic", "cubic")
    cases = [("flat", lambda rc: (lambda r, c: 0.0 * r)),
             ("gradient 20 % over the window", gradient_background),
             ("cylinder, ball at 0.5 R", lambda rc: cylinder_background(rc, 0.5)),
             ("cylinder, ball at 0.85 R", lambda rc: cylinder_background(rc, 0.85)),
             ("cylinder x2 mu, at 0.85 R", lambda rc: cylinder_background(rc, 0.85, mu_px=0.003))]
    print("\ncentre bias (px) of one ball (1 mm, 15 px shadow radius) on a non-flat background, I0 = 1e4, blur 0.5 px:"
          " noise-free images (the bias itself); in brackets the mean error over "
          f"{trials} noisy images +- its standard error")
    print(f"{'background':>30s} {'attenuation in window':>22s} " + " ".join(f"{m:>22s}" for m in models))
    for name, make in cases:
        img, rc = ball_on_background(g, det, pose, mk, pt, 1e4, lambda r, c: 0.0 * r)
        bg = make(rc)
        img, _ = ball_on_background(g, det, pose, mk, pt, 1e4, bg)
        s = float(np.linalg.norm(pt - pose.source_mm) / np.linalg.norm(det.pixel_position(pose, *rc) - pose.source_mm))
        box = fit_window(pose, det, mk, rc, s)
        rr, cc = np.meshgrid(np.arange(box[0], box[1] + 1), np.arange(box[2], box[3] + 1), indexing="ij")
        a = bg(rr, cc)
        cells = []
        rng = np.random.default_rng(3)
        noisy = [ball_on_background(g, det, pose, mk, pt, 1e4, bg, rng=rng)[0] for _ in range(trials)]
        for model in models:
            f = fit_marker(img, 1e4, pose, det, mk, (rc[0] + 0.1, rc[1] - 0.1), s, background=model)
            bias = math.hypot(f.row - rc[0], f.col - rc[1])
            e = np.array([[q.row - rc[0], q.col - rc[1]] for q in
                          (fit_marker(im, 1e4, pose, det, mk, (rc[0] + 0.1, rc[1] - 0.1), s, background=model)
                           for im in noisy)])
            me = math.hypot(*e.mean(0))
            se = float(np.sqrt((e.var(0) / len(e)).sum()))
            cells.append(f"{bias:7.4f} ({me:.3f}+-{se:.3f})")
        print(f"{name:>30s} {f'{a.min():.2f} .. {a.max():.2f}':>22s} " + " ".join(f"{c:>22s}" for c in cells))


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
    ap.add_argument("--no-background", action="store_true", help="leave out the background table")
    a = ap.parse_args()
    print("bench_localise.py:", describe())
    if a.trials > 0:
        localiser_table(a.trials)
    if not a.no_background:
        background_table(max(a.trials, 10))
    if a.seeds > 0:
        section7_from_images(a.seeds)


if __name__ == "__main__":
    main()
