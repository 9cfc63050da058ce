"""``rehab db upgrade|current|history|backup|restore``: the database's schema (Alembic) and its backups.

SQLite backups use SQLite's online backup API: safe while the server runs and writes. PostgreSQL backups
call ``pg_dump``/``pg_restore`` (the PostgreSQL client tools). See docs/deployment.md.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import Any

from backend.cli.common import add_settings_options, open_database, settings_from


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "db",
        help="database schema (upgrade, current, history) and backups (backup, restore)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    up = actions.add_parser("upgrade", help="apply pending migrations (a backup first)")
    add_settings_options(up)
    up.add_argument("--no-backup", action="store_true", help="do not back up before migrating")
    up.add_argument(
        "--sql", action="store_true", help="print the migrations' SQL instead of applying them (offline)"
    )
    up.set_defaults(handler=run_upgrade)
    cur = actions.add_parser("current", help="the database's schema revision and this build's latest")
    add_settings_options(cur)
    cur.set_defaults(handler=run_current)
    hist = actions.add_parser("history", help="the migrations this build knows, the applied ones marked")
    add_settings_options(hist)
    hist.set_defaults(handler=run_history)
    bk = actions.add_parser("backup", help="an online backup of the database")
    add_settings_options(bk)
    bk.add_argument(
        "--out", type=Path, default=None, help="backup file (default: BACKUP_DIR/rehab-TIMESTAMP.sqlite3)"
    )
    bk.set_defaults(handler=run_backup)
    rs = actions.add_parser("restore", help="replace the database by a backup (stop the server first)")
    add_settings_options(rs)
    rs.add_argument("backup", type=Path, help="a file written by `rehab db backup`")
    rs.add_argument("--yes", action="store_true", help="confirm: the database's contents are replaced")
    rs.set_defaults(handler=run_restore)


def run_upgrade(args: argparse.Namespace) -> int:
    settings = settings_from(args)
    if args.sql:
        from alembic import command

        from sessions_db.db import alembic_config, normalise_url

        cfg = alembic_config()
        cfg.set_main_option("sqlalchemy.url", normalise_url(settings.sqlalchemy_url()))
        command.upgrade(cfg, "head", sql=True)
        return 0
    from sessions_db.db import Database
    from sessions_db.maintenance import refuse_newer, schema_status

    db = Database(settings.sqlalchemy_url())
    try:
        db.ping()
        status = schema_status(db.engine)
        refuse_newer(status)
        if not status.pending:
            print(f"database at {status.head}: up to date")
            return 0
        made = None
        if not args.no_backup and status.current is not None:
            made = _backup(settings, None, label=f"before-{status.head}")
        db.upgrade()
        print(f"database upgraded from {status.current or 'empty'} to {status.head}")
        if made is not None:
            print(f"  backup before the upgrade: {made}")
    finally:
        db.dispose()
    return 0


def run_current(args: argparse.Namespace) -> int:
    from sessions_db.maintenance import schema_status

    settings = settings_from(args)
    db = open_database(settings, upgrade=False)
    try:
        s = schema_status(db.engine)
    finally:
        db.dispose()
    state = "up to date" if not s.pending else "migrations pending: rehab db upgrade"
    print(f"current {s.current or '(empty database)'}  latest {s.head}  ({state})")
    return 0


def run_history(args: argparse.Namespace) -> int:
    from alembic.script import ScriptDirectory

    from sessions_db.db import alembic_config
    from sessions_db.maintenance import schema_status

    settings = settings_from(args)
    db = open_database(settings, upgrade=False)
    try:
        current = schema_status(db.engine).current
    finally:
        db.dispose()
    script = ScriptDirectory.from_config(alembic_config())
    for rev in reversed(list(script.walk_revisions())):
        doc = (rev.doc or "").strip().splitlines()[0] if rev.doc else ""
        mark = "  <- current" if rev.revision == current else ""
        print(f"{rev.revision}  {doc}{mark}")
    return 0


def _backup(settings: object, out: Path | None, label: str = "") -> Path:
    from sessions_db.maintenance import backup, default_backup_path

    url = settings.sqlalchemy_url()  # type: ignore[attr-defined]
    dest = out or default_backup_path(settings.backups(), url, label)  # type: ignore[attr-defined]
    from backend.cli.failures import check_writable_file

    check_writable_file(dest, "backup file")
    return backup(url, dest)


def run_backup(args: argparse.Namespace) -> int:
    settings = settings_from(args)
    db = open_database(settings, upgrade=False)
    db.dispose()
    dest = _backup(settings, args.out)
    print(f"wrote {dest} ({dest.stat().st_size:,} bytes, integrity_check ok)")
    return 0


def run_restore(args: argparse.Namespace) -> int:
    from sessions_db.maintenance import restore_postgres, sqlite_file

    settings = settings_from(args)
    url = settings.sqlalchemy_url()
    if not args.yes:
        raise ValueError("restore replaces every record of the database by the backup's: add --yes")
    if not args.backup.is_file():
        raise ValueError(f"backup {args.backup} is not a file")
    from backend.host_lock import DataDirLock, HostBusy, servers_using

    target = sqlite_file(url)
    # a server starting on this data directory mid-restore would open the half-written file: hold the
    # directory (refused at once if a server holds it now), then look for servers elsewhere on the database
    in_data_dir = target is not None and target.parent.resolve() == settings.data_dir.resolve()
    with DataDirLock(settings.data_dir) if in_data_dir else contextlib.nullcontext():
        busy = servers_using(url)
        if busy:
            raise HostBusy(
                f"the database is in use by {', '.join(busy)}: stop every server on it before restoring"
            )
        if target is None:
            restore_postgres(args.backup, url)
            print(f"restored {args.backup} into the PostgreSQL database")
            return 0
        return _restore_sqlite(args, settings, target)


def _restore_sqlite(args: argparse.Namespace, settings: Any, target: Path) -> int:
    from sessions_db.maintenance import restore_sqlite

    saved = None
    if target.exists() and target.stat().st_size > 0:
        try:
            saved = _backup(settings, None, label="before-restore")
        except ValueError:  # a damaged database: kept aside as it is, the backup restored into a new file
            saved = target.with_name(f"{target.name}.damaged")
            if saved.exists():
                raise ValueError(f"{saved} exists: move it away first") from None
            target.rename(saved)
            for suffix in ("-wal", "-shm"):
                Path(f"{target}{suffix}").unlink(missing_ok=True)
    restore_sqlite(args.backup, target)
    print(f"restored {args.backup} into {target} (integrity_check ok)")
    if saved is not None:
        print(f"  the database before the restore: {saved}")
    sys.stdout.flush()
    return 0
