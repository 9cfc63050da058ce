"""One server per data directory, one server per station (FLT-4).

- :class:`DataDirLock`: an exclusive ``flock`` on ``<data_dir>/rehab.lock``, taken before anything else at
  start-up (before the database is opened and crash recovery marks runs interrupted). A second server on
  the same directory is refused with one line naming the directory and the holder's process id; the first
  server's runs are never touched. The kernel drops the lock when the process ends, however it ends
  (kill -9 included), so a stale lock file never blocks a restart.
- :class:`StationClaim`: the station this server serves, claimed in the database it records to: a
  session-level advisory lock on PostgreSQL (held by one connection for the server's life), an ``flock``
  beside the database file on SQLite. A second server claiming a station already served is refused.

Both raise :class:`HostBusy` (a ``ValueError``: the CLI prints it as one line and exits 2).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path
from typing import Any

LOCK_NAME = "rehab.lock"


class HostBusy(ValueError):
    """Another server holds the data directory or serves the station."""


def _flock(path: Path) -> int | None:
    """An open descriptor holding an exclusive lock on ``path``, or None if another process holds it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except OSError:
        os.close(fd)
        raise
    return fd


def _holder(path: Path) -> str:
    with contextlib.suppress(OSError, ValueError):
        text = path.read_text().strip()
        if text:
            return f" (process {text.split()[0]})"
    return ""


def _note_holder(fd: int) -> None:
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()} {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}\n".encode(), 0)


class DataDirLock:
    """The exclusive lock on a data directory; ``acquire`` before anything else, ``release`` at the end."""

    def __init__(self, data_dir: Path | str) -> None:
        self.data_dir = Path(data_dir).resolve()
        self.path = self.data_dir / LOCK_NAME
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> DataDirLock:
        if self._fd is not None:
            return self
        try:
            fd = _flock(self.path)
        except OSError as exc:
            raise HostBusy(
                f"data directory {self.data_dir}: cannot lock {LOCK_NAME}: {exc.strerror}"
            ) from None
        if fd is None:
            raise HostBusy(
                f"data directory {self.data_dir} is in use by another server{_holder(self.path)}; "
                "stop that server first or choose another --data-dir"
            )
        _note_holder(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> DataDirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class StationClaim:
    """This server's claim on its station in the database ``url`` (SQLAlchemy URL)."""

    def __init__(self, url: str, station: str) -> None:
        self.url, self.station = url, station
        self._fd: int | None = None
        self._engine: Any = None
        self._conn: Any = None

    def acquire(self) -> StationClaim:
        from sqlalchemy.engine import make_url

        u = make_url(self.url)
        if u.get_backend_name() == "sqlite":
            self._claim_sqlite(u.database)
        elif u.get_backend_name() == "postgresql":
            self._claim_postgres()
        return self

    def _busy(self) -> HostBusy:
        return HostBusy(
            f"station {self.station!r} is already served by another server on this database; "
            "give this server another REHAB_STATION or stop the other one"
        )

    def _claim_sqlite(self, database: str | None) -> None:
        if not database or database == ":memory:":
            return  # a private database: nobody else can serve its stations
        path = Path(database).resolve()
        lock = path.with_name(f"{path.name}.station-{self.station}.lock")
        try:
            fd = _flock(lock)
        except OSError as exc:
            raise HostBusy(f"station {self.station!r}: cannot lock {lock}: {exc.strerror}") from None
        if fd is None:
            raise self._busy()
        _note_holder(fd)
        self._fd = fd

    def _claim_postgres(self) -> None:
        from sqlalchemy import create_engine, text

        from sessions_db.db import normalise_url

        engine = create_engine(normalise_url(self.url), pool_size=1, max_overflow=0)
        conn = engine.connect()
        try:
            got = conn.execute(
                text(
                    "SELECT pg_try_advisory_lock(hashtextextended('rehab-station:' || current_schema() "
                    "|| ':' || :station, 0))"
                ),
                {"station": self.station},
            ).scalar()
            conn.commit()
        except Exception:
            conn.close()
            engine.dispose()
            raise
        if not got:
            conn.close()
            engine.dispose()
            raise self._busy()
        self._engine, self._conn = engine, conn

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()  # ends the database session: the advisory lock goes with it
        engine, self._engine = self._engine, None
        if engine is not None:
            engine.dispose()


def servers_using(url: str) -> list[str]:
    """The servers serving a station on the database ``url`` now, one description each (empty: none).

    A restore must not replace a database under a running server: its open connections would go on
    writing into the old file (SQLite) or fail mid-session (PostgreSQL). The stations' claims
    (:class:`StationClaim`) say who is there: a held ``flock`` beside the SQLite file, an advisory lock on
    PostgreSQL.
    """
    from sqlalchemy.engine import make_url

    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        if not u.database or u.database == ":memory:":
            return []
        path = Path(u.database).resolve()
        found = []
        for lock in sorted(path.parent.glob(f"{path.name}.station-*.lock")):
            fd = _flock(lock)
            if fd is None:
                station = lock.name[len(f"{path.name}.station-") : -len(".lock")]
                found.append(f"station {station!r}{_holder(lock)}")
            else:
                os.close(fd)  # closing the descriptor drops the lock just taken
        return found
    if u.get_backend_name() == "postgresql":
        from sqlalchemy import create_engine, text

        from sessions_db.db import normalise_url

        engine = create_engine(normalise_url(url), pool_size=1, max_overflow=0)
        try:
            with engine.connect() as conn:
                rows = conn.execute(
                    text(
                        "SELECT l.pid, a.client_addr FROM pg_locks l "
                        "JOIN pg_stat_activity a ON a.pid = l.pid "
                        "WHERE l.locktype = 'advisory' AND l.granted "
                        "AND l.database = (SELECT oid FROM pg_database WHERE datname = current_database())"
                    )
                ).all()
        finally:
            engine.dispose()
        return [f"a server (database session {pid}, from {addr or 'this host'})" for pid, addr in rows]
    return []
