"""Closed-loop simulation on the fast path: the arm plant and the joint controller stepped inside one
compiled loop (no Python per period). Same kernels as :class:`~control_core.plant.ArmPlant` and
:class:`~control_core.controllers.JointController`, so it gives the same numbers as stepping those by
hand (tested), only ~100× faster.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from control_core._jit import borrow, kernel
from control_core.controllers.cmac import COLS_MAX
from control_core.controllers.guard import GS_PEAK, LEVEL_SOFTENED, LEVEL_TRIP, GuardParams
from control_core.controllers.joint import (
    CS_GUARD,
    CS_LEN,
    O_FF1,
    O_FF2,
    O_GUARD,
    O_P1,
    O_P2,
    O_THR,
    O_UC1,
    O_UC2,
    O_UP1,
    O_UP2,
    O_X1D,
    O_X2D,
    OUT_LEN,
    ControllerParams,
    JointController,
    controller_step_kernel,
    muscle_step_o,
)
from control_core.errors import check_range
from control_core.pam import active_force_k, fa_k, pam_substep_k
from control_core.plant import (
    H_X1,
    H_X2,
    HIST_LEN,
    MEAS_LEN,
    S_P1,
    S_P2,
    S_TH,
    STATE_LEN,
    PlantParams,
    measure_kernel,
    pack_plant,
    plant_step_kernel,
    record_history_k,
    rest_angle_deg,
)

R2D = 180.0 / math.pi
# columns of the result matrix
CHANNELS = (
    "t_s",
    "theta_d_deg",
    "theta_deg",
    "theta_meas_deg",
    "theta_r_deg",
    "x1_m",
    "x2_m",
    "x1_d_m",
    "x2_d_m",
    "p1_cmd_bar",
    "p2_cmd_bar",
    "p1_bar",
    "p2_bar",
    "u_cmac1_bar",
    "u_cmac2_bar",
    "u_pid1_bar",
    "u_pid2_bar",
    "u_ff1_bar",
    "u_ff2_bar",
    "guard_level",
)
(
    K_T,
    K_THD,
    K_TH,
    K_THM,
    K_THR,
    K_X1,
    K_X2,
    K_X1D,
    K_X2D,
    K_P1C,
    K_P2C,
    K_P1,
    K_P2,
    K_UC1,
    K_UC2,
    K_UP1,
    K_UP2,
    K_UF1,
    K_UF2,
    K_GUARD,
) = range(len(CHANNELS))
# the closed loop's summary (``stats``): the period the guard softened the controller, the period it
# tripped (-1: never), the guard's largest envelope [bar]
ST_SOFTEN, ST_TRIP, ST_PEAK = range(3)
STATS_LEN = 3


@kernel
def closed_loop_k(
    ref: np.ndarray,
    dt: float,
    tau_ext: np.ndarray,
    voluntary: bool,
    pp: np.ndarray,
    cp: np.ndarray,
    w1: np.ndarray,
    w2: np.ndarray,
    s: np.ndarray,
    out: np.ndarray,
    hist: np.ndarray,
    cs: np.ndarray,
    co: np.ndarray,
    meas6: np.ndarray,
    meas: np.ndarray,
    cols: np.ndarray,
    ref_i: np.ndarray,
    n_delay: int,
    ring: np.ndarray,
    stats: np.ndarray,
) -> None:
    """Run len(ref) control periods. ref: (n, 3) [rad, rad/s, rad/s²]; tau_ext: (n,) [N·m];
    s: plant state (modified); w1, w2: CMAC weights (learned in place); out: (n, len(CHANNELS)), angles
    in degrees (converted here: a pass over the columns afterwards cost ~5 % of a run). hist … ref_i: the
    periods' scratch, zeroed (:func:`closed_loop_scratch`), passed in so that the loop holds only its
    arguments, all borrowed (control_core._jit.borrow). n_delay, ring: the commands reach the valves
    ``n_delay`` periods late (the device link), through ``ring`` (n_delay + 1, 2). The controller's
    instability guard (CTL-1) softens the controller itself; once it reports a trip, the valves are vented
    for the rest of the run, as the engine's supervisor does. stats (``ST_*``): the guard's summary."""
    # fmt: off
    ref, tau_ext, pp, cp, w1, w2 = borrow(ref), borrow(tau_ext), borrow(pp), borrow(cp), borrow(w1), borrow(w2)
    s, out, hist, cs, co = borrow(s), borrow(out), borrow(hist), borrow(cs), borrow(co)
    meas6, meas, cols, ref_i = borrow(meas6), borrow(meas), borrow(cols), borrow(ref_i)
    ring, stats = borrow(ring), borrow(stats)
    # fmt: on
    n = ref.shape[0]
    head = record_history_k(s, hist, HIST_LEN - 1, pp)
    count = 1
    nr = n_delay + 1
    stats[ST_SOFTEN] = -1.0
    stats[ST_TRIP] = -1.0
    tripped = False
    for i in range(n):
        measure_kernel(s, hist, head, count, pp, meas6)
        meas[0] = meas6[0]
        meas[1] = meas6[1]
        meas[2] = meas6[2]
        # copies into preallocated arrays, not row views: numba reference-counts every view it makes
        # (docs/results.md, "Speed")
        ref_i[0] = ref[i, 0]
        ref_i[1] = ref[i, 1]
        ref_i[2] = ref[i, 2]
        controller_step_kernel(cs, w1, w2, cp, meas, ref_i, dt, cols, co)
        level = co[O_GUARD]
        if level >= LEVEL_SOFTENED and stats[ST_SOFTEN] < 0.0:
            stats[ST_SOFTEN] = i
        if level >= LEVEL_TRIP and not tripped:
            tripped = True
            stats[ST_TRIP] = i
        if tripped:  # a protective stop: vented from the period it tripped on
            co[O_P1] = 0.0
            co[O_P2] = 0.0
        x1 = hist[head, H_X1]  # the newest history entry is this state's (record_history_k)
        x2 = hist[head, H_X2]
        out[i, K_T] = i * dt
        out[i, K_THD] = ref[i, 0] * R2D
        out[i, K_TH] = s[S_TH] * R2D
        out[i, K_THM] = meas6[0] * R2D
        out[i, K_THR] = co[O_THR] * R2D
        out[i, K_X1] = x1
        out[i, K_X2] = x2
        out[i, K_X1D] = co[O_X1D]
        out[i, K_X2D] = co[O_X2D]
        out[i, K_P1C] = co[O_P1]
        out[i, K_P2C] = co[O_P2]
        out[i, K_P1] = s[S_P1]
        out[i, K_P2] = s[S_P2]
        out[i, K_UC1] = co[O_UC1]
        out[i, K_UC2] = co[O_UC2]
        out[i, K_UP1] = co[O_UP1]
        out[i, K_UP2] = co[O_UP2]
        out[i, K_UF1] = co[O_FF1]
        out[i, K_UF2] = co[O_FF2]
        out[i, K_GUARD] = level
        target = ref[i, 0] if voluntary else math.nan
        ring[i % nr, 0] = co[O_P1]
        ring[i % nr, 1] = co[O_P2]
        if i >= n_delay:
            j = (i - n_delay) % nr
            p1, p2 = ring[j, 0], ring[j, 1]
        else:  # nothing has reached the valves yet: they stay vented
            p1, p2 = 0.0, 0.0
        plant_step_kernel(s, p1, p2, dt, tau_ext[i], target, pp)
        head = record_history_k(s, hist, head, pp)
        if count < HIST_LEN:
            count += 1
    stats[ST_PEAK] = cs[CS_GUARD + GS_PEAK]


def closed_loop_scratch() -> tuple[np.ndarray, ...]:
    """:func:`closed_loop_k`'s scratch, zeroed: history ring, controller state and output, sensor output
    (kept across periods: the held mocap sample is not recomputed), measurement, CMAC column factors,
    reference row."""
    return (
        np.zeros((HIST_LEN, 4)),
        np.zeros(CS_LEN),
        np.zeros(OUT_LEN),
        np.zeros(MEAS_LEN),
        np.zeros(3),
        np.zeros(COLS_MAX),
        np.zeros(3),
    )


@dataclass(frozen=True)
class SimResult:
    """A closed-loop run: ``data[:, k]`` for ``CHANNELS[k]``; angles in degrees; learned ``weights``
    (2, n_r); the plant's final state; when the instability guard softened the controller and when it
    tripped [s from the start] (None: never); the guard's largest envelope [bar]."""

    data: np.ndarray
    weights: np.ndarray
    final_state: np.ndarray
    guard_softened_s: float | None = None
    guard_trip_s: float | None = None
    guard_peak_bar: float = 0.0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, CHANNELS.index(name)]

    @property
    def error_deg(self) -> np.ndarray:
        return self["theta_d_deg"] - self["theta_deg"]


def simulate_session(
    ref_deg: np.ndarray,
    plant: PlantParams | None = None,
    controller: ControllerParams | None = None,
    dt_s: float = 1e-3,
    weights: np.ndarray | None = None,
    tau_ext_nm: np.ndarray | None = None,
    theta0_deg: float | None = None,
    voluntary: bool = True,
    guard: GuardParams | None = None,
) -> SimResult:
    """Run a sampled reference ``ref_deg`` (n × 3: θ_d [deg], θ̇_d [deg/s], θ̈_d [deg/s²] at ``dt_s``).

    The arm starts vented at rest (or at ``theta0_deg``); ``weights`` seeds the CMAC (a previous
    session's); ``tau_ext_nm`` is an external torque per period (disturbances). The plant's
    ``link_delay_s`` delays the commands by whole periods. ``guard``: the instability guard's settings
    (default: the controller's; ``GuardParams(enabled=False)`` to watch a loop go unstable).
    """
    plant = plant or PlantParams()
    controller = controller or ControllerParams()
    check_range("dt_s", dt_s, 1e-5, 0.05, "s")
    ref = np.ascontiguousarray(np.radians(np.asarray(ref_deg, dtype=float)))
    if ref.ndim != 2 or ref.shape[1] != 3 or ref.shape[0] < 1:
        raise ValueError(f"ref_deg must have shape (n, 3), got {ref.shape}")
    if not np.all(np.isfinite(ref)):
        raise ValueError("ref_deg has non-finite values")
    n = ref.shape[0]
    tau = np.zeros(n) if tau_ext_nm is None else np.ascontiguousarray(tau_ext_nm, dtype=float)
    if tau.shape != (n,):
        raise ValueError(f"tau_ext_nm must have {n} samples, got {tau.shape}")
    if guard is not None:
        controller = replace(controller, guard=guard)
    jc = JointController(controller, weights)
    w1, w2 = jc.w1, jc.w2
    s = np.zeros(STATE_LEN)
    s[S_TH] = math.radians(rest_angle_deg(plant) if theta0_deg is None else theta0_deg)
    out = np.zeros((n, len(CHANNELS)))
    n_delay = int(round(plant.link_delay_s / dt_s))
    stats = np.zeros(STATS_LEN)
    hist, cs, co, meas6, meas, cols, ref_i = closed_loop_scratch()
    closed_loop_k(
        ref,
        dt_s,
        tau,
        voluntary,
        pack_plant(plant),
        jc.packed,
        w1,
        w2,
        s,
        out,
        hist,
        cs,
        co,
        meas6,
        meas,
        cols,
        ref_i,
        n_delay,
        np.zeros((n_delay + 1, 2)),
        stats,
    )
    soft, trip = stats[ST_SOFTEN], stats[ST_TRIP]
    return SimResult(
        out,
        np.stack([w1, w2]),
        s,
        None if soft < 0 else float(soft) * dt_s,
        None if trip < 0 else float(trip) * dt_s,
        float(stats[ST_PEAK]),
    )


# --- single muscle (figs. 10-13) ---------------------------------------------------------------------------


@kernel
def pam_closed_loop_k(
    ref: np.ndarray,
    dt: float,
    n_sub: int,
    load_n: float,
    pp: np.ndarray,
    gp: np.ndarray,
    cv: np.ndarray,
    mode: int,
    eta_on: bool,
    paper_inputs: bool,
    fw: float,
    p_max: float,
    w: np.ndarray,
    out: np.ndarray,
) -> None:
    """One PAM (eq. 8-9) under CMAC/PID pressure control (eq. 41) with a constant load [N] pulling it
    back. ref: (n, 3) x_d [m], ẋ_d, ẍ_d; out: (n, 6) t, x_d, x, P, u_cmac, u_pid."""
    s = np.zeros(2 + 10)
    q = np.zeros(10)
    cols = np.zeros(COLS_MAX)
    p = 0.0
    h = dt / n_sub
    for i in range(ref.shape[0]):
        x = s[0]
        fa = fa_k(x, pp)
        uc, up = muscle_step_o(
            q,
            0,
            gp,
            0,
            cv,
            0,
            w,
            cols,
            mode,
            eta_on,
            paper_inputs,
            x,
            ref[i, 0],
            ref[i, 1],
            ref[i, 2],
            fa,
            fw,
            dt,
            0.0,
            p_max,
            1.0,
            1.0,
        )
        p = min(max(uc + up, 0.0), p_max)
        out[i, 0] = i * dt
        out[i, 1] = ref[i, 0]
        out[i, 2] = x
        out[i, 3] = p
        out[i, 4] = uc
        out[i, 5] = up
        for _ in range(n_sub):
            f = active_force_k(s[0], p, pp) - load_n
            pam_substep_k(s, f, False, h, pp)
