"""``rehab bench [core|loop|api]``: benchmarks that print figures (never timed unit tests)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "bench",
        help="benchmarks: core (control_core), loop (live engine), api (REST), robust (plant population)",
        description="Print benchmark figures; --json writes them to a file.",
    )
    p.add_argument(
        "which", nargs="?", default="core", choices=["core", "loop", "api", "robust"], help="what to measure"
    )
    p.add_argument("--json", dest="json_path", default=None, help="write the figures to this JSON file")
    p.add_argument("--seconds", type=float, default=10.0, help="duration for 'loop' (default 10 s)")
    p.add_argument("--full", action="store_true", help="core: the full sizes (600 s run, 1,000 plants)")
    p.add_argument(
        "--rps",
        type=float,
        default=None,
        help="loop, api: the API load [requests/s] (defaults: loop 600, api 500, the target loads; "
        "a lower rate compares two builds on a machine too slow to serve the target)",
    )
    p.add_argument(
        "--trials",
        type=int,
        default=None,
        help="loop: stop figures per stop path; a trial that gives none is tried again, up to 2 attempts "
        "per figure (default 1000 for >= 600 s, else 100)",
    )
    p.add_argument("--plants", type=int, default=200, help="robust: how many plants (default 200)")
    p.add_argument("--seed", type=int, default=0, help="robust: the population's seed (default 0)")
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="robust: an existing dask scheduler (default: a local cluster)",
    )
    p.add_argument("--workers", type=int, default=2, help="robust: local cluster processes (default 2)")
    p.add_argument("--short", action="store_true", help="robust: leave out the 1,000-cycle run")
    p.add_argument(
        "--named", action="store_true", help="robust: the named plants, shipped controller against calibrated"
    )
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.rps is not None and not 10.0 <= args.rps <= 5000.0:
        raise ValueError(f"--rps={args.rps} is outside [10, 5000] requests/s")
    if args.which == "core":
        from backend import bench_core

        bench_core.run(args.json_path, full=args.full)
    elif args.which == "loop":
        if not 1.0 <= args.seconds <= 3600.0:
            raise ValueError(f"--seconds={args.seconds} is outside [1, 3600]")
        from backend import bench_loop

        bench_loop.run(args.seconds, args.json_path, trials=args.trials, rps=args.rps or 600.0)
    elif args.which == "robust":
        from backend import bench_robust

        if args.named:
            bench_robust.run_named(args.json_path, args.scheduler, args.workers)
        else:
            bench_robust.run(
                args.plants, args.seed, args.json_path, args.scheduler, args.workers, long_run=not args.short
            )
    else:
        from backend import bench_api

        bench_api.run(args.json_path, rate=args.rps or bench_api.RATE)
    return 0
