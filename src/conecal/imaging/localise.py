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

Model fits solve for the Pearson residuals (I - model) / sqrt(model), Poisson maximum likelihood
to first order; their covariance is the inverse Fisher information at the fit, scaled by the
reduced chi-square. The model holds a local background (a polynomial in attenuation, quadratic by
default) so that a plastic holder's gradient does not pull the centre; it is evaluated with
sub-pixel rays only near the shadows' edges and with all its derivatives in one compiled pass
(numba; a numpy fallback). :func:`fit_markers` fits a batch of one image; :func:`fit_window` and
:func:`fit_crop` give the pixels a fit reads. :func:`marker_crlb` gives the Cramer-Rao bound of the
same image model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np
from scipy import ndimage
from scipy.ndimage import gaussian_filter

from conecal.model.detector import DetectorGrid
from conecal.errors import ConecalError
from conecal.model.geometry import ViewPose
from conecal.imaging.render import chord_cone, chord_sphere
from conecal.model.markers import Marker

__all__ = ["Localisation", "attenuation", "find_blobs", "ball_centroid", "cone_line_fit", "fit_marker",
           "fit_markers", "fit_window", "fit_crop", "marker_crlb"]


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
    """-log(I / I0) of an image, with flat and dark fields when given; returns (p, I0).

    Examples
    --------
    >>> p, I0 = attenuation([[1000.0, 500.0]], I0=1000.0)
    >>> p.round(4).tolist(), I0
    ([[-0.0, 0.6931]], 1000.0)

    Without I0 the median of the image is taken (most pixels see the open beam).
    """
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
    """The point F + s (Q(rc) - F) on the ray through the detector position rc = (row, col)."""
    u = (float(rc[1]) - det.reference_px[1]) * det.pitch_col
    v = (det.reference_px[0] - float(rc[0])) * det.pitch_row
    Q = np.asarray(pose.detector_origin_mm, dtype=float) + u * np.asarray(pose.u_axis) + v * np.asarray(pose.v_axis)
    F = np.asarray(pose.source_mm, dtype=float)
    return F + s * (Q - F)


# -- the model fit ---------------------------------------------------------------------------------
#
# The fitted image model of a window of pixels is
#
#     m = blur( I0 * b(r, c) * < T_others * exp(-mu_scale * mu * L(ray; marker)) >_pixel )
#
# with b = exp(-sum_k a_k phi_k(r, c)) a low-order polynomial background in attenuation and < . >
# the mean over the pixel's rays: ``supersample`` x ``supersample`` sub-pixel rays (the offsets of
# :func:`conecal.imaging.render.patch_rays`) in pixels near an edge of a shadow, one central ray in
# pixels where the transmission is smooth. The derivatives of m are analytic for balls (chord of a
# sphere) and central differences of the chord for cones; the blur is linear and is applied to
# the model and to every derivative column at once. A damped Gauss-Newton (Levenberg-Marquardt)
# loop minimises the Pearson residuals.

# -- compiled kernels (numba, imported at the first fit; pure-numpy fallback) -------------------------

_JIT_NAMES = []


def _jit(f):
    """Mark a kernel for numba.njit(cache=True) at the first fit (numba's import is not paid at import)."""
    _JIT_NAMES.append(f.__name__)
    return f


_ENGINE = None


def _engine(want: str = "auto") -> str:
    """'numba' when numba is importable (the kernels compiled, or loaded from numba's cache), else 'numpy'."""
    global _ENGINE
    if want == "numpy":
        return "numpy"
    if _ENGINE is None:
        try:
            import numba
        except ImportError:  # pragma: no cover - numba is a dependency
            _ENGINE = "numpy"
        else:
            g = globals()
            for name in _JIT_NAMES:  # callees first: each kernel's globals resolve to compiled ones
                g[name] = numba.njit(cache=True, nogil=True)(g[name])
            _ENGINE = "numba"
    if want == "numba" and _ENGINE != "numba":
        raise ConecalError("numba is not available")
    return _ENGINE


@_jit
def _k_chord_ball(F, d0, d1, d2, C, R):
    w0, w1, w2 = C[0] - F[0], C[1] - F[1], C[2] - F[2]
    b = d0 * w0 + d1 * w1 + d2 * w2
    disc = R * R - (w0 * w0 + w1 * w1 + w2 * w2) + b * b
    if disc <= 0.0:
        return 0.0
    return 2.0 * math.sqrt(disc)


@_jit
def _k_chord_cone(F, d0, d1, d2, A, R, H):
    # the scalar form of conecal.imaging.render.chord_cone
    k2 = (R / H) ** 2
    w0, w1, w2 = F[0] - A[0], F[1] - A[1], F[2] - A[2]
    a = d0 * d0 + d1 * d1 - k2 * d2 * d2
    b = w0 * d0 + w1 * d1 - k2 * w2 * d2
    c = w0 * w0 + w1 * w1 - k2 * w2 * w2
    if d2 != 0.0:
        t_lo = (-H - w2) / d2
        t_hi = -w2 / d2
        s0 = min(t_lo, t_hi)
        s1 = max(t_lo, t_hi)
    else:
        if not (w2 >= -H and w2 <= 0.0):
            return 0.0
        s0 = -np.inf
        s1 = np.inf
    disc = b * b - a * c
    if a > 0.0:
        if disc <= 0.0:
            return 0.0
        sq = math.sqrt(disc)
        r1 = (-b - sq) / a
        r2 = (-b + sq) / a
        L = min(max(r1, r2), s1) - max(min(r1, r2), s0)
        L = L if L > 0.0 else 0.0
    elif a < 0.0:
        if disc <= 0.0:
            L = s1 - s0
        else:
            sq = math.sqrt(disc)
            r1 = (-b - sq) / a
            r2 = (-b + sq) / a
            lo, hi = min(r1, r2), max(r1, r2)
            p1 = min(lo, s1) - s0
            p2 = s1 - max(hi, s0)
            L = (p1 if p1 > 0.0 else 0.0) + (p2 if p2 > 0.0 else 0.0)
    else:
        return 0.0
    if not math.isfinite(L):
        return 0.0
    return L


@_jit
def _k_attenuation(rr, cc, Q00, er, ec, F, kinds, pts, Rs, Hs, mus, out):
    """Sum of mu L over the markers for the rays through detector positions (rr, cc)."""
    P = np.empty(3)
    for j in range(rr.size):
        d0 = Q00[0] + rr[j] * er[0] + cc[j] * ec[0] - F[0]
        d1 = Q00[1] + rr[j] * er[1] + cc[j] * ec[1] - F[1]
        d2 = Q00[2] + rr[j] * er[2] + cc[j] * ec[2] - F[2]
        nd = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d0 *= nd
        d1 *= nd
        d2 *= nd
        s = 0.0
        for k in range(kinds.size):
            for i in range(3):
                P[i] = pts[k, i]
            if kinds[k] == 0:
                s += mus[k] * _k_chord_ball(F, d0, d1, d2, P, Rs[k])
            else:
                s += mus[k] * _k_chord_cone(F, d0, d1, d2, P, Rs[k], Hs[k])
        out[j] = s


@_jit
def _k_model_ball(rr, cc, wts, starts, T_oth, Q00, er, ec, F, C, R, R0, V, mu, mu0, sgn, n_size, cell, base, A):
    """A ball's window before the blur: A[k, p] for the pixels p of the window and its margin.

    Rows k: the model I0 b <T>, its derivatives along V's three columns (then radius_scale when
    n_size) and along mu_scale (times ``sgn``).
    Near the edge 1/sqrt(disc) is averaged over the ray's sub-pixel cell (``cell`` sqrt(weight)
    wide in the object): the smooth derivative of a pixel's mean, where a point ray's own
    derivative is singular at tangency.
    """
    npix = starts.size - 1
    w0, w1, w2 = C[0] - F[0], C[1] - F[1], C[2] - F[2]
    ww = w0 * w0 + w1 * w1 + w2 * w2
    wv0 = w0 * V[0, 0] + w1 * V[1, 0] + w2 * V[2, 0]
    wv1 = w0 * V[0, 1] + w1 * V[1, 1] + w2 * V[2, 1]
    wv2 = w0 * V[0, 2] + w1 * V[1, 2] + w2 * V[2, 2]
    sq2R = math.sqrt(2.0 / R)
    kmu = 4 + n_size
    for p in range(npix):
        sT = 0.0
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        sR = 0.0
        sm = 0.0
        if starts[p + 1] == starts[p]:
            sT = 1.0  # no rays: no shadow reaches the pixel
        for j in range(starts[p], starts[p + 1]):
            d0 = Q00[0] + rr[j] * er[0] + cc[j] * ec[0] - F[0]
            d1 = Q00[1] + rr[j] * er[1] + cc[j] * ec[1] - F[1]
            d2 = Q00[2] + rr[j] * er[2] + cc[j] * ec[2] - F[2]
            nd = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            d0 *= nd
            d1 *= nd
            d2 *= nd
            b = d0 * w0 + d1 * w1 + d2 * w2
            rho2 = ww - b * b
            disc = R * R - rho2
            L = 2.0 * math.sqrt(disc) if disc > 0.0 else 0.0
            T = math.exp(-mu * L) * T_oth[j] * wts[j]
            sT += T
            sm -= mu0 * L * T
            dlt = R - math.sqrt(rho2 if rho2 > 0.0 else 0.0)
            wc = cell * math.sqrt(wts[j])
            if dlt > -0.5 * wc:
                if dlt >= 2.0 * wc:
                    inv = 1.0 / math.sqrt(disc)
                else:
                    lo = dlt - 0.5 * wc
                    inv = sq2R * (math.sqrt(dlt + 0.5 * wc) - math.sqrt(lo if lo > 0.0 else 0.0)) / wc
                g = -2.0 * mu * T * inv
                s0 += g * (b * (d0 * V[0, 0] + d1 * V[1, 0] + d2 * V[2, 0]) - wv0)
                s1 += g * (b * (d0 * V[0, 1] + d1 * V[1, 1] + d2 * V[2, 1]) - wv1)
                s2 += g * (b * (d0 * V[0, 2] + d1 * V[1, 2] + d2 * V[2, 2]) - wv2)
                sR += g * R * R0
        bp = base[p]
        A[0, p] = bp * sT
        A[1, p] = bp * s0
        A[2, p] = bp * s1
        A[3, p] = bp * s2
        if n_size:
            A[4, p] = bp * sR
        A[kmu, p] = bp * sm * sgn


@_jit
def _k_model_cone(rr, cc, wts, starts, T_oth, Q00, er, ec, F, C, R, H, R0, H0, V, mu, mu0, sgn, n_size, hstep, base,
                  A):
    """A cone's window before the blur, as :func:`_k_model_ball` (n_size 2: radius and height
    scales); derivatives of the chord by central differences (``hstep`` mm for the apex)."""
    npix = starts.size - 1
    kmu = 4 + n_size
    acc = np.zeros(kmu + 1)
    Cp = np.empty(3)
    Cm = np.empty(3)
    ts = np.empty(3)
    for k in range(3):
        ts[k] = hstep / math.sqrt(V[0, k] ** 2 + V[1, k] ** 2 + V[2, k] ** 2)
    e = 1e-4
    for p in range(npix):
        for k in range(kmu + 1):
            acc[k] = 0.0
        if starts[p + 1] == starts[p]:
            acc[0] = 1.0
        for j in range(starts[p], starts[p + 1]):
            d0 = Q00[0] + rr[j] * er[0] + cc[j] * ec[0] - F[0]
            d1 = Q00[1] + rr[j] * er[1] + cc[j] * ec[1] - F[1]
            d2 = Q00[2] + rr[j] * er[2] + cc[j] * ec[2] - F[2]
            nd = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            d0 *= nd
            d1 *= nd
            d2 *= nd
            L = _k_chord_cone(F, d0, d1, d2, C, R, H)
            T = math.exp(-mu * L) * T_oth[j] * wts[j]
            acc[0] += T
            acc[kmu] -= mu0 * L * T
            for k in range(3):
                for i in range(3):
                    Cp[i] = C[i] + ts[k] * V[i, k]
                    Cm[i] = C[i] - ts[k] * V[i, k]
                Lp = _k_chord_cone(F, d0, d1, d2, Cp, R, H)
                Lm = _k_chord_cone(F, d0, d1, d2, Cm, R, H)
                if Lp != 0.0 or Lm != 0.0:
                    acc[1 + k] -= mu * T * (Lp - Lm) / (2 * ts[k])
            if n_size:
                dL = (_k_chord_cone(F, d0, d1, d2, C, R * (1 + e), H)
                      - _k_chord_cone(F, d0, d1, d2, C, R * (1 - e), H)) / (2 * e * R / R0)
                acc[4] -= mu * T * dL
                dL = (_k_chord_cone(F, d0, d1, d2, C, R, H * (1 + e))
                      - _k_chord_cone(F, d0, d1, d2, C, R, H * (1 - e))) / (2 * e * H / H0)
                acc[5] -= mu * T * dL
        bp = base[p]
        for k in range(kmu):
            A[k, p] = bp * acc[k]
        A[kmu, p] = bp * acc[kmu] * sgn


@_jit
def _k_blur(A, kern, m, out):
    """Separable convolution of the rows of A (k, nr, nc) by kern (odd length <= 2 m + 1), cropped by m.

    The crop never reaches the border, so this equals scipy's gaussian_filter with any mode.
    """
    nk, nr, nc = A.shape
    rad = (kern.size - 1) // 2
    ncc = nc - 2 * m
    nro = nr - 2 * m
    tmp = np.empty((nr, ncc))
    for k in range(nk):
        for i in range(nr):
            for jo in range(ncc):
                s = 0.0
                j0 = jo + m - rad
                for t in range(2 * rad + 1):
                    s += kern[t] * A[k, i, j0 + t]
                tmp[i, jo] = s
        for io in range(nro):
            i0 = io + m - rad
            for jo in range(ncc):
                s = 0.0
                for t in range(2 * rad + 1):
                    s += kern[t] * tmp[i0 + t, jo]
                out[k, io, jo] = s


@_jit
def _k_max3(a):
    """3 x 3 maximum filter of an integer image (the border replicated)."""
    nr, nc = a.shape
    out = np.empty_like(a)
    for i in range(nr):
        for j in range(nc):
            v = a[i, j]
            for di in range(-1, 2):
                ii = min(max(i + di, 0), nr - 1)
                for dj in range(-1, 2):
                    jj = min(max(j + dj, 0), nc - 1)
                    if a[ii, jj] > v:
                        v = a[ii, jj]
            out[i, j] = v
    return out


@_jit
def _k_corner_centre_points(rows, cols):
    """Detector (row, col) of every pixel corner of the window, then of every pixel centre."""
    nr, nc = rows.size, cols.size
    nk = (nr + 1) * (nc + 1)
    n = nk + nr * nc
    rr = np.empty(n)
    cc = np.empty(n)
    q = 0
    for i in range(nr + 1):
        for j in range(nc + 1):
            rr[q] = rows[0] - 0.5 + i
            cc[q] = cols[0] - 0.5 + j
            q += 1
    for i in range(nr):
        for j in range(nc):
            rr[q] = rows[i]
            cc[q] = cols[j]
            q += 1
    return rr, cc


@_jit
def _k_shadow_tests(rr, cc, Q00, er, ec, F, att, cone, C, R, H, mu, grow):
    """Per point: the transmission, and whether it is in a shadow with the fitted marker grown
    by ``grow`` (in_g) and shrunk by it (in_s); ``att`` is the other markers' attenuation."""
    n = rr.size
    in_g = np.empty(n, dtype=np.bool_)
    in_s = np.empty(n, dtype=np.bool_)
    T = np.empty(n)
    Cg = np.empty(3)
    Cs = np.empty(3)
    for i in range(3):
        Cg[i] = C[i]
        Cs[i] = C[i]
    if cone:
        Cg[2] = C[2] + grow  # the apex up (down) by grow, the base radius and height grown (shrunk)
        Cs[2] = C[2] - grow
    for q in range(n):
        d0 = Q00[0] + rr[q] * er[0] + cc[q] * ec[0] - F[0]
        d1 = Q00[1] + rr[q] * er[1] + cc[q] * ec[1] - F[1]
        d2 = Q00[2] + rr[q] * er[2] + cc[q] * ec[2] - F[2]
        nd = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d0 *= nd
        d1 *= nd
        d2 *= nd
        oth = att[q] > 0.0
        if cone:
            L = _k_chord_cone(F, d0, d1, d2, C, R, H)
            Lg = _k_chord_cone(F, d0, d1, d2, Cg, R + grow, H + 2 * grow) if grow > 0 else L
            Ls = (_k_chord_cone(F, d0, d1, d2, Cs, max(R - grow, 1e-9 * R), max(H - 2 * grow, 1e-9 * H))
                  if grow > 0 and Lg > 0.0 else L)
        else:
            # a ball: the ray's distance from the centre against the three radii
            w0, w1, w2 = C[0] - F[0], C[1] - F[1], C[2] - F[2]
            b = d0 * w0 + d1 * w1 + d2 * w2
            rho2 = w0 * w0 + w1 * w1 + w2 * w2 - b * b
            disc = R * R - rho2
            L = 2.0 * math.sqrt(disc) if disc > 0.0 else 0.0
            Rg = R + grow
            Rs_ = max(R - grow, 0.0)
            Lg = 1.0 if Rg * Rg > rho2 else 0.0
            Ls = 1.0 if Rs_ * Rs_ > rho2 else 0.0
        a = att[q] + mu * L
        T[q] = math.exp(-a) if a > 0.0 else 1.0
        in_g[q] = oth or Lg > 0.0
        in_s[q] = oth or Ls > 0.0
    return T, in_g, in_s


@_jit
def _k_pixel_levels(nr, nc, T, in_g, in_s, tol, ss):
    """Rays per side of each pixel from the tests at its corners and centre (see :func:`_k_levels`)."""
    nk = (nr + 1) * (nc + 1)
    lev = np.zeros((nr, nc), dtype=np.int64)
    hit = np.zeros((nr, nc), dtype=np.int64)
    half = max(ss // 2, 1)
    for i in range(nr):
        for j in range(nc):
            q0 = i * (nc + 1) + j
            q1 = q0 + 1
            q2 = q0 + nc + 1
            q3 = q2 + 1
            qc = nk + i * nc + j
            any_g = in_g[q0] or in_g[q1] or in_g[q2] or in_g[q3] or in_g[qc]
            all_s = in_s[q0] and in_s[q1] and in_s[q2] and in_s[q3] and in_s[qc]
            e = abs(T[qc] - 0.25 * (T[q0] + T[q1] + T[q2] + T[q3]))
            if (any_g and not all_s) or e > 4 * tol:
                lev[i, j] = ss
            elif e > tol:
                lev[i, j] = half
            else:
                lev[i, j] = 1
            hit[i, j] = 1 if any_g else 0
    hit = _k_max3(hit)
    for i in range(nr):
        for j in range(nc):
            if hit[i, j] == 0:
                lev[i, j] = 0
    return lev


@_jit
def _k_levels(rows, cols, Q00, er, ec, F, kinds, pts, Rs, Hs, mus, cone, C, R, H, mu, grow, tol, ss):
    """Sub-pixel rays per side for each pixel of the window.

    ss where the fitted marker's edge (or another marker's) crosses the pixel: its four corners
    and its centre disagree on being in a shadow, the fitted marker grown by ``grow`` mm for
    "in" and shrunk by it for "out" (a margin for its motion during the fit); ss where the
    transmission is strongly curved (|T(centre) - mean T(corners)| > 4 tol) and ss // 2 where
    it is curved (> tol); 1 elsewhere near a shadow; 0 where no shadow is near (T = 1).
    """
    rr, cc = _k_corner_centre_points(rows, cols)
    att = np.empty(rr.size)
    _k_attenuation(rr, cc, Q00, er, ec, F, kinds, pts, Rs, Hs, mus, att)  # the other markers
    T, in_g, in_s = _k_shadow_tests(rr, cc, Q00, er, ec, F, att, cone, C, R, H, mu, grow)
    return _k_pixel_levels(rows.size, cols.size, T, in_g, in_s, tol, ss)


@_jit
def _k_rays(level, rows, cols, r, c, w, starts):
    """The sub-pixel rays (detector positions, weights) of every pixel at its level, pixel by pixel."""
    nr, nc = level.shape
    p = 0
    j = 0
    for i in range(nr):
        for k in range(nc):
            n = level[i, k]
            starts[p] = j
            for a in range(n):
                for b in range(n):
                    r[j] = rows[i] + (a + 0.5) / n - 0.5
                    c[j] = cols[k] + (b + 0.5) / n - 0.5
                    w[j] = 1.0 / (n * n)
                    j += 1
            p += 1
    starts[p] = j


@_jit
def _k_residuals(Mc, ci0, cj0, base_box, phi_box, obs, I0, rowcol, colsign, icol_I0, icol_bg, off, icol_off, r, J):
    """Pearson residuals (o - m) / sqrt(m) of the box and their Jacobian (n_pix, n_params).

    Mc (k, ., .) is the blurred core of the window at rows ci0.., columns cj0.. of the box (rows of
    _k_model_ball; rowcol maps them to parameters, -1 for none); outside it the model is I0 b.
    I0 (off[0] + off[1] u + off[2] v) is added to every pixel (scatter: a plane in the window's
    coordinates u, v, the background's first two columns; ``off`` of size 1 or 3; its columns
    from ``icol_off``, -1 when not fitted).
    The background's derivatives are -phi_k m (the blur of a smooth b commutes with it to
    ~ sigma^2 |grad log b| / window, below 1e-4).
    """
    nbr, nbc = obs.shape
    nk, ncr, ncc = Mc.shape
    nbg = phi_box.shape[1]
    npar = J.shape[1]
    for i in range(nbr):
        ii = i - ci0
        for j in range(nbc):
            jj = j - cj0
            p = i * nbc + j
            for q in range(npar):
                J[p, q] = 0.0
            if ii >= 0 and ii < ncr and jj >= 0 and jj < ncc:
                m0 = Mc[0, ii, jj]
                for k in range(1, nk):
                    c = rowcol[k]
                    if c >= 0:
                        J[p, c] += Mc[k, ii, jj] * colsign[c]  # += : one scale takes two rows
            else:
                m0 = base_box[p]
            for k in range(nbg):
                J[p, icol_bg + k] = -phi_box[p, k] * m0
            if icol_off >= 0:
                m0 += I0 * off[0]
                J[p, icol_off] = I0
                if off.size == 3:
                    m0 += I0 * (off[1] * phi_box[p, 0] + off[2] * phi_box[p, 1])
                    J[p, icol_off + 1] = I0 * phi_box[p, 0]
                    J[p, icol_off + 2] = I0 * phi_box[p, 1]
            J[p, icol_I0] = m0 / I0
            mm = m0 if m0 > 1.0 else 1.0
            sq = math.sqrt(mm)
            o = obs[i, j]
            r[p] = (o - m0) / sq
            # d/dm of (o - m) / sqrt(m) = -(o + m) / (2 m^1.5)
            fac = -(o + m0) / (2.0 * mm * sq) if m0 > 1.0 else -1.0 / sq
            for q in range(npar):
                J[p, q] *= fac


_LM_TOL = 1e-2  # Gauss-Newton stops at a step below 0.1 std (taken blind): within 0.01 std of the root
_GROW_PX = 0.25  # the margin (px) of the fitted marker's edge for its motion during the fit
_SMOOTH_TOL = {"ball": 0.05, "cone": 0.01}  # a one-ray pixel's error allowed (noise units; see fit_marker)
_BACKGROUNDS = {"none": 0, "constant": 0, "plane": 2, "quadratic": 5, "cubic": 9}


def _background_basis(kind: str, rr, cc, centre, half):
    """Columns phi_k (..., k) of the background's polynomial in normalised window coordinates."""
    if kind not in _BACKGROUNDS:
        raise ConecalError(f"unknown background {kind!r}; use one of {sorted(_BACKGROUNDS)}")
    u = (rr - centre[0]) / half[0]
    v = (cc - centre[1]) / half[1]
    if kind == "plane":
        return np.stack([u, v], -1)
    if kind == "quadratic":
        return np.stack([u, v, u * u - 1.0 / 3.0, u * v, v * v - 1.0 / 3.0], -1)
    if kind == "cubic":
        return np.stack([u, v, u * u - 1.0 / 3.0, u * v, v * v - 1.0 / 3.0, u ** 3, u * u * v, u * v * v, v ** 3], -1)
    return np.zeros(u.shape + (0,))


_A16 = np.linspace(0, 2 * np.pi, 16, endpoint=False)
_COS16, _SIN16 = np.cos(_A16), np.sin(_A16)


def _hull_points(marker: Marker, point_mm, source_mm, grow: float = 1.0) -> np.ndarray:
    """Points whose projections' convex hull holds the marker's shadow (its size grown by ``grow``).

    A ball's shadow is bounded by the circle where the cone of rays from the source touches the
    sphere (a 16-gon that circumscribes it); a cone's is the hull of its apex and base disk.
    """
    p = np.asarray(point_mm, dtype=float)
    a = _A16
    out = 1.0 / math.cos(math.pi / 16)  # the 16-gon circumscribes the circle
    if marker.kind == "ball":
        R = grow * marker.radius_mm
        F = np.asarray(source_mm, dtype=float)
        w = p - F
        dist = float(np.linalg.norm(w))
        if dist <= R * 1.001:
            raise ConecalError("the source is inside the ball")
        n = w / dist
        # two unit vectors normal to n (n x e_x, or n x e_y when n is near e_x), n x e1
        e1 = np.array([0.0, n[2], -n[1]]) if abs(n[0]) < 0.9 else np.array([-n[2], 0.0, n[0]])
        e1 /= math.sqrt(float(e1 @ e1))
        e2 = np.array([n[1] * e1[2] - n[2] * e1[1], n[2] * e1[0] - n[0] * e1[2], n[0] * e1[1] - n[1] * e1[0]])
        c = F + w * (1 - (R / dist) ** 2)  # the circle of tangency: centre and radius
        rad = R * math.sqrt(1 - (R / dist) ** 2) * out
        return c + rad * (_COS16[:, None] * e1 + _SIN16[:, None] * e2)
    r = grow * marker.radius_mm * out
    h = grow * marker.height_mm
    base = p + np.stack([r * _COS16, r * _SIN16, -h + 0 * a], 1)
    return np.vstack([p, base])


def fit_window(pose: ViewPose, det: DetectorGrid, marker: Marker, start_rc, depth_fraction: float, *,
               pad: int = 6, fit_size: bool = False):
    """The pixel box (r0, r1, c0, c1) that :func:`fit_marker` fits, clipped to the detector.

    It holds the marker's shadow at its start (grown by 30 % when the size is fitted) and ``pad``
    pixels of background around it. The model is computed on a few more pixels around the box for
    the blur: to hand a worker only a crop of the image, cut it with :func:`fit_crop`.
    Returns None when the box is off the detector.
    """
    F = np.asarray(pose.source_mm, dtype=float)
    p0 = _point_from_uv(pose, det, start_rc, depth_fraction)
    pts = _hull_points(marker, p0, F, 1.3 if fit_size else 1.0)
    # central projection onto the detector plane, then (u, v) -> (row, col)
    O = np.asarray(pose.detector_origin_mm, dtype=float)
    u, v = np.asarray(pose.u_axis, dtype=float), np.asarray(pose.v_axis, dtype=float)
    n = np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])
    d = pts - F
    t = ((O - F) @ n) / (d @ n)
    q = F + t[:, None] * d - O
    rows = det.reference_px[0] - (q @ v) / det.pitch_row
    cols = det.reference_px[1] + (q @ u) / det.pitch_col
    r0, c0 = int(math.floor(rows.min())) - pad, int(math.floor(cols.min())) - pad
    r1, c1 = int(math.ceil(rows.max())) + pad, int(math.ceil(cols.max())) + pad
    nr, nc = det.shape
    box = (max(int(r0), 0), min(int(r1), nr - 1), max(int(c0), 0), min(int(c1), nc - 1))
    if box[0] > box[1] or box[2] > box[3]:
        return None
    return box


def fit_crop(image: np.ndarray, box, origin=(0, 0)):
    """The part of ``image`` that a fit of the pixel ``box`` reads, and its origin (row, col).

    ``fit_marker(crop, ..., origin=origin)`` then gives the same result as with the whole image:
    a small, cheaply pickled input for a process pool.
    """
    r0, r1, c0, c1 = box
    o = (int(origin[0]), int(origin[1]))
    return np.asarray(image)[r0 - o[0]:r1 + 1 - o[0], c0 - o[1]:c1 + 1 - o[1]], (r0, c0)


class _Marker:
    """Chord lengths of one marker's rays and their derivatives (analytic for balls)."""

    def __init__(self, marker: Marker, F):
        self.kind = marker.kind
        self.R0, self.H0 = marker.radius_mm, marker.height_mm
        self.F = F

    def chords(self, d, C, R, H):
        if self.kind == "ball":
            return chord_sphere(self.F, d, C, R)
        return chord_cone(self.F, d, C, R, H)

    def chords_and_derivatives(self, d, C, R, H, V, size_cols, cell):
        """L (N,) and dL (N, k): along the 3-vectors of V (3, kv) then d/d radius_scale (d/d height_scale).

        ``cell`` (N,) is the width of each ray's sub-pixel cell in the object: near a ball's edge
        1/sqrt(disc) is averaged over it (see :func:`_k_model_ball`).
        """
        if self.kind == "ball":
            w = C - self.F
            b = d @ w
            ww = w @ w
            disc = R * R - ww + b * b
            inside = disc > 0
            sq = np.sqrt(np.where(inside, disc, 0.0))
            dlt = R - np.sqrt(np.maximum(ww - b * b, 0.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                near = np.sqrt(2.0 / R) * (np.sqrt(np.maximum(dlt + 0.5 * cell, 0.0))
                                           - np.sqrt(np.maximum(dlt - 0.5 * cell, 0.0))) / cell
                inv = np.where(dlt >= 2.0 * cell, 1.0 / np.sqrt(np.where(inside, disc, 1.0)), near)
            inv = np.where(dlt > -0.5 * cell, inv, 0.0)
            cols = [2.0 * (b[:, None] * (d @ V) - (w @ V)[None, :]) * inv[:, None]]
            if size_cols:
                cols.append((2.0 * R * self.R0 * inv)[:, None])
            return 2.0 * sq, np.hstack(cols)
        # cones: central differences of the exact chord (a thousandth of the marker's radius)
        L = chord_cone(self.F, d, C, R, H)
        out = []
        h = 1e-3 * self.R0
        for v in V.T:
            t = h / max(float(np.linalg.norm(v)), 1e-300)
            out.append((chord_cone(self.F, d, C + t * v, R, H) - chord_cone(self.F, d, C - t * v, R, H)) / (2 * t))
        if size_cols:
            e = 1e-4
            out.append((chord_cone(self.F, d, C, R * (1 + e), H) - chord_cone(self.F, d, C, R * (1 - e), H))
                       / (2 * e * R / self.R0))
            out.append((chord_cone(self.F, d, C, R, H * (1 + e)) - chord_cone(self.F, d, C, R, H * (1 - e)))
                       / (2 * e * H / self.H0))
        return L, np.stack(out, 1)


def _others_chord(F, d, others):
    att = np.zeros(len(d))
    for mk, p in others:
        if mk.kind == "ball":
            att += mk.mu_per_mm * chord_sphere(F, d, np.asarray(p, dtype=float), mk.radius_mm)
        else:
            att += mk.mu_per_mm * chord_cone(F, d, np.asarray(p, dtype=float), mk.radius_mm, mk.height_mm)
    return att


class _ShadowModel:
    """The image model of a window: rays, background basis, blur; model and Jacobian of the parameters.

    Each pixel of the window (and of a margin around it for the blur) has ``level`` x ``level``
    sub-pixel rays at the offsets of :func:`conecal.imaging.render.patch_rays`: ``supersample``
    near an edge, half of it where the transmission is curved, one where it is smooth.
    """

    def __init__(self, pose, det, marker, box, margin, supersample, background, others, blur_px, size_cols,
                 depth, engine="auto"):
        self.engine = _engine(engine)
        self.pose, self.det, self.marker = pose, det, marker
        self.F = np.asarray(pose.source_mm, dtype=float)
        self.mk = _Marker(marker, self.F)
        r0, r1, c0, c1 = box
        self.box, self.margin = box, margin
        self.rows = np.arange(r0 - margin, r1 + margin + 1, dtype=float)
        self.cols = np.arange(c0 - margin, c1 + margin + 1, dtype=float)
        self.shape = (len(self.rows), len(self.cols))
        self.ss = int(supersample)
        u, v = np.asarray(pose.u_axis, dtype=float), np.asarray(pose.v_axis, dtype=float)
        self.er = -det.pitch_row * v  # 3D step of one row
        self.ec = det.pitch_col * u  # of one column
        self.Q00 = (np.asarray(pose.detector_origin_mm, dtype=float) - det.reference_px[1] * self.ec
                    - det.reference_px[0] * self.er)  # pixel (0, 0)
        rr, cc = np.meshgrid(self.rows, self.cols, indexing="ij")
        centre = ((r0 + r1) / 2, (c0 + c1) / 2)
        half = (max((r1 - r0) / 2, 1.0), max((c1 - c0) / 2, 1.0))
        self.phi = np.ascontiguousarray(
            _background_basis(background, rr, cc, centre, half).reshape(rr.size, _BACKGROUNDS[background]))
        self.others = list(others)
        self.blur = blur_px
        self.size_cols = size_cols
        self.one_scale = size_cols == "scale"  # a cone's radius and height by one factor
        # a pixel's width in the object at the marker (for the derivatives at a ball's edge)
        self.cell = min(det.pitch_row, det.pitch_col) * abs(depth)
        self.level = None
        self._kernels = {}
        kinds = [0 if mk.kind == "ball" else 1 for mk, _ in self.others]
        self._oth = (np.array(kinds, dtype=np.int64), np.array([p for _, p in self.others], dtype=float).reshape(-1, 3),
                     np.array([mk.radius_mm for mk, _ in self.others], dtype=float),
                     np.array([mk.height_mm for mk, _ in self.others], dtype=float),
                     np.array([mk.mu_per_mm for mk, _ in self.others], dtype=float))

    # rays ----------------------------------------------------------------------------------------
    def _dirs(self, r, c):
        Q = self.Q00 + r[:, None] * self.er + c[:, None] * self.ec
        d = Q - self.F
        return d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]

    def _attenuation(self, r, c, C, R, H, with_marker=True):
        """mu L of the rays through detector positions (r, c): the fitted marker (optionally) and the others."""
        kinds, pts, Rs, Hs, mus = self._oth
        if with_marker:
            kinds = np.append(kinds, 0 if self.marker.kind == "ball" else 1)
            pts = np.vstack([pts, np.asarray(C, dtype=float)[None]])
            Rs, Hs, mus = np.append(Rs, R), np.append(Hs, H), np.append(mus, self.marker.mu_per_mm)
        if self.engine == "numba":
            out = np.empty(r.size)
            _k_attenuation(np.ascontiguousarray(r), np.ascontiguousarray(c), self.Q00, self.er, self.ec, self.F,
                           kinds, pts, Rs, Hs, mus, out)
            return out
        d = self._dirs(r, c)
        others = [(Marker("ball" if k == 0 else "cone", Ri, Hi, mi), p) for k, p, Ri, Hi, mi in
                  zip(kinds, pts, Rs, Hs, mus)]
        return _others_chord(self.F, d, others)

    def levels(self, C, R, H, tol, grow):
        """Sub-pixel rays per side for every pixel at this marker position (see :func:`_k_levels`)."""
        kinds, pts, Rs, Hs, mus = self._oth
        cone = self.marker.kind == "cone"
        C = np.asarray(C, dtype=float)
        if self.engine == "numba":
            return _k_levels(self.rows, self.cols, self.Q00, self.er, self.ec, self.F, kinds, pts, Rs, Hs, mus,
                             cone, C, float(R), float(H), float(self.marker.mu_per_mm), float(grow), float(tol),
                             self.ss)
        nr, nc = self.shape
        rk = np.concatenate([self.rows - 0.5, [self.rows[-1] + 0.5]])
        ck = np.concatenate([self.cols - 0.5, [self.cols[-1] + 0.5]])
        rr, cc = np.meshgrid(rk, ck, indexing="ij")
        rm, cm = np.meshgrid(self.rows, self.cols, indexing="ij")
        r = np.concatenate([rr.ravel(), rm.ravel()])
        c = np.concatenate([cc.ravel(), cm.ravel()])
        oth = self._attenuation(r, c, None, 0.0, 0.0, with_marker=False)
        d = self._dirs(r, c)
        L = self.mk.chords(d, C, R, H)
        if grow > 0:
            up = np.array([0.0, 0.0, grow]) if cone else np.zeros(3)
            Lg = self.mk.chords(d, C + up, R + grow, H + 2 * grow)
            Ls = self.mk.chords(d, C - up, max(R - grow, 1e-9 * R), max(H - 2 * grow, 1e-9 * H))
        else:
            Lg = Ls = L
        att = oth + self.marker.mu_per_mm * L
        in_g = (oth > 0) | (Lg > 0)
        in_s = (oth > 0) | (Ls > 0)
        T = np.exp(-att)
        nk = rr.size

        def split(v):
            k = v[:nk].reshape(nr + 1, nc + 1)
            return (k[:-1, :-1], k[:-1, 1:], k[1:, :-1], k[1:, 1:], v[nk:].reshape(nr, nc))

        g5, s5, t5 = split(in_g), split(in_s), split(T)
        any_g = np.any(g5, axis=0)
        crossing = any_g & ~np.all(s5, axis=0)
        e = np.abs(t5[4] - 0.25 * (t5[0] + t5[1] + t5[2] + t5[3]))
        half = max(self.ss // 2, 1)
        lev = np.where(crossing | (e > 4 * tol), self.ss, np.where(e > tol, half, 1))
        near = ndimage.binary_dilation(any_g, structure=np.ones((3, 3), dtype=bool))
        return np.where(near, lev, 0)

    def set_rays(self, level):
        """The rays of the pixels at these levels, grouped by pixel (``starts``)."""
        self.level = level
        self._fused = None
        # the core: the pixels with rays, and twice the margin around them (the blur's input)
        on_r, on_c = np.nonzero(level > 0)
        nr, nc = self.shape
        m = self.margin
        if on_r.size:
            i0, i1 = max(on_r.min() - 2 * m, 0), min(on_r.max() + 1 + 2 * m, nr)
            j0, j1 = max(on_c.min() - 2 * m, 0), min(on_c.max() + 1 + 2 * m, nc)
            self.core = (int(i0), int(i1), int(j0), int(j1)) if (i1 - i0 > 2 * m and j1 - j0 > 2 * m) else None
        else:
            self.core = None
        lev = level.ravel()
        cnt = lev * lev
        self.empty = np.nonzero(cnt == 0)[0]  # pixels without rays: T = 1 (no shadow reaches them)
        self.nonempty = np.nonzero(cnt > 0)[0]
        if self.engine == "numba":
            N = int(cnt.sum())
            self.r, self.c, self.w = np.empty(N), np.empty(N), np.empty(N)
            self.starts = np.empty(lev.size + 1, dtype=np.int64)
            _k_rays(np.ascontiguousarray(level, dtype=np.int64), self.rows, self.cols, self.r, self.c, self.w,
                    self.starts)
            self.n_rays, self.d = N, None
            self.T_others = (np.exp(-self._attenuation(self.r, self.c, None, 0.0, 0.0, with_marker=False))
                             if self.others else None)
            self._ones = np.ones(N)
            return
        rm, cm = np.meshgrid(self.rows, self.cols, indexing="ij")
        starts = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
        N = int(starts[-1])
        r = np.empty(N)
        c = np.empty(N)
        w = np.empty(N)
        for n in np.unique(lev[lev > 0]):
            sel = np.nonzero(lev == n)[0]
            off = (np.arange(n) + 0.5) / n - 0.5
            dr, dc = np.repeat(off, n), np.tile(off, n)
            pos = starts[sel][:, None] + np.arange(n * n)[None, :]
            r[pos] = rm.ravel()[sel][:, None] + dr[None, :]
            c[pos] = cm.ravel()[sel][:, None] + dc[None, :]
            w[pos] = 1.0 / (n * n)
        self.r, self.c, self.w, self.starts, self.n_rays = r, c, w, starts, N
        self.d = self._dirs(r, c) if self.engine == "numpy" else None
        self.T_others = (np.exp(-self._attenuation(r, c, None, 0.0, 0.0, with_marker=False)) if self.others
                         else None)
        self._ones = np.ones(N)

    # model ---------------------------------------------------------------------------------------
    def _state(self, x, idx):
        """The marker's point, sizes and the derivative directions V of the parameters x."""
        row, col, s, ms = x[0], x[1], x[2], x[3]
        ball = self.marker.kind == "ball"
        rs = abs(x[idx["radius_scale"]]) if "radius_scale" in idx else 1.0
        hs = abs(x[idx["height_scale"]]) if "height_scale" in idx else (rs if ball or self.one_scale else 1.0)
        Qc = self.Q00 + row * self.er + col * self.ec
        V = np.empty((3, 3))
        V[:, 0] = s * self.er
        V[:, 1] = s * self.ec
        V[:, 2] = Qc - self.F
        return self.F + s * (Qc - self.F), self.mk.R0 * rs, self.mk.H0 * hs, V, self.marker.mu_per_mm * abs(ms)

    def _window(self, x, idx, base):
        """A (k, n_pix_ext): the model I0 b <T> and its derivatives before the blur (see _k_model_ball)."""
        C, R, H, V, mu = self._state(x, idx)
        sgn = 1.0 if x[3] >= 0 else -1.0
        ball = self.marker.kind == "ball"
        n_size = (1 if ball else 2) if self.size_cols else 0
        kmu = 4 + n_size
        if self.engine == "numba":
            A = np.empty((kmu + 1, self.starts.size - 1))
            T_oth = self.T_others if self.T_others is not None else self._ones
            if ball:
                _k_model_ball(self.r, self.c, self.w, self.starts, T_oth, self.Q00, self.er, self.ec, self.F, C, R,
                              self.mk.R0, V, mu, self.marker.mu_per_mm, sgn, n_size, self.cell, base, A)
            else:
                _k_model_cone(self.r, self.c, self.w, self.starts, T_oth, self.Q00, self.er, self.ec, self.F, C, R,
                              H, self.mk.R0, self.mk.H0, V, mu, self.marker.mu_per_mm, sgn, n_size,
                              1e-3 * self.mk.R0, base, A)
            return A
        L, dL = self.mk.chords_and_derivatives(self.d, C, R, H, V, self.size_cols, self.cell * np.sqrt(self.w))
        T = np.exp(-mu * L)
        if self.T_others is not None:
            T = T * self.T_others
        Tw = T * self.w
        cols = np.column_stack([Tw, -mu * Tw[:, None] * dL, -self.marker.mu_per_mm * L * Tw])
        P = np.zeros((self.starts.size - 1, cols.shape[1]))
        P[self.empty, 0] = 1.0
        if self.nonempty.size:
            P[self.nonempty] = np.add.reduceat(cols, self.starts[self.nonempty], axis=0)
        A = np.ascontiguousarray((base[:, None] * P).T)
        A[kmu] *= sgn
        return A

    def _blur(self, A, sigma):
        """Gaussian blur (scipy's kernel, truncated at 4 sigma) of (k, nr, nc), cropped by the margin."""
        m = self.margin
        if sigma <= 0:
            return A[:, m:A.shape[1] - m, m:A.shape[2] - m]
        if self.engine == "numba":
            kern = self._kernels.get(sigma)
            if kern is None:
                rad = int(4.0 * sigma + 0.5)
                if rad > m:
                    raise ConecalError(f"blur {sigma} px is too wide for the window's margin of {m} px")
                x = np.arange(-rad, rad + 1)
                kern = np.exp(-0.5 / (sigma * sigma) * x * x)
                kern /= kern.sum()
                self._kernels[sigma] = kern
            out = np.empty((A.shape[0], A.shape[1] - 2 * m, A.shape[2] - 2 * m))
            _k_blur(np.ascontiguousarray(A), kern, m, out)
            return out
        A = gaussian_filter(A, (0, sigma, sigma), mode="nearest")
        return A[:, m:A.shape[1] - m, m:A.shape[2] - m]

    def _core(self, x, idx):
        """(blurred core (k, ., .), base of the box, blur sigma) at x; core None when no shadow is near."""
        a = x[idx["bg"]]
        base = x[4] * np.exp(-(self.phi @ a)) if a.size else np.full(self.phi.shape[0], float(x[4]))
        nr, nc = self.shape
        m = self.margin
        base_box = np.ascontiguousarray(base.reshape(nr, nc)[m:nr - m, m:nc - m]).ravel()
        b = self.blur if self.blur is not None else min(abs(x[idx["blur"]]), 2.0)
        if self.core is None:
            return None, base_box, b, None
        A = self._window(x, idx, base)
        i0, i1, j0, j1 = self.core
        Ac = A.reshape(A.shape[0], nr, nc)[:, i0:i1, j0:j1]
        return self._blur(Ac, b), base_box, b, Ac

    def _rowcol(self, idx, npar):
        """Parameter column of each row of the window's A (-1: none; the model row 0)."""
        n_size = (1 if self.marker.kind == "ball" else 2) if self.size_cols else 0
        rowcol = np.full(5 + n_size, -1, dtype=np.int64)
        rowcol[1:4] = (0, 1, 2)
        if n_size:
            rowcol[4] = idx["radius_scale"]
            if n_size == 2:
                rowcol[5] = idx["radius_scale"] if self.one_scale else idx["height_scale"]
        rowcol[4 + n_size] = 3
        return rowcol

    def residuals(self, x, idx, obs):
        """Pearson residuals (o - m) / sqrt(m) of the box and their Jacobian (n_pix, n_params)."""
        if self.engine != "numba" or self.blur is None:
            mdl, J = self.evaluate(x, idx)
            o = obs.ravel()
            mm = np.maximum(mdl, 1.0)
            sq = np.sqrt(mm)
            r = (o - mdl) / sq
            # d/dm of (o - m) / sqrt(m) = -(o + m) / (2 m^1.5)
            fac = np.where(mdl > 1.0, -(o + mdl) / (2.0 * mm * sq), -1.0 / sq)
            return r, J * fac[:, None]
        Mc, base_box, _, _ = self._core(x, idx)
        if self._fused is None or self._fused[0] != len(x):
            nr, nc = self.shape
            m = self.margin
            nbg = self.phi.shape[1]
            phi_box = np.ascontiguousarray(self.phi.reshape(nr, nc, nbg)[m:nr - m, m:nc - m].reshape(
                (nr - 2 * m) * (nc - 2 * m), nbg))
            self._fused = (len(x), self._rowcol(idx, len(x)), phi_box)
        _, rowcol, phi_box = self._fused
        colsign = np.ones(len(x))
        for name in ("radius_scale", "height_scale"):
            if name in idx and x[idx[name]] < 0:
                colsign[idx[name]] = -1.0
        if Mc is None:
            Mc, i0, j0 = np.zeros((rowcol.size, 0, 0)), 0, 0
        else:
            i0, j0 = self.core[0], self.core[2]
        r = np.empty(obs.size)
        J = np.empty((obs.size, len(x)))
        nbg = phi_box.shape[1]
        io = idx.get("offset")
        off = np.ascontiguousarray(x[io], dtype=float) if io is not None else np.zeros(1)
        _k_residuals(Mc, i0, j0, base_box, phi_box, np.ascontiguousarray(obs), float(x[4]), rowcol, colsign, 4,
                     5 if nbg else 0, off, int(io[0]) if io is not None else -1, r, J)
        return r, J

    def _additive(self, x, idx):
        """The additive part (a constant, or a plane in the window's u, v) of each box pixel, in I0."""
        io = idx["offset"]
        a = np.full(self.phi.shape[0], float(x[io[0]]))
        if io.size == 3:
            a = a + x[io[1]] * self.phi[:, 0] + x[io[2]] * self.phi[:, 1]
        nr, nc = self.shape
        m = self.margin
        return a.reshape(nr, nc)[m:nr - m, m:nc - m].ravel()

    def evaluate(self, x, idx, want_jac=True):
        """Model of the box (flattened) and, unless want_jac is False, its Jacobian (n_pix, n_params).

        Outside the core (farther than the blur from every pixel with rays) the model is I0 b;
        the background's derivatives are -phi_k m (see :func:`_k_residuals`); a fitted
        ``offset`` adds offset I0 to every pixel.
        """
        Mc, base_box, b, Ac = self._core(x, idx)
        nr, nc = self.shape
        m = self.margin
        nbr, nbc = nr - 2 * m, nc - 2 * m
        shadow = base_box.reshape(nbr, nbc).copy()
        if Mc is not None:
            i0, j0 = self.core[0], self.core[2]
            shadow[i0:i0 + Mc.shape[1], j0:j0 + Mc.shape[2]] = Mc[0]
        shadow = shadow.ravel()
        model = shadow + x[4] * self._additive(x, idx) if "offset" in idx else shadow
        if not want_jac:
            return model, None
        J = np.zeros((len(x), nbr, nbc))
        if Mc is not None:
            sl = (slice(i0, i0 + Mc.shape[1]), slice(j0, j0 + Mc.shape[2]))
            for k, c in enumerate(self._rowcol(idx, len(x))):
                if c >= 0:
                    J[c][sl] += Mc[k]
            if "blur" in idx:
                h = 1e-3
                lo = max(b - h, 0.0)
                J[idx["blur"]][sl] = ((self._blur(Ac[:1], b + h) - self._blur(Ac[:1], lo))[0] / (b + h - lo)
                                      * (1.0 if x[idx["blur"]] >= 0 else -1.0))
        J = J.reshape(len(x), -1)
        for name in ("radius_scale", "height_scale"):
            if name in idx and x[idx[name]] < 0:
                J[idx[name]] *= -1.0
        J[4] = model / x[4]
        nbg = self.phi.shape[1]
        if "offset" in idx:
            io = idx["offset"]
            J[io[0]] = x[4]
            if io.size == 3:
                phi_box = self.phi.reshape(nr, nc, nbg)[m:nr - m, m:nc - m].reshape(-1, nbg)
                J[io[1]] = x[4] * phi_box[:, 0]
                J[io[2]] = x[4] * phi_box[:, 1]
        if nbg:
            phi_box = self.phi.reshape(nr, nc, nbg)[m:nr - m, m:nc - m].reshape(-1, nbg)
            J[idx["bg"]] = -phi_box.T * shadow
        return model, J.T


def _levenberg_marquardt(fun, x0, free, max_iter=30, tol=1e-2):
    """Solve J' r = 0 over the free parameters; fun(x) -> (r, J) with J of all parameters.

    Far from the solution (a Gauss-Newton step longer than one standard deviation,
    dx' J'J dx > 1) the steps are damped and must lower |r|^2 (Levenberg-Marquardt); near it
    plain Gauss-Newton steps are taken. J is the smooth derivative of the pixels' means (see
    :func:`_k_model_ball`), not the derivative of the point rays: its root differs from the
    least-squares minimum of the point-sampled model by a fraction of a standard deviation and is
    the estimator (an unbiased estimating equation, as E r = 0 at the truth). Converged when the
    step is below sqrt(tol) standard deviations; that last step is taken without a new evaluation.
    Returns (x, r, H, nfev, converged) with H = J'J of the free parameters at the last evaluation.
    """
    x = x0.copy()
    all_free = bool(free.all())
    r, J = fun(x)
    cost = float(r @ r)
    lam = 1e-3
    nfev = 1
    for _ in range(max_iter):
        Jf = J if all_free else J[:, free]
        H = Jf.T @ Jf
        g = Jf.T @ r
        try:
            gn = np.linalg.solve(H, -g)
            size_gn = float(-(gn @ g))  # gn' H gn
        except np.linalg.LinAlgError:
            gn, size_gn = None, np.inf
        if size_gn < tol:
            x = x.copy()
            x[free] += gn
            return x, r, H, nfev, True
        if size_gn <= 1.0:  # near the solution: Gauss-Newton
            x = x.copy()
            x[free] += gn
            r, J = fun(x)
            nfev += 1
            cost = float(r @ r)
            continue
        dg = np.diag(H).copy()
        dg[dg <= 0] = 1.0
        while True:
            try:
                dx = -np.linalg.solve(H + lam * np.diag(dg), g)
            except np.linalg.LinAlgError:
                dx = None
            if dx is not None:
                xn = x.copy()
                xn[free] += dx
                rn, Jn = fun(xn)
                nfev += 1
                cn = float(rn @ rn)
                if np.isfinite(cn) and cn <= cost:
                    break
            lam *= 10
            if lam > 1e6:
                return x, r, H, nfev, False
        x, r, J, cost = xn, rn, Jn, cn
        lam = max(lam / 10, 1e-6)
    Jf = J if all_free else J[:, free]
    return x, r, Jf.T @ Jf, nfev, False


def _start_background(obs, phi_box, ring):
    """I0 and background coefficients from the window's border pixels (log-linear least squares)."""
    o = obs.ravel()
    sel = ring.ravel() & (o > 0)
    if sel.sum() < phi_box.shape[1] + 3:
        return None
    A = np.empty((int(sel.sum()), phi_box.shape[1] + 1))
    A[:, 0] = 1.0
    A[:, 1:] = -phi_box[sel]
    try:
        coef = np.linalg.solve(A.T @ A, A.T @ np.log(o[sel]))
    except np.linalg.LinAlgError:
        return None
    return float(np.exp(coef[0])), coef[1:]


def fit_marker(image: np.ndarray, I0: float, pose: ViewPose, det: DetectorGrid, marker: Marker, start_rc,
               depth_fraction: float, *, blur_px: float | None = 0.5, supersample: int = 4, pad: int = 6,
               fit_depth: bool = True, fit_size: bool | str = False, others=(), background: str = "quadratic",
               adaptive: bool = True, smooth_tol: float | None = None, max_iter: int = 30, origin=(0, 0),
               offset: bool | str = False, engine: str = "auto") -> Localisation:
    """Fit the exact shadow model of a marker to the grey values around it.

    Parameters
    ----------
    image : ndarray
        Raw intensities (dark subtracted; flat-normalised images times I0 are fine): the whole
        image, or a crop of it whose first pixel is detector pixel ``origin`` (see :func:`fit_crop`).
    I0 : float
        Unattenuated intensity (fitted as well; the start comes from the window's border).
    pose : ViewPose
        The view's source and detector (from a first calibration), in any frame in which the
        cone's axis is +z.
    det : DetectorGrid
    marker : Marker
    start_rc : (row, col)
        Starting position of the calibration point's projection.
    depth_fraction : float
        Starting value of s in point = F + s (Q - F) (1 / magnification).
    blur_px : float or None
        Detector blur (Gaussian sigma, px); None fits it.
    supersample : int
        Sub-pixel rays per side in the pixels near an edge of a shadow (the simulator's default 4).
    pad : int
        Pixels of background around the shadow in the fitted window (:func:`fit_window`).
    fit_depth : bool
        Fit the depth s (else hold it at ``depth_fraction``).
    fit_size : {False, True, "scale"}
        Marker size unknown: fit the ball radius (cone base radius and height apart; "scale":
        both by one factor, the cone's shape known) and hold the depth at ``depth_fraction``
        (size and depth are nearly interchangeable in a shadow). A cone's height free costs a
        factor 2.5 in the apex's bound along its axis; one scale costs nothing
        (``benchmarks/bench_images.py``).
    others : list of (Marker, point_mm)
        Neighbouring markers whose shadows reach into the window (modelled, not fitted).
    background : {"quadratic", "plane", "cubic", "none"}
        The window's background b(r, c) = exp(-polynomial) (a polynomial in attenuation) that
        multiplies I0: "quadratic" (5 parameters, the default), "plane" (a gradient, 2), "cubic"
        (9: for a ball near the edge of a plastic holder's shadow; 20-35 % less precise), "none"
        (a flat I0 only). Real markers sit in a holder whose smooth attenuation would bias the
        centre of a flat-background fit (a 20 % gradient over the window: 1.5 px).
    adaptive : bool
        Supersample only the pixels near an edge (where the transmission is not smooth to within
        ``smooth_tol`` of the pixel's Poisson noise at I0); False supersamples every pixel, as
        does any fit of the size.
    smooth_tol : float or None
        Largest error of a pixel's one-ray mean allowed, in units of its noise (about); None:
        0.05 for balls, 0.01 for cones. The error is systematic: over the hundreds of pixels of
        a cone's shadow 0.05 biased the apex along the axis by 0.005-0.01 px on images the model
        did not make (``benchmarks/bench_images.py``).
    max_iter : int
        Gauss-Newton iterations at most.
    origin : (row, col)
        Detector pixel of ``image[0, 0]`` when ``image`` is a crop.
    offset : {False, True, "plane"}
        Fit an additive intensity on every pixel of the window: I0 offset0 (True), or
        I0 (offset0 + offset1 u + offset2 v), u and v the window's normalised coordinates
        ("plane"). Scatter fills the shadow in, which no multiplicative background can model
        (5 % of the open beam moved a cone's apex by 0.09 px; ``benchmarks/bench_images.py``
        has what each choice does with scatter and with a PSF's tails).
    engine : {"auto", "numba", "numpy"}
        The model's kernels: compiled by numba (cached on disk after the first compilation), or
        plain numpy (slower; the reference).

    Returns
    -------
    Localisation
        Position (row, col), its standard deviation (from the covariance scaled by the reduced
        chi-square), flags; ``info`` holds the other parameters (depth, mu_scale, I0, the
        background coefficients ``bg``, blur, sizes), ``chi2_reduced``, ``nfev`` and ``n_rays``.

    Notes
    -----
    The free parameters are the position, the depth (unless ``fit_size``), the attenuation
    scale, I0, the background coefficients, and optionally the blur and the size. Derivatives
    are analytic for balls and central differences of the chord for cones; one evaluation of
    the model gives all columns of the Jacobian.
    """
    if background not in _BACKGROUNDS:
        raise ConecalError(f"unknown background {background!r}; use one of {sorted(_BACKGROUNDS)}")
    box = fit_window(pose, det, marker, start_rc, depth_fraction, pad=pad, fit_size=fit_size)
    if box is None:
        raise ConecalError("the marker's shadow is off the detector")
    obs = _window_values(image, origin, box)
    margin = int(math.ceil(4 * blur_px)) + 1 if blur_px is not None else 9  # a fitted blur up to 2 px
    size_cols = _size_columns(fit_size, marker)
    model = _ShadowModel(pose, det, marker, box, margin, supersample, background, others, blur_px, size_cols,
                         depth_fraction, engine)
    nbg = _BACKGROUNDS[background]
    idx, x0 = _start_parameters(start_rc, depth_fraction, I0, nbg, blur_px, fit_size, marker, offset)
    _start_background_from_border(x0, idx, model, obs, margin, nbg, pad)
    free = np.ones(x0.size, dtype=bool)
    if not fit_depth or fit_size:
        free[idx["depth"]] = False
    if smooth_tol is None:
        smooth_tol = _SMOOTH_TOL[marker.kind]
    tol = smooth_tol * 3.0 / math.sqrt(max(float(x0[4]), 1.0))  # |T(centre) - mean T(corners)| ~ 3x the error
    # a size fitted may grow the shadow far beyond the rays' margin (a cone 10 % larger than
    # declared made the adaptive fit diverge): every pixel is supersampled then
    adaptive = adaptive and not fit_size
    shape = _FittedShape(pose, det, marker, model, idx, adaptive, supersample)
    x, r, H, nfev, ok = _fit_with_ray_updates(model, shape, lambda x: model.residuals(x, idx, obs), x0, free,
                                             tol, max_iter, adaptive)
    dof = max(r.size - int(free.sum()), 1)
    chi2 = float((r @ r) / dof)
    counts = x[4] >= 50  # Poisson counts: chi-square about 1 for a good fit
    try:
        cov = np.linalg.inv(H) * (max(chi2, 1.0) if counts else chi2)
        std = (math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1]))
    except (np.linalg.LinAlgError, ValueError):
        std = (float("nan"), float("nan"))
    flags = _fit_flags(box, det, chi2, counts, x, start_rc, ok)
    info = {n: float(x[i]) for n, i in idx.items() if n not in ("row", "col", "bg", "offset") and not n.startswith("bg")}
    info["bg"] = [float(v) for v in x[idx["bg"]]]
    info.update(chi2_reduced=chi2, nfev=int(nfev), n_rays=int(model.n_rays), window=tuple(int(b) for b in box))
    return Localisation(row=float(x[0]), col=float(x[1]), std_px=std, flags=flags, method=f"{marker.kind} model fit",
                        info=info)


def _window_values(image, origin, box):
    """The grey values of the fit's window, from the whole image or a crop at detector pixel ``origin``."""
    r0, r1, c0, c1 = box
    o = (int(origin[0]), int(origin[1]))
    img = np.asarray(image)
    if r0 < o[0] or c0 < o[1] or r1 - o[0] >= img.shape[0] or c1 - o[1] >= img.shape[1]:
        raise ConecalError(f"the image crop at {o} of shape {img.shape} does not hold the fit's window {box}")
    return np.asarray(img[r0 - o[0]:r1 + 1 - o[0], c0 - o[1]:c1 + 1 - o[1]], dtype=float)


def _size_columns(fit_size, marker):
    """The model's size columns: False, True (each size), or "scale" (a cone's two sizes by one factor)."""
    if fit_size not in (False, True, "scale"):
        raise ConecalError(f"fit_size must be False, True or 'scale', not {fit_size!r}")
    return fit_size if fit_size == "scale" and marker.kind == "cone" else bool(fit_size)


def _start_parameters(start_rc, depth_fraction, I0, nbg, blur_px, fit_size, marker, offset=False):
    """Index of each fitted parameter by name (``"bg"``: the background's), and the start vector."""
    names = ["row", "col", "depth", "mu_scale", "I0"]
    names += [f"bg{k}" for k in range(nbg)]
    x0 = [start_rc[0], start_rc[1], depth_fraction, 1.0, float(I0)] + [0.0] * nbg
    if blur_px is None:
        names.append("blur")
        x0.append(0.5)
    if fit_size:
        names.append("radius_scale")
        x0.append(1.0)
        if marker.kind == "cone" and fit_size != "scale":
            names.append("height_scale")
            x0.append(1.0)
    if offset not in (False, True, "constant", "plane") or (offset == "plane" and nbg < 2):
        raise ConecalError(f"offset must be False, True (a constant) or 'plane' (with a background of at least a "
                           f"plane), not {offset!r}")
    n_off = 3 if offset == "plane" else (1 if offset else 0)
    names += [f"offset{k}" for k in range(n_off)]
    x0 += [0.0] * n_off
    idx = {n: i for i, n in enumerate(names)}
    if n_off:
        idx["offset"] = np.arange(len(names) - n_off, len(names))
    idx["bg"] = np.arange(5, 5 + nbg)
    return idx, np.array(x0, dtype=float)


def _start_background_from_border(x0, idx, model, obs, margin, nbg, pad):
    """Set the start of I0 and of the background in ``x0`` from the window's border (outside every shadow)."""
    m = margin
    phi_box = model.phi.reshape(model.shape + (nbg,))[m:m + obs.shape[0], m:m + obs.shape[1]].reshape(obs.size, nbg)
    ring = np.zeros(obs.shape, dtype=bool)
    k = max(min(pad, 3), 1)
    ring[:k], ring[-k:], ring[:, :k], ring[:, -k:] = True, True, True, True
    st = _start_background(obs, phi_box, ring)
    if st is not None and math.isfinite(st[0]) and st[0] > 0:
        x0[4] = st[0]
        x0[idx["bg"]] = st[1]


class _FittedShape:
    """The fitted marker at a parameter vector: its point and size, shadow size, ray levels."""

    def __init__(self, pose, det, marker, model, idx, adaptive, supersample):
        self.pose, self.det, self.marker, self.model, self.idx = pose, det, marker, model, idx
        self.adaptive, self.supersample = adaptive, supersample

    def state(self, x):
        """The marker's point (mm), radius and height at ``x``."""
        idx, marker = self.idx, self.marker
        rs = abs(x[idx["radius_scale"]]) if "radius_scale" in idx else 1.0
        hs = abs(x[idx["height_scale"]]) if "height_scale" in idx else (
            rs if marker.kind == "ball" or self.model.one_scale else 1.0)
        return _point_from_uv(self.pose, self.det, (x[0], x[1]), x[2]), marker.radius_mm * rs, marker.height_mm * hs

    def levels(self, x, tol_, grow_px):
        """Sub-pixel rays per side of every pixel at ``x`` (all ``supersample`` when not adaptive)."""
        if not self.adaptive:
            return np.full(self.model.shape, int(self.supersample))
        C, R, H = self.state(x)
        return self.model.levels(C, R, H, tol_, grow_px * self.model.cell)

    def size_px(self, x):
        """The shadow's size (radius, or the larger of radius and height) in pixels at ``x``."""
        _, R, H = self.state(x)
        det = self.det
        return (R if self.marker.kind == "ball" else max(R, H)) / (abs(x[2]) * min(det.pitch_row, det.pitch_col))


def _fit_with_ray_updates(model, shape, fun, x0, free, tol, max_iter, adaptive):
    """Levenberg-Marquardt fits, the sub-pixel rays set again (up to twice) when the shadow moved
    or grew out of them; returns x, residuals, H, evaluations, converged."""
    model.set_rays(shape.levels(x0, tol, _GROW_PX))
    x = x_rays = x0
    nfev = 0
    for _ in range(3):
        x, r, H, n, ok = _levenberg_marquardt(fun, x, free, max_iter=max_iter, tol=_LM_TOL)
        nfev += n
        # the shadow may have moved or grown out of its sub-pixel rays (their margin is _GROW_PX):
        # check, refit
        moved = math.hypot(x[0] - x_rays[0], x[1] - x_rays[1]) + abs(shape.size_px(x) - shape.size_px(x_rays))
        if adaptive is False or moved < 0.8 * _GROW_PX:
            break
        need = shape.levels(x, 2 * tol, 0.0)
        if not np.any(need > model.level):
            break
        model.set_rays(np.maximum(shape.levels(x, tol, _GROW_PX), model.level))
        x_rays = x
    return x, r, H, nfev, ok


def _fit_flags(box, det, chi2, counts, x, start_rc, ok):
    """The flags of a fit: the window's, a poor fit, a far move, no convergence."""
    flags = _flags_for_box(box, det.shape)
    if counts and chi2 > 2.0:
        flags.append(f"poor fit (reduced chi-square {chi2:.1f})")
    if abs(x[0] - start_rc[0]) > 5 or abs(x[1] - start_rc[1]) > 5:
        flags.append("the fit moved far from its start")
    if not ok:
        flags.append("the fit did not converge")
    return flags


def fit_markers(image: np.ndarray, I0: float, pose: ViewPose, det: DetectorGrid, jobs, *, on_error: str = "raise",
                **options) -> list:
    """Fit several markers of one image: :func:`fit_marker` for each job.

    Parameters
    ----------
    image, I0, pose, det
        As in :func:`fit_marker`, shared by the jobs.
    jobs : iterable of dict
        Each with ``marker``, ``start_rc``, ``depth_fraction`` and optionally ``others`` and any
        keyword option of :func:`fit_marker` for that marker alone.
    on_error : {"raise", "return"}
        On a :class:`ConecalError`, raise it, or put the exception in the result's place.
    **options
        Keyword options of :func:`fit_marker` for every job.

    Returns
    -------
    list of Localisation (or ConecalError with ``on_error="return"``), in the order of the jobs.

    Notes
    -----
    Every argument is a small picklable value (dataclasses, arrays, tuples), so a process pool
    can run one image per task, e.g. ``pool.submit(fit_markers, image, I0, pose, det, jobs)``;
    to send less than a whole image, cut each marker's window with :func:`fit_window` and
    :func:`fit_crop` and pass ``origin``.
    """
    out = []
    for job in jobs:
        job = dict(job)
        kw = {**options, **{k: v for k, v in job.items() if k not in ("marker", "start_rc", "depth_fraction")}}
        try:
            out.append(fit_marker(image, I0, pose, det, job["marker"], job["start_rc"], job["depth_fraction"], **kw))
        except ConecalError as exc:
            if on_error != "return":
                raise
            out.append(exc)
    return out


def marker_crlb(pose: ViewPose, det: DetectorGrid, marker: Marker, point_mm, I0: float, *, blur_px: float = 0.5,
                supersample: int = 4, pad: int = 6, background: str = "quadratic", others=(), fit_blur: bool = False,
                fit_size: bool | str = False, offset: bool | str = False, engine: str = "auto") -> dict:
    """Cramer-Rao bound (px) of the projected marker position under Poisson noise.

    Parameters
    ----------
    pose, det, marker
        As in :func:`fit_marker`.
    point_mm : array_like of shape (3,)
        The marker's true point.
    I0 : float
        Unattenuated counts per pixel.
    blur_px, supersample, pad, background, others
        The image model and window of :func:`fit_marker` (every pixel supersampled here); with
        ``background="none"`` the bound of a known flat background.
    fit_blur, fit_size, offset
        The bound when the blur (``blur_px=None`` in :func:`fit_marker`; its true value
        ``blur_px``), the marker's size (``fit_size`` True or "scale": the depth held) or an
        additive offset (``offset`` of :func:`fit_marker`, true value 0) is estimated too.

    Returns
    -------
    dict
        ``{"row_px", "col_px", "radial_px"}`` standard deviations. Nuisance parameters (depth,
        attenuation scale, I0, background) are estimated jointly, as in :func:`fit_marker`.
    """
    pt = np.asarray(point_mm, dtype=float)
    rc = det.uv_to_px(pose.project(pt[None])[0])
    F = pose.source_mm
    Q = det.pixel_position(pose, rc[0], rc[1])
    s = float(np.linalg.norm(pt - F) / np.linalg.norm(Q - F))
    box = fit_window(pose, det, marker, rc, s, pad=pad)
    if box is None:
        raise ConecalError("the marker's shadow is off the detector")
    nbg = _BACKGROUNDS.get(background)
    if nbg is None:
        raise ConecalError(f"unknown background {background!r}; use one of {sorted(_BACKGROUNDS)}")
    margin = int(math.ceil(4 * (blur_px + (0.01 if fit_blur else 0.0)))) + 1
    model = _ShadowModel(pose, det, marker, box, margin, supersample, background, others,
                         None if fit_blur else blur_px, _size_columns(fit_size, marker), s, engine)
    model.set_rays(np.full(model.shape, int(supersample)))
    idx, x = _start_parameters(rc, s, I0, nbg, None if fit_blur else blur_px, fit_size, marker, offset)
    if fit_blur:
        x[idx["blur"]] = blur_px
    # central differences of the image model as simulated (every pixel supersampled): the
    # derivative of the expected image itself
    lam = model.evaluate(x, idx, want_jac=False)[0]
    steps = {"row": 1e-3, "col": 1e-3, "depth": 1e-6, "mu_scale": 1e-5, "I0": 1e-3 * I0, "blur": 1e-3,
             "radius_scale": 1e-5, "height_scale": 1e-5}
    keep = [i for n, i in idx.items() if n not in ("bg", "offset") and not (fit_size and n == "depth")]
    J = np.empty((lam.size, x.size))
    for i in range(x.size):
        name = next(n for n, k in idx.items() if n not in ("bg", "offset") and k == i)
        h = steps.get(name, 1e-5)  # bg0, bg1, ...: 1e-5
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (model.evaluate(xp, idx, want_jac=False)[0] - model.evaluate(xm, idx, want_jac=False)[0]) / (2 * h)
    J = J[:, sorted(keep)]
    Fi = (J / lam[:, None]).T @ J
    C = np.linalg.inv(Fi)
    return {"row_px": float(math.sqrt(C[0, 0])), "col_px": float(math.sqrt(C[1, 1])),
            "radial_px": float(math.sqrt(C[0, 0] + C[1, 1]))}
