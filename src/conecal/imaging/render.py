r"""X-ray images of marker phantoms: monochromatic Beer-Lambert through exact chord lengths.

A marker is a solid sphere (centre = calibration point) or a solid cone (apex = calibration
point, axis along +z from the base disk to the apex, the base disk included). A pixel's
intensity is

.. math::  I = I_0 \, \langle e^{-\mu L(\text{ray})} \rangle

averaged over ``supersample`` x ``supersample`` sub-pixel rays and, optionally, over a Gaussian
focal spot; then Gaussian detector blur (``blur_px``, in pixels) and Poisson noise at ``I0``
photons per unattenuated pixel. Only a box around each shadow is computed (the rest of the
image is I0), so a 1536 x 1536 image takes a fraction of a second.

The same forward model (:func:`render_patch`) is what the model-fit localisers of
:mod:`conecal.imaging.localise` fit to the grey values.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import gaussian_filter

from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry, ViewPose
from conecal.model.markers import ImageSettings, Marker

__all__ = ["chord_sphere", "chord_cone", "patch_rays", "render_rays", "render_patch", "shadow_box",
           "simulate_image", "gain_map"]


def chord_sphere(F, d, center, radius) -> np.ndarray:
    """Chord lengths of rays F + t d (d unit, shape (N, 3)) through a sphere.

    Examples
    --------
    A ray through the centre crosses a diameter; one 0.6 radii off it, 2 sqrt(1 - 0.36) radii:

    >>> F = np.zeros(3)
    >>> d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    >>> chord_sphere(F, d, [10.0, 0.0, 0.0], 1.0).tolist(), chord_sphere(F, d[:1], [10.0, 0.6, 0.0], 1.0).round(9).tolist()
    ([2.0, 2.0], [1.6])
    """
    w = np.asarray(center) - F
    b = d @ w if d.ndim == 2 else d * w
    disc = radius**2 - (w @ w - b**2)
    return 2.0 * np.sqrt(np.clip(disc, 0.0, None))


def chord_cone(F, d, apex, radius, height) -> np.ndarray:
    """Chord lengths of rays F + t d (unit d, shape (N, 3)) through a solid cone, axis +z, apex on top.

    The cone is {p : apex_z - height <= p_z <= apex_z, |p_xy - apex_xy| <= (apex_z - p_z) tan(alpha)},
    tan(alpha) = radius / height: the lateral surface, the base disk and everything inside.

    Examples
    --------
    A ray along the axis crosses the whole height; a horizontal ray at half height, the
    diameter of the cross-section there (2 x 1 mm for a cone of base radius 2 mm):

    >>> F = np.array([0.0, 0.0, 100.0])
    >>> float(chord_cone(F, np.array([[0.0, 0.0, -1.0]]), [0.0, 0.0, 0.0], 2.0, 8.0)[0])
    8.0
    >>> F = np.array([100.0, 0.0, -4.0])
    >>> round(float(chord_cone(F, np.array([[-1.0, 0.0, 0.0]]), [0.0, 0.0, 0.0], 2.0, 8.0)[0]), 12)
    2.0
    """
    F = np.asarray(F, dtype=float)
    A = np.asarray(apex, dtype=float)
    k2 = (radius / height) ** 2
    w = F - A  # ray relative to the apex
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    # f(t) = (wx + t dx)^2 + (wy + t dy)^2 - k2 (wz + t dz)^2 <= 0
    a = dx * dx + dy * dy - k2 * dz * dz
    b = w[0] * dx + w[1] * dy - k2 * w[2] * dz
    c = w[0] ** 2 + w[1] ** 2 - k2 * w[2] ** 2
    # slab -height <= z_rel <= 0 along the ray
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = np.where(dz != 0, (-height - w[2]) / dz, -np.inf)
        t_hi = np.where(dz != 0, (0.0 - w[2]) / dz, np.inf)
    s0 = np.minimum(t_lo, t_hi)
    s1 = np.maximum(t_lo, t_hi)
    inside_slab = (dz != 0) | ((w[2] >= -height) & (w[2] <= 0))
    s0 = np.where(dz == 0, -np.inf, s0)
    s1 = np.where(dz == 0, np.inf, s1)
    disc = b * b - a * c
    sq = np.sqrt(np.clip(disc, 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = (-b - sq) / a
        r2 = (-b + sq) / a
    lo, hi = np.minimum(r1, r2), np.maximum(r1, r2)
    L = np.zeros(len(d))
    pos = (a > 0) & (disc > 0)
    # a > 0: f <= 0 on [lo, hi]
    L = np.where(pos, np.clip(np.minimum(hi, s1) - np.maximum(lo, s0), 0, None), L)
    # a < 0: f <= 0 on (-inf, lo] and [hi, inf) (or everywhere when disc < 0); within the slab only
    # the lower nappe remains, which is convex: sum both pieces
    neg = a < 0
    p1 = np.clip(np.minimum(lo, s1) - s0, 0, None)
    p2 = np.clip(s1 - np.maximum(hi, s0), 0, None)
    whole = np.where(disc <= 0, s1 - s0, p1 + p2)
    L = np.where(neg, whole, L)
    L = np.where(inside_slab, L, 0.0)
    return np.where(np.isfinite(L), L, 0.0)


def _rays(pose: ViewPose, det: DetectorGrid, rows, cols, ss: int):
    """Sub-pixel ray end points on the detector for a patch: shape (n_r, n_c, ss*ss, 3)."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    rr = rows[:, None, None, None] + off[None, None, :, None] + 0 * off[None, None, None, :]
    cc = cols[None, :, None, None] + 0 * off[None, None, :, None] + off[None, None, None, :]
    rr = np.broadcast_to(rr, (len(rows), len(cols), ss, ss)).reshape(len(rows), len(cols), ss * ss)
    cc = np.broadcast_to(cc, (len(rows), len(cols), ss, ss)).reshape(len(rows), len(cols), ss * ss)
    return det.pixel_position(pose, rr, cc)


def _spot_offsets(pose: ViewPose, focal_spot_mm: float):
    """Source points and weights of a Gaussian focal spot (FWHM focal_spot_mm) in the detector plane's axes."""
    if focal_spot_mm <= 0:
        return [np.zeros(3)], [1.0]
    s = focal_spot_mm / 2.3548
    nodes = np.array([-1.2247, 0.0, 1.2247])  # 3-point Gauss-Hermite
    wts = np.array([0.1667, 0.6667, 0.1667])
    pts, ws = [], []
    for i, a in enumerate(nodes):
        for j, b in enumerate(nodes):
            pts.append(s * (a * pose.u_axis + b * pose.v_axis))
            ws.append(wts[i] * wts[j])
    return pts, ws


def patch_rays(pose: ViewPose, det: DetectorGrid, rows, cols, *, supersample=4, focal_spot_mm=0.0, margin=0):
    """The rays of a pixel patch (with ``margin`` extra pixels around it), to render it many times.

    Returns a dict with the patch shape, the margin and a list of (source point, unit
    directions of shape (N, 3), weight) for the focal spot's points.
    """
    rows = np.asarray(rows, dtype=float)
    cols = np.asarray(cols, dtype=float)
    if margin:
        rows = np.arange(rows[0] - margin, rows[-1] + margin + 1)
        cols = np.arange(cols[0] - margin, cols[-1] + margin + 1)
    Q = _rays(pose, det, rows, cols, supersample).reshape(-1, 3)
    spots = []
    for off, wt in zip(*_spot_offsets(pose, focal_spot_mm)):
        F = pose.source_mm + off
        d = Q - F
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        spots.append((F, d, wt))
    return {"shape": (len(rows), len(cols)), "margin": int(margin), "spots": spots}


def render_rays(rays: dict, markers, *, I0=1.0, blur_px=0.0) -> np.ndarray:
    """Intensity of a patch from :func:`patch_rays` with the given (Marker, point_mm) markers."""
    total = 0.0
    for F, d, wt in rays["spots"]:
        att = np.zeros(len(d))
        for mk, p in markers:
            if mk.kind == "ball":
                att += mk.mu_per_mm * chord_sphere(F, d, p, mk.radius_mm)
            else:
                att += mk.mu_per_mm * chord_cone(F, d, p, mk.radius_mm, mk.height_mm)
        total = total + wt * np.exp(-att)
    nr, nc = rays["shape"]
    img = I0 * np.asarray(total).reshape(nr, nc, -1).mean(-1)
    if blur_px > 0:
        img = gaussian_filter(img, blur_px, mode="nearest")
    m = rays["margin"]
    return img[m:-m, m:-m] if m else img


def render_patch(pose: ViewPose, det: DetectorGrid, markers, rows, cols, *, I0=1.0, supersample=4, blur_px=0.0,
                 focal_spot_mm=0.0, margin=0) -> np.ndarray:
    """Noise-free intensity of a patch of pixels (rows x cols index arrays) with the given markers.

    ``markers`` is a list of (Marker, point_mm) in the same frame as ``pose`` (the object frame).
    Blur is applied on the patch with ``margin`` extra pixels computed around it.
    """
    rays = patch_rays(pose, det, rows, cols, supersample=supersample, focal_spot_mm=focal_spot_mm, margin=margin)
    return render_rays(rays, markers, I0=I0, blur_px=blur_px)


def shadow_box(pose: ViewPose, det: DetectorGrid, marker: Marker, point_mm, pad_px: int = 4):
    """(r0, r1, c0, c1) of the pixel box around a marker's shadow, clipped to the detector; None if off it."""
    pts = marker.bounding_points(point_mm)
    uv = pose.project(pts)
    rc = det.uv_to_px(uv)
    r0, c0 = np.floor(rc.min(0)).astype(int) - pad_px
    r1, c1 = np.ceil(rc.max(0)).astype(int) + pad_px
    nr, nc = det.shape
    box = (max(r0, 0), min(r1, nr - 1), max(c0, 0), min(c1, nc - 1))
    if box[0] > box[1] or box[2] > box[3]:
        return None
    return box


def gain_map(det: DetectorGrid, settings: ImageSettings, seed=None) -> np.ndarray:
    """Pixel gains of the detector: 1 + gain_sigma * smooth Gaussian noise (ones when gain_sigma = 0)."""
    if settings.gain_sigma <= 0:
        return np.ones(det.shape)
    n = np.random.default_rng(seed).standard_normal(det.shape)
    n = gaussian_filter(n, 2.0)
    return 1.0 + settings.gain_sigma * n / n.std()


def simulate_image(geometry: ScannerGeometry, det: DetectorGrid, markers, angle_rad: float = 0.0, *, shift_mm=0.0,
                   shift_direction=None, settings: ImageSettings = ImageSettings(), rng=None, noise: bool = True,
                   gain=None, transmission=None):
    """One projection image (float64 intensities, shape det.shape) of markers at object points.

    ``markers``: list of (Marker, point_mm) with points in the object frame (stage angle 0). The
    markers move with the stage: a cone's axis stays along +z. ``gain`` (a :func:`gain_map`)
    multiplies the expected counts before the Poisson noise; ``settings.dark`` is added after.
    ``transmission`` (shape det.shape) multiplies the expected counts too: the background of
    the plastic holder the markers sit in (:func:`conecal.imaging.simulate.cylinder_transmission`).
    """
    rng = np.random.default_rng(rng)
    pose = geometry.pose(angle_rad, shift_mm, shift_direction)
    # the cone's axis is +z in the scanner frame; in the object frame at this angle it is also +z
    img = np.full(det.shape, float(settings.I0))
    boxes = [shadow_box(pose, det, mk, p, pad_px=int(3 * settings.blur_px) + 3) for mk, p in markers]
    boxes = [b for b in boxes if b is not None]
    for (r0, r1, c0, c1) in _merge_boxes(boxes):
        m = int(math.ceil(4 * settings.blur_px)) + 1 if settings.blur_px > 0 else 0
        img[r0:r1 + 1, c0:c1 + 1] = render_patch(pose, det, markers, np.arange(r0, r1 + 1), np.arange(c0, c1 + 1),
                                                  I0=settings.I0, supersample=settings.supersample,
                                                  blur_px=settings.blur_px, focal_spot_mm=settings.focal_spot_mm,
                                                  margin=m)
    if transmission is not None:
        img = img * transmission
    if gain is not None:
        img = img * gain
    if noise:
        img = rng.poisson(img).astype(float)
    if settings.dark:
        img = img + settings.dark
    return img


def _merge_boxes(boxes):
    """Merge overlapping boxes so that overlapping shadows are rendered together."""
    boxes = [list(b) for b in boxes]
    changed = True
    while changed:
        changed = False
        out = []
        while boxes:
            b = boxes.pop()
            for o in boxes:
                if not (b[1] < o[0] or o[1] < b[0] or b[3] < o[2] or o[3] < b[2]):
                    boxes.remove(o)
                    boxes.append([min(b[0], o[0]), max(b[1], o[1]), min(b[2], o[2]), max(b[3], o[3])])
                    changed = True
                    break
            else:
                out.append(b)
        boxes = out
    return [tuple(b) for b in boxes]
