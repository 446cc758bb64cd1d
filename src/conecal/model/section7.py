"""The paper's section 7 setup: the scanner and the octahedron placement of its experiment."""

from __future__ import annotations

import math

import numpy as np

from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import rotation_h_then_t

__all__ = ["section7_geometry", "section7_octahedron_pose"]


def section7_geometry() -> ScannerGeometry:
    """The paper's section 7 scanner: F = (101, 1, 0) mm, R = (-50, 0, 0) mm, beta = -5, gamma = 4 deg.

    R = (-50, 0, 0) reproduces Table 1's D, Pu, Pv (see the paper notes); Table 3 prints Ry = 1.

    Examples
    --------
    >>> g = section7_geometry()
    >>> round(g.D_mm, 1)
    150.4
    """
    return ScannerGeometry.from_deg(beta_deg=-5.0, gamma_deg=4.0, source_mm=(101.0, 1.0), detector_ref_mm=(-50.0, 0.0, 0.0))


def section7_octahedron_pose():
    """Placement of the octahedron used by ``conecal demo``: centre and orientation A (eq. 10).

    The paper rotates Otsh by alpha1 about h, then alpha2 about t without giving the angles;
    conecal's demo uses alpha1 = 30 deg, alpha2 = 20 deg and the centre (1, -2, 3) mm.
    """
    return np.array([1.0, -2.0, 3.0]), rotation_h_then_t(math.radians(30.0), math.radians(20.0))
