"""Link marker shadows over the views of a rotation into tracks.

Method
------
Over a rotation each marker turns on a circle about the axis, so its shadow moves on a smooth
track: the *circular-orbit model* of :mod:`conecal.imaging.orbit`. :func:`link_tracks` works in
four steps (3 and 4 in :mod:`conecal.imaging.pieces`):

1. **Order.** Views are visited by stage angle (mod 360), starting after the largest angular
   gap, so unsorted views, partial scans and any step are handled alike.
2. **Online linking.** Every live track predicts its shadow at the next view from a
   least-squares fit of its last points: constant (one point), linear (two), then the harmonic
   basis ``1, sin, 1 - cos`` of the angle from the last point (locally a parabola; exact for a
   parallel beam), with the second harmonic added when the recent arc exceeds 100 deg (large
   steps). Detections are assigned per view by a gated global assignment
   (:func:`scipy.optimize.linear_sum_assignment`), established tracks first, then young ones, so
   that a young track never steals an established track's shadow. Gates follow each track's own
   prediction errors. A detection that falls in the gates of two established tracks while only
   one of them is served (two shadows merged into one blob that the detector did not flag) is
   left unassigned (``"ambiguous"``) rather than given to either. Flagged detections
   (``"merged"``, ``"edge"``, ...) are never linked. A track missing a view coasts on its
   prediction for a few views, then ends.
3. **Cleaning and joining.** Points far (10 noise levels) from their piece's circular-orbit
   fit are removed (a merged blob linked in); a piece that loses too many is dissolved. Each piece is fitted with the circular-orbit model; pieces without a common view
   whose joint fit stays at the noise level are merged, best pair first (markers leaving the
   detector and returning, the 360 -> 0 wrap, tracks broken at a merge).
4. **Gap filling.** Loose detections (from pieces too short to be fitted) are given to a track
   when the track's orbit model predicts them within a few noise levels and no other track is
   close; pieces still shorter than ``min_length`` are dissolved and reported.

:func:`conecal.imaging.triangulate.track_points` triangulates the tracks.

Only numpy and scipy are used.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from conecal.imaging.orbit import fit_orbit_model
from conecal.imaging.pieces import join_pieces

__all__ = ["Tracks", "link_tracks"]

_BIG = 1e12


@dataclass(frozen=True, eq=False)
class Tracks:
    """Marker tracks over the views of a scan.

    Attributes
    ----------
    uv_mm : ndarray, shape (n_tracks, n_views, 2)
        Shadow centre ``(u, v)`` of each track in each view (mm, u right, v up), NaN where the
        track has no detection. Views are in the order given to :func:`link_tracks`.
    detection_index : ndarray of int, shape (n_tracks, n_views)
        Index of the detection in its view's array, -1 where absent.
    unassigned : list of (int, int, str)
        Detections that belong to no track: ``(view, detection index, reason)``. Reasons are the
        detection's own flag (``"merged"``, ``"edge"``, ...), ``"ambiguous"`` (in the gates of
        two tracks, only one served: probably a merged blob), ``"off track"`` (far from the
        orbit model fitted to the rest of its track), ``"inconsistent track"`` (a piece that
        is not one marker's orbit), ``"short track"`` (a piece too short to be trusted),
        ``"non-finite"``.
    angles_deg : ndarray, shape (n_views,)
        Stage angle of each view, as given.
    rms_mm : ndarray, shape (n_tracks,)
        Root mean square residual of each track's circular-orbit model fit (NaN if too short).

    Examples
    --------
    >>> import numpy as np
    >>> t = Tracks(uv_mm=np.zeros((1, 2, 2)), detection_index=np.zeros((1, 2), int),
    ...            unassigned=[], angles_deg=np.array([0.0, 1.0]), rms_mm=np.zeros(1))
    >>> t.n_tracks, t.n_views, t.lengths.tolist()
    (1, 2, [2])
    """

    uv_mm: np.ndarray
    detection_index: np.ndarray
    unassigned: list = field(default_factory=list)
    angles_deg: np.ndarray | None = None
    rms_mm: np.ndarray | None = None

    @property
    def n_tracks(self) -> int:
        """Number of tracks."""
        return int(self.detection_index.shape[0])

    @property
    def n_views(self) -> int:
        """Number of views."""
        return int(self.detection_index.shape[1])

    @property
    def lengths(self) -> np.ndarray:
        """Number of views in which each track has a detection."""
        return (self.detection_index >= 0).sum(axis=1)


# ----------------------------------------------------------------------------- prediction


def _predict_established(tracks, t_new, h, depth: int = 8):
    """Predicted positions at t_new of tracks with three points or more, shape (T, 2).

    Weighted least squares on each track's last ``depth`` points, batched: the basis
    ``1, sin d, 1 - cos d`` of the angle d from the last point (scaled by the step h), or with
    the second harmonic when the recent arc exceeds 100 deg.
    """
    T = len(tracks)
    ts = np.zeros((T, depth))
    Y = np.zeros((T, depth, 2))
    W = np.zeros((T, depth))
    n = np.empty(T, dtype=int)
    for i, tr in enumerate(tracks):
        m = min(len(tr.t), depth)
        n[i] = m
        ts[i, :m] = tr.t[-m:]
        Y[i, :m] = tr.uv[-m:]
        W[i, :m] = 1.0
    last = ts[np.arange(T), n - 1]
    d = np.where(W > 0, ts - last[:, None], 0.0)
    x = (t_new - last)[:, None]
    arc = last - ts[:, 0]
    second = (n >= 6) & (arc > math.radians(100.0))
    out = np.empty((T, 2))
    for grp in (second, ~second):
        if not np.any(grp):
            continue
        dg, xg = d[grp], x[grp]
        if grp is second:
            basis = lambda q: np.stack([np.ones_like(q), np.sin(q), 1 - np.cos(q),
                                        np.sin(2 * q), 1 - np.cos(2 * q)], axis=-1)
        else:
            basis = lambda q: np.stack([np.ones_like(q), np.sin(q) / h, (1 - np.cos(q)) / h ** 2], axis=-1)
        B = basis(dg) * W[grp][..., None]
        N = np.einsum("tki,tkj->tij", B, B)
        N = N + 1e-10 * np.trace(N, axis1=1, axis2=2)[:, None, None] * np.eye(N.shape[1])
        r = np.einsum("tki,tkc->tic", B, Y[grp])
        coef = np.linalg.solve(N, r)
        out[grp] = np.einsum("ti,tic->tc", basis(xg)[:, 0, :], coef)
    return out


class _Track:
    __slots__ = ("views", "t", "uv", "det", "e2", "n_innov", "missed")

    def __init__(self, view, t, uv, det):
        self.views, self.t, self.uv, self.det = [view], [t], [uv], [det]
        self.e2 = np.zeros(2)
        self.n_innov = 0
        self.missed = 0

    def __len__(self):
        return len(self.views)


def _view_order(angles_deg):
    """Visiting order and unwrapped angles (rad): by angle mod 360, after the largest gap."""
    a = np.mod(np.asarray(angles_deg, dtype=float), 360.0)
    order = np.argsort(a, kind="stable")
    s = a[order]
    if s.size > 1:
        gaps = np.diff(s)
        wrap = s[0] + 360.0 - s[-1]
        k = int(np.argmax(gaps))
        if gaps[k] > wrap + 1e-9:
            order = np.concatenate([order[k + 1:], order[:k + 1]])
    t = np.radians(np.mod(np.asarray(angles_deg, dtype=float), 360.0)[order])
    t = t[0] + np.mod(t - t[0], 2 * np.pi)
    # keep it non-decreasing (duplicates of the first angle at the end stay at + 2 pi)
    for i in range(1, t.size):
        if t[i] < t[i - 1] - 1e-12:
            t[i] += 2 * np.pi
    return order, t


# ----------------------------------------------------------------------------- linking


def link_tracks(detections, angles_deg, *, flags=None, max_missed: int = 3, max_coast_deg: float = 12.0,
                min_length: int = 3,
                noise_mm: float = 0.005, gate_sigmas: float = 6.0, join: bool = True,
                speed_mm_per_rad=None) -> Tracks:
    """Link shadow detections over the views into marker tracks.

    Parameters
    ----------
    detections : sequence of array_like, each of shape (n_i, 2)
        Shadow centres ``(u, v)`` in mm (u right, v up seen from the source), one array per view.
    angles_deg : array_like, shape (n_views,)
        Stage angle of each view (any order, any step, any coverage).
    flags : sequence of sequences of str or None, optional
        Per view, per detection: a falsy value for a good detection, otherwise a flag
        (``"merged"``, ``"edge"``, ...). Flagged detections are never linked; they are reported
        in :attr:`Tracks.unassigned` with their flag as the reason.
    max_missed : int
        Views an established track may miss in a row (merges, gaps) before it ends; the pieces
        are joined afterwards.
    max_coast_deg : float
        Largest angle a track may coast on its prediction without a detection; beyond it the
        track ends (with 10 deg steps or more, a track that misses a view ends at once).
    min_length : int
        Tracks with fewer detections are dissolved (reason ``"short track"``).
    noise_mm : float
        Expected detection noise per coordinate (mm); the floor of every gate and of the
        joining tolerance. The noise actually found is used when larger.
    gate_sigmas : float
        Gate half-width in units of a track's prediction error.
    join : bool
        Join pieces with the circular-orbit model, and fill gaps.
    speed_mm_per_rad : (float, float), optional
        Largest shadow speed in u and v (mm per radian of stage angle), for the gates of tracks
        with one or two points. Default: from the spread of all detections (the half range of
        u; for v, from its spread about the median and a quarter of its largest size); give it when the markers' orbits are wider than the
        detector.

    Returns
    -------
    Tracks

    Examples
    --------
    >>> import numpy as np
    >>> th = np.radians(np.arange(0, 360, 5.0))
    >>> dets = [np.array([[40 * np.sin(a), 5.0], [40 * np.sin(a + 2.0), -5.0]]) for a in th]
    >>> tr = link_tracks(dets, np.degrees(th))
    >>> tr.n_tracks, tr.lengths.tolist()
    (2, [72, 72])
    """
    angles_deg = np.asarray(angles_deg, dtype=float).ravel()
    n_views = angles_deg.size
    dets = _checked_detections(detections, angles_deg, flags)
    unassigned, usable = _usable_detections(dets, flags)

    order, tun = _view_order(angles_deg)
    steps = np.diff(tun)
    typical = float(np.median(steps[steps > 1e-9])) if np.any(steps > 1e-9) else math.radians(1.0)
    speed = _shadow_speed(dets, usable, speed_mm_per_rad)

    opts = dict(max_missed=max_missed, max_coast=math.radians(max_coast_deg), noise=noise_mm,
                gate_sigmas=gate_sigmas, typical=typical)
    tracks, ambiguous = _online_measured(dets, usable, order, tun, speed, speed_mm_per_rad is None, opts)
    pieces = [(np.array(tr.views), np.array(tr.t), np.array(tr.uv), np.array(tr.det)) for tr in tracks]
    for (k, j) in sorted(ambiguous):
        unassigned.append((k, j, "ambiguous"))

    view_t = np.empty(n_views)
    view_t[order] = tun
    if join:
        pieces = join_pieces(pieces, dets, usable, view_t, typical, noise_mm, gate_sigmas, unassigned)
    final = _long_pieces(pieces, min_length, unassigned)
    uv, di, rms = _track_arrays(final, n_views)
    un = _unique_unassigned(unassigned, di)
    return Tracks(uv_mm=uv, detection_index=di, unassigned=un, angles_deg=angles_deg.copy(), rms_mm=rms)


def _online_measured(dets, usable, order, tun, speed, remeasure, opts):
    """Tracks and ambiguous detections of :func:`_online`; with ``remeasure``, linked again with
    a larger speed when the tracks found move faster than ``speed``."""
    tracks, ambiguous = _online(dets, usable, order, tun, speed, **opts)
    if remeasure:
        # the shadows may move faster than the detector's extent suggests (orbits wider than
        # the detector): measure the speed on the tracks found and link again if needed
        measured = _measured_speed(tracks, opts["typical"])
        if measured is not None and np.any(1.2 * measured > speed):
            speed = np.maximum(speed, 1.4 * measured)
            tracks, ambiguous = _online(dets, usable, order, tun, speed, **opts)
    return tracks, ambiguous


def _checked_detections(detections, angles_deg, flags):
    """The detections as float arrays of shape (n_i, 2), checked against the angles and flags."""
    n_views = angles_deg.size
    if len(detections) != n_views:
        raise ValueError(f"{len(detections)} detection arrays for {n_views} angles")
    if not np.all(np.isfinite(angles_deg)):
        raise ValueError("stage angles must be finite")
    dets = []
    for d in detections:
        d = np.asarray(d, dtype=float)
        if d.size == 0:
            d = d.reshape(0, 2)
        if d.ndim != 2 or d.shape[1] != 2:
            raise ValueError("each view's detections must be an array of shape (n, 2)")
        dets.append(d)
    if flags is not None and len(flags) != n_views:
        raise ValueError(f"{len(flags)} flag lists for {n_views} views")
    return dets


def _usable_detections(dets, flags):
    """The (view, detection, reason) of non-finite and flagged detections, and per view the rest."""
    unassigned = []
    usable = []
    for k, d in enumerate(dets):
        ok = np.all(np.isfinite(d), axis=1)
        f = None if flags is None else flags[k]
        if f is not None and len(f) != d.shape[0]:
            raise ValueError(f"view {k}: {len(f)} flags for {d.shape[0]} detections")
        for j in range(d.shape[0]):
            if not ok[j]:
                unassigned.append((k, j, "non-finite"))
                ok[j] = False
            elif f is not None and f[j]:
                unassigned.append((k, j, str(f[j])))
                ok[j] = False
        usable.append(np.flatnonzero(ok))
    return unassigned, usable


def _shadow_speed(dets, usable, speed_mm_per_rad):
    """Largest shadow speed (u, v) in mm/rad: as given, or from the spread of the detections."""
    n_views = len(dets)
    allpts = np.concatenate([dets[k][usable[k]] for k in range(n_views)] + [np.zeros((0, 2))])
    if speed_mm_per_rad is None:
        if allpts.shape[0]:
            lo, hi = np.percentile(allpts[:, 0], [0.5, 99.5])
            su = 0.5 * (hi - lo)
            sv = np.percentile(np.abs(allpts[:, 1] - np.median(allpts[:, 1])), 99.5)
        else:
            su = sv = 1.0
        # v: the magnification modulation, up to about a quarter of |v| per radian
        vmax = float(np.percentile(np.abs(allpts[:, 1]), 99.5)) if allpts.shape[0] else 1.0
        speed = np.array([1.3 * su + 1.0, 0.6 * sv + 0.25 * vmax + 0.5])
    else:
        speed = np.array([float(speed_mm_per_rad[0]), float(speed_mm_per_rad[1])])
    return speed


def _long_pieces(pieces, min_length, unassigned):
    """Pieces of at least ``min_length`` detections, sorted by mean v then first view; the
    detections of the others are reported as ``"short track"``."""
    final, short = [], []
    for p in pieces:
        (final if p[0].size >= min_length else short).append(p)
    for p in short:
        for k, j in zip(p[0], p[3]):
            unassigned.append((int(k), int(j), "short track"))
    # order: by mean v, then first view
    final.sort(key=lambda p: (-float(np.mean(p[2][:, 1])), int(p[0].min())))
    return final


def _track_arrays(final, n_views):
    """Per track and view: the shadow (u, v), the detection index, and the orbit-fit rms."""
    n_tr = len(final)
    uv = np.full((n_tr, n_views, 2), np.nan)
    di = np.full((n_tr, n_views), -1, dtype=int)
    rms = np.full(n_tr, np.nan)
    for i, (vw, t, puv, pdet) in enumerate(final):
        uv[i, vw] = puv
        di[i, vw] = pdet
        if vw.size >= 6:
            _, r = fit_orbit_model(t, puv)
            rms[i] = float(np.sqrt(np.mean(r ** 2)))
    return uv, di, rms


def _unique_unassigned(unassigned, di):
    """The unassigned list without duplicates and without detections in a track, sorted."""
    n_tr = di.shape[0]
    in_track = {(int(k), int(j)) for i in range(n_tr) for k, j in zip(np.flatnonzero(di[i] >= 0), di[i][di[i] >= 0])}
    seen, un = set(), []
    for k, j, why in unassigned:
        if (k, j) in in_track or (k, j) in seen:
            continue
        seen.add((k, j))
        un.append((k, j, why))
    un.sort()
    return un


def _measured_speed(tracks, typical):
    """Largest shadow speed (u, v) in mm/rad along tracks of four points or more, or None."""
    v = []
    for tr in tracks:
        if len(tr) < 4:
            continue
        t = np.asarray(tr.t)
        uv = np.asarray(tr.uv)
        dt = np.diff(t)
        ok = (dt > 1e-9) & (dt <= 1.5 * typical)
        if np.any(ok):
            v.append(np.abs(np.diff(uv, axis=0)[ok]) / dt[ok, None])
    if not v:
        return None
    return np.max(np.concatenate(v), axis=0)


def _online(dets, usable, order, tun, speed, *, max_missed, max_coast, noise, gate_sigmas, typical):
    """One pass of prediction and gated global assignment over the views, in angle order."""
    tracks: list[_Track] = []
    live: list[_Track] = []
    ambiguous = set()
    for pos, k in enumerate(order):
        t_k = tun[pos]
        cand = usable[k]
        pts = dets[k][cand]
        free = np.ones(cand.size, bool)
        served = set()
        # tiers: established (>= 3 points), then two points, then one point
        tiers = [[tr for tr in live if len(tr) >= 3], [tr for tr in live if len(tr) == 2],
                 [tr for tr in live if len(tr) == 1]]
        for tier_no, tier in enumerate(tiers):
            if not tier or not np.any(free):
                continue
            preds, gates = _tier_gates(tier_no, tier, t_k, speed, noise, gate_sigmas, typical)
            _serve_tier(tier_no, tier, preds, gates, k, t_k, cand, pts, free, served, ambiguous)
        # unserved tracks coast, or end
        nxt = tun[pos + 1] if pos + 1 < tun.size else np.inf
        live = _continuing(live, served, nxt, max_missed, max_coast)
        for j in np.flatnonzero(free):
            tr = _Track(int(k), float(t_k), pts[j].copy(), int(cand[j]))
            tracks.append(tr)
            live.append(tr)
    return tracks, ambiguous


def _tier_gates(tier_no, tier, t_k, speed, noise, gate_sigmas, typical):
    """Predicted shadow and gate half-widths (u, v) at angle ``t_k`` of each track of a tier
    (0: established, 1: two points, 2: one point)."""
    floor = gate_sigmas * noise
    last_t = np.array([tr.t[-1] for tr in tier])
    dt_last = np.maximum(t_k - last_t, 0.0)
    if tier_no == 0:
        preds = _predict_established(tier, t_k, typical)
        e2 = np.array([tr.e2 for tr in tier])
        fresh = np.array([tr.n_innov < 3 for tr in tier])
        base = gate_sigmas * np.sqrt(noise ** 2 + e2)
        # not yet measured: the extrapolation error of the harmonic basis, at most
        base = base + fresh[:, None] * (speed[None, :] * dt_last[:, None] ** 3 + 4 * floor)
        growth = np.maximum(1.0, dt_last / typical) ** 2
        gates = base * growth[:, None]
    elif tier_no == 1:
        u1 = np.array([tr.uv[-1] for tr in tier])
        u0 = np.array([tr.uv[-2] for tr in tier])
        dt12 = np.array([tr.t[-1] - tr.t[-2] for tr in tier])
        ratio = np.where(dt12 > 1e-12, dt_last / np.maximum(dt12, 1e-12), 0.0)
        preds = u1 + (u1 - u0) * ratio[:, None]
        gates = speed[None, :] * (dt_last * (dt_last + dt12))[:, None] + 3 * floor
    else:
        preds = np.array([tr.uv[-1] for tr in tier])
        gates = speed[None, :] * np.maximum(dt_last, 1e-6)[:, None] + 3 * floor
    return preds, gates


def _serve_tier(tier_no, tier, preds, gates, k, t_k, cand, pts, free, served, ambiguous):
    """Assign the free detections of view ``k`` to the tracks of a tier within their gates
    (global assignment); extend the tracks served, mark the detections used or ambiguous."""
    fidx = np.flatnonzero(free)
    P = pts[fidx]
    dd = (P[None, :, :] - preds[:, None, :]) / gates[:, None, :]
    cost = np.sum(dd * dd, axis=2)
    inside = cost <= 1.0
    if not inside.any():
        return
    rows, cols = linear_sum_assignment(np.where(inside, cost, _BIG))
    assigned = {int(r): int(cc) for r, cc in zip(rows, cols) if inside[r, cc]}
    # a merged blob the detector did not flag: one detection in the gates of two
    # established tracks, only one of them served
    bad = set()
    if tier_no == 0:
        for r, cc in assigned.items():
            for r2 in np.flatnonzero(inside[:, cc]):
                if r2 != r and int(r2) not in assigned:
                    bad.add(cc)
    for r, cc in assigned.items():
        if cc in bad:
            continue
        j = fidx[cc]
        tr = tier[r]
        if tier_no == 0:
            innov2 = (pts[j] - preds[r]) ** 2
            tr.e2 = innov2 if tr.n_innov == 0 else np.maximum(0.85 * tr.e2, innov2)
            tr.n_innov += 1
        tr.views.append(int(k))
        tr.t.append(float(t_k))
        tr.uv.append(pts[j].copy())
        tr.det.append(int(cand[j]))
        tr.missed = 0
        served.add(id(tr))
        free[j] = False
    for cc in bad:
        j = fidx[cc]
        free[j] = False
        ambiguous.add((int(k), int(cand[j])))


def _continuing(live, served, nxt, max_missed, max_coast):
    """The live tracks that go on: served, or coasting within the allowed misses and angle."""
    still = []
    for tr in live:
        if id(tr) not in served:
            tr.missed += 1
            limit = max_missed if len(tr) >= 3 else 1
            if tr.missed > limit or nxt - tr.t[-1] > max_coast + 1e-9:
                continue
        still.append(tr)
    return still
