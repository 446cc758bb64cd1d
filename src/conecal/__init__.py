"""conecal: geometry calibration of cone-beam CT scanners.

The analytic method of Tischenko, Saeid Nezhad and Hoeschen (2019), with the conventions of
``docs/conventions.md``. The layout follows the data's way (``docs/architecture.md``):
model -> measurements -> io -> imaging -> calibrate -> uncertainty -> toolkits -> report -> cli.
"""

__version__ = "0.1.0"

from conecal.errors import ConecalError  # noqa: E402
from conecal.model.geometry import ScannerGeometry, ViewPose  # noqa: E402
from conecal.model.phantoms import Octahedron, PointPhantom, PointSet  # noqa: E402
from conecal.model.section7 import section7_geometry  # noqa: E402
from conecal.measurements import Measurements, View, simulate_markers  # noqa: E402
from conecal.io.formats import load_measurements, save_measurements, load_geometry, save_geometry  # noqa: E402
from conecal.calibrate.analytic import calibrate, CalibrationResult  # noqa: E402
from conecal.calibrate.refine.fit import refine  # noqa: E402
from conecal.calibrate.refine.result import RefinementResult  # noqa: E402
from conecal.calibrate.pipeline import calibrate_best  # noqa: E402
from conecal.uncertainty.crlb import crlb  # noqa: E402

__all__ = [
    "__version__", "ConecalError", "ScannerGeometry", "ViewPose", "Octahedron", "PointPhantom", "PointSet",
    "Measurements", "View", "load_measurements", "save_measurements", "load_geometry", "save_geometry",
    "simulate_markers", "section7_geometry", "calibrate", "calibrate_best", "CalibrationResult", "refine", "crlb",
    "RefinementResult",
]
