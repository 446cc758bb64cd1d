"""Objects without markers: ellipsoids and their exact line integrals through any scanner geometry.

For object scans (calibration from an ordinary object's projections) the test data are
projections of a sum of ellipsoids, each a solid of constant attenuation. The line integral of a
ray through an ellipsoid is its chord length times the attenuation, computed exactly (a
quadratic per ray and ellipsoid), on the real, tilted detector of a :class:`ScannerGeometry`:
no voxels, no interpolation, nothing the calibration's own reconstruct-and-reproject model
shares.

Examples
--------
>>> import numpy as np
>>> from conecal.imaging.objects import Ellipsoid, line_integrals
>>> ball = Ellipsoid(center_mm=(0, 0, 0), semi_axes_mm=(10, 10, 10), mu_per_mm=0.02)
>>> p = line_integrals([ball], np.array([[100.0, 0, 0]]), np.array([[-1.0, 0, 0]]))
>>> round(float(p[0]), 6)  # 20 mm of chord at 0.02 /mm
0.4
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numba
import numpy as np

from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry

__all__ = ["Ellipsoid", "line_integrals", "project_object", "random_object", "shepp_logan_3d", "simulate_object_scan"]


@dataclass(frozen=True)
class Ellipsoid:
    """A solid ellipsoid of constant attenuation, in the object frame (the scanner frame at stage angle 0).

    Parameters
    ----------
    center_mm : (3,)
    semi_axes_mm : (3,)
    mu_per_mm : float
        Attenuation added inside (negative for a cavity in another ellipsoid).
    rotation : (3, 3), optional
        Columns are the ellipsoid's axes in the object frame (default: the frame's own).
    """

    center_mm: tuple
    semi_axes_mm: tuple
    mu_per_mm: float
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def to_dict(self) -> dict:
        return {"center_mm": [float(x) for x in self.center_mm], "semi_axes_mm": [float(x) for x in self.semi_axes_mm],
                "mu_per_mm": float(self.mu_per_mm), "rotation": np.asarray(self.rotation, float).tolist()}


def line_integrals(ellipsoids, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Exact line integrals of rays through a sum of ellipsoids.

    Parameters
    ----------
    ellipsoids : sequence of Ellipsoid
    origins, directions : ndarray (n, 3)
        Ray origins (outside every ellipsoid, e.g. the source) and unit directions.

    Returns
    -------
    ndarray (n,): the sum over ellipsoids of chord length times attenuation.
    """
    o = np.asarray(origins, float)
    d = np.asarray(directions, float)
    total = np.zeros(len(o))
    for e in ellipsoids:
        M = np.asarray(e.rotation, float).T / np.asarray(e.semi_axes_mm, float)[:, None]  # to the unit sphere
        q0 = (o - np.asarray(e.center_mm, float)) @ M.T
        q1 = d @ M.T
        a = np.einsum("ij,ij->i", q1, q1)
        b = np.einsum("ij,ij->i", q0, q1)
        c = np.einsum("ij,ij->i", q0, q0) - 1.0
        disc = b * b - a * c
        hit = disc > 0
        total[hit] += e.mu_per_mm * 2.0 * np.sqrt(disc[hit]) / a[hit]
    return total


@numba.njit(parallel=True, fastmath=False, cache=True)
def _transmission(S, P0, ec, er, n_rows, n_cols, n_sub, M, c, mu, out):
    nk = mu.size
    q0 = np.empty((nk, 3))  # the source in each ellipsoid's unit-sphere frame
    for k in range(nk):
        for i in range(3):
            q0[k, i] = M[k, i, 0] * (S[0] - c[k, 0]) + M[k, i, 1] * (S[1] - c[k, 1]) + M[k, i, 2] * (S[2] - c[k, 2])
    for r in numba.prange(n_rows):
        for col in range(n_cols):
            acc = 0.0
            for i_r in range(n_sub):
                dr = (i_r + 0.5) / n_sub - 0.5
                for i_c in range(n_sub):
                    dc = (i_c + 0.5) / n_sub - 0.5
                    x0 = P0[0] + (col + dc) * ec[0] + (r + dr) * er[0] - S[0]
                    x1 = P0[1] + (col + dc) * ec[1] + (r + dr) * er[1] - S[1]
                    x2 = P0[2] + (col + dc) * ec[2] + (r + dr) * er[2] - S[2]
                    nrm = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
                    x0 /= nrm
                    x1 /= nrm
                    x2 /= nrm
                    p = 0.0
                    for k in range(nk):
                        e0 = M[k, 0, 0] * x0 + M[k, 0, 1] * x1 + M[k, 0, 2] * x2
                        e1 = M[k, 1, 0] * x0 + M[k, 1, 1] * x1 + M[k, 1, 2] * x2
                        e2 = M[k, 2, 0] * x0 + M[k, 2, 1] * x1 + M[k, 2, 2] * x2
                        a = e0 * e0 + e1 * e1 + e2 * e2
                        b = q0[k, 0] * e0 + q0[k, 1] * e1 + q0[k, 2] * e2
                        cc = q0[k, 0] * q0[k, 0] + q0[k, 1] * q0[k, 1] + q0[k, 2] * q0[k, 2] - 1.0
                        disc = b * b - a * cc
                        if disc > 0:
                            p += mu[k] * 2.0 * math.sqrt(disc) / a
                    acc += math.exp(-p)
            out[r, col] = acc / (n_sub * n_sub)


def project_object(ellipsoids, geometry: ScannerGeometry, det: DetectorGrid, angle_deg: float,
                   supersample: int = 2) -> np.ndarray:
    """Transmission of one view, exp(-line integral) averaged over ``supersample``^2 rays per pixel.

    The rays go from the source to points spread evenly over each pixel of the (tilted,
    shifted) detector of ``geometry`` at stage angle ``angle_deg``; each ray's line integral is
    the exact sum of chord lengths (as :func:`line_integrals`).
    """
    pose = geometry.pose(math.radians(angle_deg))
    M = np.stack([np.asarray(e.rotation, float).T / np.asarray(e.semi_axes_mm, float)[:, None] for e in ellipsoids])
    c = np.array([e.center_mm for e in ellipsoids], float)
    mu = np.array([e.mu_per_mm for e in ellipsoids], float)
    out = np.empty(det.shape)
    _transmission(np.asarray(pose.source_mm, float), det.pixel_position(pose, 0.0, 0.0), det.column_step(pose),
                  det.row_step(pose), det.shape[0], det.shape[1], int(supersample), M, c, mu, out)
    return out


def _rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def random_object(radius_mm: float, half_height_mm: float, *, n_inner: int = 12, mu_per_mm: float = 0.02,
                  center_xy_mm=(0.0, 0.0), seed=None) -> list[Ellipsoid]:
    """An object of ellipsoids: an outer body of radius ``radius_mm`` and inner features of any size.

    The body is an upright ellipsoid (semi-axes radius, radius * 0.85, ``half_height_mm``); the inner
    ellipsoids, denser or hollow, have random centres, sizes from a tenth to a third of the
    radius and random orientations, all inside the body.
    """
    rng = np.random.default_rng(seed)
    cx, cy = center_xy_mm
    body = [Ellipsoid((cx, cy, 0.0), (radius_mm, 0.85 * radius_mm, half_height_mm), mu_per_mm)]
    out = []
    while len(out) < n_inner:
        size = rng.uniform(0.1, 0.33, 3) * radius_mm
        r = rng.uniform(0, 0.85 * radius_mm - size.max())
        phi = rng.uniform(0, 2 * math.pi)
        z = rng.uniform(-1, 1) * max(half_height_mm - size.max(), 0.0) * 0.9
        c = (cx + r * math.cos(phi), cy + 0.85 * r * math.sin(phi), z)
        mu = mu_per_mm * rng.choice([-0.5, 0.5, 1.0, 2.0])
        out.append(Ellipsoid(c, tuple(size), mu, _rotation(rng)))
    return body + out


#: A 3D Shepp-Logan head after Kak and Slaney's table (the third axis along the rotation axis): centre, semi-axes,
#: rotation about z (deg), density, all relative to a scale of 1.
_SHEPP_LOGAN = (
    ((0, 0, 0), (0.69, 0.92, 0.9), 0, 2.0),
    ((0, 0, 0), (0.6624, 0.874, 0.88), 0, -0.98),
    ((-0.22, 0, -0.25), (0.41, 0.16, 0.21), 108, -0.02),
    ((0.22, 0, -0.25), (0.31, 0.11, 0.22), 72, -0.02),
    ((0, 0.1, -0.25), (0.046, 0.046, 0.046), 0, 0.02),
    ((0, 0.1, -0.25), (0.046, 0.046, 0.046), 0, 0.02),
    ((-0.08, -0.65, -0.25), (0.046, 0.023, 0.02), 0, 0.01),
    ((0.06, -0.065, -0.25), (0.046, 0.023, 0.02), 90, 0.01),
    ((0.06, -0.105, 0.625), (0.56, 0.04, 0.1), 90, 0.02),
    ((0, 0.1, 0.625), (0.056, 0.056, 0.1), 0, -0.02),
)


def shepp_logan_3d(scale_mm: float, mu_per_mm: float = 0.01) -> list[Ellipsoid]:
    """The 3D Shepp-Logan phantom scaled to ``scale_mm`` (its body's semi-axes 0.69, 0.92, 0.9 of it),
    upright along the rotation axis, the densities times ``mu_per_mm``."""
    out = []
    for c, ax, rot_deg, rho in _SHEPP_LOGAN:
        t = math.radians(rot_deg)
        R = np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])
        out.append(Ellipsoid(tuple(scale_mm * np.asarray(c, float)), tuple(scale_mm * np.asarray(ax, float)),
                             rho * mu_per_mm, R))
    return out


def _render_view(job):
    ellipsoids, geometry, det, angle, supersample, blur_px, I0, seed = job
    from scipy import ndimage

    t = project_object(ellipsoids, geometry, det, angle, supersample)
    if blur_px > 0:
        t = ndimage.gaussian_filter(t, blur_px, mode="nearest")
    rng = np.random.default_rng(seed)
    return rng.poisson(I0 * t).astype(float) if I0 > 0 else t * 65000.0


def simulate_object_scan(out_dir, geometry: ScannerGeometry, det: DetectorGrid, ellipsoids, angles_deg, *,
                         nominal: ScannerGeometry | None = None, I0: float = 1e4, blur_px: float = 0.5,
                         supersample: int = 2, seed=None, progress: bool = False, workers: int = 1) -> dict:
    """Write a simulated scan of an object without markers (a ``conecal/scan@1`` folder, phantom ``none``).

    Each view is the exact transmission of the ellipsoids (:func:`project_object`), blurred by a
    Gaussian of ``blur_px`` and drawn with Poisson noise at ``I0`` photons per open pixel; the flat
    is the mean of 16 open frames. ``nominal`` (the geometry a user would start from) goes into
    the manifest's ``nominal``; the true ``geometry`` is returned, never written into the scan.
    The folder is written beside its final name and renamed into place when complete.
    """
    from pathlib import Path

    from tqdm import tqdm

    from conecal.io.formats import geometry_to_dict
    from conecal.io.jsonfile import write_json_atomic
    from conecal.io.safe import staged_folder
    from conecal.io.images import write_tiff
    from conecal.io.scan import SCAN_FORMAT
    from conecal.parallel import map_ordered

    out = Path(out_dir)
    angles = [float(a) for a in np.atleast_1d(np.asarray(angles_deg, float))]
    rng = np.random.default_rng(seed)
    seeds = rng.integers(1 << 62, size=len(angles) + 1)
    with staged_folder(out) as tmp:
        jobs = [(list(ellipsoids), geometry, det, a, supersample, blur_px, I0, int(s)) for a, s in zip(angles, seeds)]
        images = []
        it = map_ordered(_render_view, jobs, workers=workers)
        for k, img in enumerate(tqdm(it, total=len(jobs), desc="simulate", disable=not progress, unit="view")):
            images.append({"file": write_tiff(tmp / f"proj_{k:04d}.tif", img), "angle_deg": angles[k]})
        f = np.random.default_rng(int(seeds[-1])).poisson(16 * I0, size=det.shape).astype(float) / 16
        manifest = {"format": SCAN_FORMAT, "detector": det.to_spec(), "phantom": {"kind": "none"},
                    "acquisition": {"I0": I0, "blur_px": blur_px, "supersample": supersample, "simulated": True},
                    "flat": write_tiff(tmp / "flat.tif", f), "dark": None, "images": images}
        if nominal is not None:
            manifest["nominal"] = geometry_to_dict(nominal)
        write_json_atomic(tmp / "scan.json", manifest)
    return {"manifest": str(out / "scan.json"), "geometry": geometry,
            "object": [e.to_dict() for e in ellipsoids]}
