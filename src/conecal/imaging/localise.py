r"""Find, localise and label markers in X-ray images with subpixel accuracy.

Localisers (each returns the position in pixels, an uncertainty and quality flags):

* balls: :func:`ball_centroid` (attenuation-weighted centroid; biased by perspective up to
  0.1 px far from the principal point) and :func:`fit_marker` (the exact cone-beam shadow model
  of :mod:`conecal.imaging.render`, fitted to the grey values; it needs D and P, which a first
  calibration pass from centroids supplies);
* cones: :func:`cone_line_fit`, the paper's method (edge points on both sides of the shadow,
  straight lines by eqs. (58)-(59), their intersection); biased 0.3-0.75 px along the axis on
  blurred images because the pixel box and the blur round the narrow tip; and
  :func:`fit_marker`, the default, which fits the cone shadow convolved with pixel and blur to
  the whole shadow.

Model fits minimise Pearson residuals (I - model) / sqrt(model), Poisson maximum likelihood to
first order; their covariance is the inverse Fisher information at the fit, scaled by the
reduced chi-square. :func:`marker_crlb` gives the Cramer-Rao bound of the same image model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares

from conecal.model.detector import DetectorGrid
from conecal.errors import ConecalError
from conecal.model.geometry import ViewPose
from conecal.imaging.render import patch_rays, render_rays, shadow_box
from conecal.model.markers import Marker

__all__ = ["Localisation", "attenuation", "find_blobs", "ball_centroid", "cone_line_fit", "fit_marker",
           "marker_crlb"]


@dataclass
class Localisation:
    """A marker's position (row, col in pixels), its standard deviation (px) and quality flags."""

    row: float
    col: float
    std_px: tuple = (float("nan"), float("nan"))
    flags: list = field(default_factory=list)
    method: str = ""
    info: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"position_px": [float(self.row), float(self.col)],
                "std_px": [float(x) if math.isfinite(x) else None for x in self.std_px],
                "flags": list(self.flags), "method": self.method}


def attenuation(image, I0=None, flat=None, dark=None) -> tuple[np.ndarray, float]:
    """-log(I / I0) of an image, with flat and dark fields when given; returns (p, I0)."""
    img = np.asarray(image, dtype=float)
    if dark is not None:
        img = img - dark
    if flat is not None:
        f = np.asarray(flat, dtype=float) - (dark if dark is not None else 0.0)
        I0v = float(np.median(f))
        ratio = img / np.maximum(f, 1e-9)
    else:
        I0v = float(np.median(img)) if I0 is None else float(I0)
        ratio = img / max(I0v, 1e-9)
    return -np.log(np.clip(ratio, 1e-6, None)), I0v


def find_blobs(p: np.ndarray, I0: float, min_pixels: int = 6) -> list[dict]:
    """Connected shadows in an attenuation image: bounding box, area, peak, centroid."""
    # the noise of the attenuation image from the data (images may be counts or normalised)
    step = max(1, p.size // 250_000)
    sample = p.ravel()[::step]
    noise = 1.4826 * float(np.median(np.abs(sample - np.median(sample))))
    if noise == 0:
        noise = 1.0 / math.sqrt(max(I0, 1.0))
    sm = ndimage.gaussian_filter(p, 1.0)
    thr = max(3 * noise, 0.15 * float(sm.max())) if sm.max() > 0 else np.inf
    lab, n = ndimage.label(sm > thr)
    blobs = []
    for k, sl in enumerate(ndimage.find_objects(lab), 1):
        if sl is None:
            continue
        m = lab[sl] == k
        if m.sum() < min_pixels:
            continue
        rows, cols = np.nonzero(m)
        w = p[sl][m]
        blobs.append({"box": (sl[0].start, sl[0].stop - 1, sl[1].start, sl[1].stop - 1), "area": int(m.sum()),
                      "peak": float(w.max()), "centroid": (float(sl[0].start + (rows * w).sum() / w.sum()),
                                                            float(sl[1].start + (cols * w).sum() / w.sum()))})
    blobs.sort(key=lambda b: -b["area"] * b["peak"])
    return blobs


def _flags_for_box(box, shape, pad=2):
    r0, r1, c0, c1 = box
    nr, nc = shape
    return ["partly off the detector"] if (r0 <= pad or c0 <= pad or r1 >= nr - 1 - pad or c1 >= nc - 1 - pad) else []


def ball_centroid(p: np.ndarray, blob: dict, grow: int = 3) -> Localisation:
    """Attenuation-weighted centroid of a ball's shadow (the baseline)."""
    r0, r1, c0, c1 = blob["box"]
    r0, c0 = max(r0 - grow, 0), max(c0 - grow, 0)
    r1, c1 = min(r1 + grow, p.shape[0] - 1), min(c1 + grow, p.shape[1] - 1)
    w = np.clip(p[r0:r1 + 1, c0:c1 + 1], 0, None)
    rr, cc = np.mgrid[r0:r1 + 1, c0:c1 + 1]
    s = w.sum()
    if s <= 0:
        raise ConecalError("an empty shadow: nothing to localise")
    return Localisation(row=float((rr * w).sum() / s), col=float((cc * w).sum() / s), method="centroid",
                        flags=_flags_for_box(blob["box"], p.shape))


def cone_line_fit(p: np.ndarray, blob: dict, frac=(0.15, 0.75), smooth_px: float = 1.0) -> Localisation:
    """The paper's cone localiser: two straight edges (eqs. 58-59) and their intersection.

    Edge points are the half-maximum crossings, to subpixel precision, on each image row across
    the shadow (the cone's axis runs roughly along the columns), taken between ``frac`` of the
    shadow's length from the apex (the narrow tip and the base are left out); the half-maximum
    level comes from the row smoothed by ``smooth_px`` (the raw noisy maximum is biased up). Each edge's line
    u cos(phi) + v sin(phi) = t is the orthogonal-regression line of its points (58)-(59).
    """
    r0, r1, c0, c1 = blob["box"]
    sub = p[r0:r1 + 1, c0:c1 + 1]
    # the half-maximum level from a lightly smoothed row: the noisy maximum would pull it up
    level = (ndimage.gaussian_filter1d(sub, smooth_px, axis=1) if smooth_px > 0 else sub).max(1)
    prof = sub.max(1)
    on = np.nonzero(prof > 0.1 * prof.max())[0]
    if on.size < 5:
        raise ConecalError("the cone shadow is too short to fit its edges")
    top, bot = on[0], on[-1]
    # the apex is the narrow end: compare the widths near both ends
    widths = (sub > 0.5 * prof[:, None]).sum(1)
    n = bot - top + 1
    apex_top = widths[top:top + n // 3].mean() < widths[bot - n // 3 + 1:bot + 1].mean()
    pts_l, pts_r = [], []
    for i in range(top, bot + 1):
        d = (i - top) / n if apex_top else (bot - i) / n
        if not (frac[0] <= d <= frac[1]):
            continue
        row = sub[i]
        half = 0.5 * level[i]
        k = int(np.argmax(row))
        left = np.nonzero(row[:k] < half)[0]
        right = np.nonzero(row[k:] < half)[0]
        if left.size == 0 or right.size == 0:
            continue
        a = left[-1]
        cl = a + (half - row[a]) / (row[a + 1] - row[a])
        b = k + right[0]
        cr = b - 1 + (half - row[b - 1]) / (row[b] - row[b - 1])
        pts_l.append((i + r0, cl + c0))
        pts_r.append((i + r0, cr + c0))
    if len(pts_l) < 4:
        raise ConecalError("too few edge points on the cone shadow")
    lines = []
    for pts in (np.array(pts_l), np.array(pts_r)):
        # eqs. (58)-(59): the line through the mean along the principal direction of the points
        m = pts.mean(0)
        _, _, Vt = np.linalg.svd(pts - m)
        n_vec = Vt[1]  # normal of the line
        lines.append((n_vec, n_vec @ m))
    N = np.array([lines[0][0], lines[1][0]])
    t = np.array([lines[0][1], lines[1][1]])
    rc = np.linalg.solve(N, t)
    return Localisation(row=float(rc[0]), col=float(rc[1]), method="paper line fit (58)-(59)",
                        flags=_flags_for_box(blob["box"], p.shape), info={"apex_on_top": bool(apex_top)})


def _point_from_uv(pose: ViewPose, det: DetectorGrid, rc, s):
    Q = det.pixel_position(pose, rc[0], rc[1])
    return pose.source_mm + s * (Q - pose.source_mm)


def fit_marker(image: np.ndarray, I0: float, pose: ViewPose, det: DetectorGrid, marker: Marker, start_rc,
               depth_fraction: float, *, blur_px: float | None = 0.5, supersample: int = 4, pad: int = 6,
               fit_depth: bool = True, fit_size: bool = False, others=()) -> Localisation:
    """Fit the exact shadow model of a marker to the grey values around it.

    Parameters
    ----------
    image : ndarray
        Raw intensities (dark subtracted; flat-normalised images times I0 are fine).
    I0 : float
        Unattenuated intensity (fitted as well, starting here).
    pose : ViewPose
        The view's source and detector (from a first calibration), in any frame in which the
        cone's axis is +z.
    start_rc : (row, col)
        Starting position of the calibration point's projection.
    depth_fraction : float
        Starting value of s in point = F + s (Q - F) (1 / magnification).
    blur_px : float or None
        Detector blur (Gaussian sigma, px); None fits it.
    fit_size : bool
        Marker size unknown: fit the ball radius (cone base radius and height) and hold the
        depth at ``depth_fraction`` (size and depth are nearly interchangeable in a shadow).
    others : list of (Marker, point_mm)
        Neighbouring markers whose shadows reach into the window (modelled, not fitted).

    The free parameters are the position, the depth (unless ``fit_size``), the attenuation
    scale, I0, and optionally the blur and the size.
    """
    p0 = _point_from_uv(pose, det, start_rc, depth_fraction)
    grow = 1.5 if fit_size else 1.0
    big = Marker(marker.kind, marker.radius_mm * grow, marker.height_mm * grow, marker.mu_per_mm)
    box = shadow_box(pose, det, big, p0, pad_px=pad)
    if box is None:
        raise ConecalError("the marker's shadow is off the detector")
    r0, r1, c0, c1 = box
    obs = np.asarray(image, dtype=float)[r0:r1 + 1, c0:c1 + 1]
    rows, cols = np.arange(r0, r1 + 1), np.arange(c0, c1 + 1)
    names = ["row", "col", "depth", "mu_scale", "I0"]
    x0 = [start_rc[0], start_rc[1], depth_fraction, 1.0, float(I0)]
    if blur_px is None:
        names.append("blur")
        x0.append(0.5)
    if fit_size:
        names.append("radius_scale")
        x0.append(1.0)
        if marker.kind == "cone":
            names.append("height_scale")
            x0.append(1.0)
    ix = {n: i for i, n in enumerate(names)}
    margin = int(math.ceil(4 * blur_px)) + 1 if blur_px is not None else 9  # a fitted blur up to 2 px
    rays = patch_rays(pose, det, rows, cols, supersample=supersample, margin=margin)  # fixed: computed once

    def model(x):
        rs = x[ix["radius_scale"]] if fit_size else 1.0
        hs = x[ix["height_scale"]] if "height_scale" in ix else rs if marker.kind == "ball" else 1.0
        mk = Marker(marker.kind, marker.radius_mm * abs(rs), marker.height_mm * abs(hs), marker.mu_per_mm * abs(x[3]))
        b = blur_px if blur_px is not None else min(abs(x[ix["blur"]]), 2.0)
        pt = _point_from_uv(pose, det, (x[0], x[1]), x[2])
        return render_rays(rays, [(mk, pt), *others], I0=x[4], blur_px=b)

    def resid(x):
        m = model(x)
        return ((obs - m) / np.sqrt(np.maximum(m, 1.0))).ravel()

    x0 = np.array(x0, dtype=float)
    free = np.ones(x0.size, dtype=bool)
    if not fit_depth or fit_size:
        free[ix["depth"]] = False

    def rfree(z):
        x = x0.copy()
        x[free] = z
        return resid(x)

    sol = least_squares(rfree, x0[free], x_scale="jac", diff_step=1e-6, method="trf")
    x = x0.copy()
    x[free] = sol.x
    dof = max(sol.fun.size - free.sum(), 1)
    chi2 = float((sol.fun**2).sum() / dof)
    counts = x[ix["I0"]] >= 50  # Poisson counts: chi-square about 1 for a good fit
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * (max(chi2, 1.0) if counts else chi2)
        std = (math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1]))
    except np.linalg.LinAlgError:
        std = (float("nan"), float("nan"))
    flags = _flags_for_box(box, image.shape)
    if counts and chi2 > 2.0:
        flags.append(f"poor fit (reduced chi-square {chi2:.1f})")
    if abs(x[0] - start_rc[0]) > 5 or abs(x[1] - start_rc[1]) > 5:
        flags.append("the fit moved far from its start")
    info = {n: float(x[i]) for n, i in ix.items() if n not in ("row", "col")}
    info.update(chi2_reduced=chi2, nfev=int(sol.nfev))
    return Localisation(row=float(x[0]), col=float(x[1]), std_px=std, flags=flags, method=f"{marker.kind} model fit",
                        info=info)


def marker_crlb(pose: ViewPose, det: DetectorGrid, marker: Marker, point_mm, I0: float, *, blur_px: float = 0.5,
                supersample: int = 4, pad: int = 6) -> dict:
    """Cramer-Rao bound (px) of the projected marker position under Poisson noise.

    Nuisance parameters (depth, attenuation scale, I0) are estimated jointly, as in
    :func:`fit_marker`. Returns ``{"row_px", "col_px", "radial_px"}`` standard deviations.
    """
    pt = np.asarray(point_mm, dtype=float)
    box = shadow_box(pose, det, marker, pt, pad_px=pad)
    r0, r1, c0, c1 = box
    rows, cols = np.arange(r0, r1 + 1), np.arange(c0, c1 + 1)
    rc = det.uv_to_px(pose.project(pt[None])[0])
    F = pose.source_mm
    Q = det.pixel_position(pose, rc[0], rc[1])
    s = float(np.linalg.norm(pt - F) / np.linalg.norm(Q - F))
    x = np.array([rc[0], rc[1], s, 1.0, I0])

    rays = patch_rays(pose, det, rows, cols, supersample=supersample, margin=int(math.ceil(4 * blur_px)) + 1)

    def lam(x):
        mk = Marker(marker.kind, marker.radius_mm, marker.height_mm, marker.mu_per_mm * x[3])
        p = _point_from_uv(pose, det, (x[0], x[1]), x[2])
        return render_rays(rays, [(mk, p)], I0=x[4], blur_px=blur_px).ravel()

    l0 = lam(x)
    J = np.empty((l0.size, x.size))
    steps = [1e-3, 1e-3, 1e-6, 1e-5, 1e-3 * I0]
    for i, h in enumerate(steps):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (lam(xp) - lam(xm)) / (2 * h)
    Fi = (J / l0[:, None]).T @ J
    C = np.linalg.inv(Fi)
    return {"row_px": float(math.sqrt(C[0, 0])), "col_px": float(math.sqrt(C[1, 1])),
            "radial_px": float(math.sqrt(C[0, 0] + C[1, 1]))}


# -- labelling ------------------------------------------------------------------------------------
