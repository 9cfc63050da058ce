"""``rehab demo``: a demo data directory with three patients' history, then the server on a simulated arm."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="seed a demo clinician and three patients (weeks of simulated sessions), then serve",
        description="Seeds (once) a demo data directory: a demo clinician whose credentials are printed once "
        "and three patients of different impairment whose sessions ran through the real engine path on the "
        "simulated arm; then serves the dashboard and API on a simulated arm.",
    )
    p.add_argument("--host", default=None, help="bind address (default: settings, 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="HTTP port (default: settings, 8000)")
    p.add_argument("--data-dir", type=Path, default=None, help="demo data directory (default: ./data/demo)")
    p.add_argument("--weeks", type=int, default=4, help="weeks of history per patient (1-26, default 4)")
    p.add_argument("--seed-only", action="store_true", help="seed and print, do not start the server")
    p.add_argument("--reset", action="store_true", help="delete the demo database first and seed again")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from backend.settings import load_settings

    if not 1 <= args.weeks <= 26:
        raise ValueError(f"--weeks={args.weeks} is outside [1, 26]")
    data_dir = (args.data_dir or Path("data") / "demo").resolve()
    db_file = data_dir / "rehab.sqlite3"
    settings = load_settings(
        host=args.host,
        port=args.port,
        data_dir=data_dir,
        demo=True,
        arm="sim",
        database_url=f"sqlite:///{db_file}",
    )
    from backend import logs
    from backend.api.stop_port import check_port_free
    from backend.cli.common import check_data_dir, check_listen, open_database

    logs.configure_from(settings)
    check_port_free(settings.host, settings.stop_port)  # before seeding, not after
    if not args.seed_only:
        check_listen(settings.host, settings.port, "HTTP port")
    check_data_dir(data_dir)
    if args.reset:
        for suffix in ("", "-wal", "-shm"):
            Path(f"{db_file}{suffix}").unlink(missing_ok=True)

    from backend.demo import seed

    db = open_database(settings)
    try:
        print(f"rehab demo: data directory {data_dir}", flush=True)
        info = seed(db, weeks=args.weeks, station=settings.station)
    finally:
        db.dispose()
    if info.password is not None:
        print(f"  seeded {info.runs} sessions for {', '.join(info.patients)} (plan versions {info.versions})")
        print(
            f"  demo clinician: user {info.username!r}  password {info.password!r}  (printed only this once)"
        )
    else:
        print(
            f"  already seeded; the {info.username!r} password was printed when it was seeded "
            "(use --reset to seed again)"
        )
    base = f"http://{settings.host}:{settings.port}"
    print(f"  dashboard  {base}/\n  API docs   {base}/docs")
    if settings.viser_port:
        print(
            f"  3D view    http://{settings.host}:{settings.viser_port} (viser; the port actually used is logged)"
        )
    if args.seed_only:
        return 0
    from backend.app import create_app, run_server

    run_server(create_app(settings), settings.host, settings.port)
    return 0
