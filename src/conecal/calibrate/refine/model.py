r"""The joint model of the refinement (see :mod:`conecal.calibrate.refine.fit`).

.. math::

    (u, v)_{kj} = \pi_\Omega(R_z(\theta_k)(p_0 + \mathcal{A} q_j) + s_k \mathbf{e})

with Omega of eq. (7), the phantom pose p0, A of eq. (10) and the shift direction e (eq. 25).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from conecal.errors import ConecalError, DegenerateConfigurationError
from conecal.measurements import Measurements
from conecal.model.geometry import ScannerGeometry, project_omega
from conecal.model.parameters import OMEGA_NAMES, POINT_POSE_NAMES, POSE_NAMES
from conecal.model.phantoms import PointPhantom
from conecal.numerics import numeric_jacobian, tangent_basis

__all__ = ["JointModel", "covariances"]


class JointModel:
    """The joint model of the refinement: parameter layout, prediction and reported outputs.

    Parameters
    ----------
    meas : Measurements
    init : dict
        Starting point: ``geometry`` and ``center_mm``, ``R_phantom2scanner`` (``point_mm`` for the
        point phantom), optionally ``shift_direction`` and ``fixed_values`` (fit name -> value).
    fixed : sequence of str
        Fit parameters held at their start (names of :data:`conecal.model.parameters.OMEGA_NAMES`, the pose, ...).
    bundle : bool
        Also fit the phantom's own points (their scale fixed by ``known_distance``).
    known_distance : (label_a, label_b, distance_mm), optional
    """

    def __init__(self, meas: Measurements, init: dict, fixed=(), bundle=False, known_distance=None):
        ph = meas.phantom
        self.phantom = ph
        self.is_point = isinstance(ph, PointPhantom)
        if self.is_point:
            self.labels = ["p"]
            self.q0 = np.zeros((1, 3))
        else:
            self.labels = list(ph.labels)
            self.q0 = np.asarray(ph.offsets_mm, dtype=float)
        lab_index = {k: i for i, k in enumerate(self.labels)}
        vk, pj, obs = [], [], []
        for k, v in enumerate(meas.views):
            for lab, uv in v.markers.items():
                vk.append(k)
                pj.append(lab_index[lab])
                obs.append(uv)
        self.vk, self.pj = np.array(vk), np.array(pj)
        self.obs = np.array(obs, dtype=float)
        self.theta = meas.angles_rad
        self.shift = meas.shifts_mm
        self.has_shift = bool(np.any(self.shift != 0))
        self.init = init
        names = list(OMEGA_NAMES)
        if self.is_point:
            names += list(POINT_POSE_NAMES)
        else:
            names += list(POSE_NAMES)
        if self.has_shift:
            names += ["e_1", "e_2"]
        self.bundle = bool(bundle) and not self.is_point
        if self.bundle:
            names += [f"q[{lab}][{c}]" for lab in self.labels for c in "tsh"]
        # rotations are parametrised in a basis; for points on one line the turn about it is not seen
        self.Bmat = np.eye(3)
        if not self.is_point:
            A0 = np.asarray(init["R_phantom2scanner"], dtype=float)
            sv, vt = np.linalg.svd(self.q0 - self.q0.mean(0))[1:]
            if len(self.q0) < 3 or sv[1] < 1e-9 * max(sv[0], 1e-12):
                line = A0 @ vt[0]
                _, n1, n2 = tangent_basis(line)
                self.Bmat = np.stack([n1, n2, line], 1)
                fixed = tuple(fixed) + (("rot_z",) if "rot_z" not in fixed else ())
        bad = [f for f in fixed if f not in names]
        if bad:
            raise ConecalError(f"cannot hold {bad} fixed; parameters are {', '.join(names)}")
        self.all_names = names
        self.fixed = tuple(fixed)
        self.free = [n for n in names if n not in self.fixed]
        x_all = np.zeros(len(names))
        om = init["geometry"].omega
        x_all[:7] = om
        if self.is_point:
            p = init["point_mm"]
            x_all[7], x_all[8] = math.atan2(p[1], p[0]), p[2]
            self.radius = ph.radius_mm
        else:
            x_all[7:10] = init["center_mm"]
            self.A0 = np.asarray(init["R_phantom2scanner"], dtype=float)
        if self.has_shift:
            e0 = init.get("shift_direction")
            if e0 is None:
                e0 = np.array([0.0, 0.0, 1.0])
            self.e0, self.t1, self.t2 = tangent_basis(np.asarray(e0, dtype=float))
        self.x_all0 = x_all
        for n, val in init.get("fixed_values", {}).items():
            if n in names:
                x_all[names.index(n)] = val
        self.idx_free = np.array([names.index(n) for n in self.free])
        self.known_distance = known_distance
        if self.bundle:
            if known_distance is None:
                a, b = 0, 1
                self.known_distance = (self.labels[a], self.labels[b], float(np.linalg.norm(self.q0[a] - self.q0[b])))
            la, lb, dist = self.known_distance
            self.kd_idx = (lab_index[la], lab_index[lb], float(dist))

    def full(self, x_free):
        x = self.x_all0.copy()
        x[self.idx_free] = x_free
        return x

    def unpack(self, x):
        om = x[:7]
        if self.is_point:
            a0, z0 = x[7], x[8]
            P = np.array([[self.radius * math.cos(a0), self.radius * math.sin(a0), z0]])
            c = np.array([0.0, 0.0, z0])
            A = None
            q = None
            off = 9
        else:
            c = x[7:10]
            A = Rotation.from_rotvec(self.Bmat @ x[10:13]).as_matrix() @ self.A0
            off = 13
            q = self.q0
            if self.bundle:
                nb = 3 * len(self.labels)
                q = self.q0 + x[off + (2 if self.has_shift else 0):][:nb].reshape(-1, 3)
            P = c + q @ A.T
        e = None
        if self.has_shift:
            e = self.e0 + x[off] * self.t1 + x[off + 1] * self.t2
            e = e / np.linalg.norm(e)
        return om, c, A, e, P, q

    def predict(self, x):
        om, c, A, e, P, q = self.unpack(x)
        X = P[self.pj]
        th = self.theta[self.vk]
        ct, st = np.cos(th), np.sin(th)
        Xr = np.stack([ct * X[:, 0] - st * X[:, 1], st * X[:, 0] + ct * X[:, 1], X[:, 2]], 1)
        if e is not None:
            Xr = Xr + self.shift[self.vk][:, None] * e
        return project_omega(om, Xr)[0]

    def gauge_rows(self, x):
        """Bundle adjustment: fix translation, rotation and scale of the phantom's own points."""
        if not self.bundle:
            return np.zeros(0)
        *_, q = self.unpack(x)
        dq = q - self.q0
        ia, ib, dist = self.kd_idx
        w = 1e3
        return w * np.concatenate([dq.sum(0), np.cross(self.q0, dq).sum(0), [np.linalg.norm(q[ia] - q[ib]) - dist]])

    def residuals(self, x_free, mask=None):
        x = self.full(x_free)
        r = (self.predict(x) - self.obs)
        if mask is not None:
            r = r[mask]
        return np.concatenate([r.ravel(), self.gauge_rows(x)])

    def outputs(self, x) -> np.ndarray:
        om, c, A, e, P, q = self.unpack(x)
        g = ScannerGeometry.from_omega_vector(om)
        v = [math.degrees(om[0]), math.degrees(om[1]), om[2], om[3], 0.0, *g.detector_ref, g.D_mm, g.Pu_mm, g.Pv_mm, *c]
        if e is not None:
            v += list(e)
        return np.array(v)


def output_jacobian(model: JointModel, x_free: np.ndarray) -> np.ndarray:
    return numeric_jacobian(lambda z: model.outputs(model.full(z)), x_free)


def covariances(model: JointModel, x_free, J, sigma):
    JTJ = J.T @ J
    try:
        cov_x = sigma**2 * np.linalg.inv(JTJ)
    except np.linalg.LinAlgError:
        raise DegenerateConfigurationError("the views do not determine all parameters (singular normal matrix)") from None
    cond = np.linalg.cond(JTJ)
    G = output_jacobian(model, x_free)
    cov_out = G @ cov_x @ G.T
    return cov_x, cov_out, cond
