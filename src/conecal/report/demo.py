"""The paper's section 7 experiment, simulated end to end: what ``conecal demo`` prints.

:func:`section7_demo` and :func:`section7_many_seeds` are generators of text blocks, so that a
caller can show each block as soon as it is computed.

Examples
--------
>>> from conecal.report.demo import section7_demo
>>> text = "\\n".join(section7_demo(markers_only=True, noise_mm=0.01, seed=1))
>>> "paper residual" in text
True
"""

from __future__ import annotations

import tempfile
from typing import Iterator

import numpy as np
from tqdm import tqdm

from conecal.calibration.analytic import calibrate
from conecal.calibration.from_images import detect_scan
from conecal.calibration.pipeline import calibrate_best
from conecal.imaging.simulate import simulate_scan
from conecal.measurements import simulate_markers
from conecal.model.detector import DetectorGrid
from conecal.model.markers import ImageSettings, Marker
from conecal.model.parameters import std_by_parameter
from conecal.model.phantoms import Octahedron
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.report.figures import PAPER_RESIDUALS, parameter_table
from conecal.report.summary import format_summary

__all__ = ["section7_demo", "section7_many_seeds"]

_DELTA_MM = 40.0
_CONE = Marker(kind="cone", radius_mm=2.0, height_mm=8.0, mu_per_mm=0.2)


def _header(g, c) -> list[str]:
    return ["conecal demo: the paper's section 7 scanner, simulated end to end",
            f"  truth: F = (101, 1, 0) mm, R = (-50, 0, 0) mm, beta = -5 deg, gamma = 4 deg, D = {g.D_mm:.3f} mm",
            f"  phantom: octahedron, Delta = 40 mm, centre {tuple(c.tolist())} mm, rotated 30 deg about h then 20 deg "
            "about t"]


def _extra(c, r) -> dict:
    return {"x0_mm": (c[0], r.phantom_center_mm[0]), "y0_mm": (c[1], r.phantom_center_mm[1]),
            "z0_mm": (c[2], r.phantom_center_mm[2])}


def _simulated_detection(g, c, A, i0: float, seed, progress: bool):
    det = DetectorGrid.centred((1536, 1536), 0.1)
    with tempfile.TemporaryDirectory(prefix="conecal-demo-") as tmp:
        simulate_scan(tmp, g, det, _DELTA_MM, _CONE, c, A, [0.0, 180.0], settings=ImageSettings(I0=i0, blur_px=0.5),
                      seed=seed, progress=progress)
        return detect_scan(tmp, progress=progress)


def section7_demo(*, markers_only: bool = False, noise_mm: float = 0.01, i0: float = 1e4, seed: int = 2019,
                  progress: bool = False) -> Iterator[str]:
    """The section 7 setup: simulate, localise, calibrate; tables beside the paper's Tables 1-3.

    Parameters
    ----------
    markers_only : bool
        Skip the images: marker positions with Gaussian noise of ``noise_mm``.
    noise_mm : float
        Marker noise with ``markers_only``.
    i0 : float
        Photons per unattenuated pixel of the simulated cone images.
    seed : int
    progress : bool
        Progress bars on stderr.

    Yields
    ------
    str
        Blocks of text, in the order they are computed.
    """
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    ph = Octahedron(_DELTA_MM)
    yield "\n".join(_header(g, c))
    if markers_only:
        yield (f"  markers: views at 0 and 180 deg, Gaussian noise {noise_mm:g} mm (= {noise_mm / 0.1:g} px), "
               f"seed {seed}")
        m = simulate_markers(g, ph, ph.points_mm(c, A), [0.0, 180.0], noise_mm=noise_mm, rng=seed)
    else:
        yield (f"  images, as the paper: a cone (8 mm high, 2 mm base radius) at each vertex, views at 0 and 180 deg, "
               f"1536 x 1536 pixels of 0.1 mm, I0 = {i0:g} photons, blur 0.5 px, Poisson noise, seed {seed}")
        res = _simulated_detection(g, c, A, i0, seed, progress)
        m = res.measurements
        line = calibrate(res.first_pass, "two-view")
        yield "\n1. the paper's way: cone apex from two straight edges (eqs. 58-59), the two-view formulas:\n"
        yield parameter_table(g, line.geometry, extra_rows=_extra(c, line))
        yield "\n2. conecal's default localiser (model fit of the whole cone shadow), the two-view formulas:\n"
    r = calibrate(m, "two-view")
    yield parameter_table(g, r.geometry, extra_rows=_extra(c, r))
    ref = calibrate_best(m, "refine")
    yield ("\n" + ("3" if not markers_only else "2") + ". the same markers, refined by least squares, with one standard "
           "deviation:\n")
    yield parameter_table(g, ref.geometry, std=std_by_parameter(ref.std), extra_rows=_extra(c, ref))
    yield ""
    yield format_summary(ref)
    yield ("\nThe paper's residuals come from one noisy run; expect residuals of the same size or smaller, not the same "
           "values. More views shrink every error: conecal calibrate refines over all of them.")


def section7_many_seeds(*, seeds: int, seed: int = 2019, i0: float = 1e4, progress: bool = False) -> Iterator[str]:
    """The section 7 setup from cone images over several seeds: RMS residuals beside the paper's.

    Parameters
    ----------
    seeds : int
        How many seeds, from ``seed`` on.
    seed : int
    i0 : float
    progress : bool

    Yields
    ------
    str
        Blocks of text.
    """
    g = section7_geometry()
    c, A = section7_octahedron_pose()
    yield "\n".join(_header(g, c))
    truth = g.parameters()
    res = {"paper line fit": [], "conecal model fit": []}
    yield (f"  cone images at I0 = {i0:g}, blur 0.5 px, views at 0 and 180 deg; {seeds} seeds "
           f"(from {seed}), the two-view formulas")
    it = range(seed, seed + seeds)
    for s in (tqdm(it, desc="seeds", unit="seed") if progress else it):
        d = _simulated_detection(g, c, A, i0, s, False)
        for name, m in (("paper line fit", d.first_pass), ("conecal model fit", d.measurements)):
            est = calibrate(m, "two-view").geometry.parameters()
            res[name].append([est[k] - truth[k] for k in truth])
    lines = [f"\nRMS residual over {seeds} seeds (mm, deg):\n", f"{'':>20s} " + " ".join(f"{k:>10s}" for k in truth)]
    for name, e in res.items():
        lines.append(f"{name:>20s} " + " ".join(f"{x:10.4f}" for x in np.sqrt(np.mean(np.square(e), 0))))
    lines.append(f"{'paper (one run)':>20s} " + " ".join(f"{abs(PAPER_RESIDUALS[k]):10.4f}" for k in truth))
    yield "\n".join(lines)
