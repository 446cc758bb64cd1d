"""The adaptive sub-pixel rays of a window: how many rays each pixel needs, and the rays themselves.

A pixel that an edge of a shadow crosses gets ``supersample`` x ``supersample`` rays; one where
the transmission is curved n x n with n the fewest (up to ``supersample``) whose error from the
pixel's mean, about 1 / n^2 of one ray's, stays within the one-ray pixels' budget; one ray where
it is smooth; none where no shadow is near (compiled by numba).
"""

from __future__ import annotations

import math

import numpy as np

from conecal.imaging.localise.cone import k_chord_cone
from conecal.imaging.localise.engine import jit
from conecal.imaging.localise.window import k_ray_direction
from conecal.imaging.localise.kernels import k_attenuation

__all__ = ["k_levels", "k_rays"]


@jit
def k_max3(a):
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


@jit
def k_corner_centre_points(rows, cols):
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


@jit
def k_shadow_tests(rr, cc, Q00, er, ec, F, att, cone, C, R, H, mu, grow, near_only=False):
    """Per point: the transmission, and whether it is in a shadow with the fitted marker grown
    by ``grow`` (in_g) and shrunk by it (in_s); ``att`` is the other markers' attenuation.
    ``near_only``: a cone's in_g alone (T and in_s then as if the cone were not there)."""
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
    holds = H + grow >= R  # the grown cone holds the cone (its side is farther out at every height)
    for q in range(n):
        d0, d1, d2 = k_ray_direction(Q00, er, ec, F, rr[q], cc[q])
        oth = att[q] > 0.0
        if cone and grow > 0:
            Lg = k_chord_cone(F, d0, d1, d2, Cg, R + grow, H + 2 * grow)
            if near_only:
                L = Ls = 0.0
            elif Lg > 0.0 or not holds:
                L = k_chord_cone(F, d0, d1, d2, C, R, H)
                Ls = (k_chord_cone(F, d0, d1, d2, Cs, max(R - grow, 1e-9 * R), max(H - 2 * grow, 1e-9 * H))
                      if Lg > 0.0 else L)
            else:  # outside the grown cone, which holds the cone
                L = Ls = 0.0
        elif cone:
            L = Lg = Ls = k_chord_cone(F, d0, d1, d2, C, R, H)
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


@jit
def k_pixel_levels(nr, nc, T, in_g, in_s, tol, ss):
    """Rays per side of each pixel from the tests at its corners and centre (see :func:`k_levels`)."""
    nk = (nr + 1) * (nc + 1)
    lev = np.zeros((nr, nc), dtype=np.int64)
    hit = np.zeros((nr, nc), dtype=np.int64)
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
            if any_g and not all_s:
                lev[i, j] = ss
            elif e > tol:  # n x n midpoints err by about e / (3 n^2): within one ray's tol / 3
                lev[i, j] = min(int(math.ceil(math.sqrt(e / tol))), ss)
            else:
                lev[i, j] = 1
            hit[i, j] = 1 if any_g else 0
    hit = k_max3(hit)
    for i in range(nr):
        for j in range(nc):
            if hit[i, j] == 0:
                lev[i, j] = 0
    return lev


@jit
def k_levels(rows, cols, Q00, er, ec, F, kinds, pts, Rs, Hs, mus, cone, C, R, H, mu, grow, tol, ss):
    """Sub-pixel rays per side for each pixel of the window.

    ss where the fitted marker's edge (or another marker's) crosses the pixel: its four corners
    and its centre disagree on being in a shadow, the fitted marker grown by ``grow`` mm for
    "in" and shrunk by it for "out" (a margin for its motion during the fit); where the
    transmission is curved, e = |T(centre) - mean T(corners)| > tol (about 3 times a one-ray
    pixel's error), n = ceil(sqrt(e / tol)) up to ss (n x n midpoints err by about e / (3 n^2),
    within tol / 3); 1 elsewhere near a shadow; 0 where no shadow is near (T = 1). With ss 1
    only "near a shadow" is tested.
    """
    rr, cc = k_corner_centre_points(rows, cols)
    att = np.empty(rr.size)
    k_attenuation(rr, cc, Q00, er, ec, F, kinds, pts, Rs, Hs, mus, att)  # the other markers
    T, in_g, in_s = k_shadow_tests(rr, cc, Q00, er, ec, F, att, cone, C, R, H, mu, grow, ss == 1)
    return k_pixel_levels(rows.size, cols.size, T, in_g, in_s, tol, ss)


@jit
def k_rays(level, rows, cols, r, c, w, starts):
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
