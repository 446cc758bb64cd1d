"""A cone's shadow: the chord of a ray through a cone and the compiled window model with the
chord's derivatives (numba), and the same in numpy (the reference)."""

from __future__ import annotations

import math

import numpy as np

from conecal.imaging.localise.engine import jit
from conecal.imaging.localise.window import k_ray_direction
from conecal.imaging.render import chord_cone

__all__ = ["k_chord_cone", "k_model_cone", "cone_chords_and_derivatives"]


@jit
def k_chord_cone(F, d0, d1, d2, A, R, H):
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


@jit
def k_model_cone(rr, cc, wts, starts, T_oth, Q00, er, ec, F, C, R, H, R0, H0, V, mu, mu0, sgn, n_size, hstep, base,
                 A):
    """A cone's window before the blur, as :func:`k_model_ball` (n_size 2: radius and height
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
            d0, d1, d2 = k_ray_direction(Q00, er, ec, F, rr[j], cc[j])
            L = k_chord_cone(F, d0, d1, d2, C, R, H)
            T = math.exp(-mu * L) * T_oth[j] * wts[j]
            acc[0] += T
            acc[kmu] -= mu0 * L * T
            for k in range(3):
                for i in range(3):
                    Cp[i] = C[i] + ts[k] * V[i, k]
                    Cm[i] = C[i] - ts[k] * V[i, k]
                Lp = k_chord_cone(F, d0, d1, d2, Cp, R, H)
                Lm = k_chord_cone(F, d0, d1, d2, Cm, R, H)
                if Lp != 0.0 or Lm != 0.0:
                    acc[1 + k] -= mu * T * (Lp - Lm) / (2 * ts[k])
            if n_size:
                dL = (k_chord_cone(F, d0, d1, d2, C, R * (1 + e), H)
                      - k_chord_cone(F, d0, d1, d2, C, R * (1 - e), H)) / (2 * e * R / R0)
                acc[4] -= mu * T * dL
                dL = (k_chord_cone(F, d0, d1, d2, C, R, H * (1 + e))
                      - k_chord_cone(F, d0, d1, d2, C, R, H * (1 - e))) / (2 * e * H / H0)
                acc[5] -= mu * T * dL
        bp = base[p]
        for k in range(kmu):
            A[k, p] = bp * acc[k]
        A[kmu, p] = bp * acc[kmu] * sgn


def cone_chords_and_derivatives(F, d, C, R, H, R0, H0, V, size_cols):
    """Chords L (N,) of unit rays d (N, 3) from F through the cone (apex C, base radius R, height
    H) and dL (N, k): along the 3-vectors of V (3, kv), then d/d radius_scale and d/d
    height_scale (``R0``, ``H0`` the declared sizes) when ``size_cols``; central differences of
    the exact chord (a thousandth of the declared radius)."""
    L = chord_cone(F, d, C, R, H)
    out = []
    h = 1e-3 * R0
    for v in V.T:
        t = h / max(float(np.linalg.norm(v)), 1e-300)
        out.append((chord_cone(F, d, C + t * v, R, H) - chord_cone(F, d, C - t * v, R, H)) / (2 * t))
    if size_cols:
        e = 1e-4
        out.append((chord_cone(F, d, C, R * (1 + e), H) - chord_cone(F, d, C, R * (1 - e), H)) / (2 * e * R / R0))
        out.append((chord_cone(F, d, C, R, H * (1 + e)) - chord_cone(F, d, C, R, H * (1 - e))) / (2 * e * H / H0))
    return L, np.stack(out, 1)
