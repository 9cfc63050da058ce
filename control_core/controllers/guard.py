"""The instability guard (CTL-1): notice a developing limit cycle or runaway of the CMAC + PID loop and
make it safe, first without a jolt, then by a protective stop.

A controller going unstable through the valves' lag and the loop's delays shows first in its commands:
the antagonistic difference u = P1,cmd − P2,cmd swings at the loop's crossover frequency (5-20 Hz here,
well above any therapy motion), growing until the valves saturate and the commands alternate between 0
and the cap. The guard watches that band:

    A   = LP(|HP₂(u)|)          the envelope of the commands' band above ``hp_hz`` [bar]
    A_r = LP(|HP₂(θ_d)|)        the same of the reference [deg]: what a fast plan itself asks for
    limit = on_bar + ref_gain · A_r
    A > limit  for ``soften_s``          → level 1: learning frozen, feedback gains lowered to
                                           ``soft_gain`` of theirs over ``ramp_s`` (bumpless)
    A > limit  still ``trip_s`` after the onset → level 2: protective stop (vent)

HP₂ is a second-order high-pass (two first-order sections), LP a first-order low-pass of time constant
``env_s``. A fast plan's corners (a 2.6 Hz trapezoid) put real content into that band; the reference's own
share of it raises the limit, so the guard answers to what the plan does not explain. The onset is when A
first exceeds the limit; the timers restart once A has stayed below ``off_bar`` (scaled as the limit) for
``clear_s``. The margins, measured over the plant population and on plants far outside it, are in
docs/model.md ("Instability guard"). Every function takes ``dt`` explicitly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control_core._jit import inline_kernel, kernel
from control_core.errors import check_range

# guard state
(GS_X1, GS_Y1, GS_X2, GS_Y2, GS_ENV, GS_ON_T, GS_OFF_T, GS_LEVEL, GS_PEAK, GS_T, GS_INIT) = range(11)
GS_RX1, GS_RY1, GS_RX2, GS_RY2, GS_RENV = range(11, 16)
GUARD_STATE_LEN = 16
# packed settings
GP_HP, GP_ENV, GP_ON, GP_OFF, GP_SOFT_T, GP_TRIP_T, GP_CLEAR, GP_GAIN, GP_RAMP, GP_ENABLED = range(10)
GP_REF = 10
GUARD_PACKED_LEN = 11

LEVEL_OK, LEVEL_SOFTENED, LEVEL_TRIP = 0, 1, 2


@dataclass(frozen=True)
class GuardParams:
    """hp_hz: lower edge of the watched band [Hz]; env_s: envelope time constant [s]; on_bar / off_bar:
    envelope thresholds to act / to clear [bar]; soften_s: time above the threshold before softening [s];
    trip_s: time from the onset to the protective stop [s]; clear_s: time below off_bar that clears the
    onset [s]; soft_gain: the feedback gains' share once softened; ramp_s: time over which the gains move
    to it [s]; ref_gain: how much the reference's own band content raises the limit [bar/deg]; enabled:
    off only for experiments."""

    hp_hz: float = 5.0
    env_s: float = 0.04
    on_bar: float = 1.0
    off_bar: float = 0.5
    soften_s: float = 0.1
    trip_s: float = 0.45
    clear_s: float = 1.0
    soft_gain: float = 0.5
    ramp_s: float = 0.1
    ref_gain: float = 0.8
    enabled: bool = True

    def __post_init__(self) -> None:
        for name, lo, hi, unit in (
            ("hp_hz", 0.5, 100.0, "Hz"),
            ("env_s", 0.002, 1.0, "s"),
            ("on_bar", 0.01, 10.0, "bar"),
            ("soften_s", 0.0, 5.0, "s"),
            ("trip_s", 0.01, 10.0, "s"),
            ("clear_s", 0.01, 60.0, "s"),
            ("soft_gain", 0.05, 1.0, ""),
            ("ramp_s", 0.0, 5.0, "s"),
            ("ref_gain", 0.0, 100.0, "bar/deg"),
        ):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi, unit))
        object.__setattr__(self, "off_bar", check_range("off_bar", self.off_bar, 0.0, self.on_bar, "bar"))
        if self.trip_s <= self.soften_s:
            raise ValueError(f"trip_s={self.trip_s} must be longer than soften_s={self.soften_s}")

    def packed(self) -> np.ndarray:
        return np.array(
            [
                2.0 * math.pi * self.hp_hz,
                self.env_s,
                self.on_bar,
                self.off_bar,
                self.soften_s,
                self.trip_s,
                self.clear_s,
                self.soft_gain,
                self.ramp_s,
                1.0 if self.enabled else 0.0,
                self.ref_gain,
            ]
        )


@inline_kernel
def band_envelope_o(g: np.ndarray, o: int, x: float, a: float, k: float) -> float:
    """One step of LP(|HP₂(x)|) with its state at g[o:o+5] (x1, y1, x2, y2, envelope); ``a`` the high-pass
    factor 1/(1 + ω dt), ``k`` the envelope's dt/(τ + dt)."""
    # two first-order high-pass sections, y = a (y + x - x_prev) (backward Euler of s/(s + ω))
    y1 = a * (g[o + 1] + x - g[o])
    g[o] = x
    g[o + 1] = y1
    y2 = a * (g[o + 3] + y1 - g[o + 2])
    g[o + 2] = y1
    g[o + 3] = y2
    env = g[o + 4] + k * (abs(y2) - g[o + 4])
    g[o + 4] = env
    return env


@inline_kernel
def guard_step_o(
    g: np.ndarray, go: int, gp: np.ndarray, gpo: int, u: float, ref_deg: float, dt: float
) -> int:
    """One period of the guard on the antagonistic command difference ``u`` [bar] and the reference angle
    ``ref_deg`` [deg]; returns the level (``LEVEL_*``), which never falls back from ``LEVEL_TRIP``. State
    at ``g[go:]`` (zeros = fresh), settings at ``gp[gpo:]``."""
    if g[go + GS_LEVEL] >= LEVEL_TRIP:
        return LEVEL_TRIP
    g[go + GS_T] += dt
    if gp[gpo + GP_ENABLED] == 0.0 or math.isnan(u) or math.isnan(ref_deg):
        return int(g[go + GS_LEVEL])
    if g[go + GS_INIT] == 0.0:  # the filters start from the first values (no step into the band)
        g[go + GS_X1] = u
        g[go + GS_RX1] = ref_deg
        g[go + GS_INIT] = 1.0
    a = 1.0 / (1.0 + gp[gpo + GP_HP] * dt)
    k = dt / (gp[gpo + GP_ENV] + dt)
    env = band_envelope_o(g, go + GS_X1, u, a, k)
    env_ref = band_envelope_o(g, go + GS_RX1, ref_deg, a, k)
    scale = 1.0 + gp[gpo + GP_REF] * env_ref / gp[gpo + GP_ON]
    env = env / scale  # the commands' band content beyond what the reference explains, in units of on_bar
    if env > g[go + GS_PEAK]:
        g[go + GS_PEAK] = env
    if env > gp[gpo + GP_ON]:
        g[go + GS_ON_T] += dt
        g[go + GS_OFF_T] = 0.0
    elif g[go + GS_ON_T] > 0.0:
        # between the onset and the clear the onset's clock runs on: an oscillation that dips below
        # the threshold for a few cycles is the same oscillation
        g[go + GS_ON_T] += dt
        if env < gp[gpo + GP_OFF]:
            g[go + GS_OFF_T] += dt
            if g[go + GS_OFF_T] >= gp[gpo + GP_CLEAR]:
                g[go + GS_ON_T] = 0.0
                g[go + GS_OFF_T] = 0.0
    level = int(g[go + GS_LEVEL])
    if g[go + GS_ON_T] >= gp[gpo + GP_TRIP_T] and env > gp[gpo + GP_OFF]:
        level = LEVEL_TRIP
    elif g[go + GS_ON_T] >= gp[gpo + GP_SOFT_T] and level < LEVEL_SOFTENED:
        level = LEVEL_SOFTENED
    g[go + GS_LEVEL] = level
    return level


@kernel
def guard_run_k(
    g: np.ndarray, gp: np.ndarray, u: np.ndarray, ref: np.ndarray, dt: float, levels: np.ndarray
) -> None:
    """The guard over a recorded command difference ``u`` and reference ``ref`` (one value a period)."""
    for i in range(u.shape[0]):
        levels[i] = guard_step_o(g, 0, gp, 0, u[i], ref[i], dt)


def guard_levels(
    u_bar: np.ndarray, ref_deg: np.ndarray, dt_s: float, params: GuardParams | None = None
) -> np.ndarray:
    """Run the guard over a recorded antagonistic command difference [bar] and reference [deg]."""
    check_range("dt_s", dt_s, 1e-5, 0.1, "s")
    u = np.ascontiguousarray(u_bar, dtype=float)
    r = np.ascontiguousarray(ref_deg, dtype=float)
    if r.shape != u.shape:
        raise ValueError(f"ref_deg has shape {r.shape}, u_bar {u.shape}: one value each a period")
    out = np.zeros(u.shape[0], dtype=np.int64)
    guard_run_k(np.zeros(GUARD_STATE_LEN), (params or GuardParams()).packed(), u, r, dt_s, out)
    return out
