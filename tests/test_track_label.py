"""Tracking and labelling of marker shadows, on an independent forward model.

The forward model here is written from docs/conventions.md alone (beta = gamma = 0): the object
turns actively about +z, the source is at (Fx, 0, 0), the detector is the plane x = Fx - D
with u along +y and v along +z, and the source projects to the principal point. It is a
projection matrix applied to homogeneous points, not the formula used by the package.
"""


import numpy as np
import pytest

from conecal.imaging.label import label_tracks, provisional_points, similarity_fit
from conecal.imaging.orbit import fit_orbit_model
from conecal.imaging.track import Tracks, link_tracks
from conecal.imaging.triangulate import track_points

SOD, SDD, PP = 200.0, 500.0, (1.0, -2.0)


# ----------------------------------------------------------------------------- forward model


def project(points, angles_deg, sod=SOD, sdd=SDD, pp=PP):
    """(n, 3) object points -> (n, n_views, 2) shadows (u, v) in mm."""
    points = np.asarray(points, float)
    th = np.radians(np.asarray(angles_deg, float))
    # scanner frame -> homogeneous detector coordinates: rows give (u w, v w, w), w = depth
    M = np.array([[-pp[0], sdd, 0.0, pp[0] * sod],
                  [-pp[1], 0.0, sdd, pp[1] * sod],
                  [-1.0, 0.0, 0.0, sod]])
    out = np.empty((points.shape[0], th.size, 2))
    hom = np.c_[points, np.ones(points.shape[0])]
    for k, a in enumerate(th):
        Rz = np.eye(4)
        Rz[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        h = hom @ (M @ Rz).T
        out[:, k] = h[:, :2] / h[:, 2:3]
    return out


def rot_x(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def helix(n=12, radius=25.0, pitch=5.0):
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    z = pitch * (np.arange(n) - (n - 1) / 2)
    return {f"b{i:02d}": np.array([radius * np.cos(p), radius * np.sin(p), zz]) for i, (p, zz) in enumerate(zip(phi, z))}


def ring(n=8, radius=20.0):
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return {f"r{i}": np.array([radius * np.cos(p), radius * np.sin(p), 0.0]) for i, p in enumerate(phi)}


def column(z_list=(-24.0, -14.0, -8.0, 0.0, 9.0, 21.0)):
    return {f"c{i}": np.array([0.0, 0.0, z]) for i, z in enumerate(z_list)}


def place(design, R, center):
    """Design (phantom frame) -> object frame at stage angle 0: x = center + R d."""
    return {k: np.asarray(center, float) + R @ v for k, v in design.items()}


def observe(uv_true, rng, *, noise=0.005, half_width=None, merge_mm=None, flag_merges=True):
    """True shadows (M, V, 2) -> per view shuffled detections, flags and true marker ids.

    Shadows outside |u| < half_width are lost; two shadows closer than merge_mm become one
    detection at their mean (flagged 'merged', unless flag_merges is False).
    """
    M, V, _ = uv_true.shape
    dets, flags, truth = [], [], []
    for k in range(V):
        p = uv_true[:, k] + rng.normal(0.0, noise, (M, 2))
        ids = list(range(M))
        if half_width is not None:
            ids = [i for i in ids if abs(uv_true[i, k, 0]) < half_width]
        pts = [p[i] for i in ids]
        fl = [None] * len(ids)
        if merge_mm is not None:
            merged = True
            while merged:
                merged = False
                for a in range(len(pts)):
                    for b in range(a + 1, len(pts)):
                        if np.linalg.norm(pts[a] - pts[b]) < merge_mm:
                            keep = [i for i in range(len(pts)) if i not in (a, b)]
                            mean = 0.5 * (pts[a] + pts[b])
                            pts = [pts[i] for i in keep] + [mean]
                            fl = [fl[i] for i in keep] + ["merged" if flag_merges else None]
                            ids = [ids[i] for i in keep] + [-1]
                            merged = True
                            break
                    if merged:
                        break
        o = rng.permutation(len(pts))
        dets.append(np.array(pts).reshape(-1, 2)[o])
        flags.append([fl[i] for i in o])
        truth.append(np.array(ids, int)[o] if ids else np.zeros(0, int))
    return dets, flags, truth


def track_markers(tracks, truth):
    """True marker of each track, and the number of detections linked to another marker."""
    wrong, owner = 0, []
    for i in range(tracks.n_tracks):
        ks = np.flatnonzero(tracks.detection_index[i] >= 0)
        ids = np.array([truth[k][tracks.detection_index[i, k]] for k in ks])
        vals, cnt = np.unique(ids, return_counts=True)
        owner.append(int(vals[np.argmax(cnt)]))
        wrong += int(np.sum(ids != owner[-1]))
    return owner, wrong


def scenario(design, angles, rng, *, R=np.eye(3), center=(2.0, -1.5, 1.0), **obs):
    pts = place(design, R, center)
    names = list(pts)
    uv = project(np.array([pts[k] for k in names]), angles)
    dets, flags, truth = observe(uv, rng, **obs)
    return names, dets, flags, truth


def check_labels(lab, owner, names):
    """Number of wrong labels (a label on a track of another marker)."""
    return sum(1 for i, lb in lab.label_of_track.items() if lb != names[owner[i]])


# ----------------------------------------------------------------------------- tests


def test_orbit_model_is_exact_for_the_cone_beam_track():
    ang = np.sort(np.random.default_rng(0).uniform(0, 360, 40))
    uv = project([[18.0, -7.0, 12.0]], ang)[0]
    _, r = fit_orbit_model(np.radians(ang), uv)
    assert np.abs(r).max() < 1e-9


def test_track_points_triangulate_in_the_object_frame():
    pts = np.array([[18.0, -7.0, 12.0], [-5.0, 20.0, -9.0]])
    ang = np.arange(0, 180, 15.0)
    uv = project(pts, ang)
    X = track_points(uv, ang, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP)
    assert np.allclose(X, pts, atol=1e-9)


def test_helix_360_views_crossings_edges_merges_shuffled_views():
    rng = np.random.default_rng(1)
    design = helix(pitch=1.2)  # neighbours' shadows 3 mm apart in v: they overlap at the sides
    ang = rng.permutation(np.arange(0.0, 360.0, 1.0))
    names, dets, flags, truth = scenario(design, ang, rng, R=rot_x(15.0), half_width=55.0, merge_mm=3.5)
    tr = link_tracks(dets, ang, flags=flags)
    lab = label_tracks(tr, ang, design, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP, max_tilt_deg=45.0)
    owner, wrong_links = track_markers(tr, truth)
    assert sum(f.count("merged") for f in flags) > 50
    assert wrong_links == 0
    assert sorted(owner) == list(range(12))  # one track per marker: pieces joined over gaps
    assert check_labels(lab, owner, names) == 0
    assert len(lab.label_of_track) == 12 and lab.unlabelled_tracks == []
    n_true = sum(int(np.sum(t >= 0)) for t in truth)
    assert tr.lengths.sum() >= 0.97 * n_true
    reasons = {why for _, _, why in tr.unassigned}
    assert reasons <= {"merged", "short track", "off track", "inconsistent track", "ambiguous"}


def test_helix_36_views_10_deg_and_30_deg_steps():
    rng = np.random.default_rng(2)
    design = helix()
    for step, half_width in ((10.0, 55.0), (30.0, None)):
        ang = rng.permutation(np.arange(0.0, 360.0, step))
        names, dets, flags, truth = scenario(design, ang, rng, R=rot_x(12.0), half_width=half_width,
                                             merge_mm=3.0)
        tr = link_tracks(dets, ang, flags=flags)
        owner, wrong_links = track_markers(tr, truth)
        assert wrong_links == 0
        lab = label_tracks(tr, ang, design, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP, max_tilt_deg=45.0)
        assert check_labels(lab, owner, names) == 0
        assert len(lab.label_of_track) == 12


def test_half_turn_and_rough_nominal_geometry():
    rng = np.random.default_rng(3)
    design = helix()
    ang = rng.permutation(np.arange(-90.0, 90.0, 2.0))
    names, dets, flags, truth = scenario(design, ang, rng, R=rot_z(30.0) @ rot_x(8.0), merge_mm=3.0)
    tr = link_tracks(dets, ang, flags=flags)
    owner, wrong_links = track_markers(tr, truth)
    assert wrong_links == 0
    # nominal geometry 3 % off in magnification and distance, principal point 0.5 mm off
    lab = label_tracks(tr, ang, design, Fx_mm=SOD * 1.03, D_mm=SDD * 0.99,
                       principal_point_mm=(PP[0] + 0.5, PP[1] - 0.5), max_tilt_deg=45.0)
    assert check_labels(lab, owner, names) == 0
    assert len(lab.label_of_track) == 12


def test_ring_equivalent_labellings():
    rng = np.random.default_rng(4)
    design = ring(8)
    ang = rng.permutation(np.arange(0.0, 360.0, 4.0))
    names, dets, flags, truth = scenario(design, ang, rng, R=rot_x(5.0), center=(1.0, 2.0, 15.0), merge_mm=3.0)
    tr = link_tracks(dets, ang, flags=flags)
    owner, wrong_links = track_markers(tr, truth)
    assert wrong_links == 0 and sorted(owner) == list(range(8))  # all shadows cross each other
    lab = label_tracks(tr, ang, design, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP, max_tilt_deg=30.0)
    assert len(lab.equivalent) == 8  # the 8 rotations of the ring
    truth_map = {i: names[owner[i]] for i in range(tr.n_tracks)}
    assert truth_map in lab.equivalent
    assert lab.equivalent[0] == lab.label_of_track
    assert any("equivalent" in n for n in lab.notes)
    # without the upright prior the flips are equivalent too
    lab2 = label_tracks(tr, ang, design, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP)
    assert len(lab2.equivalent) == 16


def test_column_and_two_balls():
    rng = np.random.default_rng(5)
    ang = rng.permutation(np.arange(0.0, 360.0, 5.0))
    design = column()
    names, dets, flags, truth = scenario(design, ang, rng, R=rot_x(3.0), center=(15.0, 5.0, 0.0))
    tr = link_tracks(dets, ang, flags=flags)
    owner, wrong_links = track_markers(tr, truth)
    assert wrong_links == 0
    lab = label_tracks(tr, ang, design, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP, max_tilt_deg=30.0)
    assert check_labels(lab, owner, names) == 0 and len(lab.label_of_track) == 6
    assert len(lab.equivalent) == 1

    two = {"low": np.array([0.0, 0.0, -15.0]), "high": np.array([0.0, 0.0, 15.0])}
    names, dets, flags, truth = scenario(two, ang, rng, center=(20.0, 0.0, 0.0))
    tr = link_tracks(dets, ang, flags=flags)
    owner, wrong_links = track_markers(tr, truth)
    assert wrong_links == 0 and tr.n_tracks == 2
    lab = label_tracks(tr, ang, two, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP, max_tilt_deg=45.0)
    assert check_labels(lab, owner, names) == 0 and len(lab.label_of_track) == 2
    lab = label_tracks(tr, ang, two, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP)
    assert len(lab.equivalent) == 2  # upside down is as good without the prior


def test_unflagged_merges_are_left_out_not_guessed():
    rng = np.random.default_rng(6)
    design = ring(6, radius=18.0)
    ang = np.arange(0.0, 360.0, 2.0)
    names, dets, flags, truth = scenario(design, ang, rng, center=(0.5, 0.0, 10.0), merge_mm=2.5,
                                         flag_merges=False)
    tr = link_tracks(dets, ang)
    owner, wrong_links = track_markers(tr, truth)
    assert wrong_links == 0  # merged blobs (truth -1) are in no track
    n_merged = sum(int(np.sum(t < 0)) for t in truth)
    assert n_merged > 0
    assert len(tr.unassigned) >= n_merged
    lab = label_tracks(tr, ang, design, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP, max_tilt_deg=30.0)
    assert {i: names[owner[i]] for i in lab.label_of_track} in [
        {i: e[i] for i in lab.label_of_track} for e in lab.equivalent]


@pytest.mark.parametrize("missing", [4, 0])
def test_extra_and_missing_markers_are_not_forced(missing):
    rng = np.random.default_rng(7)
    design = helix(10)
    pts = place(design, rot_x(10.0), (2.0, 1.0, 0.0))
    present = [k for i, k in enumerate(pts) if i != missing]
    extra = np.array([[5.0, -3.0, 40.0]])  # a marker that is not in the design
    truepts = np.vstack([np.array([pts[k] for k in present]), extra])
    ang = rng.permutation(np.arange(0.0, 360.0, 3.0))
    dets, flags, truth = observe(project(truepts, ang), rng, merge_mm=3.0)
    tr = link_tracks(dets, ang, flags=flags)
    owner, wrong_links = track_markers(tr, truth)
    assert wrong_links == 0
    lab = label_tracks(tr, ang, design, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP, max_tilt_deg=45.0)
    true_names = present + ["extra"]
    truth_map = {i: true_names[owner[i]] for i in lab.label_of_track}
    assert [true_names[owner[i]] for i in lab.unlabelled_tracks] == ["extra"]
    assert len(lab.label_of_track) == 9
    assert any(f"b0{missing}" in n for n in lab.notes)
    if missing == 4:
        assert lab.label_of_track == truth_map and len(lab.equivalent) == 1
    else:
        # an end ball missing: the helix shifted by one ball (a screw motion) fits as well
        assert len(lab.equivalent) == 2 and truth_map in lab.equivalent


def test_provisional_points_for_unknown_coordinates():
    rng = np.random.default_rng(8)
    design = column()
    ang = np.arange(0.0, 360.0, 10.0)
    names, dets, flags, truth = scenario(design, ang, rng, center=(12.0, -4.0, 0.0))
    tr = link_tracks(dets, ang, flags=flags)
    pts, which = provisional_points(tr, ang, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP)
    assert len(pts) == 6
    z = [p[2] for p in pts.values()]
    assert z == sorted(z, reverse=True)
    true = place(design, np.eye(3), (12.0, -4.0, 0.0))
    for nm, p in pts.items():
        owner, _ = track_markers(tr, truth)
        assert np.linalg.norm(p - true[names[owner[which[nm]]]]) < 0.01


def test_similarity_fit_recovers_a_similarity():
    rng = np.random.default_rng(9)
    d = rng.normal(size=(6, 3))
    s, R, t = similarity_fit(d, 1.7 * d @ rot_z(40).T @ rot_x(20).T + [1, 2, 3])
    assert np.isclose(s, 1.7) and np.allclose(R, rot_x(20) @ rot_z(40))


def test_input_errors():
    with pytest.raises(ValueError):
        link_tracks([np.zeros((1, 2))], [0.0, 1.0])
    with pytest.raises(ValueError):
        link_tracks([np.zeros((2, 3))], [0.0])
    tr = link_tracks([np.zeros((0, 2))] * 3, [0.0, 1.0, 2.0])
    assert isinstance(tr, Tracks) and tr.n_tracks == 0


def test_one_ball_four_views_at_any_angles():
    rng = np.random.default_rng(10)
    one = {"p": np.zeros(3)}
    for ang in (np.array([0.0, 90.0, 180.0, 270.0]), np.array([300.0, 0.0, 240.0, 120.0])):
        names, dets, flags, truth = scenario(one, ang, rng, center=(30.0, 0.0, 10.0))
        tr = link_tracks(dets, ang, flags=flags)
        assert tr.n_tracks == 1 and tr.lengths.tolist() == [4] and tr.unassigned == []
        lab = label_tracks(tr, ang, one, Fx_mm=SOD, D_mm=SDD, principal_point_mm=PP)
        assert lab.label_of_track == {0: "p"}
        assert np.allclose(lab.points_mm[0], [30.0, 0.0, 10.0], atol=0.01)
