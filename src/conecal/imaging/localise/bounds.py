"""The Cramer-Rao bound of a marker's projected position under Poisson noise, for the image model
that :func:`~conecal.imaging.localise.fit.fit_marker` fits."""

from __future__ import annotations

import math

import numpy as np

from conecal.errors import ConecalError
from conecal.imaging.localise.background import BACKGROUNDS
from conecal.imaging.localise.fit import size_columns, start_parameters
from conecal.imaging.localise.model import ShadowModel
from conecal.imaging.localise.window import fit_window
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ViewPose
from conecal.model.markers import Marker

__all__ = ["marker_crlb"]


def marker_crlb(pose: ViewPose, det: DetectorGrid, marker: Marker, point_mm, I0: float, *, blur_px: float = 0.5,
                supersample: int = 4, pad: int = 6, background: str = "quadratic", others=(), fit_blur: bool = False,
                fit_size: bool | str = False, offset: bool | str = False, engine: str = "auto") -> dict:
    """Cramer-Rao bound (px) of the projected marker position under Poisson noise.

    Parameters
    ----------
    pose, det, marker
        As in :func:`fit_marker`.
    point_mm : array_like of shape (3,)
        The marker's true point.
    I0 : float
        Unattenuated counts per pixel.
    blur_px, supersample, pad, background, others
        The image model and window of :func:`fit_marker` (every pixel supersampled here); with
        ``background="none"`` the bound of a known flat background.
    fit_blur, fit_size, offset
        The bound when the blur (``blur_px=None`` in :func:`fit_marker`; its true value
        ``blur_px``), the marker's size (``fit_size`` True or "scale": the depth held) or an
        additive offset (``offset`` of :func:`fit_marker`, true value 0) is estimated too.

    Returns
    -------
    dict
        ``{"row_px", "col_px", "radial_px"}`` standard deviations. Nuisance parameters (depth,
        attenuation scale, I0, background) are estimated jointly, as in :func:`fit_marker`.
    """
    pt = np.asarray(point_mm, dtype=float)
    rc = det.uv_to_px(pose.project(pt[None])[0])
    F = pose.source_mm
    Q = det.pixel_position(pose, rc[0], rc[1])
    s = float(np.linalg.norm(pt - F) / np.linalg.norm(Q - F))
    box = fit_window(pose, det, marker, rc, s, pad=pad)
    if box is None:
        raise ConecalError("the marker's shadow is off the detector")
    nbg = BACKGROUNDS.get(background)
    if nbg is None:
        raise ConecalError(f"unknown background {background!r}; use one of {sorted(BACKGROUNDS)}")
    margin = int(math.ceil(4 * (blur_px + (0.01 if fit_blur else 0.0)))) + 1
    model = ShadowModel(pose, det, marker, box, margin, supersample, background, others,
                         None if fit_blur else blur_px, size_columns(fit_size, marker), s, engine)
    model.set_rays(np.full(model.shape, int(supersample)))
    idx, x = start_parameters(rc, s, I0, nbg, None if fit_blur else blur_px, fit_size, marker, offset)
    if fit_blur:
        x[idx["blur"]] = blur_px
    # central differences of the image model as simulated (every pixel supersampled): the
    # derivative of the expected image itself
    lam = model.evaluate(x, idx, want_jac=False)[0]
    steps = {"row": 1e-3, "col": 1e-3, "depth": 1e-6, "mu_scale": 1e-5, "I0": 1e-3 * I0, "blur": 1e-3,
             "radius_scale": 1e-5, "height_scale": 1e-5}
    keep = [i for n, i in idx.items() if n not in ("bg", "offset") and not (fit_size and n == "depth")]
    J = np.empty((lam.size, x.size))
    for i in range(x.size):
        name = next(n for n, k in idx.items() if n not in ("bg", "offset") and k == i)
        h = steps.get(name, 1e-5)  # bg0, bg1, ...: 1e-5
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (model.evaluate(xp, idx, want_jac=False)[0] - model.evaluate(xm, idx, want_jac=False)[0]) / (2 * h)
    J = J[:, sorted(keep)]
    Fi = (J / lam[:, None]).T @ J
    C = np.linalg.inv(Fi)
    return {"row_px": float(math.sqrt(C[0, 0])), "col_px": float(math.sqrt(C[1, 1])),
            "radial_px": float(math.sqrt(C[0, 0] + C[1, 1]))}
