"""Tuning the arm's CMAC + PID against issue 2's accuracy targets (how ``ARM_CMAC``/``ARM_PID`` were found).

:func:`evaluate` runs the target studies for one setting (≈ 2 s of compute: fig. 15 on six noise seeds, 1,000
cycles at 2 Hz) and returns their figures;
:func:`violation` sums how far each figure misses its target, relative to the target (0: all met);
:func:`search` samples settings log-uniformly over :data:`SPACE`, or around a start setting, on several
processes. ``rehab tune`` is the command line. docs/results.md ("Tuning") has the run that chose the
defaults and the sensitivity of the chosen point.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from control_core import metrics as M
from control_core import studies as S
from control_core import trajectories as T
from control_core.controllers import ControllerParams
from control_core.controllers.joint import ARM_CMAC, ARM_CMAC_R, ARM_PID, default_cmac
from control_core.errors import check_int, check_range
from control_core.plant import PlantParams, rest_angle_deg
from control_core.simulate import simulate_session

# name -> (low, high, log-scale); "cmac_r" is an integer resolution
SPACE: dict[str, tuple[float, float, bool]] = {
    "cmac_eta": (1e-5, 8e-5, True),
    "cmac_r": (10, 32, False),
    "cmac_sigma_scale": (0.6, 0.83, False),  # above 0.833 q a lookup visits 7×7 fields, not 5×5 (window_of)
    "cmac_preview_s": (0.0, 0.035, False),
    "cmac_kp_eps": (100.0, 2000.0, True),
    "cmac_kd_eps": (5.0, 120.0, True),
    "pid_kp": (80.0, 300.0, True),
    "pid_ki": (500.0, 4000.0, True),
    "pid_kd": (4.0, 25.0, True),
    "filter_hz": (30.0, 150.0, True),
}
DEFAULTS: dict[str, float] = {
    **{f"cmac_{k}": v for k, v in ARM_CMAC.items()},
    "cmac_r": ARM_CMAC_R,
    **{f"pid_{k}": v for k, v in ARM_PID.items()},
    "filter_hz": ControllerParams().filter_hz,
}
# figure -> (target, "min" if the figure must be at least the target else "max")
TARGETS: dict[str, tuple[float, str]] = {
    "cmac_vs_pid_rmse_ratio_10_cycles": (5.0, "min"),
    "sine_0.5hz_rmse_deg": (0.3, "max"),
    "sine_1hz_rmse_deg": (0.5, "max"),
    "sine_2hz_rmse_deg": (1.0, "max"),
    "trapezoid_overshoot_max_deg": (1.0, "max"),
    "trapezoid_lag_ms": (20.0, "max"),
    "fig15_peak_deg": (1.0, "max"),
    "fig15_recovery_s": (0.5, "max"),
    "sine_2hz_last_100_of_1000_cycles_rmse_deg": (1.0, "max"),  # no divergence (the 2 Hz one drifts)
}


def controller(setting: Mapping[str, float]) -> ControllerParams:
    """The ControllerParams of a setting (keys of :data:`SPACE`; missing keys keep the defaults)."""
    unknown = set(setting) - set(SPACE)
    if unknown:
        raise ValueError(f"unknown tuning keys {sorted(unknown)}; allowed: {sorted(SPACE)}")
    s = {**DEFAULTS, **setting}
    base = ControllerParams(filter_hz=float(s["filter_hz"]))
    gains = replace(base.pid1, kp=float(s["pid_kp"]), ki=float(s["pid_ki"]), kd=float(s["pid_kd"]))
    cm = {k[5:]: float(v) for k, v in s.items() if k.startswith("cmac_") and k != "cmac_r"}
    r = int(s["cmac_r"])
    c1, c2 = (default_cmac(base.elbow, m, "reference", r, **cm) for m in (0, 1))
    return replace(base, pid1=gains, pid2=gains, cmac1=c1, cmac2=c2)


def _cycle_rmse(err: np.ndarray, f_hz: float) -> list[float]:
    n = int(round(1.0 / f_hz / S.DT))
    return [float(np.sqrt(np.mean(err[k : k + n] ** 2))) for k in range(0, err.size - n + 1, n)]


def evaluate(setting: Mapping[str, float]) -> dict[str, float]:
    """The target figures of one setting (deterministic)."""
    ctrl = controller(setting)
    fig: dict[str, float] = {}
    seq10 = T.Sequence((T.Sinusoid(25.0, 10.0, 0.5, cycles=10, speed_limit_deg_s=600.0),), start_deg=2.5)
    ref10 = S.sampled_ref(seq10)
    pid_only = _cycle_rmse(simulate_session(ref10, controller=replace(ctrl, mode="pid")).error_deg, 0.5)
    both = _cycle_rmse(simulate_session(ref10, controller=ctrl).error_deg, 0.5)
    fig["cmac_vs_pid_rmse_ratio_10_cycles"] = pid_only[-1] / max(both[-1], 1e-12)
    for f_hz, cycles in ((0.5, 30), (1.0, 30), (2.0, 60)):
        seq = T.Sequence(
            (T.Sinusoid(25.0, 10.0, f_hz, cycles=cycles, speed_limit_deg_s=600.0),), start_deg=2.5
        )
        err = S.run_arm(seq, None, ctrl).error_deg[-int(round(5 / f_hz / S.DT)) :]
        fig[f"sine_{f_hz:g}hz_rmse_deg"] = float(np.sqrt(np.mean(err**2)))
    seq = T.Sequence((T.Sinusoid(25.0, 10.0, 2.0, cycles=1000, speed_limit_deg_s=600.0),), start_deg=2.5)
    last = _cycle_rmse(simulate_session(S.sampled_ref(seq), controller=ctrl).error_deg, 2.0)[-100:]
    fig["sine_2hz_last_100_of_1000_cycles_rmse_deg"] = max(last)
    r = S.run_arm(T.paper_trajectories()["fig17a_trapezoid"], None, ctrl, passes=2)
    w = slice(S.RUN_IN_PERIODS, None)
    t, ref, th = r["t_s"][w], r["theta_d_deg"][w], r["theta_deg"][w]
    over = M.step_metrics(t, ref, th, min_duration_s=0.05)["overshoot"]
    fig["trapezoid_overshoot_max_deg"] = float(over.max()) if over.size else math.inf
    fig["trapezoid_overshoot_median_deg"] = float(np.median(over)) if over.size else math.inf
    fig["trapezoid_lag_ms"] = 1000.0 * M.lag_s(t, ref, th)
    recs = [fig15_disturbance(ctrl, seed) for seed in FIG15_SEEDS]
    fig["fig15_peak_deg"] = max(r["disturbance_peak_error_deg"] for r in recs)
    fig["fig15_recovery_s"] = max(r["recovery_s"] for r in recs)
    return fig


# The fig. 15 disturbance deviates from the undisturbed run by about the 0.2° band of its recovery
# target, so whether it leaves the band depends on the sensor noise; the worst of several noise seeds
# counts (docs/results.md "Tuning").
FIG15_SEEDS = (0, 1, 2, 3, 4, 5)


def fig15_disturbance(ctrl: ControllerParams, seed: int) -> dict[str, float]:
    """Peak deviation and recovery of fig. 15's input disturbance with the sensor noise of ``seed``."""
    plant = replace(PlantParams(), seed=seed)
    seq15 = T.Sequence(S.fig15_sequence().blocks, start_deg=rest_angle_deg(plant))
    n = S.sampled_ref(seq15).shape[0]
    tau = np.where(np.arange(n) * S.DT >= S.DISTURBANCE_AT_S, S.DISTURBANCE_NM, 0.0)
    return S.disturbance_recovery(
        S.run_arm(seq15, plant, ctrl, tau_ext=tau), S.run_arm(seq15, plant, ctrl), S.DISTURBANCE_AT_S
    )


def violation(fig: Mapping[str, float]) -> float:
    """Σ over the targets of the relative miss (0 when every target is met)."""
    total = 0.0
    for name, (target, kind) in TARGETS.items():
        v = fig[name]
        miss = (target - v) if kind == "min" else (v - target)
        total += max(0.0, miss) / target if math.isfinite(v) else 10.0
    return total


@dataclass(frozen=True)
class Trial:
    setting: dict[str, float]
    figures: dict[str, float] | None  # None: the setting was refused (``error``)
    violation: float
    error: str = ""


def _trial(setting: dict[str, float]) -> Trial:
    try:
        fig = evaluate(setting)
    except ValueError as exc:  # a sampled setting outside a parameter's allowed range
        return Trial(setting, None, math.inf, str(exc))
    return Trial(setting, fig, violation(fig))


def sample(
    rng: random.Random, around: Mapping[str, float] | None = None, spread: float = 0.2
) -> dict[str, float]:
    """A setting: uniform (log-uniform where marked) over SPACE, or ``around`` times exp(N(0, spread))."""
    out: dict[str, float] = {}
    for k, (lo, hi, log) in SPACE.items():
        if around is not None:
            v = float(around.get(k, DEFAULTS[k])) * math.exp(rng.gauss(0.0, spread))
        elif log:
            v = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        else:
            v = rng.uniform(lo, hi)
        v = min(max(v, lo), hi)
        out[k] = float(round(v)) if k == "cmac_r" else v
    return out


def search(
    samples: int,
    seed: int = 0,
    around: Mapping[str, float] | None = None,
    spread: float = 0.2,
    workers: int = 2,
    progress: Callable[[Trial], None] | None = None,
) -> list[Trial]:
    """Evaluate ``samples`` sampled settings on ``workers`` processes; trials sorted best first.
    ``progress`` is called with each trial as it is done, in the order they were sampled."""
    check_int("samples", samples, 1, 100_000)
    check_int("workers", workers, 1, 64)
    check_range("spread", spread, 0.0, 2.0, "")
    rng = random.Random(seed)
    settings = [sample(rng, around, spread) for _ in range(samples)]
    trials: list[Trial] = []
    if workers == 1:
        for s in settings:
            trials.append(_trial(s))
            if progress is not None:
                progress(trials[-1])
    else:
        from multiprocessing import get_context

        with get_context("spawn").Pool(workers) as pool:
            for tr in pool.imap(_trial, settings):  # in order: ties sort as they were sampled
                trials.append(tr)
                if progress is not None:
                    progress(tr)
    return sorted(trials, key=lambda tr: tr.violation)


def sensitivity(setting: Mapping[str, float], factor: float = 0.15) -> dict[str, float]:
    """Violation when each setting is scaled by (1 ± factor) alone: how robust the chosen point is."""
    check_range("factor", factor, 0.0, 0.9, "")
    out = {"base": violation(evaluate(setting))}
    for k in SPACE:
        for f in (1.0 - factor, 1.0 + factor):
            lo, hi, _ = SPACE[k]
            v = min(max(float(setting.get(k, DEFAULTS[k])) * f, lo), hi)
            out[f"{k}x{f:g}"] = violation(evaluate({**setting, k: round(v) if k == "cmac_r" else v}))
    return out


def as_dict(trial: Trial) -> dict[str, Any]:
    return {
        "setting": trial.setting,
        "figures": trial.figures,
        "violation": trial.violation,
        "error": trial.error,
    }
