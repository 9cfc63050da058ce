"""The controller's accuracy over a population of plants, each after its own calibration.

:func:`evaluate_plant` runs one plant through the figures of docs/results.md ("Robustness"): the convex
plans' plateaus (figs. 17c/17d), 20° sinusoids at 0.5, 1 and 2 Hz after learning, 1,000 cycles at 1 Hz
(divergence), a 1 N·m step disturbance, and on every run the sustained-oscillation test and the
instability guard's interventions. :func:`summarise` turns the per-plant figures into the table
(p50/p95/worst). Pure and deterministic: the distributed runner (``backend.bench_robust``) only maps
:func:`evaluate_plant` over plants.
"""

from __future__ import annotations

import math
from collections.abc import Sequence as Seq
from dataclasses import replace
from typing import Any

import numpy as np
from scipy import signal

from control_core import metrics as M
from control_core import trajectories as T
from control_core.calibration import (
    ScheduleLaw,
    calibration_truth,
    run_calibration,
)
from control_core.controllers import ControllerParams
from control_core.plant import PlantParams
from control_core.simulate import SimResult, simulate_session

DT = 1e-3
RANGE_DEG = (0.0, 40.0)  # the allowed range the bench's patients are given
SPEED_CAP_DEG_S = 60.0
RUN_IN = int(round(1.2 / DT))
DISTURBANCE_NM = 1.0
DISTURBANCE_AT_S = 5.0

# a calibration figure -> the error [%] within which it counts as met (on >= 95 % of the plants)
CALIBRATION_WITHIN_PCT = {
    "calib_inertia_err_pct": 15.0,
    "calib_valve_err_pct": 15.0,
    "calib_gravity_err_pct": 10.0,
    "calib_holding_err_pct": 10.0,
}

# figure -> (p95 target, worst target); None: no such target
TARGETS: dict[str, tuple[float | None, float | None]] = {
    "sse_deg": (0.1, 0.2),
    "rmse_0.5hz_deg": (0.3, 0.6),
    "rmse_1hz_deg": (0.5, 1.0),
    "rmse_2hz_deg": (1.0, 2.0),
    "disturbance_peak_deg": (None, 1.0),
    "disturbance_recovery_s": (None, 1.0),
}


def _ref(seq: T.Sequence) -> np.ndarray:
    s = seq.sample(DT)
    return np.stack([s.theta_deg, s.dtheta_deg_s, s.ddtheta_deg_s2], axis=1)


def _sine(f_hz: float, cycles: int) -> T.Sequence:
    return T.Sequence((T.Sinusoid(25.0, 10.0, f_hz, cycles=cycles, speed_limit_deg_s=600.0),), start_deg=2.5)


def cycle_rmse(err: np.ndarray, f_hz: float) -> np.ndarray:
    n = int(round(1.0 / f_hz / DT))
    k = err.size // n
    return np.sqrt(np.mean(err[: k * n].reshape(k, n) ** 2, axis=1))


def sustained_oscillation_s(
    r: SimResult, band_hz: float = 5.0, pp_bar: float = 2.0, skip_s: float = RUN_IN * DT
) -> float:
    """The longest stretch [s] over which a muscle's command swings more than ``pp_bar`` peak-to-peak
    in its content above ``band_hz`` (peak-to-peak over consecutive 0.2 s windows), after the first
    ``skip_s`` (the soft start and the approach to the first set-point, the run-in the other figures skip
    too: a start-up transient is not an oscillation)."""
    sos = signal.butter(2, band_hz, btype="highpass", fs=1.0 / DT, output="sos")
    longest = 0.0
    w = int(round(0.2 / DT))
    for key in ("p1_cmd_bar", "p2_cmd_bar"):
        x = r[key][int(round(skip_s / DT)) :]
        if x.size == 0:
            continue
        # the filter starts settled at the first command watched: its level is not a step
        h = signal.sosfilt(sos, x, zi=signal.sosfilt_zi(sos) * x[0])[0]
        n = h.size // w
        if n == 0:
            continue
        blocks = h[: n * w].reshape(n, w)
        over = (blocks.max(axis=1) - blocks.min(axis=1)) > pp_bar
        run = best = 0
        for o in over:
            run = run + 1 if o else 0
            best = max(best, run)
        longest = max(longest, best * w * DT)
    return longest


def _watch(r: SimResult, log: dict[str, Any], name: str) -> None:
    osc = sustained_oscillation_s(r)
    log["oscillation_s"] = max(log.get("oscillation_s", 0.0), osc)
    if r.guard_softened_s is not None:
        log.setdefault("guard_softened", []).append(name)
    if r.guard_trip_s is not None:
        log.setdefault("guard_tripped", []).append(name)


def _run(seq: T.Sequence, plant: PlantParams, ctrl: ControllerParams, passes: int = 1, tau=None) -> SimResult:
    ref = _ref(seq)
    w = None
    r: SimResult | None = None
    for _ in range(passes):
        r = simulate_session(ref, plant, ctrl, weights=w, tau_ext_nm=tau)
        w = r.weights
    assert r is not None
    return r


def evaluate_plant(
    plant: PlantParams,
    law: ScheduleLaw | None = None,
    long_run: bool = True,
    calibrate: bool = True,
) -> dict[str, Any]:
    """Every figure of one plant, after its own calibration (``calibrate=False``: the shipped defaults)."""
    out: dict[str, Any] = {"seed": plant.seed}
    if calibrate:
        run = run_calibration(plant, *RANGE_DEG, SPEED_CAP_DEG_S)
        cal = run.calibration
        truth = calibration_truth(plant, cal.holding_angles_deg)
        out["calib_inertia_err_pct"] = 100.0 * (cal.inertia_kgm2 / truth["inertia_model_frame_kgm2"] - 1.0)
        out["calib_holding_err_pct"] = 100.0 * (
            cal.holding_torque_nm[1] / truth["holding_torque_model_frame_nm"][1] - 1.0
        )
        # the holding torque over the range, its largest error as a share of the arm's gravity torque: the
        # mid-range holding torque alone can be near zero (gravity balanced by tissue or co-contraction)
        # and then its relative error says nothing
        miss = max(
            abs(c - t)
            for c, t in zip(cal.holding_torque_nm, truth["holding_torque_model_frame_nm"], strict=True)
        )
        out["calib_gravity_err_pct"] = 100.0 * miss / truth["gravity_amplitude_model_frame_nm"]
        out["calib_valve_err_pct"] = (
            100.0 * (cal.valve_tau_mean_s / truth["valve_tau_s"] - 1.0) if truth["valve_tau_s"] else None
        )
        out["calib_guard_tripped"] = run.guard_tripped
        ctrl = cal.controller(law=law)
    else:
        ctrl = ControllerParams()
    log: dict[str, Any] = {}
    paper = T.paper_trajectories()
    sse = []
    for key in ("fig17c_convex_low", "fig17d_convex_high"):
        r = _run(paper[key], plant, replace(ctrl, speed_limit_deg_s=30.0), passes=2)
        _watch(r, log, key)
        w = slice(RUN_IN, None)
        m = M.tracking_metrics(r["t_s"][w], r["theta_d_deg"][w], r["theta_deg"][w], unit="deg")
        sse.append(m["steady_state_error_deg"] if m["steady_state_error_deg"] is not None else math.inf)
    out["sse_17c_deg"], out["sse_17d_deg"] = sse
    out["sse_deg"] = max(sse)
    for f_hz, cycles in ((0.5, 30), (1.0, 30), (2.0, 60)):
        r = _run(_sine(f_hz, cycles), plant, ctrl)
        _watch(r, log, f"sine {f_hz:g} Hz")
        e = r.error_deg[-int(round(5 / f_hz / DT)) :]
        out[f"rmse_{f_hz:g}hz_deg"] = float(np.sqrt(np.mean(e**2)))
        out[f"p_peak_{f_hz:g}hz_bar"] = float(max(r["p1_cmd_bar"].max(), r["p2_cmd_bar"].max()))
    if long_run:
        r = _run(_sine(1.0, 1000), plant, ctrl)
        _watch(r, log, "1,000 cycles at 1 Hz")
        c = cycle_rmse(r.error_deg, 1.0)
        out["rmse_cycle30_deg"] = float(c[29])
        out["rmse_last100_deg"] = float(np.mean(c[-100:]))
        out["diverging"] = bool(out["rmse_last100_deg"] > 1.5 * max(out["rmse_cycle30_deg"], 0.02))
    seq = T.Sequence(
        (T.Hold(25.0, 2.0), T.Sinusoid(25.0, 5.0, 0.5, cycles=2, speed_limit_deg_s=200.0), T.Hold(25.0, 4.0)),
        start_deg=2.5,
    )
    n = _ref(seq).shape[0]
    at = DISTURBANCE_AT_S + 2.0  # inside the last hold, after the motion
    tau = np.where(np.arange(n) * DT >= at, DISTURBANCE_NM, 0.0)
    rd = _run(seq, plant, ctrl, tau=tau)
    rn = _run(seq, plant, ctrl)
    _watch(rd, log, "disturbance")
    dev = np.abs(rd["theta_deg"] - rn["theta_deg"])[int(at / DT) :]
    out["disturbance_peak_deg"] = float(dev.max())
    outside = np.nonzero(dev > 0.2)[0]
    out["disturbance_recovery_s"] = float((outside[-1] + 1) * DT) if outside.size else 0.0
    out["oscillation_s"] = log.get("oscillation_s", 0.0)
    out["oscillating"] = out["oscillation_s"] > 0.5
    out["guard_softened"] = log.get("guard_softened", [])
    out["guard_tripped"] = log.get("guard_tripped", [])
    return out


def _pct(vals: Seq[float], q: float) -> float:
    return float(np.percentile(np.asarray(vals, dtype=float), q)) if len(vals) else math.nan


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The population table: p50 / p95 / worst of each figure, counts, and the bench's JSON keys."""
    s: dict[str, Any] = {"plants": len(rows)}
    for key in (
        "sse_deg",
        "rmse_0.5hz_deg",
        "rmse_1hz_deg",
        "rmse_2hz_deg",
        "disturbance_peak_deg",
        "disturbance_recovery_s",
    ):
        v = [r[key] for r in rows if key in r]
        s[f"{key}_p50"] = _pct(v, 50)
        s[f"{key}_p95"] = _pct(v, 95)
        s[f"{key}_worst"] = float(max(v)) if v else math.nan
    s["oscillating_plants"] = sum(1 for r in rows if r.get("oscillating"))
    s["diverging_plants"] = sum(1 for r in rows if r.get("diverging"))
    s["guard_trips"] = sum(1 for r in rows if r.get("guard_tripped"))
    s["guard_softened"] = sum(1 for r in rows if r.get("guard_softened"))
    for key, within in CALIBRATION_WITHIN_PCT.items():
        v = [abs(r[key]) for r in rows if r.get(key) is not None]
        s[f"{key}_p95"] = _pct(v, 95)
        s[f"{key}_worst"] = float(max(v)) if v else math.nan
        s[f"{key}_within_n"] = sum(1 for x in v if x <= within)
        s[f"{key}_n"] = len(v)
        s[f"{key}_within"] = s[f"{key}_within_n"] / len(v) if v else math.nan
    # the bench's JSON keys (what a dashboard or a CI job reads)
    s["sse_p95_deg"], s["sse_worst_deg"] = s["sse_deg_p95"], s["sse_deg_worst"]
    s["rmse_1hz_p95_deg"], s["rmse_1hz_worst_deg"] = s["rmse_1hz_deg_p95"], s["rmse_1hz_deg_worst"]
    s["rmse_2hz_p95_deg"], s["rmse_2hz_worst_deg"] = s["rmse_2hz_deg_p95"], s["rmse_2hz_deg_worst"]
    s["rmse_0.5hz_p95_deg"], s["rmse_0.5hz_worst_deg"] = s["rmse_0.5hz_deg_p95"], s["rmse_0.5hz_deg_worst"]
    s["calib_inertia_err_p95_pct"] = s["calib_inertia_err_pct_p95"]
    s["calib_valve_err_p95_pct"] = s["calib_valve_err_pct_p95"]
    s["calib_holding_err_p95_pct"] = s["calib_holding_err_pct_p95"]
    s["calib_gravity_err_p95_pct"] = s["calib_gravity_err_pct_p95"]
    return s


def population_violation(s: dict[str, Any]) -> float:
    """How far a population's table misses its targets: Σ of the relative misses of every p95 and worst
    figure, plus one for each oscillating or diverging plant and each guard trip (0: every target met).
    What ``rehab tune`` minimises."""
    total = 0.0
    for key, (p95, worst) in TARGETS.items():
        for target, value in ((p95, s.get(f"{key}_p95")), (worst, s.get(f"{key}_worst"))):
            if target is None or value is None:
                continue
            total += max(0.0, value - target) / target if math.isfinite(value) else 10.0
    return total + s["oscillating_plants"] + s["diverging_plants"] + s["guard_trips"]


def named_plants() -> dict[str, PlantParams]:
    """The plants a control engineer tries first: the nominal arm with one thing changed at a time."""
    p = PlantParams()
    e, v, s = p.elbow, p.valves, p.sensors
    noisy = replace(
        s,
        angle_noise_deg=3 * s.angle_noise_deg,
        length_noise_m=3 * s.length_noise_m,
        pressure_noise_bar=3 * s.pressure_noise_bar,
    )
    return {
        "nominal": p,
        "link J x 0.7": replace(p, elbow=replace(e, inertia_kgm2=0.7 * e.inertia_kgm2)),
        "link J x 0.6": replace(p, elbow=replace(e, inertia_kgm2=0.6 * e.inertia_kgm2)),
        "valve lag x 2 (24 ms)": replace(p, valves=replace(v, tau_s=2 * v.tau_s)),
        "valve lag x 3 (36 ms)": replace(p, valves=replace(v, tau_s=3 * v.tau_s)),
        "J x 0.8, valve x 2, noise x 3": replace(
            p,
            elbow=replace(e, inertia_kgm2=0.8 * e.inertia_kgm2),
            valves=replace(v, tau_s=2 * v.tau_s),
            sensors=noisy,
        ),
        "10 ms link delay": replace(p, link_delay_s=0.010),
        "link J x 0.3 (outside)": replace(p, elbow=replace(e, inertia_kgm2=0.3 * e.inertia_kgm2)),
        "valve lag x 4 (outside)": replace(p, valves=replace(v, tau_s=4 * v.tau_s)),
    }


def compare_named(name: str, long_run: bool = False) -> dict[str, Any]:
    """One named plant with the shipped controller and after its own calibration."""
    plant = named_plants()[name]
    return {
        "plant": name,
        "shipped": evaluate_plant(plant, long_run=long_run, calibrate=False),
        "calibrated": evaluate_plant(plant, long_run=long_run, calibrate=True),
    }
