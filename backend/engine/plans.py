"""Turning a plan (a ``control_core.trajectories.Sequence``) into what the loop needs: validated samples."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.engine.types import PatientLimits
from control_core.trajectories import MAX_SEQUENCE_DURATION_S

#: Engineering acceleration cap for plans [deg/s^2] (the 2.6 Hz trapezoid of fig. 17a stays well below it).
ACCEL_CAP_DEG_S2 = 50_000.0
#: Longest plan the engine accepts [s]: the one limit that plan storage and preview apply too.
MAX_PLAN_S = MAX_SEQUENCE_DURATION_S


@dataclass(frozen=True)
class PreparedPlan:
    token: int
    run_id: str
    sequence: Any
    limits: PatientLimits
    samples: np.ndarray  # (n, 3) float64: theta_deg, dtheta_deg_s, ddtheta_deg_s2 at t = k*dt
    controller_params: Any
    cmac_weights: np.ndarray | None
    #: WDG-1's outage budget for this run (``backend.engine.outage.OutageBudget``), derived at plan load
    outage_budget: Any = None


def sample_plan(sequence: Any, dt_s: float) -> np.ndarray:
    """Samples of ``sequence`` every ``dt_s`` as an (n, 3) float64 array (theta, dtheta, ddtheta).

    A plan longer than :data:`MAX_PLAN_S` is refused before it is sampled."""
    duration = getattr(sequence, "duration_s", None)
    if isinstance(duration, int | float) and duration > MAX_PLAN_S:
        raise ValueError(f"plan duration {duration:.0f} s is above the maximum {MAX_PLAN_S:.0f} s")
    out = sequence.sample(dt_s)
    if isinstance(out, np.ndarray) and out.ndim == 2:
        arr = out[:, -3:] if out.shape[1] >= 3 else None
    elif hasattr(out, "theta_deg"):
        arr = np.column_stack([out.theta_deg, out.dtheta_deg_s, out.ddtheta_deg_s2])
    elif isinstance(out, tuple | list):
        parts = [np.asarray(p, dtype=float) for p in out]
        if len(parts) == 4:  # (t, theta, dtheta, ddtheta)
            parts = parts[1:]
        arr = np.column_stack(parts[:3]) if len(parts) >= 3 else None
    else:
        arr = None
    if arr is None:
        raise ValueError("sequence.sample(dt_s) must give theta, dtheta and ddtheta arrays")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if arr.shape[0] < 1:
        raise ValueError("plan is empty")
    if (arr.shape[0] - 1) * dt_s > MAX_PLAN_S * (1 + 1e-9):  # samples at t = 0, dt, ..., duration
        raise ValueError(
            f"plan duration {(arr.shape[0] - 1) * dt_s:.0f} s is above the maximum {MAX_PLAN_S:.0f} s"
        )
    if not np.isfinite(arr).all():
        raise ValueError("plan has non-finite set-points")
    return arr


def validate_plan(
    sequence: Any, limits: PatientLimits, samples: np.ndarray, device_range_deg: tuple[float, float]
) -> None:
    """Set-points outside the patient's range are refused, not clipped (LIM-2); speed within the plan limit."""
    lo, hi = device_range_deg
    if limits.theta_min_deg < lo or limits.theta_max_deg > hi:
        raise ValueError(
            f"limits [{limits.theta_min_deg:g}, {limits.theta_max_deg:g}] deg are outside the device range "
            f"[{lo:g}, {hi:g}] deg"
        )
    if hasattr(sequence, "validate"):
        sequence.validate(
            limits.theta_min_deg, limits.theta_max_deg, limits.speed_limit_deg_s, ACCEL_CAP_DEG_S2
        )
    th = samples[:, 0]
    tol = 1e-6
    if th.min() < limits.theta_min_deg - tol or th.max() > limits.theta_max_deg + tol:
        bad = int(np.argmax((th < limits.theta_min_deg - tol) | (th > limits.theta_max_deg + tol)))
        raise ValueError(
            f"set-point {th[bad]:.3f} deg at sample {bad} is outside the patient's range "
            f"[{limits.theta_min_deg:g}, {limits.theta_max_deg:g}] deg"
        )
    v = np.abs(samples[:, 1]).max()
    if v > limits.speed_limit_deg_s * (1 + 1e-6) + tol:
        raise ValueError(f"plan speed {v:.1f} deg/s is above speed_limit_deg_s={limits.speed_limit_deg_s:g}")
