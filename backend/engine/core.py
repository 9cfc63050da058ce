"""The period logic shared by every loop driver: commands, state machine, safety supervisor, timing, telemetry.

Every function here is ``numba.njit(nogil=True, cache=True)`` and works only on the preallocated arrays
described in :mod:`backend.engine.layout`, so the same code runs

- inside the compiled real-time loop (:mod:`backend.engine.rtloop`, simulated arm, no GIL per period),
- from the Python driver (``LoopHost._py_period`` in :mod:`backend.engine.host`, any :class:`backend.arms.Arm`:
  network, scripted),
- against a virtual clock (``run_plan_offline`` and the tests).

A period is ``begin_period`` (commands at the boundary, safety on the measurement, reference) then the
controller, then ``end_period`` (safety on the command, clamping, vent decision, telemetry row, timing).
Both return an action bit mask (``ACT_*``); the drivers hand control back to Python only when a bit is
set, and every such hand-over happens with the muscles vented.
"""

# ruff: noqa: SIM109, SIM110  (explicit comparisons and loops compile to the tightest numba code)
from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

import numba as nb
import numpy as np
from numba.core import types
from numba.extending import intrinsic

from backend.engine.layout import (
    ACT_FAULT,
    ACT_LOAD,
    ACT_NONE,
    ACT_SESSION_END,
    ACT_SHUTDOWN,
    APPROACH,
    ARMED,
    C_CMAC1,
    C_CMAC2,
    C_COMP,
    C_DTHD,
    C_FLAGS,
    C_LAT,
    C_P1,
    C_P1C,
    C_P2,
    C_P2C,
    C_PID1,
    C_PID2,
    C_PLAN_T,
    C_SESSION,
    C_SPEED,
    C_STATE,
    C_T,
    C_THD,
    C_THETA,
    C_X1,
    C_X2,
    ESTOP_SOURCES,
    F_APPROACH,
    F_ENERGISED,
    F_MISSED,
    F_PAUSED,
    F_STALE,
    F_TRIPPED,
    F_VENTED,
    FAULT,
    HIST_BINS,
    IDLE,
    K_ESTOP_REQ,
    K_ESTOP_SRC,
    K_ESTOP_T,
    K_MB_R,
    K_MB_W,
    K_OUTCOME_SEQ,
    K_PERIODS,
    K_RING_W,
    K_SESSION,
    K_STATE,
    L_ANGLE_MARGIN,
    L_DEV_MAX,
    L_DEV_MIN,
    L_HB_TIMEOUT,
    L_OUTAGE_NS,
    L_P_HW_CAP,
    L_PMAX,
    L_RAMP_S,
    L_SPEED,
    L_SPEED_MARGIN,
    L_STALE_PERIODS,
    L_STOP_HOLD_S,
    L_STUCK_S,
    L_THETA_MAX,
    L_THETA_MIN,
    L_TRACK,
    M_AGE,
    M_FLAGS,
    M_P1,
    M_P2,
    M_THETA,
    M_X1,
    M_X2,
    MB_A0,
    MB_N,
    MB_OP,
    MB_T,
    MFLAG_DEVICE_VENTED,
    MFLAG_LINK_ERROR,
    NS_HIST,
    OP_ESTOP,
    OP_GAINS,
    OP_HEARTBEAT,
    OP_INJECT_FAULT,
    OP_INJECT_STALL,
    OP_LOAD,
    OP_PAUSE,
    OP_REARM,
    OP_RESET_STATS,
    OP_RESUME,
    OP_SHUTDOWN,
    OP_START,
    OP_STOP,
    OUT_ABORTED,
    OUT_COMPLETED,
    OUT_SAFETY,
    OUT_STOPPED,
    PAUSED,
    PLAN,
    RUNNING,
    S_APP_DUR,
    S_APP_FROM,
    S_APP_T,
    S_APP_TO,
    S_DDTHD,
    S_DISCARDED,
    S_DTHD,
    S_ELAPSED,
    S_ENV_MAX,
    S_ENV_MIN,
    S_ESTOP_SEEN,
    S_ESTOPS,
    S_GAINS_N,
    S_HB_NS,
    S_HB_ON,
    S_INJECT,
    S_K,
    S_LAST_CMD_NS,
    S_LAST_OP,
    S_LAST_VENT_NS,
    S_MAX_LAT_NS,
    S_MISSES,
    S_NOW_NS,
    S_OUT_MAX_NS,
    S_OUT_N,
    S_OUT_SUM_NS,
    S_OUTAGE_NS,
    S_OUTCOME,
    S_P1C,
    S_P2C,
    S_PENDING_TOKEN,
    S_PERIOD_NS,
    S_PHASE,
    S_PREV_NOW_NS,
    S_PREV_THETA,
    S_REJECTED,
    S_RESET_REQ,
    S_SESS_K0,
    S_SESS_MAX_LAT,
    S_SESS_MISSES,
    S_SESS_N,
    S_SESS_OUT_MAX_NS,
    S_SESS_OUT_N,
    S_SESS_OUT_SUM_NS,
    S_SESSION,
    S_SPD_BUF,
    S_SPD_I,
    S_SPD_TICKS,
    S_SPEED,
    S_STALL_NS,
    S_STATE,
    S_STATE_ENTER_K,
    S_STOP_LAT_NS,
    S_STOP_SEEN_NS,
    S_STUCK_N,
    S_T0_NS,
    S_THD,
    S_TICKS,
    S_TRAJ_I,
    S_TRAJ_N,
    S_TRIP,
    S_TRIP_K,
    S_TRIP_NS,
    S_TRIP_VAL,
    S_VENT,
    STOPPING,
    TRIP_ANGLE_DEVICE,
    TRIP_ANGLE_PATIENT,
    TRIP_DEADLINE,
    TRIP_DEVICE_VENTED,
    TRIP_ESTOP,
    TRIP_HEARTBEAT,
    TRIP_LINK,
    TRIP_NONE,
    TRIP_NONFINITE_CMD,
    TRIP_NONFINITE_MEAS,
    TRIP_OSCILLATION,
    TRIP_PRESSURE,
    TRIP_SENSOR_IMPLAUSIBLE,
    TRIP_SENSOR_STUCK,
    TRIP_SPEED,
    TRIP_STALE,
    TRIP_TRACKING,
    U_CMAC1,
    U_CMAC2,
    U_GUARD,
    U_P1,
    U_P2,
    U_PID1,
    U_PID2,
)

# CLOCK_MONOTONIC through libc, resolved by symbol (cacheable, no ctypes pointer, callable without the GIL);
# the same clock as Python's time.monotonic_ns().
_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.intp))
_clock_nanosleep = types.ExternalFunction(
    "clock_nanosleep", types.int32(types.int32, types.int32, types.intp, types.intp)
)
CLOCK_MONOTONIC = 1
N_ESTOP_SOURCES = len(ESTOP_SOURCES)
TIMER_ABSTIME = 1

jit = nb.njit(nogil=True, cache=True)


@intrinsic
def _fence(typingctx):  # noqa: ANN001, ANN202
    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return types.void(), codegen


#: A sequentially consistent memory fence, in compiled code: neither the compiler nor the CPU moves loads or
#: stores of arrays shared with another thread across it (a writer publishes its counter after the record).
fence = cast(Callable[[], None], _fence)


@jit
def clock_ns(ts: np.ndarray) -> int:
    """CLOCK_MONOTONIC in ns (``ts`` is an int64 scratch array of 2)."""
    _clock_gettime(CLOCK_MONOTONIC, ts.ctypes.data)  # type: ignore[call-overload]
    return ts[0] * 1_000_000_000 + ts[1]


@jit
def sleep_until_ns(ts: np.ndarray, t_ns: int) -> None:
    """Absolute-deadline sleep on CLOCK_MONOTONIC (no drift; EINTR just returns early)."""
    ts[0] = t_ns // 1_000_000_000
    ts[1] = t_ns % 1_000_000_000
    _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ts.ctypes.data, 0)  # type: ignore[call-overload]


@jit
def _finite6(M: np.ndarray) -> bool:
    for i in range(6):
        if not math.isfinite(M[i]):
            return False
    return True


@jit
def _energised(state: float) -> bool:
    return state == RUNNING or state == PAUSED


@jit
def trip(S: np.ndarray, K: np.ndarray, code: int, value: float) -> int:
    """Latch a fault: the muscles vent in this period's ``end_period`` (STOP-2 / safety trips)."""
    state = S[S_STATE]
    act = ACT_FAULT
    if state == FAULT:
        return ACT_NONE
    if state == RUNNING or state == PAUSED or state == STOPPING:
        if state != STOPPING:
            S[S_OUTCOME] = OUT_SAFETY
            act |= ACT_SESSION_END
    elif state == ARMED:
        S[S_OUTCOME] = OUT_ABORTED
        act |= ACT_SESSION_END
    S[S_TRIP] = code
    S[S_TRIP_VAL] = value
    S[S_TRIP_NS] = S[S_NOW_NS]
    S[S_TRIP_K] = S[S_K]
    _set_state(S, K, FAULT)
    return act


@jit
def _set_state(S: np.ndarray, K: np.ndarray, state: float) -> None:
    S[S_STATE] = state
    S[S_STATE_ENTER_K] = S[S_K]
    K[K_STATE] = int(state)


@jit
def _start_session(
    S: np.ndarray, K: np.ndarray, M: np.ndarray, L: np.ndarray, plan: np.ndarray, HS: np.ndarray
) -> bool:
    theta = M[M_THETA]
    if not math.isfinite(theta) or S[S_TRAJ_N] < 1:
        return False
    if theta < L[L_DEV_MIN] - L[L_ANGLE_MARGIN] or theta > L[L_DEV_MAX] + L[L_ANGLE_MARGIN]:
        return False
    T = S[S_PERIOD_NS] * 1e-9
    target = plan[0, 0]
    delta = target - theta
    S[S_APP_FROM] = theta
    S[S_APP_TO] = target
    S[S_APP_T] = 0.0
    if abs(delta) < 0.05:
        S[S_PHASE] = PLAN
        S[S_APP_DUR] = 0.0
    else:
        # cosine approach at no more than half the plan's speed limit, whole periods
        dur = max(0.3, math.pi * abs(delta) / max(1e-6, 0.5 * L[L_SPEED]))
        S[S_APP_DUR] = math.ceil(dur / T) * T
        S[S_PHASE] = APPROACH
    S[S_ENV_MIN] = min(L[L_THETA_MIN], theta)
    S[S_ENV_MAX] = max(L[L_THETA_MAX], theta)
    S[S_TRAJ_I] = 0
    S[S_THD] = theta
    S[S_DTHD] = 0.0
    S[S_DDTHD] = 0.0
    S[S_HB_NS] = S[S_NOW_NS]
    S[S_SESSION] += 1
    K[K_SESSION] = int(S[S_SESSION])
    S[S_SESS_K0] = S[S_K]
    S[S_SESS_MISSES] = 0
    S[S_SESS_MAX_LAT] = 0
    S[S_SESS_N] = 0
    S[S_SESS_OUT_N] = 0
    S[S_SESS_OUT_MAX_NS] = 0
    S[S_SESS_OUT_SUM_NS] = 0
    S[S_OUTCOME] = 0
    S[S_STUCK_N] = 0
    HS[:] = 0
    _set_state(S, K, RUNNING)
    return True


@jit
def _apply(
    op: int,
    arg: int,
    S: np.ndarray,
    K: np.ndarray,
    M: np.ndarray,
    L: np.ndarray,
    plan: np.ndarray,
    HS: np.ndarray,
    G: np.ndarray,
    GSTAGE: np.ndarray,
) -> int:
    state = S[S_STATE]
    S[S_LAST_OP] = op
    if op == OP_ESTOP:
        S[S_ESTOPS] += 1
        if state == FAULT:
            return ACT_NONE
        return trip(S, K, TRIP_ESTOP, arg)
    if op == OP_STOP:
        if state == RUNNING or state == PAUSED:
            S[S_OUTCOME] = OUT_STOPPED
            _set_state(S, K, STOPPING)
            return ACT_SESSION_END
        if state == ARMED:
            S[S_OUTCOME] = OUT_ABORTED
            S[S_TRAJ_N] = 0
            _set_state(S, K, IDLE)
            return ACT_SESSION_END
        return ACT_NONE
    if op == OP_HEARTBEAT:
        S[S_HB_NS] = S[S_NOW_NS]
        return ACT_NONE
    if op == OP_LOAD:
        if state == IDLE or state == ARMED:
            S[S_PENDING_TOKEN] = arg
            return ACT_LOAD
    elif op == OP_START:
        if state == ARMED and _start_session(S, K, M, L, plan, HS):
            return ACT_NONE
    elif op == OP_PAUSE:
        if state == RUNNING:
            S[S_DTHD] = 0.0
            S[S_DDTHD] = 0.0
            _set_state(S, K, PAUSED)
            return ACT_NONE
    elif op == OP_RESUME:
        if state == PAUSED:
            _set_state(S, K, RUNNING)
            return ACT_NONE
    elif op == OP_REARM:
        if state == FAULT:
            S[S_TRIP] = TRIP_NONE
            S[S_TRIP_VAL] = 0.0
            S[S_TRAJ_N] = 0
            S[S_OUTAGE_NS] = 0
            _set_state(S, K, IDLE)
            return ACT_NONE
    elif op == OP_GAINS:
        # limit/gain changes apply atomically at a period boundary (LIM-5)
        if state != FAULT:
            G[:] = GSTAGE[arg % GSTAGE.shape[0]]
            S[S_GAINS_N] += 1
            return ACT_NONE
    elif op == OP_INJECT_FAULT:
        S[S_INJECT] = 1.0
        return ACT_NONE
    elif op == OP_INJECT_STALL:  # the next period starts this late (fault injection: WDG-1 tests, benches)
        if 0 < arg <= 1_000_000_000:
            S[S_STALL_NS] = arg
            return ACT_NONE
    elif op == OP_RESET_STATS:  # the live timing figures restart (benchmarks); session figures untouched
        S[S_RESET_REQ] = 1.0
        return ACT_NONE
    elif op == OP_SHUTDOWN:
        act = ACT_SHUTDOWN
        if state == RUNNING or state == PAUSED or state == ARMED:
            S[S_OUTCOME] = OUT_ABORTED
            act |= ACT_SESSION_END
            _set_state(S, K, IDLE)
        return act
    S[S_REJECTED] += 1
    return ACT_NONE


@jit
def take_commands(
    S: np.ndarray,
    K: np.ndarray,
    MB: np.ndarray,
    M: np.ndarray,
    L: np.ndarray,
    plan: np.ndarray,
    HS: np.ndarray,
    G: np.ndarray,
    GSTAGE: np.ndarray,
) -> int:
    """Apply the commands queued since the last boundary, in order; a stop discards those before it (STOP-4).

    Stops LOAD early (the driver installs the plan, then the rest are taken at the next boundary).
    """
    act = ACT_NONE
    w = K[K_MB_W]
    r = K[K_MB_R]
    if w - r > MB_N:  # cannot happen: the writer refuses when full; be safe anyway
        S[S_DISCARDED] += w - r - MB_N
        r = w - MB_N
    last_stop = -1
    for i in range(r, w):
        op = MB[i % MB_N, MB_OP]
        if op == OP_STOP or op == OP_ESTOP:
            last_stop = i
    if last_stop >= 0:
        S[S_DISCARDED] += last_stop - r
        r = last_stop
    while r < w:
        row = r % MB_N
        op = MB[row, MB_OP]
        if op == OP_STOP or op == OP_ESTOP:
            S[S_LAST_CMD_NS] = MB[row, MB_T]
            S[S_STOP_SEEN_NS] = S[S_NOW_NS]
            S[S_STOP_LAT_NS] = S[S_NOW_NS] - MB[row, MB_T]
        act |= _apply(op, MB[row, MB_A0], S, K, M, L, plan, HS, G, GSTAGE)
        r += 1
        if act & ACT_LOAD:
            break
    K[K_MB_R] = r
    # the sticky e-stop (never lost): a stop that found the mailbox full (request_estop writes its source
    # and time before bumping the counter)
    if K[K_ESTOP_REQ] != S[S_ESTOP_SEEN]:
        fence()
        S[S_ESTOP_SEEN] = K[K_ESTOP_REQ]
        t = K[K_ESTOP_T]
        S[S_LAST_CMD_NS] = t if 0 < t <= S[S_NOW_NS] else S[S_NOW_NS]
        S[S_STOP_SEEN_NS] = S[S_NOW_NS]
        S[S_STOP_LAT_NS] = S[S_NOW_NS] - S[S_LAST_CMD_NS]
        src = K[K_ESTOP_SRC]
        act |= _apply(OP_ESTOP, src if 0 <= src < N_ESTOP_SOURCES else 0, S, K, M, L, plan, HS, G, GSTAGE)
    return act


@jit
def request_estop(K: np.ndarray, source: int, t_ns: int) -> None:
    """The sticky e-stop request (never full, never lost): its source (an ``ESTOP_SOURCES`` index) and time
    first, then the counter the loop compares at its next boundary. ``LoopHost.request_estop`` calls it
    when the mailbox is full; compiled code calls it directly."""
    K[K_ESTOP_SRC] = source
    K[K_ESTOP_T] = t_ns
    fence()
    K[K_ESTOP_REQ] += 1


@jit
def begin_period(
    now_ns: int,
    M: np.ndarray,
    S: np.ndarray,
    K: np.ndarray,
    MB: np.ndarray,
    L: np.ndarray,
    plan: np.ndarray,
    HS: np.ndarray,
    G: np.ndarray,
    GSTAGE: np.ndarray,
) -> int:
    """Period boundary: commands, then every safety check on the measurement, then the reference."""
    S[S_NOW_NS] = now_ns
    T = S[S_PERIOD_NS] * 1e-9
    act = take_commands(S, K, MB, M, L, plan, HS, G, GSTAGE)
    state = S[S_STATE]
    if state == STOPPING and (S[S_K] - S[S_STATE_ENTER_K]) * T >= L[L_STOP_HOLD_S]:
        _set_state(S, K, IDLE)
        state = IDLE
    theta = M[M_THETA]
    n_el = S[S_ELAPSED] if S[S_ELAPSED] >= 1.0 else 1.0  # the periods this one stands for (WDG-1)
    ticks = S[S_TICKS] + n_el
    S[S_TICKS] = ticks
    # speed estimate over a short window of samples (deg/s), over the periods the window really spans
    i = int(S[S_SPD_I])
    old = S[S_SPD_BUF + (i % NS_HIST)]
    old_ticks = S[S_SPD_TICKS + (i % NS_HIST)]
    S[S_SPD_BUF + (i % NS_HIST)] = theta
    S[S_SPD_TICKS + (i % NS_HIST)] = ticks
    S[S_SPD_I] = i + 1
    if i >= NS_HIST and math.isfinite(old) and math.isfinite(theta):
        S[S_SPEED] = (theta - old) / ((ticks - old_ticks) * T)
    else:
        S[S_SPEED] = 0.0
    # -- sensor validity: every state --------------------------------------------------------------
    if not _finite6(M) or not math.isfinite(M[M_AGE]):
        act |= trip(S, K, TRIP_NONFINITE_MEAS, 0.0)
    elif (
        theta < L[L_DEV_MIN] - 4 * L[L_ANGLE_MARGIN] - 10.0
        or theta > L[L_DEV_MAX] + 4 * L[L_ANGLE_MARGIN] + 10.0
        or M[M_P1] < -0.5
        or M[M_P2] < -0.5
        or M[M_P1] > L[L_P_HW_CAP] + 1.0
        or M[M_P2] > L[L_P_HW_CAP] + 1.0
    ):
        act |= trip(S, K, TRIP_SENSOR_IMPLAUSIBLE, theta)
    state = S[S_STATE]
    if state == ARMED or _energised(state):
        if M[M_AGE] > L[L_STALE_PERIODS] * T:
            act |= trip(S, K, TRIP_STALE, M[M_AGE])
        elif int(M[M_FLAGS]) & MFLAG_LINK_ERROR:
            act |= trip(S, K, TRIP_LINK, M[M_FLAGS])
    state = S[S_STATE]
    if _energised(state):
        speed = S[S_SPEED]
        pcap = min(L[L_PMAX], L[L_P_HW_CAP]) + 0.3
        if int(M[M_FLAGS]) & MFLAG_DEVICE_VENTED:
            act |= trip(S, K, TRIP_DEVICE_VENTED, M[M_FLAGS])
        elif theta < L[L_DEV_MIN] - L[L_ANGLE_MARGIN] or theta > L[L_DEV_MAX] + L[L_ANGLE_MARGIN]:
            act |= trip(S, K, TRIP_ANGLE_DEVICE, theta)
        elif theta < S[S_ENV_MIN] - L[L_ANGLE_MARGIN] or theta > S[S_ENV_MAX] + L[L_ANGLE_MARGIN]:
            act |= trip(S, K, TRIP_ANGLE_PATIENT, theta)
        elif abs(speed) > L[L_SPEED] + L[L_SPEED_MARGIN]:
            act |= trip(S, K, TRIP_SPEED, speed)
        elif M[M_P1] > pcap or M[M_P2] > pcap:
            act |= trip(S, K, TRIP_PRESSURE, max(M[M_P1], M[M_P2]))
        elif S[S_HB_ON] > 0 and (now_ns - S[S_HB_NS]) * 1e-9 > L[L_HB_TIMEOUT]:
            act |= trip(S, K, TRIP_HEARTBEAT, (now_ns - S[S_HB_NS]) * 1e-9)
        elif S[S_OUTAGE_NS] > L[L_OUTAGE_NS]:  # WDG-1: the last command held longer than the budget
            act |= trip(S, K, TRIP_DEADLINE, S[S_OUTAGE_NS] * 1e-6)
        else:
            if abs(S[S_DTHD]) > 5.0 and theta == S[S_PREV_THETA]:
                S[S_STUCK_N] += 1
            else:
                S[S_STUCK_N] = 0
            if S[S_STUCK_N] * T > L[L_STUCK_S]:
                act |= trip(S, K, TRIP_SENSOR_STUCK, theta)
    S[S_PREV_THETA] = theta
    # -- reference -----------------------------------------------------------------------------------
    # after an outage the reference is where the path is now: it skips the periods that did not run
    skipped = int(n_el) - 1
    state = S[S_STATE]
    if state == RUNNING:
        if S[S_PHASE] == APPROACH:
            dur = S[S_APP_DUR]
            tau = S[S_APP_T]
            if skipped > 0:
                tau = min(tau + skipped * T, dur)
            d = S[S_APP_TO] - S[S_APP_FROM]
            w = math.pi / dur
            S[S_THD] = S[S_APP_FROM] + d * 0.5 * (1.0 - math.cos(w * tau))
            S[S_DTHD] = d * 0.5 * w * math.sin(w * tau)
            S[S_DDTHD] = d * 0.5 * w * w * math.cos(w * tau)
            S[S_APP_T] = tau + T
            if S[S_APP_T] >= dur - 0.5 * T:
                S[S_PHASE] = PLAN
        else:
            j = int(S[S_TRAJ_I]) + skipped
            if j >= int(S[S_TRAJ_N]):
                S[S_OUTCOME] = OUT_COMPLETED
                _set_state(S, K, STOPPING)
                act |= ACT_SESSION_END
            else:
                S[S_THD] = plan[j, 0]
                S[S_DTHD] = plan[j, 1]
                S[S_DDTHD] = plan[j, 2]
                S[S_TRAJ_I] = j + 1
        if S[S_STATE] == RUNNING and abs(S[S_THD] - theta) > L[L_TRACK]:
            act |= trip(S, K, TRIP_TRACKING, S[S_THD] - theta)
    elif state == PAUSED:
        S[S_DTHD] = 0.0
        S[S_DDTHD] = 0.0
        if abs(S[S_THD] - theta) > L[L_TRACK]:
            act |= trip(S, K, TRIP_TRACKING, S[S_THD] - theta)
    return act


@jit
def energised(S: np.ndarray) -> bool:
    """True when this period's controller output may reach the valves."""
    return _energised(S[S_STATE])


@jit
def end_period(
    U: np.ndarray,
    M: np.ndarray,
    S: np.ndarray,
    K: np.ndarray,
    L: np.ndarray,
    RING: np.ndarray,
    lateness_ns: int,
    compute_ns: int,
    H: np.ndarray,
    HS: np.ndarray,
) -> int:
    """Decide this period's valve output (clamped, or vented), record timing and write one telemetry row."""
    act = ACT_NONE
    p1 = 0.0
    p2 = 0.0
    vent = True
    if _energised(S[S_STATE]):
        a = U[U_P1]
        b = U[U_P2]
        if not (math.isfinite(a) and math.isfinite(b)):
            act |= trip(S, K, TRIP_NONFINITE_CMD, 0.0)
        elif U[U_GUARD] >= 2.0:  # CTL-1: the oscillation outlived the guard's softening
            act |= trip(S, K, TRIP_OSCILLATION, U[U_GUARD])
        else:
            cap = min(L[L_PMAX], L[L_P_HW_CAP])
            # energise gently: the cap ramps from 0 over the first L_RAMP_S of a run (no kick from vented)
            ramp = (S[S_K] - S[S_SESS_K0]) * S[S_PERIOD_NS] * 1e-9 / L[L_RAMP_S] if L[L_RAMP_S] > 0 else 1.0
            if ramp < 1.0:
                cap = cap * max(ramp, 0.0)
            p1 = min(max(a, 0.0), cap)  # LIM-1: clamp to [0, P_max(patient)], never above the hardware cap
            p2 = min(max(b, 0.0), cap)
            vent = False
    if vent:
        p1 = 0.0
        p2 = 0.0
        if S[S_VENT] == 0.0:
            S[S_LAST_VENT_NS] = S[S_NOW_NS]
    S[S_VENT] = 1.0 if vent else 0.0
    S[S_P1C] = p1
    S[S_P2C] = p2
    # -- timing ------------------------------------------------------------------------------------
    if S[S_RESET_REQ] != 0.0:
        S[S_RESET_REQ] = 0.0
        H[:] = 0
        S[S_MAX_LAT_NS] = 0.0
        S[S_MISSES] = 0.0
        S[S_OUT_N] = 0.0
        S[S_OUT_MAX_NS] = 0.0
        S[S_OUT_SUM_NS] = 0.0
    lat_us = lateness_ns // 1000
    b_ = min(max(lat_us, 0), HIST_BINS - 1)
    H[b_] += 1
    if lateness_ns > S[S_MAX_LAT_NS]:
        S[S_MAX_LAT_NS] = lateness_ns
    state = S[S_STATE]
    in_session = _energised(state)
    if in_session:
        HS[b_] += 1
        S[S_SESS_N] += 1
        if lateness_ns > S[S_SESS_MAX_LAT]:
            S[S_SESS_MAX_LAT] = lateness_ns
    # -- telemetry row -------------------------------------------------------------------------------
    n = RING.shape[0]
    w = K[K_RING_W]
    row = RING[w % n]
    T = S[S_PERIOD_NS] * 1e-9
    row[C_T] = (S[S_NOW_NS] - S[S_T0_NS]) * 1e-9
    row[C_SESSION] = (
        S[S_SESSION] if (in_session or state == STOPPING or S[S_STATE_ENTER_K] == S[S_K]) else 0.0
    )
    row[C_STATE] = state
    row[C_THD] = S[S_THD] if in_session else M[M_THETA]
    row[C_THETA] = M[M_THETA]
    row[C_X1] = M[M_X1]
    row[C_X2] = M[M_X2]
    row[C_P1C] = p1
    row[C_P2C] = p2
    row[C_P1] = M[M_P1]
    row[C_P2] = M[M_P2]
    if in_session:
        row[C_CMAC1] = U[U_CMAC1]
        row[C_CMAC2] = U[U_CMAC2]
        row[C_PID1] = U[U_PID1]
        row[C_PID2] = U[U_PID2]
    else:
        row[C_CMAC1] = 0.0
        row[C_CMAC2] = 0.0
        row[C_PID1] = 0.0
        row[C_PID2] = 0.0
    flags = 0
    if vent:
        flags |= F_VENTED
    else:
        flags |= F_ENERGISED
    if state == FAULT:
        flags |= F_TRIPPED
    if in_session and S[S_PHASE] == APPROACH:
        flags |= F_APPROACH
    if state == PAUSED:
        flags |= F_PAUSED
    if M[M_AGE] > T:
        flags |= F_STALE
    if lateness_ns >= S[S_PERIOD_NS]:
        flags |= F_MISSED
    row[C_FLAGS] = flags
    row[C_LAT] = lateness_ns * 1e-3
    row[C_COMP] = compute_ns * 1e-3
    row[C_PLAN_T] = (S[S_TRAJ_I] - 1) * T if (in_session and S[S_PHASE] == PLAN) else -1.0
    row[C_SPEED] = S[S_SPEED]
    row[C_DTHD] = S[S_DTHD] if in_session else 0.0
    K[K_RING_W] = w + 1
    K[K_PERIODS] += 1
    S[S_K] += 1
    if act & ACT_SESSION_END:
        K[K_OUTCOME_SEQ] += 1
    return act


@jit
def record_lateness(S: np.ndarray, now_ns: int, lateness_ns: int) -> int:
    """Deadline accounting before ``begin_period``: returns how many whole periods were skipped.

    A period that starts one or more whole periods after its deadline ends a loop *outage*: the last
    command held from the previous period's start until now (``S_OUTAGE_NS``, checked against the outage
    budget in ``begin_period``, WDG-1). The outage is counted (count, longest, total: live and for the
    session), and this period stands for ``1 + skipped`` periods (``S_ELAPSED``): the controller is stepped
    with that elapsed time and the reference skips ahead to where the path is now. Without an outage the
    period is exactly one nominal period."""
    T = S[S_PERIOD_NS]
    missed = int(lateness_ns // T) if lateness_ns >= T else 0
    prev = S[S_PREV_NOW_NS]
    S[S_PREV_NOW_NS] = now_ns
    S[S_ELAPSED] = missed + 1
    if missed > 0:
        S[S_MISSES] += missed
        # the time the last command held: since the previous period began (after a hand-over, which
        # restarts the schedule, from the deadline one period after it)
        gap = now_ns - prev if prev > 0 else lateness_ns + T
        S[S_OUTAGE_NS] = gap
        S[S_OUT_N] += 1
        S[S_OUT_SUM_NS] += gap
        if gap > S[S_OUT_MAX_NS]:
            S[S_OUT_MAX_NS] = gap
        if _energised(S[S_STATE]):
            S[S_SESS_MISSES] += missed
            S[S_SESS_OUT_N] += 1
            S[S_SESS_OUT_SUM_NS] += gap
            if gap > S[S_SESS_OUT_MAX_NS]:
                S[S_SESS_OUT_MAX_NS] = gap
    else:
        S[S_OUTAGE_NS] = 0
    return missed


@jit
def take_stall(S: np.ndarray) -> int:
    """An injected stall for this period [ns] (0: none), consumed (``OP_INJECT_STALL``)."""
    stall = int(S[S_STALL_NS])
    S[S_STALL_NS] = 0
    return stall


@jit
def hist_percentile_us(H: np.ndarray, q: float) -> float:
    """Percentile (0-100) of a 1 us-bin lateness histogram, in us (the bin's lower edge: 1 us resolution)."""
    n = H.sum()
    if n == 0:
        return 0.0
    target = q / 100.0 * n
    c = 0
    for i in range(H.shape[0]):
        c += H[i]
        if c >= target:
            return float(i)
    return float(H.shape[0])
