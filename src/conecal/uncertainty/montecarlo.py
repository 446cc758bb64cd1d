"""Monte Carlo studies of how marker noise propagates into the calibrated parameters."""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np

from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron
from conecal.measurements import section7_geometry, section7_octahedron_pose, simulate_markers
from conecal.calibrate.analytic import calibrate

__all__ = ["PARAMETERS", "parameter_vector", "std_by_parameter", "std_vector", "NoiseStudy", "two_view_noise_study"]

#: Reported parameters, in the order of :func:`parameter_vector`.
PARAMETERS = ("beta_deg", "gamma_deg", "Fx_mm", "Fy_mm", "D_mm", "Pu_mm", "Pv_mm", "Rx_mm", "Ry_mm", "Rz_mm",
              "x0_mm", "y0_mm", "z0_mm")


#: Where each parameter's standard deviation sits in a geometry file's ``std`` block: (key, index).
_STD_KEYS = {"beta_deg": ("beta_deg", None), "gamma_deg": ("gamma_deg", None), "Fx_mm": ("source_mm", 0),
             "Fy_mm": ("source_mm", 1), "D_mm": ("sdd_mm", None), "Pu_mm": ("principal_point_mm", 0),
             "Pv_mm": ("principal_point_mm", 1), "Rx_mm": ("detector_ref_mm", 0), "Ry_mm": ("detector_ref_mm", 1),
             "Rz_mm": ("detector_ref_mm", 2), "x0_mm": ("phantom_center_mm", 0), "y0_mm": ("phantom_center_mm", 1),
             "z0_mm": ("phantom_center_mm", 2)}


def parameter_vector(g: ScannerGeometry, center_mm) -> np.ndarray:
    """The geometry's parameters (:meth:`ScannerGeometry.parameters`), then the phantom centre: see :data:`PARAMETERS`."""
    return np.concatenate([list(g.parameters().values()), np.asarray(center_mm, dtype=float)])


def std_by_parameter(std: dict) -> dict:
    """A ``std`` block (geometry file keys, as from refine or crlb) by parameter name of :data:`PARAMETERS`."""
    return {p: float(std[k] if i is None else std[k][i]) for p, (k, i) in _STD_KEYS.items()}


def std_vector(std: dict) -> np.ndarray:
    """:func:`std_by_parameter` as an array in the order of :data:`PARAMETERS`."""
    d = std_by_parameter(std)
    return np.array([d[p] for p in PARAMETERS])


@dataclass(frozen=True)
class NoiseStudy:
    noise_mm: np.ndarray  # (L,)
    errors: np.ndarray  # (L, trials, P): estimate - truth
    parameters: tuple = PARAMETERS

    @property
    def rms(self) -> np.ndarray:
        return np.sqrt((self.errors**2).mean(1))

    @property
    def bias(self) -> np.ndarray:
        return self.errors.mean(1)

    def table(self) -> str:
        """A text table: RMS error of every parameter at every noise level."""
        head = "noise_mm  " + " ".join(f"{p:>10s}" for p in self.parameters)
        lines = [head]
        for n, r in zip(self.noise_mm, self.rms):
            lines.append(f"{n:8.4f}  " + " ".join(f"{x:10.4f}" for x in r))
        ratio = self.rms / self.noise_mm[:, None]
        lines.append("RMS error / noise (per mm of marker noise; constant when errors grow linearly):")
        for n, r in zip(self.noise_mm, ratio):
            lines.append(f"{n:8.4f}  " + " ".join(f"{x:10.3f}" for x in r))
        return "\n".join(lines)


def two_view_noise_study(noise_mm=(0.005, 0.01, 0.02, 0.05), trials: int = 200, seed: int = 0,
                         geometry: ScannerGeometry | None = None, delta_mm: float = 40.0, center_mm=None,
                         R_phantom2scanner=None, angles_deg=(0.0, 180.0), progress: bool = False) -> NoiseStudy:
    """Errors of the two-view method on the section 7 setup (or another) over many noise draws."""
    g = geometry or section7_geometry()
    c0, A0 = section7_octahedron_pose()
    c = c0 if center_mm is None else np.asarray(center_mm, dtype=float)
    A = A0 if R_phantom2scanner is None else np.asarray(R_phantom2scanner, dtype=float)
    ph = Octahedron(delta_mm)
    pts = ph.points_mm(c, A)
    truth = parameter_vector(g, c)
    rng = np.random.default_rng(seed)
    levels = np.atleast_1d(np.asarray(noise_mm, dtype=float))
    err = np.empty((levels.size, trials, truth.size))
    it = [(i, t) for i in range(levels.size) for t in range(trials)]
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="Monte Carlo", unit="trial")
    for i, t in it:
        m = simulate_markers(g, ph, pts, angles_deg, noise_mm=levels[i], rng=rng)
        r = calibrate(m, "two-view")
        err[i, t] = parameter_vector(r.geometry, r.phantom_center_mm) - truth
    return NoiseStudy(noise_mm=levels, errors=err)
