r"""Section 5 of the paper: detector parallel to the rotation axis (beta = 0), one point.

A point at radius Delta about the axis and height z0 is seen at several stage angles. Its
positions relative to the circle's centre (0, 0, z0) are Delta (cos alpha, sin alpha, 0) in a
frame Otsh with t along the point at stage angle 0 and h = z, so (11) becomes (46):

.. math::

    u(\alpha) = \frac{a_1\cos\alpha + a_2\sin\alpha + a_3}{1 + c_1\cos\alpha + c_2\sin\alpha},\quad
    v(\alpha) = \frac{b_1\cos\alpha + b_2\sin\alpha + b_3}{1 + c_1\cos\alpha + c_2\sin\alpha},

with (a_1, a_2, c_1, c_2, b_1, b_2) = Delta (a_t, a_s, c_t, c_s, b_t, b_s), a_3 = u0, b_3 = v0.

* four views at pi/2 steps: the square of eq. (38), solved like the octahedron (35)-(37);
* five or more views at any known angles: the linear least-squares fit of (46).

Then c_h = 0, (41) gives a_h, b_h, and (42)-(45) give gamma, D, P, F and z0; the sign of z0
in (44) is corrected to z0 = +V0 / sqrt(a_h^2 + b_h^2) (this is (27) with beta = 0).

The method assumes beta = 0 exactly. A single circle cannot show whether that holds (the data
have exactly as many degrees of freedom as the unknowns); beta = 0.1 deg biases Pv by about
-0.26 mm on the section 7 setup.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from conecal.errors import DegenerateConfigurationError, InconsistentDataError
from conecal.model.geometry import ScannerGeometry
from conecal.calibration.coefficients import Coefficients, octahedron_coefficients

__all__ = ["BetaZeroSolution", "quarter_turn_coefficients", "rational_fit_coefficients", "beta_zero_geometry",
           "BETA_ZERO_REASON"]

#: Why section 5 holds beta at 0: the reason every result of one point gives for it.
BETA_ZERO_REASON = ("the method's assumption: section 5 takes the detector parallel to the rotation axis, since one "
                    "point's circle cannot measure its tilt; use an octahedron or two balls at different heights to "
                    "measure beta")


@dataclass(frozen=True)
class BetaZeroSolution:
    geometry: ScannerGeometry
    point_mm: np.ndarray  # the point at stage angle 0 in Oxyz
    center_mm: np.ndarray  # the circle's centre (0, 0, z0)
    coefficients: Coefficients
    diagnostics: dict = field(default_factory=dict)


def _check_motion(uv: np.ndarray) -> None:
    span = np.ptp(uv, axis=0)
    if np.max(span) < 1e-6:
        raise DegenerateConfigurationError(
            "the point's projection does not move between views: it lies on the rotation axis; "
            "place it at a radius of several mm from the axis"
        )
    centred = uv - uv.mean(0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[-1] < 1e-6 * sv[0]:
        raise DegenerateConfigurationError(
            "the point's projections lie on one straight line: the point is in the central plane (z0 = 0), where "
            "section 5 cannot work; raise or lower it by at least a few mm"
        )


def quarter_turn_coefficients(angles_rad, uv, radius_mm: float) -> tuple[Coefficients, float]:
    """Coefficients from four views at pi/2 steps (eqs. 38, 35-37).

    Returns the coefficients (t along the point at the first view's angle) and that angle.
    """
    angles = np.asarray(angles_rad, dtype=float)
    uv = np.asarray(uv, dtype=float)
    if angles.size != 4:
        raise DegenerateConfigurationError("the quarter-turn method needs exactly four views")
    k = np.round((angles - angles[0]) / (math.pi / 2)).astype(int) % 4
    if sorted(k.tolist()) != [0, 1, 2, 3] or not np.allclose(
        np.angle(np.exp(1j * (angles - angles[0] - k * math.pi / 2))), 0, atol=1e-6
    ):
        raise DegenerateConfigurationError(
            "the four views are not at pi/2 steps; use angles like 0, 90, 180, 270 deg, or five or more views "
            "for the general fit of eq. (46)"
        )
    _check_motion(uv)
    label = {0: "+t", 1: "+s", 2: "-t", 3: "-s"}  # eq. (38): p_k at alpha0 + k pi/2
    pts = {label[int(kk)]: uv[i] for i, kk in enumerate(k)}
    coef = octahedron_coefficients(pts, radius_mm, axes=("t", "s"))
    return coef, float(angles[0])


def rational_fit_coefficients(angles_rad, uv, radius_mm: float) -> tuple[Coefficients, float]:
    """Least-squares fit of eq. (46) to five or more views at known stage angles.

    The linearised form u (1 + c1 cos + c2 sin) = a1 cos + a2 sin + a3 (and likewise v) is solved
    for the eight coefficients; t is along the point at stage angle 0.
    """
    al = np.asarray(angles_rad, dtype=float)
    uv = np.asarray(uv, dtype=float)
    if al.size < 5:
        raise DegenerateConfigurationError(f"{al.size} views: the fit of eq. (46) needs five or more views (or four at pi/2 steps)")
    _check_motion(uv)
    ca, sa, o, z = np.cos(al), np.sin(al), np.ones_like(al), np.zeros_like(al)
    u, v = uv[:, 0], uv[:, 1]
    Mu = np.stack([ca, sa, o, z, z, z, -u * ca, -u * sa], 1)
    Mv = np.stack([z, z, z, ca, sa, o, -v * ca, -v * sa], 1)
    M = np.vstack([Mu, Mv])
    scale = np.abs(M).max(0)
    scale[scale == 0] = 1
    sv = np.linalg.svd(M / scale, compute_uv=False)
    if sv[-1] < 1e-10 * sv[0]:
        raise DegenerateConfigurationError(
            "the stage angles do not determine eq. (46) (too few distinct angles); spread the views over the circle"
        )
    x, *_ = np.linalg.lstsq(M / scale, np.concatenate([u, v]), rcond=None)
    x = x / scale
    a1, a2, a3, b1, b2, b3, c1, c2 = x
    r = radius_mm
    coef = Coefficients(a=np.array([a1 / r, a2 / r, 0.0]), b=np.array([b1 / r, b2 / r, 0.0]),
                        c=np.array([c1 / r, c2 / r, 0.0]), u0=float(a3), v0=float(b3))
    pred = coef.predict(np.stack([r * ca, r * sa, z], 1))
    res = uv - pred
    fit_rms = float(np.sqrt((res**2).sum(1).mean()))
    diag = {"fit_rms_mm": fit_rms, "condition": float(sv[0] / sv[-1])}
    if al.size >= 10:  # with fewer views the two residuals scatter too much to compare
        # The projected circle is an ellipse whatever the angles; eq. (46) also needs the angles.
        # If a free ellipse fits far better than (46) with the declared angles, they are wrong.
        conic_rms = _ellipse_rms(uv)
        diag["ellipse_rms_mm"] = conic_rms
        if fit_rms > 1e-6 * max(1.0, float(np.abs(uv).max())) and fit_rms > 4 * math.sqrt(2) * conic_rms:
            raise InconsistentDataError(
                f"the declared stage angles do not fit the point's track: the projections lie on an ellipse to "
                f"{conic_rms:.2g} mm, but eq. (46) with the declared angles leaves {fit_rms:.2g} mm; check the angles "
                "(degrees, right-handed about +z) and their order"
            )
    return Coefficients(a=coef.a, b=coef.b, c=coef.c, u0=coef.u0, v0=coef.v0, diagnostics=diag), 0.0


def _ellipse_rms(uv: np.ndarray) -> float:
    """RMS Sampson distance (mm) of the points from their best-fitting conic."""
    c = uv.mean(0)
    s = max(float(np.abs(uv - c).max()), 1e-12)
    x, y = ((uv - c) / s).T
    M = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], 1)
    _, _, Vt = np.linalg.svd(M)
    A, B, C, Dq, E, _ = Vt[-1]
    alg = M @ Vt[-1]
    grad = np.hypot(2 * A * x + B * y + Dq, B * x + 2 * C * y + E)
    return float(np.sqrt(np.mean((alg / np.maximum(grad, 1e-15)) ** 2)) * s)


def beta_zero_geometry(coef: Coefficients, radius_mm: float, angle_ref_rad: float = 0.0) -> BetaZeroSolution:
    """Omega (with beta = 0), the point and the circle's centre from the coefficients (eqs. 40-45).

    ``angle_ref_rad`` is the stage angle at which the t axis points at the point.
    """
    at, as_, _ = coef.a
    bt, bs, _ = coef.b
    ct, cs, _ = coef.c
    nc = math.hypot(ct, cs)  # ||c||, c_h = 0
    if nc == 0:
        raise DegenerateConfigurationError("the projections show no perspective: the point is too close to the axis")
    a_h = (bs * ct - bt * cs) / nc  # eq. (41)
    b_h = (at * cs - as_ * ct) / nc  # eq. (41)
    if b_h <= 0:
        raise InconsistentDataError(
            "the point's projection turns the wrong way for the declared stage angles: the stage angle must be an "
            "active right-handed rotation about +z (counter-clockwise seen from above); negate the angles, or check "
            "that u points right seen from the source"
        )
    gamma = math.atan(a_h / b_h)  # eq. (42), principal branch
    tau0 = math.hypot(a_h, b_h)  # tau0 = sqrt(a_h^2 + b_h^2)
    D = tau0 / nc  # eq. (43)
    Pu = (at * ct + as_ * cs) / nc**2  # eq. (43)
    Pv = (bt * ct + bs * cs) / nc**2  # eq. (43)
    cg, sg = math.cos(gamma), math.sin(gamma)
    du, dv = coef.u0 - Pu, coef.v0 - Pv
    U0, V0 = cg * du - sg * dv, sg * du + cg * dv  # eq. (45)
    z0 = V0 / tau0  # eq. (44), sign corrected (NOTES: (27) with beta = 0)
    Fx, Fy = 1.0 / nc, -U0 / tau0  # eq. (44)
    g = ScannerGeometry.from_omega(beta_rad=0.0, gamma_rad=gamma, Fx_mm=Fx, Fy_mm=Fy, D_mm=D, Pu_mm=Pu, Pv_mm=Pv)
    # theta_xi = -c/||c|| = (cos a0, -sin a0, 0): the point's azimuth at the reference angle
    alpha0 = math.atan2(cs, -ct) - angle_ref_rad
    point = np.array([radius_mm * math.cos(alpha0), radius_mm * math.sin(alpha0), z0])
    return BetaZeroSolution(geometry=g, point_mm=point, center_mm=np.array([0.0, 0.0, z0]), coefficients=coef,
                            diagnostics=dict(coef.diagnostics))
