"""The simulated arm: antagonistic elbow + two PAMs + valves + sensors + patient (eqs. 4, 7, 8-9, 21-22).

Physics (θ joint angle [rad], ω = θ̇)::

    J_eff ω̇ = T1·l_F(θ) - T2·d3 - (m_s l_OG + m_l l_l) g sin(θ + β) - C ω + τ_patient + τ_ext - τ_fric
    T_k     = max(0, F_active,k(x_k, P_k) - k_k x_k - Σ_h k_kh x_kh)       (tendons only pull)
    ẋ_kh    = ẋ_k - (k_kh / c_kh) x_kh,   x_k = x_k(θ), ẋ_k = (dx_k/dθ) ω   (eq. 9, rigid coupling)
    J_eff   = J + J_limb + m̃_1 l_F² + m̃_2 d3²                              (muscle masses reflected)
    τ_fric  = (ζ_1 |l_F| + ζ_2 d3) sign(ω)                                  (Coulomb, implicit: sticks)

The muscles are rigidly coupled to the joint, so eq. 22's two muscle equations and eq. 7 become one
joint equation with the muscles' masses and frictions reflected through their moment arms (eq. 23 is
the same balance solved for the muscle forces). Joint hard stops are inelastic. Integration: fixed
substeps of semi-implicit Euler with exact exponential updates of the Maxwell states and the valve lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import brentq

from control_core import pam as _pam
from control_core._jit import inline_kernel, kernel
from control_core.elbow import (
    E_A,
    E_ALPHA0,
    E_B,
    E_C,
    E_CG,
    E_D3,
    E_G,
    E_J,
    E_L10,
    E_LOG,
    E_MS,
    E_SG,
    E_THMAX,
    E_THMIN,
    E_X10,
    E_X20,
    ELBOW_PACKED_LEN,
    ElbowParams,
    pack_elbow,
)
from control_core.errors import check_range
from control_core.pam import (
    MAX_ORDER,
    P_K,
    P_M,
    P_ZETA,
    PACKED_LEN,
    active_force_o,
    maxwell_factors_k,
    maxwell_force_o,
    maxwell_update_fo,
)
from control_core.patient import (
    PATIENT_PACKED_LEN,
    PT_B,
    PT_COM,
    PT_J,
    PT_K,
    PT_M,
    PT_REST,
    PT_VOL,
    PT_VSCALE,
    PT_WTH,
    PatientParams,
    load_patient,
    pack_patient,
)
from control_core.sensors import (
    S_LAT,
    S_NP,
    S_NTH,
    S_NX,
    S_PRATE,
    S_RATE,
    SENSOR_PACKED_LEN,
    SensorParams,
    normal_pair_k,
    pack_sensors,
)
from control_core.valves import (
    V_TAU,
    VALVE_PACKED_LEN,
    ValveParams,
    pack_valves,
    valve_update_o,
)

# Offsets of the parts in the packed plant vector.
PO_ELBOW = 0
PO_BIC = PO_ELBOW + ELBOW_PACKED_LEN
PO_TRI = PO_BIC + PACKED_LEN
PO_VALVE = PO_TRI + PACKED_LEN
PO_SENS = PO_VALVE + VALVE_PACKED_LEN
PO_PAT = PO_SENS + SENSOR_PACKED_LEN
PO_SUBDT = PO_PAT + PATIENT_PACKED_LEN
PO_SEED = PO_SUBDT + 1
# A cache of the exact-update factors for the last substep used (recomputed when the step changes).
PO_FCACHE_H = PO_SEED + 1
PO_FCACHE = PO_FCACHE_H + 1

# State vector layout.
S_TH, S_OM, S_P1, S_P2, S_T = 0, 1, 2, 3, 4
S_XH1 = 5
S_XH2 = S_XH1 + MAX_ORDER
STATE_LEN = S_XH2 + MAX_ORDER

# Per-period factors of the exact updates (Maxwell modules of both muscles, valve lag).
F_TRI = 2 * MAX_ORDER
F_VALVE = 4 * MAX_ORDER
F_LEN = F_VALVE + 1
# A cache of the kinematics at the last angle they were computed for (kinematics_cached_o): the end of a
# period's last substep is where the history records the pose and where the next period's first substep
# starts, so one of every three evaluations (a sin, a cos and a square root) is a lookup.
PO_KCACHE = PO_FCACHE + F_LEN
KC_TH, KC_X1, KC_X2, KC_M1, KC_M2, KC_SG = range(6)
PLANT_PACKED_LEN = PO_KCACHE + 6

# Sensor history (true θ, x1, x2 at the end of each step) for latency.
HIST_LEN = 256
H_T, H_TH, H_X1, H_X2 = range(4)
# measure_kernel's output: θ, x1, x2, p1, p2, mocap sample index, 'out[0:3] hold that sample'
MEAS_LEN = 7


@dataclass(frozen=True)
class PlantParams:
    """Everything the simulated arm needs. substep_s: largest integration substep [s]; seed: noise seed;
    link_delay_s: transport delay of the commands from the controller to the valves (the device link and
    the valve driver) [s], applied by the offline closed loop (:func:`control_core.simulate.simulate_session`)
    in whole control periods."""

    elbow: ElbowParams = field(default_factory=ElbowParams)
    valves: ValveParams = field(default_factory=ValveParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    patient: PatientParams = field(default_factory=PatientParams)
    substep_s: float = 5e-4
    seed: int = 0
    link_delay_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "substep_s", check_range("substep_s", self.substep_s, 1e-6, 2e-3, "s"))
        object.__setattr__(
            self, "link_delay_s", check_range("link_delay_s", self.link_delay_s, 0.0, 0.1, "s")
        )
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**62:
            raise ValueError(f"seed={self.seed!r} must be a whole number in [0, 2^62)")

    def to_dict(self) -> dict[str, Any]:
        return {
            "elbow": self.elbow.to_dict(),
            "valves": self.valves.to_dict(),
            "sensors": self.sensors.to_dict(),
            "patient": self.patient.to_dict(),
            "substep_s": self.substep_s,
            "seed": self.seed,
            "link_delay_s": self.link_delay_s,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlantParams:
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(
                f"unknown plant parameter(s) {unknown}; allowed: {sorted(cls.__dataclass_fields__)}"
            )
        kw: dict[str, Any] = {}
        if "elbow" in data:
            kw["elbow"] = ElbowParams.from_dict(data["elbow"])
        if "valves" in data:
            kw["valves"] = ValveParams(**data["valves"])
        if "sensors" in data:
            kw["sensors"] = SensorParams(**data["sensors"])
        if "patient" in data:
            p = data["patient"]
            kw["patient"] = load_patient(p) if isinstance(p, str) else PatientParams.from_dict(p)
        for k in ("substep_s", "seed", "link_delay_s"):
            if k in data:
                kw[k] = data[k]
        return cls(**kw)


def pack_plant(p: PlantParams) -> np.ndarray:
    v = np.zeros(PLANT_PACKED_LEN)
    v[PO_ELBOW:PO_BIC] = pack_elbow(p.elbow)
    v[PO_BIC:PO_TRI] = _pam.pack(p.elbow.biceps)
    v[PO_TRI:PO_VALVE] = _pam.pack(p.elbow.triceps)
    v[PO_VALVE:PO_SENS] = pack_valves(p.valves)
    v[PO_SENS:PO_PAT] = pack_sensors(p.sensors)
    v[PO_PAT:PO_SUBDT] = pack_patient(p.patient)
    v[PO_SUBDT] = p.substep_s
    v[PO_SEED] = p.seed
    v[PO_KCACHE + KC_TH] = math.nan  # nothing cached: NaN equals no angle
    return v


# --- kernels --------------------------------------------------------------------------------------------


@kernel
def kinematics_k(th: float, ev: np.ndarray) -> tuple[float, float, float, float]:
    """(x1, x2, dx1/dθ, dx2/dθ) at θ [rad] from the packed elbow (eqs. 2-5, 21)."""
    return kinematics_o(th, ev, 0)


@inline_kernel
def kinematics_o(th: float, v: np.ndarray, o: int) -> tuple[float, float, float, float]:
    """:func:`kinematics_k` with the packed elbow at ``v[o:]`` (no view: see ``inline_kernel``)."""
    x1, x2, m1, m2, _ = kinematics_sc_o(th, v, o)
    return x1, x2, m1, m2


@inline_kernel
def _pose_o(th: float, v: np.ndarray, o: int) -> tuple[float, float, float, float, float, float, float]:
    """(x1, x2, dx1/dθ, dx2/dθ, cos α, sin α, L1) at θ (eqs. 2-5, 21), the packed elbow at ``v[o:]``."""
    a = v[o + E_A]
    b = v[o + E_B]
    al = v[o + E_ALPHA0] - th
    ca = math.cos(al)
    # sin α from cos α where sin α > 0 (the arm's whole range: α = 62-132° at the defaults): a square root
    # instead of a second libm call, within a few ulp while α stays clear of 0 and π
    sa = math.sqrt(1.0 - ca * ca) if 0.1 < al < math.pi - 0.1 else math.sin(al)
    l1 = math.sqrt(a * a + b * b - 2.0 * a * b * ca)
    x1 = v[o + E_X10] + v[o + E_L10] - l1
    x2 = v[o + E_X20] - v[o + E_D3] * th
    return x1, x2, a * b * sa / l1, -v[o + E_D3], ca, sa, l1


@inline_kernel
def _arm_rate_o(ca: float, sa: float, l1: float, l_f: float, v: np.ndarray, o: int) -> float:
    """d l_F/dθ from the pose's cos α, sin α and L1 (eq. 5 with dα/dθ = -1 and dL1/dθ = -l_F)."""
    return v[o + E_A] * v[o + E_B] * (-ca * l1 + sa * l_f) / (l1 * l1)


@inline_kernel
def kinematics_sc_o(th: float, v: np.ndarray, o: int) -> tuple[float, float, float, float, float]:
    """:func:`kinematics_o` and the sine of gravity's angle, sin(θ + β), from the same sin α, cos α."""
    x1, x2, m1, m2, ca, sa, _ = _pose_o(th, v, o)
    return x1, x2, m1, m2, v[o + E_SG] * ca - v[o + E_CG] * sa


@inline_kernel
def kinematics_rate_o(th: float, v: np.ndarray, o: int) -> tuple[float, float, float, float, float]:
    """:func:`kinematics_o` and d l_F/dθ (:func:`moment_arm_rate_o`) from one cos α: the joint
    controller's mapping of a desired angle needs both."""
    x1, x2, m1, m2, ca, sa, l1 = _pose_o(th, v, o)
    return x1, x2, m1, m2, _arm_rate_o(ca, sa, l1, m1, v, o)


@inline_kernel
def kinematics_cached_o(th: float, pp: np.ndarray) -> tuple[float, float, float, float, float]:
    """:func:`kinematics_sc_o` of the packed plant's elbow, from its cache when θ is the angle cached (an
    exact comparison: a hit returns the very numbers a computation would)."""
    kc = PO_KCACHE
    if pp[kc + KC_TH] == th:
        return pp[kc + KC_X1], pp[kc + KC_X2], pp[kc + KC_M1], pp[kc + KC_M2], pp[kc + KC_SG]
    x1, x2, m1, m2, sg = kinematics_sc_o(th, pp, PO_ELBOW)
    pp[kc + KC_TH] = th
    pp[kc + KC_X1] = x1
    pp[kc + KC_X2] = x2
    pp[kc + KC_M1] = m1
    pp[kc + KC_M2] = m2
    pp[kc + KC_SG] = sg
    return x1, x2, m1, m2, sg


@kernel
def moment_arm_rate_k(th: float, l_f: float, ev: np.ndarray) -> float:
    """d l_F / dθ [m/rad] at θ, given l_F there: from eq. 5 with dα/dθ = -1 and dL1/dθ = -l_F."""
    return moment_arm_rate_o(th, l_f, ev, 0)


@inline_kernel
def moment_arm_rate_o(th: float, l_f: float, v: np.ndarray, o: int) -> float:
    """:func:`moment_arm_rate_k` with the packed elbow at ``v[o:]``."""
    _, _, _, _, ca, sa, l1 = _pose_o(th, v, o)
    return _arm_rate_o(ca, sa, l1, l_f, v, o)


@kernel
def tension_k(x: float, p_bar: float, xh: np.ndarray, mp: np.ndarray) -> float:
    return tension_o(x, p_bar, xh, 0, mp, 0)


@inline_kernel
def tension_o(x: float, p_bar: float, s: np.ndarray, so: int, a: np.ndarray, o: int) -> float:
    """A muscle's pull ≥ 0: its Maxwell states at ``s[so:]``, its packed parameters at ``a[o:]``."""
    t = active_force_o(x, p_bar, a, o) - a[o + P_K] * x - maxwell_force_o(s, so, a, o)
    return t if t > 0.0 else 0.0


@kernel
def patient_torque_k(th: float, om: float, target: float, ptv: np.ndarray) -> float:
    """Patient torque without the limb weight (passive, spastic, voluntary) [N·m]."""
    return patient_torque_o(th, om, target, ptv, 0)


@inline_kernel
def patient_torque_o(th: float, om: float, target: float, a: np.ndarray, o: int) -> float:
    """:func:`patient_torque_k` with the packed patient at ``a[o:]``."""
    tau = -a[o + PT_K] * (th - a[o + PT_REST])
    excess = abs(om) - a[o + PT_WTH]
    if excess > 0.0:
        tau -= a[o + PT_B] * excess * (1.0 if om > 0.0 else -1.0)
    if not math.isnan(target) and a[o + PT_VOL] != 0.0:  # no effort (the default patient): no tanh
        tau += a[o + PT_VOL] * math.tanh((target - th) / a[o + PT_VSCALE])
    return tau


@inline_kernel
def _substep_o(
    s: np.ndarray, p1_cmd: float, p2_cmd: float, h: float, tau_ext: float, target: float, pp: np.ndarray
) -> None:
    """One substep in place; parameters and factor cache read from ``pp`` by offset (no views)."""
    th = s[S_TH]
    om = s[S_OM]
    x1, x2, m1, m2, s_grav = kinematics_cached_o(th, pp)
    t1 = tension_o(x1, s[S_P1], s, S_XH1, pp, PO_BIC)
    t2 = tension_o(x2, s[S_P2], s, S_XH2, pp, PO_TRI)
    weight = (pp[PO_ELBOW + E_MS] * pp[PO_ELBOW + E_LOG] + pp[PO_PAT + PT_M] * pp[PO_PAT + PT_COM]) * pp[
        PO_ELBOW + E_G
    ]
    tau = t1 * m1 + t2 * m2 - weight * s_grav - pp[PO_ELBOW + E_C] * om
    tau += patient_torque_o(th, om, target, pp, PO_PAT) + tau_ext
    j = pp[PO_ELBOW + E_J] + pp[PO_PAT + PT_J] + pp[PO_BIC + P_M] * m1 * m1 + pp[PO_TRI + P_M] * m2 * m2
    fric = pp[PO_BIC + P_ZETA] * abs(m1) + pp[PO_TRI + P_ZETA] * abs(m2)
    om_free = om + h * tau / j
    dom = h * fric / j
    if abs(om_free) <= dom:
        om_new = 0.0
    elif om_free > 0.0:
        om_new = om_free - dom
    else:
        om_new = om_free + dom
    th_new = th + h * om_new
    if th_new > pp[PO_ELBOW + E_THMAX]:
        th_new = pp[PO_ELBOW + E_THMAX]
        om_new = min(om_new, 0.0)
    elif th_new < pp[PO_ELBOW + E_THMIN]:
        th_new = pp[PO_ELBOW + E_THMIN]
        om_new = max(om_new, 0.0)
    maxwell_update_fo(s, S_XH1, m1 * om_new, pp, PO_FCACHE, pp, PO_BIC)
    maxwell_update_fo(s, S_XH2, m2 * om_new, pp, PO_FCACHE + F_TRI, pp, PO_TRI)
    lag = pp[PO_FCACHE + F_VALVE]
    s[S_P1] = valve_update_o(s[S_P1], p1_cmd, s[S_T], h, pp, PO_VALVE, lag)
    s[S_P2] = valve_update_o(s[S_P2], p2_cmd, s[S_T], h, pp, PO_VALVE, lag)
    s[S_TH] = th_new
    s[S_OM] = om_new
    s[S_T] += h


@inline_kernel
def plant_step_kernel(
    s: np.ndarray, p1_cmd: float, p2_cmd: float, dt: float, tau_ext: float, target: float, pp: np.ndarray
) -> None:
    """Advance the plant state ``s`` (layout ``S_*``) by ``dt`` [s] in place.

    p1_cmd, p2_cmd: valve commands [bar] (saturated by the valves); tau_ext: external torque [N·m];
    target: the patient's voluntary target [rad] (NaN: no voluntary effort); pp: ``pack_plant(params)``.
    """
    n = int(math.ceil(dt / pp[PO_SUBDT] - 1e-9))
    if n < 1:
        n = 1
    h = dt / n
    # exact-update factors depend only on h: once per period, not per substep
    if pp[PO_FCACHE_H] != h:
        f = pp[PO_FCACHE : PO_FCACHE + F_LEN]
        maxwell_factors_k(h, pp[PO_BIC:PO_TRI], f[0:F_TRI])
        maxwell_factors_k(h, pp[PO_TRI:PO_VALVE], f[F_TRI:F_VALVE])
        f[F_VALVE] = math.exp(-h / pp[PO_VALVE + V_TAU])
        pp[PO_FCACHE_H] = h
    for _ in range(n):
        _substep_o(s, p1_cmd, p2_cmd, h, tau_ext, target, pp)


@inline_kernel
def record_history_k(s: np.ndarray, hist: np.ndarray, head: int, pp: np.ndarray) -> int:
    """Store the true (t, θ, x1, x2) after a step in the ring; returns the new head index. (The pose's
    kinematics stay cached for the next step's first substep, which starts from it.)"""
    x1, x2, _, _, _ = kinematics_cached_o(s[S_TH], pp)
    head += 1  # a ring: a compare, not an integer division (% by a run-time length) every period
    if head == hist.shape[0]:
        head = 0
    hist[head, H_T] = s[S_T]
    hist[head, H_TH] = s[S_TH]
    hist[head, H_X1] = x1
    hist[head, H_X2] = x2
    return head


@inline_kernel
def measure_kernel(
    s: np.ndarray, hist: np.ndarray, head: int, count: int, pp: np.ndarray, out: np.ndarray
) -> None:
    """What the sensors report now: ``out = [θ, x1, x2, p1, p2, mocap sample index, held]``.

    The mocap sample taken at t_k = k/rate shows the true pose at t_k - latency (linear interpolation
    in the history), plus noise drawn from (seed, k); it is held until the next sample. ``out[6]`` is 1
    while ``out[0:3]`` hold sample ``out[5]``: a caller that keeps ``out`` between periods then gets the
    held sample without recomputing it (at 500 Hz mocap, half the periods; its three normal deviates
    were a tenth of a simulated period). A fresh ``out`` (zeros) holds nothing.
    """
    so = PO_SENS  # the sensors' parameters, read by offset (no view)
    seed = int(pp[PO_SEED])
    t = s[S_T]
    k = math.floor(t * pp[so + S_RATE] + 1e-9)
    kp = math.floor(t * pp[so + S_PRATE] + 1e-9)
    n1, n2 = normal_pair_k(seed + 1, kp)
    out[3] = s[S_P1] + pp[so + S_NP] * n1
    out[4] = s[S_P2] + pp[so + S_NP] * n2
    if out[6] == 1.0 and out[5] == k:
        return
    tq = k / pp[so + S_RATE] - pp[so + S_LAT]
    # walk back to the newest entry at or before tq
    n = hist.shape[0]
    i = head
    j = 0
    while j < count - 1 and hist[i, H_T] > tq:
        i = i - 1 if i > 0 else n - 1
        j += 1
    nxt = i + 1 if i < n - 1 else 0
    if hist[i, H_T] <= tq and j > 0 and hist[nxt, H_T] > hist[i, H_T]:
        w = (tq - hist[i, H_T]) / (hist[nxt, H_T] - hist[i, H_T])
    else:
        w = 0.0
    z0, z1 = normal_pair_k(seed, 2 * k)  # θ and x1; x2 takes one of the next pair's
    z2, _ = normal_pair_k(seed, 2 * k + 1)
    for c in range(3):
        val = hist[i, 1 + c] + w * (hist[nxt, 1 + c] - hist[i, 1 + c])
        sigma = pp[so + S_NTH] if c == 0 else pp[so + S_NX]
        out[c] = val + sigma * (z0 if c == 0 else (z1 if c == 1 else z2))
    out[5] = k
    out[6] = 1.0


# --- Python interface -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Measurement:
    """A sensor reading. theta_deg [deg], x1_m/x2_m muscle contractions [m], p1_bar/p2_bar [bar];
    sample_index: the motion-capture sample shown (a new index means a fresh sample)."""

    t_s: float
    theta_deg: float
    x1_m: float
    x2_m: float
    p1_bar: float
    p2_bar: float
    sample_index: int


@dataclass(frozen=True)
class TrueState:
    t_s: float
    theta_deg: float
    omega_deg_s: float
    x1_m: float
    x2_m: float
    p1_bar: float
    p2_bar: float


def gravity_torque_nm(theta_rad: float, p: PlantParams) -> float:
    e, pt = p.elbow, p.patient
    return (
        -(e.forearm_mass_kg * e.com_distance_m + pt.limb_mass_kg * pt.limb_com_m)
        * e.gravity_mps2
        * math.sin(theta_rad + math.radians(e.beta_deg))
    )


def rest_angle_deg(p: PlantParams) -> float:
    """Static angle with both muscles vented (muscles slack; gravity and the patient's passive torque)."""
    ptv = pack_patient(p.patient)
    ev = pack_elbow(p.elbow)
    bic, tri = _pam.pack(p.elbow.biceps), _pam.pack(p.elbow.triceps)
    zero = np.zeros(MAX_ORDER)

    def torque(th: float) -> float:
        x1, x2, m1, m2 = kinematics_k(th, ev)
        t = tension_k(x1, 0.0, zero, bic) * m1 + tension_k(x2, 0.0, zero, tri) * m2
        return t + gravity_torque_nm(th, p) + patient_torque_k(th, 0.0, math.nan, ptv)

    lo, hi = math.radians(p.elbow.theta_min_deg), math.radians(p.elbow.theta_max_deg)
    if torque(lo) <= 0.0:
        return p.elbow.theta_min_deg
    if torque(hi) >= 0.0:
        return p.elbow.theta_max_deg
    return math.degrees(brentq(torque, lo, hi, xtol=1e-12))


class ArmPlant:
    """The simulated arm, stepped by the caller (the live loop or an offline run). Not thread-safe:
    one owner (the loop thread)."""

    def __init__(self, params: PlantParams | None = None, control_dt_s: float = 1e-3) -> None:
        self.params = params or PlantParams()
        span = self.params.sensors.mocap_latency_s + 1.0 / self.params.sensors.mocap_rate_hz
        if span > (HIST_LEN - 2) * control_dt_s:
            raise ValueError(
                f"mocap latency + sample period ({span:g} s) needs more history than "
                f"{HIST_LEN - 2} control periods of {control_dt_s:g} s"
            )
        self.packed = pack_plant(self.params)
        self.state = np.zeros(STATE_LEN)
        self.hist = np.zeros((HIST_LEN, 4))
        # the sensors' output and held sample (measure_kernel); a compiled loop stepping this plant passes it
        self.sensor_out = np.zeros(MEAS_LEN)
        self.head = 0
        self.count = 0
        self.reset()

    def reset(self, theta0_deg: float | None = None) -> None:
        """At rest, vented, t = 0 (the hanging rest angle unless ``theta0_deg`` is given)."""
        th = (
            rest_angle_deg(self.params)
            if theta0_deg is None
            else check_range(
                "theta0_deg",
                theta0_deg,
                self.params.elbow.theta_min_deg,
                self.params.elbow.theta_max_deg,
                "deg",
            )
        )
        self.state[:] = 0.0
        self.state[S_TH] = math.radians(th)
        self.hist[:] = 0.0
        self.sensor_out[:] = 0.0  # the sensors hold no sample of the old state
        self.head = record_history_k(self.state, self.hist, HIST_LEN - 1, self.packed)
        self.count = 1

    def step(
        self,
        p1_cmd_bar: float,
        p2_cmd_bar: float,
        dt_s: float,
        tau_ext_nm: float = 0.0,
        target_deg: float = math.nan,
    ) -> None:
        plant_step_kernel(
            self.state, p1_cmd_bar, p2_cmd_bar, dt_s, tau_ext_nm, math.radians(target_deg), self.packed
        )
        self.head = record_history_k(self.state, self.hist, self.head, self.packed)
        self.count = min(self.count + 1, HIST_LEN)

    def measure(self) -> Measurement:
        measure_kernel(self.state, self.hist, self.head, self.count, self.packed, self.sensor_out)
        o = self.sensor_out
        return Measurement(
            float(self.state[S_T]),
            math.degrees(o[0]),
            float(o[1]),
            float(o[2]),
            float(o[3]),
            float(o[4]),
            int(o[5]),
        )

    def true_state(self) -> TrueState:
        x1, x2, _, _ = kinematics_k(self.state[S_TH], self.packed[PO_ELBOW:PO_BIC])
        s = self.state
        return TrueState(
            float(s[S_T]),
            math.degrees(s[S_TH]),
            math.degrees(s[S_OM]),
            x1,
            x2,
            float(s[S_P1]),
            float(s[S_P2]),
        )


def dynamics(
    t: float, x: np.ndarray, u: np.ndarray, params: PlantParams, omega_eps: float = 1e-3
) -> np.ndarray:
    """Reference right-hand side for ``scipy.integrate.solve_ivp``: ``x = [θ, ω, p1, p2, x1_h…, x2_h…]``
    (N states per muscle), ``u = (p1_cmd, p2_cmd)`` [bar], proportional valves. Coulomb friction is
    smoothed as tanh(ω/omega_eps) (a smooth solver cannot stick); no hard stops."""
    e, pt = params.elbow, params.patient
    bic, tri = e.biceps, e.triceps
    n1, n2 = bic.order, tri.order
    th, om, p1, p2 = x[0], x[1], x[2], x[3]
    xh1, xh2 = x[4 : 4 + n1], x[4 + n1 : 4 + n1 + n2]
    ev = pack_elbow(e)
    x1, x2, m1, m2 = kinematics_k(th, ev)

    def tension(xk: float, pk: float, xh: np.ndarray, mp: _pam.PamParams) -> float:
        f = float(_pam.active_force(xk, pk, mp)) - mp.k_n_per_m * xk - float(np.dot(mp.k_h_n_per_m, xh))
        return max(0.0, f)

    tau = tension(x1, p1, xh1, bic) * m1 + tension(x2, p2, xh2, tri) * m2 + gravity_torque_nm(th, params)
    tau += -e.damping_nms_per_rad * om + patient_torque_k(th, om, math.nan, pack_patient(pt))
    tau -= (bic.zeta_n * abs(m1) + tri.zeta_n * abs(m2)) * math.tanh(om / omega_eps)
    j = e.inertia_kgm2 + pt.limb_inertia_kgm2 + bic.m_eq_kg * m1**2 + tri.m_eq_kg * m2**2
    tau_v = params.valves.tau_s
    sup = params.valves.supply_bar
    dx = np.empty_like(x)
    dx[0] = om
    dx[1] = tau / j
    dx[2] = (min(max(u[0], 0.0), sup) - p1) / tau_v
    dx[3] = (min(max(u[1], 0.0), sup) - p2) / tau_v
    dx[4 : 4 + n1] = m1 * om - np.asarray(bic.k_h_n_per_m) / np.asarray(bic.c_h_ns_per_m) * xh1
    dx[4 + n1 :] = m2 * om - np.asarray(tri.k_h_n_per_m) / np.asarray(tri.c_h_ns_per_m) * xh2
    return dx
