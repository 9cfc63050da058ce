"""The outage budget (WDG-1): how long the loop may pause before the arm is made safe.

During a loop outage (no period runs) the valves keep the last command. How far the arm can get in an
outage of length ``t`` follows from the arm's physics and the patient's limits (docs/safety.md, "WDG-1:
the outage budget")::

    d(t) = v_max t + a_max g(t),   g(t) = t^2/2 - tau t + tau^2 (1 - exp(-t/tau))

- ``v_max``: the fastest the arm may move without the speed limit stopping it (LIM-3: the patient's
  speed limit plus its margin) [deg/s];
- ``a_max``: the largest change of the arm's angular acceleration the muscles' pressures can make
  (one muscle from vented to the pressure cap, the other from the cap to vented, the worst joint angle),
  from the plant model [deg/s^2];
- ``tau``: the valves' time constant [s]: a held command moves the pressures towards it along
  ``1 - exp(-t/tau)``, so the torque change builds up with that lag (``g``).

The default budget is the largest ``t`` with ``d(t)`` at most ``OUTAGE_BOUND_DEG`` (and at most the
patient's range margin), below the configured cap. Commanded pressures are clamped to the patient's
``P_max`` before they reach the valves (LIM-1), so a held command never raises a pressure above it,
however long it holds.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: The worst-case excursion beyond the set-point path an outage may cause [deg].
OUTAGE_BOUND_DEG = 1.0
#: The configurable cap on the budget [ms]: its default and its bound. The bound stays below the device's
#: own 50 ms watchdog (WDG-2), so the host trips before the device vents by itself.
OUTAGE_CAP_DEFAULT_MS = 20.0
OUTAGE_CAP_MIN_MS = 2.0
OUTAGE_CAP_MAX_MS = 45.0


@dataclass(frozen=True)
class OutageBudget:
    """A derived outage budget. budget_s: the budget [s]; bound_s: the physics' own (before the cap) [s];
    cap_s: the configured cap [s]; v_max_deg_s: the arm's fastest speed without a LIM-3 stop [deg/s];
    a_max_deg_s2: the largest acceleration change the pressures can make [deg/s^2]; tau_s: the valves'
    time constant [s]; bound_deg: the excursion allowed [deg]; excursion_deg: d(budget) [deg]."""

    budget_s: float
    bound_s: float
    cap_s: float
    v_max_deg_s: float
    a_max_deg_s2: float
    tau_s: float
    bound_deg: float
    excursion_deg: float

    def as_dict(self) -> dict[str, float]:
        return {
            "budget_ms": self.budget_s * 1e3,
            "physics_ms": self.bound_s * 1e3,
            "cap_ms": self.cap_s * 1e3,
            "v_max_deg_s": self.v_max_deg_s,
            "a_max_deg_s2": self.a_max_deg_s2,
            "valve_tau_ms": self.tau_s * 1e3,
            "bound_deg": self.bound_deg,
            "excursion_deg": self.excursion_deg,
        }


def excursion_deg(t_s: float, v_max_deg_s: float, a_max_deg_s2: float, tau_s: float) -> float:
    """d(t): the farthest the arm can travel while one command holds for ``t_s`` [deg]."""
    if t_s <= 0.0:
        return 0.0
    x = t_s / tau_s
    # g(t) = tau^2 (x^2/2 - x + 1 - e^-x); for small x the series avoids cancellation (x^3/6 - x^4/24 ...)
    if x < 1e-3:
        g = tau_s * tau_s * (x**3 / 6.0 - x**4 / 24.0)
    else:
        g = tau_s * tau_s * (0.5 * x * x - x + 1.0 - math.exp(-x))
    return v_max_deg_s * t_s + a_max_deg_s2 * g


@functools.lru_cache(maxsize=64)
def _a_max_cached(plant: Any, p_cap_bar: float) -> float:
    return _a_max(plant, p_cap_bar)


def _a_max(plant: Any, p_cap_bar: float) -> float:
    from control_core.plant import dynamics

    e = plant.elbow
    n = 4 + e.biceps.order + e.triceps.order
    p = min(max(p_cap_bar, 0.0), plant.valves.supply_bar)
    best = 0.0
    for th in np.linspace(e.theta_min_deg, e.theta_max_deg, 71):
        x = np.zeros(n)
        x[0] = math.radians(float(th))
        acc = []
        for p1, p2 in ((p, 0.0), (0.0, p), (p, p), (0.0, 0.0)):
            x[2], x[3] = p1, p2
            acc.append(float(dynamics(0.0, x, np.array([p1, p2]), plant)[1]))
        best = max(best, max(acc) - min(acc))
    return math.degrees(best)


def max_acceleration_change_deg_s2(plant: Any, p_cap_bar: float) -> float:
    """a_max: the largest change of the arm's angular acceleration that the pressures (each within
    [0, ``p_cap_bar``]) can make at any joint angle of ``plant`` (a ``control_core.plant.PlantParams``),
    from its joint equation at rest [deg/s^2]."""
    try:
        return _a_max_cached(plant, round(float(p_cap_bar), 6))
    except TypeError:  # an unhashable parameter set: computed each time
        return _a_max(plant, float(p_cap_bar))


def derive_budget(
    *,
    v_max_deg_s: float,
    a_max_deg_s2: float,
    tau_s: float,
    cap_s: float,
    bound_deg: float = OUTAGE_BOUND_DEG,
) -> OutageBudget:
    """The largest outage with ``d(t) <= bound_deg``, at most ``cap_s`` (bisection on the monotone d)."""
    if not (v_max_deg_s >= 0 and a_max_deg_s2 >= 0 and tau_s > 0 and cap_s > 0 and bound_deg > 0):
        raise ValueError(
            f"outage budget inputs out of range: v_max={v_max_deg_s!r} deg/s, a_max={a_max_deg_s2!r} "
            f"deg/s^2, tau={tau_s!r} s, cap={cap_s!r} s, bound={bound_deg!r} deg"
        )
    hi = 1.0
    if excursion_deg(hi, v_max_deg_s, a_max_deg_s2, tau_s) <= bound_deg:
        t = hi
    else:
        lo = 0.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if excursion_deg(mid, v_max_deg_s, a_max_deg_s2, tau_s) <= bound_deg:
                lo = mid
            else:
                hi = mid
        t = lo
    budget = min(t, cap_s)
    return OutageBudget(
        budget_s=budget,
        bound_s=t,
        cap_s=cap_s,
        v_max_deg_s=v_max_deg_s,
        a_max_deg_s2=a_max_deg_s2,
        tau_s=tau_s,
        bound_deg=bound_deg,
        excursion_deg=excursion_deg(budget, v_max_deg_s, a_max_deg_s2, tau_s),
    )


def budget_for(
    plant: Any,
    *,
    speed_limit_deg_s: float,
    speed_margin_deg_s: float,
    p_max_bar: float,
    angle_margin_deg: float,
    cap_s: float,
) -> OutageBudget:
    """The outage budget of a run: the arm's ``plant`` (``PlantParams``; None: the default model), the
    patient's speed limit and its LIM-3 margin, the patient's pressure cap and range margin (LIM-2)."""
    if plant is None:
        from control_core.plant import PlantParams

        plant = PlantParams()
    return derive_budget(
        v_max_deg_s=speed_limit_deg_s + speed_margin_deg_s,
        a_max_deg_s2=max_acceleration_change_deg_s2(plant, p_max_bar),
        tau_s=float(plant.valves.tau_s),
        cap_s=cap_s,
        bound_deg=min(OUTAGE_BOUND_DEG, angle_margin_deg),
    )


def plain_words(outage_ms: float, budget_ms: float) -> str:
    """A therapist's words for a WDG-1 trip: what happened and what to do."""
    return (
        f"the computer paused the control loop for {outage_ms:.0f} ms (the arm tolerates "
        f"{budget_ms:.0f} ms); the arm was made safe; close other programs or use the dedicated station; "
        "re-arm to continue"
    )
