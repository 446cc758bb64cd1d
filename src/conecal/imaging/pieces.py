"""Pieces of tracks made whole: cleaned against, joined by and gap-filled with the circular-orbit model.

Steps 3 and 4 of :func:`conecal.imaging.track.link_tracks`: points far (10 noise levels) from
their piece's circular-orbit fit (:mod:`conecal.imaging.orbit`) are removed (a merged blob
linked in) and a piece that loses too many is dissolved; pieces without a common view whose
joint fit stays at the noise level are merged, best pair first (markers leaving the detector
and returning, the 360 -> 0 wrap, tracks broken at a merge); loose detections are given to a
track whose orbit model predicts them within a few noise levels when no other track is close.
"""

from __future__ import annotations

import numpy as np

from conecal.numerics import wrap_angle
from conecal.imaging.orbit import fit_orbit_model, orbit_uv

__all__ = ["join_pieces"]


def join_pieces(pieces, dets, usable, view_t, typical, noise_mm, gate_sigmas, unassigned) -> list:
    """Pieces cleaned, joined with the circular-orbit model, gap-filled and cleaned again.

    Parameters
    ----------
    pieces : list of (views, t, uv, det)
        Each piece of a track: its view indices, unwrapped stage angles (rad), shadows (mm,
        shape (n, 2)) and detection indices, in angle order.
    dets, usable : list
        Per view, the detections (shape (n_i, 2)) and the indices of those that may be linked.
    view_t : ndarray, shape (n_views,)
        Unwrapped stage angle (rad) of each view.
    typical : float
        The typical angular step (rad).
    noise_mm : float
        The expected detection noise; the noise found on the pieces is used when larger.
    gate_sigmas : float
        Gate half-width of the gap filling, in noise levels of a track's fit.
    unassigned : list
        ``(view, detection, reason)`` of the detections removed is appended here.

    Returns
    -------
    list of (views, t, uv, det)
    """
    sigma = _noise_level(pieces, noise_mm)
    pieces = _clean_pieces(pieces, sigma, unassigned)
    pieces = _merge_pieces(pieces, sigma)
    pieces, _ = _fill_gaps(pieces, dets, usable, view_t, typical, sigma, gate_sigmas)
    pieces = _clean_pieces(pieces, sigma, unassigned)
    return pieces


def _noise_level(pieces, noise_mm):
    """Detection noise per coordinate: the median orbit-fit residual of the longer pieces."""
    r = []
    for p in pieces:
        if p[0].size >= 12:
            _, res = fit_orbit_model(p[1], p[2])
            r.append(float(np.sqrt(np.mean(res ** 2))))
    return max(noise_mm, float(np.median(r)) if r else noise_mm)


def _clean_pieces(pieces, sigma, unassigned, min_points: int = 8, keep_fraction: float = 0.6):
    """Remove points off a piece's orbit model (a merged blob linked in, a wrong link).

    Points whose residual exceeds ``10 sigma`` are removed, the worst first, and the model is
    refitted; a piece that loses more than ``1 - keep_fraction`` of its points is not one
    marker's track and is dissolved. Pieces too short to be checked are kept as they are.
    """
    out = []
    thr = 10.0 * sigma
    for p in pieces:
        n0 = p[0].size
        if n0 < min_points:
            out.append(p)
            continue
        keep = np.ones(n0, bool)
        ok = False
        for _ in range(40):
            if keep.sum() < max(min_points, keep_fraction * n0):
                break
            _, r = fit_orbit_model(p[1][keep], p[2][keep])
            d = np.linalg.norm(r, axis=1)
            if d.max() <= thr:
                ok = True
                break
            idx = np.flatnonzero(keep)
            keep[idx[d > max(thr, 0.5 * d.max())]] = False
        if not ok:
            for k, j in zip(p[0], p[3]):
                unassigned.append((int(k), int(j), "inconsistent track"))
            continue
        for k, j in zip(p[0][~keep], p[3][~keep]):
            unassigned.append((int(k), int(j), "off track"))
        out.append(tuple(a[keep] for a in p))
    return out


def _merge_pieces(pieces, noise_mm, min_points: int = 4):
    # noise_mm: the noise level found (see _noise_level)
    """Greedy merging of pieces whose joint circular-orbit fit stays at the noise level."""
    long_ = [p for p in pieces if p[0].size >= min_points]
    rest = [p for p in pieces if p[0].size < min_points]
    if len(long_) < 2:
        return long_ + rest
    sigma = noise_mm

    def sub(p, m=60):
        if p[0].size <= m:
            return p[1], p[2]
        i = np.linspace(0, p[0].size - 1, m).round().astype(int)
        return p[1][i], p[2][i]

    def joint_cost(a, b):
        if a[0].size + b[0].size < 8 or not set(a[0].tolist()).isdisjoint(b[0].tolist()):
            return np.inf
        ta, uva = sub(a)
        tb, uvb = sub(b)
        p, r = fit_orbit_model(np.concatenate([ta, tb]), np.concatenate([uva, uvb]))
        if abs(complex(p[6], p[7])) > 0.9:
            return np.inf
        rr = np.sqrt(np.mean(r ** 2))
        mx = np.abs(r).max()
        if rr > 3.0 * sigma or mx > 10.0 * sigma:
            return np.inf
        return rr / sigma

    alive = list(long_)
    C = np.full((len(alive), len(alive)), np.inf)
    for i in range(len(alive)):
        for j in range(i + 1, len(alive)):
            C[i, j] = joint_cost(alive[i], alive[j])
    while len(alive) > 1 and np.isfinite(C).any():
        i, j = np.unravel_index(np.argmin(C), C.shape)
        a, b = alive[i], alive[j]
        merged = tuple(np.concatenate([a[q], b[q]]) for q in range(4))
        o = np.argsort(merged[1], kind="stable")
        merged = tuple(m[o] for m in merged)
        keep = [q for q in range(len(alive)) if q not in (i, j)]
        alive = [alive[q] for q in keep] + [merged]
        C = C[np.ix_(keep, keep)]
        C = np.pad(C, ((0, 1), (0, 1)), constant_values=np.inf)
        n = len(alive) - 1
        for q in range(n):
            C[q, n] = joint_cost(alive[q], alive[n])
    return alive + rest


def _fill_gaps(pieces, dets, usable, view_t, step, noise_mm, gate_sigmas):
    """Give loose detections (short pieces) to a fitted track that predicts them, if unambiguous."""
    fitted = [p for p in pieces if p[0].size >= 6]
    loose = [p for p in pieces if p[0].size < 6]
    if not fitted or not loose:
        return pieces, 0
    models = []
    for p in fitted:
        par, r = fit_orbit_model(p[1], p[2])
        rr = max(float(np.sqrt(np.mean(r ** 2))), noise_mm)
        models.append((par, rr))
    n_views = view_t.size
    # prediction of every fitted track in every view, and whether the view is near its arc
    pred = np.stack([orbit_uv(par, view_t) for par, _ in models])  # (T, V, 2)
    near = np.zeros((len(fitted), n_views), bool)
    for i, p in enumerate(fitted):
        ang = wrap_angle(view_t[:, None] - p[1][None, :])
        near[i] = np.min(np.abs(ang), axis=1) <= 3.5 * step + 1e-9
        near[i, p[0]] = False  # a view it already has
    claims = {}
    for lp in loose:
        for idx in range(lp[0].size):
            k, j = int(lp[0][idx]), int(lp[3][idx])
            x = lp[2][idx]
            d = np.linalg.norm(pred[:, k, :] - x[None, :], axis=1)
            tol = np.array([gate_sigmas * m[1] for m in models])
            hit = np.flatnonzero((d <= tol) & near[:, k])
            close = np.flatnonzero((d <= 10 * tol) & near[:, k])
            if hit.size == 1 and close.size == 1:
                claims.setdefault((int(hit[0]), k), []).append((j, x, lp, idx))
    used = set()
    add = {i: [] for i in range(len(fitted))}
    for (i, k), lst in claims.items():
        if len(lst) != 1:
            continue
        j, x, lp, idx = lst[0]
        add[i].append((k, view_t[k], x, j))
        used.add((id(lp), idx))
    new_fitted = []
    for i, p in enumerate(fitted):
        if add[i]:
            vw = np.concatenate([p[0], [a[0] for a in add[i]]])
            t = np.concatenate([p[1], [a[1] for a in add[i]]])
            uv = np.concatenate([p[2], np.array([a[2] for a in add[i]])])
            de = np.concatenate([p[3], [a[3] for a in add[i]]])
            o = np.argsort(t, kind="stable")
            p = (vw[o], t[o], uv[o], de[o])
        new_fitted.append(p)
    new_loose = []
    for lp in loose:
        keep = [idx for idx in range(lp[0].size) if (id(lp), idx) not in used]
        if keep:
            new_loose.append(tuple(a[keep] for a in lp))
    return new_fitted + new_loose, len(used)
