"""A cone's shadow: the chord of a ray through a cone and the compiled window model with the
chord's derivatives (numba), and the same in numpy (the reference)."""

from __future__ import annotations

import math

import numpy as np

from conecal.imaging.localise.engine import jit
from conecal.imaging.localise.window import k_ray_direction

__all__ = ["k_cone_quadratic", "k_cone_slab", "k_chord_cone", "k_chord_cone_gradient", "k_cone_ray_gradient",
           "k_model_cone", "cone_chord_gradients", "cone_chords_and_derivatives"]


@jit
def k_cone_quadratic(F, d0, d1, d2, A, R, H):
    """The ray F + t d against the cone (apex A, base radius R, height H, axis +z): k^2 = (R/H)^2,
    w = F - A, the lateral surface's a t^2 + 2 b t + c = 0 and its discriminant (the double cone:
    a > 0 and a discriminant <= 0 miss it, and the cone, without a division)."""
    k2 = (R / H) ** 2
    w0, w1, w2 = F[0] - A[0], F[1] - A[1], F[2] - A[2]
    a = d0 * d0 + d1 * d1 - k2 * d2 * d2
    b = w0 * d0 + w1 * d1 - k2 * w2 * d2
    c = w0 * w0 + w1 * w1 - k2 * w2 * w2
    return k2, w0, w1, w2, a, b, b * b - a * c


@jit
def k_cone_slab(d2, w2, H):
    """The slab s0 <= t <= s1 of the ray F + t d between the cone's base and apex planes (w = F - A;
    NaN: the ray misses the slab)."""
    if d2 != 0.0:
        i2 = 1.0 / d2
        t_lo = (-H - w2) * i2
        t_hi = -w2 * i2
        return min(t_lo, t_hi), max(t_lo, t_hi)
    if w2 >= -H and w2 <= 0.0:
        return -np.inf, np.inf
    return np.nan, np.nan


@jit
def k_chord_cone(F, d0, d1, d2, A, R, H):
    # the scalar form of conecal.imaging.render.chord_cone
    k2, w0, w1, w2, a, b, disc = k_cone_quadratic(F, d0, d1, d2, A, R, H)
    if a > 0.0:
        if disc <= 0.0:  # misses the double cone
            return 0.0
    elif not a < 0.0:
        return 0.0
    s0, s1 = k_cone_slab(d2, w2, H)
    if math.isnan(s0):
        return 0.0
    if a > 0.0:
        sq = math.sqrt(disc)
        ia = 1.0 / a
        L = min((-b + sq) * ia, s1) - max((-b - sq) * ia, s0)
        L = L if L > 0.0 else 0.0
    elif disc <= 0.0:
        L = s1 - s0
    else:
        sq = math.sqrt(disc)
        ia = 1.0 / a
        lo, hi = (-b + sq) * ia, (-b - sq) * ia  # a < 0
        p1 = min(lo, s1) - s0
        p2 = s1 - max(hi, s0)
        L = (p1 if p1 > 0.0 else 0.0) + (p2 if p2 > 0.0 else 0.0)
    if not math.isfinite(L):
        return 0.0
    return L


@jit
def k_edge_inverse(disc, G, wc):
    """1 / sqrt(disc), averaged over a ray's cell ``wc`` wide (mm, in the object) where the cell
    reaches the silhouette: disc ~ G x (the distance into the shadow) there, as for a ball's
    edge (:func:`~conecal.imaging.localise.ball.k_model_ball`); 0 where the cell is outside."""
    dlt = disc / G if G > 0.0 else (np.inf if disc > 0.0 else -np.inf)
    if dlt >= 2.0 * wc:
        return 1.0 / math.sqrt(disc)
    if dlt <= -0.5 * wc:
        return 0.0
    lo = dlt - 0.5 * wc
    return 2.0 * (math.sqrt(dlt + 0.5 * wc) - math.sqrt(lo if lo > 0.0 else 0.0)) / (math.sqrt(G) * wc)


@jit
def k_chord_cone_gradient(F, d0, d1, d2, A, R, H, wc, g):
    """The chord of a unit ray through the cone (as :func:`k_chord_cone`) and, in ``g``, its
    gradient in the apex A (g[0:3]) and, when ``g`` has 5 elements, its derivatives in the base
    radius R (g[3]) and the height H (g[4]).

    An end of the chord on the lateral surface, at a root t of a t^2 + 2 b t + c = 0, moves by
    dt/dA = K q / (a t + b) (q = F + t d - A, K = diag(1, 1, -k^2), k = R/H) and by
    dt/dk^2 = q_z^2 / (2 (a t + b)); an end on the base or apex plane by dt/dA = e_z / d_z, one
    on the base plane by dt/dH = -1 / d_z. Near the silhouette |a t + b| = sqrt(disc) is averaged
    over the ray's cell ``wc`` (:func:`k_edge_inverse`): the smooth derivative of a pixel's mean.
    """
    k2 = (R / H) ** 2
    w0, w1, w2 = F[0] - A[0], F[1] - A[1], F[2] - A[2]
    return k_cone_ray_gradient(k2, w0, w1, w2, w0 * w0 + w1 * w1 - k2 * w2 * w2, d0, d1, d2, R, H, wc, g)


@jit
def k_cone_ray_gradient(k2, w0, w1, w2, c, d0, d1, d2, R, H, wc, g):
    """:func:`k_chord_cone_gradient` with what does not depend on the ray given: k^2 = (R/H)^2,
    w = F - A and c = w_x^2 + w_y^2 - k^2 w_z^2 (the same numbers, for a window's many rays)."""
    for i in range(g.size):
        g[i] = 0.0
    a = d0 * d0 + d1 * d1 - k2 * d2 * d2
    b = w0 * d0 + w1 * d1 - k2 * w2 * d2
    disc = b * b - a * c
    dk = 0.0  # dL / dk^2
    dh = 0.0  # dL / dH through the base plane
    if a > 0.0:
        gx, gy, gz = b * d0 - a * w0, b * d1 - a * w1, -k2 * (b * d2 - a * w2)
        gg = gx * gx + gy * gy + gz * gz
        if disc <= 0.0 and (gg == 0.0 or disc * disc >= wc * wc * gg):
            return 0.0  # its cell ends outside the silhouette (k_edge_inverse: 0)
        s0, s1 = k_cone_slab(d2, w2, H)
        if math.isnan(s0):
            return 0.0
        if disc <= 0.0:  # outside the cone; its cell may straddle the silhouette (both ends there)
            inv = k_edge_inverse(disc, 2.0 * math.sqrt(gg), wc)
            ts = -b / a
            if inv > 0.0 and s0 <= ts <= s1:
                qz = w2 + ts * d2
                g[0] = 2.0 * (w0 + ts * d0) * inv
                g[1] = 2.0 * (w1 + ts * d1) * inv
                g[2] = -2.0 * k2 * qz * inv
                dk = qz * qz * inv
                k_size_derivatives(g, dk, 0.0, k2, R, H)
            return 0.0
        sq = math.sqrt(disc)
        # k_edge_inverse without its divisions where the cell is 2 cells inside (disc >= 2 wc G)
        inv = 1.0 / sq if disc * disc >= 16.0 * wc * wc * gg else k_edge_inverse(disc, 2.0 * math.sqrt(gg), wc)
        ia = 1.0 / a
        r1 = (-b - sq) * ia
        r2 = (-b + sq) * ia
        t_in = max(r1, s0)
        t_out = min(r2, s1)
        L = t_out - t_in
        if not (L > 0.0) or not math.isfinite(L):
            return 0.0
        if r2 <= s1:  # leaves through the lateral surface (a r2 + b = +sqrt(disc))
            qz = w2 + r2 * d2
            g[0] += (w0 + r2 * d0) * inv
            g[1] += (w1 + r2 * d1) * inv
            g[2] -= k2 * qz * inv
            dk += 0.5 * qz * qz * inv
        else:
            g[2] += 1.0 / d2
            if d2 < 0.0:  # s1 is on the base plane
                dh -= 1.0 / d2
        if r1 >= s0:  # enters through it (a r1 + b = -sqrt(disc))
            qz = w2 + r1 * d2
            g[0] += (w0 + r1 * d0) * inv
            g[1] += (w1 + r1 * d1) * inv
            g[2] -= k2 * qz * inv
            dk += 0.5 * qz * qz * inv
        else:
            g[2] -= 1.0 / d2
            if d2 > 0.0:  # s0 is on the base plane
                dh += 1.0 / d2
        k_size_derivatives(g, dk, dh, k2, R, H)
        return L
    if a < 0.0:  # a ray steeper than the cone's side: inside it outside the roots
        s0, s1 = k_cone_slab(d2, w2, H)
        if math.isnan(s0):
            return 0.0
        hb = -1.0 / d2 if d2 != 0.0 else 0.0  # dt/dH of the base plane, s0 (d_z > 0) or s1
        h0 = hb if d2 > 0.0 else 0.0
        h1 = hb if d2 < 0.0 else 0.0
        if disc <= 0.0:
            L = s1 - s0
            if not math.isfinite(L):
                return 0.0
            k_size_derivatives(g, 0.0, h1 - h0, k2, R, H)
            return L
        sq = math.sqrt(disc)
        ia = 1.0 / a
        lo, hi = (-b + sq) * ia, (-b - sq) * ia  # a < 0
        L = 0.0
        if min(lo, s1) - s0 > 0.0:  # from s0 to lo (or s1)
            L += min(lo, s1) - s0
            dh -= h0
            if lo < s1:
                f = 1.0 / (a * lo + b)
                qz = w2 + lo * d2
                g[0] += (w0 + lo * d0) * f
                g[1] += (w1 + lo * d1) * f
                g[2] += -k2 * qz * f - 1.0 / d2
                dk += 0.5 * qz * qz * f
            else:
                dh += h1
        if s1 - max(hi, s0) > 0.0:  # from hi (or s0) to s1
            L += s1 - max(hi, s0)
            dh += h1
            if hi > s0:
                f = 1.0 / (a * hi + b)
                qz = w2 + hi * d2
                g[0] -= (w0 + hi * d0) * f
                g[1] -= (w1 + hi * d1) * f
                g[2] -= -k2 * qz * f - 1.0 / d2
                dk -= 0.5 * qz * qz * f
            else:
                dh -= h0
        if not math.isfinite(L):
            for i in range(g.size):
                g[i] = 0.0
            return 0.0
        k_size_derivatives(g, dk, dh, k2, R, H)
        return L
    return 0.0


@jit
def k_size_derivatives(g, dk, dh, k2, R, H):
    """dL/dR and dL/dH into g[3], g[4] (when there) from dL/dk^2 and the base plane's dL/dH
    (k^2 = (R/H)^2: dk^2/dR = 2 k^2 / R, dk^2/dH = -2 k^2 / H)."""
    if g.size > 3:
        g[3] = dk * 2.0 * k2 / R
        g[4] = dh - dk * 2.0 * k2 / H


@jit
def k_model_cone(rr, cc, wts, starts, T_oth, Q00, er, ec, F, C, R, H, R0, H0, V, mu, mu0, sgn, n_size, cell, base, A):
    """A cone's window before the blur, as :func:`k_model_ball` (n_size 2: radius and height
    scales): the derivatives along V and in the sizes from the chord's (:func:`k_chord_cone_gradient`,
    smoothed over the ray's cell, ``cell`` sqrt(weight) wide in the object)."""
    npix = starts.size - 1
    kmu = 4 + n_size
    acc = np.zeros(kmu + 1)
    g = np.empty(5 if n_size else 3)
    k2 = (R / H) ** 2  # the ray-independent part of k_chord_cone_gradient
    w0, w1, w2 = F[0] - C[0], F[1] - C[1], F[2] - C[2]
    cq = w0 * w0 + w1 * w1 - k2 * w2 * w2
    for p in range(npix):
        for k in range(kmu + 1):
            acc[k] = 0.0
        j0, j1 = starts[p], starts[p + 1]
        if j1 == j0:
            acc[0] = 1.0
        else:
            wc = cell * math.sqrt(wts[j0])  # a pixel's rays share one weight
        for j in range(j0, j1):
            d0, d1, d2 = k_ray_direction(Q00, er, ec, F, rr[j], cc[j])
            L = k_cone_ray_gradient(k2, w0, w1, w2, cq, d0, d1, d2, R, H, wc, g)
            T = (math.exp(-mu * L) if L != 0.0 else 1.0) * T_oth[j] * wts[j]
            acc[0] += T
            acc[kmu] -= mu0 * L * T
            if g[0] != 0.0 or g[1] != 0.0 or g[2] != 0.0:
                for k in range(3):
                    acc[1 + k] -= mu * T * (g[0] * V[0, k] + g[1] * V[1, k] + g[2] * V[2, k])
            if n_size:
                acc[4] -= mu * T * g[3] * R0
                acc[5] -= mu * T * g[4] * H0
        bp = base[p]
        for k in range(kmu):
            A[k, p] = bp * acc[k]
        A[kmu, p] = bp * acc[kmu] * sgn


def cone_chord_gradients(F, d, C, R, H, cell, sizes=False):
    """Chords L (N,) of unit rays d (N, 3) from F through the cone (apex C, base radius R, height
    H) and their gradients (N, 3) in the apex, (N, 5) with dL/dR and dL/dH when ``sizes``:
    :func:`k_chord_cone_gradient` for many rays at once (``cell`` (N,) the rays' cells in the
    object)."""
    k2 = (R / H) ** 2
    w = np.asarray(F, dtype=float) - np.asarray(C, dtype=float)
    d0, d1, d2 = d[:, 0], d[:, 1], d[:, 2]
    a = d0 * d0 + d1 * d1 - k2 * d2 * d2
    b = w[0] * d0 + w[1] * d1 - k2 * w[2] * d2
    c = w[0] ** 2 + w[1] ** 2 - k2 * w[2] ** 2
    disc = b * b - a * c
    in_slab = -H <= w[2] <= 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo, t_hi = (-H - w[2]) / d2, -w[2] / d2
        flat = d2 == 0.0
        s0 = np.where(flat, -np.inf if in_slab else np.nan, np.minimum(t_lo, t_hi))
        s1 = np.where(flat, np.inf if in_slab else np.nan, np.maximum(t_lo, t_hi))
        ez = np.where(flat, 0.0, 1.0 / d2)
        G = 2.0 * np.sqrt((b * d0 - a * w[0]) ** 2 + (b * d1 - a * w[1]) ** 2 + (k2 * (b * d2 - a * w[2])) ** 2)
        dlt = np.where(G > 0, disc / G, np.where(disc > 0, np.inf, -np.inf))
        near = 2.0 * (np.sqrt(np.maximum(dlt + 0.5 * cell, 0.0)) - np.sqrt(np.maximum(dlt - 0.5 * cell, 0.0))) / (
            np.sqrt(G) * cell)
        inv = np.where(dlt >= 2.0 * cell, 1.0 / np.sqrt(np.where(disc > 0, disc, 1.0)),
                       np.where(dlt > -0.5 * cell, near, 0.0))
        sq = np.sqrt(np.maximum(disc, 0.0))
        r_lo, r_hi = (-b - sq) / a, (-b + sq) / a
    Kq = lambda t: np.stack([w[0] + t * d0, w[1] + t * d1, -k2 * (w[2] + t * d2)], 1)  # noqa: E731
    zero = np.zeros((len(d), 3))
    ez3 = np.stack([0.0 * ez, 0.0 * ez, ez], 1)
    # a > 0: inside between the roots, clipped by the slab
    t_in, t_out = np.maximum(r_lo, s0), np.minimum(r_hi, s1)
    L_pos = np.where(disc > 0, t_out - t_in, 0.0)
    g_out = np.where((r_hi <= s1)[:, None], Kq(r_hi) * inv[:, None], ez3)
    g_in = np.where((r_lo >= s0)[:, None], -Kq(r_lo) * inv[:, None], ez3)
    ok = np.isfinite(L_pos) & (L_pos > 0)
    g_pos = np.where(ok[:, None], g_out - g_in, zero)
    ts = -b / np.where(a != 0, a, 1.0)
    edge = (disc <= 0) & (inv > 0) & (s0 <= ts) & (ts <= s1)
    g_pos = np.where(edge[:, None], 2.0 * Kq(ts) * inv[:, None], g_pos)
    L_pos = np.where(ok, L_pos, 0.0)
    # a < 0: inside outside the roots, clipped by the slab
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = np.minimum(r_lo, r_hi), np.maximum(r_lo, r_hi)
        p1, p2 = np.minimum(lo, s1) - s0, s1 - np.maximum(hi, s0)
        f_lo, f_hi = 1.0 / (a * lo + b), 1.0 / (a * hi + b)
    L_neg = np.where(disc <= 0, s1 - s0, np.where(p1 > 0, p1, 0.0) + np.where(p2 > 0, p2, 0.0))
    g_neg = (np.where(((p1 > 0) & (lo < s1) & (disc > 0))[:, None], Kq(lo) * f_lo[:, None] - ez3, zero)
             - np.where(((p2 > 0) & (hi > s0) & (disc > 0))[:, None], Kq(hi) * f_hi[:, None] - ez3, zero))
    okn = np.isfinite(L_neg)
    L_neg, g_neg = np.where(okn, L_neg, 0.0), np.where(okn[:, None], g_neg, zero)
    L = np.where(a > 0, L_pos, np.where(a < 0, L_neg, 0.0))
    g = np.where((a > 0)[:, None], g_pos, np.where((a < 0)[:, None], g_neg, zero))
    valid = ~np.isnan(s0)
    if sizes:
        dk, dh = _cone_size_terms(w, d2, k2, s0, s1, r_lo, r_hi, lo, hi, ts, inv, f_lo, f_hi, p1, p2, disc, ok,
                                  edge, okn, a)
        with np.errstate(invalid="ignore"):
            g = np.hstack([g, (dk * 2.0 * k2 / R)[:, None], (dh - dk * 2.0 * k2 / H)[:, None]])
        zero = np.zeros((len(d), 5))
    return np.where(valid, L, 0.0), np.where(valid[:, None], g, zero)


def _cone_size_terms(w, d2, k2, s0, s1, r_lo, r_hi, lo, hi, ts, inv, f_lo, f_hi, p1, p2, disc, ok, edge, okn, a):
    """dL/dk^2 and the base plane's dL/dH of every ray (see :func:`k_chord_cone_gradient`)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        qz2 = lambda t: (w[2] + t * d2) ** 2  # noqa: E731
        hb = np.where(d2 != 0.0, -1.0 / np.where(d2 != 0.0, d2, 1.0), 0.0)
        h0, h1 = np.where(d2 > 0, hb, 0.0), np.where(d2 < 0, hb, 0.0)
        # a > 0: the lateral ends, or the base plane's
        dk_pos = (np.where(r_hi <= s1, 0.5 * qz2(r_hi) * inv, 0.0) + np.where(r_lo >= s0, 0.5 * qz2(r_lo) * inv, 0.0))
        dh_pos = np.where(r_hi > s1, h1, 0.0) - np.where(r_lo < s0, h0, 0.0)
        dk_pos, dh_pos = np.where(ok, dk_pos, 0.0), np.where(ok, dh_pos, 0.0)
        dk_pos = np.where(edge, qz2(ts) * inv, dk_pos)
        dh_pos = np.where(edge, 0.0, dh_pos)
        # a < 0: two pieces, each from a plane or to a lateral end
        one, two = (p1 > 0) & (disc > 0), (p2 > 0) & (disc > 0)
        dk_neg = (np.where(one & (lo < s1), 0.5 * qz2(lo) * f_lo, 0.0)
                  - np.where(two & (hi > s0), 0.5 * qz2(hi) * f_hi, 0.0))
        dh_neg = (np.where(one, -h0 + np.where(lo < s1, 0.0, h1), 0.0)
                  + np.where(two, h1 - np.where(hi > s0, 0.0, h0), 0.0))
        dh_neg = np.where(disc <= 0, h1 - h0, dh_neg)
        dk_neg, dh_neg = np.where(okn, dk_neg, 0.0), np.where(okn, dh_neg, 0.0)
    dk = np.where(a > 0, dk_pos, np.where(a < 0, dk_neg, 0.0))
    dh = np.where(a > 0, dh_pos, np.where(a < 0, dh_neg, 0.0))
    return np.nan_to_num(dk), np.nan_to_num(dh)


def cone_chords_and_derivatives(F, d, C, R, H, R0, H0, V, size_cols, cell):
    """Chords L (N,) of unit rays d (N, 3) from F through the cone (apex C, base radius R, height
    H) and dL (N, k): along the 3-vectors of V (3, kv) from the gradient in the apex
    (:func:`cone_chord_gradients`, ``cell`` (N,) the rays' cells), then d/d radius_scale and d/d
    height_scale (``R0``, ``H0`` the declared sizes) when ``size_cols``."""
    L, g = cone_chord_gradients(F, d, C, R, H, cell, sizes=bool(size_cols))
    out = [g[:, :3] @ V]
    if size_cols:
        out += [(g[:, 3] * R0)[:, None], (g[:, 4] * H0)[:, None]]
    return L, np.hstack(out)
