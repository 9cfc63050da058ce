"""The loop host: owns the loop's arrays, the arm and the controller; runs periods with one of two drivers.

- The **compiled driver** (simulated arm with the ``control_core`` kernels): ``rtloop.run_sim`` runs period
  after period in one ``nogil`` numba call (clock, sleep, plant, safety, controller, telemetry), so the
  loop never waits for the GIL while a session runs.
- The **Python driver** (any :class:`backend.arms.Arm`: network device, scripted arm, Python simulation):
  Python reads the arm, calls the same compiled period functions (``core.begin_period`` /
  ``core.end_period``), runs the controller and writes the output.

Both hand control back to Python (``_handle``) only when the period functions raise an action bit (load a
plan, a run ended, a fault, shutdown); every such hand-over happens with the muscles vented.

Only the thread that calls :meth:`LoopHost.run_periods` touches the arm, the controller and ``S``;
:meth:`submit` may be called from any thread.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
import traceback
from collections import deque
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import numpy as np

from backend.engine import core
from backend.engine.clock import RealClock, VirtualClock
from backend.engine.commands import (
    EStop,
    Heartbeat,
    InjectFault,
    InjectStall,
    LoadPlan,
    Pause,
    Rearm,
    ResetStats,
    Resume,
    SetGains,
    Start,
    Stop,
)
from backend.engine.layout import (
    ACT_FAULT,
    ACT_LOAD,
    ACT_SESSION_END,
    ACT_SHUTDOWN,
    ARMED,
    CHANNELS,
    ESTOP_SOURCES,
    F_VENTED,
    HIST_BINS,
    IDLE,
    K_MB_R,
    K_MB_W,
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
    M_T,
    M_THETA,
    M_X1,
    M_X2,
    MB_A0,
    MB_N,
    MB_OP,
    MB_T,
    MB_W,
    NCH,
    NK,
    NL,
    NM,
    NS,
    NU,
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
    OUTCOME_NAMES,
    S_DDTHD,
    S_DTHD,
    S_ELAPSED,
    S_GAINS_N,
    S_HB_ON,
    S_INJECT,
    S_MAX_LAT_NS,
    S_MISSES,
    S_OUT_MAX_NS,
    S_OUT_N,
    S_OUT_SUM_NS,
    S_OUTCOME,
    S_P1C,
    S_P2C,
    S_PENDING_TOKEN,
    S_PERIOD_NS,
    S_PREV_NOW_NS,
    S_SESS_MAX_LAT,
    S_SESS_MISSES,
    S_SESS_N,
    S_SESS_OUT_MAX_NS,
    S_SESS_OUT_N,
    S_SESS_OUT_SUM_NS,
    S_SESSION,
    S_STATE,
    S_T0_NS,
    S_THD,
    S_TRAJ_N,
    S_TRIP,
    S_TRIP_K,
    S_TRIP_NS,
    S_TRIP_VAL,
    S_VENT,
    STATE_NAMES,
    STOP_REASONS,
    TRIP_DEADLINE,
    TRIP_EXCEPTION,
    TRIP_LINK,
    TRIP_NAMES,
    TRIP_OSCILLATION,
    TRIP_SAFETY_IDS,
)
from backend.engine.outage import (
    OUTAGE_CAP_DEFAULT_MS,
    OUTAGE_CAP_MAX_MS,
    OUTAGE_CAP_MIN_MS,
    OutageBudget,
    budget_for,
    plain_words,
)
from backend.engine.plans import PreparedPlan, sample_plan, validate_plan
from backend.engine.types import P_HW_CAP_BAR, Alarm, FaultRecord, PatientLimits, SessionOutcome

#: Default device joint range [deg] when the arm does not report one.
DEFAULT_DEVICE_RANGE_DEG = (-20.0, 120.0)
POSTMORTEM_S = 5.0
#: Upper bound on PID gains accepted from the API (contraction error, bar/m and friends).
GAIN_CAP = 1e6


class WeightsDoNotFit(ValueError):
    """A plan's CMAC weights cannot seed the controller (another grid: weights learned before a
    controller change, or not weights at all)."""


class EngineBusy(RuntimeError):
    """The command mailbox is full (the loop is not taking commands)."""


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


class LoopHost:
    def __init__(
        self,
        arm: Any,
        *,
        rate_hz: int = 1000,
        clock: RealClock | VirtualClock | None = None,
        controller_factory: Callable[[Any], Any] | None = None,
        heartbeat_timeout_s: float = 2.0,
        heartbeat_required: bool = True,
        outage_cap_ms: float = OUTAGE_CAP_DEFAULT_MS,
        sensor_freshness_periods: int = 3,
        ring_seconds: float = 16.0,
        on_outcome: Callable[[SessionOutcome], None] | None = None,
        on_alarm: Callable[[Alarm], None] | None = None,
        compiled: bool | None = None,
        energise_ramp_s: float = 0.0,
    ):
        self.energise_ramp_s = energise_ramp_s
        if not 100 <= rate_hz <= 2000:
            raise ValueError(f"rate_hz={rate_hz!r} is outside the allowed range [100, 2000]")
        if isinstance(outage_cap_ms, bool) or not (OUTAGE_CAP_MIN_MS <= outage_cap_ms <= OUTAGE_CAP_MAX_MS):
            raise ValueError(
                f"outage_cap_ms={outage_cap_ms!r} is outside the allowed range "
                f"[{OUTAGE_CAP_MIN_MS:g}, {OUTAGE_CAP_MAX_MS:g}] ms"
            )
        self.outage_cap_s = float(outage_cap_ms) * 1e-3
        #: the plant model the outage budget is derived from (the simulated arm's own; else the default)
        self.plant_params = getattr(arm, "params", None)
        self.outage_budget: OutageBudget | None = None
        self.arm = arm
        self.rate_hz = int(rate_hz)
        self.period_ns = 1_000_000_000 // self.rate_hz
        self.dt_s = self.period_ns * 1e-9
        self.clock = clock or RealClock()
        self.controller_factory = controller_factory
        self.controller: Any = None
        self.on_outcome = on_outcome
        self.on_alarm = on_alarm
        self.device_range = tuple(getattr(arm, "device_range_deg", DEFAULT_DEVICE_RANGE_DEG))
        # -- the loop's arrays (preallocated and touched now, so no page faults on the hot path) ------
        self.S = np.zeros(NS)
        self.K = np.zeros(NK, dtype=np.int64)
        self.MB = np.zeros((MB_N, MB_W), dtype=np.int64)
        self.L = np.zeros(NL)
        self.M = np.zeros(NM)
        self.U = np.zeros(NU)
        self.G = np.zeros(8)
        self.GSTAGE = np.zeros((4, 8))
        self.H = np.zeros(HIST_BINS, dtype=np.int64)
        self.HS = np.zeros(HIST_BINS, dtype=np.int64)
        cap = 1 << int(np.ceil(np.log2(max(1024, ring_seconds * self.rate_hz))))
        self.RING = np.full((cap, NCH), 0.0)
        self.plan = np.zeros((1, 3))
        self.ts = np.zeros(2, dtype=np.int64)
        self.S[S_PERIOD_NS] = self.period_ns
        self.S[S_VENT] = 1.0
        self.S[S_HB_ON] = 1.0 if heartbeat_required else 0.0
        self._defaults = dict(hb=heartbeat_timeout_s, stale=sensor_freshness_periods)
        self._set_limits(None)
        # -- thread-safe command side ------------------------------------------------------------
        self._lock = threading.Lock()
        self._tokens = itertools.count(1)
        self._gains_slot = itertools.count(0)
        self._pending: dict[int, PreparedPlan] = {}
        self.session_runs: dict[int, str] = {}
        self.run: PreparedPlan | None = None
        self.alarms: deque[Alarm] = deque(maxlen=200)
        self._alarm_ids = itertools.count(1)
        self.events: deque[tuple[str, str, str]] = deque(maxlen=500)  # (utc, what, who)
        self.last_exception: str | None = None
        #: the timing summary of the last run that ended (loop health after a run)
        self.last_session_timing: dict[str, Any] | None = None
        self.read_errors = 0
        self.output_errors = 0
        self.shutdown = False
        # -- driver ------------------------------------------------------------------------------
        self._next_ns = 0
        self._reanchor = True
        self._gains_seen = 0
        self._started = False
        use_compiled = (
            compiled if compiled is not None else bool(getattr(arm, "supports_compiled_loop", False))
        )
        self.compiled = use_compiled
        # an arm that is a simulation stepped one period per command (it has no clock of its own)
        self._replays_outages = bool(getattr(arm, "supports_compiled_loop", False))
        self.loop_mode = "compiled-nogil" if self.compiled else "python"

    # ------------------------------------------------------------------ limits
    def _set_limits(self, limits: PatientLimits | None, budget: OutageBudget | None = None) -> None:
        L = self.L
        lo, hi = self.device_range
        L[L_DEV_MIN], L[L_DEV_MAX] = lo, hi
        L[L_THETA_MIN], L[L_THETA_MAX] = (limits.theta_min_deg, limits.theta_max_deg) if limits else (lo, hi)
        L[L_SPEED] = limits.speed_limit_deg_s if limits else 60.0
        L[L_PMAX] = limits.p_max_bar if limits else 0.0
        L[L_TRACK] = limits.tracking_error_max_deg if limits else 10.0
        L[L_ANGLE_MARGIN] = 3.0
        L[L_SPEED_MARGIN] = max(20.0, 0.25 * L[L_SPEED])
        L[L_HB_TIMEOUT] = self._defaults["hb"]
        # WDG-3: k periods, but never less than 1.5 samples of a sensor slower than the loop (mocap at 500 Hz
        # under a 2 kHz loop would otherwise look stale every other period)
        sample_s = float(getattr(self.arm, "sample_period_s", 0.0) or 0.0)
        # a networked device's data age includes what its link's sampling adds (NetworkArm.age_allowance_s)
        allowance = math.ceil(float(getattr(self.arm, "age_allowance_s", 0.0) or 0.0) / self.dt_s - 1e-9)
        L[L_STALE_PERIODS] = (
            max(self._defaults["stale"], math.ceil(1.5 * sample_s / self.dt_s - 1e-9)) + allowance
        )
        L[L_P_HW_CAP] = P_HW_CAP_BAR
        # WDG-1: the outage budget from the arm's physics and the patient's limits (backend.engine.outage);
        # while nothing is loaded the muscles are vented and the cap applies
        if limits is None:
            L[L_OUTAGE_NS] = round(self.outage_cap_s * 1e9)
        else:
            budget = budget if budget is not None else self.outage_budget_for(limits)
            self.outage_budget = budget
            L[L_OUTAGE_NS] = round(budget.budget_s * 1e9)
        L[L_STUCK_S] = 0.5
        L[L_STOP_HOLD_S] = 0.2
        L[L_RAMP_S] = self.energise_ramp_s

    def outage_budget_for(self, limits: PatientLimits) -> OutageBudget:
        """WDG-1's budget for a run with ``limits`` (the speed margin as ``_set_limits`` sets it)."""
        plant = self.plant_params
        if plant is not None and not hasattr(plant, "valves"):
            plant = None
        return budget_for(
            plant,
            speed_limit_deg_s=limits.speed_limit_deg_s,
            speed_margin_deg_s=max(20.0, 0.25 * limits.speed_limit_deg_s),
            p_max_bar=min(limits.p_max_bar, P_HW_CAP_BAR),
            angle_margin_deg=3.0,
            cap_s=self.outage_cap_s,
        )

    # ------------------------------------------------------------------ commands (any thread)
    def submit(self, cmd: Any) -> None:
        """Queue a command for the next period boundary. Raises ``ValueError`` naming what is wrong."""
        if isinstance(cmd, EStop):
            self.request_estop(cmd.source)
        elif isinstance(cmd, Stop):
            self._post(OP_STOP, STOP_REASONS.index(cmd.reason))
        elif isinstance(cmd, Heartbeat):
            self._post(OP_HEARTBEAT)
        elif isinstance(cmd, Start):
            self._post(OP_START)
        elif isinstance(cmd, Pause):
            self._post(OP_PAUSE)
        elif isinstance(cmd, Resume):
            self._post(OP_RESUME)
        elif isinstance(cmd, Rearm):
            self.events.append((utc_now(), "rearm", cmd.user))
            self._post(OP_REARM)
        elif isinstance(cmd, LoadPlan):
            prepared = self.prepare(cmd)
            with self._lock:
                self._pending[prepared.token] = prepared
            self._post(OP_LOAD, prepared.token)
        elif isinstance(cmd, SetGains):
            vals = [cmd.kp, cmd.ki, cmd.kd]
            for name, v in zip(("kp", "ki", "kd"), vals, strict=True):
                if isinstance(v, bool) or not isinstance(v, int | float) or not (0.0 <= v <= GAIN_CAP):
                    raise ValueError(f"{name}={v!r} is outside the allowed range [0, {GAIN_CAP:g}]")
            with self._lock:
                slot = next(self._gains_slot) % self.GSTAGE.shape[0]
                self.GSTAGE[slot, :3] = vals
                self._post_locked(OP_GAINS, slot)
        elif isinstance(cmd, InjectFault):
            self._post(OP_INJECT_FAULT)
        elif isinstance(cmd, InjectStall):
            self._post(OP_INJECT_STALL, round(cmd.ms * 1e6))
        elif isinstance(cmd, ResetStats):
            self._post(OP_RESET_STATS)
        else:
            raise ValueError(f"unknown command {type(cmd).__name__}")

    def prepare(self, cmd: LoadPlan) -> PreparedPlan:
        if not isinstance(cmd.run_id, str) or not (1 <= len(cmd.run_id) <= 64):
            raise ValueError("run_id must be a string of 1-64 characters")
        if not isinstance(cmd.limits, PatientLimits):
            raise ValueError("limits must be a PatientLimits")
        samples = sample_plan(cmd.sequence, self.dt_s)
        validate_plan(cmd.sequence, cmd.limits, samples, self.device_range)
        weights = None if cmd.cmac_weights is None else np.array(cmd.cmac_weights, dtype=float)
        if weights is not None and self.controller_factory is not None:
            # here, not in the loop thread: weights that do not fit would fail the install there
            try:
                self.controller_factory(cmd.controller_params).reset(weights)
            except ValueError as exc:
                raise WeightsDoNotFit(f"cmac_weights: {exc}") from None
        return PreparedPlan(
            token=next(self._tokens),
            run_id=cmd.run_id,
            sequence=cmd.sequence,
            limits=cmd.limits,
            samples=samples,
            controller_params=cmd.controller_params,
            cmac_weights=weights,
            outage_budget=self.outage_budget_for(cmd.limits),  # here, not on the loop thread
        )

    def request_estop(self, source: str = "api") -> int:
        """The one writer of the e-stop request (STOP-1, STOP-4), from any thread: queued in order in the
        mailbox (commands queued before it are discarded at the boundary), or, when the mailbox is full,
        on the sticky latch (``core.request_estop``, its compiled twin), which is never full. Returns the
        request's CLOCK_MONOTONIC time [ns]."""
        if source not in ESTOP_SOURCES:
            raise ValueError(f"source={source!r} is not one of {', '.join(ESTOP_SOURCES)}")
        src = ESTOP_SOURCES.index(source)
        with self._lock:
            t = self.clock.now_ns()
            K = self.K
            w = int(K[K_MB_W])
            if w - int(K[K_MB_R]) >= MB_N:
                core.request_estop(K, src, t)
            else:
                self._write_locked(w, OP_ESTOP, src, t)
        return t

    def _post(self, op: int, a0: int = 0) -> None:
        with self._lock:
            self._post_locked(op, a0)

    def _post_locked(self, op: int, a0: int = 0) -> None:
        K = self.K
        w = int(K[K_MB_W])
        if w - int(K[K_MB_R]) >= MB_N:
            if op in (OP_STOP, OP_SHUTDOWN):
                # never lost: a stop that cannot queue escalates to an e-stop on the sticky latch
                core.request_estop(K, 0, self.clock.now_ns())
                return
            raise EngineBusy("the engine is not taking commands (mailbox full)")
        self._write_locked(w, op, a0, self.clock.now_ns())

    def _write_locked(self, w: int, op: int, a0: int, t_ns: int) -> None:
        K = self.K
        row = self.MB[w % MB_N]
        row[MB_OP] = op
        row[MB_A0] = a0
        row[MB_T] = t_ns
        K[K_MB_W] = w + 1  # published last

    # ------------------------------------------------------------------ running periods (loop thread)
    def begin(self) -> None:
        """Called once on the loop thread before the first period: the arm comes up vented (FLT-1)."""
        if self._started:
            return
        self._started = True
        self.arm.open()
        self.arm.vent()
        self.S[S_T0_NS] = self.clock.now_ns()

    def finish(self) -> None:
        """Vent and release the arm (leaving its context vents)."""
        try:
            self.arm.vent()
        finally:
            self.arm.close()

    def run_periods(self, n: int) -> None:
        """Run up to ``n`` periods (fewer if shutdown is requested)."""
        self.begin()
        if self.compiled:
            done = 0
            while done < n and not self.shutdown:
                try:
                    act, k = self._compiled_run(n - done)
                except Exception as exc:  # WDG-5: an exception inside the compiled step -> safe state now
                    self.last_exception = "".join(traceback.format_exception_only(exc)).strip()
                    act, k = core.trip(self.S, self.K, TRIP_EXCEPTION, 0.0), 1
                    self.S[S_VENT] = 1.0
                    self.arm.vent()
                done += k
                if act:
                    self._handle(act)
            return
        for _ in range(n):
            if self.shutdown:
                return
            self._py_period()

    def force_safe_state(self, exc: BaseException) -> None:
        """WDG-5 from outside the period code: latch a fault and vent now."""
        self.last_exception = "".join(traceback.format_exception_only(exc)).strip()
        act = core.trip(self.S, self.K, TRIP_EXCEPTION, 0.0)
        self.S[S_VENT] = 1.0
        with contextlib.suppress(Exception):
            self.arm.vent()
        if act:
            self._handle(act)

    def request_shutdown(self) -> None:
        self._post(OP_SHUTDOWN)

    def _compiled_run(self, n: int) -> tuple[int, int]:
        return self.arm.run_compiled(self, n)

    def _py_period(self) -> None:
        S, M, U, clock, T = self.S, self.M, self.U, self.clock, self.period_ns
        if self._reanchor:
            self._next_ns = clock.now_ns() + T
            self._reanchor = False
            S[S_PREV_NOW_NS] = 0
        deadline = self._next_ns
        clock.sleep_until(deadline + core.take_stall(S))
        now = clock.now_ns()
        lat = now - deadline
        act = 0
        try:
            missed = core.record_lateness(S, now, lat)
            self._next_ns = deadline + (missed + 1) * T
            if missed > 0 and self._replays_outages:
                # a simulated arm advances one period per command: it lives through the skipped periods
                # with the last output held, as a device would
                for _ in range(missed):
                    if S[S_VENT]:
                        self.arm.vent()
                    else:
                        self.arm.command(S[S_P1C], S[S_P2C])
            try:
                r = self.arm.read()
                M[M_T], M[M_THETA], M[M_X1], M[M_X2] = r.t_s, r.theta_deg, r.x1_m, r.x2_m
                M[M_P1], M[M_P2], M[M_FLAGS], M[M_AGE] = r.p1_bar, r.p2_bar, r.flags, r.age_s
            except Exception:  # a failed read is a stale sample (WDG-3), never a crash
                self.read_errors += 1
                M[M_AGE] = 1e9
            act = core.begin_period(
                now, M, S, self.K, self.MB, self.L, self.plan, self.HS, self.G, self.GSTAGE
            )
            if S[S_GAINS_N] != self._gains_seen:
                self._gains_seen = S[S_GAINS_N]
                if self.controller is not None:
                    g = self.G
                    self.controller.set_gains(g[0], g[1], g[2])
            if core.energised(S):
                U[:] = np.nan  # a controller that fails to fill U never reaches the valves (LIM-1)
                try:
                    if S[S_INJECT]:
                        S[S_INJECT] = 0.0
                        raise RuntimeError("injected fault")
                    # the elapsed time: one period, or after an outage the periods it stood for (WDG-1)
                    dt = self.dt_s if S[S_ELAPSED] <= 1.0 else self.dt_s * S[S_ELAPSED]
                    self.controller.step(M, S[S_THD], S[S_DTHD], S[S_DDTHD], dt, U)
                except Exception as exc:  # WDG-5: any exception in a control step -> safe state
                    self.last_exception = "".join(traceback.format_exception_only(exc)).strip()
                    act |= core.trip(S, self.K, TRIP_EXCEPTION, 0.0)
            comp = 0 if clock.virtual else clock.now_ns() - now
            act |= core.end_period(U, M, S, self.K, self.L, self.RING, lat, comp, self.H, self.HS)
        except Exception as exc:  # WDG-5 for the period machinery itself
            self.last_exception = "".join(traceback.format_exception_only(exc)).strip()
            act |= core.trip(S, self.K, TRIP_EXCEPTION, 0.0)
            S[S_VENT] = 1.0
        try:
            if S[S_VENT]:
                self.arm.vent()
            else:
                self.arm.command(S[S_P1C], S[S_P2C])
        except Exception:
            self.output_errors += 1
            act |= core.trip(S, self.K, TRIP_LINK, 0.0)
            with contextlib.suppress(Exception):
                self.arm.vent()
        if act:
            self._handle(act)

    # ------------------------------------------------------------------ hand-overs (loop thread, vented)
    def _handle(self, act: int) -> None:
        try:
            alarm = None
            if act & ACT_FAULT:  # built first: the outcome of the run this trip ended names its alarm
                ended = self.run.run_id if act & ACT_SESSION_END and self.run is not None else None
                alarm = self._new_alarm(ended)
            try:
                if act & ACT_SESSION_END:
                    self._end_session(alarm)
            finally:
                if alarm is not None:
                    self._publish_alarm(alarm)
            if act & ACT_LOAD:
                self._install(int(self.S[S_PENDING_TOKEN]))
        except (
            Exception
        ) as exc:  # WDG-5: a failing hand-over (plan install, records) -> safe state, loop lives
            self.last_exception = "".join(traceback.format_exception_only(exc)).strip()
            self.S[S_TRAJ_N] = 0
            self.run = None
            if core.trip(self.S, self.K, TRIP_EXCEPTION, 0.0):
                with contextlib.suppress(Exception):
                    self._raise_alarm()
        if act & ACT_SHUTDOWN:
            self.shutdown = True
        self._reanchor = True

    def _install(self, token: int) -> None:
        with self._lock:
            prepared = self._pending.pop(token, None)
            for t in [t for t in self._pending if t < token]:  # superseded (discarded by a stop)
                del self._pending[t]
        S = self.S
        if prepared is None or S[S_STATE] not in (IDLE, ARMED):
            return
        if self.run is not None and S[S_STATE] == ARMED:
            self._emit(self.run, "aborted", {}, self.run.cmac_weights, None)
        self._set_limits(prepared.limits, prepared.outage_budget)
        self.plan = prepared.samples
        S[S_TRAJ_N] = prepared.samples.shape[0]
        if self.controller_factory is not None:
            self.controller = self.controller_factory(prepared.controller_params)
            self.controller.reset(prepared.cmac_weights)
            if hasattr(self.arm, "install_controller"):
                self.arm.install_controller(self, self.controller)
        self.run = prepared
        self.session_runs[int(S[S_SESSION]) + 1] = prepared.run_id
        S[S_STATE] = ARMED
        self.K[K_STATE] = ARMED

    def _end_session(self, alarm: Alarm | None = None) -> None:
        S = self.S
        run, self.run = self.run, None
        status = OUTCOME_NAMES[int(S[S_OUTCOME])]
        S[S_TRAJ_N] = 0
        if run is None:
            return
        started = self.session_runs.get(int(S[S_SESSION])) == run.run_id
        timing = self.timing_summary(session=True) if started else {}
        if started:
            self.last_session_timing = {"run_id": run.run_id, "status": status, **timing}
        weights = None
        if started and self.controller is not None:
            weights = self.controller.get_weights()
        elif run.cmac_weights is not None:
            weights = run.cmac_weights
        record = self.fault_record() if status == "stopped_by_safety" else None
        if status not in ("stopped_by_safety", "aborted"):
            alarm = None  # a trip in the same period as a plain stop did not end this run
        self._emit(run, status, timing, weights, record, alarm)

    def _emit(
        self, run: PreparedPlan, status: str, timing: dict, weights: Any, record: Any, alarm: Any = None
    ) -> None:
        self.events.append((utc_now(), f"run {status}", run.run_id))
        if self.on_outcome is not None:
            self.on_outcome(SessionOutcome(run.run_id, status, timing, weights, record, alarm))

    def _raise_alarm(self) -> None:
        self._publish_alarm(self._new_alarm(None))

    def _new_alarm(self, run_id: str | None) -> Alarm:
        """The alarm of the latched trip; ``run_id``: the run the trip ended (else the current session's)."""
        code = int(self.S[S_TRIP])
        name = TRIP_NAMES.get(code, "unknown")
        if run_id is None:
            run_id = self.session_runs.get(int(self.S[S_SESSION])) if self.S[S_SESSION] else None
        msg = f"{name} (value {self.S[S_TRIP_VAL]:.4g})"
        if code == TRIP_DEADLINE:
            msg = plain_words(float(self.S[S_TRIP_VAL]), float(self.L[L_OUTAGE_NS]) * 1e-6)
        if code == TRIP_OSCILLATION:
            msg = (
                "the arm started to shake (the controller was oscillating) and did not settle when its "
                "gains were lowered; the arm was made safe. Check the patient and the cuff, run a new "
                "calibration before the next session, and re-arm to continue"
            )
        if code == TRIP_EXCEPTION and self.last_exception:
            msg += f": {self.last_exception}"
        return Alarm(
            next(self._alarm_ids), "high", utc_now(), name, TRIP_SAFETY_IDS.get(code, ""), run_id, msg
        )

    def _publish_alarm(self, alarm: Alarm) -> None:
        self.alarms.append(alarm)
        if self.on_alarm is not None:
            self.on_alarm(alarm)

    # ------------------------------------------------------------------ records
    def timing_summary(self, session: bool) -> dict[str, float]:
        """The loop's timing: lateness, missed periods and outages (WDG-1), of the session or live."""
        H = self.HS if session else self.H
        S = self.S
        n, longest, total = (
            (S[S_SESS_OUT_N], S[S_SESS_OUT_MAX_NS], S[S_SESS_OUT_SUM_NS])
            if session
            else (S[S_OUT_N], S[S_OUT_MAX_NS], S[S_OUT_SUM_NS])
        )
        return {
            "periods": int(S[S_SESS_N]) if session else int(H.sum()),
            "rate_hz": float(self.rate_hz),
            "lateness_p50_us": core.hist_percentile_us(H, 50.0),
            "lateness_p99_us": core.hist_percentile_us(H, 99.0),
            "lateness_max_us": float(S[S_SESS_MAX_LAT] if session else S[S_MAX_LAT_NS]) * 1e-3,
            "missed_periods": int(S[S_SESS_MISSES] if session else S[S_MISSES]),
            "outages": int(n),
            "longest_outage_ms": float(longest) * 1e-6,
            "outage_total_ms": float(total) * 1e-6,
            "outage_budget_ms": float(self.L[L_OUTAGE_NS]) * 1e-6,
        }

    def ring_tail(self, seconds: float) -> dict[str, np.ndarray]:
        w = int(self.K[2])  # K_RING_W
        cap = self.RING.shape[0]
        n = int(min(w, cap, max(1, seconds * self.rate_hz)))
        idx = np.arange(w - n, w) % cap
        rows = self.RING[idx]
        return {name: rows[:, i].copy() for i, name in enumerate(CHANNELS)}

    def fault_record(self) -> FaultRecord:
        S = self.S
        tail = self.ring_tail(POSTMORTEM_S)
        code = int(S[S_TRIP])
        t_trip = (S[S_TRIP_NS] - S[S_T0_NS]) * 1e-9
        vented = (tail["flags"].astype(np.int64) & F_VENTED) != 0
        after = np.nonzero((tail["t_s"] >= t_trip - 1e-9) & vented)[0]
        periods = int(round((tail["t_s"][after[0]] - t_trip) / self.dt_s)) if after.size else -1
        return FaultRecord(
            cause=TRIP_NAMES.get(code, "unknown"),
            safety_id=TRIP_SAFETY_IDS.get(code, ""),
            value=float(S[S_TRIP_VAL]),
            t_s=t_trip,
            utc=utc_now(),
            periods_to_vent=periods,
            channels=tail,
        )

    @property
    def state_name(self) -> str:
        return STATE_NAMES[int(self.K[K_STATE])]

    def trip_info(self) -> dict[str, Any] | None:
        S = self.S
        code = int(S[S_TRIP])
        if not code:
            return None
        return {
            "cause": TRIP_NAMES.get(code, "unknown"),
            "safety_id": TRIP_SAFETY_IDS.get(code, ""),
            "value": float(S[S_TRIP_VAL]),
            "t_s": (S[S_TRIP_NS] - S[S_T0_NS]) * 1e-9,
            "period": int(S[S_TRIP_K]),
        }
