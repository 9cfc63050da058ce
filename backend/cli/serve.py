"""``rehab serve``: the API server with the live engine (uvicorn)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "serve",
        help="run the server (API, live engine, 3D view)",
        description="Run the API server with the live engine. Settings: REHAB_* environment "
        "variables, an optional --config file, and these flags (flags win).",
    )
    p.add_argument("--config", type=Path, default=None, help="TOML or JSON settings file")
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
    from backend.api.stop_port import check_port_free
    from backend.app import create_app, run_server

    check_port_free(settings.host, settings.stop_port)
    if settings.arm.startswith("udp://"):  # FLT-4: one host per device, refused here in one line
        from backend.arms.network import check_device_free

        dev_host, _, dev_port = settings.arm[len("udp://") :].rpartition(":")
        check_device_free(dev_host.strip("[]"), int(dev_port))

    app = create_app(settings, clinical=not args.no_clinical)
    run_server(app, settings.host, settings.port, log_level="info", access_log=not args.no_access_log)
    return 0
