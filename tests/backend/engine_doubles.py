"""Small local test doubles: a plan with the Sequence interface and readings helpers."""

from __future__ import annotations

import numpy as np

from backend.arms.base import ArmReading


class ArrayPlan:
    """A plan from explicit set-points (deg) at a fixed rate: the ``Sequence`` surface the engine uses."""

    def __init__(self, theta_deg, dt_s: float = 1e-3, speed_limit_deg_s: float = 60.0):
        self.theta = np.asarray(theta_deg, dtype=float)
        self.dt = dt_s
        self.speed_limit_deg_s = speed_limit_deg_s

    @classmethod
    def hold(cls, angle_deg: float, seconds: float, dt_s: float = 1e-3) -> ArrayPlan:
        return cls(np.full(int(round(seconds / dt_s)), angle_deg), dt_s)

    @classmethod
    def ramp(cls, a: float, b: float, seconds: float, dt_s: float = 1e-3) -> ArrayPlan:
        n = int(round(seconds / dt_s))
        s = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / (n - 1))
        return cls(a + (b - a) * s, dt_s)

    def sample(self, dt_s: float):
        n = self.theta.size
        t = np.arange(n) * self.dt
        tt = np.arange(0.0, t[-1] + 1e-12, dt_s)
        th = np.interp(tt, t, self.theta)
        d = np.gradient(th, dt_s) if th.size > 1 else np.zeros(1)
        dd = np.gradient(d, dt_s) if th.size > 1 else np.zeros(1)
        return tt, th, d, dd

    def validate(self, theta_min_deg, theta_max_deg, speed_limit_deg_s, accel_limit_deg_s2) -> None:
        if self.theta.min() < theta_min_deg or self.theta.max() > theta_max_deg:
            raise ValueError("block 0: set-point outside [theta_min_deg, theta_max_deg]")

    def segment_at(self, t: float):
        return (0, 0)


def reading(
    k: int,
    theta: float = 10.0,
    p1: float = 0.5,
    p2: float = 0.5,
    flags: int = 0,
    age: float = 0.0,
    dt: float = 1e-3,
) -> ArmReading:
    return ArmReading(k * dt, theta, 0.01, 0.01, p1, p2, flags, age)
