"""Planning a calibration: predicted accuracy of a setup, and a better phantom placement.

For a planned setup (a geometry guess, octahedron size, centre and orientation, marker noise,
stage angles) :func:`predict_accuracy` gives, for every parameter,

* the standard deviation of the paper's two-view formulas (first-order propagation of the
  marker noise through the formulas, by numerical differentiation);
* the paper's error bounds (47)-(57) for a maximal marker error of 3 sigma;
* the Cramer-Rao bound with two views, and with all planned views (the refined fit reaches it).

:func:`suggest_placement` searches phantom centres and orientations for the one with the
smallest predicted errors, turning the paper's section 8 remark (small |p0|, close to the line
FP) into numbers.
"""

from __future__ import annotations

import math

import numpy as np

from conecal.calibration.analytic import calibrate
from conecal.uncertainty.bounds import paper_bounds
from conecal.errors import ConecalError
from conecal.measurements import Measurements, View
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import PARAMETERS, parameter_vector, std_vector
from conecal.model.phantoms import Octahedron, rotation_h_then_t
from conecal.uncertainty.crlb import crlb

__all__ = ["predict_accuracy", "suggest_placement", "format_plan"]

def two_view_std(geometry: ScannerGeometry, phantom: Octahedron, center_mm, R_phantom2scanner, noise_mm: float,
                 angles_deg=(0.0, 180.0)) -> np.ndarray:
    """Standard deviation of the two-view formulas, to first order in the marker noise.

    ``noise_mm`` is one standard deviation for u and v, or a pair (sigma_u, sigma_v).

    Examples
    --------
    The section 7 setup with 0.01 mm of noise on every marker (in the order of
    :data:`conecal.model.parameters.PARAMETERS`: D is the fifth):

    >>> from conecal.model.section7 import section7_geometry, section7_octahedron_pose
    >>> c, A = section7_octahedron_pose()
    >>> std = two_view_std(section7_geometry(), Octahedron(40.0), c, A, 0.01)
    >>> print(f"D: {std[4]:.3f} mm")
    D: 0.067 mm
    """
    pts = phantom.points_mm(center_mm, R_phantom2scanner)
    labels = list(pts)
    P = np.array([pts[k] for k in labels])
    uv0 = np.array([geometry.project(P, math.radians(a)) for a in angles_deg])

    def params(uv):
        views = [View(angle_deg=float(a), markers={k: uv[i, j] for j, k in enumerate(labels)})
                 for i, a in enumerate(angles_deg)]
        r = calibrate(Measurements(phantom=phantom, views=views), "two-view")
        return parameter_vector(r.geometry, r.phantom_center_mm)

    flat = uv0.ravel()
    h = 1e-5
    J = np.empty((len(PARAMETERS), flat.size))
    for i in range(flat.size):
        up, dn = flat.copy(), flat.copy()
        up[i] += h
        dn[i] -= h
        J[:, i] = (params(up.reshape(uv0.shape)) - params(dn.reshape(uv0.shape))) / (2 * h)
    sig = np.broadcast_to(np.asarray(noise_mm, dtype=float), (2,))  # (sigma_u, sigma_v) or one for both
    w = np.tile(sig, flat.size // 2)
    return np.sqrt(((J * w) ** 2).sum(1))


def predict_accuracy(geometry: ScannerGeometry, delta_mm: float, center_mm, R_phantom2scanner, noise_mm: float,
                     angles_deg) -> dict:
    """Predicted accuracy of every parameter for a planned octahedron calibration.

    Returns a dict with ``parameters`` (names), ``two_view_std``, ``paper_bound`` (NaN where the
    paper gives none), ``crlb_two_views`` and ``crlb_all_views`` (arrays in the same order).
    """
    ph = Octahedron(delta_mm)
    A = np.asarray(R_phantom2scanner, dtype=float)
    c = np.asarray(center_mm, dtype=float)
    angles = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    tv = two_view_std(geometry, ph, c, A, noise_mm)
    b = paper_bounds(geometry, ph, c, A, 3 * noise_mm)
    bound = np.array([b.get(p, np.nan) for p in PARAMETERS])
    c2 = std_vector(crlb(geometry, ph, angles_deg=[0.0, 180.0], noise_mm=noise_mm, center_mm=c, R_phantom2scanner=A)["std"])
    cn = std_vector(crlb(geometry, ph, angles_deg=angles, noise_mm=noise_mm, center_mm=c, R_phantom2scanner=A)["std"])
    return {"parameters": PARAMETERS, "two_view_std": tv, "paper_bound": bound, "crlb_two_views": c2,
            "crlb_all_views": cn, "n_views": int(angles.size), "noise_mm": float(noise_mm),
            "distance_to_FP_mm": _distance_to_FP(geometry, c), "center_norm_mm": float(np.linalg.norm(c))}


def _distance_to_FP(g: ScannerGeometry, c) -> float:
    xi = g.R_scanner2det[0]
    d = np.asarray(c) - g.source
    return float(np.linalg.norm(d - (d @ xi) * xi))


def placement_score(vec: np.ndarray, D: float) -> float:
    """One number for a placement: RMS of the mm errors, angles counted as their effect at distance D."""
    mm = [vec[PARAMETERS.index(k)] for k in ("Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm")]
    ang = [math.radians(vec[PARAMETERS.index(k)]) * D for k in ("beta_deg", "gamma_deg")]
    return float(np.sqrt(np.mean(np.square(mm + ang))))


def suggest_placement(geometry: ScannerGeometry, delta_mm: float, noise_mm: float, angles_deg,
                      detector_half_size_mm=None, n_grid: int = 5) -> list[dict]:
    """Search phantom centres and orientations; return the placements ranked by predicted error.

    Centres are searched along the central ray (x), across (y) and in height (z); orientations
    over the rotation about h (alpha1) and the tilt of h from the axis (alpha2), as in section 7.
    A placement is allowed if every vertex lies between source and detector and, when
    ``detector_half_size_mm`` is given, projects inside the detector (|u|, |v| from R).
    """
    g = geometry
    ph = Octahedron(delta_mm)
    Fx = g.source_mm[0]
    xs = np.linspace(-0.35, 0.35, n_grid) * Fx
    ys = np.linspace(-0.15, 0.15, 3) * Fx
    zs = np.linspace(-0.2, 0.2, 3) * Fx
    a1s, a2s = (0.0, 20.0, 35.0), (10.0, 20.0, 35.0)
    ang = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    sub = ang[:: max(1, ang.size // 12)]  # the ranking needs the trend, not every view
    out = []
    for x in xs:
        for y in ys:
            for z in zs:
                for a1 in a1s:
                    for a2 in a2s:
                        c = np.array([x, y, z])
                        A = rotation_h_then_t(math.radians(a1), math.radians(a2))
                        pts = np.array(list(ph.points_mm(c, A).values()))
                        r = np.hypot(pts[:, 0], pts[:, 1]).max()
                        if r >= 0.9 * Fx:
                            continue
                        try:
                            uv = g.project(pts, np.radians(sub))
                        except ConecalError:  # a vertex behind the source
                            continue
                        if detector_half_size_mm is not None and np.abs(uv).max() > detector_half_size_mm:
                            continue
                        try:
                            v = std_vector(crlb(g, ph, angles_deg=sub, noise_mm=noise_mm, center_mm=c,
                                                R_phantom2scanner=A)["std"])
                        except (ConecalError, np.linalg.LinAlgError):  # a degenerate placement
                            continue
                        # scale to the full number of views (the CRLB falls as 1 / sqrt(n))
                        v = v * math.sqrt(sub.size / ang.size)
                        out.append({"center_mm": c.tolist(), "alpha1_deg": a1, "alpha2_deg": a2,
                                    "score_mm": placement_score(v, g.D_mm), "crlb": v,
                                    "distance_to_FP_mm": _distance_to_FP(g, c), "center_norm_mm": float(np.linalg.norm(c))})
    out.sort(key=lambda d: d["score_mm"])
    return out


def format_plan(pred: dict) -> str:
    lines = [f"{'parameter':>10s} {'two-view std':>13s} {'paper bound':>12s} {'CRLB 2 views':>13s} "
             f"{'CRLB ' + str(pred['n_views']) + ' views':>15s}"]
    for i, p in enumerate(pred["parameters"]):
        b = pred["paper_bound"][i]
        lines.append(f"{p:>10s} {pred['two_view_std'][i]:13.5f} {(f'{b:12.4f}' if np.isfinite(b) else ' ' * 11 + '-')} "
                     f"{pred['crlb_two_views'][i]:13.5f} {pred['crlb_all_views'][i]:15.5f}")
    return "\n".join(lines)
