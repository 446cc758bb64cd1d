r"""A circular cone-beam scan on any flat detector: FDK and its forward projector.

The object-scan calibration (:mod:`conecal.calibration.object_scan`) compares an object's
projections with the reprojection of their own reconstruction, for the geometry being tried.
Both run here, on the detector as it is (shifted, tilted, rotated), in the object's frame: the
object turns by the stage angle about +z, so the source and the detector turn by minus that angle.
The data are never resampled: a geometry changes only where rays go, so no interpolation of the
images can favour one geometry over another.

* :func:`fdk`: Feldkamp-Davis-Kress (Kak and Slaney, eq. 3.186) with the ramp filter along the
  canonical rows (corrected to first order on a detector turned in its plane; RTK filters along
  the detector's rows), a cosine and redundancy weight per pixel
  (:func:`fan_weights` for offset detectors, Wang 2002), voxel-driven bilinear backprojection.
* :func:`forward_project`: one ray per pixel from the source through the pixel's centre,
  inside the reconstructed cylinder: Joseph's method (one bilinear sample per slice crossed, as
  RTK's) or trilinear samples along the ray.

The kernels are numba loops (both cores); the tests check them against exact line integrals of
ellipsoids and against RTK's FDK.

Examples
--------
>>> import numpy as np
>>> from conecal.imaging.circular import Volume
>>> Volume(shape=(8, 16, 16), voxel_mm=0.5, radius_mm=4.0).axes()[2][:2]
array([-3.75, -3.25])
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numba
import numpy as np

__all__ = ["Volume", "Rig", "fan_weights", "is_offset", "filter_line_slope", "ramp_filter", "fdk", "forward_project"]


@dataclass(frozen=True)
class Volume:
    """A voxel grid centred on the rotation axis, covering a cylinder.

    Parameters
    ----------
    shape : (nz, ny, nx)
    voxel_mm : float
    radius_mm : float
        Voxels farther from the axis are left at 0 and rays are traced inside this cylinder only.
    z0_mm : float
        Height of the centre of the grid above the central plane.
    voxel_z_mm : float, optional
        The voxels' height (default ``voxel_mm``).
    """

    shape: tuple
    voxel_mm: float
    radius_mm: float
    z0_mm: float = 0.0
    voxel_z_mm: float | None = None

    @property
    def dz_mm(self) -> float:
        return self.voxel_mm if self.voxel_z_mm is None else self.voxel_z_mm

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel centre coordinates (z, y, x) in mm."""
        nz, ny, nx = self.shape
        s = self.voxel_mm
        return ((np.arange(nz) - (nz - 1) / 2) * self.dz_mm + self.z0_mm, (np.arange(ny) - (ny - 1) / 2) * s,
                (np.arange(nx) - (nx - 1) / 2) * s)


def is_offset(measured_u_mm: tuple[float, float]) -> bool:
    """Whether a detector is offset (a half-fan scan): the side of the axis it sees less of is under half the other.

    >>> is_offset((-20.0, 100.0)), is_offset((-80.0, 100.0))
    (True, False)
    """
    lo, hi = measured_u_mm
    return bool(min(-lo, hi) < 0.5 * max(-lo, hi))


def fan_weights(u_mm: np.ndarray, measured_u_mm: tuple[float, float], pitch_mm: float) -> np.ndarray:
    """Redundancy weights of a 360 deg scan (they sum to 2 over each pair of conjugate rays).

    Every ray of a full turn is measured twice (at u and, from the opposite side, at -u) where
    both lie on the detector, and once where only one does (an offset detector, a half-fan
    scan). The weights go smoothly from 0 at the short side's edge to 2 beyond it (Wang 2002)
    and are 0 where nothing is measured.

    Parameters
    ----------
    u_mm : ndarray
        The canonical u of each pixel (0 where the axis projects).
    measured_u_mm : (u_lo, u_hi)
        The range of u every row measures (u_lo < 0 < u_hi).
    pitch_mm : float
        The pixel pitch (a centred detector gets a transition of at least 4 pixels at its edges).

    Returns
    -------
    ndarray of the shape of ``u_mm``.
    """
    u = np.asarray(u_mm, float)
    lo, hi = measured_u_mm
    a = min(-lo, hi)  # the half-width seen on both sides
    long_side = 1.0 if hi >= -lo else -1.0
    t = a if is_offset(measured_u_mm) else max(0.1 * a, 4 * pitch_mm)
    s = long_side * u
    w = np.ones_like(u)
    ramp = (np.abs(s) > a - t) & (np.abs(s) <= a)
    w[ramp] = 1.0 + np.sin(0.5 * math.pi * (np.abs(s[ramp]) - (a - t)) / t) * np.sign(s[ramp])
    w[s > a] = 2.0
    w[(s < -a) | (u < lo) | (u > hi)] = 0.0
    return w


@dataclass(frozen=True)
class Rig:
    """Source and flat detector of a circular scan at stage angle 0, in the scanner frame.

    The object turns by the stage angle about +z; in the object's frame source and detector
    turn by minus that angle. The detector may sit anywhere and be tilted any way.

    Parameters
    ----------
    source_mm : (3,)
    pixel0_mm : (3,)
        Centre of pixel (row 0, column 0).
    col_step_mm, row_step_mm : (3,)
        From a pixel to the next column, to the next row.
    """

    source_mm: np.ndarray
    pixel0_mm: np.ndarray
    col_step_mm: np.ndarray
    row_step_mm: np.ndarray

    @classmethod
    def of(cls, geometry, det) -> "Rig":
        """The rig of a :class:`~conecal.model.geometry.ScannerGeometry` and its detector grid."""
        pose = geometry.pose(0.0)
        return cls(source_mm=np.asarray(pose.source_mm, float), pixel0_mm=det.pixel_position(pose, 0.0, 0.0),
                   col_step_mm=det.column_step(pose), row_step_mm=det.row_step(pose))

    def pixel_matrix(self) -> np.ndarray:
        """3x4 matrix: homogeneous scanner-frame points -> (col, row, 1) times the depth along the normal."""
        B = np.stack([self.col_step_mm, self.row_step_mm, self.pixel0_mm - self.source_mm], 1)
        Binv = np.linalg.inv(B)  # X - F = B (col, row, 1) * t for points on the ray of pixel (row, col)
        return np.hstack([Binv, -(Binv @ self.source_mm)[:, None]])


def filter_line_slope(rig: Rig, shape) -> np.ndarray:
    """Rows per column along the lines FDK filters on, at every pixel of a detector at stage angle 0.

    FDK filters along the lines that planes through the source, parallel to the rotation plane,
    cut from the detector (the rows of the canonical detector, perpendicular to the axis). On a
    detector turned in its plane they cross its rows; the slope is ``tan(gamma)`` to first order.

    Returns
    -------
    ndarray (n_rows, n_cols)
    """
    F = np.asarray(rig.source_mm, float)
    e_p = np.array([-F[1], F[0], 0.0]) / math.hypot(F[0], F[1])  # horizontal, across the central ray
    r, c = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    X = rig.pixel0_mm + c[..., None] * rig.col_step_mm + r[..., None] * rig.row_step_mm
    m = np.cross(X - F, e_p)  # normal of the plane through the source, the pixel and e_p
    n = np.cross(rig.col_step_mm, rig.row_step_mm)
    d = np.cross(m, n)  # along the plane's trace on the detector
    B = np.stack([rig.col_step_mm, rig.row_step_mm], 1)
    ab = d @ np.linalg.pinv(B).T  # (columns, rows) per unit along the trace
    return ab[..., 1] / ab[..., 0]


def ramp_filter(images: np.ndarray, pitch_axis_mm: float, weights: np.ndarray | None = None,
                pad_taper_px: int = 32, margin_px: int = 0, row_slope: np.ndarray | None = None) -> np.ndarray:
    """FDK's ramp filter along the detector rows (Kak and Slaney, eq. 3.186), after pixel weights.

    Parameters
    ----------
    images : ndarray (n_views, n_rows, n_cols)
        Line integrals.
    pitch_axis_mm : float
        The column pitch scaled to the rotation axis (pitch times source-axis over source-detector).
    weights : ndarray (n_rows, n_cols), optional
        FDK's cosine weight times any redundancy weight (:func:`fan_weights`).
    pad_taper_px : int
        Each row is extended at both ends by its end value tapered to 0 over this many pixels, so
        that an object reaching past the detector's edge rings little.
    margin_px : int
        Columns of the filtered rows kept beyond each edge of the detector: the ramp filter
        spreads every row beyond its support, and on an offset detector the voxels that project
        past the short edge need those tails (without them a ring of too high values appears).

    row_slope : ndarray (n_rows, n_cols), optional
        Rows per column along the lines FDK must filter on (the lines the planes through the source
        parallel to the rotation plane cut from the detector; :func:`filter_line_slope`). The rows
        of a detector turned in its plane by gamma cross those lines at gamma: the filter along the
        rows is corrected to first order, ``q - s * (k * dY/drow)`` with ``k[m] = m h[m]`` (the ramp
        kernel times the offset, the Taylor term of the row offset ``m s``), without resampling.
        Without the correction the error is first order in gamma and the vertical gradient; on a
        full-fan scan the two sides of the axis cancel it, on an offset detector they do not.

    Returns
    -------
    ndarray of float32, shape (n_views, n_rows, n_cols + 2 * margin_px); column ``margin_px`` is
    the detector's first.
    """
    nv, nr, nc = images.shape
    tau = float(pitch_axis_mm)
    pad = max(pad_taper_px, margin_px)
    n = 1 << int(math.ceil(math.log2(2 * (nc + 2 * pad))))
    k = np.arange(n)
    k = np.where(k > n // 2, k - n, k)
    h = np.zeros(n)
    h[0] = 1 / (4 * tau * tau)
    odd = k % 2 == 1
    h[odd] = -1 / (np.pi * np.pi * tau * tau * k[odd] ** 2)
    H = np.real(np.fft.rfft(h)) * tau
    K = np.fft.rfft(k * h) * tau  # the first-order term of a row offset growing by s per column
    nt = pad_taper_px
    taper = 0.5 * (1 + np.cos(np.pi * np.arange(1, nt + 1) / (nt + 1)))
    keep = slice(pad - margin_px, pad + nc + margin_px)
    if row_slope is not None:
        slope = np.pad(np.asarray(row_slope, float), ((0, 0), (margin_px, margin_px)), mode="edge")
    out = np.empty((nv, nr, nc + 2 * margin_px), np.float32)

    def extended(g):
        ext = np.zeros((nr, n), np.float64)
        ext[:, pad:pad + nc] = g
        ext[:, pad - nt:pad] = g[:, :1] * taper[::-1]
        ext[:, pad + nc:pad + nc + nt] = g[:, -1:] * taper
        return np.fft.rfft(ext, axis=1)

    for i in range(nv):
        g = images[i] if weights is None else images[i] * weights
        q = np.fft.irfft(extended(g) * H, n, axis=1)[:, keep]
        if row_slope is not None:
            q -= slope * np.fft.irfft(extended(np.gradient(g, axis=0)) * K, n, axis=1)[:, keep]
        out[i] = q
    return out


@numba.njit(parallel=True, fastmath=True, cache=True)
def _backproject(q, cos_a, sin_a, P, e_s, sod, zs, ys, xs, radius, scale, c_shift, out):
    """Voxel-driven bilinear backprojection, a voxel column (all z) at a time: what does not change along z once."""
    nv, nr, nc = q.shape
    nz, ny, nx = out.shape
    for iy in numba.prange(ny):  # one row of columns per task; the accumulator is (x, z) so z runs contiguously
        y = ys[iy]
        acc = np.zeros((nx, nz), np.float32)
        for k in range(nv):
            ca, sa = cos_a[k], sin_a[k]
            for ix in range(nx):
                x = xs[ix]
                if x * x + y * y > radius * radius:
                    continue
                xr = ca * x - sa * y  # the voxel in the scanner frame at this view
                yr = sa * x + ca * y
                a0 = P[0, 0] * xr + P[0, 1] * yr + P[0, 3]
                a1 = P[1, 0] * xr + P[1, 1] * yr + P[1, 3]
                a2 = P[2, 0] * xr + P[2, 1] * yr + P[2, 3]
                L = sod - (xr * e_s[0] + yr * e_s[1])  # distance from the source along the central ray
                m = sod / L
                m2 = m * m
                for iz in range(nz):
                    z = zs[iz]
                    inv = 1.0 / (a2 + P[2, 2] * z)
                    col = (a0 + P[0, 2] * z) * inv + c_shift
                    row = (a1 + P[1, 2] * z) * inv
                    c = int(math.floor(col))
                    r = int(math.floor(row))
                    if c < 0 or r < 0 or c >= nc - 1 or r >= nr - 1:
                        continue
                    fc = col - c
                    fr = row - r
                    val = ((1 - fr) * ((1 - fc) * q[k, r, c] + fc * q[k, r, c + 1])
                           + fr * ((1 - fc) * q[k, r + 1, c] + fc * q[k, r + 1, c + 1]))
                    acc[ix, iz] += m2 * val
        for ix in range(nx):
            for iz in range(nz):
                out[iz, iy, ix] = acc[ix, iz] * scale


def fdk(images: np.ndarray, rig: Rig, angles_rad, volume: Volume, weights: np.ndarray,
        filter_along: str = "canonical") -> np.ndarray:
    """FDK reconstruction of a full turn on any flat detector.

    Parameters
    ----------
    images : ndarray (n_views, n_rows, n_cols)
        Line integrals, as stored.
    rig : Rig
    angles_rad : array_like (n_views,)
        Stage angles, evenly spread over a full turn.
    volume : Volume
    weights : ndarray (n_rows, n_cols)
        Cosine weight times redundancy weight of each pixel (:func:`pixel_weights`).
    filter_along : {"canonical", "rows"}
        The ramp filter along the canonical rows (to first order, :func:`ramp_filter`'s
        ``row_slope``), or along the detector's own rows (as RTK does; an error of first order in
        the in-plane rotation).

    Returns
    -------
    ndarray of shape ``volume.shape`` (attenuation per mm), float32.
    """
    th = np.asarray(angles_rad, float)
    F = rig.source_mm
    sod = float(np.hypot(F[0], F[1]))
    e_s = np.array([F[0], F[1]]) / sod
    D = float(abs(np.linalg.det(np.stack([rig.col_step_mm, rig.row_step_mm, rig.pixel0_mm - F], 1)))
              / np.linalg.norm(np.cross(rig.col_step_mm, rig.row_step_mm)))
    margin = images.shape[2]  # the filtered rows' tails, as far as any voxel can project
    if filter_along not in ("canonical", "rows"):
        raise ValueError(f"filter_along must be 'canonical' or 'rows', not {filter_along!r}")
    slope = filter_line_slope(rig, images.shape[1:]) if filter_along == "canonical" else None
    q = ramp_filter(images, float(np.linalg.norm(rig.col_step_mm)) * sod / D, weights, margin_px=margin,
                    row_slope=slope)
    zs, ys, xs = volume.axes()
    out = np.empty(volume.shape, np.float32)
    scale = 0.5 * 2 * math.pi / th.size  # eq. (3.186): (1/2) * dtheta over a full turn
    _backproject(q, np.cos(th), np.sin(th), rig.pixel_matrix(), e_s, sod, zs, ys, xs, volume.radius_mm, scale,
                 float(margin), out)
    return out


@numba.njit(fastmath=True, cache=True, inline="always")
def _ray(cos_a, sin_a, F, O, ec, er, k, r, c, radius):
    """The ray of pixel (r, c) at view k in the object's frame: origin, unit direction, its entry and exit
    of the reconstructed cylinder (t1 < t0 when it misses)."""
    ca, sa = cos_a[k], -sin_a[k]  # the scanner turned by minus the stage angle
    ox = ca * F[0] - sa * F[1]
    oy = sa * F[0] + ca * F[1]
    dx0 = O[0] + c * ec[0] + r * er[0] - F[0]
    dy0 = O[1] + c * ec[1] + r * er[1] - F[1]
    dz = O[2] + c * ec[2] + r * er[2] - F[2]
    dx = ca * dx0 - sa * dy0
    dy = sa * dx0 + ca * dy0
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx /= norm
    dy /= norm
    dz /= norm
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    disc = b * b - a * (ox * ox + oy * oy - radius * radius)
    if disc <= 0 or a < 1e-12:
        return ox, oy, F[2], dx, dy, dz, 0.0, -1.0
    sq = math.sqrt(disc)
    return ox, oy, F[2], dx, dy, dz, (-b - sq) / a, (-b + sq) / a


@numba.njit(parallel=True, fastmath=True, cache=True)
def _project(vol, cos_a, sin_a, F, O, ec, er, z_lo, s, sz, radius, step, out):
    nv, nr, nc = out.shape
    nz, ny, nx = vol.shape
    half_y = (ny - 1) / 2
    half_x = (nx - 1) / 2
    for job in numba.prange(nv * nr):
        k = job // nr
        r = job % nr
        for c in range(nc):
            ox, oy, oz, dx, dy, dz, t0, t1 = _ray(cos_a, sin_a, F, O, ec, er, k, r, c, radius)
            if t1 <= t0:
                out[k, r, c] = 0.0
                continue
            n = int((t1 - t0) / step) + 1
            acc = 0.0
            for i in range(n):
                t = t0 + (i + 0.5) * (t1 - t0) / n
                fx_ = (ox + t * dx) / s + half_x
                fy_ = (oy + t * dy) / s + half_y
                fz_ = (oz + t * dz - z_lo) / sz
                ix = int(math.floor(fx_))
                iy = int(math.floor(fy_))
                iz = int(math.floor(fz_))
                if ix < 0 or iy < 0 or iz < 0 or ix >= nx - 1 or iy >= ny - 1 or iz >= nz - 1:
                    continue
                fx = fx_ - ix
                fy = fy_ - iy
                fz = fz_ - iz
                v00 = (1 - fx) * vol[iz, iy, ix] + fx * vol[iz, iy, ix + 1]
                v01 = (1 - fx) * vol[iz, iy + 1, ix] + fx * vol[iz, iy + 1, ix + 1]
                v10 = (1 - fx) * vol[iz + 1, iy, ix] + fx * vol[iz + 1, iy, ix + 1]
                v11 = (1 - fx) * vol[iz + 1, iy + 1, ix] + fx * vol[iz + 1, iy + 1, ix + 1]
                acc += (1 - fz) * ((1 - fy) * v00 + fy * v01) + fz * ((1 - fy) * v10 + fy * v11)
            out[k, r, c] = acc * (t1 - t0) / n


@numba.njit(parallel=True, fastmath=True, cache=True)
def _project_joseph(vol, cos_a, sin_a, F, O, ec, er, z_lo, s, sz, radius, out):
    nv, nr, nc = out.shape
    nz, ny, nx = vol.shape
    half_y = (ny - 1) / 2
    half_x = (nx - 1) / 2
    for job in numba.prange(nv * nr):
        k = job // nr
        r = job % nr
        for c in range(nc):
            ox, oy, oz, dx, dy, dz, t0, t1 = _ray(cos_a, sin_a, F, O, ec, er, k, r, c, radius)
            if t1 <= t0:
                out[k, r, c] = 0.0
                continue
            # Joseph: one sample per slice across the dominant direction, bilinear in the other two
            along_x = abs(dx) >= abs(dy)
            d_main = dx if along_x else dy
            o_main = ox if along_x else oy
            half_main = half_x if along_x else half_y
            n_main = nx if along_x else ny
            f0 = (o_main + t0 * d_main) / s + half_main
            f1 = (o_main + t1 * d_main) / s + half_main
            lo = int(math.ceil(min(f0, f1)))
            hi = int(math.floor(max(f0, f1)))
            lo = max(lo, 0)
            hi = min(hi, n_main - 1)
            acc = 0.0
            for i in range(lo, hi + 1):
                t = ((i - half_main) * s - o_main) / d_main
                fz_ = (oz + t * dz - z_lo) / sz
                iz = int(math.floor(fz_))
                if iz < 0 or iz >= nz - 1:
                    continue
                fz = fz_ - iz
                if along_x:
                    fo_ = (oy + t * dy) / s + half_y
                    io = int(math.floor(fo_))
                    if io < 0 or io >= ny - 1:
                        continue
                    fo = fo_ - io
                    v0 = (1 - fo) * vol[iz, io, i] + fo * vol[iz, io + 1, i]
                    v1 = (1 - fo) * vol[iz + 1, io, i] + fo * vol[iz + 1, io + 1, i]
                else:
                    fo_ = (ox + t * dx) / s + half_x
                    io = int(math.floor(fo_))
                    if io < 0 or io >= nx - 1:
                        continue
                    fo = fo_ - io
                    v0 = (1 - fo) * vol[iz, i, io] + fo * vol[iz, i, io + 1]
                    v1 = (1 - fo) * vol[iz + 1, i, io] + fo * vol[iz + 1, i, io + 1]
                acc += (1 - fz) * v0 + fz * v1
            out[k, r, c] = acc * s / abs(d_main)


def forward_project(volume_values: np.ndarray, volume: Volume, rig: Rig, shape, angles_rad,
                    step_voxels: float = 1.0, method: str = "joseph") -> np.ndarray:
    """Line integrals of a voxel volume onto the detector, one ray per pixel through its centre.

    Parameters
    ----------
    method : {"joseph", "trilinear"}
        ``"joseph"`` (Joseph 1982, as RTK's): one sample where the ray crosses each slice across
        its main direction, bilinear in that slice. ``"trilinear"``: samples ``step_voxels``
        apart along the ray, trilinear (slower; ``step_voxels`` is used only here).

    Returns float32 of shape (n_views,) + ``shape``.
    """
    if method not in ("joseph", "trilinear"):
        raise ValueError(f"method must be 'joseph' or 'trilinear', not {method!r}")
    th = np.asarray(angles_rad, float)
    out = np.empty((th.size,) + tuple(shape), np.float32)
    zs, _, _ = volume.axes()
    args = (np.ascontiguousarray(volume_values, np.float32), np.cos(th), np.sin(th), np.asarray(rig.source_mm, float),
            np.asarray(rig.pixel0_mm, float), np.asarray(rig.col_step_mm, float), np.asarray(rig.row_step_mm, float),
            zs[0], volume.voxel_mm, volume.dz_mm, volume.radius_mm)
    if method == "joseph":
        _project_joseph(*args, out)
    else:
        _project(*args, step_voxels * min(volume.voxel_mm, volume.dz_mm), out)
    return out
