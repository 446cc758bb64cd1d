"""The ``conecal`` console script: Ctrl-C and SIGTERM end with one line even while conecal loads.

Loading numpy, scipy and conecal's floors takes a moment; an interrupt in that moment would
otherwise print a traceback (``import conecal`` itself is light: its public names load lazily).
"""

import signal
import sys

_STOPPED: list = []


def _stop(signum, frame):  # pragma: no cover - signal handler
    _STOPPED.append(signum)
    raise KeyboardInterrupt


def main() -> int:
    """Load the command line and run it; 130 after Ctrl-C and 143 after SIGTERM during loading."""
    previous = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        from conecal.cli import main as cli_main  # noqa: PLC0415 - loading under the handlers is the point
    except BaseException:  # an interrupt inside an extension's import arrives as that import's error
        if not _STOPPED:
            raise
        sigterm = _STOPPED[0] == signal.SIGTERM
        print(f"conecal: {'terminated (SIGTERM)' if sigterm else 'interrupted (Ctrl-C)'} while starting; nothing was "
              "written", file=sys.stderr)
        return 143 if sigterm else 130
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    return cli_main()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
