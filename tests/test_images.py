"""Image simulation and marker localisation on simulated images with known truth."""

import math

import numpy as np
import pytest

from conecal.imaging.localise import attenuation, ball_centroid, cone_line_fit, find_blobs, fit_marker, marker_crlb
from conecal.calibration.labelling import label_views
from conecal.model.detector import DetectorGrid
from conecal.imaging.render import chord_cone, chord_sphere, simulate_image
from conecal.model.markers import ImageSettings, Marker
from conecal.model.section7 import section7_geometry

G = section7_geometry()
DET = DetectorGrid.centred((1536, 1536), 0.1)


def test_chords_against_ray_marching():
    rng = np.random.default_rng(0)
    apex, R, H = np.array([1.0, 2.0, 3.0]), 2.0, 8.0
    F = np.array([60.0, 0.5, -1.0])
    d = apex + rng.uniform(-3, 3, (120, 3)) - [0, 0, 4] - F
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ts = np.linspace(0, 120, 240001)
    dt = ts[1] - ts[0]
    ref_c, ref_s = [], []
    for di in d:
        p = F + ts[:, None] * di
        z = p[:, 2] - apex[2]
        ref_c.append(((z <= 0) & (z >= -H) & (np.hypot(p[:, 0] - apex[0], p[:, 1] - apex[1]) <= -z * R / H)).sum() * dt)
        ref_s.append((np.linalg.norm(p - apex, axis=1) <= 1.5).sum() * dt)
    np.testing.assert_allclose(chord_cone(F, d, apex, R, H), ref_c, atol=2e-3)
    np.testing.assert_allclose(chord_sphere(F, d, apex, 1.5), ref_s, atol=2e-3)
    # a ray down the axis crosses the full height
    assert chord_cone(np.array([1.0, 2.0, 50.0]), np.array([[0, 0, -1.0]]), apex, R, H)[0] == pytest.approx(H)


def test_image_background_and_shadow():
    pose = G.pose(0.4)
    mk = Marker("ball", 1.0)
    pt = np.array([3.0, -4.0, 5.0])
    img = simulate_image(G, DET, [(mk, pt)], 0.4, settings=ImageSettings(I0=1e4), noise=False)
    rc = DET.uv_to_px(pose.project(pt[None])[0])
    assert img[0, 0] == 1e4 and img.shape == DET.shape
    r, c = int(round(rc[0])), int(round(rc[1]))
    # the centre ray crosses about 2 r of material (the ball's centre is on it)
    assert img[r, c] == pytest.approx(1e4 * math.exp(-0.2 * 2.0), rel=0.02)


def _trial(kind, I0, rng, n):
    mk = Marker(kind, 1.0 if kind == "ball" else 2.0, 8.0, 0.2)
    pose = G.pose(0.3)
    base, fit, std = [], [], []
    for _ in range(n):
        pt = rng.uniform(-30, 30, 3)
        img = simulate_image(G, DET, [(mk, pt)], 0.3, settings=ImageSettings(I0=I0), rng=rng)
        truth = DET.uv_to_px(pose.project(pt[None])[0])
        p, I0e = attenuation(img)
        b = find_blobs(p, I0e)[0]
        loc = ball_centroid(p, b) if kind == "ball" else cone_line_fit(p, b)
        base.append([loc.row - truth[0], loc.col - truth[1]])
        s = np.linalg.norm(pt - pose.source_mm) / np.linalg.norm(DET.pixel_position(pose, loc.row, loc.col) - pose.source_mm)
        f = fit_marker(img, I0e, pose, DET, mk, (loc.row, loc.col), s)
        fit.append([f.row - truth[0], f.col - truth[1]])
        std.append(f.std_px)
    bound = marker_crlb(pose, DET, mk, pt, I0)
    return np.array(base), np.array(fit), np.array(std), bound


@pytest.mark.parametrize("I0", [1e3, 1e4, 1e5])
def test_ball_localisers(I0):
    rng = np.random.default_rng(int(I0))
    base, fit, std, bound = _trial("ball", I0, rng, 5)
    crlb = bound["radial_px"]
    rms_fit = np.sqrt((fit**2).sum(1).mean())
    assert rms_fit < 2.0 * crlb + 0.003, (rms_fit, crlb)  # about the bound (5 trials: wide margin)
    assert np.sqrt((base**2).sum(1).mean()) < 0.15 + 3 * crlb  # centroids: perspective bias up to 0.1 px
    assert np.all(np.median(std, 0) < 2.0 * np.array([bound["row_px"], bound["col_px"]]))


@pytest.mark.parametrize("I0", [1e3, 1e4, 1e5])
def test_cone_localisers(I0):
    rng = np.random.default_rng(int(I0) + 1)
    base, fit, std, bound = _trial("cone", I0, rng, 3)
    rms_fit = np.sqrt((fit**2).sum(1).mean())
    assert rms_fit < 2.5 * bound["radial_px"] + 0.005, (rms_fit, bound)
    # the paper's straight edges meet below the true apex (rows grow downwards): a bias of tenths of a pixel
    assert base[:, 0].mean() > 0.2
    assert np.all(np.median(std, 0) < 2.5 * np.array([bound["row_px"], bound["col_px"]]))


def test_labelling_is_consistent_across_views():
    from conecal.model.phantoms import Octahedron
    from conecal.model.section7 import section7_octahedron_pose

    c, A = section7_octahedron_pose()
    ph = Octahedron(40.0)
    pts = ph.points_mm(c, A)
    angles = np.radians([0, 40, 90, 180, 270])
    rng = np.random.default_rng(1)
    order = [rng.permutation(6) for _ in angles]  # shuffled like a blob finder would
    uv = [G.project(np.array([pts[k] for k in ph.labels]), a)[o] for a, o in zip(angles, order)]
    labs = label_views(uv, angles, 40.0)
    # the same physical vertex gets the same label in every view
    phys = [{lab: ph.labels[o[i]] for lab, i in l.items()} for l, o in zip(labs, order)]
    assert all(p == phys[0] for p in phys)
