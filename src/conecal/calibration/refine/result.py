"""The result of the refinement: the geometry, the phantom pose, and their uncertainty."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import t as student_t

from conecal.calibration.quality import result_dict, spread_summary
from conecal.model.geometry import ScannerGeometry
from conecal.model.parameters import file_values, reported_name

__all__ = ["RefinementResult"]


@dataclass(frozen=True)
class RefinementResult:
    """The refined geometry with its uncertainty.

    Attributes
    ----------
    geometry : ScannerGeometry
    phantom_center_mm, R_phantom2scanner, shift_direction, point_mm
        The fitted phantom pose (at stage angle 0, no shift).
    sigma_mm : float
        Marker noise (standard deviation per coordinate) estimated from the residuals.
    std : dict
        One standard deviation for each key of :data:`OUTPUT_KEYS` (same shapes and units).
    covariance : ndarray
        Covariance of the reported values in the order of :attr:`covariance_order`.
    outliers : list of dict
        Markers left out as outliers: view index, angle, label, residual (mm).
    phantom_points_mm : dict or None
        Bundle adjustment: the fitted point coordinates in the phantom frame (for a phantom of
        unknown coordinates: the object frame at stage angle 0).
    phantom_points_std_mm : dict or None
        Their standard deviations (label -> [t, s, h]); for a known phantom they depend on the
        gauge (translation, rotation and scale held relative to the drawing).
    correlation : dict
        ``order`` (free fit parameters, in the file's units: ``beta_deg``, ``Pv_mm``, ...) and
        ``matrix``, their correlation.
    fixed : tuple of str
        Fit parameters held (fit names: ``beta_rad``, ``rot_z``, ...), by the caller or the method.
    held : list of dict
        The held scanner and pose parameters as reported (see
        :func:`conecal.calibration.refine.held.held_parameter_report`): value, who holds them and
        why, what the data say when freed. Their ``std`` entries are None: held, not measured.
    misfit_views : list of dict
        Views every marker of which the fit left out, with the stage angle their markers fit
        (:func:`conecal.calibration.refine.views.misfit_views`): swapped images or angles.
    degenerate_parameters : list of dict
        Sets of nearly inseparable parameters (|corr| > 0.999 or a multiple correlation above
        0.999): ``parameters`` (scanner), ``others`` (phantom), ``max_abs_correlation``, ``std``,
        ``vif``. Empty when the data separate every parameter.
    """

    geometry: ScannerGeometry
    method: str
    phantom_center_mm: np.ndarray
    R_phantom2scanner: np.ndarray | None
    shift_direction: np.ndarray | None
    point_mm: np.ndarray | None
    residuals: list
    rms_mm: float
    sigma_mm: float
    std: dict
    covariance: np.ndarray
    covariance_order: list
    parameter_std: dict
    outliers: list
    converged: bool
    message: str
    dof: int
    fixed: tuple = ()
    phantom_points_mm: dict | None = None
    phantom_deviation_mm: dict | None = None
    warnings: list = field(default_factory=list)
    start: dict = field(default_factory=dict)
    phantom_points_std_mm: dict | None = None
    correlation: dict | None = None
    degenerate_parameters: list = field(default_factory=list)
    held: list = field(default_factory=list)
    misfit_views: list = field(default_factory=list)

    @property
    def t95(self) -> float:
        """Two-sided 95 % quantile of Student's t with the fit's degrees of freedom."""
        return float(student_t.ppf(0.975, max(self.dof, 1)))

    def interval95(self, key: str):
        """(low, high) of the 95 % confidence interval of a reported key."""
        v = np.asarray(file_values(self.geometry, self.phantom_center_mm, self.shift_direction)[key], dtype=float)
        h = self.t95 * np.asarray([np.nan if s is None else s for s in np.atleast_1d(self.std[key])], dtype=float)
        h = h.reshape(np.shape(v))
        return v - h, v + h

    def to_dict(self) -> dict:
        d = result_dict(self.geometry, self.method, self.phantom_center_mm, self.R_phantom2scanner,
                        self.shift_direction, self.residuals)
        if self.point_mm is not None:
            d["point_mm"] = [float(x) for x in self.point_mm]
        d["std"] = {k: v for k, v in self.std.items()}
        d["ci95_halfwidth"] = {k: _scaled(v, self.t95) for k, v in self.std.items()}
        d["covariance"] = self.covariance.tolist()
        d["covariance_order"] = list(self.covariance_order)
        d["noise_sigma_mm"] = self.sigma_mm
        d["degrees_of_freedom"] = self.dof
        d["outliers"] = self.outliers
        d["fixed_parameters"] = [reported_name(f) for f in self.fixed]
        d["held_parameters"] = [dict(h) for h in self.held]
        d["misfit_views"] = [dict(v) for v in self.misfit_views]
        d["converged"] = self.converged
        if self.phantom_points_mm is not None:
            d["phantom_points_mm"] = {k: [float(x) for x in v] for k, v in self.phantom_points_mm.items()}
            if self.phantom_points_std_mm is not None:
                d["phantom_points_std_mm"] = {k: [None if x is None else float(x) for x in v]
                                              for k, v in self.phantom_points_std_mm.items()}
            if self.phantom_deviation_mm is not None:
                d["phantom_deviation_mm"] = self.phantom_deviation_mm
        if self.correlation is not None:
            d["correlation"] = {"order": list(self.correlation["order"]),
                                "matrix": np.asarray(self.correlation["matrix"], dtype=float).tolist()}
        d["degenerate_parameters"] = [dict(g) for g in self.degenerate_parameters]
        if self.warnings:
            d["warnings"] = list(self.warnings)
        if self.start:
            d["start"] = {k: v for k, v in self.start.items() if k != "spread"}
            d["spread"] = spread_summary(self.start.get("spread", {}))
        return d


def _scaled(v, factor: float):
    """A std entry (number, list, None for held) times ``factor``, None kept."""
    if isinstance(v, (list, tuple)):
        return [None if x is None else float(x) * factor for x in v]
    return None if v is None else float(v) * factor
