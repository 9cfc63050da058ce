"""Value types that leave or enter the engine: all immutable (frozen dataclasses, read-only arrays)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from control_core.errors import check_range

#: Hardware cap on muscle pressure [bar] (valves and muscles are rated 0-6 bar); no patient cap exceeds it.
P_HW_CAP_BAR = 6.0


@dataclass(frozen=True)
class PatientLimits:
    """A patient's limits for one run, checked against the engineering caps when built (LIM-4).

    theta_min_deg, theta_max_deg: allowed elbow range [deg]; speed_limit_deg_s: plan speed limit [deg/s];
    p_max_bar: pressure cap [bar] (never above the hardware cap, 6 bar);
    tracking_error_max_deg: tracking error bound that trips a protective stop [deg].
    """

    theta_min_deg: float
    theta_max_deg: float
    speed_limit_deg_s: float
    p_max_bar: float
    tracking_error_max_deg: float = 10.0

    def __post_init__(self) -> None:
        check_range("theta_min_deg", self.theta_min_deg, -30.0, 150.0, "deg")
        check_range("theta_max_deg", self.theta_max_deg, -30.0, 150.0, "deg")
        if self.theta_max_deg <= self.theta_min_deg:
            raise ValueError(
                f"theta_max_deg={self.theta_max_deg!r} must be above theta_min_deg={self.theta_min_deg!r}"
            )
        check_range("speed_limit_deg_s", self.speed_limit_deg_s, 1.0, 1000.0, "deg/s")
        check_range("p_max_bar", self.p_max_bar, 0.0, P_HW_CAP_BAR, "bar")
        check_range("tracking_error_max_deg", self.tracking_error_max_deg, 0.5, 45.0, "deg")


@dataclass(frozen=True)
class TelemetryChunk:
    """At most 1 s of full-rate samples of one run. ``t0_s``: time of the first sample from the run's start."""

    run_id: str
    t0_s: float
    channels: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(next(iter(self.channels.values()))) if self.channels else 0


@dataclass(frozen=True)
class FaultRecord:
    """Post-mortem record of a safety trip (FLT-3): the cause and the last seconds of loop data."""

    cause: str
    safety_id: str
    value: float
    t_s: float
    utc: str
    periods_to_vent: int
    channels: dict[str, np.ndarray]


@dataclass(frozen=True)
class SessionOutcome:
    """How a run ended. ``status``: completed | stopped | stopped_by_safety | aborted.

    ``alarm``: the alarm of the safety trip that ended the run (``stopped_by_safety``, or ``aborted`` by a
    trip while armed), else None. The same alarm also goes to the alarm listeners: one trip, one alarm, so
    a listener of both (the clinical data layer) can store it once.
    """

    run_id: str
    status: str
    timing_summary: dict[str, float]
    cmac_weights: np.ndarray | None
    fault_record: FaultRecord | None = None
    alarm: Alarm | None = None


@dataclass(frozen=True)
class Alarm:
    """ALM-1: priority, UTC time, cause code and session (run id) of a fault."""

    id: int
    priority: str
    utc: str
    code: str
    safety_id: str
    run_id: str | None
    message: str


@dataclass(frozen=True)
class EngineProgress:
    """Where the engine is in its run at one moment: what a run's status shows. A snapshot's first fields,
    without its timing statistics, counters and alarms: 15-19 µs against 93-106 µs, running."""

    state: str
    run_id: str | None
    t_s: float
    plan_t_s: float | None
    block_index: int | None
    repetition: int | None


@dataclass(frozen=True)
class EngineSnapshot(EngineProgress):
    """An immutable view of the engine at one moment (safe to hand to any thread): its progress, and
    everything else the engine reports."""

    last_sample: dict[str, float]
    timing: dict[str, float]
    alarms: tuple[Alarm, ...]
    arm: str
    rate_hz: int
    loop: dict[str, Any]
    trip: dict[str, Any] | None
    counters: dict[str, int]
    last_stop: dict[str, Any] | None = field(default=None)
    device_link: dict[str, Any] | None = field(default=None)  # a networked device's link and claim
