"""Maintenance of a station's database: where its schema stands, backups, restores, upgrades.

* SQLite: backups use SQLite's online backup API (``sqlite3.Connection.backup``) in one step, so the copy
  is one consistent snapshot taken while the server keeps writing (WAL readers never block writers); the
  copy is written beside its destination, checked with ``PRAGMA integrity_check`` and renamed into place,
  so a failed backup never leaves a partial file under the final name.
* PostgreSQL: ``pg_dump --format=custom`` and ``pg_restore --clean --if-exists`` (the PostgreSQL client
  tools must be installed; docs/deployment.md).
* :func:`upgrade_with_backup` is the start-up upgrade: it refuses a schema newer than this build knows and
  backs the database up before it applies a pending migration.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import sqlite3
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from alembic.script import ScriptDirectory
from sqlalchemy import Engine
from sqlalchemy.engine import make_url

from sessions_db.db import Database, alembic_config, current_revision

Progress = Callable[[int, int], None]  # (pages done, pages in all)


@dataclass(frozen=True)
class SchemaStatus:
    current: str | None  # None: an empty database (no migration applied)
    head: str
    known: bool  # the current revision is one of this build's

    @property
    def pending(self) -> bool:
        return self.known and self.current != self.head

    @property
    def newer(self) -> bool:
        return not self.known


def schema_status(engine: Engine) -> SchemaStatus:
    script = ScriptDirectory.from_config(alembic_config())
    head = script.get_current_head()
    assert head is not None
    current = current_revision(engine)
    known = current is None or current in {r.revision for r in script.walk_revisions()}
    return SchemaStatus(current, head, known)


def refuse_newer(status: SchemaStatus) -> None:
    if status.newer:
        raise ValueError(
            f"the database's schema revision {status.current!r} is newer than this rehab-pam knows "
            f"(latest {status.head!r}): install the rehab-pam version that wrote it, or restore a backup"
        )


def sqlite_file(url: str) -> Path | None:
    """The database file of a SQLite URL (None: not SQLite, or in memory)."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return None
    if not parsed.database or parsed.database == ":memory:" or "mode=memory" in url:
        return None
    return Path(parsed.database)


def default_backup_path(directory: Path, url: str, label: str = "") -> Path:
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")
    suffix = ".sqlite3" if sqlite_file(url) is not None else ".pgdump"
    return directory / f"rehab-{stamp}{'-' + label if label else ''}{suffix}"


def _integrity(conn: sqlite3.Connection) -> str:
    rows = conn.execute("PRAGMA integrity_check").fetchall()
    return "ok" if rows == [("ok",)] else "; ".join(str(r[0]) for r in rows[:3])


def _open_existing(path: Path) -> sqlite3.Connection:
    if not path.is_file():
        raise ValueError(f"{path} is not a database file")
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        conn.execute("SELECT count(*) FROM sqlite_master").fetchall()
    except sqlite3.DatabaseError as exc:
        conn.close()
        raise ValueError(f"{path} is not a SQLite database or is damaged ({exc})") from None
    return conn


def backup_sqlite(source: Path, dest: Path, progress: Progress | None = None) -> Path:
    """Copy the live database ``source`` to ``dest`` (which must not exist) as one consistent snapshot."""
    if dest.exists():
        raise ValueError(f"backup file {dest} exists; not overwritten")
    dest.parent.mkdir(parents=True, exist_ok=True)
    partial = dest.with_name(dest.name + ".partial")
    partial.unlink(missing_ok=True)
    src = _open_existing(source)
    try:
        out = sqlite3.connect(partial)
        try:
            # one step (pages=-1): a step-wise copy restarts whenever the server commits in between
            src.backup(
                out,
                pages=-1,
                progress=(lambda _s, left, total: progress(total - left, total)) if progress else None,
            )
            out.execute("PRAGMA journal_mode=DELETE")  # a self-contained file, no -wal beside it
            verdict = _integrity(out)
        finally:
            out.close()
    finally:
        src.close()
    if verdict != "ok":
        partial.unlink(missing_ok=True)
        raise ValueError(f"the backup of {source} failed its integrity check: {verdict}")
    with open(partial, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(partial, dest)
    return dest


def restore_sqlite(backup: Path, target: Path, progress: Progress | None = None) -> None:
    """Replace the database ``target`` with the contents of ``backup`` (checked first: a SQLite database
    passing ``integrity_check`` whose schema this build knows). The server must be stopped."""
    src = _open_existing(backup)
    try:
        verdict = _integrity(src)
        if verdict != "ok":
            raise ValueError(f"backup {backup} fails its integrity check: {verdict}")
        tables = {r[0] for r in src.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "alembic_version" not in tables:
            raise ValueError(f"{backup} is not a rehab-pam database (no schema revision)")
        (rev,) = src.execute("SELECT version_num FROM alembic_version").fetchone() or (None,)
        script = ScriptDirectory.from_config(alembic_config())
        if rev not in {r.revision for r in script.walk_revisions()}:
            raise ValueError(
                f"backup {backup} has schema revision {rev!r}, newer than this rehab-pam knows "
                f"(latest {script.get_current_head()!r})"
            )
        target.parent.mkdir(parents=True, exist_ok=True)
        out = sqlite3.connect(target)
        try:
            src.backup(
                out,
                pages=-1,
                progress=(lambda _s, left, total: progress(total - left, total)) if progress else None,
            )
            verdict = _integrity(out)
        finally:
            out.close()
    finally:
        src.close()
    if verdict != "ok":
        raise ValueError(f"the restored database {target} fails its integrity check: {verdict}")


def _libpq_url(url: str) -> str:
    """The URL as PostgreSQL's own tools take it (no SQLAlchemy driver name)."""
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


def _pg_tool(name: str) -> str:
    tool = shutil.which(name)
    if tool is None:
        raise ValueError(
            f"{name} is not installed: install the PostgreSQL client tools (docs/deployment.md, Backups)"
        )
    return tool


def backup_postgres(url: str, dest: Path) -> Path:
    if dest.exists():
        raise ValueError(f"backup file {dest} exists; not overwritten")
    dest.parent.mkdir(parents=True, exist_ok=True)
    partial = dest.with_name(dest.name + ".partial")
    done = subprocess.run(
        [_pg_tool("pg_dump"), "--format=custom", "--file", str(partial), "--dbname", _libpq_url(url)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        partial.unlink(missing_ok=True)
        raise ValueError(f"pg_dump failed: {(done.stderr.strip().splitlines() or ['?'])[-1]}")
    os.replace(partial, dest)
    return dest


def restore_postgres(backup: Path, url: str) -> None:
    if not backup.is_file():
        raise ValueError(f"{backup} is not a backup file")
    done = subprocess.run(
        [
            _pg_tool("pg_restore"),
            "--clean",
            "--if-exists",
            "--no-owner",
            "--single-transaction",
            "--dbname",
            _libpq_url(url),
            str(backup),
        ],  # fmt: skip
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        raise ValueError(f"pg_restore failed: {(done.stderr.strip().splitlines() or ['?'])[-1]}")


def backup(url: str, dest: Path, progress: Progress | None = None) -> Path:
    path = sqlite_file(url)
    if path is not None:
        return backup_sqlite(path, dest, progress)
    if make_url(url).get_backend_name() == "postgresql":
        return backup_postgres(url, dest)
    raise ValueError(f"no backup for a {make_url(url).get_backend_name()} database held in memory")


def upgrade_with_backup(db: Database, backups: Path) -> tuple[SchemaStatus, Path | None]:
    """The start-up upgrade: refuse a newer schema; back up, then migrate, when a migration is pending on
    a database that holds data. Returns the status before and the backup made (None: none needed)."""
    status = schema_status(db.engine)
    refuse_newer(status)
    made = None
    if status.pending and status.current is not None:
        path = sqlite_file(db.url)
        if path is not None or shutil.which("pg_dump") is not None:
            made = backup(db.url, default_backup_path(backups, db.url, f"before-{status.head}"))
    if status.pending:
        db.upgrade()
    return status, made
