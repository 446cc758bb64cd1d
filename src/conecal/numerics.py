"""Small numerical helpers shared by every floor: written once here.

Examples
--------
>>> import numpy as np
>>> from conecal.numerics import wrap_angle, rotation_angle, numeric_jacobian
>>> round(float(wrap_angle(1.5 * np.pi)), 12) == round(-0.5 * np.pi, 12)
True
>>> round(rotation_angle(np.eye(3)), 12)
0.0
>>> numeric_jacobian(lambda x: x**2, np.array([3.0])).round(6)
array([[6.]])
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["finite_or_none", "numeric_jacobian", "wrap_angle", "angle_distance", "rotation_angle", "rotation_axis",
           "nearest_orthogonal", "kabsch", "similarity_fit", "tangent_basis"]


def numeric_jacobian(f, x, rel_step: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian of a vector function.

    Parameters
    ----------
    f : callable
        ``f(x) -> ndarray`` (any shape; flattened).
    x : ndarray, shape (n,)
        Where to differentiate.
    rel_step : float
        Step ``rel_step * max(1, |x_i|)`` for each coordinate.

    Returns
    -------
    ndarray, shape (f(x).size, n)
    """
    x = np.asarray(x, dtype=float)
    f0 = np.ravel(f(x))
    J = np.empty((f0.size, x.size))
    for i in range(x.size):
        h = rel_step * max(1.0, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (np.ravel(f(xp)) - np.ravel(f(xm))) / (2 * h)
    return J


def wrap_angle(a):
    """An angle (radians, scalar or array) wrapped into [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def angle_distance(a, b) -> float:
    """The unsigned difference of two angles (radians), in [0, pi]."""
    return abs(wrap_angle(a - b))


def rotation_angle(Q: np.ndarray) -> float:
    """The angle (radians, in [0, pi]) of a rotation matrix, from its trace."""
    return math.acos(float(np.clip((np.trace(Q) - 1.0) / 2.0, -1.0, 1.0)))


def rotation_axis(Q: np.ndarray) -> np.ndarray:
    """The unit axis of a rotation matrix (sign as the right-hand rule; any axis for the identity).

    A half turn has no antisymmetric part; its axis is then the largest column of Q + I.
    """
    w = np.array([Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]])
    if np.linalg.norm(w) < 1e-9:
        S = Q + np.eye(3)
        w = S[:, int(np.argmax(np.linalg.norm(S, axis=0)))]
        if np.linalg.norm(w) < 1e-12:
            return np.array([0.0, 0.0, 1.0])
    return w / np.linalg.norm(w)


def nearest_orthogonal(T: np.ndarray) -> np.ndarray:
    """The orthogonal matrix nearest to T (polar decomposition); the sign of the determinant is kept.

    Examples
    --------
    >>> import numpy as np
    >>> from conecal.numerics import nearest_orthogonal
    >>> np.allclose(nearest_orthogonal(2 * np.eye(3)), np.eye(3))
    True
    """
    U, _, Vt = np.linalg.svd(T)
    return U @ Vt


def _proper_rotation(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rotation R maximising trace(R^T S) (never a reflection), S's singular values and their signs."""
    U, dd, Vt = np.linalg.svd(S)
    E = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2] = -1.0
    return (U * E) @ Vt, dd, E


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The proper rigid motion (R, t) minimising sum |R source_i + t - target_i|^2 (Kabsch).

    Parameters
    ----------
    source, target : ndarray, shape (n, 3)
        Corresponding points.

    Returns
    -------
    R : ndarray, shape (3, 3)
        Rotation, det R = +1 (never a reflection).
    t : ndarray, shape (3,)

    Examples
    --------
    >>> import numpy as np
    >>> from conecal.numerics import kabsch
    >>> p = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3.0]])
    >>> R, t = kabsch(p, p + [1, 2, 3])
    >>> np.allclose(R, np.eye(3)), np.allclose(t, [1, 2, 3])
    (True, True)
    """
    a = np.asarray(source, dtype=float)
    b = np.asarray(target, dtype=float)
    ca, cb = a.mean(0), b.mean(0)
    R = _proper_rotation((b - cb).T @ (a - ca))[0]
    return R, cb - R @ ca


def similarity_fit(design, target):
    """The similarity (scale s, rotation R, translation t) with target ~ s R design + t: a scaled Kabsch.

    Least squares over the point pairs (Umeyama 1991); R is a proper rotation.

    Parameters
    ----------
    design, target : array_like, shape (n, 3)
        Corresponding points.

    Returns
    -------
    s : float
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)

    Examples
    --------
    >>> import numpy as np
    >>> from conecal.numerics import similarity_fit
    >>> d = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3.0]])
    >>> R0 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    >>> s, R, t = similarity_fit(d, 2 * d @ R0.T + 5)
    >>> round(s, 9), bool(np.allclose(R, R0)), np.round(t, 9).tolist()
    (2.0, True, [5.0, 5.0, 5.0])
    """
    X = np.asarray(design, dtype=float)
    Y = np.asarray(target, dtype=float)
    mx, my = X.mean(axis=0), Y.mean(axis=0)
    Xc, Yc = X - mx, Y - my
    var = np.mean(np.sum(Xc * Xc, axis=1))
    if var <= 0:
        return 1.0, np.eye(3), my - mx
    R, dd, E = _proper_rotation(Yc.T @ Xc / X.shape[0])
    s = float(np.sum(dd * E) / var)
    return s, R, my - s * (R @ mx)


def tangent_basis(e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A right-handed orthonormal basis (e, t1, t2) whose first vector is the direction of e."""
    e = np.asarray(e, dtype=float) / np.linalg.norm(e)
    a = np.array([1.0, 0, 0]) if abs(e[0]) < 0.9 else np.array([0, 1.0, 0])
    t1 = np.cross(e, a)
    t1 /= np.linalg.norm(t1)
    return e, t1, np.cross(e, t1)


def finite_or_none(x) -> float | None:
    """``x`` as a float if it is a finite number, else None (for values read from files).

    Examples
    --------
    >>> from conecal.numerics import finite_or_none
    >>> finite_or_none("2.5"), finite_or_none(float("nan")), finite_or_none(None)
    (2.5, None, None)
    """
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None
