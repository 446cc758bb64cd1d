r"""Find, localise and label markers in X-ray images with subpixel accuracy.

Localisers (each returns the position in pixels, an uncertainty and quality flags):

* balls: :func:`ball_centroid` (attenuation-weighted centroid; biased by perspective up to
  0.1 px far from the principal point) and :func:`fit_marker` (the exact cone-beam shadow model
  of :mod:`conecal.imaging.render`, fitted to the grey values; it needs D and P, which a first
  calibration pass from centroids supplies);
* cones: :func:`cone_line_fit`, the paper's method (edge points on both sides of the shadow,
  straight lines by eqs. (58)-(59), their intersection); biased 0.3-0.75 px along the axis on
  blurred images because the pixel box and the blur round the narrow tip; and
  :func:`fit_marker`, the default, which fits the cone shadow convolved with pixel and blur to
  the whole shadow.

Model fits solve for the Pearson residuals (I - model) / sqrt(model), Poisson maximum likelihood
to first order; their covariance is the inverse Fisher information at the fit, scaled by the
reduced chi-square. The model holds a local background (a polynomial in attenuation, quadratic by
default) so that a plastic holder's gradient does not pull the centre; it is evaluated with
sub-pixel rays only near the shadows' edges and with all its derivatives in one compiled pass
(numba; a numpy fallback). :func:`fit_markers` fits a batch of one image; :func:`fit_window` and
:func:`fit_crop` give the pixels a fit reads. :func:`marker_crlb` gives the Cramer-Rao bound of the
same image model.

The rooms, one job each: :mod:`.result` (the :class:`Localisation`), :mod:`.attenuation`,
:mod:`.blobs` (finding shadows), :mod:`.baseline` (centroid, line fit), :mod:`.window` (the
pixels a fit reads), :mod:`.background`, :mod:`.ball` and :mod:`.cone` (each kind's chords and
compiled window model), :mod:`.kernels` (compiled kernels both kinds share), :mod:`.rays`
(adaptive sub-pixel rays), :mod:`.engine` (numba or numpy), :mod:`.model` (the image model and
its Jacobian), :mod:`.solver` (Levenberg-Marquardt), :mod:`.fit` (the model fit), :mod:`.bounds`
(the Cramer-Rao bound).
"""

from conecal.imaging.localise.attenuation import attenuation
from conecal.imaging.localise.baseline import ball_centroid, cone_line_fit
from conecal.imaging.localise.blobs import find_blobs
from conecal.imaging.localise.bounds import marker_crlb
from conecal.imaging.localise.fit import fit_marker, fit_markers
from conecal.imaging.localise.result import Localisation
from conecal.imaging.localise.window import fit_crop, fit_window

__all__ = ["Localisation", "attenuation", "find_blobs", "ball_centroid", "cone_line_fit", "fit_marker",
           "fit_markers", "fit_window", "fit_crop", "marker_crlb"]
