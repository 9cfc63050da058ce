"""``rehab plants sample --n N --seed S --out DIR``: the plant population as files (one JSON a plant).

Each file holds every parameter with its unit in its name (``PlantParams.to_dict``), the format that
``--plant`` reads (``rehab calibrate``, ``rehab simulate session``). The ranges and their reasons are in
docs/model.md ("The plant population").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser("plants", help="the simulated plant population (arms and patients) as files")
    modes = p.add_subparsers(dest="mode", required=True, metavar="MODE")
    s = modes.add_parser(
        "sample",
        help="draw N plants with a seed and write one JSON file per plant",
        description="Draw plants from the documented population and write plant-0000.json, ... to DIR.",
    )
    s.add_argument("--n", type=int, required=True, help="how many plants (1 to 10000)")
    s.add_argument("--seed", type=int, default=0, help="the population's seed (default 0)")
    s.add_argument("--out", type=Path, required=True, metavar="DIR", help="directory to write (created)")
    s.set_defaults(handler=run_sample)


def run_sample(args: argparse.Namespace) -> int:
    from control_core.errors import check_int
    from control_core.population import plant_to_json, sample_plants

    check_int("--n", args.n, 1, 10_000)
    check_int("--seed", args.seed, 0, 2**31 - 1)
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        for k, plant in enumerate(sample_plants(args.n, args.seed)):
            (out / f"plant-{k:04d}.json").write_text(json.dumps(plant_to_json(plant), indent=1) + "\n")
    except OSError as exc:
        raise ValueError(f"cannot write plants to {out}: {exc.strerror}") from None
    print(f"wrote {args.n} plants to {out}", flush=True)
    return 0
