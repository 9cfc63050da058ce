"""``rehab tune``: search the calibrated controller's scheduling law over a plant population.

    rehab tune [--trials T] [--plants N] [--seed S] [--storage URL] [--study NAME]
               [--scheduler ADDRESS] [--workers W]
    rehab tune --check [--around FILE|default]

A search is an Optuna study (TPE) kept in ``--storage`` (default ``sqlite:///rehab-tune.db``; a PostgreSQL
URL shares it between machines): running the command again resumes it. Each trial scores a setting of
``ScheduleLaw`` on N plants, each after its own calibration, on a dask cluster (local by default), by
how far the population's table misses its targets (docs/results.md, "Robustness"). ``--check`` evaluates
one setting of the nominal arm's CMAC + PID against the nominal accuracy targets and the sensitivity of
each of its values to ±15 % (control_core/tuning.py).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "tune",
        help="search the controller's scheduling law over a plant population (Optuna on dask)",
        description="Optuna search of the scheduling law that turns a calibration into the session "
        "controller, scored on a plant population; resumable from its storage.",
    )
    p.add_argument("--trials", type=int, default=20, help="trials to add to the study (default 20)")
    p.add_argument("--plants", type=int, default=40, help="plants each trial is scored on (default 40)")
    p.add_argument("--seed", type=int, default=0, help="population and sampler seed (default 0)")
    p.add_argument(
        "--storage",
        default="sqlite:///rehab-tune.db",
        help="Optuna storage URL (default sqlite:///rehab-tune.db)",
    )
    p.add_argument("--study", default="rehab-schedule", help="study name (default rehab-schedule)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="an existing dask scheduler")
    p.add_argument("--workers", type=int, default=2, help="local cluster processes (default 2)")
    p.add_argument(
        "--around",
        default=None,
        metavar="FILE|default",
        help="--check: the nominal CMAC + PID setting to check, a JSON object of tuning keys or 'default'",
    )
    p.add_argument("--check", action="store_true", help="check a nominal setting and its ±15 %% sensitivity")
    p.set_defaults(handler=run)


def _setting(arg: str | None) -> dict[str, float]:
    if arg is None or arg == "default":
        return {}
    try:
        data = json.loads(Path(arg).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"--around {arg}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in data.values()
    ):
        raise ValueError(f'--around {arg}: expected a JSON object of numbers, e.g. {{"pid_kp": 200}}')
    return {str(k): float(v) for k, v in data.items()}


def _line(fig: dict[str, float]) -> str:
    return "  ".join(f"{k}={v:.3g}" for k, v in fig.items())


def run(args: Any) -> int:
    if args.check:
        from control_core import tuning

        setting = _setting(args.around)
        tuning.controller(setting)  # unknown keys and out-of-range values fail here, before any work
        fig = tuning.evaluate(setting)
        print(_line(fig), flush=True)
        print(f"violation {tuning.violation(fig):.3f}", flush=True)
        for name, v in tuning.sensitivity(setting).items():
            print(f"  {name:28s} violation {v:.3f}", flush=True)
        return 0
    from backend.cli.failures import check_writable_file
    from backend.tune_population import tune

    if args.storage.startswith("sqlite:///"):  # the study's file, checked before any work
        check_writable_file(args.storage[len("sqlite:///") :], "--storage")
    study = tune(args.trials, args.plants, args.seed, args.storage, args.study, args.scheduler, args.workers)
    best = study.best_trial
    print(f"{len(study.trials)} trials in study {args.study!r} ({args.storage})")
    print(
        f"best: violation {best.value:.3f}  " + json.dumps({k: round(v, 4) for k, v in best.params.items()})
    )
    print("    " + _line(best.user_attrs))
    return 0
