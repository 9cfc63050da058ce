"""``rehab simulate``: replay a recorded input through the models (how a rig's logs meet the model).

rehab simulate pam --params PRESET|FILE --input IN.csv --output OUT.csv
    IN: t [s] and force_n [N] (net force of eq. 8, applied as given, may be negative) or
    pressure_bar [bar] (through the force map, F_active >= 0). Zero-order hold between samples, the
    muscle starts at rest at x = 0. OUT: t,x_m,v_mps.
rehab simulate arm --input IN.csv --output OUT.csv [--params PRESET|FILE] [--measured]
    IN: t [s], p1_bar, p2_bar (valve commands for biceps and triceps, zero-order hold). The arm
    (control_core.plant.ArmPlant) starts at rest at its hanging angle. OUT:
    t,theta_deg,x1_m,x2_m,p1_bar,p2_bar (the model's true state: muscle pressures after the valve
    lag; --measured: what its sensors report, with latency and noise).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="replay a recorded input (CSV) through the PAM model or the simulated arm",
        description="Replay a CSV input through a model and write its response as CSV (zero-order hold).",
    )
    modes = p.add_subparsers(dest="mode", required=True, metavar="MODE")
    pam = modes.add_parser(
        "pam",
        help="one muscle (eqs. 8-20): t + force_n or pressure_bar -> t,x_m,v_mps",
        description=(
            "Replay t and force_n [N] (the net force of eq. 8, applied as given, may be negative) or "
            "pressure_bar [bar] (through the force map f_a(x)·P + f_b(x), never negative) through the PAM "
            "model; zero-order hold between samples, starting at rest at x = 0. Writes t,x_m,v_mps."
        ),
    )
    pam.add_argument("--params", required=True, metavar="PRESET|FILE", help="PAM preset or parameter file")
    pam.add_argument(
        "--input", required=True, type=Path, metavar="IN.csv", help="t and force_n or pressure_bar"
    )
    pam.add_argument("--output", required=True, type=Path, metavar="OUT.csv", help="written: t,x_m,v_mps")
    pam.add_argument("--dt-max-s", type=float, default=1e-4, help="largest integration substep [s] (1e-4)")
    pam.set_defaults(handler=run_pam)
    arm = modes.add_parser(
        "arm",
        help="the simulated arm: t,p1_bar,p2_bar -> t,theta_deg,x1_m,x2_m,p1_bar,p2_bar",
        description=(
            "Replay valve commands t,p1_bar,p2_bar (biceps, triceps; zero-order hold) through the simulated "
            "arm (control_core.plant.ArmPlant, from rest at its hanging angle). Writes "
            "t,theta_deg,x1_m,x2_m,p1_bar,p2_bar: the model's true state (muscle pressures after the valve "
            "lag), or with --measured what its sensors report."
        ),
    )
    arm.add_argument("--input", required=True, type=Path, metavar="IN.csv", help="t,p1_bar,p2_bar")
    arm.add_argument("--output", required=True, type=Path, metavar="OUT.csv", help="written CSV")
    arm.add_argument(
        "--params",
        default=None,
        metavar="PRESET|FILE",
        help="a PAM preset or parameter file (used for both muscles), or a plant parameter file "
        "(elbow/valves/sensors/patient); default: the built-in plant",
    )
    arm.add_argument("--measured", action="store_true", help="write the simulated sensor readings instead")
    arm.set_defaults(handler=run_arm)
    from backend.cli import simulate_session

    simulate_session.register(modes)


def run_pam(args: argparse.Namespace) -> int:
    from backend.cli import inputs
    from backend.cli.failures import check_writable_file
    from control_core.identify import read_numeric_csv
    from control_core.pam import check_time, load_pam, simulate_pam

    inputs.check_param_file(args.params)
    params = load_pam(args.params)
    inputs.check_input_file(args.input)
    check_writable_file(args.output, "--output")
    cols = read_numeric_csv(args.input, ("t",), ("force_n", "pressure_bar"))
    try:
        t = check_time(cols["t"], "t")
    except ValueError as exc:
        raise ValueError(f"{args.input}: {exc}") from None
    inputs.check_duration(args.input, t)
    if "force_n" in cols:
        inputs.check_force(args.input, cols["force_n"], params)
    else:
        inputs.check_pressure(args.input, cols["pressure_bar"], params)
    try:
        r = simulate_pam(t, params, force_n=cols.get("force_n"), pressure_bar=cols.get("pressure_bar"),
                         dt_max_s=args.dt_max_s)  # fmt: skip
    except ValueError as exc:
        raise ValueError(f"{args.input}: {exc}") from None
    _write(args.output, {"t": t, "x_m": r.x_m, "v_mps": r.v_mps})
    print(
        f"wrote {args.output} ({t.size} rows, {params.name}, input {'force_n' if 'force_n' in cols else 'pressure_bar'})"
    )
    return 0


def plant_params_from(spec: str | None) -> Any:
    """A PlantParams from a PAM preset/file (both muscles) or a plant parameter file; None: defaults."""
    from dataclasses import replace

    from control_core.elbow import ElbowParams
    from control_core.pam import PRESETS, load_pam, read_param_file
    from control_core.plant import PlantParams

    if spec is None:
        return PlantParams()
    from backend.cli.inputs import check_param_file

    plant_keys = {"elbow", "valves", "sensors", "patient", "substep_s", "seed"}
    if spec not in PRESETS and Path(spec).exists():
        data = check_param_file(spec) or read_param_file(spec)
        if set(data) & plant_keys:
            try:
                return PlantParams.from_dict(data)
            except TypeError as exc:  # a section's unknown or missing keys (dataclass arguments)
                raise ValueError(f"--params {spec}: {exc}") from None
    muscle = load_pam(spec)
    return PlantParams(elbow=replace(ElbowParams(), biceps=muscle, triceps=muscle))


def run_arm(args: argparse.Namespace) -> int:
    import numpy as np

    from backend.cli import inputs
    from backend.cli.failures import check_writable_file
    from control_core.identify import read_numeric_csv
    from control_core.pam import check_time
    from control_core.plant import ArmPlant

    params = plant_params_from(args.params)
    inputs.check_input_file(args.input)
    check_writable_file(args.output, "--output")
    cols = read_numeric_csv(args.input, ("t", "p1_bar", "p2_bar"))
    try:
        t = check_time(cols["t"], "t")
    except ValueError as exc:
        raise ValueError(f"{args.input}: {exc}") from None
    inputs.check_duration(args.input, t)
    e = params.elbow
    for name, muscle in (("p1_bar", e.biceps), ("p2_bar", e.triceps)):
        v = cols[name]
        if v.min() < 0.0 or v.max() > muscle.p_cap_bar:
            i = int(np.argmax((v < 0.0) | (v > muscle.p_cap_bar)))
            raise ValueError(
                f"{args.input}: column {name!r} must be within [0, {muscle.p_cap_bar:g}] bar "
                f"(data row {i + 1}: {v[i]:g})"
            )
    dts = np.diff(t)
    plant = ArmPlant(params, control_dt_s=float(dts.min()))
    out = {k: np.empty(t.size) for k in ("theta_deg", "x1_m", "x2_m", "p1_bar", "p2_bar")}
    p1, p2 = cols["p1_bar"], cols["p2_bar"]
    for i in range(t.size):
        if i > 0:
            plant.step(float(p1[i - 1]), float(p2[i - 1]), float(dts[i - 1]))
        s = plant.measure() if args.measured else plant.true_state()
        out["theta_deg"][i] = s.theta_deg
        out["x1_m"][i] = s.x1_m
        out["x2_m"][i] = s.x2_m
        out["p1_bar"][i] = s.p1_bar
        out["p2_bar"][i] = s.p2_bar
    _write(args.output, {"t": t, **out})
    print(f"wrote {args.output} ({t.size} rows, {'measured' if args.measured else 'true state'})")
    return 0


def _write(path: Path, columns: dict[str, Any]) -> None:
    """Write the CSV; a failed write (a full disk, /dev/full) names the file and leaves no partial file."""
    from control_core.identify import write_csv

    try:
        write_csv(path, columns)
    except OSError as exc:
        if path.is_file():
            path.unlink(missing_ok=True)
        raise ValueError(f"{path}: cannot be written ({exc.strerror or exc})") from None
