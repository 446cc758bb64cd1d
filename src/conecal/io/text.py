"""Text as people type it and see it: strict decimal numbers, control characters made visible.

Examples
--------
>>> from conecal.io.text import read_number, visible_controls
>>> read_number(" -1.5e2 ")
-150.0
>>> visible_controls("a\\x1b[31mb")
'a\\\\x1b[31mb'
"""

from __future__ import annotations

import math
import re

from conecal.errors import ConecalError

__all__ = ["read_number", "visible_controls"]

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


def visible_controls(text: str) -> str:
    """``text`` with each control character (NUL, BEL, ESC, ...) written as ``\\xNN``: seen, never sent raw."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", text)
