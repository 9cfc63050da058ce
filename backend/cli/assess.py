"""``rehab assess {prom,stretch,isometric,torque,all} [--patient PRESET | --plant PLANT.json | --population N]
[--seed S] [--json F]``: robot assessments on a simulated patient, each estimate printed beside the simulated
truth and whether it is within its tolerance (control_core/assessments.py; docs/model.md, "Torque from the
muscles and assessments"). ``torque`` checks the patient-torque estimator itself. ``--population N`` runs
plants 0..N-1 of population 0 and prints the share within tolerance per quantity. ``--seed`` is the
sensors' noise seed; ``--min-deg``/``--max-deg``/``--speed-cap`` the patient's allowed range and speed cap;
``--calibrate`` calibrates each arm first and assesses with its session controller.
"""

from __future__ import annotations

import argparse
import json
import re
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
    p.add_argument("kind", choices=("prom", "stretch", "isometric", "torque", "all"), help="which assessment")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--patient", default=None, metavar="PRESET", help="a patient preset (default moderate)")
    src.add_argument("--plant", type=Path, default=None, metavar="PLANT.json", help="a plant file")
    src.add_argument(
        "--population", type=int, default=None, metavar="N", help="plants 0..N-1 of population 0 (1-500)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="the sensors' noise seed (default 0 for a preset, a plant's own otherwise)",
    )
    p.add_argument("--min-deg", type=float, default=-5.0, help="the patient's lowest allowed angle (-5)")
    p.add_argument("--max-deg", type=float, default=55.0, help="the patient's highest allowed angle (55)")
    p.add_argument("--speed-cap", type=float, default=150.0, help="the patient's speed cap [deg/s] (150)")
    p.add_argument(
        "--muscles",
        choices=("own", "nominal"),
        default="own",
        help="the estimator's muscle model: each muscle's own parameters (characterised) or the nominal "
        "preset for both (default own)",
    )
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="calibrate each arm first (rehab calibrate's run, inside the same range and cap) and assess "
        "with its session controller and its measured camera latency",
    )
    p.add_argument("--json", dest="json_path", type=Path, default=None, help="write the findings here")
    p.set_defaults(handler=run)


def _fmt(v: float | None) -> str:
    return f"{v:10.4g}" if v is not None else f"{'none':>10s}"


def _plants(args: Any) -> tuple[list[tuple[str, Any]], str]:
    from dataclasses import replace

    from control_core.errors import check_int
    from control_core.patient import PATIENT_PRESETS, load_patient
    from control_core.plant import PlantParams
    from control_core.population import read_plant, sample_plants

    if args.seed is not None:
        check_int("--seed", args.seed, 0, 2**31 - 1)

    def seeded(p: Any) -> Any:
        return p if args.seed is None else replace(p, seed=args.seed)

    if args.population is not None:
        n = check_int("--population", args.population, 1, 500)
        return [
            (f"plant {k}", seeded(p)) for k, p in enumerate(sample_plants(n, 0))
        ], f"population 0, plants 0-{n - 1}"
    if args.plant is not None:
        return [(str(args.plant), seeded(read_plant(args.plant)))], str(args.plant)
    name = args.patient or "moderate"
    if name not in PATIENT_PRESETS:
        raise ValueError(f"--patient {name!r} is not a preset ({', '.join(PATIENT_PRESETS)})")
    plant = replace(PlantParams(patient=load_patient(name)), seed=0 if args.seed is None else args.seed)
    return [(f"patient {name}", plant)], f"patient {name}"


def _calibrated(plant: Any, limits: Any, model: Any) -> tuple[Any, Any]:
    """The arm's calibration: its session controller, and the model with the latency it measured."""
    from dataclasses import replace

    from control_core.calibration import run_calibration

    cal = run_calibration(plant, limits.theta_min_deg, limits.theta_max_deg, limits.speed_cap_deg_s)
    if cal.guard_tripped:
        raise ValueError("the calibration made the arm oscillate (the instability guard stopped it)")
    c = cal.calibration
    return replace(model, pose_latency_s=min(max(c.sensor_latency_s, 0.0), 0.05)), c.controller()


def run(args: Any) -> int:
    from backend.cli.failures import check_writable_file
    from control_core.assessments import AssessmentLimits, assess
    from control_core.torque import TorqueModel

    limits = AssessmentLimits(args.min_deg, args.max_deg, args.speed_cap)
    if args.json_path is not None:
        check_writable_file(args.json_path, "--json")
    plants, source = _plants(args)
    for _, plant in plants:
        limits.within(plant)
    print(
        f"{source}, range {limits.theta_min_deg:g}..{limits.theta_max_deg:g} deg, speed cap "
        f"{limits.speed_cap_deg_s:g} deg/s, {args.muscles} muscle model"
        + (", each arm calibrated first" if args.calibrate else ""),
        flush=True,
    )
    single = len(plants) == 1
    if single:
        print(f"{'assessment':10s} {'quantity':30s} {'estimate':>10s} {'truth':>10s} {'tolerance':>10s}  met")
    docs: list[dict[str, Any]] = []
    tally: dict[str, list[bool]] = {}
    refused: list[str] = []
    n_met = n_all = 0
    for label, plant in plants:
        try:
            model = TorqueModel.from_plant(plant, args.muscles)
            controller = None
            if args.calibrate:
                model, controller = _calibrated(plant, limits, model)
            results = assess(args.kind, plant, limits, model, controller)
        except ValueError as exc:
            if single:
                raise
            refused.append(f"{label}: {exc}")
            continue
        docs.append({"plant": label, "seed": plant.seed, "assessments": [a.to_dict() for a in results]})
        for a in results:
            for f in a.findings:
                n_all += 1
                n_met += f.met
                # the holds' angles differ from plant to plant: one row for each direction
                key = re.sub(r"_-?\d+deg_", "_each_angle_", f.quantity)
                tally.setdefault(f"{a.kind:10s} {key}", []).append(f.met)
                if single:
                    print(
                        f"{a.kind:10s} {f.quantity:30s} {_fmt(f.estimate)} {_fmt(f.truth)} "
                        f"{f.tolerance:10.3g}  {'yes' if f.met else 'NO'}"
                    )
            for note in a.notes:
                if single:
                    print(f"{'':10s} {note}")
                elif note.startswith("not done"):
                    refused.append(f"{label}: {a.kind} {note}")
    if not single:
        print(f"{'assessment':10s} {'quantity':30s} {'within tolerance':>18s}")
        for key, mets in tally.items():
            print(f"{key:41s} {sum(mets):4d} of {len(mets):<4d} ({100 * sum(mets) / len(mets):3.0f} %)")
        for line in refused:
            print(f"not assessed: {line}")
    print(f"{n_met} of {n_all} within tolerance")
    if args.json_path is not None:
        doc = {
            "source": source,
            "limits": {
                "theta_min_deg": limits.theta_min_deg,
                "theta_max_deg": limits.theta_max_deg,
                "speed_cap_deg_s": limits.speed_cap_deg_s,
            },
            "muscles": args.muscles,
            "plants": docs,
            "not_assessed": refused,
        }
        try:
            args.json_path.write_text(json.dumps(doc, indent=1) + "\n")
        except OSError as exc:
            raise ValueError(f"cannot write {args.json_path}: {exc.strerror}") from None
    return 0
