"""Simulated marker measurements: project known points through a known geometry, add noise."""

from __future__ import annotations

import math

import numpy as np

from conecal.io.formats import Measurements, View
from conecal.model.geometry import ScannerGeometry

__all__ = ["simulate_markers", "section7_geometry", "section7_octahedron_pose"]


def section7_geometry() -> ScannerGeometry:
    """The paper's section 7 scanner: F = (101, 1, 0) mm, R = (-50, 0, 0) mm, beta = -5, gamma = 4 deg.

    R = (-50, 0, 0) reproduces Table 1's D, Pu, Pv (see the paper notes); Table 3 prints Ry = 1.
    """
    return ScannerGeometry.from_deg(beta_deg=-5.0, gamma_deg=4.0, source_mm=(101.0, 1.0), detector_ref_mm=(-50.0, 0.0, 0.0))


def section7_octahedron_pose():
    """Placement of the octahedron used by ``conecal demo``: centre and orientation A (eq. 10).

    The paper rotates Otsh by alpha1 about h, then alpha2 about t without giving the angles;
    conecal's demo uses alpha1 = 30 deg, alpha2 = 20 deg and the centre (1, -2, 3) mm.
    """
    from conecal.model.phantoms import rotation_h_then_t

    return np.array([1.0, -2.0, 3.0]), rotation_h_then_t(math.radians(30.0), math.radians(20.0))


def simulate_markers(geometry: ScannerGeometry, phantom, points_mm: dict, angles_deg, *, shifts_mm=None,
                     shift_direction=None, noise_mm: float = 0.0, rng=None, outliers=None) -> Measurements:
    """Project phantom points at the given stage angles and add Gaussian noise.

    Parameters
    ----------
    geometry : ScannerGeometry
    phantom : Octahedron, PointPhantom or PointSet
        Written into the measurements' ``phantom`` block.
    points_mm : dict
        Label -> point in Oxyz at stage angle 0 (e.g. ``phantom.points_mm(...)``).
    angles_deg : array_like of shape (V,)
    shifts_mm : array_like of shape (V,), optional
        Shift along ``shift_direction`` for each view (default 0).
    noise_mm : float
        Standard deviation of the Gaussian noise added to u and v.
    rng : numpy.random.Generator or int, optional
    outliers : tuple (fraction, min_mm, max_mm), optional
        Displace this fraction of the markers by a random amount in [min_mm, max_mm].
    """
    rng = np.random.default_rng(rng)
    angles_deg = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    shifts = np.zeros_like(angles_deg) if shifts_mm is None else np.broadcast_to(np.asarray(shifts_mm, dtype=float), angles_deg.shape)
    labels = list(points_mm)
    P = np.array([points_mm[k] for k in labels])
    n = len(labels)
    # draw all the noise first, then the outliers: the same seed gives the same noise with and without outliers
    noise = rng.normal(0.0, noise_mm, (angles_deg.size, n, 2)) if noise_mm > 0 else np.zeros((angles_deg.size, n, 2))
    if outliers is not None:
        frac, lo, hi = outliers
        hit = rng.random((angles_deg.size, n)) < frac
        ang = rng.uniform(0, 2 * np.pi, (angles_deg.size, n))
        mag = rng.uniform(lo, hi, (angles_deg.size, n))
        noise = noise + (hit * mag)[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    views = []
    for k, (a, s) in enumerate(zip(angles_deg, shifts)):
        uv = geometry.project(P, math.radians(a), s, shift_direction) + noise[k]
        views.append(View(angle_deg=float(a), shift_mm=float(s), markers={lab: uv[i] for i, lab in enumerate(labels)}))
    return Measurements(phantom=phantom, views=tuple(views))
