"""The pixels a model fit reads: a marker's window on the detector, a crop of an image that holds it, and
the rays through detector positions."""

from __future__ import annotations

import math

import numpy as np

from conecal.errors import ConecalError
from conecal.imaging.localise.engine import jit
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ViewPose
from conecal.model.markers import Marker

__all__ = ["fit_window", "fit_crop", "window_values", "point_from_uv", "k_ray_direction", "project_px",
           "k_reaching"]


def point_from_uv(pose: ViewPose, det: DetectorGrid, rc, s):
    """The point F + s (Q(rc) - F) on the ray through the detector position rc = (row, col)."""
    u = (float(rc[1]) - det.reference_px[1]) * det.pitch_col
    v = (det.reference_px[0] - float(rc[0])) * det.pitch_row
    Q = np.asarray(pose.detector_origin_mm, dtype=float) + u * np.asarray(pose.u_axis) + v * np.asarray(pose.v_axis)
    F = np.asarray(pose.source_mm, dtype=float)
    return F + s * (Q - F)


@jit
def k_ray_direction(Q00, er, ec, F, r, c):
    """Unit vector from the source F to the detector position (r, c) (pixel (0, 0) at Q00, one row
    er, one column ec; all in mm)."""
    d0 = Q00[0] + r * er[0] + c * ec[0] - F[0]
    d1 = Q00[1] + r * er[1] + c * ec[1] - F[1]
    d2 = Q00[2] + r * er[2] + c * ec[2] - F[2]
    nd = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return d0 * nd, d1 * nd, d2 * nd


_A16 = np.linspace(0, 2 * np.pi, 16, endpoint=False)
_COS16, _SIN16 = np.cos(_A16), np.sin(_A16)


def _hull_points(marker: Marker, point_mm, source_mm, grow: float = 1.0) -> np.ndarray:
    """Points whose projections' convex hull holds the marker's shadow (its size grown by ``grow``).

    A ball's shadow is bounded by the circle where the cone of rays from the source touches the
    sphere (a 16-gon that circumscribes it); a cone's is the hull of its apex and base disk.
    """
    p = np.asarray(point_mm, dtype=float)
    a = _A16
    out = 1.0 / math.cos(math.pi / 16)  # the 16-gon circumscribes the circle
    if marker.kind == "ball":
        R = grow * marker.radius_mm
        F = np.asarray(source_mm, dtype=float)
        w = p - F
        dist = float(np.linalg.norm(w))
        if dist <= R * 1.001:
            raise ConecalError("the source is inside the ball")
        n = w / dist
        # two unit vectors normal to n (n x e_x, or n x e_y when n is near e_x), n x e1
        e1 = np.array([0.0, n[2], -n[1]]) if abs(n[0]) < 0.9 else np.array([-n[2], 0.0, n[0]])
        e1 /= math.sqrt(float(e1 @ e1))
        e2 = np.array([n[1] * e1[2] - n[2] * e1[1], n[2] * e1[0] - n[0] * e1[2], n[0] * e1[1] - n[1] * e1[0]])
        c = F + w * (1 - (R / dist) ** 2)  # the circle of tangency: centre and radius
        rad = R * math.sqrt(1 - (R / dist) ** 2) * out
        return c + rad * (_COS16[:, None] * e1 + _SIN16[:, None] * e2)
    r = grow * marker.radius_mm * out
    h = grow * marker.height_mm
    base = p + np.stack([r * _COS16, r * _SIN16, -h + 0 * a], 1)
    return np.vstack([p, base])


def project_px(pose: ViewPose, det: DetectorGrid, points_mm) -> tuple[np.ndarray, np.ndarray]:
    """Detector (rows, cols) of the central projection of points (..., 3) onto the detector plane."""
    F = np.asarray(pose.source_mm, dtype=float)
    O = np.asarray(pose.detector_origin_mm, dtype=float)
    u, v = np.asarray(pose.u_axis, dtype=float), np.asarray(pose.v_axis, dtype=float)
    n = np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])
    d = np.asarray(points_mm, dtype=float) - F
    t = ((O - F) @ n) / (d @ n)
    q = F + t[..., None] * d - O
    return det.reference_px[0] - (q @ v) / det.pitch_row, det.reference_px[1] + (q @ u) / det.pitch_col


def fit_window(pose: ViewPose, det: DetectorGrid, marker: Marker, start_rc, depth_fraction: float, *,
               pad: int = 6, fit_size: bool = False):
    """The pixel box (r0, r1, c0, c1) that :func:`fit_marker` fits, clipped to the detector.

    It holds the marker's shadow at its start (grown by 30 % when the size is fitted) and ``pad``
    pixels of background around it. The model is computed on a few more pixels around the box for
    the blur: to hand a worker only a crop of the image, cut it with :func:`fit_crop`.
    Returns None when the box is off the detector.
    """
    p0 = point_from_uv(pose, det, start_rc, depth_fraction)
    pts = _hull_points(marker, p0, pose.source_mm, 1.3 if fit_size else 1.0)
    rows, cols = project_px(pose, det, pts)
    r0, c0 = int(math.floor(rows.min())) - pad, int(math.floor(cols.min())) - pad
    r1, c1 = int(math.ceil(rows.max())) + pad, int(math.ceil(cols.max())) + pad
    nr, nc = det.shape
    box = (max(int(r0), 0), min(int(r1), nr - 1), max(int(c0), 0), min(int(c1), nc - 1))
    if box[0] > box[1] or box[2] > box[3]:
        return None
    return box


@jit
def k_reaching(Q00, er, ec, F, kinds, pts, Rs, Hs, r0, r1, c0, c1):
    """Which markers' shadows may reach the detector rectangle rows r0..r1 x columns c0..c1.

    Each marker is held in a sphere (a ball itself; a cone: centre half way down its axis, radius
    sqrt(R^2 + H^2 / 4)) whose shadow is the cone of rays within alpha = asin(rho / dist) of the
    ray through its centre. On the detector plane (distance D from F; the centre's ray at phi to
    its normal) that shadow lies within L_max 2 sin(alpha / 2) + (L_max - L_min) of the centre's
    projection, L the length of a ray from F to the plane, L_max = D / cos(phi + alpha) and
    L_min = D / cos(max(phi - alpha, 0)). Pixel (0, 0) is at Q00, one row er, one column ec
    (orthogonal).
    """
    n0 = er[1] * ec[2] - er[2] * ec[1]
    n1 = er[2] * ec[0] - er[0] * ec[2]
    n2 = er[0] * ec[1] - er[1] * ec[0]
    nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    n0, n1, n2 = n0 / nn, n1 / nn, n2 / nn
    D = abs((Q00[0] - F[0]) * n0 + (Q00[1] - F[1]) * n1 + (Q00[2] - F[2]) * n2)
    err = er[0] * er[0] + er[1] * er[1] + er[2] * er[2]
    ecc = ec[0] * ec[0] + ec[1] * ec[1] + ec[2] * ec[2]
    pitch = math.sqrt(min(err, ecc))
    keep = np.ones(kinds.size, dtype=np.bool_)
    for k in range(kinds.size):
        c0k, c1k, c2k = pts[k, 0], pts[k, 1], pts[k, 2]
        rho = Rs[k]
        if kinds[k] != 0:
            c2k -= 0.5 * Hs[k]
            rho = math.sqrt(Rs[k] * Rs[k] + 0.25 * Hs[k] * Hs[k])
        a0, a1, a2 = c0k - F[0], c1k - F[1], c2k - F[2]
        dist = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if dist <= rho:
            continue
        a0, a1, a2 = a0 / dist, a1 / dist, a2 / dist
        alpha = math.asin(rho / dist)
        cphi = abs(a0 * n0 + a1 * n1 + a2 * n2)
        phi = math.acos(min(cphi, 1.0))
        if phi + alpha >= 0.5 * math.pi - 1e-3:
            continue
        La = D / cphi
        Lmax = D / math.cos(phi + alpha)
        Lmin = D / math.cos(max(phi - alpha, 0.0))
        rad = (Lmax * 2.0 * math.sin(0.5 * alpha) + (Lmax - Lmin)) / pitch + 1.5
        q0, q1, q2 = F[0] + La * a0 - Q00[0], F[1] + La * a1 - Q00[1], F[2] + La * a2 - Q00[2]
        row = (q0 * er[0] + q1 * er[1] + q2 * er[2]) / err
        col = (q0 * ec[0] + q1 * ec[1] + q2 * ec[2]) / ecc
        if row + rad < r0 or row - rad > r1 or col + rad < c0 or col - rad > c1:
            keep[k] = False
    return keep


def fit_crop(image: np.ndarray, box, origin=(0, 0)):
    """The part of ``image`` that a fit of the pixel ``box`` reads, and its origin (row, col).

    ``fit_marker(crop, ..., origin=origin)`` then gives the same result as with the whole image:
    a small, cheaply pickled input for a process pool.
    """
    r0, r1, c0, c1 = box
    o = (int(origin[0]), int(origin[1]))
    return np.asarray(image)[r0 - o[0]:r1 + 1 - o[0], c0 - o[1]:c1 + 1 - o[1]], (r0, c0)


def window_values(image, origin, box):
    """The grey values of the fit's window, from the whole image or a crop at detector pixel ``origin``."""
    r0, r1, c0, c1 = box
    o = (int(origin[0]), int(origin[1]))
    img = np.asarray(image)
    if r0 < o[0] or c0 < o[1] or r1 - o[0] >= img.shape[0] or c1 - o[1] >= img.shape[1]:
        raise ConecalError(f"the image crop at {o} of shape {img.shape} does not hold the fit's window {box}")
    return np.asarray(img[r0 - o[0]:r1 + 1 - o[0], c0 - o[1]:c1 + 1 - o[1]], dtype=float)
