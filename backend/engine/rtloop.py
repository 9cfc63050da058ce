"""The compiled real-time loop for the simulated arm: whole periods in one ``nogil`` numba call.

Per period, without the GIL: absolute-deadline wait (``clock_nanosleep`` to the deadline minus a spin
margin, then a spin on CLOCK_MONOTONIC), the plant's sensors, :func:`core.begin_period` (commands,
safety, reference), ``control_core``'s ``controller_step_kernel``, :func:`core.end_period` (clamp or
vent, telemetry row, timing), then ``plant_step_kernel`` with the output. The call returns to Python only
when an action bit is set (always with the muscles vented) or after ``n_max`` periods.

With ``virtual`` set, the clock is the deadline itself (no sleeping): ``run_plan_offline`` and the tests
use the very same code faster than real time.
"""

from __future__ import annotations

import math

from backend.engine.core import (
    begin_period,
    clock_ns,
    end_period,
    energised,
    jit,
    record_lateness,
    sleep_until_ns,
    take_stall,
)
from backend.engine.layout import (
    M_AGE,
    M_FLAGS,
    M_P1,
    M_P2,
    M_T,
    M_THETA,
    M_X1,
    M_X2,
    S_DDTHD,
    S_DTHD,
    S_ELAPSED,
    S_GAINS_N,
    S_INJECT,
    S_P1C,
    S_P2C,
    S_PERIOD_NS,
    S_PREV_NOW_NS,
    S_THD,
    S_VENT,
    U_CMAC1,
    U_CMAC2,
    U_GUARD,
    U_P1,
    U_P2,
    U_PID1,
    U_PID2,
)
from control_core._jit import borrow
from control_core.controllers.joint import (
    CP_PID1,
    CP_PID2,
    O_GUARD,
    O_P1,
    O_P2,
    O_UC1,
    O_UC2,
    O_UP1,
    O_UP2,
    controller_step_kernel,
)
from control_core.controllers.pid import G_KD, G_KI, G_KP
from control_core.plant import S_T, measure_kernel, plant_step_kernel, record_history_k

# int64 loop registers (IR): deadline, plant history head/count, gains seen, voluntary flag, spin margin
IR_NEXT, IR_HEAD, IR_COUNT, IR_GAINS, IR_VOLUNTARY, IR_SPIN, IR_LAST_SAMPLE, IR_REANCHOR = range(8)
NIR = 8


@jit
def run_sim(
    n_max,
    virtual,
    S,
    K,
    MB,
    L,
    plan,
    HS,
    G,
    GSTAGE,
    M,
    U,
    RING,
    H,
    ts,
    IR,
    ps,
    hist,
    pp,
    sample_rate_hz,
    cs,
    w1,
    w2,
    cp,
    cmeas,
    cref,
    cols,
    cout,
    m6,
):
    """Run up to ``n_max`` periods; returns ``(action_bits, periods_run)``."""
    # every array is the caller's, alive for the whole call: borrowed, the periods make no atomic
    # reference-count operations (control_core._jit.borrow)
    # fmt: off
    S, K, MB, L, plan, HS = borrow(S), borrow(K), borrow(MB), borrow(L), borrow(plan), borrow(HS)
    G, GSTAGE, M, U, RING, H = borrow(G), borrow(GSTAGE), borrow(M), borrow(U), borrow(RING), borrow(H)
    ts, IR, ps, hist, pp, cs = borrow(ts), borrow(IR), borrow(ps), borrow(hist), borrow(pp), borrow(cs)
    w1, w2, cp, cmeas, cref = borrow(w1), borrow(w2), borrow(cp), borrow(cmeas), borrow(cref)
    cols, cout, m6 = borrow(cols), borrow(cout), borrow(m6)
    # fmt: on
    T = int(S[S_PERIOD_NS])
    dt = T * 1e-9
    if IR[IR_REANCHOR] != 0:  # after a hand-over: a fresh schedule from now (virtual time has no gap)
        if not virtual:
            IR[IR_NEXT] = clock_ns(ts) + T
        IR[IR_REANCHOR] = 0
        S[S_PREV_NOW_NS] = 0
    target = math.nan
    for i in range(n_max):
        deadline = IR[IR_NEXT]
        wake = deadline + take_stall(S)
        if virtual:
            now = wake
        else:
            spin = IR[IR_SPIN]
            now = clock_ns(ts)
            if wake - now > spin:
                sleep_until_ns(ts, wake - spin)
            now = clock_ns(ts)
            while now < wake:
                now = clock_ns(ts)
        lat = now - deadline
        missed = record_lateness(S, now, lat)
        IR[IR_NEXT] = deadline + (missed + 1) * T
        # -- an outage: the simulated arm lived through the skipped periods with the last output held -----
        if missed > 0:
            if S[S_VENT] != 0.0:
                p1 = 0.0
                p2 = 0.0
            else:
                p1 = S[S_P1C]
                p2 = S[S_P2C]
            for _ in range(missed):
                plant_step_kernel(ps, p1, p2, dt, 0.0, target, pp)
                IR[IR_HEAD] = record_history_k(ps, hist, IR[IR_HEAD], pp)
                if IR[IR_COUNT] < hist.shape[0]:
                    IR[IR_COUNT] += 1
        # -- sensors ------------------------------------------------------------------------------
        measure_kernel(ps, hist, IR[IR_HEAD], IR[IR_COUNT], pp, m6)
        M[M_T] = ps[S_T]
        M[M_THETA] = math.degrees(m6[0])
        M[M_X1] = m6[1]
        M[M_X2] = m6[2]
        M[M_P1] = m6[3]
        M[M_P2] = m6[4]
        M[M_FLAGS] = 0.0
        M[M_AGE] = max(0.0, ps[S_T] - m6[5] / sample_rate_hz)
        act = begin_period(now, M, S, K, MB, L, plan, HS, G, GSTAGE)
        if S[S_GAINS_N] != IR[IR_GAINS]:
            IR[IR_GAINS] = int(S[S_GAINS_N])
            for off in (CP_PID1, CP_PID2):
                cp[off + G_KP] = G[0]
                cp[off + G_KI] = G[1]
                cp[off + G_KD] = G[2]
        target = math.nan
        if energised(S):
            if S[S_INJECT] != 0.0:
                S[S_INJECT] = 0.0
                raise RuntimeError("injected fault in the control step")
            cmeas[0] = m6[0]
            cmeas[1] = m6[1]
            cmeas[2] = m6[2]
            cref[0] = math.radians(S[S_THD])
            cref[1] = math.radians(S[S_DTHD])
            cref[2] = math.radians(S[S_DDTHD])
            # the elapsed time: one period, or after an outage the periods it stood for (WDG-1)
            dt_k = dt if S[S_ELAPSED] <= 1.0 else dt * S[S_ELAPSED]
            controller_step_kernel(cs, w1, w2, cp, cmeas, cref, dt_k, cols, cout)
            U[U_P1] = cout[O_P1]
            U[U_P2] = cout[O_P2]
            U[U_CMAC1] = cout[O_UC1]
            U[U_CMAC2] = cout[O_UC2]
            U[U_PID1] = cout[O_UP1]
            U[U_PID2] = cout[O_UP2]
            U[U_GUARD] = cout[O_GUARD]
            if IR[IR_VOLUNTARY] != 0:
                target = cref[0]
        comp = 0 if virtual else clock_ns(ts) - now
        act |= end_period(U, M, S, K, L, RING, lat, comp, H, HS)
        # -- the valves (vented: both commanded to 0 bar, exhausting) ---------------------------------
        if S[S_VENT] != 0.0:
            p1 = 0.0
            p2 = 0.0
        else:
            p1 = S[S_P1C]
            p2 = S[S_P2C]
        plant_step_kernel(ps, p1, p2, dt, 0.0, target, pp)
        IR[IR_HEAD] = record_history_k(ps, hist, IR[IR_HEAD], pp)
        if IR[IR_COUNT] < hist.shape[0]:
            IR[IR_COUNT] += 1
        if act != 0:
            return act, i + 1
    return 0, n_max
