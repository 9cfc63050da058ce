"""Shared integer layout of the loop's preallocated arrays (compile-time constants for the numba kernels).

The loop state lives in a few flat arrays so that a whole period can run in compiled code without the GIL:

- ``S`` (float64): the loop's scalar state (indices ``S_*``), owned by the loop thread.
- ``K`` (int64): counters shared with other threads (indices ``K_*``); a writer publishes a counter only
  after the data it covers is written.
- ``MB`` (int64, ``MB_N`` x ``MB_W``): the command mailbox (opcode, four arguments, submit time [ns]).
- ``RING`` (float64, capacity x ``NCH``): full-rate telemetry rows (channels ``C_*``).
- ``M`` (float64, ``NM``): one arm measurement (``M_*``); ``U`` (float64, ``NU``): one controller output.
"""

from __future__ import annotations

# -- engine states ---------------------------------------------------------------------------------
IDLE, ARMED, RUNNING, PAUSED, STOPPING, FAULT = 0, 1, 2, 3, 4, 5
STATE_NAMES = ("idle", "armed", "running", "paused", "stopping", "fault")

# -- session outcome status codes ------------------------------------------------------------------
OUT_NONE, OUT_COMPLETED, OUT_STOPPED, OUT_SAFETY, OUT_ABORTED = 0, 1, 2, 3, 4
OUTCOME_NAMES = ("", "completed", "stopped", "stopped_by_safety", "aborted")

# -- mailbox opcodes --------------------------------------------------------------------------------
OP_LOAD, OP_START, OP_PAUSE, OP_RESUME, OP_STOP, OP_ESTOP, OP_REARM, OP_HEARTBEAT, OP_GAINS = (
    1,
    2,
    3,
    4,
    5,
    6,
    7,
    8,
    9,
)
OP_INJECT_FAULT, OP_SHUTDOWN, OP_RESET_STATS, OP_INJECT_STALL = 10, 11, 12, 13
OP_NAMES = {
    1: "load_plan",
    2: "start",
    3: "pause",
    4: "resume",
    5: "stop",
    6: "estop",
    7: "rearm",
    8: "heartbeat",
    9: "gains",
    10: "inject_fault",
    11: "shutdown",
    12: "reset_stats",
    13: "inject_stall",
}
MB_N = 1024
MB_W = 6  # opcode, a0, a1, a2, a3, t_submit_ns
MB_OP, MB_A0, MB_A1, MB_A2, MB_A3, MB_T = 0, 1, 2, 3, 4, 5

# -- kernel return actions ----------------------------------------------------------------------------
# a bit mask: the compiled loop returns to Python (the arm vented or idle) when any bit is set
ACT_NONE, ACT_LOAD, ACT_SESSION_END, ACT_FAULT, ACT_SHUTDOWN = 0, 1, 2, 4, 8

# -- trip (cause) codes ---------------------------------------------------------------------------
TRIP_NONE = 0
TRIP_ESTOP = 1  # STOP-1/2
TRIP_ANGLE_PATIENT = 2  # LIM-2
TRIP_ANGLE_DEVICE = 3  # LIM-2 / device range
TRIP_SPEED = 4  # LIM-3
TRIP_PRESSURE = 5  # measured pressure outside [0, cap]
TRIP_TRACKING = 6  # tracking error bound
TRIP_STALE = 7  # WDG-3 sensor freshness
TRIP_DEADLINE = 8  # WDG-1 a loop outage longer than the outage budget
TRIP_HEARTBEAT = 9  # WDG-4 supervising client heartbeat
TRIP_NONFINITE_MEAS = 10  # non-finite measurement
TRIP_NONFINITE_CMD = 11  # LIM-1 non-finite controller output
TRIP_SENSOR_IMPLAUSIBLE = 12  # LIM-6 out of physical range
TRIP_SENSOR_STUCK = 13  # LIM-6 stuck while commanded to move
TRIP_EXCEPTION = 14  # WDG-5 exception in a control step
TRIP_LINK = 15  # FLT-2 device link error (bad frames)
TRIP_DEVICE_VENTED = 16  # the device reports it vented by itself (watchdog / hardware e-stop)
TRIP_OSCILLATION = 17  # CTL-1 the controller kept oscillating after the guard softened it
TRIP_NAMES = {
    0: "none",
    1: "estop",
    2: "angle_outside_patient_range",
    3: "angle_outside_device_range",
    4: "speed_above_limit",
    5: "pressure_out_of_range",
    6: "tracking_error",
    7: "sensor_stale",
    8: "loop_outage",
    9: "heartbeat_lost",
    10: "nonfinite_measurement",
    11: "nonfinite_command",
    12: "sensor_implausible",
    13: "sensor_stuck",
    14: "control_exception",
    15: "device_link_error",
    16: "device_vented",
    17: "controller_oscillation",
}
TRIP_SAFETY_IDS = {
    1: "STOP-1",
    2: "LIM-2",
    3: "LIM-2",
    4: "LIM-3",
    5: "LIM-1",
    6: "LIM-6",
    7: "WDG-3",
    8: "WDG-1",
    9: "WDG-4",
    10: "LIM-1",
    11: "LIM-1",
    12: "LIM-6",
    13: "LIM-6",
    14: "WDG-5",
    15: "FLT-2",
    16: "WDG-2",
    17: "CTL-1",
}

# -- stop reasons / e-stop sources (mailbox argument) -----------------------------------------------
STOP_REASONS = ("clinician", "api", "shutdown", "plan_replaced", "other")
ESTOP_SOURCES = ("api", "dashboard", "hardware", "viewer", "test", "other")

# -- measurement vector M -------------------------------------------------------------------------
M_T, M_THETA, M_X1, M_X2, M_P1, M_P2, M_FLAGS, M_AGE = 0, 1, 2, 3, 4, 5, 6, 7
NM = 8
MFLAG_DEVICE_VENTED = 1  # the device vented by itself (watchdog or hardware e-stop)
MFLAG_LINK_ERROR = 2  # the link reports a fault (too many bad frames)

# -- controller output vector U -------------------------------------------------------------------
U_P1, U_P2, U_CMAC1, U_CMAC2, U_PID1, U_PID2 = 0, 1, 2, 3, 4, 5
U_GUARD = 6  # the controller's instability guard: 0 quiet, 1 softened, 2 trip (CTL-1)
NU = 7

# -- limits vector L (per run, installed with the plan) ----------------------------------------------
L_THETA_MIN, L_THETA_MAX, L_SPEED, L_PMAX, L_TRACK, L_DEV_MIN, L_DEV_MAX = 0, 1, 2, 3, 4, 5, 6
L_ANGLE_MARGIN, L_SPEED_MARGIN, L_HB_TIMEOUT, L_STALE_PERIODS, L_OUTAGE_NS, L_P_HW_CAP = 7, 8, 9, 10, 11, 12
L_STUCK_S, L_STOP_HOLD_S, L_RAMP_S = 13, 14, 15
NL = 16

# -- loop state S ------------------------------------------------------------------------------
(
    S_STATE,
    S_PERIOD_NS,
    S_K,
    S_T0_NS,
    S_NOW_NS,
    S_TRAJ_I,
    S_TRAJ_N,
    S_PHASE,
    S_APP_T,
    S_APP_DUR,
    S_APP_FROM,
    S_APP_TO,
    S_THD,
    S_DTHD,
    S_DDTHD,
    S_HB_NS,
    S_SESSION,
    S_OUTCOME,
    S_TRIP,
    S_TRIP_VAL,
    S_TRIP_K,
    S_OUTAGE_NS,
    S_SPEED,
    S_STUCK_N,
    S_PREV_THETA,
    S_VENT,
    S_P1C,
    S_P2C,
    S_ESTOP_SEEN,
    S_LAST_CMD_K,
    S_LAST_CMD_NS,
    S_LAST_VENT_NS,
    S_STOP_LAT_NS,
    S_ENV_MIN,
    S_ENV_MAX,
    S_SESS_K0,
    S_REJECTED,
    S_DISCARDED,
    S_ESTOPS,
    S_PENDING_TOKEN,
    S_GAINS_TOKEN,
    S_STATE_ENTER_K,
    S_TRIP_NS,
    S_MAX_LAT_NS,
    S_MISSES,
    S_SESS_MISSES,
    S_SESS_MAX_LAT,
    S_SESS_N,
    S_LAST_OP,
    S_SPD_I,
    S_HB_ON,
    S_INJECT,
    S_GAINS_N,
    S_STOP_SEEN_NS,
    S_RESET_REQ,
    S_PREV_NOW_NS,
    S_ELAPSED,
    S_TICKS,
    S_OUT_N,
    S_OUT_MAX_NS,
    S_OUT_SUM_NS,
    S_SESS_OUT_N,
    S_SESS_OUT_MAX_NS,
    S_SESS_OUT_SUM_NS,
    S_STALL_NS,
) = range(65)
# S_OUTAGE_NS: this period's outage (the time since the previous period began, when at least one whole
# period was skipped; else 0); S_ELAPSED: the periods this one stands for (1 + skipped); S_TICKS: their sum
# since start-up; S_OUT_* / S_SESS_OUT_*: count, longest and total outage, live and of the session;
# S_STALL_NS: a stall injected before the next period (fault injection: tests and benchmarks).
NS_HIST = 8  # speed estimate window (samples)
S_SPD_BUF = 65
S_SPD_TICKS = S_SPD_BUF + NS_HIST  # the S_TICKS of each sample in the window
NS = S_SPD_TICKS + NS_HIST

APPROACH, PLAN = 0.0, 1.0

# -- counters K (shared) --------------------------------------------------------------------------
(
    K_MB_W,
    K_MB_R,
    K_RING_W,
    K_SHUTDOWN,
    K_ESTOP_REQ,  # the sticky e-stop: bumped without the mailbox when it is full (core.request_estop)
    K_PERIODS,
    K_STATE,
    K_SESSION,
    K_OUTCOME_SEQ,
    K_ESTOP_SRC,  # the sticky e-stop's source (an ESTOP_SOURCES index), written before K_ESTOP_REQ
    K_ESTOP_T,  # when it was requested (CLOCK_MONOTONIC ns), written before K_ESTOP_REQ
) = range(11)
NK = 16

# -- timing histogram -------------------------------------------------------------------------------
HIST_BINS = 5001  # 1 us bins up to 5 ms, last bin = overflow

# -- telemetry channels ------------------------------------------------------------------------
# The one list of the loop's telemetry channels (a row of RING, a column of the stored telemetry and of the
# telemetry CSV). The live stream (WS /api/live) carries LIVE_CHANNELS, derived below; the dashboard's
# plots (web/js/live.js) take a subset of those, checked by tests/web/test_schema_drift.py.
CHANNELS = (
    "t_s",
    "session",
    "state",
    "theta_d_deg",
    "theta_deg",
    "x1_m",
    "x2_m",
    "p1_cmd_bar",
    "p2_cmd_bar",
    "p1_bar",
    "p2_bar",
    "u_cmac1_bar",
    "u_cmac2_bar",
    "u_pid1_bar",
    "u_pid2_bar",
    "flags",
    "lateness_us",
    "compute_us",
    "plan_t_s",
    "speed_deg_s",
    "dtheta_d_deg_s",
)
(
    C_T,
    C_SESSION,
    C_STATE,
    C_THD,
    C_THETA,
    C_X1,
    C_X2,
    C_P1C,
    C_P2C,
    C_P1,
    C_P2,
    C_CMAC1,
    C_CMAC2,
    C_PID1,
    C_PID2,
    C_FLAGS,
    C_LAT,
    C_COMP,
    C_PLAN_T,
    C_SPEED,
    C_DTHD,
) = range(len(CHANNELS))
NCH = len(CHANNELS)
#: Channels kept out of the live stream (the run's token, and what only the stored record needs).
NOT_LIVE = ("session", "compute_us", "speed_deg_s", "dtheta_d_deg_s")
#: Channels of a live sample, in ``CHANNELS`` order.
LIVE_CHANNELS = tuple(c for c in CHANNELS if c not in NOT_LIVE)

# flags channel bits: bit i (value 1 << i) is FLAG_NAMES[i]
F_VENTED, F_ENERGISED, F_TRIPPED, F_APPROACH, F_PAUSED, F_STALE, F_MISSED = 1, 2, 4, 8, 16, 32, 64
FLAG_NAMES = ("vented", "energised", "tripped", "approach", "paused", "stale", "missed")
