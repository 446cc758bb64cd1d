"""Marker measurements: the domain objects (no file I/O) and their simulation from a known geometry.

:class:`View` and :class:`Measurements` are what every solver takes; ``conecal.io.formats``
reads and writes them as ``conecal/measurements@1``. :func:`simulate_markers` projects known
points through a known geometry and adds noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from conecal.errors import ConecalError
from conecal.model.geometry import ScannerGeometry

__all__ = ["MEASUREMENTS_FORMAT", "View", "Measurements", "simulate_markers", "identical_views", "same_angle",
           "coincident_labels", "IDENTICAL_MM"]

#: Two views whose every marker agrees to this (mm) are one measurement, not two: no two exposures agree so well.
IDENTICAL_MM = 1e-9

MEASUREMENTS_FORMAT = "conecal/measurements@1"


@dataclass(frozen=True)
class View:
    """One projection: stage angle, shift, and the observed (u, v) in mm of each marker.

    Parameters
    ----------
    angle_deg : float
        Stage angle, an active right-handed rotation of the object about +z.
    markers : dict
        Label -> (u, v) in mm on the detector (finite numbers).
    shift_mm : float
        Translation of the phantom along the shift direction e after the rotation.
    extra : dict
        Other keys of the view (e.g. ``quality``), kept as they are.

    Raises
    ------
    ConecalError
        For a non-finite angle, shift or coordinate, or a marker that is not a pair of numbers.

    Examples
    --------
    >>> from conecal.measurements import View
    >>> View(angle_deg=90.0, markers={"p": (1.0, 2.0)}).uv(["p"])
    array([[1., 2.]])
    """

    angle_deg: float
    markers: dict
    shift_mm: float = 0.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("angle_deg", "shift_mm"):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not math.isfinite(x):
                raise ConecalError(f"a view's {name} must be a finite number, not {x!r}")
            object.__setattr__(self, name, float(x))
        if not isinstance(self.markers, dict):
            raise ConecalError("a view's markers must be a dict label -> (u, v)")
        markers = {}
        for k, uv in self.markers.items():
            a = np.asarray(uv, dtype=float) if not isinstance(uv, (str, bytes)) else np.array([])
            if a.shape != (2,) or not np.all(np.isfinite(a)):
                raise ConecalError(f"marker {k!r} at {self.angle_deg:g} deg: (u, v) must be two finite numbers")
            markers[k] = a
        object.__setattr__(self, "markers", markers)

    @property
    def angle_rad(self) -> float:
        return math.radians(self.angle_deg)

    def uv(self, labels) -> np.ndarray:
        """The (u, v) of the given labels, shape (len(labels), 2)."""
        return np.array([self.markers[k] for k in labels], dtype=float)


@dataclass(frozen=True)
class Measurements:
    """Marker observations of a phantom in several views (``conecal/measurements@1``).

    Parameters
    ----------
    phantom : Octahedron, PointPhantom or PointSet
    views : sequence of View
    extra : dict
        Other top-level keys, kept as they are.

    Examples
    --------
    >>> from conecal.measurements import Measurements, View
    >>> from conecal.model.phantoms import PointPhantom
    >>> m = Measurements(phantom=PointPhantom(radius_mm=10.0), views=[View(angle_deg=0.0, markers={"p": (1, 2)})])
    >>> m.angles_rad
    array([0.])
    """

    phantom: object
    views: tuple
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "views", tuple(self.views))

    @property
    def angles_rad(self) -> np.ndarray:
        return np.array([v.angle_rad for v in self.views])

    @property
    def shifts_mm(self) -> np.ndarray:
        return np.array([v.shift_mm for v in self.views])

    def to_dict(self) -> dict:
        views = []
        for v in self.views:
            d = {"angle_deg": float(v.angle_deg), "shift_mm": float(v.shift_mm),
                 "markers": {k: [float(x) for x in uv] for k, uv in v.markers.items()}}
            d.update(v.extra)
            views.append(d)
        out = {"format": MEASUREMENTS_FORMAT, "phantom": self.phantom.to_spec(), "views": views}
        out.update(self.extra)
        return out




def same_angle(a_deg: float, b_deg: float, tol_deg: float = 1e-9) -> bool:
    """Whether two stage angles are the same position of the stage (equal modulo 360 deg).

    Examples
    --------
    >>> from conecal.measurements import same_angle
    >>> same_angle(0.0, 360.0), same_angle(10.0, 190.0)
    (True, False)
    """
    d = (float(a_deg) - float(b_deg)) % 360.0
    return min(d, 360.0 - d) <= tol_deg


def identical_views(meas: Measurements) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of views with the same shift and the same markers to :data:`IDENTICAL_MM`.

    Two exposures never agree to a nanometre: such views are one image or one measurement
    listed twice (at the same angle: a duplicate; at another angle: a copy at a wrong angle).

    Examples
    --------
    >>> from conecal.measurements import Measurements, View, identical_views
    >>> from conecal.model.phantoms import PointPhantom
    >>> v = View(angle_deg=0.0, markers={"p": (1.0, 2.0)})
    >>> identical_views(Measurements(phantom=PointPhantom(10.0), views=[v, v, View(angle_deg=9.0, markers={"p": (1, 3)})]))
    [(0, 1)]
    """
    seen: dict = {}
    pairs = []
    for j, v in enumerate(meas.views):
        if not v.markers:
            continue
        labels = tuple(sorted(v.markers))
        key = (round(v.shift_mm, 9), labels, tuple(np.round(v.uv(labels).ravel() / (10 * IDENTICAL_MM)).astype(np.int64)))
        for i in seen.get(key, []):
            w = meas.views[i]
            if np.all(np.abs(w.uv(labels) - v.uv(labels)) <= IDENTICAL_MM):
                pairs.append((i, j))
        seen.setdefault(key, []).append(j)
    return pairs


def coincident_labels(meas: Measurements) -> list[tuple[str, str]]:
    """Pairs of labels seen together in two or more views, at the same place (to :data:`IDENTICAL_MM`) in all.

    Two markers cannot share their shadow in every view: such labels name one marker twice.

    Examples
    --------
    >>> from conecal.measurements import Measurements, View, coincident_labels
    >>> from conecal.model.phantoms import PointSet
    >>> ph = PointSet({"a": [0, 0, 0], "b": [0, 0, 5]})
    >>> vs = [View(angle_deg=a, markers={"a": (1.0, a), "b": (1.0, a)}) for a in (0.0, 90.0)]
    >>> coincident_labels(Measurements(phantom=ph, views=vs))
    [('a', 'b')]
    """
    together: dict = {}
    for v in meas.views:
        labs = sorted(v.markers)
        if len(labs) < 2:
            continue
        uv = v.uv(labs)
        close = np.all(np.abs(uv[:, None, :] - uv[None, :, :]) <= IDENTICAL_MM, axis=-1)
        for i in range(len(labs)):
            for j in range(i + 1, len(labs)):
                n, same = together.get((labs[i], labs[j]), (0, True))
                together[(labs[i], labs[j])] = (n + 1, same and bool(close[i, j]))
    return [pair for pair, (n, same) in together.items() if n >= 2 and same]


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
    if not (isinstance(noise_mm, (int, float)) and math.isfinite(noise_mm) and noise_mm >= 0):
        raise ConecalError(f"noise_mm must be a finite number >= 0, not {noise_mm!r}")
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
