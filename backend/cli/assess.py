"""``rehab assess {prom,stretch,isometric,all} [--patient PRESET | --plant PLANT.json] [--seed S] [--json F]``:
robot assessments on a simulated patient, each estimate printed beside the simulated truth and whether
it is within its tolerance (control_core/assessments.py; docs/model.md, "Torque from the muscles and
assessments"). ``--seed`` is the sensors' noise seed; ``--min-deg``/``--max-deg``/``--speed-cap`` the
patient's allowed range and speed cap.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "assess",
        help="assessments on a simulated patient (range of motion, stretch, strength) beside the truth",
        description="Run an assessment on a simulated patient inside the allowed range and speed cap, "
        "estimate the patient's torque from the pressures and the motion, and print each estimate beside "
        "the simulated truth and its tolerance.",
    )
    p.add_argument("kind", choices=("prom", "stretch", "isometric", "all"), help="which assessment")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--patient", default=None, metavar="PRESET", help="a patient preset (default moderate)")
    src.add_argument("--plant", type=Path, default=None, metavar="PLANT.json", help="a plant file")
    p.add_argument("--seed", type=int, default=0, help="the sensors' noise seed (default 0)")
    p.add_argument("--min-deg", type=float, default=-5.0, help="the patient's lowest allowed angle (-5)")
    p.add_argument("--max-deg", type=float, default=55.0, help="the patient's highest allowed angle (55)")
    p.add_argument("--speed-cap", type=float, default=150.0, help="the patient's speed cap [deg/s] (150)")
    p.add_argument(
        "--muscles",
        choices=("own", "nominal"),
        default="own",
        help="the estimator's muscle model: each muscle's own parameters (characterised) or the nominal "
        "preset (default own)",
    )
    p.add_argument("--json", dest="json_path", type=Path, default=None, help="write the findings here")
    p.set_defaults(handler=run)


def _fmt(v: float | None) -> str:
    return f"{v:10.4g}" if v is not None else f"{'none':>10s}"


def run(args: Any) -> int:
    from dataclasses import replace

    from backend.cli.failures import check_writable_file
    from control_core.assessments import AssessmentLimits, assess
    from control_core.errors import check_int
    from control_core.patient import load_patient
    from control_core.plant import PlantParams
    from control_core.population import read_plant
    from control_core.torque import TorqueModel

    check_int("--seed", args.seed, 0, 2**31 - 1)
    limits = AssessmentLimits(args.min_deg, args.max_deg, args.speed_cap)
    if args.json_path is not None:
        check_writable_file(args.json_path, "--json")
    if args.plant is not None:
        plant = read_plant(args.plant)
        source = str(args.plant)
    else:
        name = args.patient or "moderate"
        try:
            plant = PlantParams(patient=load_patient(name))
        except ValueError:
            raise ValueError(f"--patient {name!r} is not a preset (none, mild, moderate, severe)") from None
        source = f"patient {name}"
    plant = replace(plant, seed=args.seed)
    limits.within(plant)
    model = TorqueModel.from_plant(plant, args.muscles)
    results = assess(args.kind, plant, limits, model)
    print(
        f"{source}, noise seed {args.seed}, range {limits.theta_min_deg:g}..{limits.theta_max_deg:g} deg, "
        f"speed cap {limits.speed_cap_deg_s:g} deg/s, {args.muscles} muscle model"
    )
    print(f"{'assessment':10s} {'quantity':30s} {'estimate':>10s} {'truth':>10s} {'tolerance':>10s}  met")
    n_met = n_all = 0
    for a in results:
        for f in a.findings:
            n_all += 1
            n_met += f.met
            print(
                f"{a.kind:10s} {f.quantity:30s} {_fmt(f.estimate)} {_fmt(f.truth)} {f.tolerance:10.3g}  "
                f"{'yes' if f.met else 'NO'}"
            )
        for note in a.notes:
            print(f"{'':10s} {note}")
    print(f"{n_met} of {n_all} within tolerance")
    if args.json_path is not None:
        doc = {
            "source": source,
            "seed": args.seed,
            "limits": {
                "theta_min_deg": limits.theta_min_deg,
                "theta_max_deg": limits.theta_max_deg,
                "speed_cap_deg_s": limits.speed_cap_deg_s,
            },
            "muscles": args.muscles,
            "assessments": [a.to_dict() for a in results],
        }
        try:
            args.json_path.write_text(json.dumps(doc, indent=1) + "\n")
        except OSError as exc:
            raise ValueError(f"cannot write {args.json_path}: {exc.strerror}") from None
    return 0
