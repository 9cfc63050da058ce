"""The live session engine (docs/engine.md): loop, state machine, safety supervisor, telemetry.

Stable names (docs/architecture.md, "The engine contract"): :class:`Engine`, :class:`PatientLimits`,
:class:`EngineSnapshot`, :class:`EngineProgress`, :class:`TelemetryChunk`, :class:`SessionOutcome`,
:func:`run_plan_offline`, :class:`OfflineRun`; commands in :mod:`backend.engine.commands`.
"""

from backend.engine import _jitcache

_jitcache.ensure_fresh()

from backend.engine.host import EngineBusy  # noqa: E402
from backend.engine.types import (  # noqa: E402
    Alarm,
    EngineProgress,
    EngineSnapshot,
    FaultRecord,
    PatientLimits,
    SessionOutcome,
    TelemetryChunk,
)


def __getattr__(name: str):  # the heavier parts load on first use (keeps `import backend.engine` light)
    if name == "Engine":
        from backend.engine.engine import Engine

        return Engine
    if name in ("run_plan_offline", "OfflineRun"):
        from backend.engine import offline

        return getattr(offline, name)
    raise AttributeError(name)


__all__ = [
    "Alarm",
    "Engine",
    "EngineBusy",
    "EngineProgress",
    "EngineSnapshot",
    "FaultRecord",
    "OfflineRun",
    "PatientLimits",
    "SessionOutcome",
    "TelemetryChunk",
    "run_plan_offline",
]
