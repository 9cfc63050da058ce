"""``rehab bench [core|loop|api|cli|robust|sessions|faults]``: benchmarks that print figures (never timed
unit tests)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "bench",
        help="benchmarks: core (control_core), loop (live engine), api (REST), cli (start-up), robust (plant "
        "population), sessions (whole sessions and how they ended), faults (injected faults and their trips)",
        description="Print benchmark figures; --json writes them to a file.",
    )
    p.add_argument(
        "which",
        nargs="?",
        default="core",
        choices=["core", "loop", "api", "cli", "robust", "sessions", "faults"],
        help="what to measure",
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
    p.add_argument(
        "--arm",
        default="sim",
        choices=["sim", "udp"],
        help="sessions, faults: the simulated arm, or a device emulator the bench starts on loopback and "
        "stops (udp; sessions then run through the clinical API, as a clinic starts them); loop runs on "
        "the simulated arm",
    )
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="sessions: how many sessions (default 10); faults: injections of each kind (default 10)",
    )
    p.add_argument(
        "--minutes", type=float, default=10.0, help="sessions: each session's length [min] (default 10)"
    )
    p.add_argument("--no-progress", action="store_true", help="sessions, faults: no progress bar on stderr")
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
    if args.json_path is not None:
        from backend.cli.failures import check_writable_file

        check_writable_file(args.json_path, "--json file")  # before the benchmark, not after it
    if args.rps is not None and not 10.0 <= args.rps <= 5000.0:
        raise ValueError(f"--rps={args.rps} is outside [10, 5000] requests/s")
    if args.arm == "udp" and args.which == "loop":
        # its stop trials start hundreds of demo plans (POST /api/engine/demo-run), which the engine starts
        # on the simulated arm only; sessions on a networked device go through the clinical API
        raise ValueError(
            "--arm udp: 'bench loop' runs demo plans, which the engine starts on the simulated arm only; "
            "use 'bench sessions --arm udp' (whole sessions through the clinical API) or "
            "'bench faults --arm udp' for the device link"
        )
    if args.which == "sessions":
        from backend.bench_sessions import check_options

        check_options(args.runs if args.runs is not None else 10, args.minutes)
    if args.which == "faults":
        from backend.bench_faults import check_runs

        check_runs(args.runs if args.runs is not None else 10)
    starts = {
        "core": "bench core: control_core's kernels (compiles them first when the cache is cold)",
        "loop": f"bench loop: a 10 s platform probe, then {args.seconds:g} s of sessions beside an API load, "
        "then the stop trials",
        "api": "bench api: a server on the simulated arm, then the REST load",
        "cli": "bench cli: rehab --help and --version in fresh interpreters",
        "robust": "bench robust: the plant population",
        "sessions": f"bench sessions: {args.runs or 10} sessions of {args.minutes:g} min on the {args.arm} arm "
        "beside the API load",
        "faults": f"bench faults: each fault kind {args.runs or 10} times on the {args.arm} arm",
    }
    print(starts[args.which] + " ...", flush=True)
    if args.which == "core":
        from backend import bench_core

        bench_core.run(args.json_path, full=args.full)
    elif args.which == "loop":
        if not 1.0 <= args.seconds <= 3600.0:
            raise ValueError(f"--seconds={args.seconds} is outside [1, 3600]")
        from backend import bench_loop

        bench_loop.run(args.seconds, args.json_path, trials=args.trials, rps=args.rps or 600.0, arm=args.arm)
    elif args.which == "sessions":
        from backend import bench_sessions

        bench_sessions.run(
            args.runs if args.runs is not None else 10,
            args.minutes,
            args.json_path,
            arm=args.arm,
            rps=args.rps or 600.0,
            progress=not args.no_progress,
        )
    elif args.which == "faults":
        from backend import bench_faults

        bench_faults.run(
            args.runs if args.runs is not None else 10,
            args.json_path,
            arm=args.arm,
            progress=not args.no_progress,
        )
    elif args.which == "robust":
        from backend import bench_robust

        if args.named:
            bench_robust.run_named(args.json_path, args.scheduler, args.workers)
        else:
            bench_robust.run(
                args.plants, args.seed, args.json_path, args.scheduler, args.workers, long_run=not args.short
            )
    elif args.which == "cli":
        run_cli(args.json_path)
    else:
        from backend import bench_api

        bench_api.run(args.json_path, rate=args.rps or bench_api.RATE)
    return 0


CLI_TARGET_S = 0.3  # `rehab --help`
CLI_RUNS = 15


def run_cli(json_path: str | None) -> dict[str, float]:
    """``rehab --help`` and ``rehab --version``, each in a fresh interpreter, beside ``python -c pass``
    (the interpreter's own start-up on this host, measured in the same run)."""
    import json
    import statistics
    import subprocess
    import sys
    import time
    from pathlib import Path

    if json_path is not None:
        from backend.cli.failures import check_writable_file

        check_writable_file(json_path, "--json file")

    def timed(argv: list[str]) -> list[float]:
        out = []
        for _ in range(CLI_RUNS):
            t0 = time.perf_counter()
            subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
            out.append(time.perf_counter() - t0)
        return out

    cmd = [sys.executable, "-m", "backend.cli"]
    runs = {
        "python_startup": timed([sys.executable, "-c", "pass"]),
        "help": timed([*cmd, "--help"]),
        "version": timed([*cmd, "--version"]),
        "serve_help": timed([*cmd, "serve", "--help"]),
    }
    figures: dict[str, float] = {}
    for name, values in runs.items():
        figures[f"{name}_median_s"] = statistics.median(values)
        figures[f"{name}_min_s"] = min(values)
    for name in ("help", "version", "serve_help", "python_startup"):
        print(
            f"rehab {name.replace('_', ' '):16s} median {figures[name + '_median_s'] * 1e3:7.1f} ms  "
            f"min {figures[name + '_min_s'] * 1e3:7.1f} ms  ({CLI_RUNS} runs)"
        )
    verdict = "meets" if figures["help_median_s"] < CLI_TARGET_S else "misses"
    print(f"--help {verdict} the {CLI_TARGET_S * 1e3:.0f} ms target (median; python itself "
          f"{figures['python_startup_median_s'] * 1e3:.0f} ms)")  # fmt: skip
    if json_path is not None:
        Path(json_path).write_text(json.dumps({"cli": figures, "target_s": CLI_TARGET_S}, indent=1) + "\n")
    return figures
