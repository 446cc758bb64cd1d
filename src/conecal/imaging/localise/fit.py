"""The model fit of a marker's shadow to the grey values around it (:func:`fit_marker`), and of
the markers of one image (:func:`fit_markers`).

Model fits solve for the Pearson residuals (I - model) / sqrt(model), Poisson maximum likelihood
to first order; their covariance is the inverse Fisher information at the fit, scaled by the
reduced chi-square. The image model is :class:`~conecal.imaging.localise.model.ShadowModel`.
"""

from __future__ import annotations

import math

import numpy as np

from conecal.errors import ConecalError
from conecal.imaging.localise.background import BACKGROUNDS, start_background_from_border
from conecal.imaging.localise.model import ShadowModel
from conecal.imaging.localise.result import Localisation, box_flags
from conecal.imaging.localise.solver import levenberg_marquardt, sum_of_squares
from conecal.imaging.localise.window import fit_window, point_from_uv, window_values
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ViewPose
from conecal.model.markers import Marker

__all__ = ["fit_marker", "fit_markers", "size_columns", "start_parameters"]

_LM_TOL = 1e-2  # Gauss-Newton stops at a step below 0.1 std (taken blind): within 0.01 std of the root
# after a cone's coarse pass (a consistent start, a few std from the root) one Gauss-Newton step
# of up to 7 std (50 in J'J units), taken blind, ends the fit: a one-step estimator, as efficient
# as the root (the step after it is a few hundredths of a std); a step that moves the shadow out
# of its rays is not trusted
_ONE_STEP = 50.0
_GROW_PX = 0.25  # the margin (px) of the fitted marker's edge for its motion during the fit
_SMOOTH_TOL = {"ball": 0.05, "cone": 0.01}  # a one-ray pixel's error allowed (noise units; see fit_marker)

def fit_marker(image: np.ndarray, I0: float, pose: ViewPose, det: DetectorGrid, marker: Marker, start_rc,
               depth_fraction: float, *, blur_px: float | None = 0.5, supersample: int = 4, pad: int = 6,
               fit_depth: bool = True, fit_size: bool | str = False, others=(), background: str = "quadratic",
               adaptive: bool = True, smooth_tol: float | None = None, max_iter: int = 30, origin=(0, 0),
               offset: bool | str = False, engine: str = "auto") -> Localisation:
    """Fit the exact shadow model of a marker to the grey values around it.

    Parameters
    ----------
    image : ndarray
        Raw intensities (dark subtracted; flat-normalised images times I0 are fine): the whole
        image, or a crop of it whose first pixel is detector pixel ``origin`` (see :func:`fit_crop`).
    I0 : float
        Unattenuated intensity (fitted as well; the start comes from the window's border).
    pose : ViewPose
        The view's source and detector (from a first calibration), in any frame in which the
        cone's axis is +z.
    det : DetectorGrid
    marker : Marker
    start_rc : (row, col)
        Starting position of the calibration point's projection.
    depth_fraction : float
        Starting value of s in point = F + s (Q - F) (1 / magnification).
    blur_px : float or None
        Detector blur (Gaussian sigma, px); None fits it.
    supersample : int
        Sub-pixel rays per side in the pixels near an edge of a shadow (the simulator's default 4).
    pad : int
        Pixels of background around the shadow in the fitted window (:func:`fit_window`).
    fit_depth : bool
        Fit the depth s (else hold it at ``depth_fraction``).
    fit_size : {False, True, "scale"}
        Marker size unknown: fit the ball radius (cone base radius and height apart; "scale":
        both by one factor, the cone's shape known) and hold the depth at ``depth_fraction``
        (size and depth are nearly interchangeable in a shadow). A cone's height free costs a
        factor 2.5 in the apex's bound along its axis; one scale costs nothing
        (``benchmarks/bench_images.py``).
    others : list of (Marker, point_mm)
        Neighbouring markers whose shadows reach into the window (modelled, not fitted).
    background : {"quadratic", "plane", "cubic", "none"}
        The window's background b(r, c) = exp(-polynomial) (a polynomial in attenuation) that
        multiplies I0: "quadratic" (5 parameters, the default), "plane" (a gradient, 2), "cubic"
        (9: for a ball near the edge of a plastic holder's shadow; 20-35 % less precise), "none"
        (a flat I0 only). Real markers sit in a holder whose smooth attenuation would bias the
        centre of a flat-background fit (a 20 % gradient over the window: 1.5 px).
    adaptive : bool
        Supersample only the pixels near an edge (where the transmission is not smooth to within
        ``smooth_tol`` of the pixel's Poisson noise at I0); False supersamples every pixel, as
        does any fit of the size.
    smooth_tol : float or None
        Largest error of a pixel's one-ray mean allowed, in units of its noise (about); None:
        0.05 for balls, 0.01 for cones. The error is systematic: over the hundreds of pixels of
        a cone's shadow 0.05 biased the apex along the axis by 0.005-0.01 px on images the model
        did not make (``benchmarks/bench_images.py``).
    max_iter : int
        Gauss-Newton iterations at most.
    origin : (row, col)
        Detector pixel of ``image[0, 0]`` when ``image`` is a crop.
    offset : {False, True, "plane"}
        Fit an additive intensity on every pixel of the window: I0 offset0 (True), or
        I0 (offset0 + offset1 u + offset2 v), u and v the window's normalised coordinates
        ("plane"). Scatter fills the shadow in, which no multiplicative background can model
        (5 % of the open beam moved a cone's apex by 0.09 px; ``benchmarks/bench_images.py``
        has what each choice does with scatter and with a PSF's tails).
    engine : {"auto", "numba", "numpy"}
        The model's kernels: compiled by numba (cached on disk after the first compilation), or
        plain numpy (slower; the reference).

    Returns
    -------
    Localisation
        Position (row, col), its standard deviation (from the covariance scaled by the reduced
        chi-square), flags; ``info`` holds the other parameters (depth, mu_scale, I0, the
        background coefficients ``bg``, blur, sizes), ``chi2_reduced``, ``nfev`` and ``n_rays``.

    Notes
    -----
    The free parameters are the position, the depth (unless ``fit_size``), the attenuation
    scale, I0, the background coefficients, and optionally the blur and the size. Derivatives
    in the marker's point and sizes are analytic for balls and cones (smoothed over a ray's cell
    at the silhouette); one evaluation of the model gives all columns of the Jacobian. Only the
    ``others`` whose shadows reach the window are modelled.
    """
    if background not in BACKGROUNDS:
        raise ConecalError(f"unknown background {background!r}; use one of {sorted(BACKGROUNDS)}")
    box = fit_window(pose, det, marker, start_rc, depth_fraction, pad=pad, fit_size=fit_size)
    if box is None:
        raise ConecalError("the marker's shadow is off the detector")
    obs = window_values(image, origin, box)
    margin = int(math.ceil(4 * blur_px)) + 1 if blur_px is not None else 9  # a fitted blur up to 2 px
    size_cols = size_columns(fit_size, marker)
    model = ShadowModel(pose, det, marker, box, margin, supersample, background, others, blur_px, size_cols,
                         depth_fraction, engine)
    nbg = BACKGROUNDS[background]
    idx, x0 = start_parameters(start_rc, depth_fraction, I0, nbg, blur_px, fit_size, marker, offset)
    start_background_from_border(x0, idx, model, obs, margin, nbg, pad)
    free = np.ones(x0.size, dtype=bool)
    if not fit_depth or fit_size:
        free[idx["depth"]] = False
    if smooth_tol is None:
        smooth_tol = _SMOOTH_TOL[marker.kind]
    tol = smooth_tol * 3.0 / math.sqrt(max(float(x0[4]), 1.0))  # |T(centre) - mean T(corners)| ~ 3x the error
    # a size fitted may grow the shadow far beyond the rays' margin (a cone 10 % larger than
    # declared made the adaptive fit diverge): every pixel is supersampled then
    adaptive = adaptive and not fit_size
    shape = _FittedShape(pose, det, marker, model, idx, adaptive, supersample)
    x, r, H, nfev, ok = _fit_with_ray_updates(model, shape, lambda x: model.residuals(x, idx, obs), x0, free,
                                             tol, max_iter, adaptive, coarse=adaptive and marker.kind == "cone")
    dof = max(r.size - int(free.sum()), 1)
    chi2 = sum_of_squares(r) / dof
    counts = x[4] >= 50  # Poisson counts: chi-square about 1 for a good fit
    try:
        cov = np.linalg.inv(H) * (max(chi2, 1.0) if counts else chi2)
        std = (math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1]))
    except (np.linalg.LinAlgError, ValueError):
        std = (float("nan"), float("nan"))
    flags = _fit_flags(box, det, chi2, counts, x, start_rc, ok)
    info = {n: float(x[i]) for n, i in idx.items() if n not in ("row", "col", "bg", "offset") and not n.startswith("bg")}
    info["bg"] = [float(v) for v in x[idx["bg"]]]
    info.update(chi2_reduced=chi2, nfev=int(nfev), n_rays=int(model.n_rays), window=tuple(int(b) for b in box))
    return Localisation(row=float(x[0]), col=float(x[1]), std_px=std, flags=flags, method=f"{marker.kind} model fit",
                        info=info)


def size_columns(fit_size, marker):
    """The model's size columns: False, True (each size), or "scale" (a cone's two sizes by one factor)."""
    if fit_size not in (False, True, "scale"):
        raise ConecalError(f"fit_size must be False, True or 'scale', not {fit_size!r}")
    return fit_size if fit_size == "scale" and marker.kind == "cone" else bool(fit_size)


def start_parameters(start_rc, depth_fraction, I0, nbg, blur_px, fit_size, marker, offset=False):
    """Index of each fitted parameter by name (``"bg"``: the background's), and the start vector."""
    names = ["row", "col", "depth", "mu_scale", "I0"]
    names += [f"bg{k}" for k in range(nbg)]
    x0 = [start_rc[0], start_rc[1], depth_fraction, 1.0, float(I0)] + [0.0] * nbg
    if blur_px is None:
        names.append("blur")
        x0.append(0.5)
    if fit_size:
        names.append("radius_scale")
        x0.append(1.0)
        if marker.kind == "cone" and fit_size != "scale":
            names.append("height_scale")
            x0.append(1.0)
    if offset not in (False, True, "constant", "plane") or (offset == "plane" and nbg < 2):
        raise ConecalError(f"offset must be False, True (a constant) or 'plane' (with a background of at least a "
                           f"plane), not {offset!r}")
    n_off = 3 if offset == "plane" else (1 if offset else 0)
    names += [f"offset{k}" for k in range(n_off)]
    x0 += [0.0] * n_off
    idx = {n: i for i, n in enumerate(names)}
    if n_off:
        idx["offset"] = np.arange(len(names) - n_off, len(names))
    idx["bg"] = np.arange(5, 5 + nbg)
    return idx, np.array(x0, dtype=float)


class _FittedShape:
    """The fitted marker at a parameter vector: its point and size, shadow size, ray levels."""

    def __init__(self, pose, det, marker, model, idx, adaptive, supersample):
        self.pose, self.det, self.marker, self.model, self.idx = pose, det, marker, model, idx
        self.adaptive, self.supersample = adaptive, supersample

    def sizes(self, x):
        """The marker's radius and height (mm) at ``x``."""
        idx, marker = self.idx, self.marker
        rs = abs(x[idx["radius_scale"]]) if "radius_scale" in idx else 1.0
        hs = abs(x[idx["height_scale"]]) if "height_scale" in idx else (
            rs if marker.kind == "ball" or self.model.one_scale else 1.0)
        return marker.radius_mm * rs, marker.height_mm * hs

    def state(self, x):
        """The marker's point (mm), radius and height at ``x``."""
        return (point_from_uv(self.pose, self.det, (x[0], x[1]), x[2]),) + self.sizes(x)

    def levels(self, x, tol_, grow_px, near_only=False):
        """Sub-pixel rays per side of every pixel at ``x`` (all ``supersample`` when not adaptive;
        ``near_only``: 1 near a shadow, else 0)."""
        if not self.adaptive:
            return np.full(self.model.shape, 1 if near_only else int(self.supersample))
        C, R, H = self.state(x)
        return self.model.levels(C, R, H, tol_, grow_px * self.model.cell, near_only)

    def size_px(self, x):
        """The shadow's size (radius, or the larger of radius and height) in pixels at ``x``."""
        R, H = self.sizes(x)
        det = self.det
        return (R if self.marker.kind == "ball" else max(R, H)) / (abs(x[2]) * min(det.pitch_row, det.pitch_col))


def _fit_with_ray_updates(model, shape, fun, x0, free, tol, max_iter, adaptive, coarse=False):
    """Levenberg-Marquardt fits, the sub-pixel rays set again (up to twice) when the shadow moved
    or grew out of them; returns x, residuals, H, evaluations, converged.

    While the rays may still be set again, a run stops as soon as the shadow has moved out of
    them: a shadow modelled with too few rays near its edges converges slowly or not at all (a
    cone's start from the line fit is 0.3-2 px off along its axis). ``coarse``: two iterations
    with one ray per pixel first (for such a start), the second step taken blind (the sub-pixel
    rays' first evaluation is there); from there a step below ``_ONE_STEP`` ends the fit.
    """
    x, nfev = x0, 0
    if coarse:  # near the solution first with one ray per pixel, at a quarter of the rays' cost
        model.set_rays(shape.levels(x0, tol, _GROW_PX, near_only=True))
        x, r, H, nfev, ok = levenberg_marquardt(fun, x0, free, max_iter=min(max_iter, 2), tol=_LM_TOL,
                                                last_blind=True)
    level = shape.levels(x, tol, _GROW_PX)
    model.set_rays(level)
    x_rays = x

    def moved(x, x_rays):
        return math.hypot(x[0] - x_rays[0], x[1] - x_rays[1]) + abs(shape.size_px(x) - shape.size_px(x_rays))

    for attempt in range(3):
        last = attempt == 2 or adaptive is False
        stop = None if last else (lambda x, x_rays=x_rays: moved(x, x_rays) >= 0.8 * _GROW_PX)
        one_step = coarse and attempt == 0
        x, r, H, n, ok = levenberg_marquardt(fun, x, free, max_iter=max_iter,
                                             tol=_ONE_STEP if one_step else _LM_TOL, stop=stop)
        nfev += n
        # the shadow may have moved or grown out of its sub-pixel rays (their margin is _GROW_PX):
        # check, refit
        far = moved(x, x_rays) >= 0.8 * _GROW_PX
        ok = ok and not (one_step and far)  # a long blind step: not converged
        if last or not far or not np.any(shape.levels(x, 2 * tol, 0.0) > model.level):
            if far and not ok and not last:  # stopped, yet the rays hold the shadow: go on
                x, r, H, n, ok = levenberg_marquardt(fun, x, free, max_iter=max_iter, tol=_LM_TOL)
                nfev += n
            break
        model.set_rays(np.maximum(shape.levels(x, tol, _GROW_PX), model.level))
        x_rays = x
    return x, r, H, nfev, ok


def _fit_flags(box, det, chi2, counts, x, start_rc, ok):
    """The flags of a fit: the window's, a poor fit, a far move, no convergence."""
    flags = box_flags(box, det.shape)
    if counts and chi2 > 2.0:
        flags.append(f"poor fit (reduced chi-square {chi2:.1f})")
    if abs(x[0] - start_rc[0]) > 5 or abs(x[1] - start_rc[1]) > 5:
        flags.append("the fit moved far from its start")
    if not ok:
        flags.append("the fit did not converge")
    return flags


def fit_markers(image: np.ndarray, I0: float, pose: ViewPose, det: DetectorGrid, jobs, *, on_error: str = "raise",
                **options) -> list:
    """Fit several markers of one image: :func:`fit_marker` for each job.

    Parameters
    ----------
    image, I0, pose, det
        As in :func:`fit_marker`, shared by the jobs.
    jobs : iterable of dict
        Each with ``marker``, ``start_rc``, ``depth_fraction`` and optionally ``others`` and any
        keyword option of :func:`fit_marker` for that marker alone.
    on_error : {"raise", "return"}
        On a :class:`ConecalError`, raise it, or put the exception in the result's place.
    **options
        Keyword options of :func:`fit_marker` for every job.

    Returns
    -------
    list of Localisation (or ConecalError with ``on_error="return"``), in the order of the jobs.

    Notes
    -----
    Every argument is a small picklable value (dataclasses, arrays, tuples), so a process pool
    can run one image per task, e.g. ``pool.submit(fit_markers, image, I0, pose, det, jobs)``;
    to send less than a whole image, cut each marker's window with :func:`fit_window` and
    :func:`fit_crop` and pass ``origin``.
    """
    out = []
    for job in jobs:
        job = dict(job)
        kw = {**options, **{k: v for k, v in job.items() if k not in ("marker", "start_rc", "depth_fraction")}}
        try:
            out.append(fit_marker(image, I0, pose, det, job["marker"], job["start_rc"], job["depth_fraction"], **kw))
        except ConecalError as exc:
            if on_error != "return":
                raise
            out.append(exc)
    return out
