r"""Section 3 of the paper: the pose of one view, the geometry from two views, the shift direction.

* :func:`single_view_pose`: D, P (eqs. 14-15), tau0 (13), Theta (12) and F - p0 (25) from the
  coefficients of one view: the full pose of the scanner in the phantom frame (section 8).
* :func:`two_view_geometry`: Omega, R and p0 from two views pi apart (eqs. 16-29).
* :func:`shift_direction`: the direction e of a translation of the phantom from shifted views,
  once the geometry is known (eq. 25 with tau = D ||c||).

Conventions and corrections follow ``docs/conventions.md``: principal arctan for gamma and beta
(|beta|, |gamma| < 90 deg), and R_x, R_z in (27)-(28) are D cos(beta) - V0 sin(beta) and
D sin(beta) + V0 cos(beta).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from conecal.errors import DegenerateConfigurationError, InconsistentDataError
from conecal.numerics import nearest_orthogonal, rotation_angle
from conecal.model.geometry import R_scanner2det, ScannerGeometry, ViewPose, rot_z
from conecal.calibration.coefficients import Coefficients

__all__ = ["SingleViewPose", "single_view_pose", "TwoViewSolution", "two_view_geometry", "shift_direction",
           "MIN_ALPHA_ZH"]

#: |alpha_{z,h}| below this makes (23)-(24) unstable: the h axis is nearly perpendicular to z.
MIN_ALPHA_ZH = 0.1

#: Declared and measured rotation between two views may differ by this much before conecal
#: refuses the data (noise gives a few hundredths of a degree).
ANGLE_TOLERANCE_DEG = 3.0


@dataclass(frozen=True)
class SingleViewPose:
    """The pose of one view in the phantom frame Otsh (section 3 and section 8).

    Attributes
    ----------
    D_mm : float
        Source to detector distance, the mean of the two values of eq. (14).
    D_values_mm : tuple
        |a x c| / |c|^2 and |b x c| / |c|^2 (eq. 14); they agree without noise.
    principal_point_mm : ndarray of shape (2,)
        (Pu, Pv) of eq. (15).
    tau0 : float
        Magnification of the initial point, tau0 = D ||c|| (eq. 13 with 12).
    Theta : ndarray of shape (3, 3)
        Rotation from Otsh to the detector frame (eq. 9), rows theta_xi, theta_eta, theta_zeta.
    source_det_mm : ndarray of shape (3,)
        F - p0 in the detector frame (eq. 25).
    coefficients : Coefficients
    """

    D_mm: float
    D_values_mm: tuple
    principal_point_mm: np.ndarray
    tau0: float
    Theta: np.ndarray
    Theta_raw: np.ndarray
    source_det_mm: np.ndarray
    coefficients: Coefficients

    @property
    def pose_in_phantom(self) -> ViewPose:
        """Source, detector reference point and u, v axes in the phantom frame (origin p0)."""
        T = self.Theta
        F = T.T @ self.source_det_mm
        FR = np.array([self.D_mm, *self.principal_point_mm])  # F - R in the detector frame, eq. (4)
        R = T.T @ (self.source_det_mm - FR)
        return ViewPose(source_mm=F, detector_origin_mm=R, u_axis=T[1], v_axis=T[2])

    @property
    def orthogonality_error(self) -> float:
        """|Theta_raw Theta_raw^T - I|: how far the raw rows of (12) are from a rotation."""
        return float(np.abs(self.Theta_raw @ self.Theta_raw.T - np.eye(3)).max())


def single_view_pose(coef: Coefficients) -> SingleViewPose:
    """The pose of one view from its coefficients a, b, c, u0, v0."""
    a, b, c = coef.a, coef.b, coef.c
    cc = float(c @ c)
    if not np.isfinite(cc) or cc == 0:
        raise DegenerateConfigurationError("the view has no perspective (c = 0): the phantom is too small or too far from the source")
    D_a = float(np.linalg.norm(np.cross(a, c)) / cc)  # eq. (14)
    D_b = float(np.linalg.norm(np.cross(b, c)) / cc)  # eq. (14)
    D = 0.5 * (D_a + D_b)
    Pu = float(a @ c / cc)  # eq. (15)
    Pv = float(b @ c / cc)  # eq. (15)
    tau0 = D * math.sqrt(cc)  # ||theta_xi|| = 1 in eq. (12)
    Traw = np.stack([-(D / tau0) * c, (a - Pu * c) / tau0, (b - Pv * c) / tau0])  # eq. (12) solved for Theta
    if np.linalg.det(Traw) < 0:
        raise InconsistentDataError(
            "the observation frame is mirrored (det Theta = -1 with right-handed labels +t, +s, +h): "
            "v was probably taken from the row index without a flip; use v = (r_ref - r) * pitch "
            "(v up, seen from the source), or check that the labels +t, +s, +h form a right-handed frame"
        )
    T = nearest_orthogonal(Traw)
    F_minus_p0 = np.array([D, Pu - coef.u0, Pv - coef.v0]) / tau0  # eq. (25), detector frame
    return SingleViewPose(D_mm=D, D_values_mm=(D_a, D_b), principal_point_mm=np.array([Pu, Pv]), tau0=tau0,
                          Theta=T, Theta_raw=Traw, source_det_mm=F_minus_p0, coefficients=coef)


@dataclass(frozen=True)
class TwoViewSolution:
    """Result of the two-view method: geometry, phantom centre and orientation at the first view."""

    geometry: ScannerGeometry
    center_mm: np.ndarray  # p0 in Oxyz at the first view's stage angle, eq. (27)
    R_phantom2scanner: np.ndarray  # A of eq. (10) at the first view's stage angle
    alpha_zh: float
    measured_rotation_deg: float
    spread: dict = field(default_factory=dict)


def two_view_geometry(v0: SingleViewPose, v1: SingleViewPose) -> TwoViewSolution:
    """Omega, R, p0 and the phantom orientation from two views pi apart (eqs. 18-29).

    Parameters
    ----------
    v0, v1 : SingleViewPose
        The poses of the view at stage angle theta and theta + pi (either sense).
    """
    c0, c1 = v0.coefficients, v1.coefficients
    D = 0.5 * (v0.D_mm + v1.D_mm)  # both views, both values of (14)
    Pu = 0.5 * (v0.principal_point_mm[0] + v1.principal_point_mm[0])
    Pv = 0.5 * (v0.principal_point_mm[1] + v1.principal_point_mm[1])
    n0, n1 = np.linalg.norm(c0.c), np.linalg.norm(c1.c)
    h = 2
    num_g = (c0.a[h] - Pu * c0.c[h]) / n0 + (c1.a[h] - Pu * c1.c[h]) / n1  # eq. (23) numerator
    den = (c0.b[h] - Pv * c0.c[h]) / n0 + (c1.b[h] - Pv * c1.c[h]) / n1  # eq. (23)-(24) denominator
    # den = 2 D alpha_zh cos(gamma) cos(beta), eq. (20)
    if den == 0:
        raise DegenerateConfigurationError("the h axis is perpendicular to the rotation axis (alpha_zh = 0); tilt the phantom")
    gamma = math.atan(num_g / den)  # eq. (23), principal branch
    num_b = c0.c[h] / n0 + c1.c[h] / n1
    beta = math.atan(num_b / den * D * math.cos(gamma))  # eq. (24), principal branch
    alpha_zh = den / (2 * D * math.cos(gamma) * math.cos(beta))
    if abs(alpha_zh) < MIN_ALPHA_ZH:
        raise DegenerateConfigurationError(
            f"the phantom's h axis is almost perpendicular to the rotation axis (alpha_zh = {alpha_zh:.3f}): "
            "eqs. (23)-(24) are unstable; tilt the phantom so that +h points closer to the rotation axis, or relabel "
            "the vertices so that the axis closest to the rotation axis is h"
        )
    M = R_scanner2det(beta, gamma)
    # measured rotation between the views: Theta1 Theta0^T = GB Rz(pi) (GB)^T
    Rrel = v1.Theta @ v0.Theta.T
    ang = math.degrees(rotation_angle(Rrel))
    cg, sg, cb, sb = math.cos(gamma), math.sin(gamma), math.cos(beta), math.sin(beta)
    UV = []
    taus = []
    for v in (v0, v1):
        du, dv = v.coefficients.u0 - Pu, v.coefficients.v0 - Pv
        UV.append((cg * du - sg * dv, sg * du + cg * dv))  # eq. (29)
        taus.append(D * np.linalg.norm(v.coefficients.c))  # tau_k = D ||c^k||
    (U0, V0), (U1, V1) = UV
    t0, t1 = taus
    Rx0, Rz0 = D * cb - V0 * sb, D * sb + V0 * cb  # R_x, R_z of (27)-(28)
    Rx1, Rz1 = D * cb - V1 * sb, D * sb + V1 * cb
    x0 = 0.5 * (1 / t1 - 1 / t0) * D / cb  # eq. (27)
    y0 = 0.5 * (U0 / t0 - U1 / t1)  # eq. (27)
    z0 = 0.5 * (Rz0 / t0 + Rz1 / t1)  # eq. (27), both views
    Fx = 0.5 * (Rx0 / t0 + Rx1 / t1)  # eq. (28), x0 + Rx0/t0 averaged with -x0 + Rx1/t1
    Fy = -0.5 * (U0 / t0 + U1 / t1)  # eq. (28)
    geometry = ScannerGeometry.from_omega(beta_rad=beta, gamma_rad=gamma, Fx_mm=Fx, Fy_mm=Fy, D_mm=D, Pu_mm=Pu, Pv_mm=Pv)
    A0 = M.T @ v0.Theta  # eq. (9): Theta0 = GB A
    A1 = rot_z(-math.pi) @ M.T @ v1.Theta
    A = nearest_orthogonal(A0 + A1)
    spread = {
        "D_mm": [*v0.D_values_mm, *v1.D_values_mm],
        "Pu_mm": [float(v0.principal_point_mm[0]), float(v1.principal_point_mm[0])],
        "Pv_mm": [float(v0.principal_point_mm[1]), float(v1.principal_point_mm[1])],
        "z0_mm": [float(Rz0 / t0), float(Rz1 / t1)],
        "x0_mm": [float(x0), float(0.5 * (Rx1 / t1 - Rx0 / t0))],
        "Fx_mm": [float(x0 + Rx0 / t0), float(-x0 + Rx1 / t1)],
    }
    return TwoViewSolution(geometry=geometry, center_mm=np.array([x0, y0, z0]), R_phantom2scanner=A,
                           alpha_zh=float(alpha_zh), measured_rotation_deg=ang, spread=spread)


def center_from_view(geometry: ScannerGeometry, coef: Coefficients) -> np.ndarray:
    """The phantom's initial point p0 in Oxyz, from one view and a known geometry (eq. 25).

    tau = D ||c|| (eq. 12), so one view locates p0 once Omega is known.
    """
    D, Pu, Pv = geometry.D_mm, geometry.Pu_mm, geometry.Pv_mm
    tau = D * np.linalg.norm(coef.c)
    return geometry.source - geometry.R_scanner2det.T @ np.array([D, Pu - coef.u0, Pv - coef.v0]) / tau  # eq. (25)


def shift_direction(geometry: ScannerGeometry, center_mm, views) -> dict:
    """The unit direction e of the phantom shift from shifted views (end of section 3).

    Parameters
    ----------
    geometry : ScannerGeometry
    center_mm : array_like of shape (3,)
        p0 at stage angle 0 without shift.
    views : list of (angle_rad, shift_mm, Coefficients)
        The shifted views.

    Returns
    -------
    dict with ``direction`` (unit 3-vector), ``scale`` (|measured displacement| / declared shift,
    1 for consistent data) and ``residual_mm`` per view.
    """
    p0 = np.asarray(center_mm, dtype=float)
    disp, shifts = [], []
    for ang, s, coef in views:
        ps = center_from_view(geometry, coef)
        disp.append(ps - rot_z(ang) @ p0)  # = s e
        shifts.append(s)
    disp, shifts = np.array(disp), np.array(shifts)
    e_raw = (shifts[:, None] * disp).sum(0) / (shifts**2).sum()  # least squares for s e
    scale = float(np.linalg.norm(e_raw))
    if scale == 0:
        raise DegenerateConfigurationError("the shifted views show no displacement of the phantom; check shift_mm")
    e = e_raw / scale
    res = disp - shifts[:, None] * e_raw
    return {"direction": e, "scale": scale, "residual_mm": np.linalg.norm(res, axis=1)}
