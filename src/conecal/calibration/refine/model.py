r"""The joint model of the refinement (see :mod:`conecal.calibration.refine.fit`).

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
from conecal.model.parameters import OMEGA_NAMES, POINT_POSE_NAMES, POSE_NAMES, entry_vector, file_values
from conecal.model.phantoms import PointPhantom
from conecal.numerics import numeric_jacobian, tangent_basis

__all__ = ["JointModel", "covariances", "correlation_analysis", "CORRELATION_LIMIT"]

#: |correlation| above which two parameters are called nearly inseparable (issue 9: 0.999).
CORRELATION_LIMIT = 0.999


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
        #: a phantom of unknown coordinates: its points are fitted in the object frame at stage angle 0
        #: (pose held at p0 = 0, A = I) and its one scale is a constraint row
        self.unknown = not getattr(ph, "coordinates_known", True)
        self.gauge_fixed = ()
        init, fixed, bundle = self._init_points(meas, init, fixed, bundle)
        lab_index = self._init_observations(meas)
        self.init = init
        names = self._parameter_names(bundle)
        fixed = self._init_rotation_basis(init, fixed)
        bad = [f for f in fixed if f not in names]
        if bad:
            raise ConecalError(f"cannot hold {bad} fixed; parameters are {', '.join(names)}")
        self.all_names = names
        self.fixed = tuple(fixed)
        self.free = [n for n in names if n not in self.fixed]
        self._init_start_vector(init, names)
        self.idx_free = np.array([names.index(n) for n in self.free])
        self._init_known_distance(known_distance, lab_index)

    def _init_points(self, meas, init, fixed, bundle):
        """Set the labels and the nominal points ``q0``; for unknown points also the gauge (returns init, fixed, bundle)."""
        ph = meas.phantom
        if self.unknown:
            if "points_mm" not in init:
                raise ConecalError("a phantom of unknown coordinates needs start points (init['points_mm']); "
                                   "use conecal.calibration.start.start_unknown_points")
            self.labels = list(ph.labels) or list(dict.fromkeys(k for v in meas.views for k in v.markers))
            missing = [k for k in self.labels if k not in init["points_mm"]]
            if missing:
                raise ConecalError(f"no start point for marker(s) {missing}")
            self.q0 = np.array([init["points_mm"][k] for k in self.labels], dtype=float)
            init = {**init, "center_mm": np.zeros(3), "R_phantom2scanner": np.eye(3)}
            bundle = True
            self.gauge_fixed = tuple(n for n in POSE_NAMES if n not in fixed)
            fixed = tuple(fixed) + self.gauge_fixed
            for k in ph.scale.labels:
                if k not in self.labels:
                    raise ConecalError(f"the scale names marker {k!r}, which no view shows")
        elif self.is_point:
            self.labels = ["p"]
            self.q0 = np.zeros((1, 3))
        else:
            self.labels = list(ph.labels)
            self.q0 = np.asarray(ph.offsets_mm, dtype=float)
        return init, fixed, bundle

    def _init_observations(self, meas):
        """Set the observations (view, point index, measured u v), the angles and the shifts; returns label -> index."""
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
        return lab_index

    def _parameter_names(self, bundle):
        """The names of all fit parameters (sets ``self.bundle``)."""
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
        return names

    def _init_rotation_basis(self, init, fixed):
        """Set the basis ``Bmat`` of the rotation parameters; returns ``fixed`` (with rot_z for collinear points)."""
        # rotations are parametrised in a basis; for points on one line the turn about it is not seen
        self.Bmat = np.eye(3)
        if not self.is_point and not self.unknown:
            A0 = np.asarray(init["R_phantom2scanner"], dtype=float)
            sv, vt = np.linalg.svd(self.q0 - self.q0.mean(0))[1:]
            if len(self.q0) < 3 or sv[1] < 1e-9 * max(sv[0], 1e-12):
                line = A0 @ vt[0]
                _, n1, n2 = tangent_basis(line)
                self.Bmat = np.stack([n1, n2, line], 1)
                fixed = tuple(fixed) + (("rot_z",) if "rot_z" not in fixed else ())
        return fixed

    def _init_start_vector(self, init, names):
        """Set the start vector ``x_all0`` (with the fixed values) and the references of the pose and the shift."""
        x_all = np.zeros(len(names))
        om = init["geometry"].omega
        x_all[:7] = om
        if self.is_point:
            p = init["point_mm"]
            x_all[7], x_all[8] = math.atan2(p[1], p[0]), p[2]
            self.radius = self.phantom.radius_mm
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

    def _init_known_distance(self, known_distance, lab_index):
        """Set the distance that fixes the scale of a bundle adjustment (none for unknown points: a constraint row)."""
        self.known_distance = known_distance
        if self.unknown:
            self.known_distance = None
        elif self.bundle:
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

    @property
    def n_constraints(self) -> int:
        """Number of independent constraint rows (:meth:`gauge_rows`): 7, 1 (unknown coordinates) or 0."""
        return 1 if self.unknown else 7 if self.bundle else 0

    def gauge_rows(self, x):
        """Bundle adjustment: fix translation, rotation and scale of the phantom's own points.

        For a phantom of unknown coordinates the pose is held (the phantom frame is the object
        frame) and the one row holds the phantom's scale: the distance of two markers, a marker's
        distance from the axis, or the source's, ``sqrt(Fx^2 + Fy^2)``.
        """
        if not self.bundle:
            return np.zeros(0)
        if self.unknown:
            om, *_, q = self.unpack(x)
            sc = self.phantom.scale
            val = sc.value_of(om[2:4], {lab: q[i] for i, lab in enumerate(self.labels)})
            return np.array([1e3 * (val - sc.value_mm)])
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

    def jacobian(self, x_free, mask=None, rel_step: float = 1e-6) -> np.ndarray:
        """Central-difference Jacobian of :meth:`residuals`, the points' columns in three groups.

        A point's coordinates move only that point's markers, so the t (s, h) coordinates of
        every point are perturbed at once: 2 (n_scanner + 3) evaluations of the projections
        instead of 2 (n_scanner + 3 n_points). The constraint rows are differenced column by
        column (they are cheap). Same steps and same result as
        :func:`conecal.numerics.numeric_jacobian`.
        """
        x_free = np.asarray(x_free, dtype=float)
        n = x_free.size
        sel = np.ones(len(self.obs), dtype=bool) if mask is None else mask
        rows_pj = np.repeat(self.pj[sel], 2)
        h = rel_step * np.maximum(1.0, np.abs(x_free))
        groups, point_of = [], {}
        for c in "tsh":
            cols = [i for i, nm in enumerate(self.free) if nm.startswith("q[") and nm.endswith(f"][{c}]")]
            if cols:
                groups.append(cols)
                for i in cols:
                    point_of[i] = self.labels.index(self.free[i][2:-4])
        grouped = {i for g in groups for i in g}
        groups = [[i] for i in range(n) if i not in grouped] + groups
        nres = 2 * int(sel.sum())
        ng = self.gauge_rows(self.full(x_free)).size
        J = np.zeros((nres + ng, n))

        def proj(z):
            return (self.predict(self.full(z))[sel]).ravel()

        for cols in groups:
            xp, xm = x_free.copy(), x_free.copy()
            xp[cols] += h[cols]
            xm[cols] -= h[cols]
            d = proj(xp) - proj(xm)
            if len(cols) == 1 and cols[0] not in point_of:
                J[:nres, cols[0]] = d / (2 * h[cols[0]])
            else:
                for i in cols:
                    rows = rows_pj == point_of[i]
                    J[:nres, i][rows] = d[rows] / (2 * h[i])
        if ng:
            for i in range(n):
                xp, xm = x_free.copy(), x_free.copy()
                xp[i] += h[i]
                xm[i] -= h[i]
                J[nres:, i] = (self.gauge_rows(self.full(xp)) - self.gauge_rows(self.full(xm))) / (2 * h[i])
        return J

    def outputs(self, x) -> np.ndarray:
        om, c, A, e, P, q = self.unpack(x)
        g = ScannerGeometry.from_omega_vector(om)
        return entry_vector(file_values(g, c, e), e is not None)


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


def correlation_analysis(cov, names, limit: float = CORRELATION_LIMIT) -> dict:
    """Correlations of the fitted parameters and the directions the data barely determine.

    Parameters
    ----------
    cov : ndarray of shape (n, n)
        Covariance of the free fit parameters.
    names : sequence of str
        Their names (any vocabulary; returned as given).
    limit : float
        A pair with ``|corr| > limit`` is nearly inseparable.

    Returns
    -------
    dict
        ``order`` (names with a non-zero variance), ``matrix`` (correlation, list of lists),
        ``pairs`` (``[a, b, corr]`` with ``|corr| > limit``, strongest first), ``groups``
        (sets of parameters linked by such pairs),
        ``vif`` (name -> variance inflation: the factor by which the variance exceeds what it
        would be if every other parameter were known) and ``weakest`` (the eigenvector of the
        normalised information matrix with the smallest eigenvalue: name -> component for the
        components above 0.2, and ``inflation``, the reciprocal of that eigenvalue).

    Examples
    --------
    >>> import numpy as np
    >>> from conecal.calibration.refine.model import correlation_analysis
    >>> c = correlation_analysis(np.array([[1.0, 0.9999], [0.9999, 1.0]]), ["a", "b"])
    >>> c["pairs"], c["groups"]
    ([['a', 'b', 0.9999]], [['a', 'b']])
    """
    cov = np.asarray(cov, dtype=float)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    keep = np.flatnonzero(std > 0)
    order = [names[i] for i in keep]
    C = cov[np.ix_(keep, keep)] / np.outer(std[keep], std[keep])
    C = np.clip((C + C.T) / 2, -1.0, 1.0)
    n = len(order)
    pairs = [[order[i], order[j], float(C[i, j])] for i in range(n) for j in range(i + 1, n) if abs(C[i, j]) > limit]
    pairs.sort(key=lambda p: -abs(p[2]))
    # the normalised information matrix is C^-1 (the correlation matrix inverted); its diagonal is the VIF
    w, V = np.linalg.eigh(C)
    w = np.clip(w, 1e-300, None)
    vif = np.einsum("ij,j,ij->i", V, 1.0 / w, V)
    Cinv = (V / w) @ V.T
    s = 1.0 / np.sqrt(np.clip(np.diag(Cinv), 1e-300, None))
    N = Cinv * np.outer(s, s)  # information normalised to a unit diagonal
    wn, Vn = np.linalg.eigh((N + N.T) / 2)
    e = Vn[:, 0]
    e = e * np.sign(e[np.argmax(np.abs(e))])
    weakest = {"inflation": float(1.0 / max(wn[0], 1e-300)),
               "components": {order[i]: float(e[i]) for i in np.argsort(-np.abs(e)) if abs(e[i]) > 0.2}}
    # groups: parameters linked by strong pairs (connected components)
    parent = list(range(n))

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i

    index = {k: i for i, k in enumerate(order)}
    for a, b, _ in pairs:
        parent[root(index[a])] = root(index[b])
    groups = {}
    for a, b, _ in pairs:
        for k in (a, b):
            groups.setdefault(root(index[k]), []).append(k)
    groups = [list(dict.fromkeys(g)) for g in groups.values()]
    return {"order": order, "matrix": C.tolist(), "pairs": pairs, "groups": groups,
            "vif": {k: float(v) for k, v in zip(order, vif)}, "weakest": weakest}
