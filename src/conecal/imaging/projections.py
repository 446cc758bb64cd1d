"""A scan's images as line integrals, flat and dark applied and checked, in one array.

Examples
--------
A flat field that is zero cannot be the scan's open-beam image:

>>> import pathlib, tempfile, types
>>> import numpy as np, tifffile
>>> from conecal.imaging.projections import check_fields
>>> from conecal.model.detector import DetectorGrid
>>> proj = pathlib.Path(tempfile.mkdtemp()) / "proj.tif"
>>> tifffile.imwrite(proj, np.random.default_rng(0).uniform(400, 600, (4, 4)).astype(np.float32))
>>> scan = types.SimpleNamespace(detector=DetectorGrid.centred((4, 4), 1.0), flat="flat.tif", dark=None)
>>> check_fields(scan, [types.SimpleNamespace(file=proj)], np.zeros((4, 4)), None)
Traceback (most recent call last):
...
conecal.errors.InconsistentDataError: flat.tif: the flat field is zero or negative at 100 % of the pixels: a flat is an open-beam image, brighter than the dark; give the scan's open-beam image or none
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from conecal.errors import ConecalError, InconsistentDataError
from conecal.imaging.fields import image_source, open_beam
from conecal.imaging.localise import attenuation
from conecal.io.images import read_image

__all__ = ["check_fields", "scan_line_integrals"]


def check_fields(scan, images, flat, dark) -> None:
    """Refuses a flat or dark field that cannot be this scan's, naming the file and what is wrong.

    The flat minus the dark must be positive (an open-beam image is brighter than the dark), as
    bright as the projections' open beam (a flat far darker is another exposure, a unit, or not a
    flat: every attenuation would be negative), and the dark darker than the projections.

    Parameters
    ----------
    scan : Scan
    images : sequence of ScanImage
        The projections; the middle one is read to compare with.
    flat, dark : ndarray or None
        The scan's fields as read.

    Raises
    ------
    InconsistentDataError
    """
    if flat is None and dark is None:
        return
    im = images[len(images) // 2]
    proj = read_image(im.file, scan.detector.shape)
    d = dark if dark is not None else 0.0
    if dark is not None and float(np.median(proj)) <= float(np.median(dark)):
        raise InconsistentDataError(
            f"{scan.dark}: the dark field (median {float(np.median(dark)):g}) is as bright as the projections (median "
            f"{float(np.median(proj)):g} in {im.file.name}): not a dark image; give the detector's dark image or none")
    if flat is None:
        return
    f = flat - d
    bad = float(np.mean(f <= 0))
    minus = " minus the dark" if dark is not None else ""
    if bad > 0.01:
        raise InconsistentDataError(
            f"{scan.flat}: the flat field{minus} is zero or negative at {100 * bad:.3g} % of the pixels: a flat is an "
            "open-beam image, brighter than the dark; give the scan's open-beam image or none")
    open_beam = float(np.percentile(proj - d, 99.5))
    level = float(np.median(f))
    if open_beam > 2.0 * level:
        raise InconsistentDataError(
            f"{scan.flat}: the flat field{minus} (median {level:.4g}) is {open_beam / level:.3g} times darker than the "
            f"projections' open beam ({open_beam:.4g} in {im.file.name}): not this scan's open-beam image (another "
            "exposure, or another unit?); give the right flat or none")



def scan_line_integrals(scan, *, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Every image of a scan as line integrals ``-log(I / I0)``, and the stage angles (deg).

    With a flat field, ``(image - dark) / (flat - dark)`` (the fields read once,
    :func:`~conecal.imaging.fields.open_beam`; :func:`~conecal.imaging.localise.attenuation`);
    without one the open-beam level is the 99.5th percentile of all images (a scan with no open
    beam anywhere, e.g. a half-fan scan of a wide object, needs a flat). The fields are checked
    first (:func:`check_fields`).

    Returns
    -------
    (images float32 of shape (n_views, n_rows, n_cols), angles_deg)
    """
    det = scan.detector
    flat = read_image(scan.flat, det.shape, allow_constant=True) if scan.flat is not None else None
    dark = read_image(scan.dark, det.shape, allow_constant=True) if scan.dark is not None else None
    check_fields(scan, scan.images, flat, dark)
    beam = open_beam(image_source(scan))  # the dark and the flat's gain, computed once for every image
    out = np.empty((len(scan.images),) + tuple(det.shape), np.float32)
    for k, im in enumerate(tqdm(scan.images, desc="read", unit="image", disable=not progress)):
        out[k] = beam.normalised(read_image(im.file, det.shape))
    I0 = beam.I0
    if I0 is None:
        I0 = float(np.percentile(out[:, ::4, ::4], 99.5))
        if not I0 > 0:
            raise ConecalError("the images are dark everywhere: give a flat field (open-beam image) in the manifest")
    for k in range(out.shape[0]):  # in place, image by image
        out[k] = attenuation(out[k], I0=I0)[0]
    return out, np.array([im.angle_deg for im in scan.images], float)
