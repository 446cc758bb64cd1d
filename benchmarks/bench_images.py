"""The model fit on images its own model did not make.

1. The section 7 markers (cones 8 mm high with a 2 mm base radius, balls of 1 mm radius, at the
   vertices of the 40 mm octahedron, views 0 and 180 deg, one marker per image, I0 = 1e4,
   0.1 mm pixels) rendered by ``tests/independent_render.py``: chords searched along each ray
   with the solid's signed distance, 7 x 7 point rays per pixel, the detector's PSF applied
   before the pixels integrate (a Gaussian of 0.5 px; a double Gaussian, 80 % 0.5 px + 20 %
   2.5 px; a 2-D Lorentzian, gamma 0.35 px, tails as r^-3), optionally 5 % scatter with a 50 %
   gradient. Each marker is fitted three ways: the blur given as 0.5 px, the blur fitted, the
   blur and the size fitted. Bias: the fit of the noise-free image; RMS: over ``--seeds``
   Poisson images; CRLB: of the fit's own model (the same unknowns), for scale.
2. Balls multiplied onto a real flat-corrected radiograph (axitom's ``radiogram.tif``, a Nikon
   XT H projection of a notched polymer bar: real noise, real blur, an object's shadow and its
   edges behind the markers): a grid of ball shadows over the whole image, the radiograph's
   noise topped up to Poisson at its own level.

Run: python benchmarks/bench_images.py [--seeds 10] [--radiograph PATH] [--quick] [--modes "M1;M2"] [--kinds cone]
(PATH defaults to tests/data/axitom/radiogram.tif.) Output: docs/benchmarks/images.txt; the fits
with an additive offset (scatter): docs/benchmarks/images_offset.txt (``--kinds cone --modes
"blur fitted;blur, offset fitted;blur, offset plane" --seeds 5 --no-radiograph``); a cone's size
by one scale: docs/benchmarks/images_scale.txt (``--kinds cone --modes "blur, size fitted;blur, scale fitted"
--seeds 5 --no-radiograph``).
"""

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from independent_render import render  # noqa: E402
from provenance import describe  # noqa: E402

from conecal.imaging.localise import fit_marker, fit_window, marker_crlb  # noqa: E402
from conecal.model.detector import DetectorGrid  # noqa: E402
from conecal.model.markers import Marker  # noqa: E402
from conecal.model.phantoms import Octahedron  # noqa: E402
from conecal.model.section7 import section7_geometry, section7_octahedron_pose  # noqa: E402
from conecal.imaging.render import shadow_box  # noqa: E402

# one reach (15 px) for every PSF: the rays of each marker are traced once, for all of them
PSFS = {"Gaussian 0.5 px": dict(kind="gauss", radius_px=15), "double Gaussian": dict(kind="double", radius_px=15),
        "Lorentzian": dict(kind="lorentz", radius_px=15),
        "Gaussian + 5 % scatter": dict(kind="gauss", radius_px=15, scatter=0.05, scatter_gradient=0.5)}
MODES = {"blur given": dict(blur_px=0.5), "blur fitted": dict(blur_px=None),
         "blur, size fitted": dict(blur_px=None, fit_size=True),
         "blur, scale fitted": dict(blur_px=None, fit_size="scale"),
         "blur, offset fitted": dict(blur_px=None, offset=True), "blur, offset plane": dict(blur_px=None, offset="plane")}
DEFAULT_MODES = ("blur given", "blur fitted", "blur, size fitted")


def _depth(pose, det, p, rc):
    F = np.asarray(pose.source_mm)
    return float(np.linalg.norm(p - F) / np.linalg.norm(det.pixel_position(pose, rc[0], rc[1]) - F))


def section7_cases(kind):
    """(pose, marker, point, truth rc, depth, render box) of each marker of the section 7 scan."""
    g = section7_geometry()
    det = DetectorGrid.centred((1536, 1536), 0.1)
    c, A = section7_octahedron_pose()
    mk = Marker(kind, 2.0 if kind == "cone" else 1.0, 8.0, 0.2)
    out = []
    for ang in (0.0, 180.0):
        pose = g.pose(math.radians(ang))
        for p in Octahedron(40.0).points_mm(c, A).values():
            rc = det.uv_to_px(pose.project(np.asarray(p)[None])[0])
            s = _depth(pose, det, p, rc)
            r0, r1, c0, c1 = fit_window(pose, det, mk, rc, s, fit_size=True)  # the largest window a fit reads
            out.append((pose, mk, np.asarray(p), rc, s, (r0 - 3, r1 + 3, c0 - 3, c1 + 3)))
    return det, out


def _fit(img, box, det, pose, mk, rc, s, I0, opts):
    r0, c0 = box[0], box[2]
    f = fit_marker(img, I0, pose, det, mk, (rc[0] + 0.3, rc[1] - 0.2), s * 1.002, origin=(r0, c0), **opts)
    return f.row - rc[0], f.col - rc[1]


def independent_table(kind, seeds, psfs, modes=DEFAULT_MODES):
    det, cases = section7_cases(kind)
    print(f"\n{kind}s of the section 7 scan ({len(cases)} markers), independent renderer, I0 = 1e4; "
          f"bias (px, row along the cone's axis, col) of the noise-free image; RMS (px) over {seeds} seeds")
    crlb = {}
    for name in modes:
        opts = MODES[name]
        b = [marker_crlb(pose, det, mk, p, 1e4, fit_blur=opts["blur_px"] is None, fit_size=opts.get("fit_size", False),
                         offset=opts.get("offset", False))["radial_px"] for pose, mk, p, *_ in cases]
        crlb[name] = float(np.sqrt(np.mean(np.square(b))))
    print(f"{'PSF':>24s} {'fit':>18s} {'bias row':>9s} {'bias col':>9s} {'RMS':>7s} {'CRLB':>7s} {'RMS/CRLB':>8s} "
          f"{'ms/fit':>7s}")
    rows = []
    fine = [{} for _ in cases]  # the traced rays of each marker, kept for every PSF
    for pname in psfs:
        popts = PSFS[pname]
        lams = [render(pose, det, [(mk.kind, p, mk.radius_mm, mk.height_mm, mk.mu_per_mm)], box, I0=1e4, fine=f,
                       **popts) for f, (pose, mk, p, rc, s, box) in zip(fine, cases)]
        for mname in modes:
            mopts = MODES[mname]
            bias = np.array([_fit(lam, box, det, pose, mk, rc, s, 1e4, mopts)
                             for lam, (pose, mk, p, rc, s, box) in zip(lams, cases)])
            err = []
            t0 = time.process_time()
            for seed in range(seeds):
                rng = np.random.default_rng(seed)
                for lam, (pose, mk, p, rc, s, box) in zip(lams, cases):
                    err.append(_fit(rng.poisson(lam).astype(float), box, det, pose, mk, rc, s, 1e4, mopts))
            ms = 1000 * (time.process_time() - t0) / max(len(err), 1)
            err = np.array(err)
            rms = float(np.sqrt((err ** 2).sum(1).mean())) if len(err) else float("nan")
            b = bias.mean(0)
            print(f"{pname:>24s} {mname:>18s} {b[0]:9.4f} {b[1]:9.4f} {rms:7.4f} {crlb[mname]:7.4f} "
                  f"{rms / crlb[mname]:8.2f} {ms:7.0f}", flush=True)
            rows.append((pname, mname, b, rms))
    return rows


def radiograph_table(path, seeds, positions=(6, 5)):
    """Balls multiplied onto a real flat-corrected radiograph, a grid of positions, blur fitted."""
    import tifffile

    rad = np.asarray(tifffile.imread(path), dtype=float)
    # the radiograph's noise in its open beam (left columns): counts per pixel I0 ~ mean / var
    flat = rad[100:1900, 20:300]
    d = np.diff(flat, axis=1) / math.sqrt(2)
    I0 = float(flat.mean() / d.var())
    g = section7_geometry()
    det = DetectorGrid.centred(rad.shape, 0.1)
    pose = g.pose(0.0)
    mk = Marker("ball", 1.0, 8.0, 0.2)
    nr, nc = positions
    print(f"\nballs (1 mm, shadow radius about 15 px) multiplied onto {Path(path).name} ({rad.shape[0]} x "
          f"{rad.shape[1]}, values {rad.min():.2f}-{rad.max():.2f}; noise of its open beam = Poisson at "
          f"I0 = {I0:.3g}), Gaussian PSF 0.5 px on the ball's shadow, the noise topped up to Poisson; "
          f"{nr} x {nc} positions x {seeds} sub-pixel shifts")
    print(f"{'where':>34s} {'n':>4s} {'bias row':>9s} {'bias col':>9s} {'RMS':>7s} {'CRLB':>7s} {'RMS/CRLB':>8s} "
          f"{'flags':>6s}")
    rng = np.random.default_rng(5)
    groups = {}
    for k in range(seeds):
        for i in range(nr):
            for j in range(nc):
                rc0 = np.array([150 + i * (rad.shape[0] - 300) / (nr - 1), 150 + j * (rad.shape[1] - 300) / (nc - 1)])
                rc0 = rc0 + rng.uniform(-0.5, 0.5, 2)
                p = np.asarray(pose.source_mm) + 0.66 * (det.pixel_position(pose, *rc0) - pose.source_mm)
                rc = det.uv_to_px(pose.project(p[None])[0])
                box = shadow_box(pose, det, mk, p, pad_px=20)
                r0, r1, c0, c1 = box
                bg = rad[r0:r1 + 1, c0:c1 + 1]
                lam = render(pose, det, [("ball", p, 1.0, 0.0, 0.2)], box, I0=I0, background=bg)
                # the radiograph's noise, scaled by the ball's transmission, topped up to Poisson
                T = lam / (I0 * bg)
                img = lam + rng.normal(0.0, 1.0, lam.shape) * np.sqrt(np.clip(I0 * bg * T * (1 - T), 0, None))
                f = fit_marker(img, I0 * float(np.median(bg)), pose, det, mk, (rc[0] + 0.3, rc[1] - 0.2),
                               _depth(pose, det, p, rc) * 1.002, blur_px=None, origin=(r0, c0))
                edge = float(np.ptp(np.log(bg[5:-5, 5:-5])))
                where = ("open beam" if bg.mean() > 0.93 and edge < 0.05 else
                         "behind the bar" if edge < 0.05 else "on an edge of the bar's shadow")
                crl = marker_crlb(pose, det, mk, p, I0 * float(bg.mean()), fit_blur=True)["radial_px"]
                groups.setdefault(where, []).append((f.row - rc[0], f.col - rc[1], crl, bool(f.flags)))
    allrows = [r for v in groups.values() for r in v]
    for where, v in list(groups.items()) + [("all", allrows)]:
        e = np.array([r[:2] for r in v])
        rms = float(np.sqrt((e ** 2).sum(1).mean()))
        c = float(np.sqrt(np.mean([r[2] ** 2 for r in v])))
        print(f"{where:>34s} {len(v):4d} {e[:, 0].mean():9.4f} {e[:, 1].mean():9.4f} {rms:7.4f} {c:7.4f} "
              f"{rms / c:8.2f} {sum(r[3] for r in v):6d}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--radiograph", default=str(ROOT / "tests" / "data" / "axitom" / "radiogram.tif"))
    ap.add_argument("--quick", action="store_true", help="the Gaussian PSF only, and 3 x 3 radiograph positions")
    ap.add_argument("--modes", default=";".join(DEFAULT_MODES), help=f"fits, separated by ;, of: {'; '.join(MODES)}")
    ap.add_argument("--kinds", default="cone,ball")
    ap.add_argument("--no-radiograph", action="store_true")
    a = ap.parse_args()
    modes = [m.strip() for m in a.modes.split(";")]
    print("bench_images.py:", describe())
    t0 = time.perf_counter()
    psfs = ["Gaussian 0.5 px"] if a.quick else list(PSFS)
    for kind in a.kinds.split(","):
        independent_table(kind, a.seeds, psfs, modes)
    if a.no_radiograph:
        pass
    elif Path(a.radiograph).exists():
        radiograph_table(a.radiograph, max(1, a.seeds // 5), (3, 3) if a.quick else (6, 5))
    else:
        print(f"\n(no radiograph at {a.radiograph}: give --radiograph PATH)")
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
