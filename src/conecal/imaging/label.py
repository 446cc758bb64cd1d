"""Assign marker tracks to a phantom's labels by the geometry they imply.

Method
------
1. **Triangulate.** Each track is triangulated with a nominal ideal geometry
   (:func:`conecal.imaging.triangulate.track_points`); tracks seen in too few views, or whose
   reprojection residual is far beyond the others' (two markers mixed in one track), are left
   out.
2. **Propose.** The phantom's pose is unknown and the nominal geometry rough, so the design
   points ``d`` are matched to the triangulated points ``x`` by a similarity
   ``x = s R d + t`` (rotation, translation, scale). Candidates come from scale-free invariants:
   (a) for a few well-spread triples of the longest tracks, every ordered triple of design
   points whose triangle has the same side ratios (the distance profile of the triple,
   normalised by its scale) gives an exact three-point similarity; (b) the Hungarian
   assignment between the sorted distance profiles of every track and every design point
   (normalised by their median) gives one more.
3. **Verify.** Each candidate similarity maps every design point into the object frame; the
   Hungarian method (:func:`scipy.optimize.linear_sum_assignment`) matches them to the tracks
   within a gate (a quarter of the smallest design spacing), the similarity is refitted on the
   matches (Kabsch / Umeyama, proper rotations only), twice, and matches whose residual is far
   beyond the others' are dropped: a track that matches no label is reported, never forced.
4. **Rank.** Distinct labellings are ranked by the number of matched tracks, then by the root
   mean square residual. Those within noise of the best are *equivalent* (a symmetric design:
   ring, column, helix, two balls); all are returned, the best is picked and the choice is
   written in the notes. ``max_tilt_deg`` (the design's +h axis points up, within that angle)
   removes the up/down flips.

Only numpy and scipy are used.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import itertools
import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from conecal.numerics import similarity_fit

from .track import Tracks
from .triangulate import track_points, track_reprojection_rms

__all__ = ["Labelling", "label_tracks", "similarity_fit", "provisional_points"]

_BIG = 1e12


@dataclass(frozen=True, eq=False)
class Labelling:
    """Result of :func:`label_tracks`.

    Attributes
    ----------
    label_of_track : dict[int, str]
        Track index -> label, the chosen labelling.
    unlabelled_tracks : list[int]
        Tracks given no label (too short, inconsistent, or matching no design point).
    equivalent : list[dict[int, str]]
        Every labelling within noise of the best, ranked by residual; ``equivalent[0]`` is
        ``label_of_track``. More than one means the design is symmetric for the data.
    equivalent_rms_mm : list[float]
        Residual of each equivalent labelling.
    rms_mm : float
        Root mean square distance between the matched triangulated points and the transformed
        design points (object frame, mm).
    scale : float
        Similarity scale s in ``x = s R d + t`` (design to triangulated points).
    rotation : ndarray, shape (3, 3)
        R: its columns are the design's t, s, h axes in the object frame.
    translation_mm : ndarray, shape (3,)
        t.
    points_mm : ndarray, shape (n_tracks, 3)
        Triangulated point of every track (NaN when not triangulated).
    residual_mm : dict[int, float]
        Per labelled track, the distance to its transformed design point.
    notes : list[str]
        What was decided and why (equivalent labellings, tracks left out).

    Examples
    --------
    >>> import numpy as np
    >>> lab = Labelling(label_of_track={0: "a"}, unlabelled_tracks=[], equivalent=[{0: "a"}],
    ...                 equivalent_rms_mm=[0.0], rms_mm=0.0, scale=1.0, rotation=np.eye(3),
    ...                 translation_mm=np.zeros(3), points_mm=np.zeros((1, 3)))
    >>> lab.labels_of_tracks([0, 1])
    ['a', None]
    """

    label_of_track: dict
    unlabelled_tracks: list
    equivalent: list
    equivalent_rms_mm: list
    rms_mm: float
    scale: float
    rotation: np.ndarray
    translation_mm: np.ndarray
    points_mm: np.ndarray
    residual_mm: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    def labels_of_tracks(self, track_indices) -> list:
        """Label of each given track, None when unlabelled.

        Parameters
        ----------
        track_indices : iterable of int

        Returns
        -------
        list of str or None

        Examples
        --------
        >>> import numpy as np
        >>> Labelling({1: "b"}, [0], [{1: "b"}], [0.0], 0.0, 1.0, np.eye(3), np.zeros(3),
        ...           np.zeros((2, 3))).labels_of_tracks([0, 1])
        [None, 'b']
        """
        return [self.label_of_track.get(int(i)) for i in track_indices]


def _min_spacing(D):
    if D.shape[0] < 2:
        return 1.0
    d = np.linalg.norm(D[:, None] - D[None], axis=2)
    return float(d[np.triu_indices(D.shape[0], 1)].min())


def _profiles(X):
    d = np.linalg.norm(X[:, None] - X[None], axis=2)
    n = X.shape[0]
    med = np.median(d[np.triu_indices(n, 1)]) if n > 1 else 1.0
    return np.sort(d, axis=1)[:, 1:] / max(med, 1e-12)


def label_tracks(tracks, angles_deg, points_mm, *, Fx_mm: float, D_mm: float,
                 principal_point_mm=(0.0, 0.0), max_tilt_deg: float | None = None,
                 scale_range=(0.5, 2.0), min_views: int = 3, equivalent_tol_mm: float | None = None,
                 max_track_rms_mm: float | None = None, n_base: int = 16) -> Labelling:
    """Assign tracks to the phantom's labels by the 3D geometry they imply.

    Parameters
    ----------
    tracks : Tracks
        From :func:`conecal.imaging.track.link_tracks`.
    angles_deg : array_like, shape (n_views,)
        Stage angles of the views.
    points_mm : dict[str, array_like of shape (3,)]
        The design: label -> coordinates in the phantom's own frame (t, s, h), mm.
    Fx_mm, D_mm : float
        Nominal source-to-axis distance (the source at ``(Fx, 0, 0)``) and source-to-detector
        distance D, named as in :mod:`conecal.model.parameters` (rough is fine: a scale is fitted).
    principal_point_mm : (float, float)
        Nominal projection of the source on the detector ``(Pu, Pv)``.
    max_tilt_deg : float, optional
        If given, the design's +h axis must point within this angle of the rotation axis +z
        (the phantom stands upright): removes the up/down flips of helices, columns, rings and
        two balls. Default: any orientation.
    scale_range : (float, float)
        Allowed similarity scale (the nominal geometry's magnification error).
    min_views : int
        Tracks seen in fewer views are not labelled.
    equivalent_tol_mm : float, optional
        Labellings whose residual is within this of the best are equivalent. Default:
        ``0.5 * rms_best + 2 % of the smallest design spacing``.
    max_track_rms_mm : float, optional
        Tracks whose reprojection residual exceeds this are not labelled. Default: five times
        the median over tracks plus 0.05 mm, at most 2 mm (a track of one marker reprojects
        within the nominal geometry's error; a track that mixes markers does not).
    n_base : int
        Number of base triples of tracks tried.

    Returns
    -------
    Labelling

    Examples
    --------
    >>> import numpy as np
    >>> from conecal.imaging.track import Tracks
    >>> from conecal.imaging.triangulate import project_ideal
    >>> design = {"a": [0, 0, -10.0], "b": [20.0, 0, 0], "c": [0, 15.0, 12.0]}
    >>> ang = np.arange(0, 360, 10.0)
    >>> uv = project_ideal(np.array(list(design.values()))[[2, 0, 1]], ang, 200.0, 400.0, (0, 0))
    >>> tr = Tracks(uv, np.zeros(uv.shape[:2], int), [], ang)
    >>> label_tracks(tr, ang, design, Fx_mm=200.0, D_mm=400.0).label_of_track
    {0: 'c', 1: 'a', 2: 'b'}
    """
    uv = np.asarray(tracks.uv_mm if isinstance(tracks, Tracks) else tracks, dtype=float)
    labels = list(points_mm.keys())
    D = np.array([np.asarray(points_mm[k], dtype=float).reshape(3) for k in labels])
    n = len(labels)
    if n == 0:
        raise ValueError("the phantom has no points")
    n_tracks = uv.shape[0]
    notes = []
    X, ok, pb = _triangulated_problem(uv, angles_deg, labels, D, Fx_mm, D_mm, principal_point_mm,
                                      min_views, max_track_rms_mm, scale_range, max_tilt_deg, notes)
    cands = _candidate_labellings(pb, n_base)
    if not cands:
        notes.append("no labelling found: no similarity maps the design onto the triangulated tracks")
        return Labelling({}, sorted(set(range(n_tracks))), [], [], float("nan"), float("nan"),
                         np.full((3, 3), np.nan), np.full(3, np.nan), X, {}, notes)
    best_key, best_rms, s, R, t, eq, tol = _rank_candidates(pb, cands, equivalent_tol_mm)
    label_of_track = _labelling_of(pb, best_key, s, R, t, notes)
    residual, rms_best = _label_residuals(pb, X, label_of_track, best_key, s, R, t)
    equivalent = [label_of_track] + [_labelling_of(pb, k, v[1], v[2], v[3]) for k, v in eq[1:]]
    unl = sorted(set(range(n_tracks)) - set(label_of_track))
    _outcome_notes(notes, n, best_key, eq, tol, max_tilt_deg, [i for i in unl if ok[i]],
                   sorted(set(labels) - set(label_of_track.values())))
    return Labelling(
        label_of_track=label_of_track, unlabelled_tracks=unl,
        equivalent=equivalent, equivalent_rms_mm=[float(v[0]) for _, v in eq],
        rms_mm=rms_best, scale=float(s), rotation=R, translation_mm=np.asarray(t, float),
        points_mm=X, residual_mm=residual, notes=notes)


@dataclass(frozen=True, eq=False)
class _Problem:
    """One labelling problem: the design and the usable triangulated tracks."""

    labels: list             # design labels, in the order of the rows of D
    D: np.ndarray            # design points, shape (n, 3)
    P: np.ndarray            # triangulated points of the usable tracks, shape (m, 3)
    use: np.ndarray          # track index of each row of P
    nv: np.ndarray           # number of views of every track
    views_of: list           # set of views of every track
    dmin: float              # smallest design spacing
    scale_range: tuple       # allowed similarity scale
    cos_tilt: float | None   # smallest allowed cosine of the +h axis tilt, or None

    @property
    def n(self):
        return self.D.shape[0]

    @property
    def m(self):
        return self.P.shape[0]


def _triangulated_problem(uv, angles_deg, labels, D, Fx_mm, D_mm, principal_point_mm,
                          min_views, max_track_rms_mm, scale_range, max_tilt_deg, notes):
    """Triangulated points of every track, the mask of usable tracks, and the labelling problem."""
    n_tracks = uv.shape[0]
    pp = (float(principal_point_mm[0]), float(principal_point_mm[1]))
    X = track_points(uv, angles_deg, Fx_mm=Fx_mm, D_mm=D_mm, principal_point_mm=pp)
    rms = track_reprojection_rms(uv, X, angles_deg, Fx_mm=Fx_mm, D_mm=D_mm, principal_point_mm=pp)
    nv, ok = _usable_tracks(uv, X, rms, min_views, max_track_rms_mm, notes)
    use = np.flatnonzero(ok)
    pb = _Problem(
        labels=labels, D=D, P=X[use], use=use, nv=nv,
        views_of=[set(np.flatnonzero(np.all(np.isfinite(uv[i]), axis=-1)).tolist()) for i in range(n_tracks)],
        dmin=_min_spacing(D), scale_range=scale_range,
        cos_tilt=None if max_tilt_deg is None else math.cos(math.radians(max_tilt_deg)))
    return X, ok, pb


def _label_residuals(pb, X, label_of_track, best_key, s, R, t):
    """Per labelled track, the distance to its transformed design point; and the rms of the best fit."""
    Q = s * pb.D @ R.T + t
    lab_index = {lab: a for a, lab in enumerate(pb.labels)}
    residual = {i: float(np.linalg.norm(Q[lab_index[lb]] - X[i])) for i, lb in label_of_track.items()}
    rms_best = (float(np.sqrt(np.mean([residual[int(pb.use[c])] ** 2 for c, _ in best_key])))
                if pb.n > 1 and len(best_key) > 2 else 0.0)
    return residual, rms_best


def _usable_tracks(uv, X, rms, min_views, max_track_rms_mm, notes):
    """Views per track and the mask of tracks fit for labelling (long enough, consistent)."""
    nv = np.sum(np.all(np.isfinite(uv), axis=-1), axis=1)
    ok = (nv >= min_views) & np.all(np.isfinite(X), axis=1)
    if np.any(ok):
        lim = (max_track_rms_mm if max_track_rms_mm is not None
               else min(5.0 * float(np.median(rms[ok])) + 0.05, 2.0))
        bad = ok & ~(rms <= lim)
        if np.any(bad):
            notes.append(f"tracks {np.flatnonzero(bad).tolist()} left out: reprojection residual above "
                         f"{lim:.3g} mm (not one marker, or not on a circular orbit)")
        ok &= rms <= lim
    if np.any((nv < min_views) & (nv > 0)):
        notes.append(f"tracks {np.flatnonzero((nv < min_views) & (nv > 0)).tolist()} left out: "
                     f"seen in fewer than {min_views} views")
    return nv, ok


def _allowed(pb, s, R):
    """Whether a similarity's scale and tilt are within the allowed ranges."""
    if not (pb.scale_range[0] <= s <= pb.scale_range[1]):
        return False
    if pb.cos_tilt is not None and R[2, 2] < pb.cos_tilt - 1e-12:
        return False
    return True


def _verify_similarity(pb, cands, s, R, t):
    """Match design to tracks under a similarity; refit; drop outliers; record the candidate."""
    D, P, n, dmin = pb.D, pb.P, pb.n, pb.dmin
    assign = None
    for _ in range(3):
        if not _allowed(pb, s, R):
            return
        Q = s * D @ R.T + t
        dist = np.linalg.norm(Q[:, None, :] - P[None, :, :], axis=2)  # (n, m)
        gate = s * dmin / 4.0
        inside = dist < gate
        if not inside.any():
            return
        r_, c_ = linear_sum_assignment(np.where(inside, dist ** 2, _BIG))
        keep = inside[r_, c_]
        r_, c_ = r_[keep], c_[keep]
        res = dist[r_, c_]
        # drop matches far beyond the others (never force a track onto a label)
        if res.size >= 4:
            lim = max(6.0 * float(np.median(res)) + 1e-3, 0.03 * s * dmin)
            keep = res <= lim
            r_, c_, res = r_[keep], c_[keep], res[keep]
        if r_.size < min(2, n):
            return
        new = tuple(sorted(zip(c_.tolist(), r_.tolist())))
        if new == assign:
            break
        assign = new
        if r_.size >= 2:
            s, R, t = similarity_fit(D[r_], P[c_])
        else:
            t = P[c_[0]] - s * R @ D[r_[0]]
    if assign is None or not _allowed(pb, s, R):
        return
    Q = s * D @ R.T + t
    res = np.array([np.linalg.norm(Q[a] - P[c]) for c, a in assign])
    if res.size >= 4 and res.max() > max(6.0 * float(np.median(res)) + 1e-3, 0.03 * s * dmin):
        return
    key = assign
    r_rms = float(np.sqrt(np.mean(res ** 2)))
    if r_rms > 0.1 * s * dmin:
        return  # not a match: a tenth of the smallest spacing is far beyond any nominal error
    if r_.size <= 2 and n > 1:
        # two points fit any similarity exactly: rank by how far the scale is from 1
        r_rms = abs(math.log(s)) * dmin * 1e-3
    if key not in cands or cands[key][0] > r_rms:
        cands[key] = (r_rms, s, R, t, res)


def _candidate_labellings(pb, n_base):
    """Every verified candidate labelling: track-label pairs -> (rms, s, R, t, residuals)."""
    cands = {}
    if pb.m >= 1:
        if pb.n >= 3 and pb.m >= 3:
            _propose_from_triples(pb, cands, _base_triples(pb, n_base))
            _propose_from_profiles(pb, cands)
        else:
            _propose_pairings(pb, cands)
    return cands


def _base_triples(pb, n_base):
    """Well-spread triples of the longest tracks (rows of P), at most ``n_base``."""
    P, use, nv, m = pb.P, pb.use, pb.nv, pb.m
    order = use[np.argsort(-nv[use], kind="stable")]
    top = [int(np.flatnonzero(use == i)[0]) for i in order[:min(m, 7)]]
    design_span = np.linalg.svd(pb.D - pb.D.mean(0), compute_uv=False)
    planar_design = design_span[1] > 1e-6 * design_span[0]
    triples = []
    for i, j, k in itertools.combinations(top, 3):
        a, b, c = P[i], P[j], P[k]
        sides = [np.linalg.norm(a - b), np.linalg.norm(b - c), np.linalg.norm(a - c)]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
        q = area / max(max(sides) ** 2, 1e-12) if planar_design else min(sides)
        triples.append((q, min(sides), (i, j, k)))
    triples.sort(key=lambda z: (-z[0], -z[1]))
    # the best triple, then the best one without each track, then without each pair:
    # a spurious track cannot spoil every base
    chosen = []
    for excl in itertools.chain([()], itertools.combinations(top, 1), itertools.combinations(top, 2)):
        for tq in triples:
            if not set(tq[2]) & set(excl):
                if tq[2] not in chosen:
                    chosen.append(tq[2])
                break
        if len(chosen) >= n_base:
            break
    return chosen


def _propose_from_triples(pb, cands, chosen):
    """(a) Verify the similarity of every design triple congruent to a base triple of tracks."""
    D, P, n, scale_range = pb.D, pb.P, pb.n, pb.scale_range
    lab_tr = np.array(list(itertools.permutations(range(n), 3)))
    DA, DB, DC = D[lab_tr[:, 0]], D[lab_tr[:, 1]], D[lab_tr[:, 2]]
    dl = np.stack([np.linalg.norm(DA - DB, axis=1), np.linalg.norm(DB - DC, axis=1),
                   np.linalg.norm(DA - DC, axis=1)], axis=1)
    for i, j, k in chosen:
        dt = np.array([np.linalg.norm(P[i] - P[j]), np.linalg.norm(P[j] - P[k]),
                       np.linalg.norm(P[i] - P[k])])
        s_est = dt.sum() / np.maximum(dl.sum(axis=1), 1e-12)
        mis = np.max(np.abs(dt[None, :] - s_est[:, None] * dl), axis=1) / (s_est * dl.max(axis=1) + 1e-12)
        sel = np.flatnonzero((mis < 0.08) & (s_est >= scale_range[0]) & (s_est <= scale_range[1]))
        for q in sel:
            a, b, c = lab_tr[q]
            s, R, t = similarity_fit(D[[a, b, c]], P[[i, j, k]])
            _verify_similarity(pb, cands, s, R, t)


def _propose_from_profiles(pb, cands):
    """(b) Verify the similarity of the assignment of sorted distance profiles (scale-free)."""
    D, P = pb.D, pb.P
    pa, pt = _profiles(D), _profiles(P)
    L = min(pa.shape[1], pt.shape[1])
    if L >= 2:
        cp = np.linalg.norm(pa[:, None, :L] - pt[None, :, :L], axis=2)
        r_, c_ = linear_sum_assignment(cp)
        if r_.size >= 3:
            s, R, t = similarity_fit(D[r_], P[c_])
            _verify_similarity(pb, cands, s, R, t)


def _propose_pairings(pb, cands):
    """One or two points on a side: every pairing is a candidate, the scale decides."""
    D, P, n, m, dmin = pb.D, pb.P, pb.n, pb.m, pb.dmin
    for k in range(1, min(m, n, 2) + 1):
        for tr_idx in itertools.permutations(range(m), k):
            for lb in itertools.permutations(range(n), k):
                if k == 1:
                    if n == 1:
                        key = ((tr_idx[0], lb[0]),)
                        r_rms = -float(pb.nv[pb.use[tr_idx[0]]])  # longest track first
                        cands.setdefault(key, (r_rms, 1.0, np.eye(3), P[tr_idx[0]] - D[lb[0]],
                                               np.zeros(1)))
                    continue
                dlen = np.linalg.norm(D[lb[1]] - D[lb[0]])
                tlen = np.linalg.norm(P[tr_idx[1]] - P[tr_idx[0]])
                if dlen <= 0:
                    continue
                s = tlen / dlen
                R = _align(D[lb[1]] - D[lb[0]], P[tr_idx[1]] - P[tr_idx[0]])
                if not _allowed(pb, s, R):
                    continue
                t = P[tr_idx[0]] - s * R @ D[lb[0]]
                key = tuple(sorted(zip(tr_idx, lb)))
                r_rms = abs(math.log(s)) * 1e-3 * dmin
                if key not in cands or cands[key][0] > r_rms:
                    cands[key] = (r_rms, s, R, t, np.zeros(2))


def _rank_candidates(pb, cands, equivalent_tol_mm):
    """The best candidate (key, rms, s, R, t), those equivalent to it, and the tolerance used."""
    ranked = sorted(cands.items(), key=lambda kv: (-len(kv[0]), kv[1][0]))
    best_key, (best_rms, s, R, t, _res) = ranked[0]
    if pb.n == 1:
        tol = 0.0
    else:
        tol = (equivalent_tol_mm if equivalent_tol_mm is not None
               else 0.5 * max(best_rms, 0.0) + 0.02 * s * pb.dmin)
    eq = [(k, v) for k, v in ranked if len(k) == len(best_key) and v[0] <= best_rms + tol]
    return best_key, best_rms, s, R, t, eq, tol


def _labelling_of(pb, key, s_, R_, t_, notes=None):
    """Labelling of a candidate, with the second pieces of split tracks (noted in ``notes``)."""
    D, P, use, labels = pb.D, pb.P, pb.use, pb.labels
    lab_index = {lab: a for a, lab in enumerate(labels)}
    out = {int(use[c]): labels[a] for c, a in key}
    if len(key) < 3:
        return out
    Q_ = s_ * D @ R_.T + t_
    res_ = [float(np.linalg.norm(Q_[a] - P[c])) for c, a in key]
    lim = max(3.0 * max(res_), 0.01 * s_ * pb.dmin)
    for c in range(pb.m):
        i = int(use[c])
        if i in out:
            continue
        d = np.linalg.norm(Q_ - P[c], axis=1)
        a = int(np.argmin(d))
        holders = [tt for tt, lab in out.items() if lab_index[lab] == a]
        # a marker split into two tracks that were not joined: same point, disjoint views
        if d[a] <= lim and all(pb.views_of[i].isdisjoint(pb.views_of[h]) for h in holders):
            out[i] = labels[a]
            if notes is not None:
                notes.append(f"track {i} is a second piece of label {labels[a]!r} (same point, "
                             f"disjoint views): labelled too")
    return dict(sorted(out.items()))


def _outcome_notes(notes, n, best_key, eq, tol, max_tilt_deg, unmatched_ok, missing):
    """Append the notes on the chosen labelling: two-point fits, symmetries, leftovers."""
    if len(best_key) <= 2 and n > 1:
        notes.append("only two points matched: any similarity fits them exactly; the scale closest "
                     "to 1 ranks the labellings")
    if len(eq) > 1:
        notes.append(f"{len(eq)} equivalent labellings (the design is symmetric for these data, "
                     f"residuals within {tol:.3g} mm of the best); picked the one with the smallest "
                     f"residual, the others are in `equivalent`"
                     + ("" if max_tilt_deg is not None else "; max_tilt_deg removes up/down flips"))
    if unmatched_ok:
        notes.append(f"tracks {unmatched_ok} match no label (residual beyond the gate): left unlabelled")
    if missing:
        notes.append(f"labels without a track: {missing}")


def _align(a, b):
    """The smallest rotation taking direction a to direction b."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        # half turn about any axis perpendicular to a
        p = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def provisional_points(tracks, angles_deg, *, Fx_mm: float, D_mm: float,
                       principal_point_mm=(0.0, 0.0), min_views: int = 3, prefix: str = "m"):
    """Starting coordinates for a phantom whose coordinates are not known.

    Each track seen in at least ``min_views`` views is triangulated with the nominal geometry
    (:func:`conecal.imaging.triangulate.track_points`) and named ``m00``, ``m01``, ... from the top
    (largest z) down. The points are in the object frame at stage angle 0; a calibration of the
    scanner and the points together starts from them.

    Parameters
    ----------
    tracks : Tracks
    angles_deg : array_like
    Fx_mm, D_mm : float
    principal_point_mm : (float, float)
    min_views : int
    prefix : str

    Returns
    -------
    points_mm : dict[str, ndarray of shape (3,)]
    track_of_label : dict[str, int]

    Examples
    --------
    >>> import numpy as np
    >>> from conecal.imaging.track import Tracks
    >>> from conecal.imaging.triangulate import project_ideal
    >>> ang = np.arange(0, 360, 30.0)
    >>> uv = project_ideal(np.array([[10.0, 0, -5], [0, 8.0, 5]]), ang, 100.0, 200.0, (0, 0))
    >>> pts, which = provisional_points(Tracks(uv, np.zeros(uv.shape[:2], int)), ang,
    ...                                 Fx_mm=100.0, D_mm=200.0)
    >>> which, np.round(pts["m00"], 6).tolist()
    ({'m00': 1, 'm01': 0}, [0.0, 8.0, 5.0])
    """
    uv = np.asarray(tracks.uv_mm if isinstance(tracks, Tracks) else tracks, dtype=float)
    X = track_points(uv, angles_deg, Fx_mm=Fx_mm, D_mm=D_mm, principal_point_mm=principal_point_mm)
    nv = np.sum(np.all(np.isfinite(uv), axis=-1), axis=1)
    idx = [i for i in range(uv.shape[0]) if nv[i] >= min_views and np.all(np.isfinite(X[i]))]
    idx.sort(key=lambda i: -X[i, 2])
    width = max(2, len(str(max(len(idx) - 1, 0))))
    names = [f"{prefix}{k:0{width}d}" for k in range(len(idx))]
    return {nm: X[i].copy() for nm, i in zip(names, idx)}, {nm: int(i) for nm, i in zip(names, idx)}
