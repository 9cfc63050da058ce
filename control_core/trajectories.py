"""Reference trajectories for the elbow: blocks, sequences and the paper's experiments (§5.1-5.2).

Units      angles in deg, speeds in deg/s, accelerations in deg/s^2, times in s (seconds from the block or
           sequence start). These cross the REST/plan boundary, so they stay in degrees here.
Rest       every block starts and ends at rest (zero velocity); `Sequence` inserts speed-limited cosine
           ramps wherever one block ends at another angle than the next one starts.
Outside    evaluating before t = 0 gives the start values, after the end the end values, both with zero
           derivatives.
Wire       `Block.to_dict()` / `block_from_dict()` and `Sequence.to_dict()` / `sequence_from_dict()` are the
           plan format used by the API and the plan storage: strict (unknown kinds, unknown or missing
           fields and wrong types are refused) and round-trip exact.

Every block is compiled once (in ``__post_init__``) into a table of primitive segments for one repetition
(hold, cosine blend, convex ease-out, clipped cosine); evaluation is a ``searchsorted`` into that table,
so all shapes share one vectorised evaluator and one analytic peak-speed formula.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np

from control_core.errors import check_int, check_range

__all__ = [
    "ANGLE_LIMIT_DEG",
    "BLOCK_KINDS",
    "CONVEX_PEAK_SPEED_FACTOR",
    "MAX_SEQUENCE_DURATION_S",
    "MAX_SPEED_LIMIT_DEG_S",
    "MIN_RAMP_S",
    "Block",
    "Convex",
    "Hold",
    "RangeExtension",
    "SampledTrajectory",
    "SaturatedSinusoid",
    "Sequence",
    "Sinusoid",
    "SteppedSquare",
    "Trapezoid",
    "block_from_dict",
    "cosine_ramp_duration_s",
    "paper_trajectories",
    "sequence_from_dict",
]

ANGLE_LIMIT_DEG = 180.0  # any angle field; the patient/device range is enforced by Sequence.validate
MAX_SPEED_LIMIT_DEG_S = 600.0
#: Longest plan the platform stores and runs [s]: one therapy session. The engine holds a run's samples in
#: memory (3 float64 per control period), so storage, preview and the engine all refuse a longer plan.
MAX_SEQUENCE_DURATION_S = 3600.0
MAX_REPETITIONS = 1000
MAX_CYCLES = 1000
MIN_RAMP_S = 0.1  # shortest speed-limited ramp: keeps the acceleration of tiny moves bounded
RANGE_EXTENSION_HOLD_FRACTION = 0.25  # plateau share of each range-extension cycle (not a wire field)

# Primitive segment shapes. Each maps u in [0, 1] to s(u) in [0, 1] with s'(0) = s'(1) = 0
# (except the clipped cosine, whose velocity steps at the plateau edges when the gain is > 1).
_HOLD, _COS, _CONVEX, _CLIPCOS = 0, 1, 2, 3

# The convex rise is the Beta(2, 4) CDF s(u) = 1 - (1 - u)^4 (1 + 4u): s'(u) = 20 u (1 - u)^3 starts at
# zero (a smooth onset), peaks early at u = 1/4 and then eases into the plateau (concave down for
# u > 1/4), which is the paper's "convex" shape: fast, then gently reaching the target.
CONVEX_PEAK_SPEED_FACTOR = 20.0 * 0.25 * 0.75**3  # max s'(u) = 2.109375
_CONVEX_PEAK_ACCEL_FACTOR = 20.0  # max |s''(u)|, at u = 0

_EPS_DEG = 1e-9  # angles closer than this are "the same angle" (no ramp needed)


class _Segments(NamedTuple):
    t0_s: np.ndarray
    dur_s: np.ndarray
    a_deg: np.ndarray
    b_deg: np.ndarray
    shape: np.ndarray
    gain: np.ndarray
    rep_duration_s: float


def _compile(segs: list[tuple[float, float, float, int, float]]) -> _Segments:
    """Segments (duration_s, from_deg, to_deg, shape, gain) -> lookup table."""
    # sub-nanosecond pieces (e.g. a 1e-300 s hold) carry no motion and would underflow d**2 below
    segs = [s for s in segs if s[0] > 1e-9]
    if not segs:
        raise ValueError("the block has zero duration")
    dur = np.array([s[0] for s in segs], dtype=float)
    t0 = np.concatenate(([0.0], np.cumsum(dur)[:-1]))
    return _Segments(
        t0_s=t0,
        dur_s=dur,
        a_deg=np.array([s[1] for s in segs], dtype=float),
        b_deg=np.array([s[2] for s in segs], dtype=float),
        shape=np.array([s[3] for s in segs], dtype=np.int8),
        gain=np.array([s[4] for s in segs], dtype=float),
        rep_duration_s=float(dur.sum()),
    )


def _eval_segments(tab: _Segments, repetitions: int, t: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float)
    total = tab.rep_duration_s * repetitions
    inside = (t >= 0.0) & (t <= total)
    tc = np.clip(t, 0.0, total)
    rep = np.clip(np.floor(tc / tab.rep_duration_s), 0, repetitions - 1)
    tau = tc - rep * tab.rep_duration_s
    i = np.clip(np.searchsorted(tab.t0_s, tau, side="right") - 1, 0, len(tab.dur_s) - 1)
    d = tab.dur_s[i]
    u = np.clip((tau - tab.t0_s[i]) / d, 0.0, 1.0)
    shape, g = tab.shape[i], tab.gain[i]
    delta = tab.b_deg[i] - tab.a_deg[i]

    pu = np.pi * u
    c, s_ = np.cos(pu), np.sin(pu)
    # cosine blend
    s_cos, ds_cos, dds_cos = 0.5 * (1.0 - c), 0.5 * np.pi * s_, 0.5 * np.pi**2 * c
    # convex ease-out (Beta(2, 4) CDF)
    w = 1.0 - u
    s_cvx, ds_cvx, dds_cvx = 1.0 - w**4 * (1.0 + 4.0 * u), 20.0 * u * w**3, 20.0 * w**2 * (1.0 - 4.0 * u)
    # clipped cosine: linear part of g * (-cos), flat where it saturates
    z = -g * c
    lin = np.abs(z) <= 1.0
    s_clp = 0.5 * (1.0 + np.clip(z, -1.0, 1.0))
    ds_clp = np.where(lin, g * ds_cos, 0.0)
    dds_clp = np.where(lin, g * dds_cos, 0.0)

    sel = [shape == _COS, shape == _CONVEX, shape == _CLIPCOS]
    s = np.select(sel, [s_cos, s_cvx, s_clp], 0.0)
    ds = np.select(sel, [ds_cos, ds_cvx, ds_clp], 0.0)
    dds = np.select(sel, [dds_cos, dds_cvx, dds_clp], 0.0)

    theta = tab.a_deg[i] + delta * s
    dtheta = np.where(inside, delta * ds / d, 0.0)
    ddtheta = np.where(inside, delta * dds / d**2, 0.0)
    return theta, dtheta, ddtheta


def _peak_speed(tab: _Segments) -> float:
    k = np.select(
        [tab.shape == _COS, tab.shape == _CONVEX, tab.shape == _CLIPCOS],
        [0.5 * np.pi, CONVEX_PEAK_SPEED_FACTOR, 0.5 * np.pi * tab.gain],
        0.0,
    )
    return float(np.max(k * np.abs(tab.b_deg - tab.a_deg) / tab.dur_s))


def _peak_accel(tab: _Segments) -> float:
    delta = np.abs(tab.b_deg - tab.a_deg)
    # a clipped cosine with gain > 1 steps its velocity at the plateau edges: unbounded acceleration
    if np.any((tab.shape == _CLIPCOS) & (tab.gain > 1.0) & (delta > 0.0)):
        return math.inf
    k = np.select(
        [tab.shape == _COS, tab.shape == _CONVEX, tab.shape == _CLIPCOS],
        [0.5 * np.pi**2, _CONVEX_PEAK_ACCEL_FACTOR, 0.5 * np.pi**2],
        0.0,
    )
    return float(np.max(k * delta / tab.dur_s**2))


def cosine_ramp_duration_s(delta_deg: float, speed_limit_deg_s: float) -> float:
    """Duration of a cosine blend over ``delta_deg`` whose peak speed is ``speed_limit_deg_s``.

    Peak speed of a cosine blend = pi * |delta| / (2 T). Moves shorter than ``MIN_RAMP_S`` are stretched to
    it (their peak speed is then below the limit) so tiny steps do not demand huge accelerations.
    """
    return max(math.pi * abs(delta_deg) / (2.0 * speed_limit_deg_s), MIN_RAMP_S)


# ----------------------------------------------------------------------------------------------- validation


def _angle(name: str, value: float) -> float:
    return check_range(name, value, -ANGLE_LIMIT_DEG, ANGLE_LIMIT_DEG, "deg")


def _positive(name: str, value: float, hi: float, unit: str) -> float:
    v = check_range(name, value, 0.0, hi, unit)
    if v <= 0.0:
        raise ValueError(f"{name}={value!r} is outside the allowed range (0, {hi:g}] {unit}")
    return v


def _ordered(lo_name: str, lo: float, hi_name: str, hi: float) -> None:
    if not hi > lo:
        raise ValueError(f"{hi_name}={hi:g} must be greater than {lo_name}={lo:g} deg")


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _fmt(x: float) -> str:
    return f"{x:.4g}"


# ---------------------------------------------------------------------------------------------------- blocks


class _TotalDuration:
    """``block.duration_s``: total duration including repetitions [s].

    A non-data descriptor, so that `Hold`, whose wire field is also called ``duration_s``, stores its
    field in the instance and that field wins (a hold has one repetition, so both agree).
    """

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        if obj is None:
            return self
        return obj._tab.rep_duration_s * obj.repetitions


class Block:
    """Shared behaviour of every trajectory block (the concrete blocks are frozen dataclasses).

    Concrete blocks define ``kind``, their fields (ending with ``repetitions`` and ``speed_limit_deg_s``),
    ``_check()`` (field validation), ``_segments()`` (one repetition) and ``_extremes()`` (which fields
    set the angle range, for validation messages).
    """

    kind: ClassVar[str]
    repetitions: int
    speed_limit_deg_s: float
    _tab: _Segments

    def __post_init__(self) -> None:
        # normalise numbers (int -> float for float fields) so equality and to_dict are exact; anything
        # else is left for the range checks below, which name the field and its allowed range
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if f.type == "float" and _is_number(v):
                object.__setattr__(self, f.name, float(v))
            elif f.type == "tuple[float, ...]":
                if not isinstance(v, list | tuple) or not all(_is_number(x) for x in v):
                    raise ValueError(f"{f.name}={v!r} must be a list of numbers")
                object.__setattr__(self, f.name, tuple(float(x) for x in v))
        object.__setattr__(
            self, "repetitions", check_int("repetitions", self.repetitions, 1, MAX_REPETITIONS)
        )
        _positive("speed_limit_deg_s", self.speed_limit_deg_s, MAX_SPEED_LIMIT_DEG_S, "deg/s")
        self._check()
        tab = _compile(self._segments())
        object.__setattr__(self, "_tab", tab)
        peak = _peak_speed(tab)
        if peak > self.speed_limit_deg_s * (1.0 + 1e-9):
            raise ValueError(self._too_fast_message(peak))

    # -- to be provided by the blocks
    def _check(self) -> None:
        raise NotImplementedError

    def _segments(self) -> list[tuple[float, float, float, int, float]]:
        raise NotImplementedError

    def _extremes(self) -> list[tuple[str, float]]:
        raise NotImplementedError

    def _too_fast_message(self, peak: float) -> str:
        return (
            f"speed_limit_deg_s={_fmt(self.speed_limit_deg_s)} is below this {self.kind}'s peak speed "
            f"{_fmt(peak)} deg/s; raise speed_limit_deg_s (at most {MAX_SPEED_LIMIT_DEG_S:g}) or slow the block down"
        )

    # -- public API
    duration_s = _TotalDuration()

    @property
    def repetition_duration_s(self) -> float:
        """Duration of one repetition [s]."""
        return self._tab.rep_duration_s

    @property
    def start_deg(self) -> float:
        """Angle at t = 0 [deg]."""
        return float(self._tab.a_deg[0])

    @property
    def end_deg(self) -> float:
        """Angle at the end [deg]."""
        return float(self._tab.b_deg[-1])

    def evaluate(self, t_s: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(theta_deg, dtheta_deg_s, ddtheta_deg_s2) at ``t_s`` (seconds from the block start, any shape)."""
        return _eval_segments(self._tab, self.repetitions, t_s)

    def peak_speed_deg_s(self) -> float:
        """Largest |dtheta| over the block [deg/s], analytic (closed form per segment)."""
        return _peak_speed(self._tab)

    def peak_accel_deg_s2(self) -> float:
        """Largest |ddtheta| [deg/s^2]; ``inf`` where the velocity steps (saturated sinusoid, gain > 1)."""
        return _peak_accel(self._tab)

    def range_deg(self) -> tuple[float, float]:
        """(min, max) angle reached [deg] (all primitive shapes are monotone between their end points)."""
        # the fields count too: a level equal to low_deg with hold_s = 0 leaves no segment in the table
        ends = np.concatenate((self._tab.a_deg, self._tab.b_deg, [v for _, v in self._extremes()]))
        return float(ends.min()), float(ends.max())

    def to_dict(self) -> dict[str, Any]:
        """Wire form: {"kind": ..., every field}; tuples become lists."""
        d: dict[str, Any] = {"kind": self.kind}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            d[f.name] = list(v) if isinstance(v, tuple) else v
        return d


def _check_cycles(name: str, value: int) -> int:
    return check_int(name, value, 1, MAX_CYCLES)


def _half_cycles(low: float, high: float, frequency_hz: float, cycles: int, shape: int, gain: float):
    half = 0.5 / frequency_hz
    out = []
    for _ in range(cycles):
        out += [(half, low, high, shape, gain), (half, high, low, shape, gain)]
    return out


@dataclass(frozen=True)
class Sinusoid(Block):
    """theta = center - A cos(2 pi f t): starts at the trough at rest (fig. 10-12).

    center_deg       [-180, 180] deg
    amplitude_deg    [0, 180] deg
    frequency_hz     [0.001, 10] Hz
    cycles           [1, 1000] full periods per repetition
    repetitions      [1, 1000]
    speed_limit_deg_s (0, 600] deg/s, default 200; peak speed 2 pi f A must not exceed it
    """

    kind: ClassVar[str] = "sinusoid"
    center_deg: float
    amplitude_deg: float
    frequency_hz: float
    cycles: int = 1
    repetitions: int = 1
    speed_limit_deg_s: float = 200.0

    def _check(self) -> None:
        _angle("center_deg", self.center_deg)
        check_range("amplitude_deg", self.amplitude_deg, 0.0, ANGLE_LIMIT_DEG, "deg")
        check_range("frequency_hz", self.frequency_hz, 1e-3, 10.0, "Hz")
        object.__setattr__(self, "cycles", _check_cycles("cycles", self.cycles))

    def _segments(self):
        # each half period of a sinusoid is exactly a cosine blend between trough and crest
        c, a = self.center_deg, self.amplitude_deg
        return _half_cycles(c - a, c + a, self.frequency_hz, self.cycles, _COS, 1.0)

    def _extremes(self):
        return [
            ("center_deg - amplitude_deg", self.center_deg - self.amplitude_deg),
            ("center_deg + amplitude_deg", self.center_deg + self.amplitude_deg),
        ]


@dataclass(frozen=True)
class SaturatedSinusoid(Block):
    """theta = mid + half * clip(g * (-cos 2 pi f t), -1, 1): point-to-point with plateaus (fig. 13, 14).

    low_deg, high_deg [-180, 180] deg, high > low
    frequency_hz     [0.001, 10] Hz
    cycles           [1, 1000]
    saturation       [1, 100] clip gain g (1 = plain sinusoid). For g > 1 the velocity steps at the
                     plateau edges (the paper's shape); peak speed pi f g (high - low)
    repetitions      [1, 1000]
    speed_limit_deg_s (0, 600] deg/s, default 200
    """

    kind: ClassVar[str] = "saturated_sinusoid"
    low_deg: float
    high_deg: float
    frequency_hz: float
    cycles: int = 1
    saturation: float = 2.0
    repetitions: int = 1
    speed_limit_deg_s: float = 200.0

    def _check(self) -> None:
        _angle("low_deg", self.low_deg)
        _angle("high_deg", self.high_deg)
        _ordered("low_deg", self.low_deg, "high_deg", self.high_deg)
        check_range("frequency_hz", self.frequency_hz, 1e-3, 10.0, "Hz")
        object.__setattr__(self, "cycles", _check_cycles("cycles", self.cycles))
        check_range("saturation", self.saturation, 1.0, 100.0)

    def _segments(self):
        return _half_cycles(
            self.low_deg, self.high_deg, self.frequency_hz, self.cycles, _CLIPCOS, self.saturation
        )

    def _extremes(self):
        return [("low_deg", self.low_deg), ("high_deg", self.high_deg)]


@dataclass(frozen=True)
class Trapezoid(Block):
    """Per period 1/f: cosine ramp up, hold high, cosine ramp down, hold low (fig. 17a).

    low_deg, high_deg [-180, 180] deg, high > low
    frequency_hz     [0.001, 10] Hz
    cycles           [1, 1000]
    ramp_fraction    [0.01, 0.5] of the period per ramp; the two holds share the rest equally
    repetitions      [1, 1000]
    speed_limit_deg_s (0, 600] deg/s, default 450 (fig. 17a, 2.6 Hz 3.2-25 deg, needs ~360)
    Peak speed pi (high - low) / (2 T_ramp), T_ramp = ramp_fraction / f.
    """

    kind: ClassVar[str] = "trapezoid"
    low_deg: float
    high_deg: float
    frequency_hz: float
    cycles: int = 1
    ramp_fraction: float = 0.25
    repetitions: int = 1
    speed_limit_deg_s: float = 450.0

    def _check(self) -> None:
        _angle("low_deg", self.low_deg)
        _angle("high_deg", self.high_deg)
        _ordered("low_deg", self.low_deg, "high_deg", self.high_deg)
        check_range("frequency_hz", self.frequency_hz, 1e-3, 10.0, "Hz")
        object.__setattr__(self, "cycles", _check_cycles("cycles", self.cycles))
        check_range("ramp_fraction", self.ramp_fraction, 0.01, 0.5)

    def _segments(self):
        period = 1.0 / self.frequency_hz
        ramp = self.ramp_fraction * period
        hold = 0.5 * (period - 2.0 * ramp)
        lo, hi = self.low_deg, self.high_deg
        one = [
            (ramp, lo, hi, _COS, 1.0),
            (hold, hi, hi, _HOLD, 1.0),
            (ramp, hi, lo, _COS, 1.0),
            (hold, lo, lo, _HOLD, 1.0),
        ]
        return one * self.cycles

    def _extremes(self):
        return [("low_deg", self.low_deg), ("high_deg", self.high_deg)]


@dataclass(frozen=True)
class SteppedSquare(Block):
    """For each level: ramp low -> level, hold, ramp back, hold at low (fig. 17b, amplitude ~20 deg).

    low_deg          [-180, 180] deg
    levels_deg       1..100 angles in [-180, 180] deg
    hold_s           [0, 3600] s at each level and after each return to low
    repetitions      [1, 1000]
    speed_limit_deg_s (0, 600] deg/s, default 60. Ramps are cosine blends that peak exactly at the speed
                     limit (moves shorter than MIN_RAMP_S = 0.1 s are stretched to it)
    """

    kind: ClassVar[str] = "stepped_square"
    low_deg: float
    levels_deg: tuple[float, ...]
    hold_s: float = 2.0
    repetitions: int = 1
    speed_limit_deg_s: float = 60.0

    def _check(self) -> None:
        _angle("low_deg", self.low_deg)
        if not 1 <= len(self.levels_deg) <= 100:
            raise ValueError(f"levels_deg has {len(self.levels_deg)} levels; allowed 1 to 100")
        for i, v in enumerate(self.levels_deg):
            _angle(f"levels_deg[{i}]", v)
        check_range("hold_s", self.hold_s, 0.0, 3600.0, "s")
        if self.hold_s < 1e-3 and all(abs(v - self.low_deg) < _EPS_DEG for v in self.levels_deg):
            raise ValueError(
                "levels_deg all equal low_deg and hold_s < 0.001 s: the block would have zero duration"
            )

    def _segments(self):
        lo, v, h = self.low_deg, self.speed_limit_deg_s, self.hold_s
        out = []
        for lvl in self.levels_deg:
            r = cosine_ramp_duration_s(lvl - lo, v) if abs(lvl - lo) >= _EPS_DEG else 0.0
            out += [
                (r, lo, lvl, _COS, 1.0),
                (h, lvl, lvl, _HOLD, 1.0),
                (r, lvl, lo, _COS, 1.0),
                (h, lo, lo, _HOLD, 1.0),
            ]
        return out

    def _extremes(self):
        return [("low_deg", self.low_deg)] + [(f"levels_deg[{i}]", v) for i, v in enumerate(self.levels_deg)]


def _convex_move_s(period_s: float, hold_fraction: float) -> float:
    # per cycle: rise, hold high (hold_fraction), return, hold low (hold_fraction)
    return 0.5 * (1.0 - 2.0 * hold_fraction) * period_s


def _check_convex_period(period_s: float, hold_fraction: float, delta_deg: float, v: float) -> None:
    move = _convex_move_s(period_s, hold_fraction)
    need = CONVEX_PEAK_SPEED_FACTOR * delta_deg / v
    if move < need * (1.0 - 1e-12):
        min_period = 2.0 * need / (1.0 - 2.0 * hold_fraction)
        raise ValueError(
            f"period_s={period_s:g} is too short: a {delta_deg:.4g} deg convex move needs at least {need:.4g} s at "
            f"speed_limit_deg_s={v:g} (peak speed {CONVEX_PEAK_SPEED_FACTOR:.4f} x amplitude / move time), "
            f"so period_s must be >= {min_period:.4g} s with hold_fraction={hold_fraction:g}"
        )


@dataclass(frozen=True)
class Convex(Block):
    """Speed-limited convex cycles (fig. 17c low frequency, 17d high frequency).

    Per cycle: convex rise low -> high (smooth onset, fast, easing into the plateau: Beta(2, 4) CDF),
    hold high, the mirrored return high -> low (fast leave, easing into low), hold low. The rise and the
    return each take (1 - 2 hold_fraction) period_s / 2; each hold takes hold_fraction period_s.
    Peak speed 2.109 (high - low) / move time.

    low_deg, high_deg [-180, 180] deg, high > low
    period_s         [0.1, 3600] s; too short for the rise at the speed limit -> ValueError naming period_s
    cycles           [1, 1000]
    hold_fraction    [0, 0.45] of the period at each plateau
    repetitions      [1, 1000]
    speed_limit_deg_s (0, 600] deg/s, default 60
    """

    kind: ClassVar[str] = "convex"
    low_deg: float
    high_deg: float
    period_s: float
    cycles: int = 1
    hold_fraction: float = 0.25
    repetitions: int = 1
    speed_limit_deg_s: float = 60.0

    def _check(self) -> None:
        _angle("low_deg", self.low_deg)
        _angle("high_deg", self.high_deg)
        _ordered("low_deg", self.low_deg, "high_deg", self.high_deg)
        check_range("period_s", self.period_s, 0.1, 3600.0, "s")
        object.__setattr__(self, "cycles", _check_cycles("cycles", self.cycles))
        check_range("hold_fraction", self.hold_fraction, 0.0, 0.45)
        _check_convex_period(
            self.period_s, self.hold_fraction, self.high_deg - self.low_deg, self.speed_limit_deg_s
        )

    def _segments(self):
        move = _convex_move_s(self.period_s, self.hold_fraction)
        hold = self.hold_fraction * self.period_s
        lo, hi = self.low_deg, self.high_deg
        one = [
            (move, lo, hi, _CONVEX, 1.0),
            (hold, hi, hi, _HOLD, 1.0),
            (move, hi, lo, _CONVEX, 1.0),
            (hold, lo, lo, _HOLD, 1.0),
        ]
        return one * self.cycles

    def _extremes(self):
        return [("low_deg", self.low_deg), ("high_deg", self.high_deg)]


@dataclass(frozen=True)
class RangeExtension(Block):
    """Progressive range extension (§5.2 (3): first 0.2 -> 16 deg, then 16 -> 19 deg).

    cycles_per_step convex cycles low <-> base_high, a convex move low -> base_high, cycles_per_step convex
    cycles base_high <-> extended_high, and a convex return base_high -> low. Every move has the same
    duration, (1 - 2 x 0.25) period_s / 2, and plateaus take 0.25 period_s (RANGE_EXTENSION_HOLD_FRACTION).

    low_deg < base_high_deg < extended_high_deg, each [-180, 180] deg
    period_s         [0.1, 3600] s; too short for the largest move at the speed limit -> ValueError
    cycles_per_step  [1, 1000]
    repetitions      [1, 1000]
    speed_limit_deg_s (0, 600] deg/s, default 60
    """

    kind: ClassVar[str] = "range_extension"
    low_deg: float
    base_high_deg: float
    extended_high_deg: float
    period_s: float
    cycles_per_step: int = 3
    repetitions: int = 1
    speed_limit_deg_s: float = 60.0

    def _check(self) -> None:
        _angle("low_deg", self.low_deg)
        _angle("base_high_deg", self.base_high_deg)
        _angle("extended_high_deg", self.extended_high_deg)
        _ordered("low_deg", self.low_deg, "base_high_deg", self.base_high_deg)
        _ordered("base_high_deg", self.base_high_deg, "extended_high_deg", self.extended_high_deg)
        check_range("period_s", self.period_s, 0.1, 3600.0, "s")
        object.__setattr__(self, "cycles_per_step", _check_cycles("cycles_per_step", self.cycles_per_step))
        delta = max(self.base_high_deg - self.low_deg, self.extended_high_deg - self.base_high_deg)
        _check_convex_period(self.period_s, RANGE_EXTENSION_HOLD_FRACTION, delta, self.speed_limit_deg_s)

    def _segments(self):
        h = RANGE_EXTENSION_HOLD_FRACTION
        move, hold = _convex_move_s(self.period_s, h), h * self.period_s
        lo, b, e = self.low_deg, self.base_high_deg, self.extended_high_deg

        def cycle(x, y):
            return [
                (move, x, y, _CONVEX, 1.0),
                (hold, y, y, _HOLD, 1.0),
                (move, y, x, _CONVEX, 1.0),
                (hold, x, x, _HOLD, 1.0),
            ]

        n = self.cycles_per_step
        return (
            cycle(lo, b) * n + [(move, lo, b, _CONVEX, 1.0)] + cycle(b, e) * n + [(move, b, lo, _CONVEX, 1.0)]
        )

    def _extremes(self):
        return [
            ("low_deg", self.low_deg),
            ("base_high_deg", self.base_high_deg),
            ("extended_high_deg", self.extended_high_deg),
        ]


@dataclass(frozen=True)
class Hold(Block):
    """Rest at one angle.

    angle_deg        [-180, 180] deg
    duration_s       [0.001, 3600] s (the whole block: ``block.duration_s`` is this field)
    repetitions      must be 1 (lengthen duration_s instead: a repeated rest is just a longer rest)
    speed_limit_deg_s (0, 600] deg/s, default 60; sets the speed of the Sequence ramps next to the hold
    """

    kind: ClassVar[str] = "hold"
    angle_deg: float
    duration_s: float = field()  # explicit: otherwise the inherited descriptor would count as a default
    repetitions: int = 1
    speed_limit_deg_s: float = 60.0

    def _check(self) -> None:
        _angle("angle_deg", self.angle_deg)
        check_range("duration_s", self.duration_s, 1e-3, 3600.0, "s")
        if self.repetitions != 1:
            raise ValueError(
                f"repetitions={self.repetitions} must be 1 for a hold (lengthen duration_s instead)"
            )

    def _segments(self):
        return [(self.duration_s, self.angle_deg, self.angle_deg, _HOLD, 1.0)]

    def _extremes(self):
        return [("angle_deg", self.angle_deg)]


BLOCK_KINDS: dict[str, type[Block]] = {
    c.kind: c for c in (Sinusoid, SaturatedSinusoid, Trapezoid, SteppedSquare, Convex, RangeExtension, Hold)
}


# ------------------------------------------------------------------------------------------------ wire format


def block_from_dict(d: Any) -> Block:
    """Build a block from its wire dict {"kind": ..., fields...}; strict (ValueError on anything unexpected)."""
    if not isinstance(d, dict):
        raise ValueError(f"a block must be a JSON object, got {type(d).__name__}")
    kind = d.get("kind")
    if not isinstance(kind, str) or kind not in BLOCK_KINDS:
        raise ValueError(f"kind={kind!r} is not a block kind; allowed: {', '.join(sorted(BLOCK_KINDS))}")
    cls = BLOCK_KINDS[kind]
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(d) - set(fields) - {"kind"})
    if unknown:
        raise ValueError(f"{kind}: unknown field(s) {', '.join(unknown)}; allowed: {', '.join(fields)}")
    required = [n for n, f in fields.items() if f.default is dataclasses.MISSING]
    missing = [n for n in required if n not in d]
    if missing:
        raise ValueError(f"{kind}: missing field(s) {', '.join(missing)}")
    kwargs: dict[str, Any] = {}
    for name, value in d.items():
        if name == "kind":
            continue
        typ = fields[name].type
        if typ == "int":
            ok = isinstance(value, int) and not isinstance(value, bool)
            expected = "a whole number"
        elif typ == "float":
            ok = _is_number(value)
            expected = "a number"
        else:  # tuple[float, ...]
            ok = isinstance(value, list | tuple) and all(_is_number(x) for x in value)
            expected = "a list of numbers"
            value = tuple(value) if ok else value
        if not ok:
            raise ValueError(f"{kind}: {name}={value!r} must be {expected}")
        kwargs[name] = value
    return cls(**kwargs)


# -------------------------------------------------------------------------------------------------- sequences


@dataclass(frozen=True)
class SampledTrajectory:
    """A sampled plan (read-only arrays, one entry per sample).

    t_s              s from the sequence start, uniform step
    theta_deg, dtheta_deg_s, ddtheta_deg_s2   reference and its derivatives
    block_index      index into Sequence.blocks (ramps count as the following block)
    repetition       0-based repetition within that block (0 on ramps)
    """

    t_s: np.ndarray
    theta_deg: np.ndarray
    dtheta_deg_s: np.ndarray
    ddtheta_deg_s2: np.ndarray
    block_index: np.ndarray
    repetition: np.ndarray

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            getattr(self, f.name).setflags(write=False)


class _Item(NamedTuple):
    tab: _Segments
    repetitions: int
    block_index: int
    is_ramp: bool
    speed_limit_deg_s: float


@dataclass(frozen=True)
class Sequence:
    """Blocks played in order, joined by cosine ramps where angles differ.

    blocks           1..1000 blocks (a list is accepted and stored as a tuple)
    start_deg        None, or [-180, 180] deg: where the arm is when the plan starts; a ramp leads from it
                     to the first block (at the first block's speed limit)
    Ramps between blocks run at the lower of the two adjacent speed limits (cosine blend, peak speed =
    that limit, at least MIN_RAMP_S long). Times are seconds from the sequence start.
    """

    blocks: tuple[Block, ...]
    start_deg: float | None = None
    _items: tuple[_Item, ...] = field(init=False, repr=False, compare=False)
    _starts_s: np.ndarray = field(init=False, repr=False, compare=False)
    _duration_s: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.blocks, list | tuple):
            raise ValueError(f"blocks must be a list of blocks, got {type(self.blocks).__name__}")
        blocks = tuple(self.blocks)
        if not 1 <= len(blocks) <= 1000:
            raise ValueError(f"blocks has {len(blocks)} entries; allowed 1 to 1000")
        for i, b in enumerate(blocks):
            if not isinstance(b, Block):
                raise ValueError(f"blocks[{i}] is a {type(b).__name__}, not a trajectory block")
        object.__setattr__(self, "blocks", blocks)
        if self.start_deg is not None:
            object.__setattr__(self, "start_deg", _angle("start_deg", self.start_deg))

        items: list[_Item] = []
        prev_end, prev_v = self.start_deg, math.inf
        for i, b in enumerate(blocks):
            if prev_end is not None and abs(b.start_deg - prev_end) >= _EPS_DEG:
                v = min(prev_v, b.speed_limit_deg_s)
                ramp = _compile(
                    [(cosine_ramp_duration_s(b.start_deg - prev_end, v), prev_end, b.start_deg, _COS, 1.0)]
                )
                items.append(_Item(ramp, 1, i, True, v))
            items.append(_Item(b._tab, b.repetitions, i, False, b.speed_limit_deg_s))
            prev_end, prev_v = b.end_deg, b.speed_limit_deg_s
        durs = np.array([it.tab.rep_duration_s * it.repetitions for it in items])
        object.__setattr__(self, "_items", tuple(items))
        object.__setattr__(self, "_starts_s", np.concatenate(([0.0], np.cumsum(durs)[:-1])))
        object.__setattr__(self, "_duration_s", float(durs.sum()))

    @property
    def duration_s(self) -> float:
        """Total duration including ramps [s]."""
        return self._duration_s

    @property
    def first_angle_deg(self) -> float:
        """Angle at t = 0 [deg] (start_deg when given, else the first block's start)."""
        return float(self._items[0].tab.a_deg[0])

    @property
    def end_deg(self) -> float:
        """Angle at the end [deg]."""
        return self.blocks[-1].end_deg

    def _item_index(self, t: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self._starts_s, t, side="right") - 1, 0, len(self._items) - 1)

    def evaluate(self, t_s: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(theta_deg, dtheta_deg_s, ddtheta_deg_s2) at ``t_s`` (seconds from the sequence start, any shape)."""
        t = np.asarray(t_s, dtype=float)
        flat = t.ravel()
        idx = self._item_index(flat)
        out = [np.empty_like(flat) for _ in range(3)]
        for k in np.unique(idx):
            m = idx == k
            it = self._items[k]
            for o, r in zip(
                out, _eval_segments(it.tab, it.repetitions, flat[m] - self._starts_s[k]), strict=True
            ):
                o[m] = r
        th, dth, ddth = (o.reshape(t.shape) for o in out)
        return th, dth, ddth

    def _locate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = self._item_index(t)
        block = np.array([it.block_index for it in self._items])[idx]
        rep_dur = np.array([it.tab.rep_duration_s for it in self._items])[idx]
        reps = np.array([0 if it.is_ramp else it.repetitions - 1 for it in self._items])[idx]
        rep = np.clip(np.floor((t - self._starts_s[idx]) / rep_dur), 0, reps).astype(np.int64)
        return block.astype(np.int64), rep

    def segment_at(self, t_s: float) -> tuple[int, int]:
        """(block_index, repetition) playing at ``t_s`` for the live display; ramps count as the next block.

        :meth:`_locate`'s rule for one time, in plain Python: the live status reads call this, and numpy's
        per-call overhead on one value cost ~50 µs of a read (tested against ``_locate``)."""
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be a finite time in seconds, got {t_s!r}")
        starts = self._starts_s
        k = min(max(bisect.bisect_right(starts, t) - 1, 0), len(self._items) - 1)
        it = self._items[k]
        reps = 0 if it.is_ramp else it.repetitions - 1
        rep = min(max(math.floor((t - float(starts[k])) / it.tab.rep_duration_s), 0), reps)
        return int(it.block_index), int(rep)

    def sample(self, dt_s: float) -> SampledTrajectory:
        """Sample the whole plan on a uniform grid t = 0, dt_s, ... <= duration_s (dt_s in (0, 10] s)."""
        dt = _positive("dt_s", dt_s, 10.0, "s")
        n = int(math.floor(self._duration_s / dt + 1e-9)) + 1
        if n > 20_000_000:
            raise ValueError(
                f"dt_s={dt_s!r} gives {n} samples for {self._duration_s:.1f} s; at most 20000000"
            )
        t = np.arange(n) * dt
        th, dth, ddth = self.evaluate(t)
        b, r = self._locate(t)
        return SampledTrajectory(t, th, dth, ddth, b, r)

    def range_deg(self) -> tuple[float, float]:
        """(min, max) angle over the whole plan including ramps [deg] (ramps only join block ends)."""
        ranges = [b.range_deg() for b in self.blocks]
        lo, hi = min(r[0] for r in ranges), max(r[1] for r in ranges)
        if self.start_deg is not None:
            lo, hi = min(lo, self.start_deg), max(hi, self.start_deg)
        return lo, hi

    def peak_speed_deg_s(self) -> float:
        """Largest |dtheta| over the plan including ramps [deg/s]."""
        return max(_peak_speed(it.tab) for it in self._items)

    def validate(
        self,
        theta_min_deg: float,
        theta_max_deg: float,
        speed_limit_deg_s: float,
        accel_limit_deg_s2: float | None = None,
    ) -> None:
        """Refuse (ValueError naming block index, kind and field) a plan that leaves the patient's limits.

        theta_min_deg < theta_max_deg   allowed angle range [deg]; set-points outside are refused, never clipped
        speed_limit_deg_s               (0, 600] deg/s, checked against every block's and ramp's peak speed
        accel_limit_deg_s2              None (unchecked) or > 0 deg/s^2, against analytic peak accelerations
        """
        lo = _angle("theta_min_deg", theta_min_deg)
        hi = _angle("theta_max_deg", theta_max_deg)
        _ordered("theta_min_deg", lo, "theta_max_deg", hi)
        vmax = _positive("speed_limit_deg_s", speed_limit_deg_s, MAX_SPEED_LIMIT_DEG_S, "deg/s")
        amax = None
        if accel_limit_deg_s2 is not None:
            amax = _positive("accel_limit_deg_s2", accel_limit_deg_s2, 1e7, "deg/s^2")
        rng = f"the allowed angle range [{lo:g}, {hi:g}] deg"
        if self.start_deg is not None and not lo <= self.start_deg <= hi:
            raise ValueError(f"start_deg={self.start_deg:g} is outside {rng}")
        for it in self._items:
            b = self.blocks[it.block_index]
            where = f"{'ramp into ' if it.is_ramp else ''}block {it.block_index} ({b.kind})"
            if not it.is_ramp:
                for label, value in b._extremes():
                    if not lo <= value <= hi:
                        raise ValueError(f"{where}: {label}={value:g} is outside {rng}")
            peak = _peak_speed(it.tab)
            if peak > vmax * (1.0 + 1e-9):
                hint = (
                    "ramps run at the lower speed_limit_deg_s of the two blocks they join"
                    if it.is_ramp
                    else f"block speed_limit_deg_s={it.speed_limit_deg_s:g}"
                )
                raise ValueError(
                    f"{where}: peak speed {_fmt(peak)} deg/s exceeds the speed limit {vmax:g} deg/s ({hint})"
                )
            if amax is not None:
                acc = _peak_accel(it.tab)
                if acc > amax * (1.0 + 1e-9):
                    why = (
                        " (its velocity steps at the plateau edges: use saturation=1 or a trapezoid)"
                        if math.isinf(acc)
                        else ""
                    )
                    raise ValueError(
                        f"{where}: peak acceleration {_fmt(acc)} deg/s^2 exceeds the acceleration limit {amax:g} deg/s^2{why}"
                    )

    def to_dict(self) -> dict[str, Any]:
        """Wire form: {"blocks": [block dicts], "start_deg": float | None}."""
        return {"blocks": [b.to_dict() for b in self.blocks], "start_deg": self.start_deg}


def sequence_from_dict(d: Any) -> Sequence:
    """Inverse of `Sequence.to_dict`; strict (ValueError on unknown or missing keys, wrong types)."""
    if not isinstance(d, dict):
        raise ValueError(f"a sequence must be a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - {"blocks", "start_deg"})
    if unknown:
        raise ValueError(f"sequence: unknown field(s) {', '.join(unknown)}; allowed: blocks, start_deg")
    if "blocks" not in d:
        raise ValueError("sequence: missing field blocks")
    blocks = d["blocks"]
    if not isinstance(blocks, list | tuple):
        raise ValueError(f"sequence: blocks={blocks!r} must be a list of blocks")
    start = d.get("start_deg")
    if start is not None and not _is_number(start):
        raise ValueError(f"sequence: start_deg={start!r} must be a number or null")
    parsed = []
    for i, bd in enumerate(blocks):
        try:
            parsed.append(block_from_dict(bd))
        except ValueError as e:
            raise ValueError(f"blocks[{i}]: {e}") from None
    return Sequence(tuple(parsed), start_deg=start)


# ------------------------------------------------------------------------------------------ paper experiments


def paper_trajectories() -> dict[str, Sequence]:
    """Named plans reproducing Chi et al. 2021 §5.2 (fig. 17); each starts and ends with a 1 s rest.

    fig17a_trapezoid       2.6 Hz, 3.2 -> 25 deg, 26 cycles (10 s; peak speed ~360 deg/s)
    fig17b_stepped_square  from 3 deg to 8, 12, 16, 20, 24 deg, 2 s holds, 60 deg/s ramps
    fig17c_convex_low      0.2 -> 16 deg, period 9 s, 3 cycles
    fig17d_convex_high     0.2 -> 16 deg, period 3.5 s, 6 cycles
    range_extension        3 cycles 0.2 <-> 16 deg, then 3 cycles 16 <-> 19 deg, period 9 s
    All validate against the device range [-10, 60] deg at 600 deg/s.
    """

    def rested(angle: float, block: Block) -> Sequence:
        return Sequence((Hold(angle, 1.0), block, Hold(angle, 1.0)))

    return {
        "fig17a_trapezoid": rested(3.2, Trapezoid(3.2, 25.0, 2.6, cycles=26, ramp_fraction=0.25)),
        "fig17b_stepped_square": rested(3.0, SteppedSquare(3.0, (8.0, 12.0, 16.0, 20.0, 24.0), hold_s=2.0)),
        "fig17c_convex_low": rested(0.2, Convex(0.2, 16.0, 9.0, cycles=3, hold_fraction=0.25)),
        "fig17d_convex_high": rested(0.2, Convex(0.2, 16.0, 3.5, cycles=6, hold_fraction=0.25)),
        "range_extension": rested(0.2, RangeExtension(0.2, 16.0, 19.0, 9.0, cycles_per_step=3)),
    }
