"""``rehab serve``: the API server with the live engine (uvicorn)."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "serve",
        help="run the server (API, live engine, 3D view)",
        description="Run the API server with the live engine. Settings, highest first: these flags, "
        "REHAB_* environment variables, the --config file, the defaults (`rehab config sample` lists them). "
        "Before anything starts, the ports, the data directory and the database are checked (one line and "
        "exit code 2 naming what is wrong), and pending migrations are applied after a backup.",
    )
    p.add_argument("--config", type=Path, default=None, help="TOML or JSON settings file (or REHAB_CONFIG)")
    p.add_argument("--host", default=None, help="HTTP bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="HTTP port (default 8000)")
    p.add_argument("--arm", default=None, help="'sim' or 'udp://HOST:PORT'")
    p.add_argument(
        "--rate", dest="control_rate_hz", type=int, default=None, help="control rate [Hz], 100-2000"
    )
    p.add_argument("--viser-port", type=int, default=None, help="viser port (0: no 3D view)")
    p.add_argument(
        "--stop-port", type=int, default=None, help="e-stop port (0: any free port, the default; -1: off)"
    )
    p.add_argument(
        "--data-dir", type=Path, default=None, help="data directory (SQLite database; default ./data)"
    )
    p.add_argument("--no-clinical", action="store_true", help="engine endpoints only (no database)")
    p.add_argument("--no-access-log", action="store_true", help="no per-request log lines (benchmarks)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from backend.settings import load_settings

    settings = load_settings(
        args.config,
        host=args.host,
        port=args.port,
        arm=args.arm,
        control_rate_hz=args.control_rate_hz,
        viser_port=args.viser_port,
        stop_port=args.stop_port,
        data_dir=args.data_dir,
    )
    from backend import logs
    from backend.cli.common import check_data_dir, preflight
    from backend.host_lock import DataDirLock, StationClaim

    logs.configure_from(settings)
    clinical = not args.no_clinical
    # one server per data directory, taken before anything else the app does (crash recovery included):
    # a second server is refused here, in one line, without touching the first one's runs (FLT-4)
    with contextlib.ExitStack() as locks:
        held: tuple[object, ...] = ()
        if clinical:
            check_data_dir(Path(settings.data_dir))  # a file, read-only: one line before the lock's own
            data_lock = locks.enter_context(DataDirLock(settings.data_dir))
        # ports, device, database: only once this server owns the data directory
        preflight(settings, clinical=clinical)
        if settings.arm.startswith("udp://"):  # FLT-4: one host per device, refused here in one line
            from backend.arms.network import check_device_free

            dev_host, _, dev_port = settings.arm[len("udp://") :].rpartition(":")
            check_device_free(dev_host.strip("[]"), int(dev_port))
        if clinical:  # the station, once the database is known to answer
            claim = StationClaim(settings.sqlalchemy_url(), settings.station).acquire()
            locks.callback(claim.release)
            held = (data_lock, claim)
        from backend.app import create_app, run_server

        app = create_app(settings, clinical=clinical, host_locks=held)
        run_server(app, settings.host, settings.port, access_log=not args.no_access_log)
    return 0
