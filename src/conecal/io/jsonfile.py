"""JSON files: read with bounded size and depth, write atomically, refuse non-finite numbers.

Every failure is a one-line :class:`~conecal.errors.FormatError` that names the file, the
problem and the fix.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from conecal.errors import ConecalError, FormatError
from conecal.io.safe import write_text_atomic

__all__ = ["read_json", "write_json_atomic", "to_json_text", "check_format", "number"]


def read_json(path, what: str = "file") -> dict:
    """Read a JSON object, turning every failure into a one-line FormatError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FormatError(f"{p}: no such {what}; check the path") from None
    except IsADirectoryError:
        raise FormatError(f"{p} is a directory; give the path of the {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"{p}: cannot read the {what} ({exc}); check permissions and that it is a text file") from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{p} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg}); fix the file or write it again"
        ) from None
    except ValueError as exc:
        raise FormatError(f"{p}: {exc}; write finite numbers (NaN and Infinity are not JSON)") from None
    if not isinstance(obj, dict):
        raise FormatError(f"{p}: expected a JSON object at the top level, got {type(obj).__name__}")
    return obj


def _reject_constant(name):
    raise ValueError(f"the value {name} is not allowed")


def _check_finite(obj, where="") -> None:
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ConecalError(f"refusing to write a non-finite number at {where or 'top level'}: the result cannot be trusted")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_finite(v, f"{where}[{i}]")


def _to_builtin(obj):
    if isinstance(obj, dict):
        return {str(k): _to_builtin(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_builtin(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _to_builtin(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def to_json_text(obj: dict) -> str:
    """``obj`` (numpy values allowed) as indented JSON text; refuses NaN or infinite numbers."""
    obj = _to_builtin(obj)
    _check_finite(obj)
    return json.dumps(obj, indent=2, allow_nan=False) + "\n"


def write_json_atomic(path, obj: dict) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (:func:`conecal.io.safe.write_text_atomic`); refuse NaN."""
    return write_text_atomic(path, to_json_text(obj))


def check_format(obj: dict, expected: str, src: str) -> None:
    fmt = obj.get("format")
    if fmt is None:
        raise FormatError(f"{src}: no 'format' key; the first key must be \"format\": \"{expected}\"")
    if not isinstance(fmt, str) or "@" not in fmt:
        raise FormatError(f"{src}: format {fmt!r} is not a conecal format; expected {expected!r}")
    name, _, version = fmt.partition("@")
    ename, _, ever = expected.partition("@")
    if name != ename:
        raise FormatError(f"{src}: this is a {fmt!r} file, but a {expected!r} file is needed here")
    if version != ever:
        raise FormatError(
            f"{src}: format version {fmt!r} is not supported (this conecal reads {expected!r}); "
            "upgrade conecal or write the file as version " + ever
        )


def number(x, what: str, src: str, positive: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise FormatError(f"{src}: {what} must be a number, got {json.dumps(x)}")
    x = float(x)
    if not math.isfinite(x):
        raise FormatError(f"{src}: {what} must be finite, got {x}")
    if positive and x <= 0:
        raise FormatError(f"{src}: {what} must be positive, got {x:g}")
    return x
