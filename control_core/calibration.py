"""Calibration on the arm: a short, safe excitation and what the controller needs from it.

The run (:func:`calibration_sequence`, at most 30 s of motion) stays inside the patient's allowed range and
speed cap: a hold at mid-range, one slow sweep over most of the range, then sinusoids at three
frequencies, with the shipped controller at :data:`CALIBRATION_GAIN` of its feedback gains, no learning,
and a small pseudo-random pressure dither (``ControllerParams.dither_bar``). From what the arm records
(angle, muscle contractions, pressures and their commands, one row a period) :func:`estimate` finds:

- each valve's time constant and dead time: an output-error fit of P(t) to the commanded pressure
  through a first-order lag and a delay (the delay includes the device link);
- the motion capture's latency, and the arm's inverse model in the frame of the controller's muscle
  model (eqs. 4-5, 18-20): τ_muscles = J θ̈ + C θ̇ + F_c sign θ̇ + g_s sin θ + g_c cos θ, by least squares
  on zero-phase filtered signals. Over a clinical range, gravity and the limb's passive stiffness cannot
  be told apart; their sum, the *holding torque* g_s sin θ + g_c cos θ, is what the controller feeds
  forward and what is reported. Torques are as the muscle model reads the pressures:
  a muscle whose force map is 10 % stronger than the model makes every torque estimate 10 % smaller,
  which is exactly what the controller needs to command the right pressures.

Each estimate comes with a standard error (from the fit's residuals). :meth:`Calibration.controller` turns
it into the controller the sessions use (docs/model.md, "Calibration" and "Scheduled CMAC + PID").
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from scipy import optimize, signal

from control_core import trajectories as T
from control_core.controllers.joint import ARM_PID, ControllerParams, ModelFeedforward, default_cmac
from control_core.controllers.noise import differentiator_hz, hold_periods, sensor_noise
from control_core.elbow import ElbowParams, contractions, moment_arm_biceps
from control_core.errors import check_range
from control_core.pam import active_force

CALIBRATION_GAIN = 0.35  # share of the shipped feedback gains while calibrating (stable on every plant)
DITHER_BAR = 0.25
MAX_MOTION_S = 30.0
# the nominal arm's loop lag as its calibration measures it (12 ms valve, 1 ms hold, 4 ms sensing with the
# 500 Hz camera's sample-and-hold, 1 ms period), against which gains are scheduled [s]
NOMINAL_LAG_S = 0.018
# the nominal arm's loop: valves' time constant and dead time (device link, motion capture, one period)
NOMINAL_VALVE_TAU_S = 0.012
NOMINAL_DEAD_S = NOMINAL_LAG_S - NOMINAL_VALVE_TAU_S
# the shipped loop's phase crossover: the frequency of the limit cycle its gains reach on a lighter arm
PHASE_MATCH_HZ = 15.0
# switching valves' first-order lag counts as at least this: one and a half periods of the paper's 100 Hz
# PWM (their fitted small-signal lag is 2-9 ms; with a 10 ms floor no switching-valve plant oscillated)
SWITCHING_VALVE_LAG_S = 0.015
NOMINAL_INERTIA_KGM2 = 0.0201  # ElbowParams' link plus the muscles' reflected masses at mid-range
STILL_S = 0.8  # the closing hold's share where the length sensors' noise is measured [s]
# a calibration is not used when its fit is this poor or this uncertain (Calibration.unusable_reason)
MIN_FIT_R2 = 0.5
MAX_INERTIA_REL_SE = 0.25
MAX_HOLDING_SE_NM = 0.1


def calibration_sequence(
    theta_min_deg: float,
    theta_max_deg: float,
    speed_cap_deg_s: float,
    start_deg: float | None = None,
    *,
    peak_share: float = 0.8,
    approach_share: float = 1.0,
) -> T.Sequence:
    """The calibration's motion inside [theta_min, theta_max] at no more than ``speed_cap`` (peak speeds
    at most ``peak_share`` of it, moves between blocks at ``approach_share`` of it), at most
    :data:`MAX_MOTION_S` long; ``start_deg``: where the arm is (None: the engine approaches the first
    set-point from wherever the arm is)."""
    check_range("speed_cap_deg_s", speed_cap_deg_s, 5.0, 600.0, "deg/s")
    check_range("peak_share", peak_share, 0.05, 0.8)
    check_range("approach_share", approach_share, 0.05, 1.0)
    span = theta_max_deg - theta_min_deg
    if span < 6.0:
        raise ValueError(
            f"the allowed range {theta_min_deg:g}-{theta_max_deg:g} deg is too narrow to calibrate "
            "(at least 6 deg is needed)"
        )
    c = 0.5 * (theta_min_deg + theta_max_deg)
    v = peak_share * speed_cap_deg_s
    move = approach_share * speed_cap_deg_s
    blocks: list[T.Block] = [T.Hold(c, 1.5, speed_limit_deg_s=move)]
    a_sweep = 0.4 * span
    f_sweep = min(0.2, v / (2 * math.pi * a_sweep))
    blocks.append(T.Sinusoid(c, a_sweep, f_sweep, cycles=1, speed_limit_deg_s=move))
    for f_hz, cycles in ((0.8, 3), (1.6, 5), (2.6, 8)):
        a = min(0.25 * span, v / (2 * math.pi * f_hz), 8.0)
        blocks.append(T.Sinusoid(c, a, f_hz, cycles=cycles, speed_limit_deg_s=move))
    blocks.append(T.Hold(c, 1.0, speed_limit_deg_s=move))
    seq = T.Sequence(tuple(blocks), start_deg=start_deg)
    if seq.duration_s > MAX_MOTION_S + 10.0:
        raise ValueError(f"calibration motion would last {seq.duration_s:.0f} s")
    return seq


def calibration_controller(
    base: ControllerParams | None = None,
    *,
    kd_gain: float = CALIBRATION_GAIN,
    dither_bar: float = DITHER_BAR,
) -> ControllerParams:
    """The controller of a calibration run: PID at :data:`CALIBRATION_GAIN` of the shipped kp and ki
    (``kd_gain`` of the shipped kd), no CMAC, the pressure dither (``dither_bar``) on."""
    base = base or ControllerParams()
    g = CALIBRATION_GAIN
    check_range("kd_gain", kd_gain, 0.05, 1.0)
    pid = replace(base.pid1, kp=ARM_PID["kp"] * g, ki=ARM_PID["ki"] * g, kd=ARM_PID["kd"] * kd_gain)
    return replace(base, mode="pid", pid1=pid, pid2=pid, learn=False, feedforward=None, dither_bar=dither_bar)


# On the station the engine stops a run whose measured speed exceeds the patient's cap plus its margin
# (LIM-3). The low-gain loop lets the arm stick and slip at reversals; the station's calibration
# therefore moves at most at 40 % of the cap (50 % between blocks), keeps the shipped derivative gain
# (damping) and dithers by ±0.1 bar. On the simulated arms (no limb, light and adult forearms, ranges
# of 25-40° and caps of 30-60 °/s) this stays inside the cap and still finds the inertia within 15 %.
STATION_PEAK_SHARE = 0.4
STATION_APPROACH_SHARE = 0.5
STATION_DITHER_BAR = 0.1


def station_calibration(
    theta_min_deg: float, theta_max_deg: float, speed_cap_deg_s: float, base: ControllerParams | None = None
) -> tuple[T.Sequence, ControllerParams]:
    """The motion and the controller of a calibration run on the station's engine (see above)."""
    seq = calibration_sequence(
        theta_min_deg,
        theta_max_deg,
        speed_cap_deg_s,
        None,
        peak_share=STATION_PEAK_SHARE,
        approach_share=STATION_APPROACH_SHARE,
    )
    return seq, calibration_controller(base, kd_gain=1.0, dither_bar=STATION_DITHER_BAR)


@dataclass(frozen=True)
class CalibrationData:
    """A calibration run's record, one row a control period: t [s], θ measured [deg], x1, x2 measured
    [m], p1, p2 measured [bar], p1_cmd, p2_cmd [bar]."""

    t_s: np.ndarray
    theta_deg: np.ndarray
    x1_m: np.ndarray
    x2_m: np.ndarray
    p1_bar: np.ndarray
    p2_bar: np.ndarray
    p1_cmd_bar: np.ndarray
    p2_cmd_bar: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.t_s)
        for k, v in self.__dict__.items():
            a = np.asarray(v, dtype=float)
            if a.shape != (n,):
                raise ValueError(f"calibration data: {k} has {a.shape} values, t_s has {n}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"calibration data: {k} has non-finite values")
            object.__setattr__(self, k, a)
        if n < 2000:
            raise ValueError(f"calibration data has {n} periods; at least 2000 (2 s at 1 kHz) are needed")
        dt = np.diff(self.t_s)
        if np.any(dt <= 0):
            raise ValueError("calibration data: t_s must increase")


@dataclass(frozen=True)
class Calibration:
    """What a calibration found, each with its standard error (``*_se``). Torques are in the frame of the
    controller's muscle model (module docstring). ``holding_*``: the holding torque (gravity and passive
    tissue) at the range's low end, middle and high end [N·m]; ``gravity_*``: the fit of the holding
    torque as G sin(θ + β) alone, G [N·m] and β [deg]."""

    inertia_kgm2: float
    inertia_se: float
    damping_nms_per_rad: float
    coulomb_nm: float
    g_sin_nm: float
    g_cos_nm: float
    k_lin_nm_per_rad: float
    c0_nm: float
    holding_angles_deg: tuple[float, float, float]
    holding_torque_nm: tuple[float, float, float]
    holding_se_nm: float
    gravity_nm: float
    gravity_beta_deg: float
    valve_tau_s: tuple[float, float]
    valve_dead_s: tuple[float, float]
    valve_fit_r2: tuple[float, float]
    sensor_latency_s: float
    fit_r2: float
    theta_min_deg: float
    theta_max_deg: float
    version: int = 1
    # the length sensors' noise while the arm held still at the end [m] and their sample rate [Hz]
    # (NaN: not measured, e.g. a calibration stored before they were; the shipped differentiator then)
    length_noise_m: float = math.nan
    length_rate_hz: float = 500.0

    @property
    def valve_tau_mean_s(self) -> float:
        return 0.5 * (self.valve_tau_s[0] + self.valve_tau_s[1])

    @property
    def switching_valves(self) -> bool:
        """The pressures follow no first-order lag (R² of the valve fit below 0.995): switching valves,
        whose rate is bounded rather than their time constant."""
        return min(self.valve_fit_r2) < 0.995

    @property
    def loop_lag_s(self) -> float:
        """The loop's lag: valve time constant + dead time + sensing (switching valves count as at least
        :data:`SWITCHING_VALVE_LAG_S`: their PWM period and rate limit)."""
        return self.loop_tau_s + self.loop_dead_s

    @property
    def loop_tau_s(self) -> float:
        """The loop's first-order lag: the valves' time constant (switching valves: at least
        :data:`SWITCHING_VALVE_LAG_S`)."""
        tau = self.valve_tau_mean_s
        return max(tau, SWITCHING_VALVE_LAG_S) if self.switching_valves else tau

    @property
    def loop_dead_s(self) -> float:
        """The loop's dead time: the valves' (device link and hold included), the motion capture's
        latency and the one period the controller adds."""
        return 0.5 * (self.valve_dead_s[0] + self.valve_dead_s[1]) + self.sensor_latency_s + 0.001

    def time_scale(self) -> float:
        """λ in (0, 1]: how much slower than the nominal design this arm's loop must be. The loop's lag
        elements, the valves' first-order lag τ and the dead time T, cost phase differently (atan ωτ
        against ωT); λ is where this arm's phase lag at λ·ω_x equals the nominal arm's at ω_x, the
        nominal loop's phase crossover (:data:`PHASE_MATCH_HZ`), so the time-scaled loop keeps the
        nominal margins whatever the mix of lag and delay."""
        w = 2.0 * math.pi * PHASE_MATCH_HZ
        tau, dead = self.loop_tau_s, self.loop_dead_s

        def phase(lam: float) -> float:
            return math.atan(lam * w * tau) + lam * w * dead

        target = math.atan(w * NOMINAL_VALVE_TAU_S) + w * NOMINAL_DEAD_S
        if phase(1.0) <= target:
            return 1.0
        return float(optimize.brentq(lambda lam: phase(lam) - target, 1e-4, 1.0, xtol=1e-6))

    def to_dict(self) -> dict[str, Any]:
        d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
        if not math.isfinite(self.length_noise_m):
            d["length_noise_m"] = None  # JSON has no NaN (a database's JSON column refuses it)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Calibration:
        if not isinstance(d, dict):
            raise ValueError("a calibration must be a JSON object")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown calibration field(s) {unknown}")
        missing = sorted(
            k for k, f in cls.__dataclass_fields__.items() if k not in d and f.default is dataclasses.MISSING
        )
        if missing:
            raise ValueError(f"calibration field(s) {missing} missing")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        if kw.get("length_noise_m", 0.0) is None:
            kw["length_noise_m"] = math.nan
        return cls(**kw)  # type: ignore[arg-type]

    def unusable_reason(self) -> str | None:
        """Why this calibration must not set a patient's controller (None: it may): the fit explains
        too little of the measured torque, or the inertia or the holding torque is too uncertain."""
        if not all(math.isfinite(float(v)) for v in (self.inertia_kgm2, self.inertia_se, self.fit_r2)):
            return "the fit did not converge"
        if self.inertia_kgm2 <= 0.0:
            return "the estimated inertia is not positive"
        if self.inertia_se > MAX_INERTIA_REL_SE * self.inertia_kgm2:
            return (
                f"the inertia is too uncertain (±{100 * self.inertia_se / self.inertia_kgm2:.0f} %, "
                f"at most {100 * MAX_INERTIA_REL_SE:.0f} %)"
            )
        if self.fit_r2 < MIN_FIT_R2:
            return (
                f"the model explains only {100 * self.fit_r2:.0f} % of the measured torque "
                f"(at least {100 * MIN_FIT_R2:.0f} % is needed)"
            )
        if self.holding_se_nm > MAX_HOLDING_SE_NM:
            return f"the holding torque is too uncertain (±{self.holding_se_nm:.2f} N·m)"
        return None

    def holding_at(self, theta_deg: np.ndarray | float) -> np.ndarray:
        """The calibrated holding torque at ``theta_deg`` [N·m]."""
        r = np.radians(np.asarray(theta_deg, float))
        return self.g_sin_nm * np.sin(r) + self.g_cos_nm * np.cos(r) + self.k_lin_nm_per_rad * r + self.c0_nm

    def feedforward(self) -> ModelFeedforward:
        return ModelFeedforward(
            inertia_kgm2=max(self.inertia_kgm2, 0.0),
            damping_nms_per_rad=self.damping_nms_per_rad,
            coulomb_nm=max(self.coulomb_nm, 0.0),
            g_sin_nm=self.g_sin_nm,
            g_cos_nm=self.g_cos_nm,
            k_lin_nm_per_rad=self.k_lin_nm_per_rad,
            c0_nm=self.c0_nm,
            preview_s=min(self.loop_lag_s, 0.2),
        )

    def controller(
        self, base: ControllerParams | None = None, law: ScheduleLaw | None = None
    ) -> ControllerParams:
        """The session controller for this arm: CMAC + PID (eq. 41) with gains scheduled on the
        calibrated inertia and loop lag, the model feedforward, and the CMAC's preview at the loop's lag."""
        return scheduled_controller(self, base, law)

    def summary(self) -> dict[str, str]:
        """The calibration in a therapist's words."""
        lo, mid, hi = self.holding_torque_nm
        return {
            "arm": f"the arm and forearm weigh like {self.inertia_kgm2 * 1000:.0f} g·m² of inertia",
            "holding": f"holding the arm takes {lo:.2f} N·m at {self.holding_angles_deg[0]:.0f}°, "
            f"{mid:.2f} N·m at {self.holding_angles_deg[1]:.0f}° and {hi:.2f} N·m at "
            f"{self.holding_angles_deg[2]:.0f}°",
            "valves": f"the valves answer in about {1000 * self.loop_lag_s:.0f} ms",
            "quality": f"the model explains {100 * self.fit_r2:.0f} % of the measured muscle torque",
        }


# -- estimation -------------------------------------------------------------------------------------------


def _first_order(u: np.ndarray, p0: float, tau: float, dead: int, dt: float) -> np.ndarray:
    a = math.exp(-dt / tau)
    ud = np.concatenate((np.full(dead, u[0]), u[: len(u) - dead])) if dead > 0 else u
    y, _ = signal.lfilter([1.0 - a], [1.0, -a], ud, zi=[a * p0])
    return y


def fit_valve(p_cmd: np.ndarray, p: np.ndarray, dt: float) -> tuple[float, float, float]:
    """(time constant [s], dead time [s], R²) of P following clip(P_cmd, 0, ·) through a first-order lag
    and a delay: a grid over the delay and a bounded scalar search over the time constant."""
    u = np.clip(p_cmd, 0.0, None)
    var = float(np.var(p))
    best = (math.inf, 0.01, 0)
    for dead in range(0, 41):

        def cost(log_tau: float, dead: int = dead) -> float:
            return float(np.mean((_first_order(u, p[0], math.exp(log_tau), dead, dt) - p) ** 2))

        r = optimize.minimize_scalar(cost, bounds=(math.log(1e-3), math.log(0.3)), method="bounded")
        if r.fun < best[0]:
            best = (float(r.fun), math.exp(float(r.x)), dead)
    mse, tau, dead = best
    return tau, dead * dt, 1.0 - mse / var if var > 0 else 0.0


def muscle_torques_nm(
    theta_deg: np.ndarray, p1_bar: np.ndarray, p2_bar: np.ndarray, elbow: ElbowParams
) -> tuple[np.ndarray, np.ndarray]:
    """The biceps' and the triceps' torque magnitudes the controller's muscle model reads from the
    pressures at the measured angle (eqs. 4-5, 18-20; tendons only pull; the viscoelastic modules are
    left to the damping term). The joint torque is their difference."""
    th = np.radians(theta_deg)
    x1, x2 = contractions(th, elbow)
    b, t = elbow.biceps, elbow.triceps
    t1 = np.maximum(0.0, active_force(x1, p1_bar, b) - b.k_n_per_m * x1)
    t2 = np.maximum(0.0, active_force(x2, p2_bar, t) - t.k_n_per_m * x2)
    return t1 * moment_arm_biceps(th, elbow), t2 * elbow.d3_m


def _band(x: np.ndarray, dt: float, lo_hz: float = 3.0, hi_hz: float = 12.0) -> np.ndarray:
    sos = signal.butter(2, (lo_hz, hi_hz), btype="bandpass", fs=1.0 / dt, output="sos")
    return signal.sosfiltfilt(sos, x, axis=0)


def _smooth(x: np.ndarray, dt: float, hz: float) -> np.ndarray:
    sos = signal.butter(4, hz, fs=1.0 / dt, output="sos")
    return signal.sosfiltfilt(sos, x)


def estimate(data: CalibrationData, elbow: ElbowParams | None = None, skip_s: float = 1.5) -> Calibration:
    """The arm's calibration from a calibration run's record (see the module docstring)."""
    elbow = elbow or ElbowParams()
    dt = float(np.median(np.diff(data.t_s)))
    keep = data.t_s >= data.t_s[0] + skip_s
    if keep.sum() < 1000:
        raise ValueError("calibration data: too little motion after the first 1.5 s")
    vt, vd, vr = [], [], []
    for cmd, p in ((data.p1_cmd_bar, data.p1_bar), (data.p2_cmd_bar, data.p2_bar)):
        tau, dead, r2 = fit_valve(cmd[keep], p[keep], dt)
        vt.append(tau)
        vd.append(dead)
        vr.append(r2)

    t1, t2 = muscle_torques_nm(data.theta_deg, data.p1_bar, data.p2_bar, elbow)
    th_f = _smooth(data.theta_deg, dt, 12.0)
    tau_f = _smooth(t1 - t2, dt, 12.0)
    best: tuple[float, int, np.ndarray, np.ndarray, np.ndarray] | None = None
    for lat in range(0, 16):
        # the angle is seen `lat` periods late: compare it with the torque of `lat` periods before
        th = np.radians(th_f[lat:])
        y = tau_f[: len(tau_f) - lat]
        k = keep[lat:]
        om = np.gradient(th, dt)
        al = np.gradient(om, dt)
        # the holding torque as g_s sin θ + g_c cos θ: over a clinical range it also carries the tissue's
        # stiffness, and unlike a free polynomial it stays bounded outside the calibrated range
        X = np.column_stack((al, om, np.tanh(om / 0.05), np.sin(th), np.cos(th)))[k]
        coef, *_ = np.linalg.lstsq(X, y[k], rcond=None)
        res = y[k] - X @ coef
        sse = float(res @ res)
        if best is None or sse < best[0]:
            best = (sse, lat, coef, X, res)
    assert best is not None
    sse, lat, coef, X, res = best
    yk = X @ coef + res
    r2 = 1.0 - sse / float(np.sum((yk - yk.mean()) ** 2))
    # standard errors, with the residuals' correlation over the filter's span (~1/(2·12 Hz)) counted
    n_eff = max(len(res) * dt * 24.0, 10.0)
    s2 = sse / len(res)
    cov = np.zeros((7, 7))
    cov[:5, :5] = np.linalg.pinv(X.T @ X) * s2 * (len(res) / n_eff)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    J, C, Fc, gs, gc = (float(v) for v in coef)
    kl = c0 = 0.0

    lo, hi = float(np.percentile(data.theta_deg[keep], 5)), float(np.percentile(data.theta_deg[keep], 95))
    angles = (lo, 0.5 * (lo + hi), hi)
    hold = []
    for a in angles:
        r = math.radians(a)
        hold.append(gs * math.sin(r) + gc * math.cos(r) + kl * r + c0)
    # the holding torque's standard error from the static columns' covariance, at mid-range
    rm = math.radians(angles[1])
    v = np.array([0, 0, 0, math.sin(rm), math.cos(rm), rm, 1.0])
    hold_se = float(math.sqrt(max(v @ cov @ v, 0.0)))
    # gravity alone: G sin(θ + β) through the holding torque over the range
    grid = np.radians(np.linspace(lo, hi, 50))
    h = gs * np.sin(grid) + gc * np.cos(grid) + kl * grid + c0
    A = np.column_stack((np.sin(grid), np.cos(grid)))
    (a1, a2), *_ = np.linalg.lstsq(A, h, rcond=None)
    noise_m, rate_hz = _length_sensors(data, dt)
    return Calibration(
        inertia_kgm2=J,
        inertia_se=float(se[0]),
        damping_nms_per_rad=C,
        coulomb_nm=Fc,
        g_sin_nm=gs,
        g_cos_nm=gc,
        k_lin_nm_per_rad=kl,
        c0_nm=c0,
        holding_angles_deg=angles,
        holding_torque_nm=tuple(hold),  # type: ignore[arg-type]
        holding_se_nm=hold_se,
        gravity_nm=float(math.hypot(a1, a2)),
        gravity_beta_deg=float(math.degrees(math.atan2(a2, a1))),
        valve_tau_s=(vt[0], vt[1]),
        valve_dead_s=(vd[0], vd[1]),
        valve_fit_r2=(vr[0], vr[1]),
        sensor_latency_s=lat * dt,
        fit_r2=float(r2),
        theta_min_deg=float(np.min(data.theta_deg[keep])),
        theta_max_deg=float(np.max(data.theta_deg[keep])),
        length_noise_m=noise_m,
        length_rate_hz=rate_hz,
    )


def _length_sensors(data: CalibrationData, dt: float) -> tuple[float, float]:
    """The length sensors' noise [m] and sample rate [Hz] from the calibration's closing hold (its last
    :data:`STILL_S`, where the arm barely moves)."""
    n = int(round(STILL_S / dt))
    tail = [x[-n:] for x in (data.x1_m, data.x2_m)]
    noise_m = float(np.mean([sensor_noise(x) for x in tail]))
    return noise_m, float(1.0 / (dt * np.mean([hold_periods(x) for x in tail])))


def data_from_channels(ch: dict[str, np.ndarray]) -> CalibrationData:
    """A calibration run's record from its stored telemetry channels (the engine's names): the rows
    while the run was energised and running (``state`` 2)."""
    need = ("t_s", "state", "theta_deg", "x1_m", "x2_m", "p1_bar", "p2_bar", "p1_cmd_bar", "p2_cmd_bar")
    missing = [k for k in need if k not in ch]
    if missing:
        raise ValueError(f"the run's telemetry has no {', '.join(missing)}")
    keep = np.asarray(ch["state"], float) == 2.0
    return CalibrationData(*(np.asarray(ch[k], float)[keep] for k in need if k != "state"))


# -- does a later session still match the calibration? -------------------------------------------------

# a session's holding torque may differ from the calibration's by at most this much before the product
# warns (N·m, and as a share of the calibrated holding torque); within it: the two fits' spread on one arm
MISMATCH_ABS_NM = 0.08
MISMATCH_REL = 0.10
MOVING_DEG_S = 5.0
CHECK_BAND_DEG = 5.0


@dataclass(frozen=True)
class CalibrationCheck:
    """How a session's record compares with the calibration its controller came from. ``checked``:
    whether the session had enough motion inside the calibrated range to tell; ``angles_deg``: where the
    holding torque was compared; ``session_nm`` and ``calibration_nm``: the holding torque there, as the
    session's record and as the calibration found it; ``mismatch``: the difference is past the tolerance
    (``tolerance_nm`` at each angle)."""

    checked: bool
    mismatch: bool
    angles_deg: tuple[float, ...] = ()
    session_nm: tuple[float, ...] = ()
    calibration_nm: tuple[float, ...] = ()
    tolerance_nm: tuple[float, ...] = ()
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def check_session(
    cal: Calibration, ch: dict[str, np.ndarray], elbow: ElbowParams | None = None
) -> CalibrationCheck:
    """Whether the arm and patient of a session (its telemetry channels ``ch``) still behave as ``cal``
    found them: the torque the muscle model reads from the session's pressures, less the calibrated
    inertia, damping and friction, fitted as a holding torque g_s sin θ + g_c cos θ on the samples that
    move within :data:`CHECK_BAND_DEG` of the calibrated range's middle, and compared with the
    calibration's there. A heavier or lighter forearm, a changed tissue stiffness or a muscle whose force
    changed all show there. A session that does not pass through the middle of the range is not checked."""
    elbow = elbow or ElbowParams()
    need = ("t_s", "state", "theta_deg", "p1_bar", "p2_bar")
    if any(k not in ch for k in need):
        return CalibrationCheck(False, False, reason="the session's record has no pressures or angles")
    keep_run = np.asarray(ch["state"], float) == 2.0
    t = np.asarray(ch["t_s"], float)[keep_run]
    if t.size < 3000 or np.any(np.diff(t) <= 0):
        return CalibrationCheck(False, False, reason="the session was too short to compare")
    dt = float(np.median(np.diff(t)))
    th_deg = np.asarray(ch["theta_deg"], float)[keep_run]
    p1 = np.asarray(ch["p1_bar"], float)[keep_run]
    p2 = np.asarray(ch["p2_bar"], float)[keep_run]
    if not (np.all(np.isfinite(th_deg)) and np.all(np.isfinite(p1)) and np.all(np.isfinite(p2))):
        return CalibrationCheck(False, False, reason="the session's record has gaps")
    t1, t2 = muscle_torques_nm(th_deg, p1, p2, elbow)
    lat = max(0, int(round(cal.sensor_latency_s / dt)))
    th_f = _smooth(th_deg, dt, 12.0)[lat:]
    tau_f = _smooth(t1 - t2, dt, 12.0)[: t.size - lat]
    th = np.radians(th_f)
    om = np.gradient(th, dt)
    al = np.gradient(om, dt)
    dyn = (
        max(cal.inertia_kgm2, 0.0) * al
        + cal.damping_nms_per_rad * om
        + max(cal.coulomb_nm, 0.0) * np.tanh(om / 0.05)
    )
    # compared where the calibration is sure: around the middle of its range, where its sinusoids dwell.
    # Away from it a patient's own effort and tone shape the calibration's holding torque differently
    # from a session's (the simulated mild and moderate patients: the slopes differ, the middle agrees)
    mid = 0.5 * (cal.theta_min_deg + cal.theta_max_deg)
    skip = int(1.0 / dt)  # the soft start
    # while the arm rests, static friction holds any torque within ±F_c: only moving samples tell
    inside = (np.abs(th_f - mid) <= CHECK_BAND_DEG) & (np.abs(om) > math.radians(MOVING_DEG_S))
    inside[:skip] = False
    if inside.sum() < 1000:
        return CalibrationCheck(
            False,
            False,
            reason=f"the session did not move through the calibrated mid-range "
            f"({mid - CHECK_BAND_DEG:.0f}-{mid + CHECK_BAND_DEG:.0f}°)",
        )
    y = (tau_f - dyn)[inside]
    X = np.column_stack((np.sin(th), np.cos(th)))[inside]
    (gs, gc), *_ = np.linalg.lstsq(X, y, rcond=None)
    r = math.radians(mid)
    sess = float(gs * math.sin(r) + gc * math.cos(r))
    calib = float(cal.holding_at(mid))
    tol = max(MISMATCH_ABS_NM, MISMATCH_REL * abs(calib))
    return CalibrationCheck(
        True,
        abs(sess - calib) > tol,
        (round(mid, 2),),
        (round(sess, 4),),
        (round(calib, 4),),
        (round(tol, 4),),
        "",
    )


# -- the scheduled controller ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScheduleLaw:
    """How a calibration sets the controller (docs/model.md, "The session controller after a calibration").

    The loop is scaled in time by λ (:meth:`Calibration.time_scale`) and in torque by ρ' (ρ = J/J_nominal
    for a lighter arm; above ``inertia_knee`` it grows as ρ^``inertia_exponent``: the muscles' series
    compliance with a heavy forearm): kp ∝ ρ'λ², kd ∝ ρ'λ, ki ∝ ρ'λ^``integral_exponent`` while the arm
    moves and ρ'λ^``hold_integral_exponent`` while the plan holds still; ``margin`` scales the nominal
    design's gains. The CMAC's ε gains scale as the loop (k_p ∝ λ², k_d ∝ λ), its learning rate as
    ρ'λ·``eta_scale``, its preview is the loop's lag. ``sensing_delay``: compare the measurement with the
    reference of the calibrated latency ago."""

    margin: float = 0.8
    eta_scale: float = 1.0
    preview_scale: float = 1.0
    feedforward: bool = True
    inertia_exponent: float = 0.5
    inertia_knee: float = 1.0
    sensing_delay: bool = True
    integral_exponent: float = 2.0
    hold_integral_exponent: float = 1.0

    def __post_init__(self) -> None:
        check_range("margin", self.margin, 0.05, 2.0)
        check_range("inertia_exponent", self.inertia_exponent, 0.0, 1.0)
        check_range("inertia_knee", self.inertia_knee, 1.0, 100.0)
        check_range("eta_scale", self.eta_scale, 0.0, 10.0)
        check_range("preview_scale", self.preview_scale, 0.0, 3.0)
        check_range("integral_exponent", self.integral_exponent, 0.0, 4.0)
        # the holding integral is never slower than the moving one (λ ≤ 1)
        check_range("hold_integral_exponent", self.hold_integral_exponent, 0.0, self.integral_exponent)


def scheduled_controller(
    cal: Calibration, base: ControllerParams | None = None, law: ScheduleLaw | None = None
) -> ControllerParams:
    base = base or ControllerParams()
    law = law or ScheduleLaw()
    lam = cal.time_scale()
    rho = max(cal.inertia_kgm2, 0.3 * NOMINAL_INERTIA_KGM2) / NOMINAL_INERTIA_KGM2
    knee = law.inertia_knee
    if rho > knee:
        rho = knee * (rho / knee) ** law.inertia_exponent
    m = law.margin
    pid = replace(
        base.pid1,
        kp=ARM_PID["kp"] * m * rho * lam**2,
        ki=ARM_PID["ki"] * m * rho * lam**law.integral_exponent,
        kd=ARM_PID["kd"] * m * rho * lam,
    )
    from control_core.controllers.joint import ARM_CMAC

    preview = min(0.2, law.preview_scale * cal.loop_lag_s)
    cm: dict[str, Any] = {
        "eta": ARM_CMAC["eta"] * rho * lam * law.eta_scale,
        "kp_eps": ARM_CMAC["kp_eps"] * lam**2,
        "kd_eps": ARM_CMAC["kd_eps"] * lam,
        "preview_s": preview,
    }
    c1, c2 = (default_cmac(base.elbow, k, base.cmac_inputs, **cm) for k in (0, 1))
    ff = replace(cal.feedforward(), preview_s=preview) if law.feedforward else None
    # the differentiator as wide as the measured sensor noise allows (control_core.controllers.noise)
    filter_hz = base.filter_hz
    if math.isfinite(cal.length_noise_m):
        filter_hz = min(
            base.filter_hz, differentiator_hz(pid.kp, pid.kd, cal.length_noise_m, cal.length_rate_hz)
        )
    sensing = min(max(cal.sensor_latency_s, 0.0), 0.1) if law.sensing_delay else 0.0
    return replace(
        base,
        pid1=pid,
        pid2=pid,
        cmac1=c1,
        cmac2=c2,
        feedforward=ff,
        filter_hz=filter_hz,
        sensing_delay_s=sensing,
        hold_ki_factor=min(10.0, lam ** (law.hold_integral_exponent - law.integral_exponent)),
    )


# -- on the simulated arm --------------------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationRun:
    """A calibration on the simulated arm: the estimates, the record they came from, whether the
    instability guard intervened (a calibration that made the arm oscillate is not used)."""

    calibration: Calibration
    data: CalibrationData
    guard_tripped: bool


def run_calibration(
    plant: Any,
    theta_min_deg: float = 0.0,
    theta_max_deg: float = 40.0,
    speed_cap_deg_s: float = 60.0,
    base: ControllerParams | None = None,
) -> CalibrationRun:
    """Calibrate on the simulated ``plant`` (a :class:`~control_core.plant.PlantParams`) inside the
    patient's range and speed cap, the patient relaxed. The pressures are read with the plant's sensor
    noise."""
    from control_core.plant import rest_angle_deg
    from control_core.simulate import simulate_session

    seq = calibration_sequence(theta_min_deg, theta_max_deg, speed_cap_deg_s, rest_angle_deg(plant))
    s = seq.sample(1e-3)
    ref = np.stack([s.theta_deg, s.dtheta_deg_s, s.ddtheta_deg_s2], axis=1)
    # the patient is asked to relax while the arm calibrates: no voluntary effort (spasticity stays)
    r = simulate_session(ref, plant, calibration_controller(base), voluntary=False)
    rng = np.random.default_rng(plant.seed + 7)
    sig = plant.sensors.pressure_noise_bar
    # the lengths as their sensors read them: a noisy sample every camera frame, held until the next
    hold = max(1, int(round(1.0 / (plant.sensors.mocap_rate_hz * 1e-3))))
    n = len(ref)

    def read_length(x: np.ndarray) -> np.ndarray:
        frames = x[::hold] + plant.sensors.length_noise_m * rng.standard_normal(x[::hold].size)
        return np.repeat(frames, hold)[:n]

    data = CalibrationData(
        r["t_s"],
        r["theta_meas_deg"],
        read_length(r["x1_m"]),
        read_length(r["x2_m"]),
        r["p1_bar"] + sig * rng.standard_normal(len(ref)),
        r["p2_bar"] + sig * rng.standard_normal(len(ref)),
        r["p1_cmd_bar"],
        r["p2_cmd_bar"],
    )
    return CalibrationRun(
        estimate(data, (base or ControllerParams()).elbow), data, r.guard_trip_s is not None
    )


def force_map_scale(plant: Any, elbow: ElbowParams | None = None) -> float:
    """The plant's muscles' mean force-map scale against the controller's model (1: as modelled)."""
    elbow = elbow or ElbowParams()
    s1 = plant.elbow.biceps.fa_coef[2] / elbow.biceps.fa_coef[2]
    s2 = plant.elbow.triceps.fa_coef[2] / elbow.triceps.fa_coef[2]
    return 0.5 * (s1 + s2)


def calibration_truth(plant: Any, angles_deg: tuple[float, ...]) -> dict[str, Any]:
    """What a calibration of ``plant`` should find, physically and in the controller's model frame
    (divided by :func:`force_map_scale`): effective inertia at the middle angle, holding torque at each
    angle, the amplitude of the arm's gravity torque (link and forearm), valve time constant (None for
    switching valves, which have none), dead time, sensor latency."""
    from control_core.patient import pack_patient
    from control_core.plant import gravity_torque_nm

    e, pt = plant.elbow, plant.patient
    mid = math.radians(angles_deg[len(angles_deg) // 2])
    lf = float(moment_arm_biceps(mid, e))
    j = e.inertia_kgm2 + pt.limb_inertia_kgm2 + e.biceps.m_eq_kg * lf**2 + e.triceps.m_eq_kg * e.d3_m**2
    ppk = pack_patient(pt)
    hold = []
    for a in angles_deg:
        r = math.radians(a)
        passive = -ppk[3] * (r - ppk[4])  # PT_K, PT_REST
        hold.append(-(gravity_torque_nm(r, plant) + passive))
    s = force_map_scale(plant)
    weight = (e.forearm_mass_kg * e.com_distance_m + pt.limb_mass_kg * pt.limb_com_m) * e.gravity_mps2
    model_hold = tuple(
        _model_frame_holding(plant, math.radians(a), h) for a, h in zip(angles_deg, hold, strict=True)
    )
    return {
        "inertia_kgm2": j,
        "inertia_model_frame_kgm2": j / s,
        "holding_torque_nm": tuple(hold),
        "holding_torque_model_frame_nm": model_hold,
        "gravity_amplitude_nm": weight,
        "gravity_amplitude_model_frame_nm": weight / s,
        "valve_tau_s": plant.valves.tau_s if plant.valves.mode == "proportional" else None,
        "valve_mode": plant.valves.mode,
        "dead_time_s": plant.link_delay_s,
        "sensor_latency_s": plant.sensors.mocap_latency_s,
        "force_map_scale": s,
    }


def _model_frame_holding(plant: Any, th: float, tau_true: float, base_bar: float = 2.0) -> float:
    """The holding torque as the controller's muscle model reads it: the pressures that hold the true
    arm at ``th`` when shared as the model feedforward shares them (``model_feedforward_o``), read back
    through the nominal muscle model. Equal to ``tau_true`` when the muscles are as modelled."""
    nominal = ElbowParams()
    x1, x2 = contractions(th, plant.elbow)
    m1 = float(moment_arm_biceps(th, nominal))
    m2 = -nominal.d3_m

    def torque(e: ElbowParams, p1: float, p2: float) -> float:
        b, t = e.biceps, e.triceps
        t1 = max(0.0, float(active_force(x1, p1, b)) - b.k_n_per_m * x1)
        t2 = max(0.0, float(active_force(x2, p2, t)) - t.k_n_per_m * x2)
        return t1 * m1 + t2 * m2

    from control_core.pam import fa

    fa1 = max(float(fa(x1, nominal.biceps)), 1.0)
    fa2 = max(float(fa(x2, nominal.triceps)), 1.0)

    def pressures(d: float) -> tuple[float, float]:
        return base_bar + 0.5 * d / (fa1 * m1), base_bar + 0.5 * d / (fa2 * m2)

    # the true torque is affine in d: solve from two points
    t0 = torque(plant.elbow, *pressures(0.0))
    t1_ = torque(plant.elbow, *pressures(1.0))
    d = (tau_true - t0) / (t1_ - t0)
    return torque(nominal, *pressures(d))
