"""Marker shadows in one image, without a geometry: the first stage of a scan's detection, on any worker.

For each image (:func:`find_in_image`, run by :func:`conecal.parallel.map_ordered` on any
executor): read it from its path, divide out the open beam (:mod:`conecal.imaging.fields`),
take the attenuation (:func:`conecal.imaging.localise.attenuation`), take away a holder's
smooth background, find the connected shadows (:func:`conecal.imaging.localise.find_blobs`, the
one finder) and localise each without a geometry (attenuation-weighted centroids for balls, the
paper's line fit for cones). A worker gets a :class:`ShadowSearch` and an image's path, and
returns a small record.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import time

import numpy as np
from scipy import ndimage

from conecal.errors import ConecalError
from conecal.imaging.fields import ImageSource, open_beam, sampled_median
from conecal.imaging.localise import attenuation, ball_centroid, cone_line_fit, find_blobs
from conecal.io.images import read_image
from conecal.model.markers import Marker

__all__ = ["ShadowSearch", "find_in_image", "plausible_shadows", "reduced_background",
           "expand_blocks", "shadow_diameter_px", "clip_level", "line_integrals", "CLIP_MIN_PIXELS", "CLIP_PILE_UP"]


@dataclass(frozen=True)
class ShadowSearch:
    """What a worker needs to find a scan's shadows in one image (a few hundred bytes).

    Attributes
    ----------
    source : ImageSource
        The detector's shape and the open beam's files.
    marker : Marker
        The phantom's marker (ball or cone).
    diameter_px : float
        A generous estimate of a shadow's diameter (:func:`shadow_diameter_px`).
    check_overlap : bool
        Flag shadows that hold two (an octahedron's six shadows, one image holding them all).
    """

    source: ImageSource
    marker: Marker
    diameter_px: float
    check_overlap: bool = False


def shadow_diameter_px(marker: Marker, det, nominal=None) -> float:
    """A generous estimate of a marker shadow's diameter: at the nominal magnification, else 5."""
    mag = nominal.D_mm / max(float(np.hypot(*nominal.source_mm[:2])), 1e-9) if nominal else 5.0
    size = max(marker.radius_mm, marker.height_mm if marker.kind == "cone" else 0.0)
    return 2.0 * size * mag / min(det.pitch_row, det.pitch_col)


def line_integrals(img: np.ndarray, source: ImageSource) -> tuple[np.ndarray, float]:
    """An image's attenuation ``-log(I / I0)`` with the open beam divided out, and I0.

    I0 is the open beam's (the flat's median) or, without a flat, the median of a sample of the
    image (most pixels see the open beam).
    """
    beam = open_beam(source)
    raw = beam.normalised(img)
    I0 = beam.I0 if beam.I0 is not None else sampled_median(raw)
    return attenuation(raw, I0=I0)


def find_in_image(args) -> dict:
    """Stage 1 for one image: its shadows and their geometry-free localisations.

    Parameters
    ----------
    args : (ShadowSearch, path or ImageRef, bool)
        The search, the image, and whether the image holds one marker alone.

    Returns
    -------
    dict
        ``I0``, ``saturated`` (:func:`clip_level`), ``blobs``, ``locs`` (a Localisation, or the
        reason it failed, per blob), ``seconds_read``, ``seconds_find``.
    """
    search, file, single = args
    t0 = time.perf_counter()
    img = read_image(file, search.source.shape)
    t_read = time.perf_counter() - t0
    saturated = clip_level(img)
    p, I0 = line_integrals(img, search.source)
    del img
    coarse = reduced_background(p, search.diameter_px, 8)  # is there a background at all? (cheap)
    if float(np.percentile(coarse, 99)) > 0.05:  # a holder's background (5 % of the beam or more): take it away
        p = p - expand_blocks(reduced_background(p, search.diameter_px, 4), 4, p.shape)
    base = ball_centroid if search.marker.kind == "ball" else cone_line_fit
    blobs = plausible_shadows(find_blobs(p, I0), search.marker.kind)
    locs = []
    for b in blobs:
        try:
            loc = base(p, b)
        except ConecalError as exc:
            locs.append(str(exc))
            continue
        loc.info["blob_area_px"] = int(b["area"])  # the shadow's size as found: checks the manifest's marker size
        if (search.check_overlap and not single
                and len(find_blobs(p[b["box"][0]:b["box"][1] + 1, b["box"][2]:b["box"][3] + 1], I0)) > 1):
            loc.flags.append("overlapping another shadow")
        locs.append(loc)
    return {"I0": I0, "saturated": saturated, "blobs": blobs, "locs": locs, "seconds_read": t_read,
            "seconds_find": time.perf_counter() - t0 - t_read}


def reduced_background(p: np.ndarray, shadow_diameter_px: float, f: int) -> np.ndarray:
    """The smooth background of an attenuation image (a plastic holder) on an ``f``-times reduced grid.

    A grey opening (erosion then dilation) removes every bright feature narrower than its
    window, here 1.5 shadow diameters, and keeps what is broader: the holder's projection.
    """
    nr, nc = p.shape
    small = p[: nr - nr % f, : nc - nc % f].reshape(nr // f, f, nc // f, f).mean(axis=(1, 3))
    size = int(math.ceil(1.5 * shadow_diameter_px / f)) + 2
    return ndimage.uniform_filter(ndimage.grey_opening(small, size=(size, size)), size=3)


def expand_blocks(small: np.ndarray, f: int, shape) -> np.ndarray:
    """Blocks back to full size (edge rows repeated), smoothed over one block."""
    full = np.repeat(np.repeat(small, f, axis=0), f, axis=1)
    pad = ((0, shape[0] - full.shape[0]), (0, shape[1] - full.shape[1]))
    full = np.pad(full, pad, mode="edge")
    return ndimage.uniform_filter(full, size=f) if f > 1 else full


def plausible_shadows(blobs: list[dict], kind: str) -> list[dict]:
    """The blobs that look like marker shadows: the markers of one phantom are alike, so a blob much
    fainter than the typical one, or (for balls) a long thin one, is a residue of the background."""
    if len(blobs) < 2:
        return blobs
    typical = float(np.median([b["peak"] for b in blobs]))
    out = []
    for b in blobs:
        h, w = b["box"][1] - b["box"][0] + 1, b["box"][3] - b["box"][2] + 1
        if b["peak"] < 0.4 * typical or (kind == "ball" and max(h, w) > 4 * min(h, w) and b["area"] < 0.5 * h * w):
            continue
        out.append(b)
    return out


# -- saturation --------------------------------------------------------------------------------------
#: An image is clipped when this many pixels or more sit at its largest value, and more than this many times
#: as many as at the next lower value (a plateau, not a tail of the noise).
CLIP_MIN_PIXELS = 10
CLIP_PILE_UP = 3.0


def clip_level(img: np.ndarray) -> tuple[float, float] | None:
    """The level at which an image is clipped (saturated) and the fraction of its pixels there, or None.

    A detector or an export that saturates piles pixels up at one value, the image's largest:
    at least :data:`CLIP_MIN_PIXELS` of them, and :data:`CLIP_PILE_UP` times as many as at the
    next lower value (the noise's tail thins out instead). A 16-bit image at 65535 is saturated
    at any count.

    Examples
    --------
    >>> import numpy as np
    >>> from conecal.imaging.shadows import clip_level
    >>> rng = np.random.default_rng(0)
    >>> img = rng.poisson(1e4, (64, 64)).astype(float)
    >>> clip_level(img) is None, clip_level(np.minimum(img, 1e4))[0]
    (True, 10000.0)
    """
    a = np.asarray(img)
    top = a.max()
    n_top = int(np.count_nonzero(a == top))
    if a.dtype == np.uint16 and top == 65535:
        return 65535.0, n_top / a.size
    if n_top < CLIP_MIN_PIXELS:
        return None
    below = a[a < top]
    n_next = int(np.count_nonzero(below == below.max())) if below.size else 0
    if n_top < CLIP_PILE_UP * max(n_next, 1):
        return None
    return float(top), n_top / a.size
