"""How much of the length sensors' noise reaches the muscle commands, and the differentiator bandwidth that
keeps it small.

The joint controller differentiates the measured contraction through a critically damped second-order
filter of bandwidth ``filter_hz`` (:class:`~control_core.controllers.joint.ControllerParams`) and feeds
the rate to the PID's derivative term. Above the loop's bandwidth the arm does not answer, so what the
sensor noise puts on the commands there is the open-loop noise gain of ``kp + kd · D(s)``: white noise
held for one camera sample, times that gain, high-passed at 5 Hz. Doubling the noise or ``kd`` doubles
the command's chatter, which wears valves and, above about 2 bar peak to peak, is a sustained oscillation
by the robustness benchmark's measure (``control_core.robustness``). A calibration measures the noise
(:func:`sensor_noise`); the scheduled controller then takes the widest bandwidth, up to the shipped
83 Hz, whose chatter stays within :data:`COMMAND_NOISE_BUDGET_BAR`.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
from scipy import signal

from control_core.errors import check_range

#: rms of a muscle command above 5 Hz that sensor noise may cause [bar]. The antagonistic pair doubles it
#: in P1 - P2, which the instability guard watches (it acts at a 1 bar envelope, CTL-1); 0.15 bar keeps
#: noise alone clear of the guard and of the benchmark's 2 bar peak-to-peak oscillation bound, and is
#: above the shipped arm's 0.11 bar, whose bandwidth stays as it is
COMMAND_NOISE_BUDGET_BAR = 0.15
FILTER_HZ_MAX = 83.0  # the shipped differentiator (ControllerParams.filter_hz)
FILTER_HZ_MIN = 50.0  # below this the filter's lag destabilises the shipped loop (35 Hz: a limit cycle)
HIGHPASS_HZ = 5.0
_N = 8192  # loop periods the noise gain is computed over (fixed seed: the same answer every time)


MAX_HOLD = 5  # loop periods a sensor's sample may be held (a 200 Hz sensor in a 1 kHz loop)


def _mad_std(x: np.ndarray) -> float:
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def _checked(values: np.ndarray) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or v.size < 20 * MAX_HOLD or not np.all(np.isfinite(v)):
        raise ValueError(f"the noise of a sensor needs at least {20 * MAX_HOLD} finite readings")
    return v


def sensor_noise(values: np.ndarray) -> float:
    """The noise of a sensor's readings while the arm holds still [their unit]: the robust spread of the
    second differences at a lag of :data:`MAX_HOLD` periods (two independent noise samples apart,
    however long each sample is held; a slow drift cancels), divided by √6 as for white noise."""
    v = _checked(values)
    lag = MAX_HOLD
    d2 = v[2 * lag :] - 2.0 * v[lag:-lag] + v[: -2 * lag]
    return _mad_std(d2) / math.sqrt(6.0)


def hold_periods(values: np.ndarray) -> float:
    """How many loop periods a sensor holds each sample (1: a fresh sample every period): readings per
    change of the reading (a held sample repeats exactly; a noisy one never does)."""
    v = _checked(values)
    changes = int(np.count_nonzero(np.diff(v)))
    return float(min(max(v.size / (changes + 1), 1.0), MAX_HOLD))


@cache
def _unit_noise(sample_hz: float, dt: float) -> np.ndarray:
    rng = np.random.default_rng(0)
    hold = max(1, int(round(1.0 / (sample_hz * dt))))
    return np.repeat(rng.standard_normal(_N // hold + 1), hold)[:_N]


def command_noise_bar(
    kp: float, kd: float, noise_m: float, filter_hz: float, sample_hz: float = 500.0, dt: float = 1e-3
) -> float:
    """rms above 5 Hz of the command that length noise of ``noise_m`` (per sample, held at ``sample_hz``)
    causes through ``kp`` [bar/m] and ``kd`` [bar·s/m] with the differentiator at ``filter_hz``."""
    check_range("filter_hz", filter_hz, 0.5, 500.0, "Hz")
    check_range("sample_hz", sample_hz, 1.0, 1e5, "Hz")
    n = _unit_noise(sample_hz, dt) * noise_m
    w = 2.0 * math.pi * filter_hz
    # the kernel's update, semi-implicit Euler: v += (w²(x - x_f) - 2 w v) dt, then x_f += v dt; the PID
    # reads the updated v (state [v, x_f]; the output is the next v, hence C = A's first row, D = B's)
    a = np.array([[1.0 - 2.0 * w * dt, -w * w * dt], [dt * (1.0 - 2.0 * w * dt), 1.0 - w * w * dt * dt]])
    b = np.array([[w * w * dt], [w * w * dt * dt]])
    sys = signal.StateSpace(a, b, a[:1, :], b[:1, :], dt=dt)
    rate = signal.dlsim(sys, n)[1]
    u = kp * n + kd * rate[:, 0]
    sos = signal.butter(2, HIGHPASS_HZ, btype="highpass", fs=1.0 / dt, output="sos")
    hp = signal.sosfilt(sos, u)[_N // 8 :]  # after the filters have settled
    return float(np.sqrt(np.mean(hp * hp)))


def differentiator_hz(
    kp: float,
    kd: float,
    noise_m: float,
    sample_hz: float = 500.0,
    budget_bar: float = COMMAND_NOISE_BUDGET_BAR,
) -> float:
    """The widest differentiator bandwidth in [:data:`FILTER_HZ_MIN`, :data:`FILTER_HZ_MAX`] whose
    command noise (:func:`command_noise_bar`) is within ``budget_bar`` (the narrowest if none is)."""
    if command_noise_bar(kp, kd, noise_m, FILTER_HZ_MAX, sample_hz) <= budget_bar:
        return FILTER_HZ_MAX
    lo, hi = FILTER_HZ_MIN, FILTER_HZ_MAX
    if command_noise_bar(kp, kd, noise_m, lo, sample_hz) > budget_bar:
        return lo
    for _ in range(12):  # the noise grows with the bandwidth: bisect to 0.02 Hz
        mid = 0.5 * (lo + hi)
        if command_noise_bar(kp, kd, noise_m, mid, sample_hz) <= budget_bar:
            lo = mid
        else:
            hi = mid
    return lo
