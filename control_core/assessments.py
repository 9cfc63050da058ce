"""Robot assessments of the elbow on a simulated patient: a trajectory inside the patient's allowed range and
speed cap, run in closed loop, and an analysis of the patient's torque (:mod:`control_core.torque`).

- :func:`passive_rom`: the relaxed arm moved slowly into flexion, then extension, until the patient's
  resistance reaches a set torque or the allowed limit (a causal stop rule on the running estimate).
- :func:`stretch_resistance`: Tardieu-like fast extensions at several speeds with slow returns: the
  velocity-dependent torque slope (N·m·s/rad above a threshold speed) and the catch angle.
- :func:`isometric_strength`: the arm holds at several angles while the patient pushes (flexion) and pulls
  (extension) with full effort; the torque above the relaxed torque at the same angle.
- :func:`retest_scores`, :func:`icc`: ICC(2,1) or ICC(3,1) of repeated assessments.

Each returns :class:`Assessment` whose :class:`Finding` rows hold the estimate beside the simulated truth
and the tolerance. A plan that cannot be done inside the limits (range too narrow, speed cap too low) is
refused with a ValueError naming the limit, before anything runs.

Active range of motion is not assessed: the simulated patient's voluntary torque only acts towards the
controller's reference (it helps the motion), and the controller has no transparent mode in which the
patient could move the arm on their own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from control_core.controllers.joint import ControllerParams
from control_core.elbow import contractions
from control_core.errors import check_range
from control_core.patient import PT_B, PT_K, PT_REST, PT_VOL, PT_WTH, pack_patient
from control_core.plant import PlantParams, rest_angle_deg
from control_core.sensors import normal_pair_k
from control_core.simulate import SimResult, simulate_session
from control_core.torque import EstimatorSettings, TorqueEstimate, TorqueModel, estimate_patient_torque

DT_S = 1e-3
# a move's cosine acceleration (and deceleration) phase [s]: shorter ones make the fast stretches trip
# some calibrated arms' instability guard
ACCEL_S = 0.15
SLOW_DEG_S = 10.0  # slow moves: below every patient's spastic threshold (20-60 deg/s in the population)
KINDS = ("prom", "stretch", "isometric", "torque")


@dataclass(frozen=True)
class AssessmentLimits:
    """The patient's allowed range [deg] and speed cap [deg/s] (from the prescription)."""

    theta_min_deg: float = -5.0
    theta_max_deg: float = 55.0
    speed_cap_deg_s: float = 150.0

    def __post_init__(self) -> None:
        check_range("theta_min_deg", self.theta_min_deg, -90.0, 170.0, "deg")
        check_range("theta_max_deg", self.theta_max_deg, -90.0, 170.0, "deg")
        check_range("speed_cap_deg_s", self.speed_cap_deg_s, 0.1, 600.0, "deg/s")
        if self.theta_max_deg <= self.theta_min_deg:
            raise ValueError(
                f"theta_max_deg={self.theta_max_deg:g} must be above theta_min_deg={self.theta_min_deg:g}"
            )

    def within(self, plant: PlantParams) -> AssessmentLimits:
        """These limits, refused when they leave the device's own range."""
        e = plant.elbow
        if self.theta_min_deg < e.theta_min_deg or self.theta_max_deg > e.theta_max_deg:
            raise ValueError(
                f"the allowed range {self.theta_min_deg:g}..{self.theta_max_deg:g} deg leaves the device's "
                f"range {e.theta_min_deg:g}..{e.theta_max_deg:g} deg"
            )
        return self


@dataclass(frozen=True)
class Finding:
    """One assessed quantity: the estimate, the simulated truth, the tolerance (same unit) and the
    estimate's standard deviation; None where a quantity does not exist (no catch)."""

    quantity: str
    unit: str
    estimate: float | None
    truth: float | None
    tolerance: float
    sd: float = 0.0

    @property
    def met(self) -> bool:
        if self.estimate is None or self.truth is None:
            return self.estimate is None and self.truth is None
        return abs(self.estimate - self.truth) <= self.tolerance

    def to_dict(self) -> dict[str, Any]:
        return {
            "quantity": self.quantity,
            "unit": self.unit,
            "estimate": self.estimate,
            "truth": self.truth,
            "tolerance": self.tolerance,
            "sd": self.sd,
            "met": self.met,
        }


@dataclass(frozen=True)
class Assessment:
    """An assessment's findings, its run's length [s] and notes (what limited it)."""

    kind: str
    findings: tuple[Finding, ...]
    duration_s: float
    notes: tuple[str, ...] = ()
    details: dict[str, Any] = field(default_factory=dict, compare=False)

    def finding(self, quantity: str) -> Finding:
        for f in self.findings:
            if f.quantity == quantity:
                return f
        raise KeyError(quantity)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "duration_s": self.duration_s,
            "findings": [f.to_dict() for f in self.findings],
            "notes": list(self.notes),
        }


# --- trajectories ---------------------------------------------------------------------------------------


def _move(a: float, b: float, v: float) -> np.ndarray:
    """A move a -> b [deg] at constant speed v [deg/s] with cosine acceleration and deceleration phases
    of :data:`ACCEL_S` (shorter for a short move); rows θ, θ̇, θ̈ one a period, the end excluded."""
    d = abs(b - a)
    if d < 1e-9:
        return np.zeros((0, 3))
    sgn = 1.0 if b > a else -1.0
    ta = min(ACCEL_S, d / v)
    tc = (d - v * ta) / v  # cruise
    total = 2 * ta + tc
    t = np.arange(int(round(total / DT_S))) * DT_S
    pos, vel, acc = np.empty_like(t), np.empty_like(t), np.empty_like(t)
    w = math.pi / ta
    m1 = t < ta
    m3 = t >= ta + tc
    m2 = ~m1 & ~m3
    pos[m1] = 0.5 * v * (t[m1] - np.sin(w * t[m1]) / w)
    vel[m1] = 0.5 * v * (1 - np.cos(w * t[m1]))
    acc[m1] = 0.5 * v * w * np.sin(w * t[m1])
    pos[m2] = 0.5 * v * ta + v * (t[m2] - ta)
    vel[m2] = v
    acc[m2] = 0.0
    u = t[m3] - ta - tc
    pos[m3] = 0.5 * v * ta + v * tc + v * u - 0.5 * v * (u - np.sin(w * u) / w)
    vel[m3] = v - 0.5 * v * (1 - np.cos(w * u))
    acc[m3] = -0.5 * v * w * np.sin(w * u)
    return np.stack([a + sgn * pos, sgn * vel, sgn * acc], axis=1)


def _hold(a: float, duration_s: float) -> np.ndarray:
    n = int(round(duration_s / DT_S))
    out = np.zeros((n, 3))
    out[:, 0] = a
    return out


def _wobble(a: float, amp: float, f_hz: float, cycles: int) -> np.ndarray:
    """θ = a + amp (1 - cos 2πft)/2 for whole cycles: the joint never sticks, so the friction's sign is
    known and its mean over a cycle is nil."""
    n = int(round(cycles / f_hz / DT_S))
    t = np.arange(n) * DT_S
    w = 2 * math.pi * f_hz
    return np.stack(
        [
            a + 0.5 * amp * (1 - np.cos(w * t)),
            0.5 * amp * w * np.sin(w * t),
            0.5 * amp * w * w * np.cos(w * t),
        ],
        axis=1,
    )


def _start(plant: PlantParams, lim: AssessmentLimits) -> tuple[float, float]:
    """(the vented arm's rest angle, the nearest angle inside the allowed range) [deg]."""
    r0 = rest_angle_deg(plant)
    return r0, min(max(r0, lim.theta_min_deg), lim.theta_max_deg)


def _check_plan(ref: np.ndarray, lim: AssessmentLimits, skip: int, what: str) -> np.ndarray:
    """Refuse a plan that would leave the limits (after the first ``skip`` rows: the way in from where the
    arm rests)."""
    th, v = ref[skip:, 0], ref[:, 1]
    eps = 1e-6
    if th.size and (th.min() < lim.theta_min_deg - eps or th.max() > lim.theta_max_deg + eps):
        raise ValueError(f"{what}: the plan leaves the allowed range (internal error)")
    if np.abs(v).max() > lim.speed_cap_deg_s + eps:
        raise ValueError(f"{what}: the plan exceeds the speed cap (internal error)")
    return ref


# --- running and measuring -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """A closed-loop run of an assessment: the simulator's record, the effort applied by the patient
    [N·m], the patient's true torque (passive, spastic and effort) [N·m] and the estimate."""

    result: SimResult
    effort_nm: np.ndarray
    truth_nm: np.ndarray
    estimate: TorqueEstimate


def patient_truth(
    theta_rad: np.ndarray, omega_rad_s: np.ndarray, plant: PlantParams
) -> tuple[np.ndarray, np.ndarray]:
    """The simulated patient's (elastic, spastic) torque [N·m] along a true trajectory (patient.py)."""
    pt = pack_patient(plant.patient)
    elastic = -pt[PT_K] * (theta_rad - pt[PT_REST])
    spastic = -pt[PT_B] * np.maximum(0.0, np.abs(omega_rad_s) - pt[PT_WTH]) * np.sign(omega_rad_s)
    return elastic, spastic


def measured(result: SimResult, plant: PlantParams) -> dict[str, np.ndarray]:
    """What the arm's sensors reported each period: the motion capture's angle (latency, sample-and-hold,
    noise), the contractions at that angle (the muscles follow the joint rigidly, eqs. 2-5) and the
    pressure sensors (the chambers' pressures plus the sensors' noise, the same draws as the simulator's)."""
    th = result["theta_meas_deg"]
    x1, x2 = contractions(np.radians(th), plant.elbow)
    s = plant.sensors
    kp = np.floor(result["t_s"] * s.pressure_rate_hz + 1e-9).astype(np.int64)
    z = np.array([normal_pair_k(plant.seed + 1, int(k)) for k in kp]).reshape(-1, 2)
    return {
        "theta_deg": th,
        "x1_m": np.asarray(x1),
        "x2_m": np.asarray(x2),
        "p1_bar": result["p1_bar"] + s.pressure_noise_bar * z[:, 0],
        "p2_bar": result["p2_bar"] + s.pressure_noise_bar * z[:, 1],
    }


def run(
    plant: PlantParams,
    ref: np.ndarray,
    effort_nm: np.ndarray | None = None,
    model: TorqueModel | None = None,
    controller: ControllerParams | None = None,
    zero_phase: bool = True,
) -> Run:
    """Run ``ref`` (rows θ, θ̇, θ̈ [deg, deg/s, deg/s²]) with the relaxed patient plus an effort [N·m] under
    ``controller`` (default: the shipped one; a calibration's :meth:`Calibration.controller` for this arm)
    and estimate the patient's torque from what the sensors reported."""
    n = ref.shape[0]
    effort = np.zeros(n) if effort_nm is None else np.asarray(effort_nm, dtype=float)
    res = simulate_session(ref, plant, controller, dt_s=DT_S, tau_ext_nm=effort, voluntary=False)
    if res.guard_trip_s is not None:
        why = (
            "this arm needs its own calibration before an assessment"
            if controller is None
            else "the arm oscillated under the controller given"
        )
        raise ValueError(
            f"the controller's instability guard stopped the run at {res.guard_trip_s:.2f} s: {why}"
        )
    th = np.radians(res["theta_deg"])
    om = np.diff(th, append=th[-1]) / DT_S
    el, sp = patient_truth(th, om, plant)
    m = measured(res, plant)
    # a stop rule needs the estimate soon: the causal filter passes more (its lag ~25 ms, not ~60 ms)
    st = EstimatorSettings(
        cutoff_hz=8.0 if zero_phase else 15.0,
        pressure_noise_bar=plant.sensors.pressure_noise_bar,
        zero_phase=zero_phase,
    )
    est = estimate_patient_torque(DT_S, model=model or TorqueModel.from_plant(plant), settings=st, **m)
    return Run(res, effort, el + sp + effort, est)


def _loop_notes(r: Run) -> tuple[str, ...]:
    """What the closed loop did that bears on the figures."""
    soft = r.result.guard_softened_s
    if soft is None:
        return ()
    return (
        f"the controller's instability guard softened its gains at {soft:.2f} s (the arm oscillated): "
        "torque above the estimator's 8 Hz band is not resolved",
    )


# --- passive range of motion ------------------------------------------------------------------------------


@dataclass(frozen=True)
class PromSettings:
    """speed_deg_s: the slow move [deg/s]; stop_torque_nm: the resistance that ends it [N·m];
    confirm_s: how long the running estimate must stay above it [s]."""

    speed_deg_s: float = SLOW_DEG_S
    stop_torque_nm: float = 1.0
    confirm_s: float = 0.03

    def __post_init__(self) -> None:
        check_range("speed_deg_s", self.speed_deg_s, 1.0, 30.0, "deg/s")
        check_range("stop_torque_nm", self.stop_torque_nm, 0.1, 5.0, "N·m")
        check_range("confirm_s", self.confirm_s, 0.0, 0.5, "s")


def _prom_plan(
    r0: float, start: float, lo: float, hi: float, v: float, ends: tuple[float | None, float | None]
) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """The PROM plan and its moves' (first row, last row, direction). ``ends``: where each move stops
    (None: at the limit)."""
    parts = [_move(r0, start, v), _hold(start, 1.0)]
    moves = []
    at = start
    for direction, limit, end in ((1, hi, ends[0]), (-1, lo, ends[1])):
        target = limit if end is None else end
        first = sum(p.shape[0] for p in parts)
        mv = _move(at, target, v)
        parts.append(mv)
        moves.append((first, first + mv.shape[0], direction))
        parts += [_hold(target, 0.5), _move(target, start, 2 * v), _hold(start, 0.5)]
        at = start
    return np.concatenate(parts), moves


def _resistance(e: TorqueEstimate, a: int, b: int, direction: int) -> np.ndarray:
    """The patient's resistance to a move in ``direction`` (+1 flexion) over rows a..b [N·m], at least
    what it is whatever the friction while the joint sticks (the estimate less the friction's band)."""
    return -direction * e.patient_nm[a:b] - e.friction_band_nm[a:b]


def _first_above(r: np.ndarray, thr: float, n_confirm: int) -> int | None:
    """First index where r stays ≥ thr for n_confirm samples (its end: when a stop rule would fire)."""
    above = r >= thr
    run_len = 0
    for i, a in enumerate(above):
        run_len = run_len + 1 if a else 0
        if run_len > n_confirm:
            return i
    return None


def _crossing_angle(th_deg: np.ndarray, r: np.ndarray, thr: float) -> float | None:
    i = np.flatnonzero(r >= thr)
    if i.size == 0:
        return None
    k = int(i[0])
    if k == 0:
        return float(th_deg[0])
    w = (thr - r[k - 1]) / (r[k] - r[k - 1])
    return float(th_deg[k - 1] + w * (th_deg[k] - th_deg[k - 1]))


def prom_truth(
    plant: PlantParams, lo_deg: float, hi_deg: float, stop_torque_nm: float, speed_deg_s: float
) -> dict[str, float]:
    """The simulated patient's passive range [deg]: where their elastic and spastic torque at
    ``speed_deg_s`` reaches ``stop_torque_nm`` in flexion and in extension, inside ``lo_deg..hi_deg``
    (``flexion``, ``extension``, ``range``)."""
    pt = pack_patient(plant.patient)
    spastic = pt[PT_B] * max(0.0, math.radians(speed_deg_s) - pt[PT_WTH])
    out = {}
    for name, d in (("flexion", 1), ("extension", -1)):
        if pt[PT_K] > 0.0:
            truth = math.degrees(pt[PT_REST]) + d * math.degrees((stop_torque_nm - spastic) / pt[PT_K])
        else:
            truth = d * math.inf
        out[name] = min(max(truth, lo_deg), hi_deg)
    out["range"] = out["flexion"] - out["extension"]
    return out


def passive_rom(
    plant: PlantParams,
    limits: AssessmentLimits | None = None,
    settings: PromSettings | None = None,
    model: TorqueModel | None = None,
    controller: ControllerParams | None = None,
) -> Assessment:
    """Passive range of motion: flexion, then extension, each until the resistance reaches
    ``stop_torque_nm`` or the allowed limit. Truth: where the patient's elastic and spastic torque at the
    move's speed reaches the stop torque, or the limit."""
    lim = (limits or AssessmentLimits()).within(plant)
    st = settings or PromSettings()
    lo, hi = lim.theta_min_deg, lim.theta_max_deg
    if hi - lo < 10.0:
        raise ValueError(
            f"the allowed range {lo:g}..{hi:g} deg is too narrow for a range of motion (at least 10 deg)"
        )
    v = min(st.speed_deg_s, lim.speed_cap_deg_s)
    if v < 2.0:
        raise ValueError(
            f"the speed cap {lim.speed_cap_deg_s:g} deg/s is too low for a range of motion (at least 2 deg/s)"
        )
    r0, start = _start(plant, lim)
    if not lo + 3.0 <= start <= hi - 3.0:
        start = min(max(start, lo + 3.0), hi - 3.0)
    n_confirm = int(round(st.confirm_s / DT_S))
    ends: list[float | None] = [None, None]
    # each pass runs the plan and applies the causal stop rule to the running estimate; the simulator is
    # deterministic, so a run stopped where the rule fired equals the earlier run up to that moment
    for k in range(2):
        ref, moves = _prom_plan(r0, start, lo, hi, v, (ends[0], ends[1]))
        _check_plan(ref, lim, int(round(abs(start - r0) / v / DT_S)) + 200, "passive range of motion")
        r = run(plant, ref, model=model, controller=controller, zero_phase=False)
        a, b, d = moves[k]
        res = _resistance(r.estimate, a, b, d)
        i = _first_above(res, st.stop_torque_nm, n_confirm)
        if i is not None:
            # stop: decelerate from the reference's angle where the rule fired
            end = float(ref[a + i, 0] + d * 0.5 * v * min(ACCEL_S, abs(ref[b - 1, 0] - ref[a, 0]) / v))
            ends[k] = min(max(end, lo), hi)
    ref, moves = _prom_plan(r0, start, lo, hi, v, (ends[0], ends[1]))
    _check_plan(ref, lim, int(round(abs(start - r0) / v / DT_S)) + 200, "passive range of motion")
    r = run(plant, ref, model=model, controller=controller)
    pt = pack_patient(plant.patient)
    findings = []
    notes = []
    th_f = np.degrees(r.estimate.theta_rad)
    for (a, b, d), name, limit, stop in zip(moves, ("flexion", "extension"), (hi, lo), ends, strict=True):
        res = _resistance(r.estimate, a, b, d)
        est = _crossing_angle(th_f[a:b], res, st.stop_torque_nm)
        if est is None:  # the angle the arm got to
            est = float(th_f[a:b].max() if d > 0 else th_f[a:b].min())
            if stop is None:
                notes.append(f"{name}: the allowed limit {limit:g} deg reached without the stop torque")
            else:
                notes.append(
                    f"{name}: the offline estimate stays below the stop torque; the angle reached is given"
                )
        truth = prom_truth(plant, lo, hi, st.stop_torque_nm, v)[name]
        sd = float(np.median(r.estimate.sd_nm[a:b])) / max(pt[PT_K], 1e-3) * 180 / math.pi
        findings.append(Finding(f"prom_{name}_deg", "deg", est, truth, 2.0, min(sd, 90.0)))
        if stop is not None:
            notes.append(f"{name}: stopped at {stop:.1f} deg (resistance {st.stop_torque_nm:g} N·m)")
    findings.append(
        Finding(
            "prom_range_deg",
            "deg",
            findings[0].estimate - findings[1].estimate,  # type: ignore[operator]
            findings[0].truth - findings[1].truth,  # type: ignore[operator]
            2.0,
        )
    )
    return Assessment("prom", tuple(findings), ref.shape[0] * DT_S, (*notes, *_loop_notes(r)), {"run": r})


# --- resistance to stretch ----------------------------------------------------------------------------------


STRETCH_SPEEDS_DEG_S = (30.0, 60.0, 90.0, 120.0, 180.0)
# the smallest slope told from none [N·m·s/rad]: with no spasticity the estimate's velocity-dependent bias
# is ~0.02 N·m at 120 deg/s (docs/model.md, "Torque from the muscles and assessments")
SLOPE_FLOOR = 0.03


@dataclass(frozen=True)
class StretchSettings:
    """speeds_deg_s: the stretches' speeds (those above 90 % of the speed cap are left out);
    catch_torque_nm: the resistance above the elastic torque that marks the catch [N·m]."""

    speeds_deg_s: tuple[float, ...] = STRETCH_SPEEDS_DEG_S
    catch_torque_nm: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "speeds_deg_s",
            tuple(
                check_range(f"speeds_deg_s[{i}]", s, 5.0, 400.0, "deg/s")
                for i, s in enumerate(self.speeds_deg_s)
            ),
        )
        check_range("catch_torque_nm", self.catch_torque_nm, 0.02, 2.0, "N·m")


def _hinge_fit(speed: np.ndarray, excess: np.ndarray, w_max: float) -> tuple[float, float]:
    """(B, ω_th) minimising Σ (excess - B max(0, speed - ω_th))² with B ≥ 0 (ω_th on a 0.5 deg/s grid)."""
    best = (math.inf, 0.0, 0.0)
    for w in np.arange(0.0, w_max, math.radians(0.5)):
        h = np.maximum(0.0, speed - w)
        hh = float(h @ h)
        if hh <= 0.0:
            continue
        b = max(0.0, float(h @ excess) / hh)
        sse = float(np.sum((excess - b * h) ** 2))
        if sse < best[0]:
            best = (sse, b, float(w))
    return best[1], best[2]


def stretch_resistance(
    plant: PlantParams,
    limits: AssessmentLimits | None = None,
    settings: StretchSettings | None = None,
    model: TorqueModel | None = None,
    controller: ControllerParams | None = None,
) -> Assessment:
    """Fast extensions (stretching the flexors) from the top to the bottom of the range at each speed,
    each followed by a slow return. The elastic torque is fitted on the slow returns (linear in θ); the
    resistance above it during the stretches is fitted as B max(0, |θ̇| - ω_th): B is the
    velocity-dependent torque slope [N·m·s/rad]. The catch angle is where, in the fastest stretch, that
    resistance first exceeds ``catch_torque_nm``."""
    lim = (limits or AssessmentLimits()).within(plant)
    st = settings or StretchSettings()
    lo, hi = lim.theta_min_deg, lim.theta_max_deg
    if hi - lo < 20.0:
        raise ValueError(f"the range {lo:g}..{hi:g} deg is too narrow for a stretch test (at least 20 deg)")
    speeds = sorted(s for s in st.speeds_deg_s if s <= 0.9 * lim.speed_cap_deg_s)
    if len(speeds) < 3:
        raise ValueError(
            f"the speed cap {lim.speed_cap_deg_s:g} deg/s allows {len(speeds)} of the stretch speeds "
            f"{', '.join(f'{s:g}' for s in st.speeds_deg_s)} deg/s (each at most 90 % of the cap); "
            "a stretch test needs at least 3"
        )
    v_slow = min(SLOW_DEG_S, 0.9 * lim.speed_cap_deg_s)
    r0, start = _start(plant, lim)
    parts = [_move(r0, start, v_slow), _move(start, hi, v_slow), _hold(hi, 1.0)]
    fast, slow = [], []
    for v in speeds:
        i0 = sum(p.shape[0] for p in parts)
        mv = _move(hi, lo, v)
        fast.append((i0, i0 + mv.shape[0] + 200, v))
        parts += [mv, _hold(lo, 0.5)]
        i1 = sum(p.shape[0] for p in parts)
        back = _move(lo, hi, v_slow)
        slow.append((i1 + int(ACCEL_S / DT_S), i1 + back.shape[0] - int(ACCEL_S / DT_S)))
        parts += [back, _hold(hi, 0.5)]
    ref = np.concatenate(parts)
    _check_plan(ref, lim, int(round(abs(start - r0) / v_slow / DT_S)), "stretch test")
    r = run(plant, ref, model=model, controller=controller)
    e = r.estimate
    idx_slow = np.concatenate([np.arange(a, b) for a, b in slow])
    coef = np.polyfit(e.theta_rad[idx_slow], e.patient_nm[idx_slow], 1)
    excess = e.patient_nm - np.polyval(coef, e.theta_rad)  # resisting extension: positive
    idx_fast = np.concatenate([np.arange(a, min(b, ref.shape[0])) for a, b, _ in fast])
    sel = idx_fast[e.omega_rad_s[idx_fast] < 0.0]
    b_est, w_est = _hinge_fit(-e.omega_rad_s[sel], excess[sel], math.radians(0.9 * speeds[-1]))
    pt = pack_patient(plant.patient)
    b_true = float(pt[PT_B])
    # the catch in the fastest stretch: estimate from the estimate, truth from the true spastic torque
    a, b, _ = fast[-1]
    b = min(b, ref.shape[0])
    th_true = np.radians(r.result["theta_deg"])
    _, sp_true = patient_truth(th_true, np.diff(th_true, append=th_true[-1]) / DT_S, plant)
    catch_est = _crossing_angle(np.degrees(e.theta_rad[a:b]), excess[a:b], st.catch_torque_nm)
    catch_true = _crossing_angle(r.result["theta_deg"][a:b], sp_true[a:b], st.catch_torque_nm)
    per_speed = {}
    for a_, b_, v in fast:
        b_ = min(b_, ref.shape[0])
        cruise = slice(a_ + int(ACCEL_S / DT_S), a_ + int((hi - lo) / v / DT_S))
        per_speed[v] = float(np.mean(excess[cruise]))
    findings = (
        Finding("stretch_slope_nms_per_rad", "N·m·s/rad", b_est, b_true, max(0.2 * b_true, SLOPE_FLOOR)),
        Finding(
            "stretch_threshold_deg_s",
            "deg/s",
            math.degrees(w_est) if b_est >= SLOPE_FLOOR else None,
            math.degrees(pt[PT_WTH]) if b_true >= SLOPE_FLOOR else None,
            10.0,
        ),
        Finding("stretch_catch_deg", "deg", catch_est, catch_true, 5.0),
    )
    notes = (
        f"speeds {', '.join(f'{v:g}' for v in speeds)} deg/s over {hi:.1f}..{lo:.1f} deg; resistance above the "
        "elastic torque at each speed (cruise mean): "
        + ", ".join(f"{v:g}: {x:.3f} N·m" for v, x in per_speed.items()),
    )
    return Assessment(
        "stretch",
        findings,
        ref.shape[0] * DT_S,
        (*notes, *_loop_notes(r)),
        {"run": r, "per_speed_nm": per_speed},
    )


# --- isometric strength -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class IsometricSettings:
    """angles_at: where to hold, as fractions of the range [-]; wobble_deg, wobble_hz: the small motion
    that keeps the joint from sticking (its friction's sign known) [deg, Hz]; rise_s: the effort's rise [s]."""

    angles_at: tuple[float, ...] = (0.25, 0.5, 0.75)
    wobble_deg: float = 1.5
    wobble_hz: float = 1.5
    rise_s: float = 0.2

    def __post_init__(self) -> None:
        if not 1 <= len(self.angles_at) <= 10:
            raise ValueError(f"angles_at has {len(self.angles_at)} entries; allowed 1 to 10")
        for i, a in enumerate(self.angles_at):
            check_range(f"angles_at[{i}]", a, 0.0, 1.0)
        check_range("wobble_deg", self.wobble_deg, 0.2, 5.0, "deg")
        check_range("wobble_hz", self.wobble_hz, 0.5, 4.0, "Hz")
        check_range("rise_s", self.rise_s, 0.02, 1.0, "s")


def _effort(n: int, sign: float, strength: float, rise_s: float) -> np.ndarray:
    t = np.arange(n) * DT_S
    up = np.clip(t / rise_s, 0.0, 1.0)
    down = np.clip((t[-1] - t) / rise_s, 0.0, 1.0)
    return sign * strength * 0.5 * (1 - np.cos(math.pi * np.minimum(up, down)))


def isometric_strength(
    plant: PlantParams,
    limits: AssessmentLimits | None = None,
    settings: IsometricSettings | None = None,
    model: TorqueModel | None = None,
    controller: ControllerParams | None = None,
) -> Assessment:
    """At each angle: relaxed, full flexion effort, relaxed, full extension effort, relaxed, the arm held
    with a small wobble. Strength = the patient's torque above the relaxed torque at the same angle (a
    line in θ fitted on the relaxed holds), averaged over the effort's plateau. The simulated patient's
    full effort is its voluntary strength τ_vol,max (1 - i) (patient.py), applied at the cuff; the truth is
    that strength."""
    lim = (limits or AssessmentLimits()).within(plant)
    st = settings or IsometricSettings()
    lo, hi = lim.theta_min_deg, lim.theta_max_deg
    if hi - lo < 4.0 * st.wobble_deg:
        raise ValueError(
            f"the range {lo:g}..{hi:g} deg is too narrow for holds at {len(st.angles_at)} angles with a "
            f"{st.wobble_deg:g} deg wobble (at least {4 * st.wobble_deg:g} deg)"
        )
    peak = math.pi * st.wobble_hz * st.wobble_deg
    if peak > lim.speed_cap_deg_s:
        raise ValueError(
            f"the speed cap {lim.speed_cap_deg_s:g} deg/s is below the holds' wobble speed {peak:.1f} deg/s "
            "(lower wobble_deg or wobble_hz)"
        )
    v_slow = min(SLOW_DEG_S, lim.speed_cap_deg_s)
    pt = pack_patient(plant.patient)
    strength = float(pt[PT_VOL])
    r0, start = _start(plant, lim)
    span = hi - lo - st.wobble_deg
    angles = [lo + a * span for a in st.angles_at]
    parts = [_move(r0, start, v_slow)]
    effort_parts = [np.zeros(parts[0].shape[0])]
    relaxed, efforts = [], []
    at = start
    cyc = 1.0 / st.wobble_hz
    for ang in angles:
        mv = np.concatenate([_move(at, ang, v_slow), _hold(ang, 0.5)])
        parts.append(mv)
        effort_parts.append(np.zeros(mv.shape[0]))
        for kind, sign, cycles in (
            ("rest", 0, 2),
            ("flex", 1, 3),
            ("rest", 0, 2),
            ("ext", -1, 3),
            ("rest", 0, 2),
        ):
            i0 = sum(p.shape[0] for p in parts)
            w = _wobble(ang, st.wobble_deg, st.wobble_hz, cycles)
            parts.append(w)
            n1 = int(round(cyc / DT_S))
            if kind == "rest":
                effort_parts.append(np.zeros(w.shape[0]))
                relaxed.append((i0 + n1, i0 + w.shape[0]))  # its last cycle
            else:
                effort_parts.append(_effort(w.shape[0], sign, strength, st.rise_s))
                efforts.append((ang, kind, i0 + n1, i0 + w.shape[0] - n1))  # the middle cycle
        at = ang
    ref = np.concatenate(parts)
    effort = np.concatenate(effort_parts)
    _check_plan(ref, lim, parts[0].shape[0], "isometric strength")
    r = run(plant, ref, effort_nm=effort, model=model, controller=controller)
    e = r.estimate
    idx = np.concatenate([np.arange(a, b) for a, b in relaxed])
    coef = np.polyfit(e.theta_rad[idx], e.patient_nm[idx], 1)
    above = e.patient_nm - np.polyval(coef, e.theta_rad)
    findings = []
    tol = max(0.1 * strength, 0.02)
    for ang, kind, a, b in efforts:
        est = float(np.mean(above[a:b])) * (1 if kind == "flex" else -1)
        truth = float(np.mean(r.effort_nm[a:b])) * (1 if kind == "flex" else -1)
        sd = float(np.sqrt(np.mean(e.sd_nm[a:b] ** 2) / max(1, (b - a) * DT_S * 2 * 8.0)))
        findings.append(Finding(f"isometric_{kind}_{ang:.0f}deg_nm", "N·m", est, truth, tol, sd))
    for kind in ("flex", "ext"):
        rows = [f for f in findings if f.quantity.startswith(f"isometric_{kind}_")]
        findings.append(
            Finding(
                f"isometric_{kind}_mean_nm",
                "N·m",
                float(np.mean([f.estimate for f in rows])),
                float(np.mean([f.truth for f in rows])),
                tol,
            )
        )
    notes = (
        f"holds at {', '.join(f'{a:.1f}' for a in angles)} deg with a {st.wobble_deg:g} deg, {st.wobble_hz:g} Hz wobble",
    )
    return Assessment(
        "isometric", tuple(findings), ref.shape[0] * DT_S, (*notes, *_loop_notes(r)), {"run": r}
    )


# --- together and repeated ----------------------------------------------------------------------------------


def assess(
    kind: str,
    plant: PlantParams,
    limits: AssessmentLimits | None = None,
    model: TorqueModel | None = None,
    controller: ControllerParams | None = None,
) -> list[Assessment]:
    """One assessment (``prom``, ``stretch``, ``isometric``), the estimator's check (``torque``) or
    ``all``: the passive range first, then the stretch test and the holds inside the range it found (1 deg
    inside each end)."""
    lim = (limits or AssessmentLimits()).within(plant)
    if kind in KINDS:
        fn = {
            "prom": passive_rom,
            "stretch": stretch_resistance,
            "isometric": isometric_strength,
            "torque": torque_check,
        }[kind]
        return [fn(plant, lim, model=model, controller=controller)]  # type: ignore[operator]
    if kind != "all":
        raise ValueError(f"assessment {kind!r} is not one of {[*KINDS, 'all']}")
    prom = passive_rom(plant, lim, model=model, controller=controller)
    fl = prom.finding("prom_flexion_deg").estimate
    ex = prom.finding("prom_extension_deg").estimate
    assert fl is not None and ex is not None
    inner = replace(
        lim, theta_min_deg=max(lim.theta_min_deg, ex + 1.0), theta_max_deg=min(lim.theta_max_deg, fl - 1.0)
    )
    out = [prom]
    for name, fn in (("stretch", stretch_resistance), ("isometric", isometric_strength)):
        try:
            out.append(fn(plant, inner, model=model, controller=controller))
        except ValueError as exc:  # the range found is too narrow for it: said, not hidden
            out.append(Assessment(name, (), 0.0, (f"not done: {exc}",)))
    return out


def icc(scores: np.ndarray, form: str = "2,1") -> float:
    """Intraclass correlation of ``scores`` (subjects × repeated sessions), Shrout & Fleiss (1979):
    ICC(2,1) two-way random effects, absolute agreement, single measure; ICC(3,1) two-way mixed,
    consistency."""
    x = np.asarray(scores, dtype=float)
    if x.ndim != 2 or x.shape[0] < 2 or x.shape[1] < 2:
        raise ValueError(f"scores must be subjects × sessions with at least 2 of each, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("scores has non-finite values")
    n, k = x.shape
    gm = x.mean()
    ssr = k * np.sum((x.mean(axis=1) - gm) ** 2)
    ssc = n * np.sum((x.mean(axis=0) - gm) ** 2)
    sse = np.sum((x - gm) ** 2) - ssr - ssc
    msr, msc, mse = ssr / (n - 1), ssc / (k - 1), sse / ((n - 1) * (k - 1))
    if form == "2,1":
        return float((msr - mse) / (msr + (k - 1) * mse + k * (msc - mse) / n))
    if form == "3,1":
        return float((msr - mse) / (msr + (k - 1) * mse))
    raise ValueError(f"form={form!r} must be '2,1' or '3,1'")


def retest_scores(
    kind: str,
    quantity: str,
    plants: list[PlantParams],
    seeds: tuple[int, ...] = (1, 2, 3),
    limits: AssessmentLimits | None = None,
) -> tuple[np.ndarray, float]:
    """``quantity`` of assessment ``kind`` for each plant (subjects) under each noise seed (sessions), and
    its ICC(2,1)."""
    rows = []
    for p in plants:
        row = []
        for s in seeds:
            (a,) = assess(kind, replace(p, seed=s), limits)
            v = a.finding(quantity).estimate
            row.append(math.nan if v is None else v)
        rows.append(row)
    x = np.array(rows)
    return x, icc(x, "2,1")


# --- the estimator against the truth ---------------------------------------------------------------------


@dataclass(frozen=True)
class TorqueAccuracy:
    """The estimator on one simulated arm: RMS error [N·m] over the motion and over the holds, the truth's
    RMS over the motion [N·m], the tolerance max(10 % of it, 0.1 N·m), and the share of samples whose
    95 % interval holds the truth."""

    rms_motion_nm: float
    rms_hold_nm: float
    truth_rms_nm: float
    tolerance_nm: float
    coverage_95: float
    notes: tuple[str, ...] = ()

    @property
    def met(self) -> bool:
        return self.rms_motion_nm <= self.tolerance_nm


def torque_accuracy(
    plant: PlantParams,
    limits: AssessmentLimits | None = None,
    model: TorqueModel | None = None,
    controller: ControllerParams | None = None,
) -> TorqueAccuracy:
    """Run a check motion (holds, a slow sweep at 0.3 Hz over 70 % of the range, a faster one at 1.2 Hz,
    the patient's full effort during the second hold) and compare the estimate with the simulated patient's torque.
    "Motion" is every sample where the arm moves faster than 4 deg/s, "holds" the rest; 0.3 s at each end
    (the filter's edges) are left out."""
    lim = (limits or AssessmentLimits()).within(plant)
    lo, hi = lim.theta_min_deg, lim.theta_max_deg
    span = hi - lo
    v_slow = min(SLOW_DEG_S, lim.speed_cap_deg_s)
    r0, start = _start(plant, lim)
    pt = pack_patient(plant.patient)
    a1 = min(0.7 * span, 0.8 * lim.speed_cap_deg_s / (math.pi * 0.3))
    a2 = min(0.4 * span, 0.8 * lim.speed_cap_deg_s / (math.pi * 1.2))
    b1, b2 = lo + 0.5 * (span - a1), lo + 0.5 * (span - a2)
    parts = [_move(r0, start, v_slow), _move(start, b1, v_slow), _hold(b1, 1.0), _wobble(b1, a1, 0.3, 1)]
    parts += [_hold(b1, 0.5), _move(b1, b2, v_slow), _hold(b2, 2.0), _wobble(b2, a2, 1.2, 3), _hold(b2, 1.0)]
    ref = np.concatenate(parts)
    n = ref.shape[0]
    effort = np.zeros(n)
    i0 = sum(p.shape[0] for p in parts[:6])  # the patient pushes during the hold before the faster sweep
    effort[i0 + 300 : i0 + 1700] = _effort(1400, 1.0, float(pt[PT_VOL]), 0.2)
    _check_plan(ref, lim, parts[0].shape[0], "torque check")
    r = run(plant, ref, effort_nm=effort, model=model, controller=controller)
    e = r.estimate
    keep = np.zeros(n, dtype=bool)
    keep[300 : n - 300] = True
    moving = keep & (np.abs(np.degrees(e.omega_rad_s)) > 4.0)
    hold = keep & ~moving
    err = e.patient_nm - r.truth_nm
    lo95, hi95 = e.interval()
    truth_rms = float(np.sqrt(np.mean(r.truth_nm[moving] ** 2)))
    return TorqueAccuracy(
        float(np.sqrt(np.mean(err[moving] ** 2))),
        float(np.sqrt(np.mean(err[hold] ** 2))),
        truth_rms,
        max(0.1 * truth_rms, 0.1),
        float(np.mean((r.truth_nm[keep] >= lo95[keep]) & (r.truth_nm[keep] <= hi95[keep]))),
        _loop_notes(r),
    )


def torque_check(
    plant: PlantParams,
    limits: AssessmentLimits | None = None,
    model: TorqueModel | None = None,
    controller: ControllerParams | None = None,
) -> Assessment:
    """:func:`torque_accuracy` as an assessment: the estimate's RMS error [N·m] over the motion and over
    the holds beside a truth of 0 and the tolerance max(10 % of the truth's RMS, 0.1 N·m)."""
    a = torque_accuracy(plant, limits, model, controller)
    return Assessment(
        "torque",
        (
            Finding("torque_rms_error_motion_nm", "N·m", a.rms_motion_nm, 0.0, a.tolerance_nm),
            Finding("torque_rms_error_hold_nm", "N·m", a.rms_hold_nm, 0.0, a.tolerance_nm),
        ),
        0.0,
        (
            f"patient torque RMS {a.truth_rms_nm:.3f} N·m while moving; the 95 % interval holds the truth "
            f"in {100 * a.coverage_95:.0f} % of the samples",
            *a.notes,
        ),
    )
