"""Triangulate marker tracks with a nominal ideal geometry (no tilts).

:func:`track_points` gives the labelling (:mod:`conecal.imaging.label`) its 3D points and an
unknown-coordinate phantom its starting coordinates; :func:`track_reprojection_rms` says how
well each point explains its track. Conventions are those of ``docs/conventions.md`` with
beta = gamma = 0.
"""

from __future__ import annotations

import numpy as np

__all__ = ["track_points", "track_reprojection_rms", "project_ideal"]


def _rays(tracks_uv, angles_deg, Fx_mm, D_mm, principal_point_mm):
    """Source points and unit ray directions in the object frame, shape (V, 3) and (T, V, 3)."""
    th = np.radians(np.asarray(angles_deg, dtype=float))
    c, s = np.cos(th), np.sin(th)
    pu, pv = principal_point_mm
    # in the scanner frame of a view: F = (Fx, 0, 0); detector point (Fx - D, u - Pu, v - Pv)
    dx = np.full(tracks_uv.shape[:2], -float(D_mm))
    dy = tracks_uv[..., 0] - pu
    dz = tracks_uv[..., 1] - pv
    # object frame = Rz(-theta) applied to scanner-frame vectors
    ox = c * dx + s * dy
    oy = -s * dx + c * dy
    d = np.stack([ox, oy, dz], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    F = np.stack([c * Fx_mm, -s * Fx_mm, np.zeros_like(c)], axis=-1)
    return F, d


def project_ideal(points, angles_deg, Fx_mm, D_mm, principal_point_mm) -> np.ndarray:
    """Shadows (u, v) in mm, shape (n_points, n_views, 2), of object-frame points on the ideal scanner.

    The scanner of :func:`track_points` (no tilts, the source at ``(Fx, 0, 0)``).

    Parameters
    ----------
    points : ndarray, shape (n_points, 3)
    angles_deg : array_like, shape (n_views,)
    Fx_mm, D_mm : float
    principal_point_mm : (float, float)
    """
    th = np.radians(np.asarray(angles_deg, dtype=float))
    c, s = np.cos(th), np.sin(th)
    x, y, z = points[:, 0:1], points[:, 1:2], points[:, 2:3]
    qx = c * x - s * y
    qy = s * x + c * y
    m = D_mm / (Fx_mm - qx)
    return np.stack([principal_point_mm[0] + m * qy, principal_point_mm[1] + m * z], axis=-1)


def _as_uv(tracks):
    """The ``uv_mm`` of a :class:`~conecal.imaging.track.Tracks`, or the array given."""
    return np.asarray(getattr(tracks, "uv_mm", tracks), dtype=float)


def track_points(tracks, angles_deg, *, Fx_mm: float, D_mm: float, principal_point_mm=(0.0, 0.0),
                 refine: bool = True) -> np.ndarray:
    """Triangulate each track's marker in the object frame, with a nominal ideal geometry.

    Conventions (docs/conventions.md, with beta = gamma = 0): z is the rotation axis, the
    stage angle theta rotates the object actively about +z (``p -> Rz(theta) p``), the source is
    at ``F = (Fx, 0, 0)``, the detector plane is ``x = Fx - D`` with u along +y and v along +z
    (u right, v up seen from the source) and the source projects to ``(u, v) = principal_point``.
    A point ``q = Rz(theta) p`` projects to ``u = Pu + D q_y / (Fx - q_x)``,
    ``v = Pv + D q_z / (Fx - q_x)``. The returned points ``p`` are in the object frame
    (Oxyz at stage angle 0).

    The point closest to all rays (linear least squares) is refined by a few Gauss-Newton steps
    on the reprojection error.

    Parameters
    ----------
    tracks : Tracks or array_like, shape (n_tracks, n_views, 2)
        Tracks, or their ``uv_mm`` (NaN where absent).
    angles_deg : array_like, shape (n_views,)
        Stage angles.
    Fx_mm, D_mm : float
        Nominal source-to-axis distance (the source at ``(Fx, 0, 0)``) and source-to-detector
        distance D, named as in :mod:`conecal.model.parameters`.
    principal_point_mm : (float, float)
        Nominal ``(Pu, Pv)``.
    refine : bool
        Gauss-Newton refinement of the reprojection error after the linear solution.

    Returns
    -------
    ndarray, shape (n_tracks, 3)
        Points in mm; NaN for tracks seen in fewer than two views.

    Examples
    --------
    >>> import numpy as np
    >>> ang = np.arange(0, 360, 30.0)
    >>> p = np.array([[10.0, -5.0, 3.0]])
    >>> uv = project_ideal(p, ang, 100.0, 300.0, (0.0, 0.0))
    >>> np.round(track_points(uv, ang, Fx_mm=100.0, D_mm=300.0), 6).tolist()
    [[10.0, -5.0, 3.0]]
    """
    uv = _as_uv(tracks)
    angles_deg = np.asarray(angles_deg, dtype=float)
    pp = (float(principal_point_mm[0]), float(principal_point_mm[1]))
    F, d = _rays(uv, angles_deg, Fx_mm, D_mm, pp)
    ok = np.all(np.isfinite(d), axis=-1)  # (T, V)
    d = np.where(ok[..., None], d, 0.0)
    eye = np.eye(3)
    Pm = eye[None, None] - d[..., :, None] * d[..., None, :]  # (T, V, 3, 3)
    Pm = Pm * ok[..., None, None]
    A = Pm.sum(axis=1)
    b = np.einsum("tvij,vj->ti", Pm, F)
    out = np.full((uv.shape[0], 3), np.nan)
    good = ok.sum(axis=1) >= 2
    if np.any(good):
        out[good] = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    if refine and np.any(good):
        out[good] = _gauss_newton(out[good], uv[good], angles_deg, Fx_mm, D_mm, pp)
    return out


def _gauss_newton(p, uv, angles_deg, Fx, D, pp, iterations: int = 3):
    th = np.radians(angles_deg)
    c, s = np.cos(th), np.sin(th)
    ok = np.all(np.isfinite(uv), axis=-1)
    for _ in range(iterations):
        x, y, z = p[:, 0:1], p[:, 1:2], p[:, 2:3]
        qx = c * x - s * y
        qy = s * x + c * y
        den = Fx - qx
        m = D / den
        ru = np.where(ok, uv[..., 0] - (pp[0] + m * qy), 0.0)
        rv = np.where(ok, uv[..., 1] - (pp[1] + m * z), 0.0)
        # derivatives of u, v with respect to x, y, z
        dm_dqx = D / den ** 2
        du_dx = dm_dqx * c * qy + m * s
        du_dy = -dm_dqx * s * qy + m * c
        dv_dx = dm_dqx * c * z
        dv_dy = -dm_dqx * s * z
        dv_dz = m
        J = np.zeros(ok.shape + (2, 3))
        J[..., 0, 0], J[..., 0, 1] = du_dx, du_dy
        J[..., 1, 0], J[..., 1, 1], J[..., 1, 2] = dv_dx, dv_dy, dv_dz
        J = J * ok[..., None, None]
        r = np.stack([ru, rv], axis=-1)
        JTJ = np.einsum("tvki,tvkj->tij", J, J)
        JTr = np.einsum("tvki,tvk->ti", J, r)
        step = np.linalg.solve(JTJ + 1e-12 * np.eye(3), JTr[..., None])[..., 0]
        p = p + step
    return p


def track_reprojection_rms(tracks, points_mm, angles_deg, *, Fx_mm: float, D_mm: float,
                           principal_point_mm=(0.0, 0.0)) -> np.ndarray:
    """Root mean square reprojection residual of each track's triangulated point (mm).

    Parameters
    ----------
    tracks : Tracks or array_like, shape (n_tracks, n_views, 2)
    points_mm : array_like, shape (n_tracks, 3)
        From :func:`track_points`.
    angles_deg : array_like, shape (n_views,)
    Fx_mm, D_mm : float
    principal_point_mm : (float, float)

    Returns
    -------
    ndarray, shape (n_tracks,)

    Examples
    --------
    >>> import numpy as np
    >>> ang = np.arange(0, 360, 30.0)
    >>> uv = project_ideal(np.array([[10.0, -5.0, 3.0]]), ang, 100.0, 300.0, (0.0, 0.0))
    >>> p = track_points(uv, ang, Fx_mm=100.0, D_mm=300.0)
    >>> bool(track_reprojection_rms(uv, p, ang, Fx_mm=100.0, D_mm=300.0)[0] < 1e-9)
    True
    """
    uv = _as_uv(tracks)
    pp = (float(principal_point_mm[0]), float(principal_point_mm[1]))
    pred = project_ideal(np.asarray(points_mm, float), angles_deg, Fx_mm, D_mm, pp)
    r2 = np.sum((uv - pred) ** 2, axis=-1)
    n = np.sum(np.isfinite(r2), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(np.nansum(r2, axis=1) / np.maximum(n, 1)), np.nan)
