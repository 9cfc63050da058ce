"""What the administration commands share: the settings, the database and its start-up upgrade."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger("rehab.cli")


def add_settings_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, help="TOML or JSON settings file (or REHAB_CONFIG)")
    p.add_argument(
        "--data-dir", type=Path, default=None, help="data directory (SQLite database; default ./data)"
    )
    p.add_argument(
        "--database-url", default=None, help="SQLAlchemy URL (default: the data directory's SQLite)"
    )


def settings_from(args: argparse.Namespace) -> Any:
    from backend.settings import load_settings

    return load_settings(args.config, data_dir=args.data_dir, database_url=args.database_url)


def check_data_dir(data_dir: Path) -> None:
    """Refuse a data directory that is a file, or that cannot be created or written."""
    import tempfile

    if data_dir.exists() and not data_dir.is_dir():
        raise ValueError(f"data directory {data_dir} is not a directory")
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=data_dir):
            pass
    except OSError as exc:
        raise ValueError(f"data directory {data_dir} is not writable: {exc.strerror or exc}") from None


def open_database(settings: Any, *, upgrade: bool = True) -> Any:
    """The settings' database, reachable and at this build's schema (a pending migration is applied as at
    start-up, after a backup), or a ValueError naming what is wrong."""
    from sessions_db.db import Database
    from sessions_db.maintenance import refuse_newer, schema_status, sqlite_file, upgrade_with_backup

    url = settings.sqlalchemy_url()
    if sqlite_file(url) is not None:
        check_data_dir(sqlite_file(url).parent)
    db = Database(url)
    try:
        db.ping()
        if upgrade:
            status, made = upgrade_with_backup(db, settings.backups())
            if status.pending:
                where = f"; backup {made}" if made else ""
                if made is None and status.current is not None:
                    where = "; no backup taken (pg_dump not installed)"
                    log.warning("database upgraded without a backup: pg_dump is not installed")
                log.info("database upgraded from %s to %s%s", status.current or "empty", status.head, where)
        else:
            refuse_newer(schema_status(db.engine))
    except BaseException:
        db.dispose()
        raise
    return db
