"""Database engine, connection pragmas, migrations at start-up and the two session factories.

SQLite (default, one file under the data directory) runs in WAL mode with ``synchronous=FULL`` (a
committed clinical record survives a power cut or a ``kill -9``), foreign keys on and a busy timeout.
Write transactions start with ``BEGIN IMMEDIATE`` so that two writers queue on the busy timeout instead
of failing on a read-to-write lock upgrade; read transactions stay deferred and never block writers (WAL).

PostgreSQL (``postgresql://`` or ``postgresql+psycopg://``, psycopg 3) is used as is; several stations can
share one database, and the start-up migration holds an advisory lock so that they do not race.
"""

from __future__ import annotations

import contextlib
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
SQLITE_BUSY_TIMEOUT_MS = 5000
_PG_MIGRATION_LOCK = 0x5245_4841  # "REHA"
# Connections kept open: enough for the requests in flight at once (the server's threadpool, the
# writer thread). SQLAlchemy's default (5 + 10 overflow) closed and reopened an overflow connection,
# with its four PRAGMAs, on most requests once 8 clients read at once: ~0.7 ms of CPU per request.
POOL = {"pool_size": 16, "max_overflow": 16}


def normalise_url(url: str) -> str:
    """Use the psycopg 3 driver for plain ``postgresql://`` URLs."""
    if url.startswith("postgresql://") or url.startswith("postgres://"):
        return "postgresql+psycopg://" + url.split("://", 1)[1]
    return url


def make_engine(url: str, **kwargs: Any) -> Engine:
    url = normalise_url(url)
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False}, **{**POOL, **kwargs})
        _sqlite_events(engine)
        return engine
    return create_engine(url, pool_pre_ping=True, **{**POOL, **kwargs})


def _sqlite_events(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # we emit BEGIN ourselves (below)
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=FULL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        immediate = conn.get_execution_options().get("sqlite_immediate", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")


def alembic_config() -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


@contextlib.contextmanager
def _migrating(engine: Engine) -> Iterator[Any]:
    """One transaction for the migrations. On SQLite the foreign keys are off meanwhile (a migration that
    copies a referenced table would otherwise fail or cascade: SQLite's procedure for changing a table)
    and checked, whole, before the commit; a violation rolls everything back."""
    with engine.connect() as conn:
        sqlite_conn = conn.connection.dbapi_connection if conn.dialect.name == "sqlite" else None
        if sqlite_conn is not None:
            sqlite_conn.execute("PRAGMA foreign_keys=OFF")  # outside a transaction: it takes effect
        try:
            with conn.begin():
                yield conn
                if sqlite_conn is not None:
                    bad = conn.exec_driver_sql("PRAGMA foreign_key_check").all()
                    if bad:
                        raise RuntimeError(
                            f"the migration would leave {len(bad)} broken reference(s): {bad[:3]}"
                        )
        finally:
            if sqlite_conn is not None:
                sqlite_conn.execute("PRAGMA foreign_keys=ON")


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Apply the migrations up to ``revision`` (start-up runs this to ``head``)."""
    cfg = alembic_config()
    with _migrating(engine) as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)


def downgrade(engine: Engine, revision: str = "base") -> None:
    cfg = alembic_config()
    with _migrating(engine) as conn:
        cfg.attributes["connection"] = conn
        command.downgrade(cfg, revision)


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def head_revision() -> str | None:
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


class DataVersion(NamedTuple):
    """Where a SQLite database stands, for a cache of reads; both numbers are read together.

    ``commits`` (``PRAGMA data_version``) moves on every commit by any other connection or process,
    telemetry included. ``records`` (``record_generation.n``, migration 0002) moves on every change to a
    clinical record and not on telemetry, logins or a run's running sample count: a read that shows
    none of those three stays valid while it stays put."""

    commits: int
    records: int


class Database:
    """The engine and its session factories. ``write_session()`` for transactions that change data."""

    def __init__(self, url: str, **engine_kwargs: Any) -> None:
        self.url = normalise_url(url)
        self.engine = make_engine(self.url, **engine_kwargs)
        self.dialect = self.engine.dialect.name
        self._read = sessionmaker(self.engine, expire_on_commit=False)
        self._write = sessionmaker(
            self.engine.execution_options(sqlite_immediate=True), expire_on_commit=False
        )
        self._version_conn: sqlite3.Connection | None = None
        self._version: DataVersion | None = None
        self._version_lock = threading.Lock()
        database = make_url(self.url).database if self.dialect == "sqlite" else None
        # a file, not an in-memory database (each of whose connections is a database of its own)
        self._version_file = (
            database if database and database != ":memory:" and "mode=memory" not in self.url else None
        )

    def upgrade(self) -> None:
        upgrade(self.engine)

    def sqlite_path(self) -> Path | None:
        """The SQLite file (None: PostgreSQL or an in-memory database)."""
        return Path(self._version_file) if self._version_file else None

    def read_session(self) -> Session:
        return self._read()

    def write_session(self) -> Session:
        return self._write()

    @contextlib.contextmanager
    def transaction(self) -> Iterator[Session]:
        """One write transaction: commit on success, roll back on any exception."""
        with self._write() as session, session.begin():
            yield session

    def data_version(self) -> DataVersion | None:
        """Where the database stands, for a cache of reads (``DataVersion``), read on a connection of its
        own that never writes (~8 µs while nothing was committed, ~45 µs after a commit). None where
        there is no such number: PostgreSQL (other stations commit without telling this one), in-memory
        SQLite. A failure to read it is None too (the caller then reads the database itself, which
        reports the failure), and the next call opens a fresh connection."""
        if self._version_file is None:
            return None
        with self._version_lock:
            try:
                if self._version_conn is None:
                    self._version_conn = sqlite3.connect(self._version_file, check_same_thread=False)
                    self._version = None
                # Each statement runs to its end (fetchall): a statement left open would hold a read
                # snapshot, and with it every WAL checkpoint.
                commits = int(self._version_conn.execute("PRAGMA data_version").fetchall()[0][0])
                if self._version is None or self._version.commits != commits:
                    # Read after the commit count: a commit in between moves that count again at the
                    # next call, so a generation is never kept past a change.
                    rows = self._version_conn.execute("SELECT n FROM record_generation").fetchall()
                    self._version = DataVersion(commits, int(rows[0][0]))
                return self._version
            except (sqlite3.Error, IndexError):
                if self._version_conn is not None:
                    self._version_conn.close()
                self._version_conn = None
                return None

    def ping(self) -> None:
        """Raise unless the database answers: the data version's query on SQLite (no pool checkout, no
        transaction); ``SELECT 1`` elsewhere, and where that query failed."""
        if self.data_version() is None:
            with self.engine.connect() as conn:
                conn.execute(text("SELECT 1"))

    def dispose(self) -> None:
        with self._version_lock:
            if self._version_conn is not None:
                self._version_conn.close()
                self._version_conn = None
        self.engine.dispose()
