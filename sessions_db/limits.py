"""The device's hard engineering caps and the check that every clinician-set limit passes when stored (LIM-4).

The API accepts a wider *plausible* range (so that a value above a cap reaches this check, is refused with
a message naming the field and is audited) and this module refuses anything outside the caps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from control_core.trajectories import MAX_SEQUENCE_DURATION_S

# Engineering caps of the device (hardware and risk file). Units in the names.
THETA_MIN_CAP_DEG = -10.0
THETA_MAX_CAP_DEG = 60.0
SPEED_CAP_DEG_S = 120.0
PRESSURE_CAP_BAR = 6.0
# Smallest sensible values for a patient cap (a zero speed or pressure cap would make every plan useless).
SPEED_MIN_DEG_S = 1.0
PRESSURE_MIN_BAR = 0.1
MIN_RANGE_DEG = 1.0

# The API's plausibility bounds: outside these a value is a typing error (pydantic answers 422), inside
# them but beyond a cap it is a clinical decision the device cannot honour (refused and audited).
PLAUSIBLE_ANGLE_DEG = 180.0
PLAUSIBLE_SPEED_DEG_S = 1000.0
PLAUSIBLE_PRESSURE_BAR = 20.0


class LimitRefused(ValueError):
    """A clinician-set limit beyond the device's engineering caps (LIM-4)."""

    def __init__(self, field: str, value: float, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.value = value
        self.message = message


@dataclass(frozen=True)
class Limits:
    theta_min_deg: float
    theta_max_deg: float
    speed_limit_deg_s: float
    p_max_bar: float


def check_limits(limits: Limits) -> Limits:
    """Raise :class:`LimitRefused` naming the first field outside the engineering caps."""
    checks = (
        ("theta_min_deg", limits.theta_min_deg, THETA_MIN_CAP_DEG, THETA_MAX_CAP_DEG, "deg"),
        ("theta_max_deg", limits.theta_max_deg, THETA_MIN_CAP_DEG, THETA_MAX_CAP_DEG, "deg"),
        ("speed_limit_deg_s", limits.speed_limit_deg_s, SPEED_MIN_DEG_S, SPEED_CAP_DEG_S, "deg/s"),
        ("p_max_bar", limits.p_max_bar, PRESSURE_MIN_BAR, PRESSURE_CAP_BAR, "bar"),
    )
    for name, value, lo, hi, unit in checks:
        if not math.isfinite(value) or value < lo or value > hi:
            raise LimitRefused(
                name,
                value,
                f"{name}={value:g} is outside the device's engineering cap [{lo:g}, {hi:g}] {unit}",
            )
    if limits.theta_max_deg - limits.theta_min_deg < MIN_RANGE_DEG:
        raise LimitRefused(
            "theta_max_deg",
            limits.theta_max_deg,
            f"theta_max_deg={limits.theta_max_deg:g} must exceed theta_min_deg={limits.theta_min_deg:g} "
            f"by at least {MIN_RANGE_DEG:g} deg",
        )
    return limits


# Plans: a bound on the angular acceleration of the reference and on the total duration of one session
# (the engine's limit: a plan that can be stored can be run).
ACCEL_LIMIT_DEG_S2 = 2000.0
MAX_PLAN_DURATION_S = MAX_SEQUENCE_DURATION_S
