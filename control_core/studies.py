"""The paper's simulations and experiments, reproduced on our models (figs. 10-15, 17).

Each study returns a :class:`StudyResult` (time series, metrics with units in the keys, a caption);
``rehab study NAME --out DIR`` writes them as timeseries.csv, metrics.json and a PNG. Choices the
paper leaves open are documented in docs/results.md next to the figures.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from control_core import metrics as M
from control_core import trajectories as T
from control_core.controllers import ControllerParams, PIDGains
from control_core.controllers.cmac import CMACConfig
from control_core.controllers.joint import MODES
from control_core.pam import load_pam, pack
from control_core.plant import PlantParams, rest_angle_deg
from control_core.simulate import SimResult, pam_closed_loop_k, simulate_session

DT = 1e-3


@dataclass(frozen=True)
class StudyResult:
    name: str
    title: str
    paper_figure: str
    series: dict[str, np.ndarray]  # first key is time [s]
    metrics: dict[str, Any]
    plot: tuple[tuple[str, ...], ...]  # groups of series names, one panel each


def sampled_ref(seq: T.Sequence, dt: float = DT) -> np.ndarray:
    s = seq.sample(dt)
    return np.stack([s.theta_deg, s.dtheta_deg_s, s.ddtheta_deg_s2], axis=1)


def _arm_series(r: SimResult) -> dict[str, np.ndarray]:
    keys = (
        "t_s",
        "theta_d_deg",
        "theta_deg",
        "theta_r_deg",
        "p1_bar",
        "p2_bar",
        "u_cmac1_bar",
        "u_cmac2_bar",
        "u_pid1_bar",
        "u_pid2_bar",
        "x1_m",
        "x2_m",
    )
    return {k: r[k] for k in keys}


def _arm_metrics(
    r: SimResult, ref_key: str = "theta_d_deg", window: slice = slice(None), min_plateau_s: float = 0.2
) -> dict[str, Any]:
    t = r["t_s"][window]
    m = M.tracking_metrics(
        t, r[ref_key][window], r["theta_deg"][window], unit="deg", min_plateau_s=min_plateau_s
    )
    split = M.assistance_split(
        np.abs(r["u_cmac1_bar"][window]) + np.abs(r["u_cmac2_bar"][window]),
        np.abs(r["u_pid1_bar"][window]) + np.abs(r["u_pid2_bar"][window]),
    )
    m["cmac_share"] = split["cmac_share"]
    m["p_min_bar"] = float(min(r["p1_cmd_bar"].min(), r["p2_cmd_bar"].min()))
    m["p_max_bar"] = float(max(r["p1_cmd_bar"].max(), r["p2_cmd_bar"].max()))
    m["x_max_m"] = float(max(r["x1_m"].max(), r["x2_m"].max()))
    return m


# Metrics of the clinical plans leave out the run-in: the soft start and the opening 1 s rest, where the
# arm settles from its vented rest angle onto the plan (docs/results.md).
RUN_IN_PERIODS = int(round(1.2 / DT))


def run_arm(
    seq: T.Sequence,
    plant: PlantParams | None = None,
    ctrl: ControllerParams | None = None,
    passes: int = 1,
    tau_ext: np.ndarray | None = None,
) -> SimResult:
    """Run a plan ``passes`` times, carrying the CMAC weights over (as between a patient's sessions);
    returns the last pass."""
    if seq.start_deg is None:  # start from where the vented arm hangs, joined by a ramp (bumpless)
        seq = T.Sequence(seq.blocks, start_deg=rest_angle_deg(plant or PlantParams()))
    ref = sampled_ref(seq)
    if tau_ext is not None and tau_ext.shape[0] != ref.shape[0]:
        raise ValueError("tau_ext must have one value per period of the plan")
    weights = None
    r: SimResult | None = None
    for _ in range(passes):
        r = simulate_session(ref, plant, ctrl, weights=weights, tau_ext_nm=tau_ext)
        weights = r.weights
    assert r is not None
    return r


# --- single PAM: figs. 10-13 ----------------------------------------------------------------------------
SINGLE_LOAD_N = 20.0  # what pulls the muscle back (Table 1's spring cannot): a hanging 2 kg load


def single_pam(x_ref: np.ndarray, mode: str, cycles_learn: int = 0) -> dict[str, np.ndarray]:
    """One paper-table1 PAM tracking x_d (n × 3 [m, m/s, m/s²]) in ``mode`` (pid / cmac / ff-fb)."""
    p = load_pam("paper-table1")
    gains = PIDGains(kp=5.0, ki=20.0, kd=0.3, out_min=0.0, out_max=p.p_max_bar, d_filter_tau_s=0.0)
    # CMAC-only has no feedback but its own (x, x_d) inputs, so it uses the paper's inputs; with PID the
    # reference inputs [x_d, ẋ_d] (docs/model.md).
    paper_inputs = mode == "cmac"
    lo, hi = ((-0.1, -0.1), (0.1, 0.1)) if paper_inputs else ((-0.1, -1.0), (0.1, 1.0))
    cfg = CMACConfig(s_min=lo, s_max=hi, r=(24, 24), eta=1e-5, kp_eps=100.0, kd_eps=20.0, w_max=6.0)
    w = np.zeros(cfg.n_r)
    out = np.zeros((x_ref.shape[0], 6))
    for _ in range(cycles_learn + 1):
        pam_closed_loop_k(
            np.ascontiguousarray(x_ref),
            DT,
            10,
            SINGLE_LOAD_N,
            pack(p),
            gains.packed(),
            cfg.packed(),
            MODES.index(mode),
            mode != "pid",
            paper_inputs,
            2 * math.pi * 30.0,
            p.p_max_bar,
            w,
            out,
        )
    return {
        "t_s": out[:, 0],
        "x_d_m": out[:, 1],
        "x_m": out[:, 2],
        "p_bar": out[:, 3],
        "u_cmac_bar": out[:, 4],
        "u_pid_bar": out[:, 5],
    }


def _x_sinusoid(amplitude_m: float, f_hz: float, cycles: int, offset_m: float) -> np.ndarray:
    t = np.arange(0.0, cycles / f_hz, DT)
    w = 2 * math.pi * f_hz
    return np.stack(
        [
            offset_m + amplitude_m * np.sin(w * t),
            amplitude_m * w * np.cos(w * t),
            -amplitude_m * w * w * np.sin(w * t),
        ],
        axis=1,
    )


def _single_metrics(s: dict[str, np.ndarray]) -> dict[str, Any]:
    m = M.tracking_metrics(s["t_s"], s["x_d_m"], s["x_m"], unit="m")
    m["p_max_bar"] = float(s["p_bar"].max())
    return m


def study_fig10_12(mode: str, fig: str) -> StudyResult:
    ref = _x_sinusoid(0.08, 0.5, 10, 0.0)
    s = single_pam(ref, mode)
    return StudyResult(
        f"{fig}",
        f"Single PAM, 0.08 m sinusoid, {mode}",
        fig,
        s,
        _single_metrics(s),
        (("x_d_m", "x_m"), ("p_bar", "u_cmac_bar", "u_pid_bar")),
    )


def study_fig13() -> StudyResult:
    blk = T.SaturatedSinusoid(10.0, 45.0, 0.5, cycles=10, saturation=1.6, speed_limit_deg_s=600.0)
    seq = T.Sequence((blk,))
    ref = sampled_ref(seq) * 1e-3  # the block's "degrees" are millimetres of contraction here
    s = single_pam(ref, "ff-fb")
    return StudyResult(
        "fig13",
        "Single PAM, saturated sinusoid 0.01 <-> 0.045 m, CMAC+PID",
        "fig13",
        s,
        _single_metrics(s),
        (("x_d_m", "x_m"), ("p_bar", "u_cmac_bar", "u_pid_bar")),
    )


# --- antagonistic arm: figs. 14-15 --------------------------------------------------------------------------


def study_fig14() -> StudyResult:
    up = T.SaturatedSinusoid(2.5, 60.0, 0.25, cycles=3, saturation=1.5, speed_limit_deg_s=200.0)
    down = T.SaturatedSinusoid(-10.0, 2.5, 0.25, cycles=3, saturation=1.5, speed_limit_deg_s=200.0)
    seq = T.Sequence((T.Hold(2.5, 1.0), up, T.Hold(2.5, 1.0), down, T.Hold(2.5, 1.0)))
    r = run_arm(seq, passes=2)
    m = _arm_metrics(r, window=slice(RUN_IN_PERIODS, None))
    return StudyResult(
        "fig14",
        "Arm, bidirectional 2.5 -> 60 deg and 2.5 -> -10 deg",
        "fig14",
        _arm_series(r),
        m,
        (("theta_d_deg", "theta_deg"), ("p1_bar", "p2_bar")),
    )


def fig15_sequence() -> T.Sequence:
    return T.Sequence(
        (
            T.Hold(2.5, 1.0),
            T.SaturatedSinusoid(2.5, 30.0, 0.25, cycles=3, saturation=1.5, speed_limit_deg_s=200.0),
        )
    )


# about the forearm link's own gravity torque (0.94 N·m at the horizontal): a push or a spasm that a
# controller has to reject, where the paper's fig. 15 left the size open
DISTURBANCE_NM = 1.0
DISTURBANCE_AT_S = 5.0


def study_fig15() -> StudyResult:
    seq = T.Sequence(fig15_sequence().blocks, start_deg=rest_angle_deg(PlantParams()))
    ctrl = ControllerParams()
    heavy = replace(PlantParams(), elbow=PlantParams().elbow.with_mass_scale(2.0))
    r_mass = run_arm(seq, heavy, ctrl, passes=2)
    n = sampled_ref(seq).shape[0]
    tau = np.where(np.arange(n) * DT >= DISTURBANCE_AT_S, DISTURBANCE_NM, 0.0)
    r_dist = run_arm(seq, None, ctrl, passes=1, tau_ext=tau)
    r_nominal = run_arm(seq, None, ctrl, passes=1)
    m: dict[str, Any] = {"mass_x2": _arm_metrics(r_mass), "disturbance": _arm_metrics(r_dist)}
    m["disturbance"].update(disturbance_recovery(r_dist, r_nominal, DISTURBANCE_AT_S))
    series = {
        "t_s": r_mass["t_s"],
        "theta_d_deg": r_mass["theta_d_deg"],
        "theta_mass_x2_deg": r_mass["theta_deg"],
        "theta_disturbed_deg": r_dist["theta_deg"],
        "disturbance_nm": tau,
    }
    flat = {f"{k}_{kk}": vv for k, v in m.items() for kk, vv in v.items()}
    flat.update(
        {
            "rmse_deg": max(m["mass_x2"]["rmse_deg"], m["disturbance"]["rmse_deg"]),
            "max_error_deg": max(m["mass_x2"]["max_error_deg"], m["disturbance"]["max_error_deg"]),
        }
    )
    for k in ("steady_state_error_deg", "lag_ms", "overshoot_deg"):
        vals = [v[k] for v in m.values() if v[k] is not None]
        flat[k] = max(vals) if vals else None
    return StudyResult(
        "fig15",
        "Arm with 2x equivalent mass, and with an input disturbance at 5 s",
        "fig15",
        series,
        flat,
        (("theta_d_deg", "theta_mass_x2_deg", "theta_disturbed_deg"), ("disturbance_nm",)),
    )


def disturbance_recovery(
    r: SimResult, nominal: SimResult, t0: float, band_deg: float = 0.2
) -> dict[str, float]:
    """Disturbance rejection: the disturbed run against the same run without the disturbance. Peak
    deviation |θ - θ_nominal| after ``t0`` and the time from ``t0`` until it stays within ``band_deg``."""
    t = r["t_s"]
    dev = np.abs(r["theta_deg"] - nominal["theta_deg"])
    after = t >= t0
    peak = float(dev[after].max())
    outside = np.nonzero(dev[after] > band_deg)[0]
    rec = float(t[after][outside[-1]] - t0 + DT) if outside.size else 0.0
    return {"disturbance_peak_error_deg": peak, "recovery_s": rec}


# --- experiments on the simulated arm: fig. 17 -------------------------------------------------------------


def study_fig17(
    key: str, fig: str, speed_limit_deg_s: float = 0.0, min_plateau_s: float = 0.2
) -> StudyResult:
    """``min_plateau_s``: shortest hold that counts as a plateau for the step metrics (the 2.6 Hz
    trapezoid holds for 0.096 s)."""
    seq = T.paper_trajectories()[key]
    ctrl = ControllerParams(speed_limit_deg_s=speed_limit_deg_s)
    r = run_arm(seq, None, ctrl, passes=2)
    m = _arm_metrics(r, window=slice(RUN_IN_PERIODS, None), min_plateau_s=min_plateau_s)
    return StudyResult(
        fig,
        f"Simulated arm, {key.replace('_', ' ')}",
        fig,
        _arm_series(r),
        m,
        (("theta_d_deg", "theta_r_deg", "theta_deg"), ("p1_bar", "p2_bar")),
    )


def sinusoid_study(f_hz: float, cycles: int = 30, report_cycles: int = 5, mode: str = "ff-fb") -> StudyResult:
    """20 deg peak-to-peak about mid-range (25 deg), reported over the last cycles after learning."""
    blk = T.Sinusoid(25.0, 10.0, f_hz, cycles=cycles, speed_limit_deg_s=600.0)
    seq = T.Sequence((blk,), start_deg=2.5)
    r = run_arm(seq, None, ControllerParams(mode=mode))
    n_last = int(round(report_cycles / f_hz / DT))
    m = _arm_metrics(r, window=slice(-n_last, None))
    return StudyResult(
        f"sine_{f_hz:g}hz",
        f"Arm, 20 deg sinusoid at {f_hz:g} Hz ({mode})",
        "-",
        _arm_series(r),
        m,
        (("theta_d_deg", "theta_deg"), ("u_cmac1_bar", "u_pid1_bar")),
    )


STUDIES: dict[str, Callable[[], StudyResult]] = {
    "fig10": lambda: study_fig10_12("pid", "fig10"),
    "fig11": lambda: study_fig10_12("cmac", "fig11"),
    "fig12": lambda: study_fig10_12("ff-fb", "fig12"),
    "fig13": study_fig13,
    "fig14": study_fig14,
    "fig15": study_fig15,
    "fig17a": lambda: study_fig17("fig17a_trapezoid", "fig17a", min_plateau_s=0.05),
    "fig17b": lambda: study_fig17("fig17b_stepped_square", "fig17b"),
    # the cascade's 10 °/s against the plan's 14.8 °/s rise: the arm rises gently behind the target and
    # reaches the plateau after it, as in the paper's fig. 17c
    "fig17c": lambda: study_fig17("fig17c_convex_low", "fig17c", speed_limit_deg_s=10.0),
    "fig17d": lambda: study_fig17("fig17d_convex_high", "fig17d", speed_limit_deg_s=30.0),
    "range_extension": lambda: study_fig17("range_extension", "range_extension", speed_limit_deg_s=30.0),
    "sine_0.5hz": lambda: sinusoid_study(0.5),
    "sine_1hz": lambda: sinusoid_study(1.0),
    "sine_2hz": lambda: sinusoid_study(2.0, cycles=60),
}
