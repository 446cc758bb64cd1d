"""JSON files: read with bounded size and depth, write atomically, refuse non-finite numbers.

Every failure is a one-line :class:`~conecal.errors.FormatError` that names the file, the
problem and the fix.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
import stat

import numpy as np

from conecal.errors import ConecalError, FormatError
from conecal.io.safe import write_text_atomic

__all__ = ["read_json", "parse_json_text", "write_json_atomic", "to_json_text", "check_format",
           "MAX_JSON_BYTES", "MAX_JSON_DEPTH"]


#: The largest JSON file a reader takes (bytes).
MAX_JSON_BYTES = 64 * 1024 * 1024
#: The deepest nesting of lists and objects a reader takes (the formats need 4).
MAX_JSON_DEPTH = 32


def _read_text(p: Path, what: str) -> str:
    try:
        st = p.stat()
    except FileNotFoundError:
        raise FormatError(f"{p}: no such {what}; check the path") from None
    except OSError as exc:
        raise FormatError(f"{p}: cannot read the {what} ({exc.strerror}); check the path and permissions") from None
    if stat.S_ISDIR(st.st_mode):
        raise FormatError(f"{p} is a directory; give the path of the {what}")
    if not stat.S_ISREG(st.st_mode):
        raise FormatError(f"{p} is not a regular file (a device or a pipe?); give the path of the {what}")
    if st.st_size > MAX_JSON_BYTES:
        raise FormatError(f"{p}: the {what} is {st.st_size} bytes; at most {MAX_JSON_BYTES} are read")
    try:
        with open(p, "rb") as f:
            data = f.read(MAX_JSON_BYTES + 1)
        if len(data) > MAX_JSON_BYTES:
            raise FormatError(f"{p}: the {what} is larger than {MAX_JSON_BYTES} bytes; at most that is read")
        return data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"{p}: cannot read the {what} ({type(exc).__name__}); check permissions and that it is a "
                          "UTF-8 text file") from None


def _no_duplicates(pairs):
    obj = {}
    for k, v in pairs:
        if k in obj:
            raise ValueError(f"the key {k!r} appears twice in one object")
        obj[k] = v
    return obj


def _check_depth(obj, src) -> None:
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if d > MAX_JSON_DEPTH:
            raise FormatError(f"{src}: JSON nested deeper than {MAX_JSON_DEPTH} levels; this is not a conecal file")
        if isinstance(o, dict):
            stack.extend((v, d + 1) for v in o.values())
        elif isinstance(o, list):
            stack.extend((v, d + 1) for v in o)


def parse_json_text(text: str, src: str = "JSON") -> dict:
    """Parse JSON text as a conecal reader does: an object, no duplicate keys, no NaN, bounded depth.

    Parameters
    ----------
    text : str
    src : str
        The file name, for the messages.

    Returns
    -------
    dict

    Raises
    ------
    FormatError
        One line naming the problem and the fix.

    Examples
    --------
    >>> from conecal.io.jsonfile import parse_json_text
    >>> parse_json_text('{"a": 1}')
    {'a': 1}
    """
    try:
        obj = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{src} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg}); fix the file or write it again"
        ) from None
    except RecursionError:
        raise FormatError(f"{src}: JSON nested deeper than {MAX_JSON_DEPTH} levels; this is not a conecal file") from None
    except ValueError as exc:
        hint = ("write each key once" if "twice" in str(exc)
                else "write finite numbers (NaN and Infinity are not JSON)")
        raise FormatError(f"{src}: {exc}; {hint}") from None
    if not isinstance(obj, dict):
        raise FormatError(f"{src}: expected a JSON object at the top level, got {type(obj).__name__}")
    _check_depth(obj, src)
    return obj


def read_json(path, what: str = "file") -> dict:
    """Read a JSON object, turning every failure into a one-line FormatError.

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for the messages ("measurements file", ...).

    Returns
    -------
    dict

    Raises
    ------
    FormatError
        A missing, unreadable, special or too large file; invalid JSON, duplicate keys, NaN,
        nesting deeper than :data:`MAX_JSON_DEPTH`, or a top level that is not an object.
    """
    p = Path(path)
    return parse_json_text(_read_text(p, what), str(p))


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
    """Refuse an object whose ``format`` is not ``expected`` (name and version), with the fix.

    Raises
    ------
    FormatError
    """
    if not isinstance(obj, dict):
        raise FormatError(f"{src}: expected a JSON object with \"format\": \"{expected}\", got {type(obj).__name__}")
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
