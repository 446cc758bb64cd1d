r"""The scanner geometry of the paper's section 2, its per-view poses and projection matrices.

Frames (see ``docs/conventions.md``):

* scanner frame :math:`Oxyz`: :math:`z` is the rotation axis, :math:`O` lies on it in the
  central plane (the plane through the source perpendicular to :math:`z`), :math:`x` is
  perpendicular to the line :math:`l` where the central plane meets the detector plane;
* detector frame :math:`O\xi\eta\zeta`: :math:`(\xi,\eta,\zeta)^T = \mathcal{G}(\gamma)
  \mathcal{B}(\beta)(x,y,z)^T` (eqs. 1-2); :math:`\xi` is the detector normal pointing towards
  the source, :math:`\eta` is the detector's :math:`u` axis (rows), :math:`\zeta` its :math:`v`
  axis (columns); seen from the source :math:`u` points right and :math:`v` up;
* observation frame :math:`(u, v)` in mm, origin at the detector reference point
  :math:`\mathbf{R}` (eq. 3).

The projection of a point :math:`\mathbf{p}=(\xi,\eta,\zeta)` is (eqs. 5-6)

.. math::

    (u, v) = (\mathcal{P}_u, \mathcal{P}_v) + (\eta - F_\eta, \zeta - F_\zeta)\,\tau,
    \qquad \tau = \frac{D}{F_\xi - \xi},

with :math:`D = F_\xi - R_\xi`, :math:`\mathcal{P}_u = F_\eta - R_\eta`,
:math:`\mathcal{P}_v = F_\zeta - R_\zeta` (eq. 4). The stage angle :math:`\theta` is an active
right-handed rotation of the object about :math:`+z`; a shift :math:`s` translates the object by
:math:`s\,\mathbf{e}` after the rotation.

Examples
--------
>>> import numpy as np
>>> from conecal.model.geometry import ScannerGeometry
>>> g = ScannerGeometry.from_deg(beta_deg=-5, gamma_deg=4, source_mm=(101, 1),
...                              detector_ref_mm=(-50, 0, 0))
>>> print(f"D = {g.D_mm:.3f}, Pu = {g.Pu_mm:.4f}, Pv = {g.Pv_mm:.3f}")
D = 150.425, Pu = 0.0795, Pv = -13.198
>>> uv = g.project([[0.0, 0.0, 0.0]])
>>> uv.shape
(1, 2)
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from conecal.errors import ConecalError

__all__ = [
    "rot_B",
    "rot_G",
    "rot_z",
    "R_scanner2det",
    "project_omega",
    "ScannerGeometry",
    "ViewPose",
    "FrameChange",
]


def rot_B(beta_rad: float) -> np.ndarray:
    """Matrix :math:`\\mathcal{B}(\\beta)` of eq. (1)."""
    c, s = math.cos(beta_rad), math.sin(beta_rad)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def rot_G(gamma_rad: float) -> np.ndarray:
    """Matrix :math:`\\mathcal{G}(\\gamma)` of eq. (1)."""
    c, s = math.cos(gamma_rad), math.sin(gamma_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def rot_z(angle_rad) -> np.ndarray:
    """Active right-handed rotation about +z; an array of angles gives shape (n, 3, 3)."""
    a = np.asarray(angle_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    m = np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)
    return m


def R_scanner2det(beta_rad: float, gamma_rad: float) -> np.ndarray:
    """:math:`\\mathcal{G}\\mathcal{B}`: maps scanner (Oxyz) components to detector components.

    Its rows are the detector axes xi (normal, towards the source), eta (= u) and zeta (= v)
    expressed in the scanner frame (eq. 2).
    """
    return rot_G(gamma_rad) @ rot_B(beta_rad)  # eq. (2)


def _vec(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ConecalError(f"{name} must have {n} components, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ConecalError(f"{name} has non-finite components: {a.tolist()}")
    return a


@dataclass(frozen=True, eq=False)
class ViewPose:
    """The pose of source and detector for one view, in some fixed frame (usually the object's).

    This is the canonical per-view vector form: the source point, the detector reference point
    (origin of the (u, v) observation frame) and the unit vectors of the u and v axes.

    Parameters
    ----------
    source_mm : array_like of shape (3,)
    detector_origin_mm : array_like of shape (3,)
        The point (u, v) = (0, 0) of the detector.
    u_axis, v_axis : array_like of shape (3,)
        Orthonormal unit vectors of the detector's u (rows) and v (columns) axes.
    """

    source_mm: np.ndarray
    detector_origin_mm: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray

    def __post_init__(self):
        for name in ("source_mm", "detector_origin_mm", "u_axis", "v_axis"):
            object.__setattr__(self, name, _vec(getattr(self, name), 3, name))
        if abs(self.u_axis @ self.v_axis) > 1e-9 or not (
            abs(np.linalg.norm(self.u_axis) - 1) < 1e-9 and abs(np.linalg.norm(self.v_axis) - 1) < 1e-9
        ):
            raise ConecalError("u_axis and v_axis must be orthonormal unit vectors")

    def _key(self) -> tuple:
        return tuple(float(x) for name in ("source_mm", "detector_origin_mm", "u_axis", "v_axis")
                     for x in getattr(self, name))

    def __eq__(self, other):
        """Equal when every component is equal (use :meth:`project` tolerances for closeness)."""
        if not isinstance(other, ViewPose):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    @property
    def normal(self) -> np.ndarray:
        """Detector normal xi = u x v; it points from the detector towards the source."""
        return np.cross(self.u_axis, self.v_axis)

    @property
    def D_mm(self) -> float:
        """Source to detector distance, eq. (4)."""
        return float((self.source_mm - self.detector_origin_mm) @ self.normal)

    @property
    def principal_point_mm(self) -> np.ndarray:
        """(Pu, Pv): orthogonal projection of the source on the detector, eq. (4)."""
        d = self.source_mm - self.detector_origin_mm
        return np.array([d @ self.u_axis, d @ self.v_axis])

    def project(self, points_mm) -> np.ndarray:
        """Project points of shape (N, 3) to (u, v) in mm, shape (N, 2) (eqs. 5-6)."""
        p = np.atleast_2d(np.asarray(points_mm, dtype=float))
        M = np.stack([self.normal, self.u_axis, self.v_axis])
        q = (p - self.source_mm) @ M.T  # components of p - F in the detector frame
        D = self.D_mm
        P = self.principal_point_mm
        tau = D / (-q[:, 0])  # eq. (6)
        return P + q[:, 1:] * tau[:, None]  # eq. (5)

    def projection_matrix(self) -> np.ndarray:
        """The 3x4 matrix mapping homogeneous points (mm) to homogeneous (u, v, 1) in mm.

        Normalised so that the third row is (-xi, xi . F): the homogeneous weight is the depth
        of the point in front of the source along the viewing direction.
        """
        xi, eu, ev = self.normal, self.u_axis, self.v_axis
        D = self.D_mm
        Pu, Pv = self.principal_point_mm
        # rows: u w = D <eta, p - F> + Pu <-xi, p - F>, v w likewise, w = <-xi, p - F>
        H = np.stack([D * eu - Pu * xi, D * ev - Pv * xi, -xi])
        return np.hstack([H, -(H @ self.source_mm)[:, None]])

    @classmethod
    def from_projection_matrix(cls, P) -> "ViewPose":
        """Decompose a 3x4 projection matrix to (u, v) in mm back to a pose.

        The matrix may carry any non-zero scale. The detector reference point is recovered as
        the point of the detector plane that maps to (u, v) = (0, 0) with the orientation of the
        (u, v) axes right-handed with the normal towards the source.
        """
        P = np.asarray(P, dtype=float)
        if P.shape != (3, 4) or not np.all(np.isfinite(P)):
            raise ConecalError("a projection matrix must be a finite 3x4 array")
        H = P[:, :3]
        n3 = np.linalg.norm(H[2])
        if n3 == 0 or abs(np.linalg.det(H)) < 1e-12 * np.linalg.norm(H) ** 3:
            raise ConecalError("the projection matrix is singular: it is not a cone-beam projection")
        for sign in (1.0, -1.0):
            Hs = sign * H / n3
            xi = -Hs[2]
            r0 = Hs[0] - (Hs[0] @ (-xi)) * (-xi)
            r1 = Hs[1] - (Hs[1] @ (-xi)) * (-xi)
            Pu, Pv = Hs[0] @ (-xi), Hs[1] @ (-xi)
            D = 0.5 * (np.linalg.norm(r0) + np.linalg.norm(r1))
            eu, ev = r0 / np.linalg.norm(r0), r1 / np.linalg.norm(r1)
            if np.cross(eu, ev) @ xi > 0:
                break
        else:  # pragma: no cover - one of the two signs always works
            raise ConecalError("cannot decompose the projection matrix")
        if abs(eu @ ev) > 1e-6:
            raise ConecalError("the projection matrix has skewed detector axes; conecal needs a square-pixel, unskewed detector")
        F = -np.linalg.solve(P[:, :3], P[:, 3])
        R = F - D * xi - Pu * eu - Pv * ev
        return cls(source_mm=F, detector_origin_mm=R, u_axis=eu, v_axis=ev)

    def transformed(self, R_old2new, t_new_mm=(0.0, 0.0, 0.0)) -> "ViewPose":
        """The same pose in another frame: x_new = R_old2new @ x_old + t_new_mm."""
        Rm = np.asarray(R_old2new, dtype=float)
        t = np.asarray(t_new_mm, dtype=float)
        return ViewPose(
            source_mm=Rm @ self.source_mm + t,
            detector_origin_mm=Rm @ self.detector_origin_mm + t,
            u_axis=Rm @ self.u_axis,
            v_axis=Rm @ self.v_axis,
        )


@dataclass(frozen=True)
class FrameChange:
    """How a user's frame maps to the paper's scanner frame: x_paper = R_user2paper x_user + t."""

    R_user2paper: np.ndarray
    t_mm: np.ndarray

    def apply(self, points_mm) -> np.ndarray:
        p = np.asarray(points_mm, dtype=float)
        return p @ self.R_user2paper.T + self.t_mm


@dataclass(frozen=True, eq=False)
class ScannerGeometry:
    """The scanner geometry: detector angles, source and detector reference point, in Oxyz.

    Equivalent to the parameter set Omega = (beta, gamma, Fx, Fy, D, Pu, Pv) of eq. (7); the
    detector reference point R follows from Omega through eq. (4) and vice versa.

    Parameters
    ----------
    beta_rad : float
        Angle between the detector plane and the rotation axis (rotation about y, eq. 1).
    gamma_rad : float
        Angle between the detector's u axis and the line l (rotation about xi, eq. 1).
    source_mm : tuple of 2 floats
        (Fx, Fy); the source lies in the central plane, Fz = 0.
    detector_ref_mm : tuple of 3 floats
        (Rx, Ry, Rz), the detector reference point in the scanner frame Oxyz.

    Use :meth:`from_deg` for angles in degrees and :meth:`from_omega` for the parameter set.
    """

    beta_rad: float
    gamma_rad: float
    source_mm: tuple
    detector_ref_mm: tuple

    def __post_init__(self):
        F = _vec(self.source_mm, 2, "source_mm")
        R = _vec(self.detector_ref_mm, 3, "detector_ref_mm")
        for name in ("beta_rad", "gamma_rad"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ConecalError(f"{name} must be finite")
            if abs(v) >= math.pi / 2:
                raise ConecalError(f"{name} = {math.degrees(v):.3f} deg: conecal needs |angle| < 90 deg")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "source_mm", tuple(float(x) for x in F))
        object.__setattr__(self, "detector_ref_mm", tuple(float(x) for x in R))
        if self.D_mm <= 0:
            raise ConecalError(
                f"the source is not in front of the detector (D = {self.D_mm:.4g} mm): "
                "the detector normal xi must point towards the source"
            )

    # -- constructors -------------------------------------------------------------------------
    @classmethod
    def from_deg(cls, *, beta_deg, gamma_deg, source_mm, detector_ref_mm) -> "ScannerGeometry":
        """Construct from angles in degrees."""
        return cls(
            beta_rad=math.radians(beta_deg),
            gamma_rad=math.radians(gamma_deg),
            source_mm=tuple(source_mm),
            detector_ref_mm=tuple(detector_ref_mm),
        )

    @classmethod
    def from_omega(cls, *, beta_rad, gamma_rad, Fx_mm, Fy_mm, D_mm, Pu_mm, Pv_mm) -> "ScannerGeometry":
        """Construct from the parameter set Omega of eq. (7); R follows from eq. (4)."""
        M = R_scanner2det(beta_rad, gamma_rad)
        F = np.array([Fx_mm, Fy_mm, 0.0])
        R = F - M.T @ np.array([D_mm, Pu_mm, Pv_mm])  # eq. (4): GB R = GB F - (D, Pu, Pv)
        return cls(beta_rad=beta_rad, gamma_rad=gamma_rad, source_mm=(Fx_mm, Fy_mm), detector_ref_mm=tuple(R))

    @classmethod
    def from_pose(cls, pose: ViewPose, *, axis_point_mm=(0.0, 0.0, 0.0), axis_direction=(0.0, 0.0, 1.0)):
        """Convert any description of source and detector into the paper's scanner frame.

        Parameters
        ----------
        pose : ViewPose
            Source, detector reference point and u, v axes in the user's frame (stage angle 0).
        axis_point_mm, axis_direction : array_like of shape (3,)
            A point on the rotation axis and its direction (right-handed sense of the stage
            rotation) in the user's frame.

        Returns
        -------
        geometry : ScannerGeometry
        frame : FrameChange
            Maps the user's coordinates to the paper's Oxyz: x is chosen perpendicular to the
            line l and towards the source side, O on the axis in the central plane.
        """
        a = _vec(axis_direction, 3, "axis_direction")
        a = a / np.linalg.norm(a)
        c = _vec(axis_point_mm, 3, "axis_point_mm")
        xi = pose.normal
        # 1. rotate the axis onto +z
        R1 = _rotation_taking(a, np.array([0.0, 0.0, 1.0]))
        xi1 = R1 @ xi
        horiz = math.hypot(xi1[0], xi1[1])
        if horiz < 1e-9:
            raise ConecalError("the detector is perpendicular to the rotation axis (beta = 90 deg): no circular cone-beam geometry")
        # 2. rotate about z so that xi has no y component and a positive x component
        phi = math.atan2(xi1[1], xi1[0])
        R2 = rot_z(-phi) @ R1
        F = R2 @ (pose.source_mm - c)
        t = -R2 @ c - np.array([0.0, 0.0, F[2]])  # 3. origin in the central plane
        frame = FrameChange(R_user2paper=R2, t_mm=t)
        p = pose.transformed(R2, t)
        xi_p, eu = p.normal, p.u_axis
        beta = math.atan2(-xi_p[2], xi_p[0])  # xi = (cos b, 0, -sin b)
        ev = p.v_axis
        gamma = math.atan2(-ev[1], eu[1])  # eta_y = cos g, zeta_y = -sin g
        g = cls(beta_rad=beta, gamma_rad=gamma, source_mm=(p.source_mm[0], p.source_mm[1]),
                detector_ref_mm=tuple(p.detector_origin_mm))
        return g, frame

    @classmethod
    def from_euler(cls, seq: str, angles_deg, *, source_mm, detector_ref_mm,
                   axis_point_mm=(0.0, 0.0, 0.0), axis_direction=(0.0, 0.0, 1.0)):
        """Convert a detector orientation given by three Euler angles into the paper's frame.

        The orientation is ``scipy.spatial.transform.Rotation.from_euler(seq, angles_deg,
        degrees=True)`` applied to the ideal detector, whose u, v axes and normal are +y, +z and
        +x of the user's frame (lower-case ``seq`` = extrinsic, upper-case = intrinsic axes, as in
        scipy). ``source_mm`` and ``detector_ref_mm`` are 3-vectors in the user's frame, whose
        rotation axis is given by ``axis_point_mm`` and ``axis_direction``.

        Returns the geometry and the :class:`FrameChange` from the user's frame to Oxyz.
        """
        from scipy.spatial.transform import Rotation

        Rm = Rotation.from_euler(seq, angles_deg, degrees=True).as_matrix()
        pose = ViewPose(source_mm=source_mm, detector_origin_mm=detector_ref_mm,
                        u_axis=Rm @ [0.0, 1.0, 0.0], v_axis=Rm @ [0.0, 0.0, 1.0])
        return cls.from_pose(pose, axis_point_mm=axis_point_mm, axis_direction=axis_direction)

    # -- derived quantities -------------------------------------------------------------------
    @property
    def beta_deg(self) -> float:
        return math.degrees(self.beta_rad)

    @property
    def gamma_deg(self) -> float:
        return math.degrees(self.gamma_rad)

    @property
    def R_scanner2det(self) -> np.ndarray:
        """GB of eq. (2); rows are xi, u and v axes in Oxyz."""
        return R_scanner2det(self.beta_rad, self.gamma_rad)

    @property
    def source(self) -> np.ndarray:
        """F = (Fx, Fy, 0) in Oxyz."""
        return np.array([self.source_mm[0], self.source_mm[1], 0.0])

    @property
    def detector_ref(self) -> np.ndarray:
        return np.array(self.detector_ref_mm)

    @property
    def _FR_det(self) -> np.ndarray:
        return self.R_scanner2det @ (self.source - self.detector_ref)  # eq. (4)

    @property
    def D_mm(self) -> float:
        """Source to detector distance D = F_xi - R_xi, eq. (4)."""
        return float(self._FR_det[0])

    @property
    def Pu_mm(self) -> float:
        """Pu = F_eta - R_eta, eq. (4)."""
        return float(self._FR_det[1])

    @property
    def Pv_mm(self) -> float:
        """Pv = F_zeta - R_zeta, eq. (4)."""
        return float(self._FR_det[2])

    @property
    def principal_point_mm(self) -> np.ndarray:
        return self._FR_det[1:].copy()

    def parameters(self) -> dict:
        """The geometry as named numbers: beta_deg, gamma_deg, Fx_mm, Fy_mm, D_mm, Pu_mm, Pv_mm, Rx_mm, Ry_mm, Rz_mm."""
        R = self.detector_ref
        return {"beta_deg": self.beta_deg, "gamma_deg": self.gamma_deg, "Fx_mm": self.source_mm[0],
                "Fy_mm": self.source_mm[1], "D_mm": self.D_mm, "Pu_mm": self.Pu_mm, "Pv_mm": self.Pv_mm,
                "Rx_mm": float(R[0]), "Ry_mm": float(R[1]), "Rz_mm": float(R[2])}

    @property
    def omega(self) -> np.ndarray:
        """Omega of eq. (7): (beta_rad, gamma_rad, Fx, Fy, D, Pu, Pv)."""
        return np.array([self.beta_rad, self.gamma_rad, *self.source_mm, *self._FR_det])

    @classmethod
    def from_omega_vector(cls, omega) -> "ScannerGeometry":
        b, g, fx, fy, d, pu, pv = (float(x) for x in omega)
        return cls.from_omega(beta_rad=b, gamma_rad=g, Fx_mm=fx, Fy_mm=fy, D_mm=d, Pu_mm=pu, Pv_mm=pv)

    # -- projection ---------------------------------------------------------------------------
    def pose(self, angle_rad: float = 0.0, shift_mm: float = 0.0, shift_direction=None) -> ViewPose:
        """Source and detector in the object's frame at the given stage angle and shift.

        The object frame coincides with Oxyz at stage angle 0 and no shift. The object is
        rotated by ``angle_rad`` about +z, then translated by ``shift_mm * shift_direction``;
        equivalently source and detector move by the inverse motion.
        """
        e = _shift_vector(shift_mm, shift_direction)
        Rinv = rot_z(-angle_rad)
        M = self.R_scanner2det
        return ViewPose(
            source_mm=Rinv @ (self.source - e),
            detector_origin_mm=Rinv @ (self.detector_ref - e),
            u_axis=Rinv @ M[1],
            v_axis=Rinv @ M[2],
        )

    def projection_matrix(self, angle_rad: float = 0.0, shift_mm: float = 0.0, shift_direction=None) -> np.ndarray:
        """3x4 matrix from homogeneous object points (mm, stage angle 0) to (u, v, 1) in mm."""
        return self.pose(angle_rad, shift_mm, shift_direction).projection_matrix()

    def project(self, points_mm, angle_rad=0.0, shift_mm=0.0, shift_direction=None) -> np.ndarray:
        """Project object points to the detector, eqs. (3)-(6).

        Parameters
        ----------
        points_mm : array_like of shape (N, 3)
            Points in the object frame (= Oxyz at stage angle 0, no shift).
        angle_rad : float or array_like of shape (V,)
            Stage angle(s), active right-handed rotations about +z.
        shift_mm : float or array_like of shape (V,)
            Translation(s) along ``shift_direction`` applied after the rotation.
        shift_direction : array_like of shape (3,), optional
            Unit direction e of the shift; required when a shift is non-zero.

        Returns
        -------
        ndarray of shape (N, 2), or (V, N, 2) for several angles: (u, v) in mm.
        """
        p = np.atleast_2d(np.asarray(points_mm, dtype=float))
        if p.ndim != 2 or p.shape[1] != 3:
            raise ConecalError("points_mm must have shape (N, 3)")
        angles = np.asarray(angle_rad, dtype=float)
        scalar = angles.ndim == 0
        angles = np.atleast_1d(angles)
        shifts = np.broadcast_to(np.asarray(shift_mm, dtype=float), angles.shape)
        out = np.empty((angles.size, p.shape[0], 2))
        for k, (a, s) in enumerate(zip(angles, shifts)):
            x = p @ rot_z(a).T + _shift_vector(s, shift_direction)
            out[k], tau = project_omega(self.omega, x)
            if np.any(tau <= 0):
                raise ConecalError("a point lies behind the source or in the source plane: it has no projection")
        return out[0] if scalar else out

    # -- comparison and serialisation -----------------------------------------------------------
    def isclose(self, other: "ScannerGeometry", *, atol_mm: float = 1e-9, atol_rad: float = 1e-12) -> bool:
        """True if all angles agree to ``atol_rad`` and all positions to ``atol_mm``."""
        a, b = self.omega, other.omega
        ok_ang = np.all(np.abs(a[:2] - b[:2]) <= atol_rad)
        ok_len = np.all(np.abs(a[2:] - b[2:]) <= atol_mm) and np.allclose(
            self.detector_ref, other.detector_ref, rtol=0, atol=atol_mm)
        return bool(ok_ang and ok_len)

    def __eq__(self, other):
        if not isinstance(other, ScannerGeometry):
            return NotImplemented
        return self.isclose(other)

    __hash__ = None

    def __repr__(self):
        return (
            f"ScannerGeometry(beta_rad={self.beta_rad!r}, gamma_rad={self.gamma_rad!r}, "
            f"source_mm={self.source_mm!r}, detector_ref_mm={self.detector_ref_mm!r})"
        )


def project_omega(omega, X):
    """Eqs. (2)-(6) for points X of shape (M, 3) in Oxyz and Omega = (beta, gamma, Fx, Fy, D, Pu, Pv).

    Returns (u, v) of shape (M, 2) and tau of shape (M,) (tau <= 0: no projection). The fast
    path of :meth:`ScannerGeometry.project`, also used by the refinement.
    """
    beta, gamma, Fx, Fy, D, Pu, Pv = omega
    M = R_scanner2det(beta, gamma)
    q = np.asarray(X, dtype=float) @ M.T  # eq. (2)
    Fd = M @ np.array([Fx, Fy, 0.0])
    tau = D / (Fd[0] - q[:, 0])  # eq. (6)
    return np.stack([Pu + (q[:, 1] - Fd[1]) * tau, Pv + (q[:, 2] - Fd[2]) * tau], 1), tau  # eq. (5)


def _shift_vector(shift_mm, shift_direction) -> np.ndarray:
    s = float(shift_mm)
    if s == 0.0:
        return np.zeros(3)
    if shift_direction is None:
        raise ConecalError("a non-zero shift needs shift_direction")
    e = np.asarray(shift_direction, dtype=float)
    return s * e / np.linalg.norm(e)


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-15:
        if c > 0:
            return np.eye(3)
        # half turn about any axis perpendicular to a
        p = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(p) < 1e-6:
            p = np.cross(a, [0.0, 1.0, 0.0])
        p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)
