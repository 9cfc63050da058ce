"""``run_plan_offline``: the live engine's loop code on a simulated arm against a virtual clock.

Same state machine, safety supervisor, controller and telemetry path as a live session (the compiled
driver with ``virtual=True``), only faster than real time. The demo seeds patients' history with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.engine.clock import VirtualClock
from backend.engine.commands import LoadPlan, Start
from backend.engine.controllers import default_controller_factory
from backend.engine.host import LoopHost
from backend.engine.telemetry import Publisher
from backend.engine.types import PatientLimits, SessionOutcome, TelemetryChunk


@dataclass(frozen=True)
class OfflineRun:
    outcome: SessionOutcome
    chunks: list[TelemetryChunk]


def run_plan_offline(
    run_id: str,
    sequence: Any,
    limits: PatientLimits,
    plant_params: Any = None,
    controller_params: Any = None,
    cmac_weights: np.ndarray | None = None,
    seed: int = 0,
    *,
    rate_hz: int = 1000,
    theta0_deg: float | None = None,
    compiled: bool = True,
    voluntary: bool = True,
) -> OfflineRun:
    """Run ``sequence`` to its end (or a safety stop) and return the outcome and every telemetry chunk.
    ``voluntary`` False: the simulated patient stays relaxed (no voluntary effort towards the reference),
    as a patient asked to relax during an assessment."""
    from dataclasses import replace

    from backend.arms.simulated import SimulatedArm
    from control_core.plant import PlantParams

    params = plant_params or PlantParams()
    if seed != params.seed:
        params = replace(params, seed=int(seed))
    arm = SimulatedArm(params, control_dt_s=1.0 / rate_hz, theta0_deg=theta0_deg, voluntary=voluntary)
    outcomes: list[SessionOutcome] = []
    host = LoopHost(
        arm,
        rate_hz=rate_hz,
        clock=VirtualClock(),
        controller_factory=default_controller_factory,
        heartbeat_required=False,
        on_outcome=outcomes.append,
        compiled=compiled,
    )
    pub = Publisher(host, None, None)
    pub.chunks = []
    host.begin()
    host.submit(LoadPlan(run_id, sequence, limits, controller_params, cmac_weights))
    host.run_periods(2)
    host.submit(Start())
    step = max(1, rate_hz // 2)  # well inside the ring's capacity between polls
    n_plan = host.plan.shape[0]
    budget = n_plan + 120 * rate_hz  # the plan, the approach and the stop hold, with margin
    done = 0
    while not outcomes and done < budget:
        host.run_periods(step)
        done += step
        pub.poll()
    host.run_periods(int(0.3 * rate_hz))  # the stop hold (vented rows belong to the run)
    pub.poll()
    pub.flush()
    host.finish()
    if not outcomes:
        raise RuntimeError(f"run {run_id} did not end within {budget} periods")
    return OfflineRun(outcomes[0], pub.chunks)
