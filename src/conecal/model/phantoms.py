"""Calibration phantoms: the octahedron of section 4, the single point of section 5, point sets.

A phantom is a set of labelled points known in its own frame Otsh (offsets from its initial
point p0, eq. 30). Placing it in the scanner gives the points in Oxyz at stage angle 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from conecal.errors import ConecalError

__all__ = ["OCTAHEDRON_LABELS", "Octahedron", "PointPhantom", "PointSet", "rotation_h_then_t"]

#: Vertex labels of the octahedron: +t, +s, +h form a right-handed frame (eq. 30).
OCTAHEDRON_LABELS = ("+t", "-t", "+s", "-s", "+h", "-h")
_AXIS = {"t": 0, "s": 1, "h": 2}


def rotation_h_then_t(alpha1_rad: float, alpha2_rad: float) -> np.ndarray:
    """Orientation of Otsh as in section 7: from Oxyz, rotate by alpha1 about h, then alpha2 about t.

    Returns A (eq. 10): its columns are the t, s, h axes in Oxyz (body-fixed rotations).
    """
    c1, s1 = math.cos(alpha1_rad), math.sin(alpha1_rad)
    c2, s2 = math.cos(alpha2_rad), math.sin(alpha2_rad)
    Rh = np.array([[c1, -s1, 0.0], [s1, c1, 0.0], [0.0, 0.0, 1.0]])
    Rt = np.array([[1.0, 0.0, 0.0], [0.0, c2, -s2], [0.0, s2, c2]])
    return Rh @ Rt


def _check_rotation(A) -> np.ndarray:
    A = np.asarray(A, dtype=float)
    if A.shape != (3, 3) or not np.all(np.isfinite(A)):
        raise ConecalError("an orientation must be a finite 3x3 matrix")
    if not np.allclose(A.T @ A, np.eye(3), atol=1e-9) or np.linalg.det(A) < 0:
        raise ConecalError("an orientation must be a proper rotation matrix (orthonormal, det = +1)")
    return A


@dataclass(frozen=True)
class Octahedron:
    """Six points at the vertices of an octahedron, 2 * delta_mm between opposite vertices (eq. 30)."""

    delta_mm: float

    def __post_init__(self):
        if not (math.isfinite(self.delta_mm) and self.delta_mm > 0):
            raise ConecalError(f"the octahedron's delta_mm must be a positive number, got {self.delta_mm}")

    kind = "octahedron"
    labels = OCTAHEDRON_LABELS

    @property
    def offsets_mm(self) -> np.ndarray:
        """Delta p of each vertex in Otsh, shape (6, 3), in the order of :data:`OCTAHEDRON_LABELS`."""
        out = np.zeros((6, 3))
        for k, lab in enumerate(self.labels):
            out[k, _AXIS[lab[1]]] = self.delta_mm if lab[0] == "+" else -self.delta_mm
        return out

    def points_mm(self, center_mm=(0.0, 0.0, 0.0), R_phantom2scanner=np.eye(3)) -> dict:
        """Vertices in Oxyz at stage angle 0: p = p0 + A Delta p (eq. 10)."""
        A = _check_rotation(R_phantom2scanner)
        c = np.asarray(center_mm, dtype=float)
        return {lab: c + A @ d for lab, d in zip(self.labels, self.offsets_mm)}

    def to_spec(self) -> dict:
        return {"kind": "octahedron", "delta_mm": float(self.delta_mm)}


@dataclass(frozen=True)
class PointPhantom:
    """A single point on a circle of radius ``radius_mm`` about the rotation axis (section 5)."""

    radius_mm: float

    def __post_init__(self):
        if not (math.isfinite(self.radius_mm) and self.radius_mm > 0):
            raise ConecalError(f"the point phantom's radius_mm must be a positive number, got {self.radius_mm}")

    kind = "point"
    labels = ("p",)

    def points_mm(self, z_mm: float = 10.0, angle0_rad: float = 0.0) -> dict:
        """The point at stage angle 0: (r cos a0, r sin a0, z0) (eq. 38)."""
        return {"p": np.array([self.radius_mm * math.cos(angle0_rad), self.radius_mm * math.sin(angle0_rad), z_mm])}

    def to_spec(self) -> dict:
        return {"kind": "point", "radius_mm": float(self.radius_mm)}


@dataclass(frozen=True)
class PointSet:
    """Any known set of labelled points, coordinates in the phantom's own frame (mm)."""

    points: dict = field(default_factory=dict)

    kind = "points"

    def __post_init__(self):
        pts = {}
        for lab, p in self.points.items():
            a = np.asarray(p, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ConecalError(f"point {lab!r} of the point set must be three finite numbers")
            pts[str(lab)] = a
        if len(pts) < 1:
            raise ConecalError("a point set needs at least one point")
        object.__setattr__(self, "points", pts)

    @property
    def labels(self) -> tuple:
        return tuple(self.points)

    @property
    def offsets_mm(self) -> np.ndarray:
        return np.array([self.points[k] for k in self.labels])

    def points_mm(self, center_mm=(0.0, 0.0, 0.0), R_phantom2scanner=np.eye(3)) -> dict:
        A = _check_rotation(R_phantom2scanner)
        c = np.asarray(center_mm, dtype=float)
        return {lab: c + A @ p for lab, p in self.points.items()}

    def to_spec(self) -> dict:
        return {"kind": "points", "points_mm": {k: [float(x) for x in v] for k, v in self.points.items()}}
