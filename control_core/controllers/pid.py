"""PID (eq. 27) with explicit dt: output limits that also bound the integral (no windup), derivative
on the measurement through a first-order filter (no kick on set-point steps), an optional set-point
rate (tracking a moving reference without differentiating it), bumpless switch from manual to
automatic, and the P, I, D parts exposed for logging. No clock anywhere: the caller passes ``dt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control_core._jit import inline_kernel, kernel
from control_core.errors import check_range

# packed gains
G_KP, G_KI, G_KD, G_LO, G_HI, G_DTAU = range(6)
# state
Q_I, Q_DF, Q_LAST, Q_INIT, Q_P, Q_D = range(6)


@kernel
def pid_step_k(
    q: np.ndarray, g: np.ndarray, setpoint: float, meas: float, dt: float, sp_rate: float, meas_rate: float
) -> float:
    """One PID step in place on state ``q``; returns the clamped output.

    ``sp_rate``: the set-point's rate (NaN: none, pure derivative on measurement); ``meas_rate``: an
    already filtered measurement rate (NaN: differentiate ``meas`` here through the first-order filter).
    """
    return pid_step_o(q, 0, g, 0, setpoint, meas, dt, sp_rate, meas_rate, 1.0)


@inline_kernel
def pid_step_o(
    q: np.ndarray,
    qo: int,
    g: np.ndarray,
    go: int,
    setpoint: float,
    meas: float,
    dt: float,
    sp_rate: float,
    meas_rate: float,
    ki_scale: float,
) -> float:
    """:func:`pid_step_k` with the state at ``q[qo:]`` and the gains at ``g[go:]`` (no views); the
    integral's gain times ``ki_scale`` this period (the integral holds ∫ki e dt, so a change is bumpless)."""
    e = setpoint - meas
    if q[qo + Q_INIT] == 0.0:
        q[qo + Q_LAST] = meas
        q[qo + Q_DF] = 0.0
        q[qo + Q_INIT] = 1.0
    raw_rate = (meas - q[qo + Q_LAST]) / dt
    q[qo + Q_LAST] = meas
    a = dt / (g[go + G_DTAU] + dt)
    q[qo + Q_DF] += a * (raw_rate - q[qo + Q_DF])
    if not math.isnan(meas_rate):
        q[qo + Q_DF] = meas_rate
    de = -q[qo + Q_DF] if math.isnan(sp_rate) else sp_rate - q[qo + Q_DF]
    p = g[go + G_KP] * e
    d = g[go + G_KD] * de
    i = q[qo + Q_I] + g[go + G_KI] * ki_scale * e * dt
    i = min(max(i, g[go + G_LO]), g[go + G_HI])
    q[qo + Q_I] = i
    q[qo + Q_P] = p
    q[qo + Q_D] = d
    return min(max(p + i + d, g[go + G_LO]), g[go + G_HI])


@dataclass(frozen=True)
class PIDGains:
    """kp [out/unit], ki [out/(unit·s)], kd [out·s/unit], output limits [out], d_filter_tau_s [s]."""

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    out_min: float = -math.inf
    out_max: float = math.inf
    d_filter_tau_s: float = 0.002

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            object.__setattr__(self, name, check_range(name, getattr(self, name), 0.0, 1e9))
        if math.isnan(self.out_min) or math.isnan(self.out_max) or self.out_min >= self.out_max:
            raise ValueError(f"output limits out_min={self.out_min} < out_max={self.out_max} are required")
        object.__setattr__(
            self, "d_filter_tau_s", check_range("d_filter_tau_s", self.d_filter_tau_s, 0.0, 10.0, "s")
        )

    def packed(self) -> np.ndarray:
        return np.array([self.kp, self.ki, self.kd, self.out_min, self.out_max, self.d_filter_tau_s])


class PID:
    """A PID controller with explicit state.

    >>> pid = PID(PIDGains(kp=2.0, ki=1.0, out_min=-1.0, out_max=1.0))
    >>> pid.step(setpoint=0.1, measurement=0.0, dt=0.01)
    0.201
    >>> [round(x, 3) + 0.0 for x in pid.components]
    [0.2, 0.001, 0.0]
    """

    def __init__(self, gains: PIDGains) -> None:
        self.gains = gains
        self._g = gains.packed()
        self._q = np.zeros(6)
        self.auto = True
        self.output = 0.0

    def reset(self) -> None:
        self._q[:] = 0.0
        self.output = 0.0

    @property
    def components(self) -> tuple[float, float, float]:
        """(P, I, D) parts of the last step."""
        return float(self._q[Q_P]), float(self._q[Q_I]), float(self._q[Q_D])

    def set_auto(self, enabled: bool, last_output: float | None = None) -> None:
        """Switch manual/automatic; entering automatic is bumpless: the integral takes up the output."""
        if enabled and not self.auto:
            out = self.output if last_output is None else last_output
            self._q[Q_I] = min(max(out, self.gains.out_min), self.gains.out_max)
            self._q[Q_INIT] = 0.0
        self.auto = enabled

    def step(
        self,
        setpoint: float,
        measurement: float,
        dt: float,
        setpoint_rate: float | None = None,
        manual_output: float | None = None,
    ) -> float:
        check_range("dt", dt, 1e-9, 10.0, "s")
        if not self.auto:
            self.output = float(manual_output if manual_output is not None else self.output)
            return self.output
        rate = math.nan if setpoint_rate is None else setpoint_rate
        self.output = float(pid_step_k(self._q, self._g, setpoint, measurement, dt, rate, math.nan))
        return self.output
