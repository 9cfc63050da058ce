"""Valve and pressure dynamics of each muscle.

Two models, each a parameter of the plant:

- ``proportional`` (default): the muscle pressure follows the commanded pressure, saturated to
  [0, supply], through a first-order lag ``tau_s`` (filling a 10 mm muscle through a proportional
  valve: tens of ms).
- ``onoff_pwm``: the paper's rig (MHE2 switching valves + MHJ10 fast valves): within each PWM period
  the inlet (or the exhaust) is open for a duty proportional to the pressure error, and the pressure
  moves towards supply (or towards 0) with the fill (exhaust) time constant.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from control_core._jit import inline_kernel
from control_core.errors import check_range

MODES = ("proportional", "onoff_pwm")


@dataclass(frozen=True)
class ValveParams:
    """mode: 'proportional' or 'onoff_pwm'. tau_s: lag [s]. supply_bar: supply pressure = saturation [bar].
    pwm_hz: PWM frequency [Hz]; fill_tau_s / exhaust_tau_s: time constants with the valve open [s];
    pwm_gain_per_bar: duty per bar of pressure error [1/bar]."""

    mode: str = "proportional"
    tau_s: float = 0.012
    supply_bar: float = 6.0
    pwm_hz: float = 100.0
    fill_tau_s: float = 0.02
    exhaust_tau_s: float = 0.015
    pwm_gain_per_bar: float = 2.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"valve mode={self.mode!r} is not one of {list(MODES)}")
        for name, lo, hi, unit in (
            ("tau_s", 1e-4, 1.0, "s"),
            ("supply_bar", 0.1, 10.0, "bar"),
            ("pwm_hz", 1.0, 1000.0, "Hz"),
            ("fill_tau_s", 1e-4, 1.0, "s"),
            ("exhaust_tau_s", 1e-4, 1.0, "s"),
            ("pwm_gain_per_bar", 0.01, 100.0, "1/bar"),
        ):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi, unit))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


V_MODE, V_TAU, V_SUPPLY, V_PWM_HZ, V_FILL, V_EXH, V_GAIN = range(7)
VALVE_PACKED_LEN = 7


def pack_valves(v: ValveParams) -> np.ndarray:
    out = np.zeros(VALVE_PACKED_LEN)
    out[V_MODE] = MODES.index(v.mode)
    out[V_TAU], out[V_SUPPLY], out[V_PWM_HZ] = v.tau_s, v.supply_bar, v.pwm_hz
    out[V_FILL], out[V_EXH], out[V_GAIN] = v.fill_tau_s, v.exhaust_tau_s, v.pwm_gain_per_bar
    return out


@inline_kernel
def valve_update_o(
    p: float, p_cmd: float, t: float, dt: float, a: np.ndarray, o: int, lag_factor: float
) -> float:
    """Pressure after ``dt`` [bar] given the present pressure and the command (clamped here), with the
    valve parameters at ``a[o:]`` (an offset, not a view: see ``inline_kernel``).

    ``lag_factor``: exp(-dt/tau) precomputed by the caller (negative: compute it here)."""
    supply = a[o + V_SUPPLY]
    cmd = min(max(p_cmd, 0.0), supply)
    if a[o + V_MODE] == 0.0:
        e = lag_factor if lag_factor >= 0.0 else math.exp(-dt / a[o + V_TAU])
        return cmd + (p - cmd) * e
    # PWM: duty from the error, sampled at the start of each PWM period (phase from t).
    period = 1.0 / a[o + V_PWM_HZ]
    phase = (t % period) / period
    duty = a[o + V_GAIN] * (cmd - p)
    if duty > 0.0 and phase < min(duty, 1.0):
        return supply + (p - supply) * math.exp(-dt / a[o + V_FILL])
    if duty < 0.0 and phase < min(-duty, 1.0):
        return p * math.exp(-dt / a[o + V_EXH])
    return p
