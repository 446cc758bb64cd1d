"""Find the shadows in an attenuation image: connected regions above the noise."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

__all__ = ["find_blobs"]


def find_blobs(p: np.ndarray, I0: float, min_pixels: int = 6) -> list[dict]:
    """Connected shadows in an attenuation image: bounding box, area, peak, centroid."""
    # the noise of the attenuation image from the data (images may be counts or normalised)
    step = max(1, p.size // 250_000)
    sample = p.ravel()[::step]
    noise = 1.4826 * float(np.median(np.abs(sample - np.median(sample))))
    if noise == 0:
        noise = 1.0 / math.sqrt(max(I0, 1.0))
    sm = ndimage.gaussian_filter(p, 1.0)
    thr = max(3 * noise, 0.15 * float(sm.max())) if sm.max() > 0 else np.inf
    lab, n = ndimage.label(sm > thr)
    blobs = []
    for k, sl in enumerate(ndimage.find_objects(lab), 1):
        if sl is None:
            continue
        m = lab[sl] == k
        if m.sum() < min_pixels:
            continue
        rows, cols = np.nonzero(m)
        w = p[sl][m]
        blobs.append({"box": (sl[0].start, sl[0].stop - 1, sl[1].start, sl[1].stop - 1), "area": int(m.sum()),
                      "peak": float(w.max()), "centroid": (float(sl[0].start + (rows * w).sum() / w.sum()),
                                                            float(sl[1].start + (cols * w).sum() / w.sum()))})
    blobs.sort(key=lambda b: -b["area"] * b["peak"])
    return blobs
