"""One line naming what is wrong, for the errors a command meets in its inputs and its surroundings.

:func:`describe` turns an exception into that line, or None for an exception that is a defect (its
traceback is then shown). The libraries' own exception types are recognised by module and name, so this
module imports nothing heavy.
"""

from __future__ import annotations

import errno
import os


def _first_line(text: str) -> str:
    for line in str(text).strip().splitlines():
        if line.strip():
            return line.strip()
    return ""


def _os_error(exc: OSError) -> str:
    where = f"{exc.filename}: " if exc.filename else ""
    reason = exc.strerror or _first_line(str(exc)) or type(exc).__name__
    hints = {
        errno.EROFS: " (a read-only file system)",
        errno.ENOSPC: " (no space left)",
        errno.EADDRINUSE: " (the port is taken by another program)",
        errno.EACCES: " (permission denied)",
    }
    if exc.errno == errno.EADDRINUSE and not exc.filename:
        return f"address already in use: {reason}"
    return f"{where}{reason}{'' if exc.errno == errno.EACCES else hints.get(exc.errno or -1, '')}"


def _database_error(exc: BaseException) -> str:
    name = type(exc).__name__
    orig = getattr(exc, "orig", None)
    detail = _first_line(str(orig if orig is not None else exc))
    if name == "NoSuchModuleError":
        return f"unsupported database URL ({detail}): use sqlite:///PATH or postgresql://USER@HOST/DB"
    if name == "ArgumentError":
        return f"malformed database URL ({detail})"
    if "file is not a database" in detail or "database disk image is malformed" in detail:
        return f"the database file is not a SQLite database or is damaged ({detail}); restore a backup"
    if name == "OperationalError" or name == "InterfaceError":
        return f"the database cannot be reached: {detail}"
    return f"database error: {detail}"


def describe(exc: BaseException) -> str | None:
    module = type(exc).__module__ or ""
    name = type(exc).__name__
    if isinstance(exc, UnicodeDecodeError):
        return f"not a UTF-8 text file ({exc.reason} at byte {exc.start})"
    if isinstance(exc, ValueError):
        return _first_line(str(exc)) or name
    if isinstance(exc, OSError) and not module.startswith(("sqlalchemy", "psycopg")):
        return _os_error(exc)
    if module.startswith(("sqlalchemy", "psycopg")) or module == "sqlite3":
        return _database_error(exc)
    if module.startswith("alembic"):
        return f"database migrations: {_first_line(str(exc))}"
    if any(c.__name__ == "BenchError" and c.__module__ == "backend.bench_device" for c in type(exc).__mro__):
        return _first_line(str(exc)) or name  # a benchmark that could not do its work says why
    if isinstance(exc, RecursionError | MemoryError):
        return f"the input is too large ({name})"
    return None


def check_writable_file(path: os.PathLike[str] | str, what: str = "output file") -> None:
    """Refuse, before any work, an output path that cannot be written: a directory, a missing or
    read-only parent, a read-only file."""
    p = os.fspath(path)
    if os.path.isdir(p):
        raise ValueError(f"{what} {p} is a directory")
    parent = os.path.dirname(os.path.abspath(p)) or "."
    if not os.path.isdir(parent):
        if os.path.exists(parent):
            raise ValueError(f"{what} {p}: {parent} is not a directory")
        return  # created by the command (mkdir -p); its own errors are reported then
    if os.path.exists(p) and not os.access(p, os.W_OK):
        raise ValueError(f"{what} {p} is not writable")
    if not os.path.exists(p) and not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {p}: directory {parent} is not writable")
