"""Labels for the six vertex shadows of an octahedron in every view, from the geometry they imply.

The three lines through the projections of opposite vertices meet at the projected centre
(a projective property), which fixes the pairing; the single-view pose of section 3 then picks
the signs and axes consistent with a rotation about the stage axis.
"""

from __future__ import annotations

import itertools

import numpy as np

from conecal.calibration.coefficients import lines_intersection, octahedron_coefficients
from conecal.calibration.section3 import single_view_pose
from conecal.errors import ConecalError
from conecal.numerics import angle_distance, rotation_angle, rotation_axis

__all__ = ["pair_and_label", "label_views"]


_AXES = ("t", "s", "h")


def _pairings(n=6):
    """All ways to split 6 points into 3 unordered pairs (15)."""
    idx = list(range(n))
    out = []

    def rec(rest, acc):
        if not rest:
            out.append(list(acc))
            return
        a = rest[0]
        for b in rest[1:]:
            rec([x for x in rest if x not in (a, b)], acc + [(a, b)])

    rec(idx, [])
    return out


def _concurrency(uv, pairing):
    pa = np.array([uv[a] for a, _ in pairing])
    pb = np.array([uv[b] for _, b in pairing])
    try:
        x, d = lines_intersection(pa, pb)
    except ConecalError:
        return np.inf, None
    # the centre must lie between the two vertices of every pair
    for (a, b) in pairing:
        t = (x - uv[b]) @ (uv[a] - uv[b]) / ((uv[a] - uv[b]) @ (uv[a] - uv[b]))
        if not 0.0 < t < 1.0:
            return np.inf, None
    return float(np.sqrt(np.mean(d**2))), x


def pair_and_label(uv: np.ndarray, delta_mm: float):
    """All right-handed labellings of six projected octahedron vertices.

    The three lines through the projections of opposite vertices meet at the projected centre
    (a projective property), which fixes the pairing; the 24 proper assignments of the pairs
    to t, s, h with signs are returned with their single-view poses, best concurrency first.
    Returns (concurrency_rms_mm, [(labels -> index dict, SingleViewPose), ...]).
    """
    scored = sorted((_concurrency(uv, pr)[0], k, pr) for k, pr in enumerate(_pairings(len(uv))))
    conc, _, pairing = scored[0]
    if not np.isfinite(conc):
        raise ConecalError("the six shadows cannot be paired into opposite vertices of an octahedron")
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((0, 1), repeat=3):
            lab = {}
            for ax, pi, sg in zip(_AXES, perm, signs):
                a, b = pairing[pi]
                if sg:
                    a, b = b, a
                lab["+" + ax], lab["-" + ax] = a, b
            try:
                pose = single_view_pose(octahedron_coefficients({k: uv[i] for k, i in lab.items()}, delta_mm))
            except ConecalError:
                continue
            out.append((lab, pose))
    return conc, out


def label_views(uv_views: list[np.ndarray], angles_rad, delta_mm: float) -> list[dict]:
    """Consistent labels for the six vertex shadows of every view.

    View 0: h is the pair closest to the image's vertical (the rotation axis), +h the upper
    vertex, t and s right-handed. Every other view: the labelling whose pose, relative to view
    0, is a rotation by the declared stage angle about an axis that view 0 sees close to its
    v axis (the rotation axis), as the geometry implies. Returns one dict label -> index per view.
    """
    conc0, cands0 = pair_and_label(uv_views[0], delta_mm)
    uv0 = uv_views[0]

    def score0(lab):
        d = uv0[lab["+h"]] - uv0[lab["-h"]]
        return -d[1] / (np.linalg.norm(d) + 1e-12)  # +h up and the h pair vertical: most negative is best

    lab0, pose0 = min(cands0, key=lambda c: score0(c[0]))
    labels = [lab0]
    T0 = pose0.Theta
    for uv, a in zip(uv_views[1:], np.asarray(angles_rad)[1:]):
        _, cands = pair_and_label(uv, delta_mm)
        want = angle_distance(a, angles_rad[0])
        best, best_s = None, np.inf
        for lab, pose in cands:
            Q = T0.T @ pose.Theta
            s = abs(rotation_angle(Q) - want)
            if want > 0.05:
                axis_det = T0 @ rotation_axis(Q)  # the rotation axis seen in view 0's detector frame
                s += 1.0 - abs(axis_det[2])  # it must be close to v (beta, gamma small)
            if s < best_s:
                best, best_s = lab, s
        if best is None:
            raise ConecalError("a view's six shadows cannot be labelled consistently with the first view")
        labels.append(best)
    return labels
