"""The ``conecal`` command line: a thin layer over the library.

Run ``conecal --help`` or ``conecal COMMAND --help``. Every error caused by the input prints
one line ``conecal: error: ...`` and exits with status 2; Ctrl-C exits with 130 and SIGTERM
with 143, each with one line; nothing is written half (:mod:`conecal.io.safe`).

Each command group is a module with ``register(subparsers)`` and its ``cmd_*`` functions;
:data:`COMMAND_GROUPS` lists them.

Examples
--------
>>> from conecal.cli import main
>>> main(["conventions-figure", "-o", "figure.gif"])
2
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import sys
import warnings

from conecal import __version__
from conecal.cli import calibrate, demo, figures, geometry, phantoms, report, scans, simulate, uncertainty
from conecal.errors import ConecalError
from conecal.io.text import visible_controls

__all__ = ["main", "build_parser", "COMMAND_GROUPS", "OneLineParser", "UsageError"]

#: The command groups, in the order of ``conecal --help``. Adding a command group is adding one
#: module with ``register(subparsers)`` under ``conecal/cli/`` and its name to this tuple.
COMMAND_GROUPS = (demo, phantoms, simulate, scans, calibrate, geometry, uncertainty, figures, report)

EPILOG = """\
typical session:
  conecal demo                                   # the paper's section 7, simulated end to end
  conecal phantom helix --n 12 -o phantom.json   # your phantom (helix, column, ring, two-balls)
  conecal scan-from SCAN.xtekct --phantom phantom.json -o scan.json   # Nikon, Bruker .log, NXtomo, TIFFs
  conecal detect SCAN -o meas.json               # markers from a folder of TIFFs + scan.json
  conecal calibrate meas.json -o geometry.json   # analytic start, least-squares refinement, std
  conecal export geometry.json --to rtk --scan SCAN -o geometry.xml
  conecal adjust geometry.json --scan SCAN       # what to move on the scanner

without a scanner at hand:
  conecal simulate-scan -o scan --truth truth.json
  conecal simulate-markers -o meas.json --angles-deg 0:360:10 --noise-mm 0.01 --seed 1

conventions (docs/conventions.md): z is the rotation axis, the stage angle is an active
right-handed rotation of the object about +z; (u, v) in mm with origin at the detector
reference point, u along the rows and v along the columns, u right and v up seen from the source.
"""

#: Values that start with "-" followed by a digit or a point are values, not options
#: (``--detector-ref-mm -50,0,0``, ``--points -10,0,0``); no conecal option looks like a number.
_NEGATIVE_VALUE = re.compile(r"^-\.?\d")


class UsageError(ConecalError):
    """The command line itself is wrong (unknown option, missing or malformed value)."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (and a hint to ``--help``), raised as :class:`UsageError`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_VALUE

    def error(self, message):
        """Raise :class:`UsageError` with one line naming the problem and the help to read."""
        text = " ".join(str(message).split())
        raise UsageError(f"{text} (see '{self.prog} --help')")


def build_parser() -> argparse.ArgumentParser:
    """The ``conecal`` parser with the subcommands of every module in :data:`COMMAND_GROUPS`."""
    p = OneLineParser(
        prog="conecal",
        description="Determine the geometry of a cone-beam CT scanner from projections of a calibration phantom "
                    "(Tischenko, Saeid Nezhad and Hoeschen 2019).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"conecal {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    for group in COMMAND_GROUPS:
        group.register(sub)
    return p


class Terminated(BaseException):
    """SIGTERM, turned into an exception so that outputs in progress are removed."""


def _on_sigterm(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def _signals():
    """SIGTERM raises :class:`Terminated` and SIGINT KeyboardInterrupt while the command runs (main thread only)."""
    try:
        old_term = signal.signal(signal.SIGTERM, _on_sigterm)
        old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    except ValueError:  # not the main thread: leave the handlers alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


def _error_line(exc: BaseException) -> str:
    """The error as one line: whitespace runs (newlines too) become one space, control characters ``\\xNN``."""
    if isinstance(exc, OSError):
        name = getattr(exc, "filename", "") or ""
        text = f"{exc.strerror or exc}: {name}".rstrip(": ")
    else:
        text = str(exc)
    return visible_controls(" ".join(text.split()))


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's last flush does not fail again on the closed pipe."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def _run(argv) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.command_line = ["conecal", *argv]  # as the user typed it (the reports' provenance)
    if not getattr(args, "func", None):
        build_parser().print_help()
        return 0
    return int(args.func(args) or 0)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after ``conecal`` (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 2 for bad input (one line on stderr), 130 after Ctrl-C, 143 after SIGTERM,
        1 when the reader of the output went away (``conecal ... | head``): quietly, as the Python
        docs advise for SIGPIPE.
    """
    try:
        with _signals(), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            code = _run(argv)  # warnings are shown after a success only: never before an error line
            sys.stdout.flush()  # a closed pipe shows here, not at the interpreter's exit
        for w in caught:
            if not issubclass(w.category, DeprecationWarning):
                print(f"warning: {w.message}", file=sys.stderr)
        return code
    except BrokenPipeError:
        _quiet_stdout()
        return 1
    except (ConecalError, OSError) as exc:
        print(f"conecal: error: {_error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("conecal: interrupted (Ctrl-C); nothing was written half", file=sys.stderr)
        return 130
    except Terminated:
        print("conecal: terminated (SIGTERM); nothing was written half", file=sys.stderr)
        return 143


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
