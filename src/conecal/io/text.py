"""Text as people type it and see it: strict decimal numbers, stage angles, control characters made visible.

Examples
--------
>>> from conecal.io.text import parse_angles, read_number, visible_controls
>>> read_number(" -1.5e2 ")
-150.0
>>> parse_angles("0:360:90").tolist(), parse_angles("0, 90; 180").tolist()
([0.0, 90.0, 180.0, 270.0], [0.0, 90.0, 180.0])
>>> visible_controls("a\\x1b[31mb")
'a\\\\x1b[31mb'
"""

from __future__ import annotations

import math
import re

import numpy as np

from conecal.errors import ConecalError

__all__ = ["MAX_ANGLE_DEG", "MAX_VIEWS", "read_number", "parse_angles", "visible_controls"]

#: The largest stage angle magnitude conecal reads (deg): 100 turns, in files and on the command line.
MAX_ANGLE_DEG = 36_000.0
#: The most views conecal reads (a full turn at 0.0036 deg steps), in files and on the command line.
MAX_VIEWS = 100_000

#: A decimal number as people write it: no digit separators ("1_80" is not 180), no hexadecimal.
#: ``nan`` and ``inf`` are read so that the message can say "finite".
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf|infinity)", re.IGNORECASE)

#: C0 and C1 control characters but tab, line feed and carriage return (HTML and terminals take none).
_CONTROL = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f]")


def read_number(text: str, what: str = "value") -> float:
    """One finite decimal number, strictly: ``float()`` also takes ``1_80`` (as 180), which is refused.

    Raises
    ------
    ConecalError
        For text that is not a decimal number, or NaN / infinite values.
    """
    s = str(text).strip()
    if not _NUMBER.fullmatch(s):
        raise ConecalError(f"{what}: cannot read {s!r} as a number; write digits with a decimal point, e.g. 180 or "
                           "-0.5 (no '_' separators)")
    x = float(s)
    if not math.isfinite(x):
        raise ConecalError(f"{what} must be a finite number, got {text!r}")
    return x


def parse_angles(spec, what: str = "angles_deg", *, error: type[ConecalError] = ConecalError) -> np.ndarray:
    """Stage angles in degrees: a sequence of numbers, or text ``"a,b,c"`` (commas, semicolons or blanks) or
    ``"start:stop:step"`` (stop excluded).

    At most :data:`MAX_VIEWS` angles, each within +/- :data:`MAX_ANGLE_DEG` (100 turns); a range's count
    is checked before any array is made.

    Parameters
    ----------
    spec : str or sequence of float
    what : str
        The option or key the angles came from, named in every message.
    error : type
        The ConecalError subclass raised (a reader raises its format error).

    Returns
    -------
    ndarray of float

    Raises
    ------
    ConecalError (``error``)
        For an entry that is not a finite decimal number (``1_80``, ``0x10``), an empty entry
        (``0,,90``), angles out of range, no views, or more than :data:`MAX_VIEWS` of them.
    """
    if isinstance(spec, str):
        text = spec.strip()
        if ":" in text:
            return _angle_range(text, what, error)
        if not text:
            raise error(f"no {what} given; give stage angles in degrees, e.g. 0,90,180 or 0:360:1")
        spec = re.split(r"\s*[,;]\s*|\s+", text)
    try:
        entries = list(spec)
    except TypeError:
        raise error(f"{what}: give a list of numbers or a string, got {type(spec).__name__}") from None
    if not entries:
        raise error(f"no {what} given; give stage angles in degrees")
    if len(entries) > MAX_VIEWS:
        raise error(f"{what}: {len(entries)} angles given; at most {MAX_VIEWS} are allowed")
    return np.array([_angle(x, f"{what}[{i}]", error) for i, x in enumerate(entries)], dtype=float)


def _angle(x, key: str, error) -> float:
    """One stage angle (deg): a finite decimal number within +/- MAX_ANGLE_DEG."""
    if isinstance(x, str) and not x.strip():
        raise error(f"{key} is an empty entry; give one number between each pair of commas")
    try:
        a = read_number(x, key) if isinstance(x, str) else float(x)
    except (ConecalError, TypeError, ValueError, OverflowError):
        a = math.nan
    if isinstance(x, bool) or not math.isfinite(a):
        raise error(f"{key} = {x!r} is not a finite number; give the angles as numbers in degrees, separated by "
                    "commas")
    if not abs(a) <= MAX_ANGLE_DEG:
        raise error(f"{key}: the angle {a:g} deg is beyond the limit: stage angles lie within {MAX_ANGLE_DEG:g} "
                    "deg (100 turns) of 0; give them in degrees")
    return a


def _angle_range(text: str, what: str, error) -> np.ndarray:
    """The angles of ``start:stop:step`` (stop excluded)."""
    parts = text.split(":")
    if len(parts) != 3:
        raise error(f"cannot read {what} {text!r}: use start:stop:step, e.g. 0:360:10")
    a, b, step = (_angle(x, f"{what} {text!r}", error) for x in parts)
    if step == 0 or (b - a) / step <= 0:
        raise error(f"{what} {text!r} give no views: the step must go from start towards stop")
    views = (b - a) / step
    if not views <= MAX_VIEWS:
        raise error(f"{what} {text!r} give {views:.3g} views; at most {MAX_VIEWS} are allowed: use a larger step")
    count = math.ceil(views - 1e-9)
    return np.arange(a, b - 1e-9 * step, step)[:count]


def visible_controls(text: str) -> str:
    """``text`` with each control character (NUL, BEL, ESC, ...) written as ``\\xNN``: seen, never sent raw."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", text)
