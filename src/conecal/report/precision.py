"""How well a calibration knows its geometry: the parameters' correlations and the uncertainty at the detector edge.

Both come from the covariance a geometry file holds (``covariance`` in ``covariance_order``, or
a ``correlation`` block); the names are those of :mod:`conecal.model.parameters`.
"""

from __future__ import annotations

import math

import numpy as np

from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import ENTRY_NAMES, FIXABLE, OMEGA_NAMES, entry_name, reported_name
from conecal.report.adjust import edge_pixels

__all__ = ["DEGENERATE_R", "correlation_of", "edge_uncertainty_px"]

#: |r| above which two parameters are named near-degenerate.
DEGENERATE_R = 0.99

#: Omega's entries in a geometry file's covariance, in the order of OMEGA_NAMES, and their scale to the fit's units.
_OMEGA_ENTRIES = tuple(entry_name(reported_name(n)) for n in OMEGA_NAMES)
_OMEGA_SCALE = np.array([FIXABLE[reported_name(n)][1] for n in OMEGA_NAMES])


def correlation_of(geometry_dict: dict):
    """The parameter correlation matrix of a geometry, with names, and its near-degenerate pairs.

    Uses ``correlation`` when the file holds it (a matrix in ``covariance_order``, or
    ``{"names"/"order", "matrix"}``), else computes it from ``covariance``; parameters of zero
    variance (held fixed, or ``source_mm[2]`` which is 0 by definition) are left out.

    Returns
    -------
    (matrix, names, pairs) or None when the file has no covariance.
    ``pairs`` lists ``(name_a, name_b, r)`` with ``|r| > DEGENERATE_R``, largest first.

    Examples
    --------
    >>> m, names, pairs = correlation_of({"covariance": [[1, 0.999], [0.999, 1]],
    ...                                   "covariance_order": ["source_mm[1]", "principal_point_mm[0]"]})
    >>> names, pairs
    (['Fy_mm', 'Pu_mm'], [('Fy_mm', 'Pu_mm', 0.999)])
    """
    found = _matrix_and_order(geometry_dict)
    if found is None:
        return None
    R, order = found
    R = np.clip(R, -1.0, 1.0)
    names = [ENTRY_NAMES.get(n, n) for n in order]
    pairs = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(R[i, j]) > DEGENERATE_R:
                pairs.append((names[i], names[j], float(R[i, j])))
    pairs.sort(key=lambda t: -abs(t[2]))
    return R, names, pairs


def _matrix_and_order(geometry_dict: dict):
    """The correlation matrix and its entries' names (finite, non-zero-variance ones), or None."""
    order = geometry_dict.get("covariance_order")
    corr = geometry_dict.get("correlation")
    R = None
    if isinstance(corr, dict) and "matrix" in corr:
        R = np.asarray(corr["matrix"], dtype=float)
        order = corr.get("names") or corr.get("order") or order
    elif isinstance(corr, list) and order and len(corr) == len(order):
        R = np.asarray(corr, dtype=float)
    if R is not None:
        ok = np.all(np.isfinite(R), axis=0)
        return R[np.ix_(ok, ok)], [n for n, k in zip(order, ok) if k]
    C = geometry_dict.get("covariance")
    if C is None or not order:
        return None
    C = np.asarray(C, dtype=float)
    if C.ndim != 2 or C.shape[0] != C.shape[1] or C.shape[0] != len(order):
        return None
    s = np.sqrt(np.clip(np.diag(C), 0, None))
    keep = s > 0
    return C[np.ix_(keep, keep)] / np.outer(s[keep], s[keep]), [n for n, k in zip(order, keep) if k]


def edge_uncertainty_px(gd: dict, g, det, n_draws: int = 4000, seed: int = 0):
    """95th percentile of the largest edge displacement over draws of Omega from the covariance.

    The same points as :func:`conecal.report.adjust.edge_displacement_px` (the detector's edges,
    corners and centre, on the plane through the axis), at 12 angles; the displacement is
    linear in the parameters' errors (a Jacobian by finite differences), so the draws are cheap.

    Returns None without a detector or a covariance of Omega.

    Examples
    --------
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> edge_uncertainty_px(geometry_to_dict(section7_geometry()), section7_geometry(), None) is None
    True
    """
    order = gd.get("covariance_order")
    C = gd.get("covariance")
    if det is None or not order or C is None or not all(n in order for n in _OMEGA_ENTRIES):
        return None
    C = np.asarray(C, dtype=float)
    idx = [order.index(n) for n in _OMEGA_ENTRIES]
    S = C[np.ix_(idx, idx)] * np.outer(_OMEGA_SCALE, _OMEGA_SCALE)
    w, V = np.linalg.eigh((S + S.T) / 2)
    L = V * np.sqrt(np.clip(w, 0, None))
    J = _edge_jacobian(g, det)
    delta = L @ np.random.default_rng(seed).standard_normal((7, n_draws))
    d = np.linalg.norm(np.einsum("apcj,jn->apcn", J, delta), axis=2)
    return float(np.percentile(d.reshape(-1, n_draws).max(0), 95))


def _edge_jacobian(g, det) -> np.ndarray:
    """d(pixel position)/d(Omega) of the edge points at 12 angles, shape (angles, points, 2, 7)."""
    px = edge_pixels(det)
    pose = g.pose(0.0)
    pts = det.pixel_position(pose, px[:, 0], px[:, 1])
    F = pose.source_mm
    n = np.array([F[0], F[1], 0.0]) / math.hypot(F[0], F[1])
    X = F + (-(F @ n) / ((pts - F) @ n))[:, None] * (pts - F)
    ang = np.radians(np.arange(0, 360, 30.0))
    om = g.omega
    base = det.uv_to_px(g.project(X, ang))
    J = []
    for i in range(7):
        h = 1e-7 if i < 2 else 1e-5
        o = om.copy()
        o[i] += h
        J.append((det.uv_to_px(ScannerGeometry.from_omega_vector(o).project(X, ang)) - base) / h)
    return np.stack(J, -1)
