"""An image renderer written apart from conecal's own (:mod:`conecal.imaging.render`), to test the
localisers on images that their model did not make.

What differs from conecal's renderer and from the model the fit uses:

* chords: each ray is searched along with the solid's signed distance (exact for the sphere and
  for the solid cone; convex, so its minimum along the ray is found by golden-section search and
  the two surface crossings by bisection), not the closed-form quadratic;
* pixels: ``ss`` x ``ss`` point rays on a grid that is not the model's (default 7 x 7), every pixel;
* the detector's point-spread function: a Gaussian, a double Gaussian (a core and a wide tail),
  or a 2-D Lorentzian (tails falling as r^-3), applied by FFT to the fine image of point rays
  before each pixel integrates its area (the model blurs pixel means with a sampled Gaussian);
* scatter: an additive, smooth intensity (a fraction of the open beam, with a gradient, plus a
  wide blur of the shadow itself);
* Poisson noise.

Only numpy and scipy are used; the geometry is read from a pose's source, detector origin and
axes and a detector grid's pitch and reference pixel (the conventions of docs/conventions.md).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.signal import fftconvolve

_GOLD = (math.sqrt(5.0) - 1.0) / 2.0


def sdf_ball(p, centre, radius):
    """Signed distance (mm, negative inside) of points p (..., 3) from a solid sphere."""
    return np.linalg.norm(p - np.asarray(centre, dtype=float), axis=-1) - radius


def sdf_cone(p, apex, radius, height):
    """Signed distance of points p (..., 3) from a solid cone: apex on top, axis +z, base disk at apex_z - height.

    In the half-plane (r, z) through the axis the solid is the triangle (0, 0), (R, -H), (0, -H);
    the boundary is the slanted edge and the base edge (the axis is inside).
    """
    q = p - np.asarray(apex, dtype=float)
    r = np.hypot(q[..., 0], q[..., 1])
    z = q[..., 2]
    # distance to the slanted segment from (0, 0) to (R, -H)
    ex, ez = radius, -height
    t = np.clip((r * ex + z * ez) / (ex * ex + ez * ez), 0.0, 1.0)
    d1 = np.hypot(r - t * ex, z - t * ez)
    # distance to the base segment from (0, -H) to (R, -H)
    d2 = np.hypot(r - np.clip(r, 0.0, radius), z + height)
    inside = (z <= 0.0) & (z >= -height) & (r * height <= -z * radius)
    d = np.minimum(d1, d2)
    return np.where(inside, -d, d)


def _sdf(kind, p, point, radius, height):
    return sdf_ball(p, point, radius) if kind == "ball" else sdf_cone(p, point, radius, height)


def chords(F, d, kind, point, radius, height, *, iters=30):
    """Chord lengths of rays F + t d (unit d, (N, 3)) through a convex solid, by search along each ray.

    The search interval is the ray's stretch inside the solid's bounding sphere; the signed
    distance is convex along the ray: golden-section search for its minimum, then bisection for
    the entry and the exit on either side of it.
    """
    F = np.asarray(F, dtype=float)
    point = np.asarray(point, dtype=float)
    if kind == "ball":
        c, rb = point, radius
    else:
        c = point - np.array([0.0, 0.0, height / 2])
        rb = math.hypot(radius, height / 2) * 1.001
    b = d @ (c - F)
    disc = rb * rb - (np.sum((c - F) ** 2) - b * b)
    L = np.zeros(len(d))
    hit = disc > 0
    if not hit.any():
        return L
    # rays whose distance from the solid stays above half the spacing of 16 samples miss it (the
    # distance changes by at most the step along a unit ray): left out before the search
    sq = np.sqrt(np.where(hit, disc, 0.0))
    ts = (b - sq)[:, None] + (np.arange(16) + 0.5)[None, :] / 16 * (2 * sq)[:, None]
    near = hit.copy()
    near[hit] = (_sdf(kind, F + ts[hit][..., None] * d[hit][:, None, :], point, radius, height)
                 <= (sq[hit] / 16)[:, None] + 1e-9).any(1)
    hit = near
    if not hit.any():
        return L
    dd = d[hit]
    sq = sq[hit]
    lo, hi = b[hit] - sq, b[hit] + sq

    def f(t):
        return _sdf(kind, F + t[:, None] * dd, point, radius, height)

    a, e = lo.copy(), hi.copy()
    for _ in range(iters):
        x1, x2 = e - _GOLD * (e - a), a + _GOLD * (e - a)
        left = f(x1) < f(x2)  # the minimum lies in [a, x2], else in [x1, e]
        e = np.where(left, x2, e)
        a = np.where(left, a, x1)
    tm = 0.5 * (a + e)
    inside = f(tm) < 0
    out = np.zeros(len(dd))
    if inside.any():
        t_in = _bisect(f, lo, tm, inside, iters)
        t_out = _bisect(f, hi, tm, inside, iters)
        out[inside] = (t_out - t_in)[inside]
    L[hit] = out
    return L


def _bisect(f, t_out, t_in, sel, iters):
    """The crossing between t_out (outside) and t_in (inside) of each ray, by bisection."""
    a, b = t_out.copy(), t_in.copy()
    for _ in range(iters):
        m = 0.5 * (a + b)
        ins = f(m) < 0
        b = np.where(ins, m, b)
        a = np.where(ins, a, m)
    return np.where(sel, 0.5 * (a + b), 0.0)


def psf(kind="gauss", sigma_px=0.5, *, ss=7, tail_sigma_px=2.5, tail_weight=0.2, gamma_px=0.35, radius_px=None):
    """A normalised point-spread kernel sampled every 1 / ss pixel (2-D array, odd size).

    ``"gauss"``: exp(-r^2 / 2 sigma^2); ``"double"``: (1 - w) Gauss(sigma) + w Gauss(tail_sigma);
    ``"lorentz"``: gamma / (r^2 + gamma^2)^1.5 (a 2-D Cauchy profile, tails as r^-3), cut at
    ``radius_px`` (default 15 px) and normalised.
    """
    if radius_px is None:
        radius_px = {"gauss": int(math.ceil(5 * sigma_px)), "double": int(math.ceil(5 * tail_sigma_px)),
                     "lorentz": 15}[kind]
    x = np.arange(-radius_px * ss, radius_px * ss + 1, dtype=float) / ss
    r2 = x[:, None] ** 2 + x[None, :] ** 2

    def gauss(s):
        return np.exp(-0.5 * r2 / (s * s)) / (2 * math.pi * s * s)

    if kind == "gauss":
        k = gauss(sigma_px)
    elif kind == "double":
        k = (1 - tail_weight) * gauss(sigma_px) + tail_weight * gauss(tail_sigma_px)
    elif kind == "lorentz":
        k = gamma_px / (2 * math.pi * (r2 + gamma_px ** 2) ** 1.5)
    else:
        raise ValueError(kind)
    return k / k.sum()


def pixel_rays(pose, det, rows, cols, ss):
    """Unit directions (N, 3) of ss x ss rays per pixel of the patch rows x cols (row-major pixels)."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    rr = (rows[:, None, None, None] + o[None, None, :, None] + 0 * o[None, None, None, :])
    cc = (cols[None, :, None, None] + 0 * o[None, None, :, None] + o[None, None, None, :])
    rr, cc = np.broadcast_arrays(rr, cc)
    u = (cc - det.reference_px[1]) * det.pitch_col
    v = (det.reference_px[0] - rr) * det.pitch_row
    Q = (np.asarray(pose.detector_origin_mm, float) + u[..., None] * np.asarray(pose.u_axis, float)
         + v[..., None] * np.asarray(pose.v_axis, float))
    d = Q.reshape(-1, 3) - np.asarray(pose.source_mm, float)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def transmission(pose, det, markers, box, *, ss=7, margin=0):
    """exp(-sum mu L) of ss x ss point rays per pixel of the pixel box (r0, r1, c0, c1) grown by margin.

    ``markers``: list of (kind, point_mm, radius_mm, height_mm, mu_per_mm), points in the pose's
    frame. Returns the fine image, shape (n_rows * ss, n_cols * ss).
    """
    r0, r1, c0, c1 = box
    rows = np.arange(r0 - margin, r1 + margin + 1, dtype=float)
    cols = np.arange(c0 - margin, c1 + margin + 1, dtype=float)
    F = np.asarray(pose.source_mm, float)
    out = np.empty((rows.size, cols.size, ss * ss))
    step = max(1, 100_000 // (cols.size * ss * ss))
    for i in range(0, rows.size, step):  # in bands of rows: bounded memory
        band = rows[i:i + step]
        d = pixel_rays(pose, det, band, cols, ss)
        a = np.zeros(len(d))
        for kind, p, R, H, mu in markers:
            a += mu * chords(F, d, kind, p, R, H)
        out[i:i + band.size] = np.exp(-a).reshape(band.size, cols.size, ss * ss)
    # (row, col, sub-row, sub-col) -> the fine grid
    return out.reshape(rows.size, cols.size, ss, ss).transpose(0, 2, 1, 3).reshape(rows.size * ss, cols.size * ss)


def render(pose, det, markers, box, *, I0=1e4, kind="gauss", sigma_px=0.5, scatter=0.0, scatter_gradient=0.0,
           scatter_sigma_px=40.0, background=None, ss=7, rng=None, fine=None, **psf_options):
    """Expected (or, with ``rng``, Poisson) counts of the pixel box (r0, r1, c0, c1).

    I = I0 * bg * box_pixel(T_fine conv PSF) + S,   S = scatter * I0 * (1 + scatter_gradient * x) * blur_wide(.)
    The PSF (:func:`psf`) acts on the fine image of point rays before the pixels integrate it;
    x runs from -1 to 1 across the box's columns and blur_wide is a Gaussian of
    ``scatter_sigma_px`` (the object's own scatter, smooth; its mean ``scatter`` of the open
    beam). ``background`` (the box's shape) multiplies the beam: a real flat-corrected projection.
    ``fine``: a dict in which the fine image of each (box, margin) is kept, to apply other PSFs
    to the same markers without tracing the rays again.
    """
    k = psf(kind, sigma_px, ss=ss, **psf_options)
    m = (k.shape[0] // 2 + ss - 1) // ss  # the kernel's reach in pixels
    if fine is not None and m in fine:
        T = fine[m]
    else:
        T = transmission(pose, det, markers, box, ss=ss, margin=m)
        if fine is not None:
            fine[m] = T
    Tb = fftconvolve(T - 1.0, k, mode="same") + 1.0  # T = 1 beyond the margin
    nr, nc = T.shape[0] // ss, T.shape[1] // ss
    Tb = Tb.reshape(nr, ss, nc, ss).mean((1, 3))  # each pixel integrates its area
    if m:
        Tb = Tb[m:-m, m:-m]
    img = I0 * Tb
    if background is not None:
        img = img * np.asarray(background, float)
    if scatter:
        x = np.linspace(-1.0, 1.0, img.shape[1])[None, :]
        img = img + scatter * I0 * (1 + scatter_gradient * x) * gaussian_filter(Tb, scatter_sigma_px, mode="nearest")
    if rng is not None:
        img = rng.poisson(np.clip(img, 0, None)).astype(float)
    return img
