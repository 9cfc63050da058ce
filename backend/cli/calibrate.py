"""``rehab calibrate``: calibrate the controller on a simulated plant and print the estimates beside the
truth. ``--seed S`` takes plant S of the population (``rehab plants sample``), ``--plant FILE`` a plant
file; neither: the nominal arm. ``--json FILE`` writes the calibration (the form the clinical API stores).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "calibrate",
        help="calibrate on a simulated plant: estimates beside the truth",
        description="Run the calibration motion on a simulated plant (inside the range and speed cap), "
        "estimate what the controller needs and print it beside the plant's truth.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--seed", type=int, default=None, help="plant number SEED of population 0")
    src.add_argument("--plant", type=Path, default=None, metavar="PLANT.json", help="a plant file")
    p.add_argument("--min-deg", type=float, default=0.0, help="the patient's lowest allowed angle (0)")
    p.add_argument("--max-deg", type=float, default=40.0, help="the patient's highest allowed angle (40)")
    p.add_argument("--speed-cap", type=float, default=60.0, help="the patient's speed cap [deg/s] (60)")
    p.add_argument("--json", dest="json_path", type=Path, default=None, help="write the calibration here")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from control_core.calibration import calibration_truth, run_calibration
    from control_core.errors import check_int, check_range
    from control_core.plant import PlantParams
    from control_core.population import read_plant, sample_plants

    check_range("--min-deg", args.min_deg, -10.0, 60.0, "deg")
    check_range("--max-deg", args.max_deg, args.min_deg + 6.0, 60.0, "deg")
    if args.plant is not None:
        plant = read_plant(args.plant)
    elif args.seed is not None:
        check_int("--seed", args.seed, 0, 9_999)
        plant = sample_plants(args.seed + 1, 0)[args.seed]
    else:
        plant = PlantParams()
    run_ = run_calibration(plant, args.min_deg, args.max_deg, args.speed_cap)
    c = run_.calibration
    t = calibration_truth(plant, c.holding_angles_deg)

    def pct(a: float, b: float | None) -> str:
        return f"{100 * (a / b - 1):+6.1f} %" if b else "     –"

    rows = [
        ("effective inertia [kg·m²]", c.inertia_kgm2, t["inertia_model_frame_kgm2"]),
        *(
            (f"holding torque at {a:.0f}° [N·m]", h, th)
            for a, h, th in zip(
                c.holding_angles_deg, c.holding_torque_nm, t["holding_torque_model_frame_nm"], strict=True
            )
        ),
        ("valve time constant [ms]", 1000 * c.valve_tau_mean_s, t["valve_tau_s"] and 1000 * t["valve_tau_s"]),
        ("dead time [ms]", 1000 * sum(c.valve_dead_s) / 2, 1000 * (t["dead_time_s"] + 0.001)),
        ("sensor latency [ms]", 1000 * c.sensor_latency_s, 1000 * t["sensor_latency_s"]),
    ]
    print(f"{'':32s} {'estimate':>10s} {'truth':>10s}  error")
    for name, est, tr in rows:
        trs = f"{tr:10.4g}" if tr is not None else f"{'(' + t['valve_mode'] + ')':>10s}"
        print(f"{name:32s} {est:10.4g} {trs}  {pct(est, tr)}")
    print(
        f"torques in the muscle model's frame (the plant's force maps are {t['force_map_scale']:.3f} of "
        f"the model's); physical inertia {t['inertia_kgm2']:.4g} kg·m²; fit R² {c.fit_r2:.3f}"
    )
    if run_.guard_tripped:
        print("warning: the instability guard stopped the calibration motion; do not use this calibration")
    for line in c.summary().values():
        print("  " + line)
    if args.json_path is not None:
        try:
            args.json_path.write_text(json.dumps(c.to_dict(), indent=1) + "\n")
        except OSError as exc:
            raise ValueError(f"cannot write {args.json_path}: {exc.strerror}") from None
    return 0
