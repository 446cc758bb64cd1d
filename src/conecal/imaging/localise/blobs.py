"""Find the shadows in an attenuation image: connected regions above the noise."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

__all__ = ["find_blobs"]


def find_blobs(p: np.ndarray, I0: float, min_pixels: int = 6) -> list[dict]:
    """Connected shadows in an attenuation image: bounding box, area, peak, centroid (pixels).

    The one finder of conecal's detection (:mod:`conecal.imaging.shadows`). The noise level from a
    sample of the pixels, the threshold max(3 noise, 15 % of the peak) on the
    image (smoothed by a 3 x 3 box only when the threshold is near the noise), components found
    on a 2 x 2 pooled mask and split again at full resolution inside each component's box.
    """
    sample = p.ravel()[:: max(1, p.size // 65_536)]
    med = float(np.median(sample))
    noise = 1.4826 * float(np.median(np.abs(sample - med))) or 1.0 / math.sqrt(max(I0, 1.0))
    peak = float(p.max())
    sm = p if 0.15 * peak > 8 * noise else ndimage.uniform_filter(p, 3)
    peak = float(sm.max())
    thr = max(3 * noise, 0.15 * peak) if peak > 0 else np.inf
    mask = sm > thr
    g = 2 if min(mask.shape) >= 64 else 1
    if g > 1:
        mm = mask[: mask.shape[0] - mask.shape[0] % 2, : mask.shape[1] - mask.shape[1] % 2]
        pooled = mm[0::2, 0::2] | mm[1::2, 0::2] | mm[0::2, 1::2] | mm[1::2, 1::2]
    else:
        pooled = mask
    lab, _ = ndimage.label(pooled)
    blobs = []
    for idx, sl in enumerate(ndimage.find_objects(lab), 1):
        if sl is None:
            continue
        s0, s1 = max(sl[0].start - 1, 0), min(sl[0].stop + 1, lab.shape[0])
        t0, t1 = max(sl[1].start - 1, 0), min(sl[1].stop + 1, lab.shape[1])
        own = np.repeat(np.repeat(lab[s0:s1, t0:t1] == idx, g, axis=0), g, axis=1)  # this component only
        b0, a0 = s0 * g, t0 * g
        w_all = p[b0:b0 + own.shape[0], a0:a0 + own.shape[1]]
        m_all = mask[b0:b0 + own.shape[0], a0:a0 + own.shape[1]] & own[: w_all.shape[0], : w_all.shape[1]]
        parts, n_parts = ndimage.label(m_all)  # shadows that the pooling joined, apart again
        for k in range(1, n_parts + 1):
            m = parts == k
            if m.sum() < min_pixels:
                continue
            rows, cols = np.nonzero(m)
            ww = w_all[m]
            blobs.append({"box": (b0 + int(rows.min()), b0 + int(rows.max()), a0 + int(cols.min()), a0 + int(cols.max())),
                          "area": int(m.sum()), "peak": float(ww.max()),
                          "centroid": (float(b0 + (rows * ww).sum() / ww.sum()), float(a0 + (cols * ww).sum() / ww.sum()))})
    blobs.sort(key=lambda b: -b["area"] * b["peak"])
    return blobs
