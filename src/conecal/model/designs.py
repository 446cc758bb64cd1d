"""Phantom designs that labs own: a helix, a column or a ring of balls, two balls, the octahedron.

Each function returns a phantom description: the ``phantom`` object of a ``conecal/scan@1``
manifest (``kind``, the points, the marker), with the design's parameters under ``design``
and, optionally, the plastic ``holder`` the balls sit in (a cylinder about the phantom's h axis,
used by the image simulation for a realistic background). ``conecal phantom`` writes them.

Examples
--------
>>> from conecal.model.designs import helix
>>> spec = helix(4, radius_mm=10.0, height_mm=30.0)
>>> sorted(spec["points_mm"])
['b00', 'b01', 'b02', 'b03']
>>> spec["points_mm"]["b00"]
[10.0, 0.0, -15.0]
"""

from __future__ import annotations

import math

import numpy as np

from conecal.errors import ConecalError

__all__ = ["DESIGNS", "helix", "column", "ring", "two_balls", "octahedron", "holder"]


def _positive(name: str, x, allow_zero: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ConecalError(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}, not {x!r}")
    return float(x)


def _count(n, lo: int, hi: int = 1000) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not lo <= n <= hi:
        raise ConecalError(f"the number of balls must be an integer from {lo} to {hi}, not {n!r}")
    return n


def _ball_spec(points: dict, design: dict, ball_radius_mm: float, mu_per_mm: float) -> dict:
    return {"kind": "points",
            "points_mm": {k: [round(float(x), 9) + 0.0 for x in v] for k, v in points.items()},
            "marker": "ball", "marker_radius_mm": _positive("ball radius", ball_radius_mm),
            "marker_mu_per_mm": _positive("ball attenuation", mu_per_mm), "design": design}


def _names(n: int) -> list[str]:
    return [f"b{k:02d}" for k in range(n)]


def helix(n: int = 12, *, radius_mm: float = 20.0, height_mm: float = 60.0, turns: float = 1.0,
          ball_radius_mm: float = 1.0, mu_per_mm: float = 0.5) -> dict:
    """``n`` balls on a helix about the h axis, from h = -height/2 (b00) to +height/2.

    Parameters
    ----------
    n : int
        Number of balls (2 or more).
    radius_mm, height_mm : float
        Helix radius and total height.
    turns : float
        Turns from the first ball to the last (ball k at azimuth 2 pi turns k / n).
    ball_radius_mm, mu_per_mm : float
        The balls (steel: about 0.5 /mm at 80 kV effective energy).

    Returns
    -------
    dict
        The phantom description.
    """
    n = _count(n, 2)
    r, h = _positive("radius_mm", radius_mm), _positive("height_mm", height_mm)
    _positive("turns", turns)
    pts = {}
    for k, name in enumerate(_names(n)):
        a = 2 * math.pi * turns * k / n
        pts[name] = [r * math.cos(a), r * math.sin(a), -h / 2 + h * k / (n - 1)]
    return _ball_spec(pts, {"name": "helix", "n": n, "radius_mm": r, "height_mm": h, "turns": float(turns)},
                      ball_radius_mm, mu_per_mm)


def column(n: int = 8, *, spacing_mm: float = 8.0, offset_mm: float = 15.0, ball_radius_mm: float = 1.0,
           mu_per_mm: float = 0.5) -> dict:
    """``n`` balls on a line parallel to the h axis, ``offset_mm`` from it, ``spacing_mm`` apart.

    With the detector tilt beta held (``--fix beta_deg=0``) such a column gives D, the
    source-to-axis distance and the principal point well; beta itself is mimicked by the tilt
    of the line (see ``docs/accuracy.md``).
    """
    n = _count(n, 2)
    s = _positive("spacing_mm", spacing_mm)
    off = _positive("offset_mm", offset_mm, allow_zero=True)
    pts = {name: [off, 0.0, s * (k - (n - 1) / 2)] for k, name in enumerate(_names(n))}
    return _ball_spec(pts, {"name": "column", "n": n, "spacing_mm": s, "offset_mm": off}, ball_radius_mm, mu_per_mm)


def ring(n: int = 8, *, radius_mm: float = 20.0, ball_radius_mm: float = 1.0, mu_per_mm: float = 0.5) -> dict:
    """``n`` balls equally spaced on a circle in the plane h = 0 (a symmetric design: labels are equivalent)."""
    n = _count(n, 3)
    r = _positive("radius_mm", radius_mm)
    pts = {name: [r * math.cos(2 * math.pi * k / n), r * math.sin(2 * math.pi * k / n), 0.0]
           for k, name in enumerate(_names(n))}
    return _ball_spec(pts, {"name": "ring", "n": n, "radius_mm": r}, ball_radius_mm, mu_per_mm)


def two_balls(*, distance_mm: float = 40.0, offset_mm: float = 15.0, ball_radius_mm: float = 1.0,
              mu_per_mm: float = 0.5) -> dict:
    """Two balls at two heights (Noo et al. 2000), on a line parallel to h, ``offset_mm`` from it."""
    d = _positive("distance_mm", distance_mm)
    off = _positive("offset_mm", offset_mm, allow_zero=True)
    pts = {"b00": [off, 0.0, -d / 2], "b01": [off, 0.0, d / 2]}
    return _ball_spec(pts, {"name": "two-balls", "distance_mm": d, "offset_mm": off}, ball_radius_mm, mu_per_mm)


def octahedron(*, delta_mm: float = 40.0, marker: str = "ball", marker_radius_mm: float = 1.0,
               mu_per_mm: float = 0.5) -> dict:
    """The paper's octahedron (section 4): six markers at +-delta on the t, s, h axes."""
    if marker not in ("ball", "cone"):
        raise ConecalError(f"marker must be 'ball' or 'cone', not {marker!r}")
    return {"kind": "octahedron", "delta_mm": _positive("delta_mm", delta_mm), "marker": marker,
            "marker_radius_mm": _positive("marker radius", marker_radius_mm),
            "marker_mu_per_mm": _positive("marker attenuation", mu_per_mm), "design": {"name": "octahedron"}}


def holder(spec: dict, *, radius_mm: float, height_mm: float, mu_per_mm: float = 0.02) -> dict:
    """The phantom description with a plastic cylinder holder about its h axis (PMMA: about 0.02 /mm)."""
    out = dict(spec)
    out["holder"] = {"radius_mm": _positive("holder radius", radius_mm), "height_mm": _positive("holder height", height_mm),
                     "mu_per_mm": _positive("holder attenuation", mu_per_mm)}
    pts = np.array(list(spec.get("points_mm", {}).values()) or [[0.0, 0.0, 0.0]])
    if np.any(np.hypot(pts[:, 0], pts[:, 1]) > radius_mm) or np.any(np.abs(pts[:, 2]) > height_mm / 2):
        raise ConecalError("the holder must contain the balls: make its radius and height larger")
    return out


#: The designs ``conecal phantom`` knows, by name.
DESIGNS = {"helix": helix, "column": column, "ring": ring, "two-balls": two_balls, "octahedron": octahedron}
