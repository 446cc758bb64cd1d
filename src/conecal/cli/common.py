"""Helpers shared by the command modules: value parsers for ``type=``, option groups, the detector.

Every parser here raises :class:`argparse.ArgumentTypeError` (turned into one line by
:class:`conecal.cli.OneLineParser`) or :class:`~conecal.errors.ConecalError`; none of them
lets a malformed value through with a silent rounding or default.

Examples
--------
>>> from conecal.cli.common import parse_angles, float_list
>>> parse_angles("0:360:90").tolist()
[0.0, 90.0, 180.0, 270.0]
>>> float_list(3, "--detector-ref-mm")("-50,0,0")
[-50.0, 0.0, 0.0]
"""

from __future__ import annotations

import argparse
from contextlib import contextmanager, nullcontext
import math
import re
import sys

import numpy as np

from conecal.errors import ConecalError
from conecal.io.formats import load_geometry
from conecal.io.safe import check_outputs
from conecal.io.text import MAX_VIEWS, parse_angles, read_number
from conecal.io.scan import load_scan_header
from conecal.model.detector import DetectorGrid
from conecal.model.geometry import ScannerGeometry
from conecal.model.phantoms import rotation_h_then_t

__all__ = ["MAX_VIEWS", "parse_floats", "parse_angles", "float_list", "angles", "int_range", "positive_float",
           "finite_float", "nonnegative_float", "seed", "shape", "add_geometry_options", "add_placement_options",
           "add_detector_options", "geometry_from_args", "detector_from_args", "orientation_matrix",
           "refuse_overwrite", "warn", "add_executor_options", "executor_of", "dask_executor"]



def parse_floats(text: str, n: int | None = None, what: str = "value") -> list[float]:
    """Comma- (or semicolon-) separated finite numbers; every entry must hold a number.

    Parameters
    ----------
    text : str
    n : int, optional
        The number of values required.
    what : str
        The option's name, for the message.

    Returns
    -------
    list of float

    Raises
    ------
    ConecalError
        For text that is not numbers (:func:`read_number`), an empty entry (``0,,90``), the
        wrong count, or NaN / infinite values.
    """
    entries = str(text).replace(";", ",").split(",")
    if any(not e.strip() for e in entries) and str(text).strip():
        raise ConecalError(f"{what} {text!r} has an empty entry; give one number between each pair of commas")
    vals = [read_number(e, what) for e in entries if e.strip()]
    if n is not None and len(vals) != n:
        raise ConecalError(f"{what} needs {n} comma-separated numbers, got {text!r}")
    return vals


def _typed(fn, name: str):
    """Wrap ``fn`` for argparse's ``type=``: a ConecalError becomes an ArgumentTypeError."""

    def parse(text):
        try:
            return fn(text)
        except ConecalError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = name
    return parse


def float_list(n: int | None, what: str):
    """A ``type=`` parser of ``n`` comma-separated finite numbers (negative values welcome)."""
    return _typed(lambda t: parse_floats(t, n, what), "numbers")


def angles(what: str = "--angles-deg"):
    """A ``type=`` parser of stage angles (see :func:`parse_angles`)."""
    return _typed(lambda t: parse_angles(t, what), "angles")


def finite_float(what: str, lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False):
    """A ``type=`` parser of one finite number in [lo, hi] (or (lo, hi] with ``lo_open``)."""

    def check(text):
        x = read_number(text, what)
        if lo_open and lo == 0 and x <= 0:
            raise ConecalError(f"{what} must be positive, got {text!r}")
        if (x <= lo if lo_open else x < lo) or x > hi:
            lo_s = "(" if lo_open else "["
            raise ConecalError(f"{what} = {x:g} is out of range {lo_s}{lo:g}, {hi:g}]")
        return x

    return _typed(check, "number")


def positive_float(what: str, hi: float = math.inf):
    """A ``type=`` parser of one finite number > 0 (and <= ``hi``)."""
    return finite_float(what, 0.0, hi, lo_open=True)


def nonnegative_float(what: str, hi: float = math.inf):
    """A ``type=`` parser of one finite number >= 0 (and <= ``hi``)."""
    return finite_float(what, 0.0, hi)


def _integer(text: str, what: str) -> int:
    s = str(text).strip()
    if not re.fullmatch(r"[+-]?\d+", s):
        raise ConecalError(f"{what} needs a whole number (digits only, no '_' separators), got {text!r}")
    return int(s)


def int_range(what: str, lo: int, hi: int):
    """A ``type=`` parser of one whole number in [lo, hi]."""

    def check(text):
        k = _integer(text, what)
        if not lo <= k <= hi:
            raise ConecalError(f"{what} = {k} is out of range [{lo}, {hi}]")
        return k

    return _typed(check, "integer")


#: ``--seed``: numpy's generators take seeds >= 0.
seed = int_range("--seed", 0, 2**63 - 1)


def _shape(text: str) -> tuple[int, int]:
    vals = parse_floats(text, 2, "--shape")
    if any(v != int(v) for v in vals):
        raise ConecalError(f"--shape needs whole numbers of pixels ROWS,COLS, got {text!r}")
    return tuple(int(v) for v in vals)


#: ``--shape ROWS,COLS``: whole numbers (the detector grid checks their range).
shape = _typed(_shape, "shape")


def add_geometry_options(p: argparse.ArgumentParser) -> None:
    """``--geometry`` or the section 7 parameters."""
    g = p.add_argument_group("scanner geometry (default: the paper's section 7 setup)")
    g.add_argument("--geometry", metavar="FILE", help="a conecal/geometry@1 file; overrides the options below")
    g.add_argument("--beta-deg", type=finite_float("--beta-deg"), default=-5.0, help="detector tilt about y (default -5)")
    g.add_argument("--gamma-deg", type=finite_float("--gamma-deg"), default=4.0,
                   help="detector rotation about its normal (default 4)")
    g.add_argument("--source-mm", type=float_list(2, "--source-mm"), default="101,1", metavar="FX,FY",
                   help="source (Fx, Fy), Fz = 0 (default 101,1)")
    g.add_argument("--detector-ref-mm", type=float_list(3, "--detector-ref-mm"), default="-50,0,0", metavar="RX,RY,RZ",
                   help="detector reference point in Oxyz (default -50,0,0)")


def add_placement_options(p, group=None) -> None:
    """The octahedron's size, centre and orientation."""
    g = group or p
    g.add_argument("--delta-mm", type=finite_float("--delta-mm"), default=40.0,
                   help="octahedron: half the distance between opposite vertices")
    g.add_argument("--center-mm", type=float_list(3, "--center-mm"), default="1,-2,3", metavar="X,Y,Z",
                   help="octahedron centre at stage angle 0")
    g.add_argument("--orientation-deg", type=float_list(2, "--orientation-deg"), default="30,20", metavar="A1,A2",
                   help="octahedron orientation: rotation about h by A1, then about t by A2 (section 7)")


def orientation_matrix(args) -> np.ndarray:
    """The phantom orientation A of ``--orientation-deg``."""
    a1, a2 = args.orientation_deg
    return rotation_h_then_t(math.radians(a1), math.radians(a2))


def add_detector_options(s) -> None:
    """The detector from ``--scan`` or ``--shape``, ``--pixel-pitch-mm``, ``--reference-px``."""
    d = s.add_argument_group("detector (from a scan manifest or options)")
    d.add_argument("--scan", help="a conecal/scan@1 manifest: detector and stage angles")
    d.add_argument("--shape", type=shape, help="detector shape ROWS,COLS")
    d.add_argument("--pixel-pitch-mm", type=float_list(None, "--pixel-pitch-mm"), default="0.1",
                   help="pixel pitch, or PITCH_ROW,PITCH_COL (default 0.1)")
    d.add_argument("--reference-px", type=float_list(2, "--reference-px"),
                   help="pixel position ROW,COL of the detector reference point (default: centre)")


def geometry_from_args(args) -> ScannerGeometry:
    """The geometry of ``--geometry`` or of the parameter options."""
    if args.geometry:
        return load_geometry(args.geometry)[0]
    return ScannerGeometry.from_deg(beta_deg=args.beta_deg, gamma_deg=args.gamma_deg, source_mm=args.source_mm,
                                    detector_ref_mm=args.detector_ref_mm)


def detector_from_args(args, required: bool = True) -> DetectorGrid | None:
    """The detector of ``--scan`` or of ``--shape`` (None when neither is given and not ``required``)."""
    if getattr(args, "scan", None):
        return load_scan_header(args.scan)["detector"]
    if args.shape:
        pitch = tuple(args.pixel_pitch_mm)
        if args.reference_px:
            return DetectorGrid(shape=args.shape, pixel_pitch_mm=pitch, reference_px=tuple(args.reference_px))
        return DetectorGrid.centred(args.shape, pitch)
    if required:
        raise ConecalError("give the detector with --scan SCAN.json, or --shape ROWS,COLS --pixel-pitch-mm P "
                           "[--reference-px R,C] (default: the reference point at the centre)")
    return None


def add_executor_options(s) -> None:
    """``--workers N`` and ``--scheduler ADDRESS``: who reads and fits a scan's images."""
    s.add_argument("--workers", type=int_range("--workers", 1, 4096), metavar="N",
                   help="processes for the per-image work (default: every core this process may use)")
    s.add_argument("--scheduler", metavar="ADDRESS", help="run the per-image work on a Dask cluster's workers "
                   "(e.g. tcp://host:8786; pip install 'conecal[dask]'); they read the images from their paths, so "
                   "they must see the scan's folder")


def executor_of(args):
    """A context giving the executor of ``--scheduler`` (closed afterwards), or None for conecal's own pool."""
    if getattr(args, "scheduler", None):
        if getattr(args, "workers", None):
            raise ConecalError("--workers and --scheduler exclude each other: the cluster has its own workers")
        return dask_executor(args.scheduler)
    return nullcontext(None)


@contextmanager
def dask_executor(address: str, timeout_s: float = 20.0):
    """The executor of a Dask cluster's scheduler at ``address`` (``tcp://host:8786``), closed afterwards.

    Needs the ``distributed`` package (``pip install 'conecal[dask]'``). The cluster's workers
    run conecal's per-image functions: they need conecal installed and must see the scan's files.

    Raises
    ------
    ConecalError
        Without ``distributed``, or when the scheduler cannot be reached.
    """
    try:
        from distributed import Client  # optional dependency (conecal[dask]), imported lazily
    except ImportError:
        raise ConecalError("--scheduler needs the 'distributed' package: pip install 'conecal[dask]'") from None
    try:
        client = Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConecalError(f"--scheduler {address}: cannot reach the Dask scheduler ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else 'no answer'}); check the address and that "
                           "the scheduler runs") from None
    try:
        yield client.get_executor()
    finally:
        client.close()


def refuse_overwrite(outputs, inputs) -> None:
    """Refuse outputs that would overwrite an input or each other (:func:`conecal.io.safe.check_outputs`)."""
    check_outputs(outputs, inputs)


def warn(text: str) -> None:
    """A warning line on stderr."""
    print(f"warning: {text}", file=sys.stderr)
