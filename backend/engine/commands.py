"""Commands to the engine (``Engine.submit``); each takes effect at the next period boundary."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.engine.layout import ESTOP_SOURCES, STOP_REASONS
from backend.engine.types import PatientLimits


@dataclass(frozen=True)
class LoadPlan:
    """Load a plan (a ``control_core.trajectories.Sequence``) with the patient's limits: idle/armed -> armed."""

    run_id: str
    sequence: Any
    limits: PatientLimits
    controller_params: Any = None
    cmac_weights: np.ndarray | None = None


@dataclass(frozen=True)
class Start:
    """armed -> running (a speed-limited approach to the plan's first set-point, then the plan)."""


@dataclass(frozen=True)
class Pause:
    """running -> paused: the set-point holds where it is."""


@dataclass(frozen=True)
class Resume:
    """paused -> running."""


@dataclass(frozen=True)
class Stop:
    """Stop the run: vent, and end it as ``stopped``. Discards commands queued before it (STOP-4)."""

    reason: str = "clinician"

    def __post_init__(self) -> None:
        if self.reason not in STOP_REASONS:
            raise ValueError(f"reason={self.reason!r} is not one of {', '.join(STOP_REASONS)}")


@dataclass(frozen=True)
class EStop:
    """Emergency stop from any state: vent and latch a fault until a clinician re-arms (STOP-1)."""

    source: str = "api"

    def __post_init__(self) -> None:
        if self.source not in ESTOP_SOURCES:
            raise ValueError(f"source={self.source!r} is not one of {', '.join(ESTOP_SOURCES)}")


@dataclass(frozen=True)
class Rearm:
    """fault -> idle (still vented; motion needs a new plan and a new start, STOP-3). ``user`` is logged."""

    user: str

    def __post_init__(self) -> None:
        if not isinstance(self.user, str) or not (1 <= len(self.user) <= 128):
            raise ValueError("user must be a name of 1-128 characters")


@dataclass(frozen=True)
class Heartbeat:
    """The supervising dashboard is alive (WDG-4)."""


@dataclass(frozen=True)
class SetGains:
    """Change both muscles' PID gains on the contraction error [bar/m, bar/(m s), bar s/m] at a period
    boundary, atomically (LIM-5)."""

    kp: float
    ki: float
    kd: float


@dataclass(frozen=True)
class InjectFault:
    """Test hook: raise inside the next control step (WDG-5)."""


@dataclass(frozen=True)
class InjectStall:
    """Fault injection (tests, benchmarks): the next period starts ``ms`` late, a loop outage (WDG-1)."""

    ms: float

    def __post_init__(self) -> None:
        if isinstance(self.ms, bool) or not isinstance(self.ms, int | float) or not 0.0 < self.ms <= 1000.0:
            raise ValueError(f"ms={self.ms!r} is outside the allowed range (0, 1000] ms")


@dataclass(frozen=True)
class ResetStats:
    """Restart the live timing statistics (benchmarks, diagnostics); session statistics are untouched."""


Command = (
    LoadPlan
    | Start
    | Pause
    | Resume
    | Stop
    | EStop
    | Rearm
    | Heartbeat
    | SetGains
    | InjectFault
    | InjectStall
    | ResetStats
)
