"""``rehab tune``: search CMAC + PID settings of the simulated arm against issue 2's accuracy targets.

    rehab tune [--samples N] [--seed S] [--around FILE|default] [--spread F] [--workers W] [--out FILE]
    rehab tune --check [--around FILE|default]

Each trial runs the target studies (≈ 2 s); the best settings are printed with their figures and all
trials are written to ``--out`` (JSON). ``--check`` evaluates one setting and the sensitivity of each of
its values to ±15 %. See control_core/tuning.py and docs/results.md ("Tuning").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "tune",
        help="search CMAC + PID settings of the simulated arm against the accuracy targets",
        description="Random search (log-uniform over the tuning space, or around --around) of the arm "
        "controller's CMAC and PID settings, scored by how far the accuracy targets are missed.",
    )
    p.add_argument("--samples", type=int, default=200, help="settings to try (default 200)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--around",
        default=None,
        metavar="FILE|default",
        help="sample around a setting instead of the whole space: a JSON object of tuning keys, or "
        "'default' for the shipped defaults",
    )
    p.add_argument("--spread", type=float, default=0.2, help="log-normal spread around --around (0.2)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--top", type=int, default=5, help="best trials to print (default 5)")
    p.add_argument("--out", type=Path, default=None, help="write every trial here (JSON)")
    p.add_argument("--check", action="store_true", help="evaluate --around and its ±15 %% sensitivity")
    p.set_defaults(handler=run)


def _setting(arg: str | None) -> dict[str, float] | None:
    if arg is None:
        return None
    if arg == "default":
        return {}
    try:
        data = json.loads(Path(arg).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"--around {arg}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict) or not all(isinstance(v, int | float) for v in data.values()):
        raise ValueError(f'--around {arg}: expected a JSON object of numbers, e.g. {{"pid_kp": 200}}')
    return {str(k): float(v) for k, v in data.items()}


def _line(fig: dict[str, float]) -> str:
    return "  ".join(f"{k}={v:.3g}" for k, v in fig.items())


def run(args: Any) -> int:
    from backend.cli.failures import check_writable_file
    from control_core import tuning

    if args.out is not None:
        check_writable_file(args.out, "--out")  # before the search, not after it
    around = _setting(args.around)
    if around is not None:
        tuning.controller(around)  # unknown keys and out-of-range values fail here, before any work
    if args.check:
        setting = around or {}
        fig = tuning.evaluate(setting)
        print(_line(fig))
        print(f"violation {tuning.violation(fig):.3f}")
        for name, v in tuning.sensitivity(setting).items():
            print(f"  {name:28s} violation {v:.3f}")
        return 0
    from tqdm import tqdm

    from control_core.errors import check_int

    check_int("samples", args.samples, 1, 100_000)  # as the search does, before the start line
    check_int("workers", args.workers, 1, 64)
    print(f"trying {args.samples} settings on {args.workers} process(es), ~2 s of CPU each", flush=True)
    with tqdm(total=args.samples, unit="trial", desc="tune", disable=None, file=sys.stderr) as bar:
        best = [math.inf]

        def done(trial: Any) -> None:
            best[0] = min(best[0], trial.violation)
            bar.set_postfix_str(f"best violation {best[0]:.3f}", refresh=False)
            bar.update(1)

        trials = tuning.search(args.samples, args.seed, around, args.spread, args.workers, progress=done)
    for tr in trials[: max(1, args.top)]:
        if tr.figures is None:
            continue
        print(
            f"violation {tr.violation:.3f}  "
            + json.dumps({k: float(f"{v:.4g}") for k, v in tr.setting.items()})
        )
        print("    " + _line(tr.figures))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps([tuning.as_dict(t) for t in trials], indent=1) + "\n")
        print(f"wrote {len(trials)} trials to {args.out}")
    return 0
