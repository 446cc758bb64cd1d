"""``conecal conventions-figure``, and the safe writing of every figure a command draws."""

from __future__ import annotations

from pathlib import Path

import matplotlib

from conecal.errors import ConecalError
from conecal.io.safe import OutputSet
from conecal.report.figures import conventions_figure

__all__ = ["register", "cmd_conventions_figure", "FIGURE_SUFFIXES", "check_figure_name", "figure_writer"]

#: The file types a figure may be written as.
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def check_figure_name(path, option: str = "-o") -> None:
    """Refuse a figure name whose suffix is not one of :data:`FIGURE_SUFFIXES`.

    Raises
    ------
    ConecalError
    """
    suffix = Path(path).suffix.lower()
    if suffix not in FIGURE_SUFFIXES:
        raise ConecalError(f"{option} {path}: a figure is written as {', '.join(FIGURE_SUFFIXES)}; "
                           f"{suffix or 'no suffix'} is not supported, name the file e.g. {Path(path).stem}.png")


def figure_writer(path, draw):
    """A writer for :class:`~conecal.io.safe.OutputSet`: ``draw(file)`` saves a figure to an open binary file.

    The figure's format follows ``path``'s suffix (the temporary file has none of its own).
    """
    check_figure_name(path)
    fmt = Path(path).suffix.lower().lstrip(".")

    def write(tmp):
        with matplotlib.rc_context({"savefig.format": fmt}), open(tmp, "wb") as f:
            draw(f)

    return write


def cmd_conventions_figure(args) -> int:
    """Run ``conecal conventions-figure``."""
    check_figure_name(args.output)
    with OutputSet() as outs:
        outs.add(args.output, figure_writer(args.output, lambda f: conventions_figure(f)))
    print(f"wrote {args.output}")
    return 0


def register(sub) -> None:
    """Add ``conventions-figure`` to the subparsers."""
    s = sub.add_parser("conventions-figure", help="draw the frames and angles of the conventions to a PNG")
    s.add_argument("-o", "--output", default="conventions.png")
    s.set_defaults(func=cmd_conventions_figure)
