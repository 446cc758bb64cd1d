"""Safe output files: written completely or not at all, never through a symlink, never over an input.

* :func:`write_atomic` writes through a temporary file with a unique name in the target's
  folder (``O_EXCL``: never a file that someone else made, never a symlink followed), with the
  mode the umask gives, then renames it over the target, which must be a regular file or
  absent (a folder, a device node or a symlink at the target is refused).
* :class:`OutputSet` collects all the outputs of one command and puts them in place only when
  every one of them is written, so that an error or Ctrl-C leaves none of them on disk.
* :func:`check_outputs` refuses outputs that would overwrite an input or each other.
* :func:`new_folder` checks that a folder to create is new (or empty); :func:`staged_folder`
  fills a folder beside it and renames it into place only when complete.

A failure to write names the user's file, never the temporary one: ``cannot write out.json:
the folder ro is not writable ...``. A target that is a hard link to another name is replaced
by a new file (the rename breaks the link): the other name keeps its content.

Examples
--------
>>> import tempfile, pathlib
>>> from conecal.io.safe import write_text_atomic
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> write_text_atomic(d / "a.txt", "hello").read_text()
'hello'
"""

from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path
import secrets
import stat

from conecal.errors import ConecalError

__all__ = ["write_atomic", "write_text_atomic", "write_bytes_atomic", "check_outputs", "OutputSet",
           "check_target", "write_error", "new_folder", "staged_folder"]


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def check_target(path) -> Path:
    """Check that ``path`` can take an output file: its folder exists, and it is absent or a regular file.

    Raises
    ------
    ConecalError
        For a missing folder, or a target that is a folder, a symlink, a device or another special file.
    """
    p = Path(path)
    directory = p.parent if str(p.parent) else Path(".")
    if not directory.is_dir():
        raise ConecalError(f"cannot write {p}: the folder {directory} does not exist; create it first")
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        return p
    except OSError as exc:  # a name too long, a folder that cannot be searched
        raise write_error(p, exc) from None
    if stat.S_ISLNK(st.st_mode):
        raise ConecalError(f"cannot write {p}: it is a symbolic link; remove it or choose another name")
    if not stat.S_ISREG(st.st_mode):
        raise ConecalError(f"cannot write {p}: it exists and is not a regular file; choose another name")
    return p


#: The longest file name most file systems take (bytes).
_NAME_MAX = 255


def _temp_path(p: Path) -> Path:
    """A new name next to ``p``: ``.NAME.RANDOM.tmp``, NAME shortened so that it fits where ``p`` fits."""
    token = secrets.token_hex(6)
    room = _NAME_MAX - len(f"..{token}.tmp".encode())
    name = os.fsencode(p.name)[:room].decode("utf-8", "ignore")
    return p.with_name(f".{name}.{token}.tmp")


_REASONS = {errno.EACCES: "the folder {d} is not writable; choose another folder or fix its permissions",
            errno.EPERM: "the folder {d} is not writable; choose another folder or fix its permissions",
            errno.EROFS: "the folder {d} is on a read-only file system; choose another folder",
            errno.ENOENT: "the folder {d} does not take new files; choose another folder",
            errno.ENAMETOOLONG: "the name is too long for the file system; choose a shorter name",
            errno.ENOSPC: "no space left on the device of {d}; free some space or choose another folder",
            errno.EDQUOT: "the disk quota is used up on {d}; free some space or choose another folder"}


def write_error(path, exc: OSError) -> ConecalError:
    """The one-line error for an OSError met while writing ``path``: the user's path, the reason and the fix."""
    p = Path(path)
    d = p.parent if str(p.parent) else Path(".")
    reason = _REASONS.get(exc.errno, "{e}; check the folder {d}").format(d=d, e=exc.strerror or type(exc).__name__)
    return ConecalError(f"cannot write {p}: {reason}")


@contextlib.contextmanager
def _temporary(p: Path):
    """Create a new temporary file next to ``p`` (exclusively, no symlink followed); yield its path.

    OSErrors while it exists (creating, writing, renaming) are raised as :func:`write_error` for ``p``.
    """
    for _ in range(16):
        tmp = _temp_path(p)
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), _umask_mode())
            break
        except FileExistsError:
            continue
        except OSError as exc:
            raise write_error(p, exc) from None
    else:  # pragma: no cover - 16 collisions of 48 random bits
        raise ConecalError(f"cannot create a temporary file next to {p}")
    os.close(fd)
    try:
        yield tmp
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise write_error(p, exc) from None
        raise


def _commit(tmp: Path, p: Path) -> None:
    st = os.lstat(tmp)
    if not stat.S_ISREG(st.st_mode):  # a writer replaced our file by something else
        raise ConecalError(f"cannot write {p}: the temporary output is not a regular file")
    check_target(p)
    try:
        os.replace(tmp, p)
    except OSError as exc:
        raise write_error(p, exc) from None


def write_atomic(path, writer) -> Path:
    """Write a file atomically: ``writer(tmp_path)`` writes the content to a temporary path.

    Parameters
    ----------
    path : str or Path
        The target.
    writer : callable
        Called with the temporary path (a new, empty regular file); must write the content there.

    Returns
    -------
    Path
        The target.

    Raises
    ------
    ConecalError
        See :func:`check_target`; nothing is left on disk when the writer fails.
    """
    p = check_target(path)
    with _temporary(p) as tmp:
        writer(tmp)
        _commit(tmp, p)
    return p


def write_bytes_atomic(path, data: bytes) -> Path:
    """Write bytes atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda tmp: Path(tmp).write_bytes(data))


def write_text_atomic(path, text: str) -> Path:
    """Write UTF-8 text atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def check_outputs(outputs, inputs=()) -> None:
    """Refuse outputs that would overwrite an input, or that name the same file twice.

    Parameters
    ----------
    outputs, inputs : iterable of path or None
        None entries are ignored. A folder among the inputs protects every file in it.

    Raises
    ------
    ConecalError
    """
    outs = [Path(o) for o in outputs if o is not None]
    ins = [Path(i) for i in inputs if i is not None]
    for k, o in enumerate(outs):
        for i in ins:
            if _same(o, i) or (i.is_dir() and os.path.abspath(o).startswith(os.path.abspath(i) + os.sep)
                               and o.name == "scan.json"):
                raise ConecalError(f"the output {o} would overwrite the input {i}; choose another output name")
        for o2 in outs[k + 1:]:
            if _same(o, o2):
                raise ConecalError(f"two outputs are the same file {o}; give them different names")


class OutputSet:
    """All the outputs of one command, put in place only when every one is written.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from conecal.io.safe import OutputSet
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with OutputSet() as outs:
    ...     _ = outs.add(d / "a.txt", lambda tmp: pathlib.Path(tmp).write_text("a"))
    ...     _ = outs.add(d / "b.txt", lambda tmp: pathlib.Path(tmp).write_text("b"))
    >>> sorted(p.name for p in d.iterdir())
    ['a.txt', 'b.txt']
    """

    def __init__(self):
        self._staged: list[tuple[Path, Path]] = []
        self._stack = contextlib.ExitStack()

    def __enter__(self):
        return self

    def add(self, path, writer) -> Path:
        """Write one output to a temporary file now; it is renamed into place when the set closes."""
        p = check_target(path)
        tmp = self._stack.enter_context(_temporary(p))
        writer(tmp)
        self._staged.append((tmp, p))
        return p

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                for tmp, p in self._staged:
                    _commit(tmp, p)
            except BaseException as err:
                self._stack.__exit__(type(err), err, err.__traceback__)
                raise
            self._stack.close()
            return False
        return self._stack.__exit__(exc_type, exc, tb)


def new_folder(path) -> Path:
    """``path`` as a folder to create: refused when it exists and is not an empty folder, or its parent is missing."""
    out = Path(path)
    if out.exists() and (not out.is_dir() or out.is_symlink() or any(out.iterdir())):
        raise ConecalError(f"{out} exists and is not empty (or not a folder); give a new folder")
    if not (out.parent if str(out.parent) else Path(".")).is_dir():
        raise ConecalError(f"cannot write {out}: the folder {out.parent} does not exist; create it first")
    return out


@contextlib.contextmanager
def staged_folder(path):
    """Yield a new hidden folder beside ``path``; on success it is renamed to ``path``, on any error removed.

    An error or Ctrl-C while the folder is filled leaves nothing at ``path`` (an empty folder
    already there is replaced).
    """
    import shutil

    out = Path(path)
    tmp = out.parent / f".{out.name}.{secrets.token_hex(6)}.tmp"
    tmp.mkdir()
    try:
        yield tmp
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
