"""The Cramer-Rao bound of the refinement's model for a planned setup and marker noise."""

from __future__ import annotations

import math

import numpy as np

from conecal.calibration.refine.model import JointModel, correlation_analysis, covariances
from conecal.measurements import Measurements, View
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import held_std, output_names, reported_name, std_dict
from conecal.model.phantoms import PointPhantom
from conecal.numerics import numeric_jacobian

__all__ = ["crlb"]


def crlb(geometry: ScannerGeometry, phantom, *, angles_deg, noise_mm: float, center_mm=None, R_phantom2scanner=None,
         point_mm=None, shifts_mm=None, shift_direction=None, fixed=(), bundle: bool = False) -> dict:
    """Cramer-Rao bound of every reported parameter for a planned setup and marker noise.

    Gaussian noise of standard deviation ``noise_mm`` on u and v of every marker. Returns
    ``{"std": {key: ...}, "covariance": ..., "covariance_order": [...], "correlation": ...}``;
    ``correlation`` is :func:`conecal.calibration.refine.model.correlation_analysis` of the free
    fit parameters (its ``pairs`` name those nearly inseparable, |corr| > 0.999). Held parameters
    (``fixed``, and beta for the point phantom, section 5) have no bound: their ``std`` entries are
    None and ``fixed_parameters`` names them.

    For a phantom of unknown coordinates (:class:`conecal.model.phantoms.UnknownPointSet`)
    give the points as ``point_mm`` (label -> point in the object frame at stage angle 0): the
    bound is that of fitting the scanner and the points together, the scale held by the
    phantom's scale.

    Examples
    --------
    The section 7 octahedron over 36 views with 0.01 mm of marker noise:

    >>> import numpy as np
    >>> from conecal.model.phantoms import Octahedron
    >>> from conecal.model.section7 import section7_geometry, section7_octahedron_pose
    >>> c, A = section7_octahedron_pose()
    >>> b = crlb(section7_geometry(), Octahedron(40.0), angles_deg=np.arange(0, 360, 10.0), noise_mm=0.01,
    ...          center_mm=c, R_phantom2scanner=A)
    >>> print(f"D: {b['std']['sdd_mm']:.4f} mm")
    D: 0.0113 mm
    """

    ang = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    shifts = np.zeros_like(ang) if shifts_mm is None else np.broadcast_to(np.asarray(shifts_mm, float), ang.shape)
    if not phantom.coordinates_known:
        pts = {k: np.asarray(p, dtype=float) for k, p in dict(point_mm).items()}
        init = {"geometry": geometry, "points_mm": pts, "shift_direction": shift_direction}
    elif isinstance(phantom, PointPhantom):
        pts = {"p": np.asarray(point_mm, dtype=float)}
        init = {"geometry": geometry, "point_mm": pts["p"]}
        if "beta_rad" not in fixed:
            fixed = tuple(fixed) + ("beta_rad",)
    else:
        pts = phantom.points_mm(center_mm, R_phantom2scanner)
        init = {"geometry": geometry, "center_mm": np.asarray(center_mm, float), "R_phantom2scanner": R_phantom2scanner,
                "shift_direction": shift_direction}
    P = np.array([pts[k] for k in pts])
    views = []
    for a, s in zip(ang, shifts):
        uv = geometry.project(P, math.radians(a), s, shift_direction if s != 0 else None)
        views.append(View(angle_deg=float(a), shift_mm=float(s), markers={k: uv[i] for i, k in enumerate(pts)}))
    meas = Measurements(phantom=phantom, views=views)
    model = JointModel(meas, init, tuple(fixed), bundle)
    x = model.x_all0[model.idx_free]
    J = numeric_jacobian(lambda z: model.residuals(z), x)
    cov_x, cov_out, _ = covariances(model, x, J, noise_mm)
    e = shift_direction is not None and np.any(shifts != 0)
    std = held_std(std_dict(np.sqrt(np.clip(np.diag(cov_out), 0, None)), bool(e)),
                   [f for f in model.fixed if f not in model.gauge_fixed])
    return {"std": std, "covariance": cov_out, "fixed_parameters": [reported_name(f) for f in model.fixed],
            "covariance_order": output_names(bool(e)),
            "correlation": correlation_analysis(cov_x, [reported_name(n) for n in model.free])}
