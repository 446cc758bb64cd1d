"""The circular geometry from per-view poses at any stage angles.

Each view of a known phantom gives its pose in the phantom frame (section 3, or a DLT of
eq. 31 for any point set): Theta_k = GB Rz(theta_k) A and the source s_k in Otsh. This module
recovers Omega, the phantom centre and its orientation from two or more such poses at distinct
known angles, not only at 0 and pi:

* Theta_0^T Theta_k = A^T Rz(theta_k - theta_0) A is a rotation about a = A^T z, the rotation
  axis in the phantom frame, by the known angle; a follows from all views by least squares;
* Theta_0 a = GB z = (-sin beta, sin gamma cos beta, cos gamma cos beta) gives beta and gamma;
* A = Rz(-theta_k) (GB)^T Theta_k, averaged over the views;
* the source obeys Rz(-theta_k) F - p0 = A s_k: linear in (Fx, Fy, p0).

This is also the "camera calibration" route (calibrate each view, then fit the circle), the
baseline the refinement is compared with.
"""

from __future__ import annotations

import math

import numpy as np

from conecal.errors import DegenerateConfigurationError, InconsistentDataError
from conecal.model.geometry import ScannerGeometry, rot_z
from conecal.numerics import angle_distance, nearest_orthogonal, rotation_angle
from conecal.calibration.section3 import ANGLE_TOLERANCE_DEG, SingleViewPose

__all__ = ["geometry_from_poses"]


def _vee(S: np.ndarray) -> np.ndarray:
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) / 2


def geometry_from_poses(poses: list[SingleViewPose], angles_rad) -> tuple[ScannerGeometry, np.ndarray, np.ndarray]:
    """Omega, p0 and A (at stage angle 0) from single-view poses at known stage angles.

    Returns
    -------
    geometry, center_mm, R_phantom2scanner
    """
    th = np.asarray(angles_rad, dtype=float)
    if len(poses) < 2:
        raise DegenerateConfigurationError("the geometry needs at least two views at different stage angles")
    T0 = poses[0].Theta
    # check the declared angles against the measured rotations
    for T, a in zip(poses[1:], th[1:]):
        Q = T0.T @ T.Theta
        ang = rotation_angle(Q)
        d = angle_distance(a, th[0])
        if abs(ang - d) > math.radians(ANGLE_TOLERANCE_DEG):
            raise InconsistentDataError(
                f"views at {math.degrees(th[0]):g} and {math.degrees(a):g} deg: the phantom turned by "
                f"{math.degrees(ang):.2f} deg between them; check the stage angles"
            )
    acc = np.zeros(3)
    for T, a in zip(poses[1:], th[1:]):
        Q = T0.T @ T.Theta  # rotation about the axis by theta_k - theta_0
        s = math.sin(a - th[0])
        acc += _vee(Q - Q.T) * s  # vee(Q - Q^T) = 2 sin(phi) axis, phi = theta_k - theta_0
    if np.linalg.norm(acc) < 1e-12:
        raise DegenerateConfigurationError(
            "the views do not determine the rotation axis (all pi apart or at one angle): use the two-view method or "
            "add views at other angles"
        )
    axis_ph = acc / np.linalg.norm(acc)
    w = T0 @ axis_ph  # GB z
    if w[2] < 0:
        w = -w
    beta = math.atan2(-w[0], math.hypot(w[1], w[2]))
    gamma = math.atan(w[1] / w[2])
    GB = ScannerGeometry.from_omega(beta_rad=beta, gamma_rad=gamma, Fx_mm=1.0, Fy_mm=0.0, D_mm=1.0, Pu_mm=0.0,
                                    Pv_mm=0.0).R_scanner2det
    A = nearest_orthogonal(sum(rot_z(-a) @ GB.T @ p.Theta for p, a in zip(poses, th)))
    D = float(np.mean([p.D_mm for p in poses]))
    Pu = float(np.mean([p.principal_point_mm[0] for p in poses]))
    Pv = float(np.mean([p.principal_point_mm[1] for p in poses]))
    rows, rhs = [], []
    for p, a in zip(poses, th):
        s = p.pose_in_phantom.source_mm
        Rm = rot_z(-a)
        # Rz(-a) (Fx, Fy, 0) - p0 = A s
        rows.append(np.hstack([Rm[:, :2], -np.eye(3)]))
        rhs.append(A @ s)
    x, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    g = ScannerGeometry.from_omega(beta_rad=beta, gamma_rad=gamma, Fx_mm=x[0], Fy_mm=x[1], D_mm=D, Pu_mm=Pu, Pv_mm=Pv)
    return g, x[2:], A
