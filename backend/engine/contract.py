"""The engine's boundary: what the API, the telemetry writer and the e-stop port may use of a live engine.

:class:`EngineHandle` is a :class:`typing.Protocol`. The real :class:`backend.engine.engine.Engine` and
the tests' fake engine (``tests/api/fake_engine.py``) both satisfy it, and mypy checks that they do (the
conformance functions at the end of this module and of the fake). A request reaches the loop only
through :meth:`EngineHandle.submit`: the command is queued and takes effect at the next period boundary,
on the loop's own thread.

Threads: ``submit``, ``progress`` and ``snapshot`` may be called from any thread (request handlers, the
e-stop port's threads). ``telemetry`` is read by one consumer only (the telemetry writer thread). The
listeners are called on the engine's notifier thread, never on the loop thread; they must not block.
"""

from __future__ import annotations

import asyncio
import queue
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from backend.engine.commands import Command
from backend.engine.types import Alarm, EngineProgress, EngineSnapshot, SessionOutcome, TelemetryChunk


class LiveSubscription(Protocol):
    """One consumer of the live stream (a bounded, latest-wins queue of samples)."""

    async def next_batch(self, timeout: float | None = None) -> list[dict[str, Any]]:
        """Wait up to ``timeout`` s for samples; every sample queued since the last call ([] on timeout)."""
        ...

    def close(self) -> None:
        """Stop receiving samples."""
        ...


class LiveFeed(Protocol):
    """The live stream of decimated samples (``WS /api/live``, the 3D view)."""

    def subscribe(self, maxlen: int = 32, loop: asyncio.AbstractEventLoop | None = None) -> LiveSubscription:
        """A new subscription holding at most ``maxlen`` samples, woken on ``loop`` (asyncio consumers)."""
        ...


@runtime_checkable
class EngineHandle(Protocol):
    """A live engine as the API sees it: lifecycle, commands, state, telemetry and outcomes."""

    @property
    def arm_name(self) -> str:
        """What the engine drives: ``"sim"`` for the simulated arm, else the arm's name."""
        ...

    @property
    def live(self) -> LiveFeed:
        """The live stream."""
        ...

    @property
    def telemetry(self) -> queue.Queue[TelemetryChunk]:
        """Full-rate telemetry in chunks of at most 1 s, for the one telemetry writer."""
        ...

    def start(self) -> None:
        """Start the loop (vented and disarmed, FLT-1); returns once it runs."""
        ...

    def stop(self) -> None:
        """Vent, stop the loop and its threads."""
        ...

    def request_estop(self, source: str) -> int:
        """Latch the e-stop (the only writer of the loop's e-stop request); its CLOCK_MONOTONIC time [ns].
        ``EngineBusy`` when no loop runs."""
        ...

    def submit(self, command: Command) -> None:
        """Queue ``command`` for the next period boundary.

        Raises ``ValueError`` naming what is wrong (``WeightsDoNotFit`` for CMAC weights the controller
        cannot take) and ``backend.engine.EngineBusy`` when the engine is not taking commands."""
        ...

    def progress(self) -> EngineProgress:
        """State, run and position in the plan now (cheap: what a status read needs)."""
        ...

    def snapshot(self) -> EngineSnapshot:
        """Everything the engine reports now: progress, last sample, timing, alarms, counters."""
        ...

    def add_session_listener(self, fn: Callable[[SessionOutcome], None]) -> None:
        """Call ``fn`` with each run's outcome when the run ends."""
        ...

    def add_alarm_listener(self, fn: Callable[[Alarm], None]) -> None:
        """Call ``fn`` with each alarm the engine raises."""
        ...


if TYPE_CHECKING:  # mypy: the real engine satisfies the contract (nothing runs here)
    from backend.engine.engine import Engine

    def _engine_conforms(engine: Engine) -> EngineHandle:
        return engine
