"""The live engine: a loop thread that owns the arm, a publisher thread, a notifier thread.

``Engine(settings, arm_factory)`` is started and stopped by the app's lifespan (docs/architecture.md).

Threads:

- **loop** (``rehab-loop``): creates the arm (``arm_factory``), tries ``SCHED_FIFO``, runs
  :class:`LoopHost` periods until shutdown, then vents and closes the arm. With the simulated arm the
  periods run inside one ``nogil`` numba call (the GIL is only needed between runs, vented).
- **publisher** (``rehab-telemetry``): every 20 ms copies new rows out of the ring into
  :class:`TelemetryChunk` s (bounded queue ``engine.telemetry``) and the live hub (``engine.live``).
- **notifier** (``rehab-notify``): calls session and alarm listeners, off the loop thread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from backend.engine.clock import RealClock
from backend.engine.controllers import default_controller_factory
from backend.engine.host import EngineBusy, LoopHost
from backend.engine.keep_awake import KeepAwake, decide, under_hypervisor
from backend.engine.layout import (
    K_RING_W,
    K_STATE,
    S_DISCARDED,
    S_ESTOPS,
    S_LAST_CMD_NS,
    S_LAST_VENT_NS,
    S_REJECTED,
    S_SESSION,
    S_STOP_SEEN_NS,
    S_T0_NS,
    S_TRAJ_I,
    STATE_NAMES,
)
from backend.engine.telemetry import LiveHub, Publisher, live_sample
from backend.engine.types import Alarm, EngineProgress, EngineSnapshot, SessionOutcome

log = logging.getLogger("rehab.engine")

RT_PRIORITY = 80
PY_DRIVER_SWITCH_INTERVAL_S = 2e-4


def kernel_self_test(rate_hz: int = 1000) -> str | None:
    """Run a short plan through the compiled and the Python driver (same period code, virtual clock): they
    must agree to the last bit. Guards against stale compiled code (numba caches) reaching the valves.
    Returns None when they agree, else what differs."""

    from backend.engine.offline import run_plan_offline
    from backend.engine.types import PatientLimits
    from control_core.trajectories import Hold, Sequence

    seq = Sequence((Hold(angle_deg=5.0, duration_s=0.2, speed_limit_deg_s=60.0),))
    limits = PatientLimits(-10.0, 60.0, 200.0, 6.0, 45.0)
    try:
        runs = [
            run_plan_offline("self-test", seq, limits, rate_hz=rate_hz, compiled=c) for c in (True, False)
        ]
    except Exception as exc:  # noqa: BLE001 - reported, and the compiled path is not used
        return f"self-test raised {exc!r}"
    for name in ("theta_deg", "p1_cmd_bar", "p2_cmd_bar", "flags"):
        a, b = (np.concatenate([c.channels[name] for c in r.chunks]) for r in runs)
        if a.shape != b.shape or not np.allclose(a, b, atol=1e-9, equal_nan=True):
            return f"compiled and Python drivers disagree on {name}"
    return None


def try_realtime(priority: int = RT_PRIORITY) -> dict[str, Any]:
    """Put the calling thread on SCHED_FIFO; on refusal keep SCHED_OTHER and say why."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return {"policy": "SCHED_FIFO", "priority": priority, "realtime": True, "reason": None}
    except (PermissionError, OSError, AttributeError) as exc:
        return {
            "policy": "SCHED_OTHER",
            "priority": 0,
            "realtime": False,
            "reason": f"SCHED_FIFO refused ({exc.__class__.__name__}: {exc}); running at normal priority",
        }


class Engine:
    def __init__(
        self,
        settings: Any,
        arm_factory: Callable[[], Any],
        *,
        controller_factory: Callable[[Any], Any] | None = default_controller_factory,
        heartbeat_required: bool = True,
        telemetry_maxsize: int = 600,
        publish_s: float = 0.015,
    ):
        self.settings = settings
        self.arm_factory = arm_factory
        self.controller_factory = controller_factory
        self.heartbeat_required = heartbeat_required
        self.rate_hz = int(settings.control_rate_hz)
        self.telemetry: queue.Queue = queue.Queue(maxsize=telemetry_maxsize)
        self.live = LiveHub()
        self.publish_s = publish_s
        self.host: LoopHost | None = None
        self.publisher: Publisher | None = None
        self.realtime: dict[str, Any] = {"policy": "not started", "realtime": False, "reason": None}
        self._session_listeners: list[Callable[[SessionOutcome], None]] = []
        self._alarm_listeners: list[Callable[[Alarm], None]] = []
        self._notify: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self.arm_name = "?"
        self.outcomes: list[SessionOutcome] = []
        self._keep_awake: KeepAwake | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 60.0) -> None:
        """Start the loop (the arm is created on the loop thread), publisher and notifier threads."""
        if self._threads:
            return
        self._stop.clear()
        loop = threading.Thread(target=self._loop_main, name="rehab-loop", daemon=True)
        self._threads = [loop]
        loop.start()
        if not self._ready.wait(timeout_s) or self._error is not None:
            self._stop.set()
            loop.join(5.0)
            self._threads = []
            raise RuntimeError(f"the engine did not start: {self._error!r}")
        for target, name in ((self._publish_main, "rehab-telemetry"), (self._notify_main, "rehab-notify")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        if self._keep_awake is not None:
            self._keep_awake.start()  # from this thread: the spinner must not inherit the loop's priority

    def stop(self, timeout_s: float = 10.0) -> None:
        """Vent, stop every thread and join them; the arm's resources (sockets) are released."""
        if not self._threads:
            return
        host = self.host
        if host is not None:
            with contextlib.suppress(Exception):
                host.request_shutdown()
        self._stop.set()
        for t in self._threads:
            t.join(timeout_s)
        self._threads = []
        if self._keep_awake is not None:
            self._keep_awake.stop()
            self._keep_awake = None
        self._notify_drain()

    def __enter__(self) -> Engine:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return bool(self._threads) and self._threads[0].is_alive()

    def _loop_main(self) -> None:
        s = self.settings
        try:
            arm = self.arm_factory()
            self.arm_name = getattr(arm, "name", type(arm).__name__)
            compiled = None
            self_test = None
            if getattr(arm, "supports_compiled_loop", False):
                self_test = kernel_self_test(self.rate_hz)
                if (
                    self_test is not None
                ):  # never drive an arm with a compiled loop that disagrees with itself
                    log.error("compiled loop self-test failed, using the Python driver: %s", self_test)
                    compiled = False
            self.host = LoopHost(
                arm,
                compiled=compiled,
                rate_hz=self.rate_hz,
                clock=RealClock(),
                controller_factory=self.controller_factory,
                heartbeat_timeout_s=float(s.heartbeat_timeout_s),
                heartbeat_required=self.heartbeat_required,
                outage_cap_ms=float(getattr(s, "outage_budget_ms", 20.0)),
                sensor_freshness_periods=int(s.sensor_freshness_periods),
                on_outcome=self._on_outcome,
                on_alarm=self._on_alarm,
            )
            self.publisher = Publisher(self.host, self.telemetry, self.live)
            self.host.begin()
            # compile (or load from cache) the period kernels before the first deadline
            self.host.run_periods(1)
        except BaseException as exc:  # noqa: BLE001 - reported to start()
            self._error = exc
            self._ready.set()
            return
        if getattr(s, "realtime_priority", True):
            self.realtime = try_realtime()
        else:
            self.realtime = {
                "policy": "SCHED_OTHER",
                "priority": 0,
                "realtime": False,
                "reason": "disabled by REHAB_REALTIME_PRIORITY=false",
            }
        self._keep_awake = self._pin_and_keep_awake(s)
        self.realtime["loop_mode"] = self.host.loop_mode
        self.realtime["self_test"] = "passed" if self_test is None else self_test
        if not self.host.compiled:
            # the Python driver needs the GIL every period: ask other threads to hand it over sooner
            sys.setswitchinterval(min(sys.getswitchinterval(), PY_DRIVER_SWITCH_INTERVAL_S))
        self.realtime["gil_switch_interval_s"] = sys.getswitchinterval()
        self._ready.set()
        host = self.host
        # The compiled driver returns only on an action (always vented) or on shutdown (a mailbox
        # command), so a running session never waits for the GIL; the Python driver checks every period.
        chunk = 1 << 62 if host.compiled else max(1, self.rate_hz // 10)
        failures = 0
        try:
            while not host.shutdown and not self._stop.is_set():
                try:
                    host.run_periods(chunk)
                    failures = 0
                except Exception as exc:  # WDG-5: vent, latch a fault, keep supervising
                    failures += 1
                    self._error = exc
                    log.exception("engine loop step failed")
                    host.force_safe_state(exc)
                    if failures > 100:
                        raise
        except BaseException as exc:  # noqa: BLE001 - the loop must end vented whatever happened
            self._error = exc
            log.exception("engine loop failed")
        finally:
            with contextlib.suppress(Exception):
                host.finish()

    def _pin_and_keep_awake(self, s: Any) -> KeepAwake | None:
        """On the loop thread: pin it to the CPU the keep-awake spinner will use (backend.engine.keep_awake)."""
        mode = getattr(s, "loop_keep_awake", "off")
        cpu, why = decide(
            mode, bool(self.realtime.get("realtime")), os.sched_getaffinity(0), under_hypervisor()
        )
        awake = None
        if cpu is not None:
            try:
                awake = KeepAwake(cpu)
                awake.pin_caller()
            except OSError as exc:
                awake, cpu, why = None, None, f"off: cannot pin the loop to CPU {cpu} ({exc.strerror})"
        self.realtime["keep_awake"] = {"on": awake is not None, "cpu": cpu, "reason": why}
        return awake

    def _publish_main(self) -> None:
        pub = self.publisher
        assert pub is not None
        # Absolute deadlines: the stream keeps its rate however long a poll takes (a fixed wait after each
        # poll ran at 1/(publish_s + poll time)); after a stall it starts afresh, without a burst of
        # catch-up polls.
        deadline = time.monotonic()
        while not self._stop.is_set():
            pub.poll()
            deadline += self.publish_s
            wait = deadline - time.monotonic()
            if wait < 0.0:
                deadline, wait = time.monotonic(), 0.0
            self._stop.wait(wait)
        pub.poll()
        pub.flush()

    def _notify_main(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._notify.get(timeout=0.1)
            except queue.Empty:
                continue
            self._dispatch(item)

    def _notify_drain(self) -> None:
        while True:
            try:
                self._dispatch(self._notify.get_nowait())
            except queue.Empty:
                return

    def _dispatch(self, item: Any) -> None:
        if isinstance(item, tuple):  # (session, outcome): the run's last chunks go out before its outcome
            session, item = item
            pub = self.publisher
            deadline = time.monotonic() + 2.0
            while (
                session and pub is not None and pub.closed_session < session and time.monotonic() < deadline
            ):
                if self._stop.is_set():
                    pub.poll()
                    pub.flush()
                    break
                time.sleep(0.005)
        listeners: list[Callable[[Any], None]] = (
            list(self._session_listeners) if isinstance(item, SessionOutcome) else list(self._alarm_listeners)
        )
        for fn in listeners:
            try:
                fn(item)
            except Exception:  # noqa: BLE001 - a listener's bug must not stop the others
                log.exception("engine listener failed")

    def _on_outcome(self, outcome: SessionOutcome) -> None:  # loop thread: no I/O, just queue it
        self.outcomes.append(outcome)
        del self.outcomes[:-50]
        host = self.host
        session = int(host.S[S_SESSION]) if host is not None else 0
        if host is None or host.session_runs.get(session) != outcome.run_id:
            session = 0
        self._notify.put_nowait((session, outcome))

    def _on_alarm(self, alarm: Alarm) -> None:
        self._notify.put_nowait(alarm)

    # ------------------------------------------------------------------ thread-safe API
    def add_session_listener(self, fn: Callable[[SessionOutcome], None]) -> None:
        self._session_listeners.append(fn)

    def add_alarm_listener(self, fn: Callable[[Alarm], None]) -> None:
        self._alarm_listeners.append(fn)

    def request_estop(self, source: str = "api") -> int:
        """The e-stop, from any thread: every stop path (REST, WebSocket, viewer, stop port, a stop the
        mailbox cannot take) ends here, and only here is the latch requested (``LoopHost.request_estop``;
        its compiled twin ``core.request_estop``). Never refused while the loop runs; ``source`` one of
        ``ESTOP_SOURCES`` (``ValueError`` otherwise). Returns the CLOCK_MONOTONIC time of the request [ns]."""
        host = self.host
        if host is None or not self.running:
            raise EngineBusy("the engine is not running")
        return host.request_estop(source)

    def submit(self, command: Any) -> None:
        """Queue a command for the next period boundary (``ValueError`` naming what is wrong; ``EngineBusy``).
        An ``EStop`` goes to :meth:`request_estop`."""
        if self.host is None or not self.running:
            raise EngineBusy("the engine is not running")
        self.host.submit(command)

    def progress(self) -> EngineProgress:
        """State, run and position in the plan now (what a status read needs; :meth:`snapshot` has it all)."""
        return self._progress(self.host)

    def _progress(self, host: LoopHost | None) -> EngineProgress:
        if host is None:
            return EngineProgress("idle", None, 0.0, None, None, None)
        S = host.S
        state = STATE_NAMES[int(host.K[K_STATE])]
        run = host.run
        plan_t = None
        block = rep = None
        if run is not None and state in ("running", "paused"):
            plan_t = max(0.0, (S[S_TRAJ_I] - 1) * host.dt_s)
            seg = getattr(run.sequence, "segment_at", None)
            if seg is not None:
                with contextlib.suppress(Exception):
                    block, rep = _segment(seg(plan_t))
        return EngineProgress(
            state=state,
            run_id=run.run_id if run is not None else None,
            t_s=(host.clock.now_ns() - S[S_T0_NS]) * 1e-9,
            plan_t_s=plan_t,
            block_index=block,
            repetition=rep,
        )

    def snapshot(self) -> EngineSnapshot:
        host = self.host  # read once: the progress and the rest describe the same host
        now = dataclasses.asdict(self._progress(host))
        if host is None:
            return EngineSnapshot(
                **now,
                last_sample={},
                timing={},
                alarms=(),
                arm=self.arm_name,
                rate_hz=self.rate_hz,
                loop=dict(self.realtime, running=False),
                trip=None,
                counters={},
            )
        S = host.S.copy()
        K = host.K.copy()
        pub = self.publisher
        w = int(K[K_RING_W])
        row = host.RING[(w - 1) % host.RING.shape[0]].copy() if w else None  # the newest complete row
        last = live_sample(row, now["run_id"]) if row is not None else {}
        timing: dict[str, Any] = dict(host.timing_summary(session=False))
        timing["session"] = (
            host.timing_summary(session=True) if now["state"] in ("running", "paused") else None
        )
        # the last run that ended, as it ended: a run with outages says so after it ended
        timing["last_session"] = host.last_session_timing
        budget = host.outage_budget
        timing["outage_budget"] = budget.as_dict() if budget is not None else None
        last_stop = None
        if S[S_LAST_CMD_NS]:
            last_stop = {
                "submitted_ns": float(S[S_LAST_CMD_NS]),
                "seen_ns": float(S[S_STOP_SEEN_NS]),
                "vented_ns": float(S[S_LAST_VENT_NS]),
                "vent_after_submit_ms": max(0.0, (S[S_LAST_VENT_NS] - S[S_LAST_CMD_NS]) * 1e-6)
                if S[S_LAST_VENT_NS] >= S[S_LAST_CMD_NS]
                else None,
            }
        counters = {
            "rejected_commands": int(S[S_REJECTED]),
            "discarded_by_stop": int(S[S_DISCARDED]),
            "estops": int(S[S_ESTOPS]),
            "telemetry_chunks": pub.chunks_out if pub else 0,
            "telemetry_dropped_chunks": pub.chunks_dropped if pub else 0,
            "ring_overruns": pub.overruns if pub else 0,
            "live_subscribers": self.live.count,
            "arm_read_errors": host.read_errors,
            "arm_output_errors": host.output_errors,
        }
        counters.update({f"arm_{k}": v for k, v in getattr(host.arm, "stats", {}).items()})
        return EngineSnapshot(
            **now,
            last_sample=last,
            timing=timing,
            alarms=tuple(list(host.alarms)[-20:]),  # the newest; the data layer keeps them all
            arm=self.arm_name,
            rate_hz=self.rate_hz,
            loop=dict(self.realtime, running=self.running),
            trip=host.trip_info(),
            counters=counters,
            last_stop=last_stop,
            device_link=_device_link(host.arm),
        )


def _device_link(arm: Any) -> dict[str, Any] | None:
    status = getattr(arm, "link_status", None)
    return status() if status is not None else None


def _segment(seg: Any) -> tuple[int | None, int | None]:
    if isinstance(seg, tuple):
        return int(seg[0]), int(seg[1]) if len(seg) > 1 else None
    b = getattr(seg, "block_index", None)
    r = getattr(seg, "repetition", None)
    return (int(b) if b is not None else None, int(r) if r is not None else None)
