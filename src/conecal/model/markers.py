"""Physical markers (balls and cones) and the settings of simulated images: value objects."""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from conecal.errors import ConecalError

__all__ = ["Marker", "ImageSettings"]

#: The largest marker size (mm) and attenuation (1/mm).
MAX_MARKER = 1000.0


@dataclass(frozen=True)
class Marker:
    """A physical marker: ``kind`` "ball" (radius_mm) or "cone" (radius_mm of the base, height_mm).

    Examples
    --------
    >>> Marker("cone", 2.0, 8.0).to_spec()
    {'marker': 'cone', 'marker_radius_mm': 2.0, 'marker_mu_per_mm': 0.2, 'marker_height_mm': 8.0}
    >>> Marker("cone", 2.0, 8.0).bounding_points([0, 0, 0]).shape  # the apex and 16 points of the base
    (17, 3)
    >>> Marker("disk")
    Traceback (most recent call last):
    ...
    conecal.errors.ConecalError: unknown marker 'disk'; use 'ball' or 'cone'
    """

    kind: str = "ball"
    radius_mm: float = 1.0
    height_mm: float = 8.0
    mu_per_mm: float = 0.2

    def __post_init__(self):
        if self.kind not in ("ball", "cone"):
            raise ConecalError(f"unknown marker {self.kind!r}; use 'ball' or 'cone'")
        for name in ("radius_mm", "height_mm", "mu_per_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ConecalError(f"marker {name} must be a number, got {v!r}")
            if not (math.isfinite(v) and 0 < v <= MAX_MARKER):
                raise ConecalError(f"marker {name} must be positive and at most {MAX_MARKER:g}, got {v}")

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

    def __post_init__(self):
        for name, lo, hi, lo_open in (("I0", 0.0, 1e15, True), ("blur_px", 0.0, 100.0, False),
                                      ("focal_spot_mm", 0.0, 10.0, False), ("dark", 0.0, 1e15, False),
                                      ("gain_sigma", 0.0, 1.0, False)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise ConecalError(f"image setting {name} must be a finite number, got {v!r}")
            if (v <= lo if lo_open else v < lo) or v > hi:
                raise ConecalError(f"image setting {name} = {v:g} is out of range {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        k = self.supersample
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= 32:
            raise ConecalError(f"image setting supersample must be a whole number in [1, 32], got {k!r}")
