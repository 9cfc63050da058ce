"""Clocks for the Python loop driver: the real monotonic clock (sleep, then a short spin) and a virtual one."""

from __future__ import annotations

import time


class RealClock:
    """CLOCK_MONOTONIC (the clock the compiled loop reads too). Absolute deadlines: sleep, then spin."""

    virtual = False

    def __init__(self, spin_ns: int = 150_000):
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, t_ns: int) -> None:
        rem = t_ns - time.monotonic_ns()
        if rem > self.spin_ns:
            time.sleep((rem - self.spin_ns) * 1e-9)
        while time.monotonic_ns() < t_ns:
            pass


class VirtualClock:
    """Time moves only when the loop sleeps to its next deadline: deterministic and faster than real time."""

    virtual = True

    def __init__(self, t0_ns: int = 1_000_000_000):
        self.t_ns = t0_ns
        self.jitter_ns: dict[int, int] = {}  # tests: period index -> extra lateness [ns]
        self._k = 0

    def now_ns(self) -> int:
        return self.t_ns

    def sleep_until(self, t_ns: int) -> None:
        self._k += 1
        extra = self.jitter_ns.get(self._k, 0)
        if t_ns + extra > self.t_ns:
            self.t_ns = t_ns + extra

    def advance(self, dt_ns: int) -> None:
        self.t_ns += dt_ns
