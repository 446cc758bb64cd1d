"""A scanner's calibration history in one SQLite file: record, list, and flag the drift.

A lab recalibrates every week and wants to see the scanner drift before it blurs a scan.
:func:`record` appends one calibration (all ten scanner parameters, their standard deviations,
the reprojection RMS, the inputs' SHA-256, the time in UTC, the detector when known and the
whole ``conecal/geometry@1`` object) to a database made with the standard library's
:mod:`sqlite3`; :func:`list_calibrations` reads them back, :func:`drift_flags` compares each
calibration with the one before it at the detector edge, and
:func:`conecal.report.figures.history_figure` draws every parameter over time.

Safety: the database is in WAL mode, every write is one ``BEGIN IMMEDIATE`` transaction with a
busy timeout, so two processes may record at once (one waits for the other), and a process
killed in the middle of a record leaves the database as it was before that record (SQLite's
journal rolls the unfinished transaction back): never half a row. The schema carries its version
in the ``meta`` table. A database is checked before anything is written to it: one of a newer
or of another schema is refused unchanged (not even switched to WAL), and reading never writes.
A lock held longer than :data:`BUSY_TIMEOUT_S`, a read-only file and a row changed outside
conecal (text where a number belongs, a ``geometry_json`` that is not JSON) are one-line errors.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import sqlite3
from pathlib import Path

from conecal import __version__
from conecal.errors import ConecalError
from conecal.io.formats import geometry_from_dict
from conecal.io.scan import detector_from_spec
from conecal.model.parameters import PARAMETERS, STD_KEYS
from conecal.numerics import finite_or_none
from conecal.report.adjust import compare_geometries

__all__ = ["SCHEMA_VERSION", "HISTORY_PARAMETERS", "BUSY_TIMEOUT_S", "record", "list_calibrations", "drift_flags",
           "format_history", "file_sha256", "hash_inputs", "connect", "check_history"]

#: Version of the database layout, stored in ``meta`` under ``schema_version``.
SCHEMA_VERSION = 1

#: The scanner parameters kept per calibration (:meth:`ScannerGeometry.parameters`: the reported ones but the phantom centre).
HISTORY_PARAMETERS = tuple(p for p in PARAMETERS if STD_KEYS[p][0] != "phantom_center_mm")

#: How long a writer waits for another process's lock on the database (seconds).
BUSY_TIMEOUT_S = 60.0

_REAL_COLUMNS = (list(HISTORY_PARAMETERS) + [f"std_{p}" for p in HISTORY_PARAMETERS]
                 + ["rms_mm", "max_mm", "rms_px"])
#: The columns of ``calibrations`` after ``id``, with their SQL types.
_COLUMNS = ([("scanner", "TEXT NOT NULL"), ("time_utc", "TEXT NOT NULL")]
            + [(p, "REAL NOT NULL") for p in HISTORY_PARAMETERS] + [(f"std_{p}", "REAL") for p in HISTORY_PARAMETERS]
            + [("rms_mm", "REAL"), ("max_mm", "REAL"), ("rms_px", "REAL"), ("n_outliers", "INTEGER"),
               ("detector_json", "TEXT"), ("inputs_json", "TEXT NOT NULL"), ("command", "TEXT"),
               ("conecal_version", "TEXT"), ("geometry_json", "TEXT NOT NULL")])

_SCHEMA = [
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    "CREATE TABLE IF NOT EXISTS calibrations (id INTEGER PRIMARY KEY AUTOINCREMENT, "
    + ", ".join(f"{c} {t}" for c, t in _COLUMNS) + ")",
    "CREATE INDEX IF NOT EXISTS calibrations_scanner_time ON calibrations (scanner, time_utc, id)",
]


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes, read in blocks (hex digest).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.txt"
    >>> _ = p.write_text("abc")
    >>> file_sha256(p)[:16]
    'ba7816bf8f01cfea'
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def hash_inputs(inputs) -> list[dict]:
    """``[{"path", "sha256", "bytes"}]`` for input files; a dict entry already hashed is kept as is.

    A path that is a folder holding ``scan.json`` (a scan) is hashed through that manifest; a
    missing file gets ``sha256: null`` and ``missing: true`` (the record still says what was used).
    """
    out = []
    for item in inputs or ():
        if isinstance(item, dict):
            out.append(dict(item))
            continue
        p = Path(item)
        if p.is_dir() and (p / "scan.json").is_file():
            p = p / "scan.json"
        if p.is_file():
            out.append({"path": str(item), "sha256": file_sha256(p), "bytes": p.stat().st_size})
        else:
            out.append({"path": str(item), "sha256": None, "missing": True})
    return out


def connect(db_path, *, create: bool = True) -> sqlite3.Connection:
    """Open a history database, checked before anything is written: WAL mode, busy timeout, autocommit.

    Parameters
    ----------
    db_path : str or Path
    create : bool
        True for a writer: a missing or empty file gets the schema, and the database is switched
        to WAL. False for a reader: the database must hold a history, and nothing is written.

    The returned connection runs in autocommit mode (``isolation_level=None``): each write below
    opens its own ``BEGIN IMMEDIATE`` transaction.

    Raises
    ------
    ConecalError
        A missing file (reader), a database of another or a newer schema, a damaged file, a
        read-only file (writer) or a lock held longer than :data:`BUSY_TIMEOUT_S`.

    Examples
    --------
    >>> import tempfile, os
    >>> con = connect(os.path.join(tempfile.mkdtemp(), "h.sqlite"))
    >>> con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0]
    '1'
    >>> con.close()
    """
    p = Path(db_path)
    if p.exists() and not p.is_file():
        raise ConecalError(f"{p} is not a file; give the history database (an SQLite file)")
    if not create and not p.is_file():
        raise ConecalError(f"{p}: no such history database; `conecal calibrate ... --history {p} --scanner NAME` "
                           "creates it")
    try:
        con = sqlite3.connect(str(p), timeout=BUSY_TIMEOUT_S, isolation_level=None)
    except sqlite3.Error as exc:
        raise _sqlite_error(p, exc) from None
    try:
        con.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        ours = _check_schema(con, p)  # reads only
        if not create and not ours:
            raise ConecalError(f"{p}: holds no calibration history yet; `conecal calibrate ... --history {p} "
                               "--scanner NAME` records one")
        if create:
            mode = con.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":  # e.g. a file system without shared memory: still atomic, with a rollback journal
                con.execute("PRAGMA journal_mode = DELETE")
            con.execute("PRAGMA synchronous = FULL")
            if not ours:
                _create_schema(con, p)
    except sqlite3.Error as exc:
        con.close()
        raise _sqlite_error(p, exc) from None
    except BaseException:
        con.close()
        raise
    return con


def check_history(db_path) -> None:
    """Refuse, before a command writes anything, a history database it could not record in.

    An existing file is opened and checked as :func:`connect` does for a writer, without
    writing; a missing one needs a folder that exists.

    Raises
    ------
    ConecalError
    """
    p = Path(db_path)
    if not p.exists():
        folder = p.parent if str(p.parent) else Path(".")
        if not folder.is_dir():
            raise ConecalError(f"cannot create the history {p}: the folder {folder} does not exist; create it first")
        return
    if not p.is_file():
        raise ConecalError(f"{p} is not a file; give the history database (an SQLite file)")
    try:
        con = sqlite3.connect(str(p), timeout=BUSY_TIMEOUT_S, isolation_level=None)
    except sqlite3.Error as exc:
        raise _sqlite_error(p, exc) from None
    try:
        _check_schema(con, p)
    except sqlite3.Error as exc:
        raise _sqlite_error(p, exc) from None
    finally:
        con.close()
    if not (os.access(p, os.W_OK) and os.access(p.parent if str(p.parent) else ".", os.W_OK)):
        raise _sqlite_error(p, sqlite3.OperationalError("attempt to write a readonly database"))


def _sqlite_error(p: Path, exc: sqlite3.Error) -> ConecalError:
    """One line for an SQLite failure: what it means for the user, and what to do."""
    text = str(exc)
    low = text.lower()
    if "locked" in low or "busy" in low:
        return ConecalError(f"{p}: the history database is locked by another process for more than "
                            f"{BUSY_TIMEOUT_S:g} s; try again when that process has finished")
    if "readonly" in low or "read-only" in low:
        return ConecalError(f"{p}: the history database is read-only (its permissions or its file system); make it "
                            "writable or record in another file")
    if "unable to open" in low:
        return ConecalError(f"{p}: cannot open the history database; check the file's and the folder's permissions")
    return ConecalError(f"{p}: not a conecal history database, or damaged ({text}); give the file `conecal calibrate "
                        "--history` wrote")


def _check_schema(con: sqlite3.Connection, p: Path) -> bool:
    """True for a conecal history of a version this conecal reads, False for an empty database; raises otherwise."""
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if not tables:
        return False
    row = con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() if "meta" in tables else None
    if row is None or "calibrations" not in tables:
        raise ConecalError(f"{p}: an SQLite database, but not a conecal calibration history (tables: "
                           f"{', '.join(sorted(tables))[:80]}); give the file `conecal calibrate --history` wrote")
    _check_version(row[0], p)
    have = {r[1] for r in con.execute("PRAGMA table_info(calibrations)")}
    missing = [c for c, _ in _COLUMNS if c not in have]
    if missing:
        raise ConecalError(f"{p}: the calibrations table has no column {missing[0]!r}: not conecal's history schema "
                           f"{SCHEMA_VERSION}; give the file `conecal calibrate --history` wrote")
    return True


def _create_schema(con: sqlite3.Connection, p: Path) -> None:
    con.execute("BEGIN IMMEDIATE")
    try:
        for stmt in _SCHEMA:
            con.execute(stmt)
        row = con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        if row is None:
            con.execute("INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            con.execute("INSERT INTO meta (key, value) VALUES ('created_utc', ?)", (_now(),))
            con.execute("INSERT INTO meta (key, value) VALUES ('application', 'conecal calibration history')")
        else:  # another process made it meanwhile
            _check_version(row[0], p)
        con.execute("COMMIT")
    except BaseException:
        if con.in_transaction:
            con.execute("ROLLBACK")
        raise


def _check_version(value, p: Path) -> None:
    try:
        v = int(value)
    except (TypeError, ValueError):
        raise ConecalError(f"{p}: meta.schema_version = {value!r} is not a number: not a conecal history") from None
    if v > SCHEMA_VERSION:
        raise ConecalError(f"{p}: history schema version {v} is newer than this conecal's ({SCHEMA_VERSION}); "
                           "update conecal to read it")
    if v < 1:
        raise ConecalError(f"{p}: history schema version {v} is not one conecal wrote")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")


def _std_of(geometry_dict: dict) -> dict:
    std = geometry_dict.get("std") or {}
    out = {}
    for p in HISTORY_PARAMETERS:
        key, i = STD_KEYS[p]
        try:
            out[p] = finite_or_none(std[key] if i is None else std[key][i])
        except (KeyError, IndexError, TypeError):
            out[p] = None
    return out


def _detector_spec(detector):
    if detector is None:
        return None
    if isinstance(detector, dict):

        detector = detector_from_spec(detector, "detector")
    return detector.to_spec()


def record(db_path, scanner: str, geometry_dict: dict, *, inputs=(), command=None, detector=None,
           time_utc: str | None = None) -> int:
    """Append one calibration of a scanner to a history database (created when missing).

    Parameters
    ----------
    db_path : str or Path
        The SQLite file.
    scanner : str
        The scanner's name; the history is kept per name.
    geometry_dict : dict
        A ``conecal/geometry@1`` object (as written by ``conecal calibrate``); stored whole.
    inputs : iterable of paths or dicts
        The files the calibration came from; their SHA-256 is stored (see :func:`hash_inputs`).
    command : str or list of str, optional
        The command line that made the calibration.
    detector : DetectorGrid or dict, optional
        The detector (a scan's ``detector`` block); defaults to ``geometry_dict["detector"]``
        when present. :func:`drift_flags` needs it to express changes in pixels.
    time_utc : str, optional
        ISO time of the calibration; default now (UTC).

    Returns
    -------
    int
        The new record's id.

    Examples
    --------
    >>> import tempfile, os
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> db = os.path.join(tempfile.mkdtemp(), "calib.sqlite")
    >>> record(db, "lab-ct", geometry_to_dict(section7_geometry()))
    1
    """

    if not isinstance(scanner, str) or not scanner.strip():
        raise ConecalError("a calibration history needs a scanner name (--scanner NAME)")
    g = geometry_from_dict(geometry_dict, "geometry")
    params = g.parameters()
    std = _std_of(geometry_dict)
    if detector is None and isinstance(geometry_dict.get("detector"), dict):
        detector = geometry_dict["detector"]
    det_spec = _detector_spec(detector)
    rms_mm = finite_or_none(geometry_dict.get("rms_reprojection_mm"))
    rms_px = None
    if rms_mm is not None and det_spec is not None:
        pitch = det_spec["pixel_pitch_mm"]
        rms_px = rms_mm / (float(pitch) if not isinstance(pitch, list) else math.sqrt(pitch[0] * pitch[1]))
    if isinstance(command, (list, tuple)):
        import shlex

        command = shlex.join(str(c) for c in command)
    hashed = hash_inputs(inputs)
    text = json.dumps(geometry_dict, allow_nan=False, sort_keys=False)
    cols = [c for c, _ in _COLUMNS]
    values = ([scanner, time_utc or _now()] + [float(params[p]) for p in HISTORY_PARAMETERS]
              + [std[p] for p in HISTORY_PARAMETERS]
              + [rms_mm, finite_or_none(geometry_dict.get("max_reprojection_mm")), rms_px,
                 len(geometry_dict.get("outliers") or []), json.dumps(det_spec) if det_spec else None,
                 json.dumps(hashed), command, __version__, text])
    con = connect(db_path)
    try:
        con.execute("BEGIN IMMEDIATE")
        try:
            cur = con.execute(f"INSERT INTO calibrations ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                              values)
            rid = int(cur.lastrowid)
            con.execute("COMMIT")
        except BaseException:
            if con.in_transaction:
                con.execute("ROLLBACK")
            raise
    except sqlite3.Error as exc:
        raise _sqlite_error(Path(db_path), exc) from None
    finally:
        con.close()
    return rid


def list_calibrations(db_path, scanner: str | None = None) -> list[dict]:
    """The calibrations of a history database, oldest first (per scanner when given).

    Each item holds ``id, scanner, time_utc``, the parameters of :data:`HISTORY_PARAMETERS`,
    ``std`` (parameter -> std or None), ``rms_mm, max_mm, rms_px, n_outliers``, ``detector``
    (a detector spec or None), ``inputs``, ``command``, ``conecal_version`` and ``geometry``
    (the stored geometry object).

    Examples
    --------
    >>> import tempfile, os
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.section7 import section7_geometry
    >>> db = os.path.join(tempfile.mkdtemp(), "calib.sqlite")
    >>> _ = record(db, "lab-ct", geometry_to_dict(section7_geometry()))
    >>> [round(r["beta_deg"], 3) for r in list_calibrations(db, "lab-ct")]
    [-5.0]
    """
    p = Path(db_path)
    con = connect(p, create=False)
    try:
        con.row_factory = sqlite3.Row
        q = "SELECT * FROM calibrations"
        args = ()
        if scanner is not None:
            q += " WHERE scanner = ?"
            args = (scanner,)
        rows = con.execute(q + " ORDER BY scanner, time_utc, id", args).fetchall()
    except sqlite3.Error as exc:
        raise _sqlite_error(p, exc) from None
    finally:
        con.close()
    return [_record_of(r, p) for r in rows]


def _record_of(r: sqlite3.Row, p: Path) -> dict:
    """One row as a dict, each value checked: a row changed outside conecal is a one-line error."""
    where = f"{p}: record {r['id']}"

    def bad(col, why):
        return ConecalError(f"{where}: {col} {why}; the database was changed outside conecal (restore it from a copy)")

    d = {"id": r["id"]}
    for col in ("scanner", "time_utc"):
        if not isinstance(r[col], str):
            raise bad(col, f"holds {r[col]!r:.40}, not text")
        d[col] = r[col]
    real = {}
    for col in _REAL_COLUMNS:
        v = r[col]
        if v is None and col not in HISTORY_PARAMETERS:
            real[col] = None
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise bad(col, f"holds {v!r:.40}, not a finite number")
        else:
            real[col] = float(v)
    d.update({c: real[c] for c in HISTORY_PARAMETERS})
    d["std"] = {c: real[f"std_{c}"] for c in HISTORY_PARAMETERS}
    d.update({c: real[c] for c in ("rms_mm", "max_mm", "rms_px")})
    if r["n_outliers"] is not None and not isinstance(r["n_outliers"], int):
        raise bad("n_outliers", f"holds {r['n_outliers']!r:.40}, not a whole number")
    d.update({c: r[c] for c in ("n_outliers", "command", "conecal_version")})
    for col, key, kind in (("detector_json", "detector", (dict, type(None))), ("inputs_json", "inputs", list),
                           ("geometry_json", "geometry", dict)):
        try:
            v = None if r[col] is None and col == "detector_json" else json.loads(r[col])
        except (TypeError, ValueError):
            raise bad(col, "is not JSON") from None
        if not isinstance(v, kind):
            raise bad(col, f"holds a JSON {type(v).__name__}, not a{'n object' if kind is dict else ' list'}")
        d[key] = v
    return d


def _grid(spec):

    return detector_from_spec(spec, "history record") if isinstance(spec, dict) else spec


def drift_flags(records: list[dict], tolerance_px: float = 0.25, detector=None) -> list[dict]:
    """Compare each calibration with the previous one of the same scanner, at the detector edge.

    Parameters
    ----------
    records : list of dict
        From :func:`list_calibrations`.
    tolerance_px : float
        A change larger than this (max displacement at the detector's edges and corners over a
        turn, :func:`conecal.report.adjust.edge_displacement_px`) is flagged.
    detector : DetectorGrid, optional
        Used when a record stores no detector (the later record's detector is used first).

    Returns
    -------
    list of dict
        One per consecutive pair: ``scanner, from_id, to_id, from_time, to_time, edge_px``
        (None without a detector), ``exceeds`` (True, False, or None when unknown),
        ``largest`` (the parameter whose change alone moves the edge most, with its px),
        ``detector_source`` (``"record"``, ``"option"`` or None).

    Examples
    --------
    >>> import tempfile, os
    >>> from conecal.io.formats import geometry_to_dict
    >>> from conecal.model.detector import DetectorGrid
    >>> from conecal.model.geometry import ScannerGeometry
    >>> db = os.path.join(tempfile.mkdtemp(), "calib.sqlite")
    >>> for b in (0.0, 0.5):
    ...     _ = record(db, "ct", geometry_to_dict(ScannerGeometry.from_deg(beta_deg=b, gamma_deg=0,
    ...                source_mm=(100, 0), detector_ref_mm=(-50, 0, 0))))
    >>> f = drift_flags(list_calibrations(db), 0.25, DetectorGrid.centred((1000, 1000), 0.1))
    >>> f[0]["exceeds"], f[0]["largest"][0]
    (True, 'beta_deg')
    """

    out = []
    prev = {}
    for r in records:
        p = prev.get(r["scanner"])
        prev[r["scanner"]] = r
        if p is None:
            continue
        det, src = None, None
        for spec in (r.get("detector"), p.get("detector")):
            if spec:
                det, src = _grid(spec), "record"
                break
        if det is None and detector is not None:
            det, src = _grid(detector), "option"
        item = {"scanner": r["scanner"], "from_id": p["id"], "to_id": r["id"], "from_time": p["time_utc"],
                "to_time": r["time_utc"], "edge_px": None, "exceeds": None, "largest": None, "detector_source": src,
                "difference": {k: r[k] - p[k] for k in HISTORY_PARAMETERS}}
        if det is not None:
            a = geometry_from_dict(p["geometry"], f"record {p['id']}")
            b = geometry_from_dict(r["geometry"], f"record {r['id']}")
            c = compare_geometries(a, b, det)
            item["edge_px"] = c["total"]["max_px"]
            item["exceeds"] = bool(c["total"]["max_px"] > tolerance_px)
            k, v = max(c["effect_of_each_px"].items(), key=lambda kv: kv[1])
            item["largest"] = (k, float(v))
        out.append(item)
    return out


def format_history(records: list[dict], flags: list[dict] | None = None, tolerance_px: float = 0.25) -> str:
    """A text table of the calibrations, each row with the change from the previous one.

    Examples
    --------
    >>> print(format_history([]))
    no calibrations recorded
    """
    if not records:
        return "no calibrations recorded"
    by_to = {f["to_id"]: f for f in flags or []}
    head = (f"{'id':>4s} {'scanner':<12s} {'time (UTC)':<20s} {'beta':>9s} {'gamma':>9s} {'Fx':>9s} {'Fy':>8s} "
            f"{'D':>9s} {'Pu':>8s} {'Pv':>8s} {'RMS um':>7s} {'change px':>9s} flag")
    lines = [head]
    for r in records:
        f = by_to.get(r["id"])
        if f is None:
            ch, flag = "", ""
        elif f["edge_px"] is None:
            ch, flag = "?", "no detector"
        else:
            ch = f"{f['edge_px']:.3f}"
            flag = f"DRIFT > {tolerance_px:g} px ({f['largest'][0]})" if f["exceeds"] else "ok"
        rms = f"{r['rms_mm'] * 1e3:7.2f}" if r["rms_mm"] is not None else f"{'':7s}"
        lines.append(f"{r['id']:4d} {r['scanner'][:12]:<12s} {r['time_utc'][:19]:<20s} {r['beta_deg']:9.4f} "
                     f"{r['gamma_deg']:9.4f} {r['Fx_mm']:9.3f} {r['Fy_mm']:8.3f} {r['D_mm']:9.3f} {r['Pu_mm']:8.3f} "
                     f"{r['Pv_mm']:8.3f} {rms} {ch:>9s} {flag}")
    return "\n".join(lines)
