"""The geometry-free localisers: a ball's attenuation-weighted centroid, the paper's line fit of a cone.

:func:`ball_centroid` is biased by perspective up to 0.1 px far from the principal point;
:func:`cone_line_fit` (edge points on both sides of the shadow, straight lines by eqs. (58)-(59),
their intersection) is biased 0.3-0.75 px along the axis on blurred images because the pixel
box and the blur round the narrow tip. Both give the start of the model fit.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from conecal.errors import ConecalError
from conecal.imaging.localise.result import Localisation, box_flags

__all__ = ["ball_centroid", "cone_line_fit"]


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
                        flags=box_flags(blob["box"], p.shape))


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
                        flags=box_flags(blob["box"], p.shape), info={"apex_on_top": bool(apex_top)})
