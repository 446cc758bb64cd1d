"""Attenuation images: -log(I / I0) of raw grey values, with the flat and dark fields."""

from __future__ import annotations

import numpy as np

__all__ = ["attenuation"]


def attenuation(image, I0=None, flat=None, dark=None) -> tuple[np.ndarray, float]:
    """-log(I / I0) of an image, with flat and dark fields when given; returns (p, I0).

    Examples
    --------
    >>> p, I0 = attenuation([[1000.0, 500.0]], I0=1000.0)
    >>> p.round(4).tolist(), I0
    ([[-0.0, 0.6931]], 1000.0)

    Without I0 the median of the image is taken (most pixels see the open beam).
    """
    img = np.asarray(image, dtype=float)
    if dark is not None:
        img = img - dark
    if flat is not None:
        f = np.asarray(flat, dtype=float) - (dark if dark is not None else 0.0)
        I0v = float(np.median(f))
        ratio = img / np.maximum(f, 1e-9)
    else:
        I0v = float(np.median(img)) if I0 is None else float(I0)
        ratio = img / max(I0v, 1e-9)
    return -np.log(np.clip(ratio, 1e-6, None)), I0v
