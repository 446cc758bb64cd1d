"""conecal: geometry calibration of cone-beam CT scanners.

The analytic method of Tischenko, Saeid Nezhad and Hoeschen (2019), with the conventions of
``docs/conventions.md``. The layout follows the data's way (``docs/architecture.md``):
model -> measurements -> io -> imaging -> calibration -> uncertainty -> toolkits -> report -> cli.

The names below are loaded when first used (``import conecal`` itself is light, so the command
line starts fast and answers Ctrl-C at once).

Examples
--------
>>> import conecal
>>> g = conecal.section7_geometry()
>>> round(g.D_mm, 3)
150.425
"""

from importlib import import_module

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_PUBLIC = {
    "ConecalError": "conecal.errors",
    "ScannerGeometry": "conecal.model.geometry", "ViewPose": "conecal.model.geometry",
    "Octahedron": "conecal.model.phantoms", "PointPhantom": "conecal.model.phantoms", "PointSet": "conecal.model.phantoms",
    "UnknownPointSet": "conecal.model.phantoms",
    "section7_geometry": "conecal.model.section7",
    "Measurements": "conecal.measurements", "View": "conecal.measurements", "simulate_markers": "conecal.measurements",
    "load_measurements": "conecal.io.formats", "save_measurements": "conecal.io.formats",
    "load_geometry": "conecal.io.formats", "save_geometry": "conecal.io.formats",
    "calibrate": "conecal.calibration.analytic", "CalibrationResult": "conecal.calibration.analytic",
    "refine": "conecal.calibration.refine.fit", "RefinementResult": "conecal.calibration.refine.result",
    "calibrate_best": "conecal.calibration.pipeline", "detect_scan": "conecal.calibration.from_images",
    "calibrate_scan": "conecal.calibration.scan_calibration", "ScanCalibration": "conecal.calibration.scan_calibration",
    "crlb": "conecal.uncertainty.crlb",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name):
    if name in _PUBLIC:
        value = getattr(import_module(_PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'conecal' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
