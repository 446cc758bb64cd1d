"""Compiled kernels both marker kinds share: several markers' attenuation along rays, the
detector blur of the window, the Pearson residuals and their Jacobian (numba); the attenuation
in numpy too (the reference)."""

from __future__ import annotations

import math

import numpy as np

from conecal.imaging.localise.ball import k_chord_ball
from conecal.imaging.localise.cone import k_chord_cone
from conecal.imaging.localise.engine import jit
from conecal.imaging.localise.window import k_ray_direction
from conecal.imaging.render import chord_cone, chord_sphere

__all__ = ["k_attenuation", "k_blur", "k_residuals", "others_chord"]


@jit
def k_attenuation(rr, cc, Q00, er, ec, F, kinds, pts, Rs, Hs, mus, out):
    """Sum of mu L over the markers for the rays through detector positions (rr, cc)."""
    if kinds.size == 0:
        out[:] = 0.0
        return
    P = np.empty(3)
    for j in range(rr.size):
        d0, d1, d2 = k_ray_direction(Q00, er, ec, F, rr[j], cc[j])
        s = 0.0
        for k in range(kinds.size):
            for i in range(3):
                P[i] = pts[k, i]
            if kinds[k] == 0:
                s += mus[k] * k_chord_ball(F, d0, d1, d2, P, Rs[k])
            else:
                s += mus[k] * k_chord_cone(F, d0, d1, d2, P, Rs[k], Hs[k])
        out[j] = s


@jit
def k_blur(A, kern, m, out):
    """Separable convolution of the rows of A (k, nr, nc) by kern (odd length <= 2 m + 1), cropped by m.

    The crop never reaches the border, so this equals scipy's gaussian_filter with any mode.
    """
    nk, nr, nc = A.shape
    rad = (kern.size - 1) // 2
    ncc = nc - 2 * m
    nro = nr - 2 * m
    tmp = np.empty((nr, ncc))
    # each sum in the kernel's order, the inner loops along a row (vectorised)
    for k in range(nk):
        for i in range(nr):
            for jo in range(ncc):
                tmp[i, jo] = 0.0
            for t in range(2 * rad + 1):
                kt = kern[t]
                j0 = m - rad + t
                for jo in range(ncc):
                    tmp[i, jo] += kt * A[k, i, j0 + jo]
        for io in range(nro):
            for jo in range(ncc):
                out[k, io, jo] = 0.0
            for t in range(2 * rad + 1):
                kt = kern[t]
                i0 = io + m - rad + t
                for jo in range(ncc):
                    out[k, io, jo] += kt * tmp[i0, jo]


@jit
def k_residuals(Mc, ci0, cj0, base_box, phi_box, obs, I0, rowcol, colsign, icol_I0, icol_bg, off, icol_off, r, H, g):
    """Pearson residuals r = (o - m) / sqrt(m) of the box and the normal equations H = J'J, g = J'r
    of their Jacobian J (n_pix, n_params), summed pixel by pixel (J itself is never stored).

    Mc (k, ., .) is the blurred core of the window at rows ci0.., columns cj0.. of the box (rows of
    k_model_ball; rowcol maps them to parameters, -1 for none); outside it the model is I0 b.
    I0 (off[0] + off[1] u + off[2] v) is added to every pixel (scatter: a plane in the window's
    coordinates u, v, the background's first two columns; ``off`` of size 1 or 3; its columns
    from ``icol_off``, -1 when not fitted).
    The background's derivatives are -phi_k m (the blur of a smooth b commutes with it to
    ~ sigma^2 |grad log b| / window, below 1e-4).
    """
    nbr, nbc = obs.shape
    nk, ncr, ncc = Mc.shape
    nbg = phi_box.shape[1]
    npar = g.size
    Jp = np.empty(npar)
    inv_I0 = 1.0 / I0
    for q in range(npar):
        g[q] = 0.0
        for s in range(npar):
            H[q, s] = 0.0
    for i in range(nbr):
        ii = i - ci0
        for j in range(nbc):
            jj = j - cj0
            p = i * nbc + j
            for q in range(npar):
                Jp[q] = 0.0
            if ii >= 0 and ii < ncr and jj >= 0 and jj < ncc:
                m0 = Mc[0, ii, jj]
                for k in range(1, nk):
                    c = rowcol[k]
                    if c >= 0:
                        Jp[c] += Mc[k, ii, jj] * colsign[c]  # += : one scale takes two rows
            else:
                m0 = base_box[p]
            for k in range(nbg):
                Jp[icol_bg + k] = -phi_box[p, k] * m0
            if icol_off >= 0:
                m0 += I0 * off[0]
                Jp[icol_off] = I0
                if off.size == 3:
                    m0 += I0 * (off[1] * phi_box[p, 0] + off[2] * phi_box[p, 1])
                    Jp[icol_off + 1] = I0 * phi_box[p, 0]
                    Jp[icol_off + 2] = I0 * phi_box[p, 1]
            Jp[icol_I0] = m0 * inv_I0
            isq = 1.0 / math.sqrt(m0 if m0 > 1.0 else 1.0)
            o = obs[i, j]
            rp = (o - m0) * isq
            r[p] = rp
            # d/dm of (o - m) / sqrt(m) = -(o + m) / (2 m^1.5)
            fac = -0.5 * (o + m0) * isq * isq * isq if m0 > 1.0 else -isq
            for q in range(npar):
                Jp[q] *= fac
                g[q] += Jp[q] * rp
            for q in range(npar):
                jq = Jp[q]
                if jq != 0.0:  # most columns are zero outside the shadow
                    for s in range(npar):  # the whole row: a vectorised loop
                        H[q, s] += jq * Jp[s]


def others_chord(F, d, others):
    """Sum of mu L over the (Marker, point_mm) pairs ``others`` for unit rays d (N, 3) from F."""
    att = np.zeros(len(d))
    for mk, p in others:
        if mk.kind == "ball":
            att += mk.mu_per_mm * chord_sphere(F, d, np.asarray(p, dtype=float), mk.radius_mm)
        else:
            att += mk.mu_per_mm * chord_cone(F, d, np.asarray(p, dtype=float), mk.radius_mm, mk.height_mm)
    return att
