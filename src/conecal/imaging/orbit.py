r"""The circular-orbit model: the shadow of a marker turning about the rotation axis.

Over a rotation each marker turns on a circle about z; for any pinhole geometry (any detector
tilt) its shadow follows

    u(theta) = (a1 cos theta + a2 sin theta + a3) / (1 + c1 cos theta + c2 sin theta)
    v(theta) = (b1 cos theta + b2 sin theta + b3) / (1 + c1 cos theta + c2 sin theta)

eight numbers per marker, linear in them once multiplied out (the projection matrix applied to
``Rz(theta) p``). :func:`fit_orbit_model` fits it, :func:`orbit_uv` evaluates it; the linking
(:mod:`conecal.imaging.track`) cleans, joins and fills tracks with it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fit_orbit_model", "orbit_uv"]


def _orbit_design(t, u, v):
    c, s = np.cos(t), np.sin(t)
    n = t.size
    M = np.zeros((2 * n, 8))
    M[:n, 0], M[:n, 1], M[:n, 2] = c, s, 1.0
    M[n:, 3], M[n:, 4], M[n:, 5] = c, s, 1.0
    M[:n, 6], M[:n, 7] = -u * c, -u * s
    M[n:, 6], M[n:, 7] = -v * c, -v * s
    return M, np.concatenate([u, v])


def orbit_uv(params, angles_rad) -> np.ndarray:
    """The circular-orbit model's shadow positions (mm), shape (n, 2), at the given stage angles.

    Parameters
    ----------
    params : array_like, shape (8,)
        ``(a1, a2, a3, b1, b2, b3, c1, c2)`` from :func:`fit_orbit_model`.
    angles_rad : array_like, shape (n,)
    """
    t = np.asarray(angles_rad, dtype=float)
    a1, a2, a3, b1, b2, b3, c1, c2 = params
    c, s = np.cos(t), np.sin(t)
    den = 1.0 + c1 * c + c2 * s
    return np.stack([(a1 * c + a2 * s + a3) / den, (b1 * c + b2 * s + b3) / den], axis=-1)


def fit_orbit_model(angles_rad, uv_mm, iterations: int = 3):
    """Fit the circular-orbit model to one marker's shadow positions.

    The model ``u = (a1 cos t + a2 sin t + a3) / (1 + c1 cos t + c2 sin t)``, ``v`` likewise with
    ``b1, b2, b3`` and the same denominator, is the projection of a circle about the rotation
    axis by any pinhole geometry. It is solved as a linear least-squares problem, reweighted by
    the denominator so that the residual is the distance on the detector.

    Parameters
    ----------
    angles_rad : array_like, shape (n,)
        Stage angles of the observations (radians).
    uv_mm : array_like, shape (n, 2)
        Shadow positions (mm). At least four observations are needed.
    iterations : int
        Reweighting iterations.

    Returns
    -------
    params : ndarray, shape (8,)
        ``(a1, a2, a3, b1, b2, b3, c1, c2)``.
    residual_mm : ndarray, shape (n, 2)
        Measured minus modelled positions.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.radians(np.arange(0, 360, 10.0))
    >>> den = 1 - 0.2 * np.cos(t + 0.3)
    >>> uv = np.stack([60 * np.sin(t + 0.3) / den, 10 / den], axis=1)
    >>> p, r = fit_orbit_model(t, uv)
    >>> bool(np.abs(r).max() < 1e-9)
    True
    """
    t = np.asarray(angles_rad, dtype=float)
    uv = np.asarray(uv_mm, dtype=float)
    if t.size < 4:
        raise ValueError("the circular-orbit model needs at least four observations")
    M, rhs = _orbit_design(t, uv[:, 0], uv[:, 1])
    w = np.ones(t.size)
    params = None
    for _ in range(max(1, iterations)):
        ww = np.concatenate([w, w])
        params = np.linalg.lstsq(M * ww[:, None], rhs * ww, rcond=None)[0]
        den = 1.0 + params[6] * np.cos(t) + params[7] * np.sin(t)
        if np.any(den <= 0.05):
            break
        w = 1.0 / den
    return params, uv - orbit_uv(params, t)
