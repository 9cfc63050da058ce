"""A stand-in for ``backend.engine.Engine`` that satisfies the engine's protocol
(``backend.engine.contract.EngineHandle``: submit, progress, snapshot, telemetry, the live stream, session
and alarm listeners; mypy checks it, see the end of this module) and plays a loaded plan as telemetry on
demand: the run API is tested without the loop."""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import itertools
import queue
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from backend.engine.commands import Command, LoadPlan, Start, Stop
from backend.engine.host import WeightsDoNotFit
from backend.engine.types import (
    Alarm,
    EngineProgress,
    EngineSnapshot,
    FaultRecord,
    SessionOutcome,
    TelemetryChunk,
)


class FakeLive:
    """``engine.live`` for ``WS /api/live``: every submitted command is streamed back as a one-sample batch
    ``{"command": name}``, so a test knows when the server has handled a message it sent."""

    def __init__(self) -> None:
        self.subs: list[_Sub] = []

    def subscribe(self, maxlen: int = 32, loop: asyncio.AbstractEventLoop | None = None) -> _Sub:
        sub = _Sub(self, loop)
        self.subs.append(sub)
        return sub

    def publish(self, sample: dict[str, Any]) -> None:
        for sub in list(self.subs):
            sub.put(sample)


class _Sub:
    def __init__(self, hub: FakeLive, loop: asyncio.AbstractEventLoop | None) -> None:
        self.hub, self.loop = hub, loop
        self.q: asyncio.Queue[dict[str, Any]] = asyncio.Queue()

    def put(self, sample: dict[str, Any]) -> None:
        if self.loop is None:
            self.q.put_nowait(sample)
        else:
            self.loop.call_soon_threadsafe(self.q.put_nowait, sample)

    async def next_batch(self, timeout: float | None = None) -> list[dict[str, Any]]:
        try:
            return [await asyncio.wait_for(self.q.get(), timeout)]
        except TimeoutError:
            return []

    def close(self) -> None:
        if self in self.hub.subs:
            self.hub.subs.remove(self)


class FakeEngine:
    def __init__(self, rate_hz: int = 1000) -> None:
        self.telemetry: queue.Queue[TelemetryChunk] = queue.Queue(maxsize=4096)
        self.commands: list[Command] = []
        self.listeners: list[Callable[[SessionOutcome], None]] = []
        self.alarm_listeners: list[Callable[[Alarm], None]] = []
        self._alarm_ids = itertools.count(1)
        self.state: str = "idle"
        self.run_id: str | None = None
        self.plan: Any = None
        self.t = 0.0
        self.rate_hz = rate_hz
        self.arm_name = "sim"
        self.started = False
        self.refuse_next = False
        self.weights_shape: tuple[int, ...] | None = None  # set: LoadPlan's weights must have this shape
        self.live = FakeLive()

    def start(self) -> None:
        self.started = True

    def stop(self) -> None:
        self.started = False

    def add_session_listener(self, fn: Callable[[SessionOutcome], None]) -> None:
        self.listeners.append(fn)

    def add_alarm_listener(self, fn: Callable[[Alarm], None]) -> None:
        self.alarm_listeners.append(fn)

    def snapshot(self) -> EngineSnapshot:
        return EngineSnapshot(
            **dataclasses.asdict(self.progress()),
            last_sample={},
            timing={},
            alarms=(),
            arm=self.arm_name,
            rate_hz=self.rate_hz,
            loop={"running": self.started},
            trip=None,
            counters={},
        )

    def progress(self) -> EngineProgress:
        return EngineProgress(
            state=self.state, run_id=self.run_id, t_s=self.t, plan_t_s=self.t, block_index=0, repetition=0
        )

    def request_estop(self, source: str = "api") -> int:
        """As the engine's: every e-stop path's one call (recorded as an ``EStop`` command)."""
        from backend.engine.commands import EStop

        self.submit(EStop(source))
        return time.monotonic_ns()

    def submit(self, command: Command) -> None:
        if self.refuse_next:
            self.refuse_next = False
            raise ValueError("arm not ready")
        shape = (
            None
            if not isinstance(command, LoadPlan) or command.cmac_weights is None
            else np.shape(command.cmac_weights)
        )
        if shape is not None and self.weights_shape is not None and shape != self.weights_shape:
            # as the real engine's prepare() refuses weights its controller cannot take
            raise WeightsDoNotFit(f"cmac_weights: shape {shape}, expected {self.weights_shape}")
        self.commands.append(command)
        self.live.publish({"command": type(command).__name__})
        if isinstance(command, LoadPlan):
            self.run_id, self.plan, self.limits, self.state, self.t = (
                command.run_id,
                command.sequence,
                command.limits,
                "armed",
                0.0,
            )
        elif isinstance(command, Start):
            self.state = "running"
        elif isinstance(command, Stop):
            self.finish("stopped")

    def play(self, seconds: float | None = None, lag_deg: float = 0.3, gain: float = 1.0) -> None:
        """Emit telemetry for ``seconds`` of the plan (all of it by default), in 1 s chunks."""
        assert self.run_id is not None, "play() needs a loaded plan"
        end = self.plan.duration_s if seconds is None else min(self.t + seconds, self.plan.duration_s)
        while self.t < end - 1e-9:
            n = int(round(min(1.0, end - self.t) * self.rate_hz))
            t = self.t + np.arange(n) / self.rate_hz
            thd, dthd, _ = self.plan.evaluate(t)
            th = thd * gain - lag_deg * np.sign(dthd)
            ch = {
                "t_s": t,
                "state": np.full(n, 2.0),
                "theta_d_deg": thd,
                "theta_deg": th,
                "dtheta_d_deg_s": dthd,
                "p1_cmd_bar": 1.0 + 0.05 * th,
                "p2_cmd_bar": 1.0 - 0.01 * th,
                "p1_bar": 1.0 + 0.05 * th,
                "p2_bar": 1.0 - 0.01 * th,
                "flags": np.full(n, 2.0),
                "plan_t_s": t,
            }
            self.telemetry.put(TelemetryChunk(self.run_id, float(t[0]), ch))
            self.t += n / self.rate_hz

    def finish(
        self, status: str = "completed", fault: FaultRecord | None = None, *, alarm_first: bool = False
    ) -> None:
        """End the run. A safety stop is a trip, reported as the real engine does: the trip's alarm goes to
        the alarm listeners and the run's outcome carries it (``SessionOutcome.alarm``); the engine sends the
        outcome first, ``alarm_first`` the other order. Without a loaded plan no run ends: nothing is sent."""
        run_id, self.state = self.run_id, ("fault" if status == "stopped_by_safety" else "idle")
        if run_id is None:  # nothing loaded: no run ends, as with the real engine
            return
        alarm = None
        if status == "stopped_by_safety":
            cause, sid, value, utc = (
                (fault.cause, fault.safety_id, fault.value, fault.utc)
                if fault is not None
                else ("estop", "STOP-1", 1.0, "2026-03-02T09:00:02.000+00:00")
            )
            alarm = Alarm(
                next(self._alarm_ids), "high", utc, cause, sid, run_id, f"{cause} (value {value:.4g})"
            )
        out = SessionOutcome(
            run_id, status, {"p99_lateness_us": 12.0, "missed": 0.0}, np.arange(6.0), fault, alarm
        )
        ended: list[Callable[[], None]] = [functools.partial(fn, out) for fn in self.listeners]
        calls = ended
        if alarm is not None:
            raised: list[Callable[[], None]] = [functools.partial(fn, alarm) for fn in self.alarm_listeners]
            calls = raised + ended if alarm_first else ended + raised
        for call in calls:
            call()


if TYPE_CHECKING:  # mypy: the fake satisfies the engine's protocol, as the real engine does
    from backend.engine.contract import EngineHandle

    def _fake_conforms(engine: FakeEngine) -> EngineHandle:
        return engine
