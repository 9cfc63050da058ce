"""The joint-level controller: desired angle → both muscles' desired contractions → CMAC + PID per
muscle (eq. 41) → valve pressures, with a co-contraction (base) pressure and the paper's speed-limited
cascade for clinical trajectories.

Per muscle k (contraction coordinate, so more pressure → more contraction for both)::

    e_k = x_kd - x_k,   u_k = w_kᵀ φ(x_k, x_kd) + PID_k(e_k),   P_k = clip(P_base,k + u_k, 0, P_max)

Both muscles follow their own desired lengths (eqs. 2-3, 21 at θ_d); because x1 grows and x2 shrinks
with θ, the two position loops act antagonistically by themselves. Modes: ``pid`` (fig. 10),
``cmac`` (fig. 11) and ``ff-fb`` (eq. 41, fig. 12). The cascade (``speed_limit_deg_s`` > 0) is the
speed loop the paper put around the position loop for the convex trajectories (§5.2 (3)): a reference
governor whose rate and acceleration are limited, starting from the measured angle (bumpless).

``controller_step_kernel`` holds the whole step (also for the live loop's compiled path);
:class:`JointController` is its Python face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from control_core import pam as _pam
from control_core._jit import inline_kernel
from control_core.controllers.cmac import (
    C_ACC,
    C_EPSF,
    C_KD,
    C_KP,
    C_PREV,
    CMAC_PACKED_LEN,
    COLS_MAX,
    CMACConfig,
    cmac_learn_at_o,
    cmac_output_at_o,
)
from control_core.controllers.guard import (
    GP_GAIN,
    GP_RAMP,
    GUARD_PACKED_LEN,
    GUARD_STATE_LEN,
    LEVEL_SOFTENED,
    GuardParams,
    guard_step_o,
)
from control_core.controllers.pid import G_HI, G_LO, Q_D, Q_I, Q_P, PIDGains, pid_step_o
from control_core.elbow import ELBOW_PACKED_LEN, ElbowParams, contractions, moment_arm_biceps, pack_elbow
from control_core.errors import check_range
from control_core.pam import P_K, PACKED_LEN, active_force_o, fa_o
from control_core.plant import Measurement, kinematics_rate_o

MODES = ("pid", "cmac", "ff-fb")


@dataclass(frozen=True)
class Command:
    """Valve pressures [bar] and the parts that made them (for logging and the assistance split)."""

    p1_bar: float
    p2_bar: float
    u_cmac1: float
    u_cmac2: float
    u_pid1: float
    u_pid2: float
    x1_d_m: float
    x2_d_m: float
    theta_r_deg: float


CMAC_INPUTS = ("reference", "paper")


# The arm's CMAC and PID settings, from a random search with local refinement over the nominal accuracy
# targets (control_core.tuning; docs/results.md "Tuning"). Every target is met here, fig. 15 for each of six
# noise seeds; the margins are thin (5 % on fig. 15's band, 9 % on the 10-cycle ratio), and ±15 % on most
# single settings misses one of those two.
ARM_CMAC: dict[str, float] = {
    "eta": 3.6e-5,
    "sigma_scale": 0.82,
    "kp_eps": 183.0,
    "kd_eps": 11.6,
    "preview_s": 0.0153,
}
ARM_PID = {"kp": 258.0, "ki": 1060.0, "kd": 20.5}
ARM_CMAC_R = 14  # intervals per input: 15 × 15 weights per muscle


def default_cmac(
    elbow: ElbowParams,
    muscle: int,
    inputs: str = "reference",
    r: int = ARM_CMAC_R,
    margin: float = 0.15,
    speed_deg_s: float = 450.0,
    **kw: Any,
) -> CMACConfig:
    """A CMAC over the muscle's contraction range on the device range (± margin), with the arm's tuned
    learning settings (:data:`ARM_CMAC`, docs/results.md "Tuning"); ``kw`` overrides them.

    ``inputs='paper'``: s = [x, x_d] (eq. 29), both over the contraction range. ``'reference'``:
    s = [x_d, ẋ_d], the second over the contraction rate at ``speed_deg_s`` (docs/model.md).
    """
    if inputs not in CMAC_INPUTS:
        raise ValueError(f"cmac inputs={inputs!r} is not one of {list(CMAC_INPUTS)}")
    th = np.radians(np.linspace(elbow.theta_min_deg, elbow.theta_max_deg, 201))
    x = contractions(th, elbow)[muscle]
    lo, hi = float(np.min(x)), float(np.max(x))
    pad = margin * (hi - lo)
    kw = {**ARM_CMAC, **kw}
    if inputs == "paper":
        return CMACConfig(s_min=(lo - pad, lo - pad), s_max=(hi + pad, hi + pad), r=(r, r), **kw)
    arm = moment_arm_biceps(th, elbow) if muscle == 0 else np.full_like(th, elbow.d3_m)
    vmax = float(np.max(arm)) * math.radians(speed_deg_s)
    return CMACConfig(s_min=(lo - pad, -vmax), s_max=(hi + pad, vmax), r=(r, r), **kw)


@dataclass(frozen=True)
class ModelFeedforward:
    """The arm's inverse model as a calibration found it, fed forward at the previewed reference:

        τ_ff = J θ̈ + C θ̇ + F_c tanh(θ̇ / 0.05 rad/s) + g_sin sin θ + g_cos cos θ + k_lin θ + c0

    less the torque the co-contraction (base) pressures already give at that pose, shared between the
    muscles as pressure through their force maps (eq. 20) and moment arms (eqs. 4-5). Torques are in the
    frame of the controller's muscle model (docs/model.md, "Calibration"). inertia_kgm2 [kg·m²],
    damping_nms_per_rad [N·m·s/rad], coulomb_nm [N·m], g_sin_nm / g_cos_nm / c0_nm [N·m],
    k_lin_nm_per_rad [N·m/rad]; preview_s: how far ahead the reference is read (the loop's lag) [s]."""

    inertia_kgm2: float
    damping_nms_per_rad: float = 0.0
    coulomb_nm: float = 0.0
    g_sin_nm: float = 0.0
    g_cos_nm: float = 0.0
    k_lin_nm_per_rad: float = 0.0
    c0_nm: float = 0.0
    preview_s: float = 0.0

    def __post_init__(self) -> None:
        for name, lo, hi, unit in (
            ("inertia_kgm2", 0.0, 5.0, "kg·m²"),
            ("damping_nms_per_rad", -5.0, 50.0, "N·m·s/rad"),
            ("coulomb_nm", 0.0, 20.0, "N·m"),
            ("g_sin_nm", -100.0, 100.0, "N·m"),
            ("g_cos_nm", -100.0, 100.0, "N·m"),
            ("k_lin_nm_per_rad", -100.0, 100.0, "N·m/rad"),
            ("c0_nm", -100.0, 100.0, "N·m"),
            ("preview_s", 0.0, 0.2, "s"),
        ):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi, unit))

    def packed(self) -> np.ndarray:
        v = np.zeros(FF_PACKED_LEN)
        v[FF_ON] = 1.0
        v[FF_J], v[FF_C], v[FF_FC] = self.inertia_kgm2, self.damping_nms_per_rad, self.coulomb_nm
        v[FF_GS], v[FF_GC], v[FF_KL], v[FF_C0] = (
            self.g_sin_nm,
            self.g_cos_nm,
            self.k_lin_nm_per_rad,
            self.c0_nm,
        )
        v[FF_PREV] = self.preview_s
        return v

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class ControllerParams:
    """mode: 'pid' | 'cmac' | 'ff-fb'. pid1/pid2: gains on the contraction error [bar/m, bar/(m·s),
    bar·s/m] (output limits are set from the base pressure). cmac1/cmac2: CMAC configs (None: the
    muscle's range from the nominal elbow). base_bar: co-contraction pressures (P_base,1, P_base,2)
    [bar]; p_max_bar: pressure cap [bar]; filter_hz: the measurement differentiator's bandwidth [Hz];
    speed_limit_deg_s (0: no cascade), cascade_gain_per_s, accel_limit_deg_s2: the speed loop;
    learn: CMAC learning on; elbow: the nominal model the controller believes in. cmac_inputs:
    'reference' (s = [x_d, ẋ_d], default) or 'paper' (s = [x, x_d], eq. 29) — see docs/model.md.
    soft_start_s: the co-contraction pressure ramps up over this time after a reset (no jolt) [s].
    feedforward: the arm's inverse model from a calibration (None: none; docs/model.md).
    dither_bar, dither_bit_s: a calibration run's pseudo-random pressure dither, common to both muscles
    with half of it antagonistic, one bit every ``dither_bit_s`` (0 bar: none) [bar, s]. guard: the
    instability guard's settings (control_core.controllers.guard; CTL-1). sensing_delay_s: how old a
    measurement is when the controller reads it (a calibration measures it) [s]: the feedback and the
    CMAC's learning compare it with the reference of that long ago, so the arm itself, not its late
    image, follows the plan. hold_ki_factor: the PID's integral gain while the reference holds still
    (a plateau), as a multiple of ki: a slow loop then pushes through the joint's static friction on a
    plateau without the integral's phase lag while the arm moves."""

    mode: str = "ff-fb"
    cmac_inputs: str = "reference"
    pid1: PIDGains = field(default_factory=lambda: PIDGains(**ARM_PID, d_filter_tau_s=0.0))
    pid2: PIDGains = field(default_factory=lambda: PIDGains(**ARM_PID, d_filter_tau_s=0.0))
    cmac1: CMACConfig | None = None
    cmac2: CMACConfig | None = None
    base_bar: tuple[float, float] = (2.0, 2.0)
    p_max_bar: float = 6.0
    filter_hz: float = 83.0
    speed_limit_deg_s: float = 0.0
    cascade_gain_per_s: float = 20.0
    accel_limit_deg_s2: float = 2000.0
    soft_start_s: float = 0.5
    learn: bool = True
    elbow: ElbowParams = field(default_factory=ElbowParams)
    feedforward: ModelFeedforward | None = None
    dither_bar: float = 0.0
    dither_bit_s: float = 0.04
    guard: GuardParams = field(default_factory=GuardParams)
    sensing_delay_s: float = 0.0
    hold_ki_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r} is not one of {list(MODES)}")
        object.__setattr__(self, "p_max_bar", check_range("p_max_bar", self.p_max_bar, 0.1, 8.0, "bar"))
        for i, b in enumerate(self.base_bar):
            check_range(f"base_bar[{i}]", b, 0.0, self.p_max_bar, "bar")
        object.__setattr__(self, "filter_hz", check_range("filter_hz", self.filter_hz, 0.5, 500.0, "Hz"))
        object.__setattr__(
            self,
            "speed_limit_deg_s",
            check_range("speed_limit_deg_s", self.speed_limit_deg_s, 0.0, 1000.0, "deg/s"),
        )
        object.__setattr__(
            self,
            "cascade_gain_per_s",
            check_range("cascade_gain_per_s", self.cascade_gain_per_s, 0.1, 1000.0, "1/s"),
        )
        object.__setattr__(
            self,
            "accel_limit_deg_s2",
            check_range("accel_limit_deg_s2", self.accel_limit_deg_s2, 1.0, 1e6, "deg/s²"),
        )
        if self.cmac_inputs not in CMAC_INPUTS:
            raise ValueError(f"cmac_inputs={self.cmac_inputs!r} is not one of {list(CMAC_INPUTS)}")
        object.__setattr__(self, "dither_bar", check_range("dither_bar", self.dither_bar, 0.0, 1.0, "bar"))
        object.__setattr__(
            self, "sensing_delay_s", check_range("sensing_delay_s", self.sensing_delay_s, 0.0, 0.1, "s")
        )
        object.__setattr__(
            self, "hold_ki_factor", check_range("hold_ki_factor", self.hold_ki_factor, 1.0, 10.0)
        )
        object.__setattr__(
            self, "dither_bit_s", check_range("dither_bit_s", self.dither_bit_s, 0.002, 1.0, "s")
        )
        if self.cmac1 is None:
            object.__setattr__(self, "cmac1", default_cmac(self.elbow, 0, self.cmac_inputs))
        if self.cmac2 is None:
            object.__setattr__(self, "cmac2", default_cmac(self.elbow, 1, self.cmac_inputs))


# packed controller parameters
(CP_MODE, CP_PB1, CP_PB2, CP_PMAX, CP_FW, CP_VMAX, CP_KV, CP_AMAX, CP_LEARN, CP_CIN, CP_SOFT) = range(11)
CP_PID1 = 11
CP_PID2 = CP_PID1 + 6
CP_CMAC1 = CP_PID2 + 6
CP_CMAC2 = CP_CMAC1 + CMAC_PACKED_LEN
CP_ELBOW = CP_CMAC2 + CMAC_PACKED_LEN
CP_BIC = CP_ELBOW + ELBOW_PACKED_LEN
CP_TRI = CP_BIC + PACKED_LEN

# the model-based feedforward (ModelFeedforward.packed): on, J, C, Coulomb, static map (sin, cos, θ, 1),
# preview, spare
CP_FF = CP_TRI + PACKED_LEN
FF_ON, FF_J, FF_C, FF_FC, FF_GS, FF_GC, FF_KL, FF_C0, FF_PREV = range(9)
FF_PACKED_LEN = 10
# a calibration's pressure dither: amplitude [bar] and bit length [s]
CP_DITHER = CP_FF + FF_PACKED_LEN
CP_DITHER_BIT = CP_DITHER + 1
# the instability guard's settings (GuardParams.packed)
CP_GUARD = CP_DITHER_BIT + 1
# how old a measurement is when read [s]
CP_SENSE = CP_GUARD + GUARD_PACKED_LEN
# the integral gain's factor while the reference holds still
CP_HOLD_KI = CP_SENSE + 1
CP_LEN = CP_HOLD_KI + 1
# the reference holds still below this speed [rad/s] (2 °/s): the integral's boost is full at 0 and falls
# linearly to none here
HOLD_RATE_RAD_S = math.radians(2.0)

# controller state: reference governor, then 12 per muscle (6 PID + 4 differentiator + filtered ε + spare),
# then what the instability guard sets: the feedback gains' reduction (0: none) and learning frozen (1),
# then the guard's own state
CS_THR, CS_OMR, CS_ALR, CS_INIT, CS_T = range(5)
CS_M1 = 5
CS_M2 = CS_M1 + 12
CS_GRED = CS_M2 + 12
CS_FREEZE = CS_GRED + 1
CS_GUARD = CS_FREEZE + 1
CS_LEN = CS_GUARD + GUARD_STATE_LEN
M_XF, M_VF, M_AF, M_FINIT, M_EPS = 6, 7, 8, 9, 10

# output
# O_GUARD: the instability guard's level (0 quiet, 1 softened, 2 trip: the supervisor's CTL-1 stop)
(O_P1, O_P2, O_UC1, O_UC2, O_UP1, O_UP2, O_X1D, O_X2D, O_THR, O_E1, O_E2, O_FF1, O_FF2, O_GUARD) = range(14)
OUT_LEN = 14


def pack_controller(c: ControllerParams) -> np.ndarray:
    v = np.zeros(CP_LEN)
    v[CP_MODE] = MODES.index(c.mode)
    v[CP_PB1], v[CP_PB2], v[CP_PMAX] = c.base_bar[0], c.base_bar[1], c.p_max_bar
    v[CP_FW] = 2 * math.pi * c.filter_hz
    v[CP_VMAX] = math.radians(c.speed_limit_deg_s)
    v[CP_KV] = c.cascade_gain_per_s
    v[CP_AMAX] = math.radians(c.accel_limit_deg_s2)
    v[CP_LEARN] = 1.0 if c.learn else 0.0
    v[CP_CIN] = CMAC_INPUTS.index(c.cmac_inputs)
    v[CP_SOFT] = c.soft_start_s
    for off, gains, base in ((CP_PID1, c.pid1, c.base_bar[0]), (CP_PID2, c.pid2, c.base_bar[1])):
        g = gains.packed()
        # the PID's output (and so its integral) is bounded by what the valve can still add or remove
        g[G_LO], g[G_HI] = -base, c.p_max_bar - base
        v[off : off + 6] = g
    assert c.cmac1 is not None and c.cmac2 is not None
    v[CP_CMAC1 : CP_CMAC1 + CMAC_PACKED_LEN] = c.cmac1.packed()
    v[CP_CMAC2 : CP_CMAC2 + CMAC_PACKED_LEN] = c.cmac2.packed()
    v[CP_ELBOW:CP_BIC] = pack_elbow(c.elbow)
    v[CP_BIC:CP_TRI] = _pam.pack(c.elbow.biceps)
    v[CP_TRI:CP_FF] = _pam.pack(c.elbow.triceps)
    if c.feedforward is not None:
        v[CP_FF : CP_FF + FF_PACKED_LEN] = c.feedforward.packed()
    v[CP_DITHER], v[CP_DITHER_BIT] = c.dither_bar, c.dither_bit_s
    v[CP_GUARD : CP_GUARD + GUARD_PACKED_LEN] = c.guard.packed()
    v[CP_SENSE] = c.sensing_delay_s
    v[CP_HOLD_KI] = c.hold_ki_factor
    return v


@inline_kernel
def muscle_step_o(
    q: np.ndarray,
    qo: int,
    gp: np.ndarray,
    go: int,
    cv: np.ndarray,
    co: int,
    w: np.ndarray,
    cols: np.ndarray,
    mode: int,
    learn: bool,
    paper_inputs: bool,
    x: float,
    xd: float,
    xd_dot: float,
    xd_ddot: float,
    fa: float,
    fw: float,
    dt: float,
    base: float,
    pmax: float,
    gain_scale: float,
    ki_scale: float,
) -> tuple[float, float]:
    """One muscle's CMAC + PID step (eq. 41); returns (u_cmac, u_pid) [bar]. ``q[qo:]`` holds the PID
    state (6) and a critically damped second-order differentiator of x (x_f, ẋ_f, ẍ_f, init); the PID
    gains are at ``gp[go:]`` and the CMAC config at ``cv[co:]`` (offsets, not views: see
    ``control_core._jit.inline_kernel``).

    The CMAC does not learn further into a saturated valve (its anti-windup, like the PID's clamp).
    ``gain_scale`` < 1 lowers the PID's proportional and derivative parts (the instability guard; the
    integral, which holds the load, is kept); ``ki_scale`` multiplies the integral's gain (a plateau's
    boost); ``base`` is the pressure the CMAC and PID add to."""
    if q[qo + M_FINIT] == 0.0:
        q[qo + M_XF] = x
        q[qo + M_VF] = xd_dot
        q[qo + M_AF] = 0.0
        q[qo + M_FINIT] = 1.0
    acc = fw * fw * (x - q[qo + M_XF]) - 2.0 * fw * q[qo + M_VF]
    q[qo + M_VF] += acc * dt
    q[qo + M_XF] += q[qo + M_VF] * dt
    q[qo + M_AF] = acc
    e = xd - x
    e_dot = xd_dot - q[qo + M_VF]
    e_ddot = xd_ddot - q[qo + M_AF]
    u_pid = 0.0
    if mode != 1:
        u_pid = pid_step_o(q, qo, gp, go, xd, x, dt, xd_dot, q[qo + M_VF], ki_scale)  # state: q[qo:qo+6]
        if gain_scale < 1.0:
            u_pid = q[qo + Q_P] * gain_scale + q[qo + Q_I] + q[qo + Q_D] * gain_scale
            u_pid = min(max(u_pid, gp[go + G_LO]), gp[go + G_HI])
    u_c = 0.0
    if mode != 0:
        # the fields are computed where they are used (cmac_output_at_o, cmac_learn_at_o), never stored
        s0, s1 = (x, xd) if paper_inputs else (xd, xd_dot)  # the lookup learning uses
        d = 0.0 if paper_inputs else cv[co + C_PREV]
        if d > 0.0:  # the output is read at the previewed reference
            u_c = cmac_output_at_o(
                xd + d * xd_dot + 0.5 * d * d * xd_ddot, xd_dot + d * xd_ddot, cv, co, w, cols
            )
        else:
            u_c = cmac_output_at_o(s0, s1, cv, co, w, cols)
        if learn:
            eps = cv[co + C_ACC] * e_ddot + cv[co + C_KD] * e_dot + cv[co + C_KP] * e
            if (
                cv[co + C_EPSF] > 0.0
            ):  # low-pass ε (ILC's Q-filter): harmonics the loop cannot follow are not learnt
                a = dt / (1.0 / (2.0 * math.pi * cv[co + C_EPSF]) + dt)
                q[qo + M_EPS] += a * (eps - q[qo + M_EPS])
                eps = q[qo + M_EPS]
            p = base + u_c + u_pid
            if not ((p >= pmax and eps > 0.0) or (p <= 0.0 and eps < 0.0)):
                cmac_learn_at_o(s0, s1, cv, co, w, cols, eps, fa)
    return u_c, u_pid


@inline_kernel
def dither_o(t: float, bit_s: float) -> tuple[float, float]:
    """Two independent pseudo-random ±1 sequences, one bit every ``bit_s`` of the controller's time
    (a multiplicative hash of the bit's index): the calibration's common and antagonistic dither."""
    k = np.int64(t / bit_s)
    h = (k * np.int64(2654435761)) & np.int64(0xFFFFFFFF)
    return (1.0 if (h >> 7) & 1 else -1.0), (1.0 if (h >> 13) & 1 else -1.0)


@inline_kernel
def model_feedforward_o(
    cp: np.ndarray, th: float, om: float, al: float, pb1: float, pb2: float, pmax: float
) -> tuple[float, float]:
    """The model-based feedforward's pressures (ΔP1, ΔP2) [bar] for the reference (θ, θ̇, θ̈) [rad, rad/s,
    rad/s²], read ``preview`` ahead: the torque the inverse model asks for, less what the base pressures
    already give at that pose, shared equally between the muscles through ∂T/∂P = f_a(x) and their moment
    arms (``ModelFeedforward``)."""
    f = CP_FF
    d = cp[f + FF_PREV]
    thp = th + d * om + 0.5 * d * d * al
    omp = om + d * al
    tau = (
        cp[f + FF_J] * al
        + cp[f + FF_C] * omp
        + cp[f + FF_FC] * math.tanh(omp / 0.05)
        + cp[f + FF_GS] * math.sin(thp)
        + cp[f + FF_GC] * math.cos(thp)
        + cp[f + FF_KL] * thp
        + cp[f + FF_C0]
    )
    x1, x2, m1, m2, _ = kinematics_rate_o(thp, cp, CP_ELBOW)
    t1 = active_force_o(x1, pb1, cp, CP_BIC) - cp[CP_BIC + P_K] * x1
    t2 = active_force_o(x2, pb2, cp, CP_TRI) - cp[CP_TRI + P_K] * x2
    need = tau - (max(t1, 0.0) * m1 + max(t2, 0.0) * m2)
    fa1 = max(fa_o(x1, cp, CP_BIC), 1.0)
    fa2 = max(fa_o(x2, cp, CP_TRI), 1.0)
    dp1 = 0.5 * need / (fa1 * max(m1, 1e-3))
    dp2 = 0.5 * need / (fa2 * min(m2, -1e-3))
    return min(max(dp1, -pb1), pmax - pb1), min(max(dp2, -pb2), pmax - pb2)


@inline_kernel
def controller_step_kernel(
    cs: np.ndarray,
    w1: np.ndarray,
    w2: np.ndarray,
    cp: np.ndarray,
    meas: np.ndarray,
    ref: np.ndarray,
    dt: float,
    cols: np.ndarray,
    out: np.ndarray,
) -> None:
    """One control period for both muscles, in place.

    cs: state (``CS_*``, zeros = fresh); w1, w2: CMAC weights (n_r each); cp: ``pack_controller(params)``;
    meas: [θ rad, x1 m, x2 m]; ref: [θ_d rad, θ̇_d rad/s, θ̈_d rad/s²]; dt [s]; cols: scratch of
    ``COLS_MAX``; out (``O_*``): pressures, CMAC and PID parts, desired contractions.
    """
    th_d = ref[0]
    om_d = ref[1]
    al_d = ref[2]
    vmax = cp[CP_VMAX]
    if vmax > 0.0:
        if cs[CS_INIT] == 0.0:
            cs[CS_THR] = meas[0]
            cs[CS_OMR] = 0.0
            cs[CS_INIT] = 1.0
        om = om_d + cp[CP_KV] * (th_d - cs[CS_THR])
        om = min(max(om, -vmax), vmax)
        amax = cp[CP_AMAX]
        al = (om - cs[CS_OMR]) / dt
        al = min(max(al, -amax), amax)
        om = cs[CS_OMR] + al * dt
        cs[CS_THR] += om * dt
        cs[CS_OMR] = om
        cs[CS_ALR] = al
        th_r, om_r, al_r = cs[CS_THR], om, al
    else:
        th_r, om_r, al_r = th_d, om_d, al_d
    # the measurement is `ls` old: the loop compares it with the reference of then (second-order
    # extrapolation back), the CMAC learns at that input, and the previews read ahead from there
    th_gov = th_r
    ls = cp[CP_SENSE]
    if ls > 0.0:
        th_r = th_r - ls * om_r + 0.5 * ls * ls * al_r
        om_r = om_r - ls * al_r
    x1d, x2d, m1, m2, dm1 = kinematics_rate_o(th_r, cp, CP_ELBOW)
    x1d_dot = m1 * om_r
    x1d_ddot = m1 * al_r + dm1 * om_r * om_r
    x2d_dot = m2 * om_r
    x2d_ddot = m2 * al_r
    mode = int(cp[CP_MODE])
    learn = cp[CP_LEARN] > 0.0 and cs[CS_FREEZE] == 0.0
    gain_scale = 1.0 - cs[CS_GRED]
    # the integral's boost while the reference holds still (blended out by HOLD_RATE_RAD_S)
    ki_scale = 1.0 + (cp[CP_HOLD_KI] - 1.0) * max(0.0, 1.0 - abs(om_r) / HOLD_RATE_RAD_S)
    paper = cp[CP_CIN] == 1.0
    fw = cp[CP_FW]
    fa1 = fa_o(meas[1], cp, CP_BIC)
    fa2 = fa_o(meas[2], cp, CP_TRI)
    pmax = cp[CP_PMAX]
    # soft start: the base (co-contraction) pressure ramps in after a reset
    ramp = 1.0
    if cp[CP_SOFT] > 0.0 or cp[CP_DITHER] > 0.0:
        cs[CS_T] += dt
    if cp[CP_SOFT] > 0.0:
        ramp = min(1.0, cs[CS_T] / cp[CP_SOFT])
    pb1 = cp[CP_PB1] * ramp
    pb2 = cp[CP_PB2] * ramp
    ff1 = 0.0
    ff2 = 0.0
    if cp[CP_FF + FF_ON] > 0.0:
        ff1, ff2 = model_feedforward_o(cp, th_r, om_r, al_r, pb1, pb2, pmax)
        ff1 *= ramp
        ff2 *= ramp
    # the muscles' state, gains and CMAC configs by offset into cs and cp (no views)
    uc1, up1 = muscle_step_o(
        cs,
        CS_M1,
        cp,
        CP_PID1,
        cp,
        CP_CMAC1,
        w1,
        cols,
        mode,
        learn,
        paper,
        meas[1],
        x1d,
        x1d_dot,
        x1d_ddot,
        fa1,
        fw,
        dt,
        pb1 + ff1,
        pmax,
        gain_scale,
        ki_scale,
    )
    uc2, up2 = muscle_step_o(
        cs,
        CS_M2,
        cp,
        CP_PID2,
        cp,
        CP_CMAC2,
        w2,
        cols,
        mode,
        learn,
        paper,
        meas[2],
        x2d,
        x2d_dot,
        x2d_ddot,
        fa2,
        fw,
        dt,
        pb2 + ff2,
        pmax,
        gain_scale,
        ki_scale,
    )
    p1 = pb1 + ff1 + uc1 + up1
    p2 = pb2 + ff2 + uc2 + up2
    if cp[CP_DITHER] > 0.0:
        common, diff = dither_o(cs[CS_T], cp[CP_DITHER_BIT])
        p1 += cp[CP_DITHER] * ramp * (common + 0.5 * diff)
        p2 += cp[CP_DITHER] * ramp * (common - 0.5 * diff)
    # non-finite never reaches a valve: NaN compares false, so it lands on 0 (vent)
    out[O_P1] = min(max(p1, 0.0), pmax) if p1 == p1 else 0.0
    out[O_P2] = min(max(p2, 0.0), pmax) if p2 == p2 else 0.0
    out[O_UC1], out[O_UC2], out[O_UP1], out[O_UP2] = uc1, uc2, up1, up2
    out[O_X1D], out[O_X2D], out[O_THR] = x1d, x2d, th_gov
    out[O_E1] = x1d - meas[1]
    out[O_E2] = x2d - meas[2]
    out[O_FF1] = ff1
    out[O_FF2] = ff2
    # the instability guard (CTL-1) watches this period's commands against the reference: once it acts,
    # learning stays frozen and the feedback gains ramp down to its share of theirs (bumpless); its
    # trip level is for the supervisor to act on
    level = guard_step_o(cs, CS_GUARD, cp, CP_GUARD, out[O_P1] - out[O_P2], th_d * (180.0 / math.pi), dt)
    if level >= LEVEL_SOFTENED:
        cs[CS_FREEZE] = 1.0
        gmax = 1.0 - cp[CP_GUARD + GP_GAIN]
        ramp_s = cp[CP_GUARD + GP_RAMP]
        cs[CS_GRED] = min(gmax, cs[CS_GRED] + (gmax * dt / ramp_s if ramp_s > 0.0 else gmax))
    out[O_GUARD] = level


class JointController:
    """CMAC + PID per muscle with the joint mapping and the optional speed-limited cascade.

    Explicit state, explicit ``dt``, no clock. ``get_weights``/``set_weights`` carry a patient's
    learned feedforward from one session to the next.
    """

    def __init__(self, params: ControllerParams | None = None, weights: np.ndarray | None = None) -> None:
        self.params = params or ControllerParams()
        self.packed = pack_controller(self.params)
        assert self.params.cmac1 is not None and self.params.cmac2 is not None
        self.w1 = np.zeros(self.params.cmac1.n_r)
        self.w2 = np.zeros(self.params.cmac2.n_r)
        self.state = np.zeros(CS_LEN)
        self.out = np.zeros(OUT_LEN)
        self._meas = np.zeros(3)
        self._ref = np.zeros(3)
        self._cols = np.zeros(COLS_MAX)
        if weights is not None:
            self.set_weights(weights)

    def reset(self, keep_weights: bool = True) -> None:
        self.state[:] = 0.0
        if not keep_weights:
            self.w1[:] = 0.0
            self.w2[:] = 0.0

    def get_weights(self) -> np.ndarray:
        """Both muscles' weights stacked, shape (2, n_r) (a copy)."""
        return np.stack([self.w1, self.w2]).copy()

    def set_weights(self, weights: np.ndarray) -> None:
        w = np.asarray(weights, dtype=float)
        if w.shape != (2, self.w1.size):
            raise ValueError(f"CMAC weights have shape {w.shape}, expected (2, {self.w1.size})")
        if not np.all(np.isfinite(w)):
            raise ValueError("CMAC weights contain non-finite values")
        self.w1[:] = w[0]
        self.w2[:] = w[1]

    def step(self, meas: Measurement, ref: tuple[float, float, float], dt_s: float) -> Command:
        self._meas[0] = math.radians(meas.theta_deg)
        self._meas[1] = meas.x1_m
        self._meas[2] = meas.x2_m
        self._ref[0] = math.radians(ref[0])
        self._ref[1] = math.radians(ref[1])
        self._ref[2] = math.radians(ref[2])
        controller_step_kernel(
            self.state,
            self.w1,
            self.w2,
            self.packed,
            self._meas,
            self._ref,
            dt_s,
            self._cols,
            self.out,
        )
        o = self.out
        return Command(
            float(o[O_P1]),
            float(o[O_P2]),
            float(o[O_UC1]),
            float(o[O_UC2]),
            float(o[O_UP1]),
            float(o[O_UP2]),
            float(o[O_X1D]),
            float(o[O_X2D]),
            math.degrees(o[O_THR]),
        )
