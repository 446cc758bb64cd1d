"""A scan's images as line integrals: flat and dark applied, checked, in one array.

Examples
--------
>>> import numpy as np
>>> from conecal.imaging.projections import line_integrals_of
>>> p = line_integrals_of(np.full((2, 2), 500.0), flat=np.full((2, 2), 1000.0), dark=None, I0=None)
>>> round(float(p[0, 0]), 6)  # -log(1/2)
0.693147
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from conecal.errors import ConecalError
from conecal.io.scan import read_image

__all__ = ["line_integrals_of", "scan_line_integrals"]


def _checked_flat(flat, dark, name: str) -> np.ndarray:
    f = np.asarray(flat, float) - (0.0 if dark is None else np.asarray(dark, float))
    if not np.all(np.isfinite(f)):
        raise ConecalError(f"the flat field {name} holds NaN or infinite values (after the dark): give a valid flat")
    good = f > 0
    if good.mean() < 0.99 or np.median(f) <= 0:
        raise ConecalError(f"the flat field {name} is zero or below the dark in {100 * (1 - good.mean()):.1f} % of its "
                           "pixels: give the open-beam image (and the dark taken with it)")
    return np.maximum(f, 1e-6 * float(np.median(f)))


def line_integrals_of(image, *, flat=None, dark=None, I0=None, flat_name: str = "flat") -> np.ndarray:
    """``-log(I / I0)`` of one image: ``(image - dark) / (flat - dark)`` with a flat, else ``image / I0``.

    Pixels at or below zero count are clipped to a millionth of I0 (they carry no information
    but must not be infinite). Returns float32.
    """
    img = np.asarray(image, float) - (0.0 if dark is None else np.asarray(dark, float))
    if flat is not None:
        ratio = img / _checked_flat(flat, dark, flat_name)
    else:
        if I0 is None or not I0 > 0:
            raise ConecalError("without a flat field the open-beam level I0 must be given")
        ratio = img / float(I0)
    return (-np.log(np.clip(ratio, 1e-6, None))).astype(np.float32)


def scan_line_integrals(scan, *, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Every image of a scan as line integrals, and the stage angles (deg).

    Without a flat field the open-beam level is the 99.5th percentile of all images (a scan
    with no open beam anywhere, e.g. a half-fan scan of a wide object, needs a flat).

    Returns
    -------
    (images float32 of shape (n_views, n_rows, n_cols), angles_deg)
    """
    det = scan.detector
    flat = read_image(scan.flat, det.shape, allow_constant=True) if scan.flat is not None else None
    dark = read_image(scan.dark, det.shape, allow_constant=True) if scan.dark is not None else None
    gain = 1.0 / _checked_flat(flat, dark, str(scan.flat)) if flat is not None else None
    raw = np.empty((len(scan.images),) + tuple(det.shape), np.float32)
    for k, im in enumerate(tqdm(scan.images, desc="read", unit="image", disable=not progress)):
        raw[k] = read_image(im.file, det.shape)
    I0 = None
    if flat is None:
        sample = raw[:, ::4, ::4] - (0.0 if dark is None else dark[::4, ::4])
        I0 = float(np.percentile(sample, 99.5))
        if not I0 > 0:
            raise ConecalError("the images are dark everywhere: give a flat field (open-beam image) in the manifest")
    scale = gain if gain is not None else 1.0 / I0
    for k in range(raw.shape[0]):  # in place, image by image
        ratio = (raw[k] - (0.0 if dark is None else dark)) * scale
        raw[k] = -np.log(np.clip(ratio, 1e-6, None))
    return raw, np.array([im.angle_deg for im in scan.images], float)
