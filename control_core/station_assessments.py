"""Robot assessments on the station: the plan the engine plays, and the analysis of the telemetry it recorded.

:mod:`control_core.assessments` runs an assessment in closed loop on the offline simulated plant and
compares it with the simulated truth. On the station the engine plays a plan (a
:class:`~control_core.trajectories.Sequence`) under every safety check, the telemetry is recorded, and the
record is analysed afterwards (off the control loop) with the same estimator
(:func:`control_core.torque.estimate_patient_torque`) and the same analysis steps:

- ``prom`` (passive range of motion): the relaxed arm moved slowly (cosine moves at ``speed_deg_s``
  peak) from the middle of the allowed range to its upper limit, back, to its lower limit and back. The
  flexion and extension ends are where the patient's resistance first reaches ``stop_torque_nm`` in the
  record, or the angle reached at the allowed limit. The plan always goes to the allowed limits: the
  engine cannot end a plan on an estimated torque while it runs, so the patient is moved to the end of the
  prescribed range, and the resistance there may exceed the stop torque.
- ``stretch`` (resistance to stretch): fast extensions from the top to the bottom of the range at each
  speed (at most 90 % of the speed cap), each followed by a slow return. Velocity-dependent torque slope
  [N·m·s/rad], threshold speed [deg/s] and catch angle [deg] as in
  :func:`control_core.assessments.stretch_resistance`.

Isometric strength is not offered on the station: it needs the patient's effort at set moments, which
neither the engine nor the simulated arm can script.

The findings are plain dicts ``{quantity, value, unit, uncertainty}`` (``value`` None: not found, e.g. no
catch); :func:`analyse` also says whether the result is usable and why not.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from control_core import trajectories as T
from control_core.assessments import (
    SLOPE_FLOOR,
    SLOW_DEG_S,
    STRETCH_SPEEDS_DEG_S,
    _crossing_angle,
    _first_above,
)
from control_core.elbow import ElbowParams
from control_core.errors import check_range
from control_core.torque import EstimatorSettings, TorqueEstimate, TorqueModel, estimate_patient_torque

STATION_KINDS = ("prom", "stretch")
DT_S = 1e-3
MIN_PROM_RANGE_DEG = 10.0
MIN_STRETCH_RANGE_DEG = 20.0
MIN_PROM_SPEED_DEG_S = 2.0
# the arm must end a move within this of where the plan sent it for the angle reached to count [deg]
REACH_TOLERANCE_DEG = 3.0
# a fast stretch counts when the arm reached this share of its planned speed
STRETCH_REACHED_SHARE = 0.7
CATCH_CONFIRM_S = 0.02
# a PROM end found this close to where its move began is not an end the move found [deg]
START_BAND_DEG = 1.0
RUNNING = 2.0  # the engine's "running" state in the telemetry


@dataclass(frozen=True)
class StationSettings:
    """What a clinician may set for a station assessment (every field has a default).

    speed_deg_s: the slow moves' peak speed [deg/s] (the PROM's moves, the stretch test's returns);
    stop_torque_nm: the resistance that marks the PROM's ends [N·m]; speeds_deg_s: the stretch speeds
    [deg/s] (those above 90 % of the patient's speed cap are left out); catch_torque_nm: the resistance
    above the elastic torque that marks the catch [N·m]; limb_mass_kg, limb_com_m, limb_inertia_kgm2:
    the patient's forearm and hand (anthropometric tables from height and body mass), which the estimator
    takes out of the torque (0 kg: not modelled, its weight counts as resistance)."""

    speed_deg_s: float = SLOW_DEG_S
    stop_torque_nm: float = 1.0
    speeds_deg_s: tuple[float, ...] = STRETCH_SPEEDS_DEG_S
    catch_torque_nm: float = 0.1
    limb_mass_kg: float = 0.0
    limb_com_m: float = 0.15
    limb_inertia_kgm2: float | None = None

    def __post_init__(self) -> None:
        check_range("speed_deg_s", self.speed_deg_s, 1.0, 30.0, "deg/s")
        check_range("stop_torque_nm", self.stop_torque_nm, 0.1, 5.0, "N·m")
        sp = self.speeds_deg_s
        if not isinstance(sp, list | tuple) or not 1 <= len(sp) <= 10:
            raise ValueError("speeds_deg_s must be a list of 1 to 10 speeds")
        object.__setattr__(
            self,
            "speeds_deg_s",
            tuple(check_range(f"speeds_deg_s[{i}]", s, 5.0, 400.0, "deg/s") for i, s in enumerate(sp)),
        )
        check_range("catch_torque_nm", self.catch_torque_nm, 0.02, 2.0, "N·m")
        check_range("limb_mass_kg", self.limb_mass_kg, 0.0, 10.0, "kg")
        check_range("limb_com_m", self.limb_com_m, 0.0, 0.5, "m")
        if self.limb_inertia_kgm2 is not None:
            check_range("limb_inertia_kgm2", self.limb_inertia_kgm2, 0.0, 1.0, "kg·m²")

    @classmethod
    def from_dict(cls, d: Any) -> StationSettings:
        """Strict: unknown fields and wrong types are refused with the field named."""
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise ValueError(f"settings must be an object, got {type(d).__name__}")
        known = cls.__dataclass_fields__
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ValueError(f"unknown setting(s) {', '.join(unknown)}; allowed: {', '.join(known)}")
        for k, v in d.items():
            if k == "speeds_deg_s":
                ok = isinstance(v, list) and all(_number(x) for x in v)
                what = "a list of numbers"
            elif k == "limb_inertia_kgm2":
                ok = v is None or _number(v)
                what = "a number or null"
            else:
                ok = _number(v)
                what = "a number"
            if not ok:
                raise ValueError(f"{k}={v!r} must be {what}")
        kwargs: dict[str, Any] = {k: (tuple(v) if k == "speeds_deg_s" else v) for k, v in d.items()}
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["speeds_deg_s"] = list(self.speeds_deg_s)
        return d

    def torque_model(self, elbow: ElbowParams, pose_latency_s: float = 0.0) -> TorqueModel:
        """The estimator's model: the device ``elbow`` and the patient's forearm from these settings."""
        inertia = self.limb_inertia_kgm2
        if inertia is None:
            inertia = self.limb_mass_kg * self.limb_com_m**2
        return TorqueModel(
            elbow=elbow,
            limb_mass_kg=self.limb_mass_kg,
            limb_com_m=self.limb_com_m,
            limb_inertia_kgm2=min(inertia, 1.0),
            pose_latency_s=min(max(pose_latency_s, 0.0), 0.05),
        )


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class StationPlan:
    """An assessment's plan for the engine and the plan-time windows its analysis reads [s]."""

    kind: str
    sequence: T.Sequence
    limits: tuple[float, float, float]  # theta_min, theta_max [deg], speed cap [deg/s]
    settings: StationSettings
    windows: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)

    def to_note(self) -> dict[str, Any]:
        """What the run records so the record can be analysed later (even after a restart)."""
        lo, hi, cap = self.limits
        return {
            "assessment": self.kind,
            "limits": {"theta_min_deg": lo, "theta_max_deg": hi, "speed_cap_deg_s": cap},
            "settings": self.settings.to_dict(),
        }


def plan_from_note(note: dict[str, Any]) -> StationPlan:
    """The plan a run recorded with :meth:`StationPlan.to_note` (ValueError: the note cannot be read)."""
    try:
        lim = note["limits"]
        return station_plan(
            str(note["assessment"]),
            float(lim["theta_min_deg"]),
            float(lim["theta_max_deg"]),
            float(lim["speed_cap_deg_s"]),
            StationSettings.from_dict(note.get("settings")),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"the run's assessment note cannot be read ({exc})") from None


def _windows(
    seq: T.Sequence, moves: dict[str, list[tuple[int, float]]]
) -> dict[str, list[tuple[float, float, float]]]:
    """Plan-time windows (start, end, signed peak speed) of the ramps leading into the blocks named."""
    s = seq.sample(DT_S)
    out: dict[str, list[tuple[float, float, float]]] = {}
    for name, items in moves.items():
        rows = []
        for block, _speed in items:
            m = (s.block_index == block) & (np.abs(s.dtheta_deg_s) > 1e-9)
            idx = np.flatnonzero(m)
            if idx.size == 0:
                raise ValueError(f"the plan has no move into block {block} (internal error)")
            v = s.dtheta_deg_s[idx]
            peak = float(v[np.argmax(np.abs(v))])
            rows.append((float(s.t_s[idx[0]]), float(s.t_s[idx[-1]] + DT_S), peak))
        out[name] = rows
    return out


def station_plan(
    kind: str,
    theta_min_deg: float,
    theta_max_deg: float,
    speed_cap_deg_s: float,
    settings: StationSettings | None = None,
) -> StationPlan:
    """The plan of assessment ``kind`` inside the patient's allowed range and below their speed cap;
    ValueError naming the limit when it cannot be done there."""
    st = settings or StationSettings()
    lo, hi, cap = float(theta_min_deg), float(theta_max_deg), float(speed_cap_deg_s)
    if kind not in STATION_KINDS:
        raise ValueError(
            f"kind={kind!r} is not an assessment the station runs; allowed: {', '.join(STATION_KINDS)}"
        )
    if hi <= lo:
        raise ValueError(f"the allowed range {lo:g}..{hi:g} deg is empty")
    if kind == "prom":
        if hi - lo < MIN_PROM_RANGE_DEG:
            raise ValueError(
                f"the allowed range {lo:g}..{hi:g} deg is too narrow for a passive range of motion "
                f"(at least {MIN_PROM_RANGE_DEG:g} deg)"
            )
        v = min(st.speed_deg_s, 0.9 * cap)
        if v < MIN_PROM_SPEED_DEG_S:
            raise ValueError(
                f"the speed cap {cap:g} deg/s is too low for a passive range of motion "
                f"(at least {MIN_PROM_SPEED_DEG_S / 0.9:.2g} deg/s)"
            )
        mid = 0.5 * (lo + hi)
        blocks = [
            T.Hold(mid, 1.0, speed_limit_deg_s=v),
            T.Hold(hi, 0.5, speed_limit_deg_s=v),  # the flexion move leads here
            T.Hold(mid, 0.5, speed_limit_deg_s=v),
            T.Hold(lo, 0.5, speed_limit_deg_s=v),  # the extension move leads here
            T.Hold(mid, 0.5, speed_limit_deg_s=v),
        ]
        seq = T.Sequence(tuple(blocks))
        windows = _windows(seq, {"flexion": [(1, v)], "extension": [(3, v)]})
    else:
        if hi - lo < MIN_STRETCH_RANGE_DEG:
            raise ValueError(
                f"the allowed range {lo:g}..{hi:g} deg is too narrow for a stretch test "
                f"(at least {MIN_STRETCH_RANGE_DEG:g} deg)"
            )
        speeds = sorted(s for s in st.speeds_deg_s if s <= 0.9 * cap)
        if len(speeds) < 3:
            raise ValueError(
                f"the speed cap {cap:g} deg/s allows {len(speeds)} of the stretch speeds "
                f"{', '.join(f'{s:g}' for s in st.speeds_deg_s)} deg/s (each at most 90 % of the cap); "
                "a stretch test needs at least 3"
            )
        v_slow = min(st.speed_deg_s, 0.9 * cap)
        # each end has a slow and a fast hold (the same angle, no move between them): a move runs at
        # the lower of its two blocks' speed limits
        blocks = [T.Hold(hi, 1.0, speed_limit_deg_s=v_slow)]
        fast, slow = [], []
        for v in speeds:
            blocks.append(T.Hold(hi, 0.3, speed_limit_deg_s=v))
            fast.append((len(blocks), v))
            blocks.append(T.Hold(lo, 0.5, speed_limit_deg_s=v))
            blocks.append(T.Hold(lo, 0.2, speed_limit_deg_s=v_slow))
            slow.append((len(blocks), v_slow))
            blocks.append(T.Hold(hi, 0.5, speed_limit_deg_s=v_slow))
        seq = T.Sequence(tuple(blocks))
        windows = _windows(seq, {"fast": fast, "slow": slow})
    lo_p, hi_p = seq.range_deg()
    if lo_p < lo - 1e-6 or hi_p > hi + 1e-6 or seq.peak_speed_deg_s() > cap + 1e-6:
        raise ValueError(f"the {kind} plan leaves the patient's limits (internal error)")
    return StationPlan(kind, seq, (lo, hi, cap), st, windows)


# --- the record -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StationResult:
    """An analysed station assessment: findings (dicts), whether usable and why not, and notes."""

    kind: str
    findings: tuple[dict[str, Any], ...]
    usable: bool
    reason: str = ""
    notes: tuple[str, ...] = ()

    def finding(self, quantity: str) -> dict[str, Any]:
        for f in self.findings:
            if f["quantity"] == quantity:
                return f
        raise KeyError(quantity)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "findings": [dict(f) for f in self.findings],
            "usable": self.usable,
            "reason": self.reason,
            "notes": list(self.notes),
        }


def _finding(quantity: str, value: float | None, unit: str, sd: float | None, **extra: Any) -> dict[str, Any]:
    def clean(x: float | None) -> float | None:
        return None if x is None or not math.isfinite(x) else round(float(x), 4)

    return {"quantity": quantity, "value": clean(value), "unit": unit, "uncertainty": clean(sd), **extra}


def record_from_channels(ch: dict[str, Any]) -> dict[str, np.ndarray]:
    """The rows of a run's telemetry (the engine's channel names) while it ran its plan (state running,
    plan time from 0)."""
    need = ("t_s", "state", "plan_t_s", "theta_deg", "x1_m", "x2_m", "p1_bar", "p2_bar")
    missing = [k for k in need if k not in ch]
    if missing:
        raise ValueError(f"the run's telemetry has no {', '.join(missing)}")
    arrays = {k: np.asarray(ch[k], dtype=float) for k in need}
    n = arrays["t_s"].size
    if any(a.shape != (n,) for a in arrays.values()):
        raise ValueError("the run's telemetry channels differ in length")
    keep = arrays["state"] == RUNNING
    out = {k: a[keep] for k, a in arrays.items()}
    if out["t_s"].size < 1000:
        raise ValueError(
            f"the run's telemetry has {out['t_s'].size} running periods; at least 1000 are needed"
        )
    for k, a in out.items():
        if not np.all(np.isfinite(a)):
            raise ValueError(f"the run's telemetry has non-finite values in {k}")
    return out


def _estimate(rec: dict[str, np.ndarray], model: TorqueModel) -> TorqueEstimate:
    dt = float(np.median(np.diff(rec["t_s"])))
    return estimate_patient_torque(
        dt,
        rec["theta_deg"],
        rec["x1_m"],
        rec["x2_m"],
        rec["p1_bar"],
        rec["p2_bar"],
        model=model,
        settings=EstimatorSettings(),
    )


def _hinge_fit_offset(speed: np.ndarray, excess: np.ndarray, w_max: float) -> tuple[float, float, float]:
    """(B, ω_th, c) minimising Σ (excess - c - B max(0, speed - ω_th))² with B ≥ 0 (ω_th on a 0.5 deg/s
    grid). The offset c takes up what differs between the slow returns (flexion) the elastic torque is
    fitted on and the stretches (extension) at every speed: the friction's and the muscles' direction."""
    best = (math.inf, 0.0, 0.0, float(np.mean(excess)))
    for w in np.arange(0.0, w_max, math.radians(0.5)):
        h = np.maximum(0.0, speed - w)
        if float(h @ h) <= 0.0:
            continue
        a = np.stack([np.ones_like(h), h], axis=1)
        (c, b), *_ = np.linalg.lstsq(a, excess, rcond=None)
        if b < 0.0:
            b, c = 0.0, float(np.mean(excess))
        sse = float(np.sum((excess - c - b * h) ** 2))
        if sse < best[0]:
            best = (sse, float(b), float(w), float(c))
    return best[1], best[2], best[3]


def _rows(plan_t: np.ndarray, a: float, b: float) -> np.ndarray:
    return np.flatnonzero((plan_t >= a) & (plan_t < b))


def analyse(plan: StationPlan, channels: dict[str, Any], model: TorqueModel) -> StationResult:
    """Analyse the telemetry of a completed run of ``plan`` (ValueError: the record cannot be analysed)."""
    rec = record_from_channels(channels)
    est = _estimate(rec, model)
    if plan.kind == "prom":
        return _analyse_prom(plan, rec, est)
    return _analyse_stretch(plan, rec, est)


def _analyse_prom(plan: StationPlan, rec: dict[str, np.ndarray], e: TorqueEstimate) -> StationResult:
    lo, hi, _cap = plan.limits
    st = plan.settings
    pt = rec["plan_t_s"]
    th = np.degrees(e.theta_rad)
    findings, notes, problems = [], [], []
    ends = {}
    for name, d, limit in (("flexion", 1, hi), ("extension", -1, lo)):
        ((a_s, b_s, _v),) = plan.windows[name]
        idx = _rows(pt, a_s, b_s + 0.5)  # the move and the hold at its end
        if idx.size < 100:
            raise ValueError(f"the record has no {name} move")
        # the resistance to the move: at least this whatever the friction while the joint sticks
        res = -d * e.patient_nm[idx] - e.friction_band_nm[idx]
        angle = _crossing_angle(th[idx], res, st.stop_torque_nm)
        start = float(th[idx[0]])
        if angle is not None and abs(angle - start) < START_BAND_DEG:
            problems.append(
                f"the resistance already reached {st.stop_torque_nm:g} N·m where the {name} move began "
                f"({start:.1f} deg): the {name} end is not inside the move, or the arm's muscle model does not "
                "fit this arm"
            )
        if angle is not None:
            # its uncertainty: the torque's σ over the resistance's slope with angle near the crossing
            near = idx[np.abs(th[idx] - angle) <= 5.0]
            slope = float(np.polyfit(th[near], -d * e.patient_nm[near], 1)[0]) * d if near.size > 20 else 0.0
            sd_nm = float(np.median(e.sd_nm[near])) if near.size else math.nan
            sd = sd_nm / slope if slope > 1e-3 else None
            findings.append(
                _finding(
                    f"prom_{name}_deg", angle, "deg", min(sd, 90.0) if sd else None, limited_by="resistance"
                )
            )
            notes.append(f"{name}: the resistance reached {st.stop_torque_nm:g} N·m at {angle:.1f} deg")
        else:
            reached = float(th[idx].max() if d > 0 else th[idx].min())
            if abs(reached - limit) > REACH_TOLERANCE_DEG:
                problems.append(
                    f"the arm reached {reached:.1f} deg of the {name} limit {limit:g} deg without the "
                    f"resistance reaching {st.stop_torque_nm:g} N·m"
                )
            findings.append(_finding(f"prom_{name}_deg", reached, "deg", None, limited_by="limit"))
            notes.append(f"{name}: the allowed limit {limit:g} deg reached below the stop torque")
        ends[name] = findings[-1]["value"]
    sds = [f["uncertainty"] for f in findings]
    sd_range = math.hypot(*(s or 0.0 for s in sds)) if any(sds) else None
    findings.append(_finding("prom_range_deg", ends["flexion"] - ends["extension"], "deg", sd_range))
    if st.limb_mass_kg == 0.0:
        notes.append("the forearm's weight was not modelled: it counts as resistance")
    return StationResult("prom", tuple(findings), not problems, "; ".join(problems), tuple(notes))


def _analyse_stretch(plan: StationPlan, rec: dict[str, np.ndarray], e: TorqueEstimate) -> StationResult:
    st = plan.settings
    pt = rec["plan_t_s"]
    om = e.omega_rad_s
    slow_idx = []
    for a, b, _v in plan.windows["slow"]:
        d = b - a
        slow_idx.append(_rows(pt, a + 0.2 * d, b - 0.2 * d))  # the return's steady middle
    idx_slow = np.concatenate(slow_idx)
    if idx_slow.size < 100:
        raise ValueError("the record has no slow returns to fit the elastic torque on")
    coef = np.polyfit(e.theta_rad[idx_slow], e.patient_nm[idx_slow], 1)
    excess = e.patient_nm - np.polyval(coef, e.theta_rad)  # resisting extension: positive
    fast_idx: list[np.ndarray] = []
    problems: list[str] = []
    per_speed: dict[float, np.ndarray] = {}
    for a, b, v in plan.windows["fast"]:
        idx = _rows(pt, a, b + 0.2)
        fast_idx.append(idx)
        peak = float(np.degrees(-om[idx].min())) if idx.size else 0.0
        if peak < STRETCH_REACHED_SHARE * abs(v):
            problems.append(f"the {abs(v):g} deg/s stretch reached {peak:.0f} deg/s")
        d = b - a
        mid = _rows(pt, a + 0.4 * d, b - 0.4 * d)
        per_speed[abs(v)] = mid
    idx_fast = np.concatenate(fast_idx)
    sel = idx_fast[om[idx_fast] < 0.0]
    speeds = [abs(v) for _a, _b, v in plan.windows["fast"]]
    speed = -om[sel]
    b_est, w_est, offset = _hinge_fit_offset(speed, excess[sel], math.radians(0.9 * max(speeds)))
    excess = excess - offset
    mean_excess = {v: float(np.mean(excess[m])) if m.size else math.nan for v, m in per_speed.items()}
    h = np.maximum(0.0, speed - w_est)
    hh = float(h @ h)
    resid = excess[sel] - b_est * h
    n_eff = max(2.0, sel.size * DT_S * 2 * EstimatorSettings().cutoff_hz)  # the filter's correlation
    b_sd = math.sqrt(float(resid @ resid) / max(1, sel.size - 2) * sel.size / n_eff / hh) if hh > 0 else None
    a, b, _v = plan.windows["fast"][-1]
    last = _rows(pt, a, b + 0.2)
    # the catch: where, above the threshold speed, the resistance first stays above the catch torque
    # for CATCH_CONFIRM_S (the start of a move's transient is not a catch)
    last = last[-om[last] > max(w_est, math.radians(5.0))]
    n_confirm = int(round(CATCH_CONFIRM_S / DT_S))
    i = _first_above(excess[last], st.catch_torque_nm, n_confirm) if b_est >= SLOPE_FLOOR else None
    catch = float(np.degrees(e.theta_rad[last[i - n_confirm]])) if i is not None else None
    findings = (
        _finding("stretch_slope_nms_per_rad", b_est, "N·m·s/rad", b_sd),
        _finding(
            "stretch_threshold_deg_s", math.degrees(w_est) if b_est >= SLOPE_FLOOR else None, "deg/s", None
        ),
        _finding("stretch_catch_deg", catch, "deg", None),
    )
    notes = (
        f"speeds {', '.join(f'{s:g}' for s in speeds)} deg/s; resistance above the elastic torque at each "
        "speed (mid-stretch mean): " + ", ".join(f"{s:g}: {x:.3f} N·m" for s, x in mean_excess.items()),
    )
    reason = ""
    if problems:
        reason = "the arm did not reach the stretch speeds: " + "; ".join(problems)
    return StationResult("stretch", findings, not problems, reason, notes)
