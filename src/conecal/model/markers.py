"""Physical markers (balls and cones) and the settings of simulated images: value objects."""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from conecal.errors import ConecalError

__all__ = ["Marker", "ImageSettings"]


@dataclass(frozen=True)
class Marker:
    """A physical marker: ``kind`` "ball" (radius_mm) or "cone" (radius_mm of the base, height_mm)."""

    kind: str = "ball"
    radius_mm: float = 1.0
    height_mm: float = 8.0
    mu_per_mm: float = 0.2

    def __post_init__(self):
        if self.kind not in ("ball", "cone"):
            raise ConecalError(f"unknown marker {self.kind!r}; use 'ball' or 'cone'")
        for name in ("radius_mm", "height_mm", "mu_per_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConecalError(f"marker {name} must be positive, got {v}")

    def bounding_points(self, point_mm) -> np.ndarray:
        """Points whose projections bound the marker's shadow."""
        p = np.asarray(point_mm, dtype=float)
        if self.kind == "ball":
            d = np.array([[sx, sy, sz] for sx in (-1, 0, 1) for sy in (-1, 0, 1) for sz in (-1, 0, 1)], dtype=float)
            return p + 1.8 * self.radius_mm * d  # generous: the shadow is the projection of the sphere
        a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        base = p + np.stack([self.radius_mm * np.cos(a), self.radius_mm * np.sin(a), -self.height_mm + 0 * a], 1)
        return np.vstack([p, base])

    def to_spec(self) -> dict:
        d = {"marker": self.kind, "marker_radius_mm": self.radius_mm, "marker_mu_per_mm": self.mu_per_mm}
        if self.kind == "cone":
            d["marker_height_mm"] = self.height_mm
        return d


@dataclass(frozen=True)
class ImageSettings:
    """How images are made: photons, blur, supersampling, focal spot, flat and dark."""

    I0: float = 1e4
    blur_px: float = 0.5
    supersample: int = 4
    focal_spot_mm: float = 0.0
    dark: float = 0.0
    gain_sigma: float = 0.0
