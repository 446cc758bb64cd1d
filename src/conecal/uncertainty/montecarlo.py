"""Monte Carlo studies of how marker noise propagates into the calibrated parameters."""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np

from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import Octahedron
from conecal.measurements import simulate_markers
from conecal.model.section7 import section7_geometry, section7_octahedron_pose
from conecal.calibration.analytic import calibrate
from conecal.model.parameters import PARAMETERS, parameter_vector

__all__ = ["NoiseStudy", "two_view_noise_study"]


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
