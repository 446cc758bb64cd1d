r"""Object scans: the consistency cost of one resolution level, and the search's parameters.

:func:`residual` is ``m * (y - A x)`` for a trial geometry, ``x`` the reconstruction
(:func:`reconstruct`: FDK and ``corrections`` iterative-FDK steps on the detector as the geometry
places it; :mod:`conecal.imaging.circular`). :class:`Level` holds what does not change with the
pose (the images block-averaged, the volume, the mask of rays every view sees). The search moves
beta, gamma and the point where the central ray meets the detector (``uc_mm``, ``vc_mm``) instead
of ``Pu`` and ``Pv``: :func:`search_start`, :func:`omega_of_search` and :func:`geometry_of_search`
translate. :mod:`conecal.calibration.object_scan` runs Gauss-Newton on it.

Examples
--------
>>> import math
>>> from conecal.calibration.object_scan_cost import omega_of_search, search_start
>>> om = dict(beta_rad=0.0, gamma_rad=0.0, Fx_mm=300.0, Fy_mm=0.0, D_mm=600.0, Pu_mm=1.5, Pv_mm=-2.0)
>>> [round(float(v), 6) for v in search_start(om, ("uc_mm", "vc_mm"))]  # the central ray's point: (Pu, Pv) here
[1.5, -2.0]
>>> # tilted by 1 deg about that point, the principal point moves by D tan(1 deg)
>>> round(float(omega_of_search(om, ("beta_rad", "vc_mm"), [math.radians(1.0), -2.0])["Pv_mm"]), 3)
8.473
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from conecal.errors import InconsistentDataError
from conecal.imaging.circular import Rig, Volume, fan_weights, fdk, forward_project
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import R_scanner2det, ScannerGeometry
from conecal.model.parameters import OMEGA_NAMES

__all__ = ["Level", "build_level", "canonical_of_pixels", "central_ray_offset", "downsample", "footprint", "frame",
           "freeze_correction", "geometry_of_search", "omega_of_search", "pixel_weights", "reconstruct", "residual", "search_start"]


def downsample(images: np.ndarray, det: DetectorGrid, f: int) -> tuple[np.ndarray, DetectorGrid]:
    """Block means of ``f`` x ``f`` pixels and the detector grid of the result (same physical frame)."""
    if f == 1:
        return np.asarray(images, np.float32), det
    nv, nr, nc = images.shape
    r, c = nr // f, nc // f
    small = images[:, :r * f, :c * f].reshape(nv, r, f, c, f).mean(axis=(2, 4), dtype=np.float32)
    rr, rc = det.reference_px
    g = DetectorGrid(shape=(r, c), pixel_pitch_mm=(det.pitch_row * f, det.pitch_col * f),
                     reference_px=((rr + 0.5) / f - 0.5, (rc + 0.5) / f - 0.5))
    return small, g


def frame(g: ScannerGeometry):
    """(F, e_s, e_perp, sod): the source, the unit vector from the axis to the source, the canonical u axis."""
    F = g.source
    sod = float(np.hypot(F[0], F[1]))
    e_s = np.array([F[0], F[1], 0.0]) / sod
    e_p = np.array([-e_s[1], e_s[0], 0.0])
    return F, e_s, e_p, sod


def canonical_of_pixels(g: ScannerGeometry, det: DetectorGrid, rows, cols):
    """Canonical (u, v) of real detector pixel positions (stage angle 0)."""
    F, e_s, e_p, _ = frame(g)
    X = det.pixel_position(g.pose(0.0), rows, cols) - F
    L = -(X @ e_s)
    return g.D_mm * (X @ e_p) / L, g.D_mm * X[..., 2] / L


def footprint(g: ScannerGeometry, det: DetectorGrid, margin_px: float = 2.0):
    """Canonical (u, v) of every pixel, and the ranges of u and v every row and column measures."""
    r, c = np.mgrid[0:det.shape[0], 0:det.shape[1]].astype(float)
    u, v = canonical_of_pixels(g, det, r, c)
    u_lo = u[:, 0].max() + margin_px * det.pitch_col  # u grows with the column (gamma well below 90 deg)
    u_hi = u[:, -1].min() - margin_px * det.pitch_col
    v_hi = v[0, :].min() - margin_px * det.pitch_row
    v_lo = v[-1, :].max() + margin_px * det.pitch_row
    if not (u_lo < 0 < u_hi):
        raise InconsistentDataError("the rotation axis does not project onto the detector with the start geometry; "
                                    "an object scan needs the axis in the field of view (check the start's Pu)")
    if not v_lo < v_hi:
        raise InconsistentDataError("the detector is too small for an object scan")
    return u, v, (u_lo, u_hi), (v_lo, v_hi)


@dataclass
class Level:
    """Everything of one resolution level that does not change with the pose."""

    images: np.ndarray
    det: DetectorGrid
    volume: Volume
    u_range: tuple
    mask: np.ndarray
    theta: np.ndarray
    residual_views: np.ndarray
    downsample: int
    corrections: int = 1
    filter_along: str = "canonical"
    tick: object = None
    evaluations: int = 0
    #: The iterative-FDK steps' sum (a volume) taken at one geometry and reused at nearby ones
    #: (:func:`freeze_correction`); None: every reconstruction takes its own steps.
    frozen: np.ndarray | None = None


def build_level(images, det, g, angles_rad, f, max_residual_views, z_oversample: int = 2) -> Level:
    small, d = downsample(images, det, f)
    u, v, (u_lo, u_hi), (v_lo, v_hi) = footprint(g, d)
    sod = frame(g)[3]
    D = g.D_mm
    s = d.pitch_col * sod / D  # a pixel at the axis
    radius = sod * math.sin(math.atan(max(-u_lo, u_hi) / D))
    sz = s / z_oversample
    nz = int(round((v_hi - v_lo) * sod / D / sz)) + 1
    z0 = 0.5 * (v_hi + v_lo) * sod / D
    n_xy = 2 * int(math.ceil(radius / s)) + 1
    vol = Volume(shape=(nz, n_xy, n_xy), voxel_mm=s, radius_mm=radius, z0_mm=z0, voxel_z_mm=sz)
    # (voxels half a pixel high: horizontal rays would otherwise see a blur that depends on where
    # the central plane falls between two slices, enough to mislead the vertical position)
    # rays that cross only voxels every view sees: |v| shrinks by (sod - R) / (sod + R)
    shrink = (sod - radius) / (sod + radius)
    mask = ((v <= v_hi * shrink) & (v >= v_lo * shrink) & (u >= u_lo) & (u <= u_hi)).astype(np.float32)
    if mask.sum() < 100:
        raise InconsistentDataError("too few detector rows see the whole object in every view; an object scan "
                                    "needs a cone angle the object leaves rows for (or a taller detector)")
    theta = np.asarray(angles_rad, float)
    step = max(1, int(math.ceil(theta.size / max_residual_views)))
    return Level(small, d, vol, (u_lo, u_hi), mask, theta, np.arange(0, theta.size, step), f)


def pixel_weights(lv: Level, g: ScannerGeometry) -> np.ndarray:
    """FDK's cosine weight times the redundancy weight of every pixel, for geometry ``g``."""
    r, c = np.mgrid[0:lv.det.shape[0], 0:lv.det.shape[1]].astype(float)
    u, v = canonical_of_pixels(g, lv.det, r, c)
    D = g.D_mm
    return (D / np.sqrt(D * D + u * u + v * v) * fan_weights(u, lv.u_range, lv.det.pitch_col)).astype(np.float32)


def central_ray_offset(om: dict) -> np.ndarray:
    """(u, v) of the central ray's point on the detector minus the principal point (Pu, Pv)."""
    e_s = np.array([om["Fx_mm"], om["Fy_mm"], 0.0]) / math.hypot(om["Fx_mm"], om["Fy_mm"])
    d = R_scanner2det(om["beta_rad"], om["gamma_rad"]) @ (-e_s)  # towards the axis, detector components
    return om["D_mm"] * d[1:] / (-d[0])  # eqs. (5)-(6) for a point on the ray


def search_start(start_omega: dict, names) -> np.ndarray:
    """The search vector of the start: beta, gamma and the central ray's point (uc, vc) for Pu, Pv."""
    off = central_ray_offset(start_omega)
    val = {"uc_mm": start_omega["Pu_mm"] + off[0], "vc_mm": start_omega["Pv_mm"] + off[1],
           "beta_rad": start_omega["beta_rad"], "gamma_rad": start_omega["gamma_rad"]}
    return np.array([val[n] for n in names], float)


def omega_of_search(start_omega: dict, names, x) -> dict:
    """Omega of a search vector (Omega names, or ``uc_mm``/``vc_mm`` for the central ray's point)."""
    om = dict(start_omega)
    q = dict(zip(names, (float(v) for v in x)))
    om.update({n: q[n] for n in OMEGA_NAMES if n in q})  # Omega's own names as they are
    off = central_ray_offset(om)
    if "uc_mm" in q:
        om["Pu_mm"] = q["uc_mm"] - off[0]
    if "vc_mm" in q:
        om["Pv_mm"] = q["vc_mm"] - off[1]
    elif "vc_hold_mm" in om:  # Pv held by default: the central plane's row stays where the start has it
        om["Pv_mm"] = om["vc_hold_mm"] - off[1]
    om.pop("vc_hold_mm", None)
    return om


def geometry_of_search(start_omega: dict, names, x) -> ScannerGeometry:
    return ScannerGeometry.from_omega(**omega_of_search(start_omega, names, x))


def reconstruct(lv: Level, g: ScannerGeometry, rig: Rig) -> np.ndarray:
    """FDK of the level's images with geometry ``g``, then ``lv.corrections`` steps x += F W (y - A x).

    FDK alone is exact only in the central plane; its cone-beam error depends on the geometry
    tried and moves the cost's optimum (on an offset detector gamma by 0.3 deg). Each step
    reprojects every view and reconstructs the difference (iterative FDK); one removes most of it.
    With ``lv.frozen`` set (:func:`freeze_correction`) the steps' sum is that volume instead: FDK
    and one addition.
    """
    w = pixel_weights(lv, g)
    x = fdk(lv.images, rig, lv.theta, lv.volume, w, lv.filter_along)
    if lv.frozen is not None:
        return x + lv.frozen
    return _corrected(lv, rig, w, x)


def _corrected(lv: Level, rig: Rig, w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``x`` after ``lv.corrections`` iterative-FDK steps x += F W (y - A x), in place."""
    for _ in range(lv.corrections):
        x += fdk(lv.images - forward_project(x, lv.volume, rig, lv.det.shape, lv.theta),
                 rig, lv.theta, lv.volume, w, lv.filter_along)
    return x


def freeze_correction(lv: Level, g: ScannerGeometry) -> np.ndarray:
    """The residual at ``g`` with every iterative-FDK step taken, and the steps' sum kept in ``lv.frozen``.

    The steps remove FDK's cone-beam error, a smooth volume that changes little over a difference
    stencil: the reconstructions near ``g`` then reuse it (one FDK each instead of ``1 +
    corrections`` FDKs and ``corrections`` reprojections of every view). At ``g`` itself the residual
    is exact; the cost's minimum is that of the full reconstruction where the frozen sum is taken at
    the minimum (:mod:`conecal.calibration.object_scan` takes it afresh at every Newton step).
    """
    lv.frozen = None
    rig = Rig.of(g, lv.det)
    w = pixel_weights(lv, g)
    x0 = fdk(lv.images, rig, lv.theta, lv.volume, w, lv.filter_along)
    x = _corrected(lv, rig, w, x0.copy())
    r = _reproject(lv, x, rig)
    lv.frozen = x - x0
    return r


def _reproject(lv: Level, x: np.ndarray, rig: Rig) -> np.ndarray:
    k = lv.residual_views
    yh = forward_project(x, lv.volume, rig, lv.det.shape, lv.theta[k])
    lv.evaluations += 1
    if lv.tick is not None:
        lv.tick()
    return (lv.images[k] - yh) * lv.mask


def residual(lv: Level, g: ScannerGeometry) -> np.ndarray:
    """m * (y - A x) on the residual views, x the reconstruction: the inconsistency for geometry ``g``."""
    rig = Rig.of(g, lv.det)
    return _reproject(lv, reconstruct(lv, g, rig), rig)
