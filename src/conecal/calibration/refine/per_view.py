"""Section 8: the pose of every view on its own, refined by least squares (no rotation axis assumed)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from conecal.calibration.analytic import view_coefficients
from conecal.calibration.section3 import single_view_pose
from conecal.errors import ConecalError, DegenerateConfigurationError
from conecal.measurements import Measurements
from conecal.model.phantoms import PointPhantom

__all__ = ["refine_per_view", "PerViewResult", "POSES_FORMAT"]

#: The file format of per-view poses.
POSES_FORMAT = "conecal/poses@1"


@dataclass(frozen=True)
class PerViewResult:
    """The pose of every view on its own (section 8): no scanner geometry, no rotation axis.

    Attributes
    ----------
    poses : tuple of dict
        Per view: ``angle_deg``, ``source_in_phantom_mm``, ``Theta`` (3 x 3), ``sdd_mm``,
        ``principal_point_mm``, their ``std`` and the view's ``rms_mm``.
    method : str
    warnings : list of str
    """

    poses: tuple
    method: str = "per-view refined poses"
    warnings: list = field(default_factory=list)

    @property
    def geometry(self):
        """None: the views' poses are not tied to one rotation axis."""
        return None

    @property
    def rms_mm(self) -> float:
        """The RMS reprojection error over the views (mm)."""
        return float(np.sqrt(np.mean([p["rms_mm"] ** 2 for p in self.poses]))) if self.poses else float("nan")

    def to_dict(self) -> dict:
        """The ``conecal/poses@1`` object."""
        d = {"format": POSES_FORMAT, "method": self.method, "per_view_poses": [dict(p) for p in self.poses]}
        if self.warnings:
            d["warnings"] = list(self.warnings)
        return d


def refine_per_view(meas: Measurements) -> PerViewResult:
    """Section 8: refine the pose of every view on its own (no rotation axis assumed).

    Each view's nine pose parameters (source in the phantom frame, detector orientation, D, Pu,
    Pv) are fitted to its markers, starting from the analytic single-view pose.

    Returns
    -------
    PerViewResult
        One pose per view with its standard deviations and the RMS residual.
    """
    ph = meas.phantom
    if isinstance(ph, PointPhantom):
        raise ConecalError("the per-view pose needs a phantom with six or more points (octahedron or point set)")
    if not ph.coordinates_known:
        raise ConecalError("the per-view pose needs the phantom's point coordinates, which a phantom of unknown "
                           "coordinates does not give; calibrate without --method per-view (the points are fitted)")
    design = ph.placed_points((0.0, 0.0, 0.0), np.eye(3))  # the points in the phantom's own frame
    out = []
    for v in meas.views:
        labels = [k for k in ph.labels if k in v.markers]
        q = np.array([design[k] for k in labels])
        obs = v.uv(labels)
        if obs.size <= 9:
            raise DegenerateConfigurationError(f"view at {v.angle_deg:g} deg: {obs.size} coordinates for 9 pose parameters")
        p = single_view_pose(view_coefficients(ph, v))
        T0 = p.Theta
        s0 = p.pose_in_phantom.source_mm

        def resid(z):
            T = Rotation.from_rotvec(z[3:6]).as_matrix() @ T0
            y = (q - z[:3]) @ T.T  # q - F in the detector frame
            tau = z[6] / (-y[:, 0])
            return (np.stack([z[7] + y[:, 1] * tau, z[8] + y[:, 2] * tau], 1) - obs).ravel()

        z0 = np.concatenate([s0, np.zeros(3), [p.D_mm], p.principal_point_mm])
        if not np.all(np.isfinite(resid(z0))):
            raise DegenerateConfigurationError(f"view at {v.angle_deg:g} deg: its analytic pose puts a marker on the "
                                               "source's plane; check the phantom's points and the labels")
        sol = least_squares(resid, z0, x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
        dof = obs.size - 9
        sig = float(np.sqrt((sol.fun**2).sum() / dof))
        N = sol.jac.T @ sol.jac
        if not np.isfinite(np.linalg.cond(N)) or np.linalg.cond(N) > 1e14:  # pinv would give 0 where nothing is known
            raise DegenerateConfigurationError(f"view at {v.angle_deg:g} deg: its markers do not determine the nine pose "
                                               "parameters (a singular fit); use a phantom of six or more points not "
                                               "in one plane, or calibrate without --method per-view")
        cov = sig**2 * np.linalg.inv(N)
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        T = Rotation.from_rotvec(sol.x[3:6]).as_matrix() @ T0
        out.append({"angle_deg": v.angle_deg, "source_in_phantom_mm": sol.x[:3].tolist(), "Theta": T.tolist(),
                    "sdd_mm": float(sol.x[6]), "principal_point_mm": sol.x[7:9].tolist(),
                    "std": {"source_in_phantom_mm": sd[:3].tolist(), "orientation_rad": sd[3:6].tolist(),
                            "sdd_mm": float(sd[6]), "principal_point_mm": sd[7:9].tolist()},
                    "rms_mm": float(np.sqrt((sol.fun**2).reshape(-1, 2).sum(1).mean()))})
    return PerViewResult(poses=tuple(out))
