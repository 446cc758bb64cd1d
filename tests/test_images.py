"""Image simulation and marker localisation on simulated images with known truth."""

import math

import numpy as np
import pytest

import pickle

from scipy.ndimage import gaussian_filter

from conecal.imaging.localise import (attenuation, ball_centroid, cone_line_fit, find_blobs, fit_crop, fit_marker,
                                      fit_markers, fit_window, marker_crlb)
from conecal.calibration.labelling import label_views
from conecal.errors import ConecalError
from conecal.model.detector import DetectorGrid
from conecal.imaging.render import chord_cone, chord_sphere, render_patch, shadow_box, simulate_image
from conecal.model.markers import ImageSettings, Marker
from conecal.model.section7 import section7_geometry

G = section7_geometry()
DET = DetectorGrid.centred((1536, 1536), 0.1)


def test_chords_against_ray_marching():
    rng = np.random.default_rng(0)
    apex, R, H = np.array([1.0, 2.0, 3.0]), 2.0, 8.0
    F = np.array([60.0, 0.5, -1.0])
    d = apex + rng.uniform(-3, 3, (40, 3)) - [0, 0, 4] - F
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


def _subdetector(rc, half=110, below=0):
    """The part of DET around rc (its centre ``below`` rows lower): the same pixel geometry, fast images."""
    r0, c0 = int(rc[0]) + below - half, int(rc[1]) - half
    return DetectorGrid((2 * half + 1, 2 * half + 1), 0.1, (DET.reference_px[0] - r0, DET.reference_px[1] - c0))


def _trial(kind, I0, rng, n):
    mk = Marker(kind, 1.0 if kind == "ball" else 2.0, 8.0, 0.2)
    pose = G.pose(0.3)
    base, fit, std = [], [], []
    for _ in range(n):
        pt = rng.uniform(-30, 30, 3)
        # the same pixels, 221 x 221 of them (a cone's shadow hangs below its apex)
        det = _subdetector(DET.uv_to_px(pose.project(pt[None])[0]), below=0 if kind == "ball" else 60)
        img = simulate_image(G, det, [(mk, pt)], 0.3, settings=ImageSettings(I0=I0), rng=rng)
        truth = det.uv_to_px(pose.project(pt[None])[0])
        p, I0e = attenuation(img)
        b = find_blobs(p, I0e)[0]
        loc = ball_centroid(p, b) if kind == "ball" else cone_line_fit(p, b)
        base.append([loc.row - truth[0], loc.col - truth[1]])
        s = np.linalg.norm(pt - pose.source_mm) / np.linalg.norm(det.pixel_position(pose, loc.row, loc.col) - pose.source_mm)
        f = fit_marker(img, I0e, pose, det, mk, (loc.row, loc.col), s)
        fit.append([f.row - truth[0], f.col - truth[1]])
        std.append(f.std_px)
    bound = marker_crlb(pose, det, mk, pt, I0)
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


# -- the fast model fit: background, accuracy, engines, batches ------------------------------------

BALL = Marker("ball", 1.0, 8.0, 0.2)
POSE = G.pose(0.3)


def _patch_image(pt, I0, bg_att=None, rng=None, mk=BALL, others=(), half=40, blur=0.5, below=0):
    """An image holding only the patch around one marker: its rays' transmission (4 x 4 sub-pixel
    rays, neighbours included) times exp(-bg_att) (a holder's attenuation on the same rays), then
    the blur, then Poisson noise when rng is given. Returns the image and the true (row, col)."""
    rc = DET.uv_to_px(POSE.project(np.asarray(pt, dtype=float)[None])[0])
    r0, c0 = int(rc[0]) + below - half, int(rc[1]) - half
    n, m = 2 * half + 1, int(math.ceil(4 * blur)) + 1
    rows, cols = np.arange(r0 - m, r0 + n + m), np.arange(c0 - m, c0 + n + m)
    T = render_patch(POSE, DET, [(mk, pt), *others], rows, cols, I0=1.0, supersample=4)
    if bg_att is not None:
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        T = T * np.exp(-bg_att(rr, cc))
    lam = gaussian_filter(I0 * T, blur, mode="nearest")[m:-m, m:-m]
    img = np.full(DET.shape, float(I0))
    img[r0:r0 + n, c0:c0 + n] = rng.poisson(lam) if rng is not None else lam
    return img, rc


def _depth(pt, rc):
    return float(np.linalg.norm(pt - POSE.source_mm) / np.linalg.norm(DET.pixel_position(POSE, *rc) - POSE.source_mm))


def test_background_does_not_bias_the_ball_centre():
    pt = np.array([5.0, -3.0, 10.0])
    _, rc = _patch_image(pt, 1e4)
    e = (math.sin(0.6), math.cos(0.6))
    # 20 % attenuation change over the 40 px window, and a 20 mm plastic cylinder (mu 0.02 / mm at
    # 1.5 x: 0.00134 per pixel) along the rotation axis with the ball at half its radius
    gradient = lambda r, c: 0.2 * ((r - rc[0]) * e[0] + (c - rc[1]) * e[1]) / 40.0  # noqa: E731
    cylinder = lambda r, c: 2 * 0.00134 * np.sqrt(np.clip(300.0**2 - (c - rc[1] + 150.0) ** 2, 0, None))  # noqa: E731
    start = (rc[0] + 0.1, rc[1] - 0.1)
    for bg in (gradient, cylinder):
        img, _ = _patch_image(pt, 1e4, bg)  # noise-free: the fit's bias itself
        flat = fit_marker(img, 1e4, POSE, DET, BALL, start, _depth(pt, rc), background="none")
        assert math.hypot(flat.row - rc[0], flat.col - rc[1]) > 0.3  # a flat background is pulled far off
        for model in ("plane", "quadratic"):
            f = fit_marker(img, 1e4, POSE, DET, BALL, start, _depth(pt, rc), background=model)
            assert math.hypot(f.row - rc[0], f.col - rc[1]) < 0.005, (model, f.row - rc[0], f.col - rc[1])
    # with noise (seeded): the mean error of the default fit stays within 0.02 px
    rng = np.random.default_rng(7)
    err = []
    for _ in range(6):
        img, _ = _patch_image(pt, 1e4, gradient, rng=rng)
        f = fit_marker(img, 1e4, POSE, DET, BALL, start, _depth(pt, rc))
        err.append([f.row - rc[0], f.col - rc[1]])
    assert np.hypot(*np.mean(err, 0)) < 0.02


def test_ball_fit_rms_near_the_bound():
    rng = np.random.default_rng(11)
    err, bound, std = [], [], []
    for _ in range(8):
        pt = rng.uniform(-30, 30, 3)
        b = marker_crlb(POSE, DET, BALL, pt, 1e4)["radial_px"]
        for _ in range(3):
            img, rc = _patch_image(pt, 1e4, rng=rng)
            f = fit_marker(img, 1e4, POSE, DET, BALL, rc + rng.normal(0, 0.1, 2), _depth(pt, rc) * 1.002)
            err.append(math.hypot(f.row - rc[0], f.col - rc[1]))
            bound.append(b)
            std.append(math.hypot(*f.std_px))
            assert not f.flags and f.info["nfev"] <= 6
    rms, crlb = np.sqrt(np.mean(np.square(err))), np.sqrt(np.mean(np.square(bound)))
    assert rms < 1.35 * crlb, (rms, crlb)  # 24 fits: the ratio scatters by about 15 %
    assert 0.7 < np.sqrt(np.mean(np.square(std))) / rms < 1.4


def test_engines_and_full_supersampling_agree():
    pt = np.array([2.0, 4.0, -6.0])
    nb = (BALL, pt + np.array([0.0, 0.0, 2.3]))  # a neighbour's shadow reaches into the window
    img, rc = _patch_image(pt, 1e4, lambda r, c: 1e-3 * (c - 700), rng=np.random.default_rng(2), others=[nb])
    kw = dict(others=[nb], background="quadratic")
    a = fit_marker(img, 1e4, POSE, DET, BALL, rc, _depth(pt, rc), **kw)
    b = fit_marker(img, 1e4, POSE, DET, BALL, rc, _depth(pt, rc), engine="numpy", **kw)
    full = fit_marker(img, 1e4, POSE, DET, BALL, rc, _depth(pt, rc), adaptive=False, **kw)
    assert abs(a.row - b.row) < 1e-7 and abs(a.col - b.col) < 1e-7 and a.std_px == pytest.approx(b.std_px, rel=1e-6)
    # one ray per pixel where the transmission is smooth: within a few hundredths of the std
    assert abs(a.row - full.row) < 0.05 * a.std_px[0] and abs(a.col - full.col) < 0.05 * a.std_px[1]
    assert a.info["n_rays"] < 0.15 * full.info["n_rays"]
    cone = Marker("cone", 2.0, 8.0, 0.2)
    pc = np.array([3.0, -2.0, 4.0])
    img, rc = _patch_image(pc, 1e4, rng=np.random.default_rng(3), mk=cone, half=100, below=60)
    a = fit_marker(img, 1e4, POSE, DET, cone, rc + 0.05, _depth(pc, rc))
    b = fit_marker(img, 1e4, POSE, DET, cone, rc + 0.05, _depth(pc, rc), engine="numpy")
    assert abs(a.row - b.row) < 1e-6 and abs(a.col - b.col) < 1e-6
    assert math.hypot(a.row - rc[0], a.col - rc[1]) < 4 * math.hypot(*a.std_px)


def test_fit_markers_batch_crop_and_pickle():
    pts = [np.array([2.0, 4.0, -6.0]), np.array([-8.0, 3.0, 9.0])]
    rng = np.random.default_rng(4)
    img = np.full(DET.shape, 1e4)
    truth = []
    for p in pts:
        part, rc = _patch_image(p, 1e4, rng=rng)
        sel = part != 1e4
        img[sel] = part[sel]
        truth.append(rc)
    jobs = [{"marker": BALL, "start_rc": tuple(rc + 0.05), "depth_fraction": _depth(p, rc)} for p, rc in zip(pts, truth)]
    jobs.append({"marker": BALL, "start_rc": (-500.0, -500.0), "depth_fraction": 0.7})  # off the detector
    out = fit_markers(img, 1e4, POSE, DET, jobs, on_error="return")
    assert isinstance(out[2], ConecalError) and "off the detector" in str(out[2])
    for f, job, rc in zip(out[:2], jobs, truth):
        assert math.hypot(f.row - rc[0], f.col - rc[1]) < 0.1
        single = fit_marker(img, 1e4, POSE, DET, BALL, job["start_rc"], job["depth_fraction"])
        assert (single.row, single.col) == (f.row, f.col)
        # a worker can be sent the window's crop alone, and everything pickles
        box = fit_window(POSE, DET, BALL, job["start_rc"], job["depth_fraction"])
        crop, origin = fit_crop(img, box)
        task = pickle.loads(pickle.dumps((crop, 1e4, POSE, DET, BALL, job["start_rc"], job["depth_fraction"], origin)))
        c = fit_marker(*task[:7], origin=task[7])
        assert (c.row, c.col) == (f.row, f.col)
        assert pickle.loads(pickle.dumps(c)).row == c.row
    with pytest.raises(ConecalError, match="off the detector"):
        fit_markers(img, 1e4, POSE, DET, jobs)


# -- images that the fit's own model did not make (tests/independent_render.py) -------------------

def _independent_cone(fine=None, **psf):
    """One cone of the section 7 field rendered apart from the fit's model (5 x 5 point rays);
    ``fine`` keeps the traced rays for another PSF (see independent_render.render)."""
    from independent_render import render

    cone = Marker("cone", 2.0, 8.0, 0.2)
    p = np.array([3.0, -2.0, 4.0])
    rc = DET.uv_to_px(POSE.project(p[None])[0])
    s = _depth(p, rc)
    r0, r1, c0, c1 = fit_window(POSE, DET, cone, rc, s)
    box = (r0 - 3, r1 + 3, c0 - 3, c1 + 3)
    lam = render(POSE, DET, [("cone", p, 2.0, 8.0, 0.2)], box, I0=1e4, ss=5, fine=fine, radius_px=15, **psf)
    return cone, p, rc, s, lam, (box[0], box[2])


def test_cone_on_images_of_another_renderer():
    """Chords searched along each ray, the PSF before the pixels integrate: the fit's bias on the
    noise-free image is below 0.001 px with the blur fitted (0.005 px with 0.5 px given: the
    fit's sampled Gaussian is narrower than the continuous one), and noisy images stay near the
    bound (benchmarks/bench_images.py has the whole study)."""
    fine = {}
    cone, p, rc, s, lam, origin = _independent_cone(fine)
    given = fit_marker(lam, 1e4, POSE, DET, cone, rc + 0.2, s * 1.002, origin=origin, blur_px=0.5)
    fitted = fit_marker(lam, 1e4, POSE, DET, cone, rc + 0.2, s * 1.002, origin=origin, blur_px=None)
    assert math.hypot(fitted.row - rc[0], fitted.col - rc[1]) < 0.002
    assert math.hypot(given.row - rc[0], given.col - rc[1]) < 0.01
    assert 0.5 < fitted.info["blur"] < 0.6
    rng = np.random.default_rng(0)
    err = [(f.row - rc[0], f.col - rc[1]) for f in
           (fit_marker(rng.poisson(lam).astype(float), 1e4, POSE, DET, cone, rc + 0.2, s * 1.002, origin=origin,
                       blur_px=None) for _ in range(8))]
    bound = marker_crlb(POSE, DET, cone, p, 1e4, fit_blur=True)["radial_px"]
    assert np.sqrt(np.mean(np.sum(np.square(err), 1))) < 1.5 * bound  # 8 fits: the ratio scatters by 25 %
    # 5 % scatter with a gradient fills the shadow in: a multiplicative background cannot follow
    # it; an additive plane can
    lam = _independent_cone(fine, scatter=0.05, scatter_gradient=0.5)[4]
    plain = fit_marker(lam, 1e4, POSE, DET, cone, rc + 0.2, s * 1.002, origin=origin, blur_px=None)
    plane = fit_marker(lam, 1e4, POSE, DET, cone, rc + 0.2, s * 1.002, origin=origin, blur_px=None, offset="plane")
    assert math.hypot(plain.row - rc[0], plain.col - rc[1]) > 0.05
    assert math.hypot(plane.row - rc[0], plane.col - rc[1]) < 0.01 and 0.03 < plane.info["offset0"] < 0.07
    with pytest.raises(ConecalError, match="offset must be"):
        fit_marker(lam, 1e4, POSE, DET, cone, rc, s, origin=origin, offset="plane", background="none")


def test_independent_renderer_agrees_with_the_exact_chords():
    from independent_render import chords

    rng = np.random.default_rng(1)
    F = np.array([100.0, 1.0, 0.0])
    d = rng.uniform(-1, 1, (3000, 3)) * np.array([3, 3, 10]) + np.array([0.0, 0.0, -4.0]) - F
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    apex = np.array([0.0, 0.5, 0.0])
    assert np.abs(chords(F, d, "cone", apex, 2.0, 8.0) - chord_cone(F, d, apex, 2.0, 8.0)).max() < 1e-7
    assert np.abs(chords(F, d, "ball", apex, 1.0, 0.0) - chord_sphere(F, d, apex, 1.0)).max() < 1e-7



def test_cone_chord_gradient_against_differences():
    """The analytic gradient of a cone's chord in its apex (numpy and compiled alike) equals central
    differences of the exact chord, for rays across the cone and steep rays along its axis."""
    from conecal.imaging.localise.cone import cone_chord_gradients, k_chord_cone_gradient
    from conecal.imaging.localise.engine import select_engine

    select_engine("numba")
    rng = np.random.default_rng(5)
    apex, R, H = np.array([1.0, 2.0, 3.0]), 2.0, 8.0
    for F, spread in ((np.array([300.0, 5.0, -1.0]), (3, 3, 11)), (np.array([0.5, 2.2, 60.0]), (1, 1, 9))):
        d = apex + rng.uniform(-1, 1, (3000, 3)) * spread - np.array([0, 0, spread[2] / 2]) - F
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        L, g = cone_chord_gradients(F, d, apex, R, H, np.full(len(d), 1e-9))  # no cell: the point ray's gradient
        assert np.abs(L - chord_cone(F, d, apex, R, H)).max() < 1e-12 and (L > 0).mean() > 0.1
        h = 1e-6
        fd = np.stack([(chord_cone(F, d, apex + h * e, R, H) - chord_cone(F, d, apex - h * e, R, H)) / (2 * h)
                       for e in np.eye(3)], 1)
        assert np.quantile(np.abs(g - fd).max(1), 0.99) < 1e-4
        gk = np.empty(3)
        for k in range(0, len(d), 7):  # the compiled kernel, with a cell: the numpy reference's numbers
            Lk = k_chord_cone_gradient(F, d[k, 0], d[k, 1], d[k, 2], apex, R, H, 0.02, gk)
            Lr, gr = cone_chord_gradients(F, d[k:k + 1], apex, R, H, np.array([0.02]))
            assert Lk == pytest.approx(Lr[0], abs=1e-12) and np.allclose(gk, gr[0], atol=1e-9)


def test_cone_chord_size_derivatives_against_differences():
    """The analytic derivatives of a cone's chord in its base radius and height (numpy and
    compiled alike) equal central differences of the exact chord, for rays across the cone, rays
    through its base and steep rays along its axis."""
    from conecal.imaging.localise.cone import cone_chord_gradients, k_chord_cone_gradient
    from conecal.imaging.localise.engine import select_engine

    select_engine("numba")
    rng = np.random.default_rng(11)
    apex, R, H = np.array([1.0, 2.0, 3.0]), 2.0, 8.0
    for F, spread in ((np.array([300.0, 5.0, -1.0]), (3, 3, 11)), (np.array([0.5, 2.2, 60.0]), (1, 1, 9)),
                      (np.array([1.5, 1.0, -60.0]), (1, 1, 9))):
        d = apex + rng.uniform(-1, 1, (3000, 3)) * spread - np.array([0, 0, spread[2] / 2]) - F
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        L, g = cone_chord_gradients(F, d, apex, R, H, np.full(len(d), 1e-9), sizes=True)
        assert g.shape == (len(d), 5) and (L > 0).mean() > 0.1
        h = 1e-6
        fd = np.stack([(chord_cone(F, d, apex, R + h, H) - chord_cone(F, d, apex, R - h, H)) / (2 * h),
                       (chord_cone(F, d, apex, R, H + h) - chord_cone(F, d, apex, R, H - h)) / (2 * h)], 1)
        assert np.quantile(np.abs(g[:, 3:] - fd).max(1), 0.99) < 1e-4
        assert np.abs(fd).max() > 0.1  # the chords do depend on the sizes
        gk = np.empty(5)
        for k in range(0, len(d), 7):  # the compiled kernel, with a cell: the numpy reference's numbers
            Lk = k_chord_cone_gradient(F, d[k, 0], d[k, 1], d[k, 2], apex, R, H, 0.02, gk)
            Lr, gr = cone_chord_gradients(F, d[k:k + 1], apex, R, H, np.array([0.02]), sizes=True)
            assert Lk == pytest.approx(Lr[0], abs=1e-12) and np.allclose(gk, gr[0], atol=1e-9)


def test_cone_model_jacobian_against_differences():
    """The Jacobian of a cone's window model, its sizes free, equals central differences of the
    model: with 12 x 12 rays in every pixel (the model near the pixels' means) each column to 2 %
    of its norm (the rest is the staircase of point rays); the numpy engine gives the compiled
    one's columns with 4 x 4 rays."""
    from conecal.imaging.localise.fit import start_parameters
    from conecal.imaging.localise.model import ShadowModel

    cone = Marker("cone", 2.0, 8.0, 0.2)
    rng = np.random.default_rng(17)
    p = np.array([3.0, -2.0, 4.0]) + rng.uniform(-1, 1, 3)
    rc = DET.uv_to_px(POSE.project(p[None])[0])
    s = _depth(p, rc)
    box = fit_window(POSE, DET, cone, rc, s, fit_size=True)
    idx, x = start_parameters(rc, s, 1e4, 5, 0.5, True, cone)
    x[idx["bg"]] = rng.normal(0, 0.02, 5)
    x[idx["radius_scale"]], x[idx["height_scale"]] = 1.05, 0.97

    def model(engine, level):
        m = ShadowModel(POSE, DET, cone, box, 3, level, "quadratic", (), 0.5, True, s, engine)
        m.set_rays(np.full(m.shape, level))
        return m

    fine = model("numba", 12)
    J = fine.evaluate(x, idx)[1]
    for name, h in (("row", 0.05), ("col", 0.05), ("mu_scale", 1e-3), ("radius_scale", 1e-3),
                    ("height_scale", 1e-3)):
        i = idx[name]
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        fd = (fine.evaluate(xp, idx, want_jac=False)[0] - fine.evaluate(xm, idx, want_jac=False)[0]) / (2 * h)
        assert np.linalg.norm(J[:, i] - fd) < 0.02 * np.linalg.norm(fd), name
    Jc, Jn = model("numba", 4).evaluate(x, idx)[1], model("numpy", 4).evaluate(x, idx)[1]
    assert np.abs(Jc - Jn).max() < 1e-7 * np.abs(Jc).max()


def test_far_neighbours_do_not_change_the_fit():
    """Markers whose shadows miss the window are left out of the model: the fit is the same with
    them; a neighbour whose shadow reaches in is kept (the fit without it differs)."""
    pt = np.array([2.0, 4.0, -6.0])
    near = (BALL, pt + np.array([0.0, 0.0, 2.3]))
    img, rc = _patch_image(pt, 1e4, rng=np.random.default_rng(7), others=[near])
    far = [(BALL, pt + np.array([0.0, 0.0, z])) for z in (12.0, -15.0, 25.0)]
    a = fit_marker(img, 1e4, POSE, DET, BALL, rc, _depth(pt, rc), others=[near])
    b = fit_marker(img, 1e4, POSE, DET, BALL, rc, _depth(pt, rc), others=[near, *far])
    alone = fit_marker(img, 1e4, POSE, DET, BALL, rc, _depth(pt, rc))
    assert (a.row, a.col, a.std_px) == (b.row, b.col, b.std_px)
    assert abs(alone.row - a.row) > 0.1 * a.std_px[0]

def test_balls_on_a_real_radiograph():
    """Ball shadows multiplied onto axitom's flat-corrected Nikon projection (tests/data/axitom:
    real noise, the shadow of a polymer bar behind them, its notch and its edges): within 0.03 px
    where the background is smooth over the window; across the bar's steep edge the fit says it
    is poor instead of passing a biased centre as good."""
    import tifffile
    from pathlib import Path

    from independent_render import render

    rad = tifffile.imread(Path(__file__).parent / "data" / "axitom" / "radiogram.tif").astype(float)
    flat = rad[100:1900, 20:300]
    I0 = float(flat.mean() / (np.diff(flat, axis=1) / math.sqrt(2)).var())  # its noise: Poisson at I0 ~ 1.2e5
    det = DetectorGrid.centred(rad.shape, 0.1)
    pose = G.pose(0.0)
    F = np.asarray(pose.source_mm)
    rng = np.random.default_rng(3)
    for rc0, smooth in (((300.3, 750.6), True), ((1000.4, 420.7), True), ((1000.2, 1090.3), True),
                        ((300.3, 385.4), False)):
        p = F + 0.66 * (det.pixel_position(pose, *rc0) - F)
        rc = det.uv_to_px(pose.project(p[None])[0])
        r0, r1, c0, c1 = shadow_box(pose, det, BALL, p, pad_px=20)
        bg = rad[r0:r1 + 1, c0:c1 + 1]
        lam = render(pose, det, [("ball", p, 1.0, 0.0, 0.2)], (r0, r1, c0, c1), I0=I0, background=bg, ss=5)
        T = lam / (I0 * bg)  # the radiograph's noise scaled by T, topped up to Poisson
        img = lam + rng.normal(0.0, 1.0, lam.shape) * np.sqrt(np.clip(I0 * bg * T * (1 - T), 0, None))
        f = fit_marker(img, I0 * float(np.median(bg)), pose, det, BALL, rc + 0.2, _depth(p, rc) * 1.002,
                       origin=(r0, c0), blur_px=None)
        if smooth:
            assert not f.flags and math.hypot(f.row - rc[0], f.col - rc[1]) < 0.03, (rc0, f.row - rc[0], f.col - rc[1])
        else:
            assert any(fl.startswith("poor fit") for fl in f.flags), f.flags


def test_cone_size_by_one_scale():
    """A cone 10 % larger than declared: with one scale for its radius and height the apex comes
    out as precisely as with the size known, with the two apart 2.5 times less precisely."""
    cone = Marker("cone", 2.0, 8.0, 0.2)
    big = Marker("cone", 2.2, 8.8, 0.2)
    p = np.array([3.0, -2.0, 4.0])
    img, rc = _patch_image(p, 1e4, rng=np.random.default_rng(5), mk=big, half=110, below=70)
    one = fit_marker(img, 1e4, POSE, DET, cone, rc + 0.1, _depth(p, rc), fit_size="scale")
    two = fit_marker(img, 1e4, POSE, DET, cone, rc + 0.1, _depth(p, rc), fit_size=True)
    assert one.info["radius_scale"] == pytest.approx(1.1, abs=0.01) and "height_scale" not in one.info
    assert math.hypot(one.row - rc[0], one.col - rc[1]) < 4 * math.hypot(*one.std_px)
    bound = marker_crlb(POSE, DET, big, p, 1e4)["radial_px"]
    assert math.hypot(*one.std_px) < 1.3 * bound < 0.6 * math.hypot(*two.std_px)
    with pytest.raises(ConecalError, match="fit_size must be"):
        fit_marker(img, 1e4, POSE, DET, cone, rc, _depth(p, rc), fit_size="shape")
