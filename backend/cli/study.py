"""``rehab study NAME --out DIR``: the paper's simulations and experiments on our models."""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import Any

#: ``control_core.studies.STUDIES``'s names, written out so that ``--help`` does not import the studies
#: (numba, scipy: seconds); tests/test_cli_manners.py fails when the two differ
STUDY_NAMES = (
    "fig10", "fig11", "fig12", "fig13", "fig14", "fig15", "fig17a", "fig17b", "fig17c", "fig17d",
    "range_extension", "sine_0.5hz", "sine_1hz", "sine_2hz",
)  # fmt: skip


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "study",
        help="run a paper study (figs. 10-15, 17) and write csv, json and png",
        description="Run one of the paper's studies, or 'all'. Writes DIR/NAME/timeseries.csv, "
        "metrics.json and NAME.png.",
    )
    p.add_argument("name", choices=[*STUDY_NAMES, "all"], help="study name or 'all'")
    p.add_argument(
        "--out", type=Path, default=Path("out/studies"), help="output directory (default out/studies)"
    )
    p.add_argument("--no-png", action="store_true", help="skip the figures")
    p.set_defaults(handler=run)


def write_study(result: Any, out_dir: Path, png: bool = True) -> Path:
    d = out_dir / result.name
    d.mkdir(parents=True, exist_ok=True)
    keys = list(result.series)
    with (d / "timeseries.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        cols = [result.series[k] for k in keys]
        for row in zip(*cols, strict=True):
            w.writerow([f"{v:.7g}" for v in row])
    meta = {
        "study": result.name,
        "title": result.title,
        "paper_figure": result.paper_figure,
        **result.metrics,
    }
    (d / "metrics.json").write_text(json.dumps(meta, indent=2, default=float) + "\n")
    if png:
        _plot(result, d / f"{result.name}.png")
    return d


def _plot(result: Any, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.series["t_s"]
    fig, axes = plt.subplots(
        len(result.plot), 1, figsize=(8, 2.6 * len(result.plot)), sharex=True, squeeze=False
    )
    for ax, group in zip(axes[:, 0], result.plot, strict=True):
        for name in group:
            ax.plot(t, result.series[name], label=name, lw=1.0)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"{result.title} (cf. paper {result.paper_figure})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from control_core.studies import STUDIES

    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} is a file, not a directory")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {args.out}: cannot create the directory ({exc.strerror})") from None
    import os

    if not os.access(args.out, os.W_OK | os.X_OK):
        raise ValueError(f"--out {args.out}: the directory is not writable")
    names = list(STUDIES) if args.name == "all" else [args.name]
    print(f"running {len(names)} stud{'y' if len(names) == 1 else 'ies'} into {args.out} "
          "(the first one compiles the kernels)", flush=True)  # fmt: skip
    t0 = time.perf_counter()
    bar = tqdm(names, unit="study", desc="study", disable=None if len(names) > 1 else True, file=sys.stderr)
    for name in bar:
        bar.set_postfix_str(name, refresh=True)
        t1 = time.perf_counter()
        result = STUDIES[name]()
        d = write_study(result, args.out, png=not args.no_png)
        keys = [
            k
            for k in result.metrics
            if k.startswith(("rmse", "max_error", "steady_state", "lag", "overshoot"))
        ]
        summary = ", ".join(
            f"{k}={result.metrics[k]:.4g}" for k in keys if isinstance(result.metrics[k], float)
        )
        tqdm.write(f"{name:16s} {time.perf_counter() - t1:6.2f} s  {summary}  -> {d}", file=sys.stdout)
    print(f"{len(names)} stud{'y' if len(names) == 1 else 'ies'} in {time.perf_counter() - t0:.1f} s")
    return 0
