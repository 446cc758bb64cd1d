"""conecal: geometry calibration of cone-beam CT scanners.

The analytic method of Tischenko, Saeid Nezhad and Hoeschen (2019), with the conventions of
``docs/conventions.md``. The layout follows the data's way:
geometry -> phantoms -> simulate/images -> detect/scan -> solve -> refine -> export/reconstruct -> report/cli.
"""

__version__ = "0.1.0"

from conecal.errors import ConecalError  # noqa: E402
from conecal.model.geometry import ScannerGeometry, ViewPose  # noqa: E402
from conecal.model.phantoms import Octahedron, PointPhantom, PointSet  # noqa: E402
from conecal.io.formats import Measurements, View, load_measurements, save_measurements, load_geometry, save_geometry  # noqa: E402
from conecal.measurements import simulate_markers, section7_geometry  # noqa: E402
from conecal.calibrate.analytic import calibrate, calibrate_best, CalibrationResult  # noqa: E402
from conecal.calibrate.refine.fit import refine, crlb, RefinementResult  # noqa: E402

__all__ = [
    "__version__", "ConecalError", "ScannerGeometry", "ViewPose", "Octahedron", "PointPhantom", "PointSet",
    "Measurements", "View", "load_measurements", "save_measurements", "load_geometry", "save_geometry",
    "simulate_markers", "section7_geometry", "calibrate", "calibrate_best", "CalibrationResult", "refine", "crlb",
    "RefinementResult",
]
