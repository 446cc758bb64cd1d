"""The window's local background: a polynomial in attenuation, and its start from the window's border.

The model multiplies I0 by b(r, c) = exp(-sum_k a_k phi_k(r, c)), phi_k the polynomial's columns
in the window's normalised coordinates (``BACKGROUNDS`` gives their number by name).
"""

from __future__ import annotations

import math

import numpy as np

from conecal.errors import ConecalError

__all__ = ["BACKGROUNDS", "background_basis", "start_background_from_border"]

BACKGROUNDS = {"none": 0, "constant": 0, "plane": 2, "quadratic": 5, "cubic": 9}


def background_basis(kind: str, rr, cc, centre, half):
    """Columns phi_k (..., k) of the background's polynomial in normalised window coordinates."""
    if kind not in BACKGROUNDS:
        raise ConecalError(f"unknown background {kind!r}; use one of {sorted(BACKGROUNDS)}")
    u = (rr - centre[0]) / half[0]
    v = (cc - centre[1]) / half[1]
    if kind == "plane":
        return np.stack([u, v], -1)
    if kind == "quadratic":
        return np.stack([u, v, u * u - 1.0 / 3.0, u * v, v * v - 1.0 / 3.0], -1)
    if kind == "cubic":
        return np.stack([u, v, u * u - 1.0 / 3.0, u * v, v * v - 1.0 / 3.0, u ** 3, u * u * v, u * v * v, v ** 3], -1)
    return np.zeros(u.shape + (0,))


def _start_background(obs, phi_box, ring):
    """I0 and background coefficients from the window's border pixels (log-linear least squares)."""
    o = obs.ravel()
    sel = ring.ravel() & (o > 0)
    if sel.sum() < phi_box.shape[1] + 3:
        return None
    A = np.empty((int(sel.sum()), phi_box.shape[1] + 1))
    A[:, 0] = 1.0
    A[:, 1:] = -phi_box[sel]
    try:
        coef = np.linalg.solve(A.T @ A, A.T @ np.log(o[sel]))
    except np.linalg.LinAlgError:
        return None
    return float(np.exp(coef[0])), coef[1:]


def start_background_from_border(x0, idx, model, obs, margin, nbg, pad):
    """Set the start of I0 and of the background in ``x0`` from the window's border (outside every shadow)."""
    m = margin
    phi_box = model.phi.reshape(model.shape + (nbg,))[m:m + obs.shape[0], m:m + obs.shape[1]].reshape(obs.size, nbg)
    ring = np.zeros(obs.shape, dtype=bool)
    k = max(min(pad, 3), 1)
    ring[:k], ring[-k:], ring[:, :k], ring[:, -k:] = True, True, True, True
    st = _start_background(obs, phi_box, ring)
    if st is not None and math.isfinite(st[0]) and st[0] > 0:
        x0[4] = st[0]
        x0[idx["bg"]] = st[1]
