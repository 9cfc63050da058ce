"""What the administration commands share: the settings, the database and its start-up upgrade."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any


def add_settings_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, help="TOML or JSON settings file (or REHAB_CONFIG)")
    p.add_argument(
        "--data-dir", type=Path, default=None, help="data directory (SQLite database; default ./data)"
    )
    p.add_argument(
        "--database-url", default=None, help="SQLAlchemy URL (default: the data directory's SQLite)"
    )


def settings_from(args: argparse.Namespace) -> Any:
    """The settings as the server reads them (flags > environment > config file), and their logging."""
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


def open_database(settings: Any, *, upgrade: bool = True, report: Callable[[str], None] | None = None) -> Any:
    """The settings' database, reachable and at this build's schema (a pending migration is applied as at
    start-up, after a backup), or a ValueError naming what is wrong. ``report`` gets the line saying what
    the upgrade did (default: the ``rehab.cli`` log at INFO)."""
    import logging

    from sessions_db.db import Database
    from sessions_db.maintenance import refuse_newer, schema_status, sqlite_file, upgrade_with_backup

    log = logging.getLogger("rehab.cli")
    url = settings.sqlalchemy_url()
    db_file = sqlite_file(url)
    if db_file is not None:
        check_data_dir(db_file.parent)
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
                line = (
                    f"database created at schema {status.head}"
                    if status.current is None
                    else f"database upgraded from {status.current} to {status.head}{where}"
                )
                (report or log.info)(line)
        else:
            refuse_newer(schema_status(db.engine))
    except BaseException:
        db.dispose()
        raise
    return db


def check_listen(host: str, port: int, what: str) -> None:
    """Refuse a fixed port that this host cannot listen on (taken, or an address not of this host)."""
    import socket

    if port <= 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise ValueError(f"{what}: bind address {host!r} cannot be resolved ({exc.strerror})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds it
        try:
            s.bind(addr)
        except OSError as exc:
            taken = " (taken by another program)" if exc.errno == 98 else ""
            raise ValueError(f"{what} {port} on {host}: cannot listen: {exc.strerror}{taken}") from None


def check_arm(arm: str) -> None:
    """A networked device's host must resolve before the engine starts."""
    import socket

    if not arm.startswith("udp://"):
        return
    host, _, port = arm[len("udp://") :].rpartition(":")
    try:
        socket.getaddrinfo(host.strip("[]"), int(port), type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ValueError(f"arm {arm}: device host {host!r} cannot be resolved ({exc.strerror})") from None


def preflight(settings: Any, *, clinical: bool = True) -> None:
    """What ``rehab serve`` and ``rehab demo`` check before anything starts, each failure one line: the
    ports, the device's address, the data directory, the database (reachable, a known schema, migrated
    after a backup when ``auto_upgrade``)."""
    from backend.api.stop_port import check_port_free

    check_port_free(settings.host, settings.stop_port)
    check_listen(settings.host, settings.port, "HTTP port")
    check_arm(settings.arm)
    check_data_dir(Path(settings.data_dir))
    if not clinical:
        return
    from sessions_db.maintenance import schema_status

    db = open_database(settings, upgrade=settings.auto_upgrade)
    try:
        status = schema_status(db.engine)
        if status.pending:
            raise ValueError(
                f"the database is at schema {status.current or '(empty)'}, this build needs {status.head}: "
                "run `rehab db upgrade` (auto_upgrade is off)"
            )
    finally:
        db.dispose()
