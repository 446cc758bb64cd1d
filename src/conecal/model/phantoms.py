"""Calibration phantoms: the octahedron of section 4, the single point of section 5, point sets.

A phantom is a set of labelled points known in its own frame Otsh (offsets from its initial
point p0, eq. 30). Placing it in the scanner gives the points in Oxyz at stage angle 0.

:class:`UnknownPointSet` is a set of labelled points whose coordinates are *not* known (a column
or a helix of balls glued into a cylinder without a drawing): the calibration fits the scanner
and the points together, and one :class:`PhantomScale` fixes the scale that images alone cannot
give (the whole scene, source and points, may be scaled about the rotation axis without changing
a single projection).

Every kind follows one protocol, :class:`Phantom`: its ``kind`` and ``labels``, whether its
coordinates are known, how a scan's shadows get its labels (``labelling``), its points placed in
the scanner (:meth:`Phantom.placed_points`), and its description in files (``to_spec`` /
``from_spec``). The kinds are registered in
:data:`PHANTOM_KINDS` (:func:`register_phantom`); :func:`phantom_from_spec` reads any of them, so
that a new kind is one class here.

Examples
--------
>>> from conecal.model.phantoms import phantom_from_spec
>>> ph = phantom_from_spec({"kind": "octahedron", "delta_mm": 40.0})
>>> ph, sorted(ph.placed_points((0, 0, 0), [[1, 0, 0], [0, 1, 0], [0, 0, 1]]))[:2]
(Octahedron(delta_mm=40.0), ['+h', '+s'])
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Protocol

import numpy as np

from conecal.errors import ConecalError, FormatError
from conecal.model.values import MAX_ABS_MM, number

__all__ = ["OCTAHEDRON_LABELS", "Phantom", "PHANTOM_KINDS", "register_phantom", "phantom_from_spec", "Octahedron",
           "PointPhantom", "PointSet", "PhantomScale", "UnknownPointSet", "NoPhantom", "SCALE_KINDS",
           "rotation_h_then_t"]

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


class Phantom(Protocol):
    """What every kind of calibration phantom provides.

    Attributes
    ----------
    kind : str
        The ``kind`` of its description in files (``conecal/measurements@1``, ``conecal/scan@1``).
    labels : tuple of str
        The markers' labels.
    coordinates_known : bool
        False when the calibration fits the points too (:class:`UnknownPointSet`).
    labelling : {"single", "views", "tracks"}
        How the shadows of a scan get the labels (:mod:`conecal.calibration.from_images`):
        ``"single"``, the one shadow of an image is the one marker; ``"views"``, every image shows
        every marker and is labelled on its own (the octahedron, by single-view poses); ``"tracks"``,
        the shadows are followed over the views and the tracks labelled against the design (or
        named from the top when the coordinates are unknown), so a view may miss markers.
    spec_hint : str
        How its description starts, for the message that lists the kinds.
    """

    kind: str
    labels: tuple
    coordinates_known: bool
    labelling: str
    spec_hint: str

    def placed_points(self, center_mm, R_phantom2scanner) -> dict:
        """Label -> point in Oxyz at stage angle 0 of the phantom placed at ``(center_mm, R_phantom2scanner)``."""

    def to_spec(self) -> dict:
        """The description in files (the ``phantom`` object); :meth:`from_spec` reads it back."""

    @classmethod
    def from_spec(cls, spec: dict, src: str = "phantom", labels=()) -> "Phantom":
        """The phantom of a description (raises a one-line FormatError naming ``src``)."""


#: Kind -> the class of that kind of phantom (see :func:`register_phantom`).
PHANTOM_KINDS: dict = {}


def register_phantom(cls):
    """Register a class that follows :class:`Phantom` under its ``kind`` (a class decorator)."""
    PHANTOM_KINDS[cls.kind] = cls
    return cls


def phantom_from_spec(spec, src: str = "phantom", labels=()) -> Phantom:
    """Build a phantom object from its description, of any registered kind.

    Parameters
    ----------
    spec : dict
        The ``phantom`` object of a file.
    src : str
        The file, for messages.
    labels : sequence of str, optional
        The labels known from elsewhere (a measurements file's views): a phantom of unknown
        coordinates without a guess of its points takes them.

    Raises
    ------
    FormatError
        One line naming the problem and the fix.
    """
    if not isinstance(spec, dict):
        raise FormatError(f"{src}: 'phantom' must be an object like {{\"kind\": \"octahedron\", \"delta_mm\": 40.0}}")
    cls = PHANTOM_KINDS.get(spec.get("kind"))
    if cls is None:
        hints = [c.spec_hint for c in PHANTOM_KINDS.values()]
        raise FormatError(f"{src}: unknown phantom kind {spec.get('kind')!r}; use {', '.join(hints[:-1])} or {hints[-1]}")
    return cls.from_spec(spec, src, labels)


def _spec_length(spec: dict, key: str, src: str, missing: str) -> float:
    """The positive length ``spec[key]`` (mm); ``missing`` is the message when it is not given."""
    if key not in spec:
        raise FormatError(f"{src}: {missing}")
    return number(spec[key], f"phantom.{key}", src, positive=True, hi=MAX_ABS_MM)


def _spec_points(pts, src: str, what: str) -> dict:
    """Label -> [t, s, h] (mm) of a description's ``points_mm``, each checked."""
    out = {}
    for lab, p in pts.items():
        if not isinstance(p, list) or len(p) != 3:
            raise FormatError(f"{src}: {what} {lab!r} must be a list of three numbers [t, s, h] in mm")
        out[lab] = [number(x, f"phantom point {lab!r}", src, lo=-MAX_ABS_MM, hi=MAX_ABS_MM) for x in p]
    return out


def _check_rotation(A) -> np.ndarray:
    A = np.asarray(A, dtype=float)
    if A.shape != (3, 3) or not np.all(np.isfinite(A)):
        raise ConecalError("an orientation must be a finite 3x3 matrix")
    if not np.allclose(A.T @ A, np.eye(3), atol=1e-9) or np.linalg.det(A) < 0:
        raise ConecalError("an orientation must be a proper rotation matrix (orthonormal, det = +1)")
    return A


@register_phantom
@dataclass(frozen=True)
class Octahedron:
    """Six points at the vertices of an octahedron, 2 * delta_mm between opposite vertices (eq. 30)."""

    delta_mm: float

    def __post_init__(self):
        if not (math.isfinite(self.delta_mm) and self.delta_mm > 0):
            raise ConecalError(f"the octahedron's delta_mm must be a positive number, got {self.delta_mm}")

    kind = "octahedron"
    labels = OCTAHEDRON_LABELS
    coordinates_known = True
    labelling = "views"
    spec_hint = "'octahedron' (with delta_mm)"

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

    def placed_points(self, center_mm, R_phantom2scanner) -> dict:
        """The vertices placed in the scanner (:meth:`points_mm`)."""
        return self.points_mm(center_mm, R_phantom2scanner)

    def to_spec(self) -> dict:
        return {"kind": "octahedron", "delta_mm": float(self.delta_mm)}

    @classmethod
    def from_spec(cls, spec: dict, src: str = "phantom", labels=()) -> "Octahedron":
        return cls(_spec_length(spec, "delta_mm", src, "an octahedron phantom needs 'delta_mm' (half the distance "
                                "between opposite vertices)"))


@register_phantom
@dataclass(frozen=True)
class PointPhantom:
    """A single point on a circle of radius ``radius_mm`` about the rotation axis (section 5)."""

    radius_mm: float

    def __post_init__(self):
        if not (math.isfinite(self.radius_mm) and self.radius_mm > 0):
            raise ConecalError(f"the point phantom's radius_mm must be a positive number, got {self.radius_mm}")

    kind = "point"
    labels = ("p",)
    coordinates_known = True
    labelling = "single"
    spec_hint = "'point' (with radius_mm)"

    def points_mm(self, z_mm: float = 10.0, angle0_rad: float = 0.0) -> dict:
        """The point at stage angle 0: (r cos a0, r sin a0, z0) (eq. 38)."""
        return {"p": np.array([self.radius_mm * math.cos(angle0_rad), self.radius_mm * math.sin(angle0_rad), z_mm])}

    def placed_points(self, center_mm, R_phantom2scanner) -> dict:
        """The point at ``center + A (r, 0, 0)``: the centre on the rotation axis, ``(0, 0, z0)``."""
        c = np.asarray(center_mm, dtype=float)
        if np.hypot(c[0], c[1]) > 1e-9:
            raise ConecalError("a point phantom's centre is on the rotation axis: give center_mm = (0, 0, z0)")
        return {"p": c + np.asarray(R_phantom2scanner, float) @ np.array([self.radius_mm, 0.0, 0.0])}

    def to_spec(self) -> dict:
        return {"kind": "point", "radius_mm": float(self.radius_mm)}

    @classmethod
    def from_spec(cls, spec: dict, src: str = "phantom", labels=()) -> "PointPhantom":
        return cls(_spec_length(spec, "radius_mm", src, "a point phantom needs 'radius_mm' (its distance from the "
                                "rotation axis)"))


@register_phantom
@dataclass(frozen=True)
class PointSet:
    """Any known set of labelled points, coordinates in the phantom's own frame (mm)."""

    points: dict = field(default_factory=dict)

    kind = "points"
    coordinates_known = True
    labelling = "tracks"
    spec_hint = "'points' (with points_mm)"

    def __post_init__(self):
        pts = {}
        for lab, p in self.points.items():
            a = np.asarray(p, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ConecalError(f"point {lab!r} of the point set must be three finite numbers")
            pts[str(lab)] = a
        if len(pts) < 1:
            raise ConecalError("a point set needs at least one point")
        _refuse_coincident(pts)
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

    def placed_points(self, center_mm, R_phantom2scanner) -> dict:
        """The points placed in the scanner (:meth:`points_mm`)."""
        return self.points_mm(center_mm, R_phantom2scanner)

    def to_spec(self) -> dict:
        return {"kind": "points", "points_mm": {k: [float(x) for x in v] for k, v in self.points.items()}}

    @classmethod
    def from_spec(cls, spec: dict, src: str = "phantom", labels=()):
        """A known point set, or with ``"coordinates": "unknown"`` an :class:`UnknownPointSet`."""
        if spec.get("coordinates", "known") != "known":
            return UnknownPointSet.from_spec(spec, src, labels)
        pts = spec.get("points_mm")
        if not isinstance(pts, dict) or not pts:
            raise FormatError(f"{src}: a 'points' phantom needs 'points_mm': {{label: [t, s, h], ...}}")
        return cls(_spec_points(pts, src, "point"))


def _refuse_coincident(pts: dict, tol_mm: float = 1e-6) -> None:
    """Two labels of one design at the same place are one marker, not two: refused, naming them."""
    labs = list(pts)
    if len(labs) < 2:
        return
    P = np.array([pts[k] for k in labs])
    d = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1)
    i, j = np.triu_indices(len(labs), 1)
    hit = np.flatnonzero(d[i, j] <= tol_mm)
    if hit.size:
        a, b = labs[i[hit[0]]], labs[j[hit[0]]]
        raise ConecalError(f"points {a!r} and {b!r} of the point set are at the same place {P[i[hit[0]]].tolist()}: two "
                           "markers cannot coincide; give each marker its own coordinates (or one label)")


#: The three ways to give the scale of a phantom of unknown coordinates, and what each needs.
SCALE_KINDS = {"distance_mm": "two markers d apart: {\"distance_mm\": d, \"labels\": [a, b]}",
               "orbit_radius_mm": "marker a on a circle of radius r about the axis: {\"orbit_radius_mm\": r, \"label\": a}",
               "source_axis_mm": "the source-to-axis distance s: {\"source_axis_mm\": s}"}


def _positive(x, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not math.isfinite(x) or x <= 0:
        raise ConecalError(f"the scale's {what} must be a positive finite number, got {x!r}")
    return float(x)


@dataclass(frozen=True)
class PhantomScale:
    """The one length that fixes the scale of a phantom of unknown coordinates.

    Images fix the scene only up to a scale about the rotation axis: scaling the source
    position (Fx, Fy) and every point by the same factor leaves every projection unchanged
    (D, P, beta and gamma do not change). Exactly one of the three lengths below ends that.

    Parameters
    ----------
    kind : {"distance_mm", "orbit_radius_mm", "source_axis_mm"}
        ``distance_mm``: markers ``labels[0]`` and ``labels[1]`` are ``value_mm`` apart;
        ``orbit_radius_mm``: marker ``labels[0]`` lies ``value_mm`` from the rotation axis;
        ``source_axis_mm``: the source lies ``value_mm`` from the rotation axis,
        ``sqrt(Fx^2 + Fy^2)`` (docs/conventions.md: F = (Fx, Fy, 0), O on the axis).
    value_mm : float
        Positive, finite.
    labels : tuple of str
        Two labels for ``distance_mm``, one for ``orbit_radius_mm``, none for ``source_axis_mm``.

    Examples
    --------
    >>> from conecal.model.phantoms import PhantomScale
    >>> PhantomScale.from_spec({"distance_mm": 10.0, "labels": ["a", "b"]})
    PhantomScale(kind='distance_mm', value_mm=10.0, labels=('a', 'b'))
    >>> PhantomScale.from_spec({"source_axis_mm": 100.0}).to_spec()
    {'source_axis_mm': 100.0}
    """

    kind: str
    value_mm: float
    labels: tuple = ()

    def __post_init__(self):
        if self.kind not in SCALE_KINDS:
            raise ConecalError(f"unknown scale {self.kind!r}; give exactly one of: {'; '.join(SCALE_KINDS.values())}")
        object.__setattr__(self, "value_mm", _positive(self.value_mm, self.kind))
        labels = tuple(str(x) for x in (self.labels or ()))
        need = {"distance_mm": 2, "orbit_radius_mm": 1, "source_axis_mm": 0}[self.kind]
        if len(labels) != need:
            raise ConecalError(f"a {self.kind} scale needs {need} label(s), got {len(labels)}: {SCALE_KINDS[self.kind]}")
        if need == 2 and labels[0] == labels[1]:
            raise ConecalError(f"a distance_mm scale needs two different labels, got {labels[0]!r} twice")
        object.__setattr__(self, "labels", labels)

    @classmethod
    def from_spec(cls, spec) -> "PhantomScale":
        """Build the scale from its JSON object (exactly one length).

        Raises
        ------
        ConecalError
            For no length or more than one, unknown keys, missing or extra labels, a length
            that is not a positive finite number.
        """
        if not isinstance(spec, dict):
            raise ConecalError(f"the scale must be an object; give exactly one of: {'; '.join(SCALE_KINDS.values())}")
        kinds = [k for k in SCALE_KINDS if k in spec]
        if len(kinds) != 1:
            what = "no scale" if not kinds else f"{len(kinds)} scales ({', '.join(kinds)})"
            raise ConecalError(f"{what} given; give exactly one of: {'; '.join(SCALE_KINDS.values())}")
        kind = kinds[0]
        extra = sorted(set(spec) - {kind, "labels", "label"})
        if extra:
            raise ConecalError(f"unknown key(s) {extra} in the scale; {SCALE_KINDS[kind]}")
        if kind == "distance_mm":
            if "label" in spec:
                raise ConecalError(f"a distance_mm scale takes 'labels': [a, b], not 'label'; {SCALE_KINDS[kind]}")
            labs = spec.get("labels")
            if not isinstance(labs, (list, tuple)) or len(labs) != 2 or not all(isinstance(x, str) for x in labs):
                raise ConecalError(f"a distance_mm scale needs 'labels': two marker labels; {SCALE_KINDS[kind]}")
        elif kind == "orbit_radius_mm":
            if "labels" in spec:
                raise ConecalError(f"an orbit_radius_mm scale takes one 'label', not 'labels'; {SCALE_KINDS[kind]}")
            lab = spec.get("label")
            if not isinstance(lab, str):
                raise ConecalError(f"an orbit_radius_mm scale needs 'label': the marker's label; {SCALE_KINDS[kind]}")
            labs = [lab]
        else:
            if "label" in spec or "labels" in spec:
                raise ConecalError(f"a source_axis_mm scale takes no label; {SCALE_KINDS[kind]}")
            labs = []
        return cls(kind=kind, value_mm=spec[kind], labels=tuple(labs))

    def to_spec(self) -> dict:
        """The JSON object of the scale (inverse of :meth:`from_spec`)."""
        out = {self.kind: float(self.value_mm)}
        if self.kind == "distance_mm":
            out["labels"] = list(self.labels)
        elif self.kind == "orbit_radius_mm":
            out["label"] = self.labels[0]
        return out

    def value_of(self, source_xy, points: dict) -> float:
        """The scale length of a scene: source ``(Fx, Fy)`` and points (label -> (x, y, z) in Oxyz).

        Points are in the object frame at stage angle 0 (docs/conventions.md).
        """
        if self.kind == "source_axis_mm":
            return float(math.hypot(source_xy[0], source_xy[1]))
        if self.kind == "orbit_radius_mm":
            p = np.asarray(points[self.labels[0]], dtype=float)
            return float(math.hypot(p[0], p[1]))
        a, b = (np.asarray(points[k], dtype=float) for k in self.labels)
        return float(np.linalg.norm(a - b))


@dataclass(frozen=True)
class UnknownPointSet:
    """Labelled points whose coordinates are not known; the calibration fits them.

    The phantom frame of such a set is the object frame at stage angle 0 (Oxyz with the object
    as it stands in the first view of angle 0): its pose is p0 = 0, A = I, and the fitted
    points are given in it.

    Parameters
    ----------
    scale : PhantomScale or dict
        The one length that fixes the scale (see :class:`PhantomScale`).
    points : dict, optional
        A rough guess label -> (t, s, h) in mm (any frame), or empty. Its labels are the
        phantom's labels; it is not used as the start of the fit (the tracks give better).
    labels : sequence of str, optional
        The labels when no guess is given (in a measurements file: the views' markers). Empty
        when they are not known yet (a scan before its tracks are labelled):
        :meth:`with_labels` binds them.

    Raises
    ------
    ConecalError
        For a guess that is not three finite numbers per label, labels that disagree with the
        guess, a scale that names a label the phantom does not have.

    Examples
    --------
    >>> from conecal.model.phantoms import UnknownPointSet
    >>> ph = UnknownPointSet({"orbit_radius_mm": 20.0, "label": "b1"}, labels=["b0", "b1"])
    >>> ph.labels, ph.coordinates_known, ph.scale.kind
    (('b0', 'b1'), False, 'orbit_radius_mm')
    >>> ph.to_spec()
    {'kind': 'points', 'coordinates': 'unknown', 'scale': {'orbit_radius_mm': 20.0, 'label': 'b1'}}
    """

    scale: PhantomScale
    points: dict = field(default_factory=dict)
    labels: tuple = ()

    kind = "points"
    coordinates_known = False
    labelling = "tracks"

    def __post_init__(self):
        sc = self.scale if isinstance(self.scale, PhantomScale) else PhantomScale.from_spec(self.scale)
        object.__setattr__(self, "scale", sc)
        pts = {}
        for lab, p in (self.points or {}).items():
            a = np.asarray(p, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ConecalError(f"guessed point {lab!r} must be three finite numbers [t, s, h] in mm")
            pts[str(lab)] = a
        object.__setattr__(self, "points", pts)
        labels = tuple(str(x) for x in (self.labels or ()))
        if pts and labels and set(labels) != set(pts):
            raise ConecalError(f"the labels {sorted(labels)} differ from those of the guessed points {sorted(pts)}")
        if pts and not labels:
            labels = tuple(pts)
        if len(set(labels)) != len(labels):
            raise ConecalError("the phantom's labels must be distinct")
        object.__setattr__(self, "labels", labels)
        if labels:
            missing = [k for k in sc.labels if k not in labels]
            if missing:
                raise ConecalError(f"the scale names marker(s) {missing} that the phantom does not have "
                                   f"(labels: {', '.join(labels)})")

    def with_labels(self, labels) -> "UnknownPointSet":
        """The same phantom with its labels bound (e.g. from the views' markers or the tracks)."""
        return UnknownPointSet(self.scale, self.points, tuple(labels))

    def points_mm(self, center_mm=(0.0, 0.0, 0.0), R_phantom2scanner=np.eye(3)) -> dict:
        """The rough guess placed in the scanner (p = p0 + A q); empty without a guess."""
        A = _check_rotation(R_phantom2scanner)
        c = np.asarray(center_mm, dtype=float)
        return {lab: c + A @ p for lab, p in self.points.items()}

    def to_spec(self) -> dict:
        """The JSON object of the phantom (``conecal/measurements@1``, ``conecal/scan@1``).

        Labels without a guess are not written: a measurements file takes them from its views.
        """
        out = {"kind": "points", "coordinates": "unknown", "scale": self.scale.to_spec()}
        if self.points:
            out["points_mm"] = {k: [float(x) for x in v] for k, v in self.points.items()}
        return out

    def placed_points(self, center_mm, R_phantom2scanner) -> dict:
        """The rough guess placed in the scanner (:meth:`points_mm`)."""
        return self.points_mm(center_mm, R_phantom2scanner)

    @classmethod
    def from_spec(cls, spec: dict, src: str = "phantom", labels=()) -> "UnknownPointSet":
        """A ``points`` description with ``"coordinates": "unknown"`` and one ``scale`` (docs/formats.md).

        Without a guess of the points the phantom takes ``labels``.
        """
        if spec.get("coordinates") != "unknown":
            raise FormatError(f"{src}: phantom.coordinates must be 'known' or 'unknown', got {spec.get('coordinates')!r}")
        if "scale" not in spec:
            raise FormatError(f"{src}: a phantom of unknown coordinates needs one 'scale': {{\"distance_mm\": d, "
                              "\"labels\": [a, b]}, {\"orbit_radius_mm\": r, \"label\": a} or {\"source_axis_mm\": s}")
        guess = {}
        pts = spec.get("points_mm")
        if pts is not None:
            if not isinstance(pts, dict) or not pts:
                raise FormatError(f"{src}: phantom.points_mm (a rough guess) must be {{label: [t, s, h], ...}} or left out")
            guess = _spec_points(pts, src, "guessed point")
        try:
            return cls(spec["scale"], guess, () if guess else tuple(labels))
        except ConecalError as exc:
            raise FormatError(f"{src}: phantom: {exc}") from None


@dataclass(frozen=True)
class NoPhantom:
    """An ordinary object, no markers: the scan is calibrated from its projections' consistency.

    A ``conecal/scan@1`` manifest says so with ``"phantom": {"kind": "none"}``
    (:mod:`conecal.calibration.object_scan`).

    Examples
    --------
    >>> from conecal.model.phantoms import NoPhantom
    >>> NoPhantom().kind, NoPhantom().labels
    ('none', ())
    """

    kind: str = "none"
    labels: tuple = ()
    labelling = "none"

    def to_spec(self) -> dict:
        return {"kind": "none"}
