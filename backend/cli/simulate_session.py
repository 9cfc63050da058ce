"""``rehab simulate session --plant PLANT.json --plan PLAN.json [--calibrate] --output OUT.csv``: a
closed-loop session on a plant with the shipped controller (after the plant's own calibration with
``--calibrate``). The plan file is the API's plan body (``{"blocks": [...]}``, optionally ``start_deg``).
Writes t,theta_d_deg,theta_deg,p1_cmd_bar,p2_cmd_bar and more; prints the session's metrics."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

COLUMNS = ("t_s", "theta_d_deg", "theta_deg", "p1_cmd_bar", "p2_cmd_bar", "p1_bar", "p2_bar", "guard_level")
MAX_PLAN_S = 3600.0


def register(modes: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    s = modes.add_parser(
        "session",
        help="a closed-loop session of a plan on a plant: -> t,theta_d_deg,theta_deg,p1_cmd_bar,p2_cmd_bar",
        description="Run a plan (the API's plan body as JSON) on a simulated plant with the shipped "
        "controller, optionally after the plant's own calibration; write the session as CSV.",
    )
    s.add_argument(
        "--plant", type=Path, default=None, metavar="PLANT.json", help="a plant file (default nominal)"
    )
    s.add_argument(
        "--plan", type=Path, required=True, metavar="PLAN.json", help='the plan: {"blocks": [...]}'
    )
    s.add_argument("--calibrate", action="store_true", help="calibrate on the plant first")
    s.add_argument("--output", type=Path, required=True, metavar="OUT.csv", help="written CSV")
    s.set_defaults(handler=run)


def _read_plan(path: Path) -> Any:
    from control_core import trajectories as T

    try:
        body = json.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read plan file {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"plan file {path} is not JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(body, dict) or not isinstance(body.get("blocks"), list):
        raise ValueError(f"plan file {path}: expected an object with a 'blocks' list (the API's plan body)")
    try:
        seq = T.sequence_from_dict({"blocks": body["blocks"], "start_deg": body.get("start_deg")})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"plan file {path}: {exc}") from None
    if seq.duration_s > MAX_PLAN_S:
        raise ValueError(
            f"plan file {path}: the plan lasts {seq.duration_s:.0f} s; at most {MAX_PLAN_S:.0f} s"
        )
    return seq


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from control_core import metrics as M
    from control_core import trajectories as T
    from control_core.calibration import run_calibration
    from control_core.controllers import ControllerParams
    from control_core.plant import PlantParams, rest_angle_deg
    from control_core.population import read_plant
    from control_core.simulate import simulate_session

    plant = read_plant(args.plant) if args.plant is not None else PlantParams()
    seq = _read_plan(args.plan)
    if seq.start_deg is None:
        seq = T.Sequence(seq.blocks, start_deg=rest_angle_deg(plant))
    ctrl = ControllerParams()
    if args.calibrate:
        lo = min(b.start_deg for b in seq.blocks)
        s0 = seq.sample(0.01)
        lo, hi = float(np.min(s0.theta_deg)), float(np.max(s0.theta_deg))
        if hi - lo < 6.0:
            lo, hi = lo - 3.0, hi + 3.0
        cap = max(20.0, float(np.max(np.abs(s0.dtheta_deg_s))))
        ctrl = run_calibration(plant, lo, hi, min(cap, 120.0)).calibration.controller()
    s = seq.sample(1e-3)
    r = simulate_session(np.stack([s.theta_deg, s.dtheta_deg_s, s.ddtheta_deg_s2], axis=1), plant, ctrl)
    data = np.column_stack([r[c] for c in COLUMNS])
    try:
        with args.output.open("w") as f:
            f.write(",".join(c if c != "t_s" else "t" for c in COLUMNS) + "\n")
            np.savetxt(f, data, delimiter=",", fmt="%.6g")
    except OSError as exc:
        raise ValueError(f"cannot write {args.output}: {exc.strerror}") from None
    w = slice(int(1.2 / 1e-3), None)
    m = M.tracking_metrics(r["t_s"][w], r["theta_d_deg"][w], r["theta_deg"][w], unit="deg")
    shown: dict[str, Any] = {k: v for k, v in m.items() if isinstance(v, float) and math.isfinite(v)}
    shown["guard"] = (
        "tripped" if r.guard_trip_s is not None else ("softened" if r.guard_softened_s else "quiet")
    )
    print(json.dumps(shown, indent=1), flush=True)
    return 0
