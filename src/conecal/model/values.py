"""Values read from descriptions (the JSON objects of files and phantom designs): checked numbers.

Every failure is a one-line :class:`~conecal.errors.FormatError` that names the source, the
value and the allowed range. The model's own objects (:mod:`conecal.model.phantoms`) read their
descriptions with it, and so do the file readers of :mod:`conecal.io`.

Examples
--------
>>> from conecal.model.values import number
>>> number(2, "delta_mm", "f.json", positive=True)
2.0
"""

from __future__ import annotations

import json
import math

from conecal.errors import FormatError

__all__ = ["MAX_ABS_MM", "number"]

#: The largest magnitude of a length in a file (mm): 1 km.
MAX_ABS_MM = 1e6


def number(x, what: str, src: str, positive: bool = False, lo: float | None = None, hi: float | None = None) -> float:
    """A finite JSON number (not a boolean), optionally > 0 and within [lo, hi].

    Raises
    ------
    FormatError
        One line naming the value and the allowed range.
    """
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise FormatError(f"{src}: {what} must be a number, got {_short(x)}")
    try:
        x = float(x)
    except OverflowError:
        raise FormatError(f"{src}: {what} is too large a number") from None
    if not math.isfinite(x):
        raise FormatError(f"{src}: {what} must be finite, got {x}")
    if positive and x <= 0:
        raise FormatError(f"{src}: {what} must be positive, got {x:g}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise FormatError(f"{src}: {what} = {x:g} is out of range [{-math.inf if lo is None else lo:g}, "
                          f"{math.inf if hi is None else hi:g}]")
    return x


def _short(x) -> str:
    text = json.dumps(x)
    return text if len(text) <= 60 else text[:57] + "..."
