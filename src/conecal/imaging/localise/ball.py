"""A ball's shadow: the chord of a ray through a sphere and the compiled window model with its
analytic derivatives (numba), and the same in numpy (the reference)."""

from __future__ import annotations

import math

import numpy as np

from conecal.imaging.localise.engine import jit
from conecal.imaging.localise.window import k_ray_direction

__all__ = ["k_chord_ball", "k_model_ball", "ball_chords_and_derivatives"]


@jit
def k_chord_ball(F, d0, d1, d2, C, R):
    w0, w1, w2 = C[0] - F[0], C[1] - F[1], C[2] - F[2]
    b = d0 * w0 + d1 * w1 + d2 * w2
    disc = R * R - (w0 * w0 + w1 * w1 + w2 * w2) + b * b
    if disc <= 0.0:
        return 0.0
    return 2.0 * math.sqrt(disc)


@jit
def k_model_ball(rr, cc, wts, starts, T_oth, Q00, er, ec, F, C, R, R0, V, mu, mu0, sgn, n_size, cell, base, A):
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
            d0, d1, d2 = k_ray_direction(Q00, er, ec, F, rr[j], cc[j])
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


def ball_chords_and_derivatives(F, d, C, R, R0, V, size_cols, cell):
    """Chords L (N,) of unit rays d (N, 3) from F through the ball (C, R) and dL (N, k): along the
    3-vectors of V (3, kv), then d/d radius_scale (``R0`` the declared radius) when ``size_cols``.

    ``cell`` (N,) is the width of each ray's sub-pixel cell in the object: near the edge
    1/sqrt(disc) is averaged over it (see :func:`k_model_ball`).
    """
    w = C - F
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
        cols.append((2.0 * R * R0 * inv)[:, None])
    return 2.0 * sq, np.hstack(cols)
