"""Frame arithmetic shared by the vendor readers and writers (plain numpy, no conecal classes).

A scanner is described here by vectors in any right-handed frame: the source point S, a detector
point R with the detector's unit axes u (along the rows, seen from the source to the right) and
v (up the columns), and the rotation axis (a point A0 on it and its unit direction a, oriented so
that the stage angle is a right-handed rotation of the object about a). ``geometry_from_vectors``
turns these into the seven parameters of a ``conecal/geometry@1`` dict; ``vectors_from_geometry``
goes back. The formulas are those of docs/conventions.md:

* In Oxyz the detector axes are ``xi = (cos b, 0, -sin b)``, ``u = (sin g sin b, cos g, sin g cos b)``,
  ``v = (cos g sin b, -sin g, cos g cos b)``, i.e. the columns of ``R_y(beta) R_x(gamma)``.
* Hence the rotation axis z, written in the detector frame, is
  ``(z.xi, z.u, z.v) = (-sin b, cos b sin g, cos b cos g)``: ``beta = asin(-a.xi)`` and
  ``gamma = atan(a.u / a.v)`` (principal value; ``a.v > 0`` is required, |gamma| < 90 deg).
* O is the foot of the perpendicular from S onto the axis; the rotation ``Q = R_y R_x [xi u v]^T``
  takes frame vectors to Oxyz, so ``F = Q (S - O)`` and ``R_oxyz = Q (R - O)``.
"""

from __future__ import annotations

import math

import numpy as np

GEOMETRY_FORMAT = "conecal/geometry@1"


def rot_y(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def detector_axes(beta_rad: float, gamma_rad: float) -> np.ndarray:
    """Columns xi, u, v of the detector frame in Oxyz (``R_y(beta) R_x(gamma)``)."""
    return rot_y(beta_rad) @ rot_x(gamma_rad)


def _unit(x, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    n = float(np.linalg.norm(x))
    if not math.isfinite(n) or n == 0.0:
        raise ValueError(f"{what} must be a finite non-zero vector, got {x.tolist()}")
    return x / n


def geometry_from_vectors(source, det_point, det_u, det_v, axis_point, axis_dir, *, method: str = "nominal") -> dict:
    """The ``conecal/geometry@1`` dict of a scanner given by vectors in any right-handed frame.

    Parameters
    ----------
    source : array_like, shape (3,)
        Source point S (mm).
    det_point : array_like, shape (3,)
        The detector reference point R (the point of the detector at the manifest's ``reference_px``).
    det_u, det_v : array_like, shape (3,)
        Unit vectors along the detector rows (u, to the right seen from the source) and up its
        columns (v). They are orthonormalised (v made perpendicular to u).
    axis_point, axis_dir : array_like, shape (3,)
        A point of the rotation axis and its direction; the stage angle is a right-handed rotation
        of the object about ``axis_dir``.
    method : str
        Written to the dict's ``method`` key.

    Returns
    -------
    dict
        ``format``, ``beta_deg``, ``gamma_deg``, ``source_mm`` ([Fx, Fy, 0]), ``detector_ref_mm``,
        ``sdd_mm``, ``principal_point_mm`` and ``method``.

    Raises
    ------
    ValueError
        If the detector faces away from the source, or the axis makes 90 deg or more with v.
    """
    S = np.asarray(source, dtype=float)
    R = np.asarray(det_point, dtype=float)
    u = _unit(det_u, "detector u")
    v = np.asarray(det_v, dtype=float)
    v = _unit(v - (v @ u) * u, "detector v")
    xi = np.cross(u, v)
    a = _unit(axis_dir, "rotation axis direction")
    A0 = np.asarray(axis_point, dtype=float)
    D = float((S - R) @ xi)
    if not D > 0:
        raise ValueError(f"the source must lie in front of the detector (distance along the normal {D:g} mm)")
    a_xi, a_u, a_v = float(a @ xi), float(a @ u), float(a @ v)
    if not a_v > 0:
        raise ValueError("the rotation axis makes 90 deg or more with the detector's v axis; conecal needs "
                         "|gamma| < 90 deg (is the image upside down?)")
    beta = math.asin(max(-1.0, min(1.0, -a_xi)))
    gamma = math.atan(a_u / a_v)
    Bo = detector_axes(beta, gamma)
    Bw = np.column_stack([xi, u, v])
    Q = Bo @ Bw.T
    O = A0 + float((S - A0) @ a) * a
    F = Q @ (S - O)
    Ro = Q @ (R - O)
    if abs(F[2]) < 1e-9 * max(1.0, float(np.linalg.norm(F))):
        F[2] = 0.0
    return {"format": GEOMETRY_FORMAT,
            "beta_deg": math.degrees(beta), "gamma_deg": math.degrees(gamma),
            "source_mm": [float(F[0]), float(F[1]), float(F[2])],
            "detector_ref_mm": [float(x) for x in Ro],
            "sdd_mm": D,
            "principal_point_mm": [float((S - R) @ u), float((S - R) @ v)],
            "method": method}


def check_geometry(g: dict, src: str = "geometry") -> tuple[float, float, np.ndarray, np.ndarray]:
    """(beta_rad, gamma_rad, F, R) of a geometry@1 dict, checked: finite numbers of the right shapes."""
    if not isinstance(g, dict):
        raise ValueError(f"{src}: a conecal/geometry@1 object is needed, got {type(g).__name__}")
    try:
        beta = float(g["beta_deg"])
        gamma = float(g["gamma_deg"])
        F = np.asarray(g["source_mm"], dtype=float)
        R = np.asarray(g["detector_ref_mm"], dtype=float)
    except KeyError as exc:
        raise ValueError(f"{src}: the geometry lacks {exc.args[0]!r}; pass a conecal/geometry@1 file") from None
    except (TypeError, ValueError):
        raise ValueError(f"{src}: beta_deg, gamma_deg, source_mm and detector_ref_mm must be numbers") from None
    if F.shape != (3,) or R.shape != (3,):
        raise ValueError(f"{src}: source_mm and detector_ref_mm must be 3-vectors")
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(R)) and math.isfinite(beta) and math.isfinite(gamma)):
        raise ValueError(f"{src}: the geometry holds NaN or infinite numbers")
    if abs(beta) >= 90 or abs(gamma) >= 90:
        raise ValueError(f"{src}: |beta_deg| and |gamma_deg| must be below 90")
    return math.radians(beta), math.radians(gamma), F, R


def vectors_from_geometry(g: dict) -> dict:
    """Source, detector point and axes, rotation axis of a geometry@1 dict, all in Oxyz.

    Parameters
    ----------
    g : dict
        A ``conecal/geometry@1`` dict (``beta_deg``, ``gamma_deg``, ``source_mm``, ``detector_ref_mm``).

    Returns
    -------
    dict
        ``source``, ``det_point``, ``xi``, ``u``, ``v``, ``axis_point`` (the origin) and ``axis_dir`` (+z),
        numpy arrays.
    """
    b, gm, F, R = check_geometry(g)
    B = detector_axes(b, gm)
    return {"source": F, "det_point": R, "xi": B[:, 0], "u": B[:, 1], "v": B[:, 2],
            "axis_point": np.zeros(3), "axis_dir": np.array([0.0, 0.0, 1.0])}


def project_px(g: dict, points_mm, angle_deg: float, reference_px, pitch_rc) -> np.ndarray:
    """Pixel positions (row, col) of object points (given at stage angle 0, Oxyz) at one stage angle.

    The ray from F through ``Rz(angle) p`` meets the detector plane at ``R + s u + t v``;
    ``col = c_ref + s / pitch_col`` and ``row = r_ref - t / pitch_row``.
    """
    vec = vectors_from_geometry(g)
    F, R, xi, u, v = vec["source"], vec["det_point"], vec["xi"], vec["u"], vec["v"]
    P = (rot_z(math.radians(angle_deg)) @ np.asarray(points_mm, dtype=float).T).T
    d = P - F
    lam = ((R - F) @ xi) / (d @ xi)
    X = F + lam[:, None] * d - R
    s, t = X @ u, X @ v
    return np.column_stack([reference_px[0] - t / pitch_rc[0], reference_px[1] + s / pitch_rc[1]])


def field_edge_points(g: dict, shape, reference_px, pitch_rc) -> np.ndarray:
    """Object points (Oxyz, stage angle 0) that project onto the detector's corners and edge midpoints.

    Each is the point where the ray from the source through that pixel crosses the plane through
    the rotation axis perpendicular to the central plane's normal of the detector (the plane x = 0):
    the edge of the field of view at the axis.
    """
    vec = vectors_from_geometry(g)
    F, R, u, v = vec["source"], vec["det_point"], vec["u"], vec["v"]
    n_r, n_c = shape
    rows = [0.0, (n_r - 1) / 2, n_r - 1.0]
    cols = [0.0, (n_c - 1) / 2, n_c - 1.0]
    pts = []
    for r in rows:
        for c in cols:
            if r == rows[1] and c == cols[1]:
                continue
            X = R + (c - reference_px[1]) * pitch_rc[1] * u + (reference_px[0] - r) * pitch_rc[0] * v
            d = X - F
            if abs(d[0]) < 1e-12:
                continue
            lam = -F[0] / d[0]
            pts.append(F + lam * d)
    return np.array(pts)


def edge_displacement_px(g_true: dict, g_held: dict, shape, reference_px, pitch_rc, *, n_angles: int = 36) -> float:
    """Largest pixel distance, over a full turn, between where two geometries project the field's edge.

    The points are ``field_edge_points(g_true, ...)``. They are placed at the same physical position
    at stage angle 0 in both scanners, the source and the detector's axes being the common frame:
    a point p of ``g_true``'s Oxyz has source-frame coordinates ``w = B_t^T (p - F_t)`` (``B`` the
    columns xi, u, v) and is ``F_h + B_h w`` in ``g_held``'s Oxyz. Each geometry then turns it about
    its own axis, ``Rz(theta)``, for ``n_angles`` angles over 360 deg, and projects it on the same
    pixel grid; the largest distance between the two pixel positions is returned. A rotation axis
    displaced by d (at the axis) thus costs up to ``2 d M / pitch`` pixels (M the magnification),
    reached half a turn from angle 0.
    """
    pts = field_edge_points(g_true, shape, reference_px, pitch_rc)
    vt, vh = vectors_from_geometry(g_true), vectors_from_geometry(g_held)
    Bt = np.column_stack([vt["xi"], vt["u"], vt["v"]])
    Bh = np.column_stack([vh["xi"], vh["u"], vh["v"]])
    w = (pts - vt["source"]) @ Bt
    pts_h = vh["source"] + w @ Bh.T
    worst = 0.0
    for k in range(n_angles):
        a = 360.0 * k / n_angles
        d = project_px(g_true, pts, a, reference_px, pitch_rc) - project_px(g_held, pts_h, a, reference_px, pitch_rc)
        worst = max(worst, float(np.max(np.hypot(d[:, 0], d[:, 1]))))
    return worst
