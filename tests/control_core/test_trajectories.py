"""control_core.trajectories: shapes, analytic speeds, Sequence joins, validation and the wire format."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from control_core.trajectories import (
    BLOCK_KINDS,
    CONVEX_PEAK_SPEED_FACTOR,
    MIN_RAMP_S,
    Convex,
    Hold,
    RangeExtension,
    SaturatedSinusoid,
    Sequence,
    Sinusoid,
    SteppedSquare,
    Trapezoid,
    block_from_dict,
    paper_trajectories,
    sequence_from_dict,
)

EXAMPLES = {
    "sinusoid": Sinusoid(20.0, 10.0, 0.5, cycles=2, repetitions=2),
    "saturated_sinusoid": SaturatedSinusoid(2.5, 40.0, 0.5, cycles=2, saturation=2.0),
    "saturated_sinusoid_g1": SaturatedSinusoid(0.0, 20.0, 0.5, cycles=1, saturation=1.0),
    "trapezoid": Trapezoid(3.2, 25.0, 2.6, cycles=3, ramp_fraction=0.25, repetitions=2),
    "stepped_square": SteppedSquare(3.0, (8.0, 12.0, 2.0), hold_s=0.5),
    "convex": Convex(0.2, 16.0, 4.0, cycles=2, hold_fraction=0.2),
    "range_extension": RangeExtension(0.2, 16.0, 19.0, 6.0, cycles_per_step=2),
    "hold": Hold(5.0, 1.5),
}


def fd(y: np.ndarray, dt: float) -> np.ndarray:
    return np.gradient(y, dt)


# ---------------------------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("name", EXAMPLES)
def test_block_starts_and_ends_at_rest_and_holds_outside(name: str) -> None:
    b = EXAMPLES[name]
    th, dth, ddth = b.evaluate(np.array([-1.0, 0.0, b.duration_s, b.duration_s + 2.0]))
    assert th[0] == pytest.approx(b.start_deg) and th[1] == pytest.approx(b.start_deg)
    assert th[2] == pytest.approx(b.end_deg) and th[3] == pytest.approx(b.end_deg)
    assert np.allclose(dth, 0.0, atol=1e-9)
    assert ddth[0] == 0.0 and ddth[3] == 0.0


@pytest.mark.parametrize(
    ("block", "duration"),
    [
        (Sinusoid(0.0, 10.0, 0.5, cycles=3, repetitions=2), 12.0),
        (SaturatedSinusoid(0.0, 10.0, 2.0, cycles=4), 2.0),
        (Trapezoid(3.2, 25.0, 2.6, cycles=10), 10 / 2.6),
        # ramp 3 -> 8 deg at 60 deg/s: pi * 5 / 120 s, twice, plus two 2 s holds
        (SteppedSquare(3.0, (8.0,), hold_s=2.0), 2 * math.pi * 5 / 120 + 4.0),
        (Convex(0.2, 16.0, 9.0, cycles=3, repetitions=2), 54.0),
        # 2 steps x 3 cycles x 10 s, plus the move up to 16 and the final return, 2.5 s each
        (RangeExtension(0.2, 16.0, 19.0, 10.0, cycles_per_step=3), 65.0),
        (Hold(1.0, 2.5), 2.5),
    ],
)
def test_durations_by_hand(block, duration: float) -> None:
    assert block.duration_s == pytest.approx(duration, rel=1e-12)


def test_sinusoid_values() -> None:
    b = Sinusoid(20.0, 10.0, 0.5)  # period 2 s
    th, dth, ddth = b.evaluate(np.array([0.0, 0.5, 1.0, 1.5, 2.0]))
    assert np.allclose(th, [10.0, 20.0, 30.0, 20.0, 10.0])
    assert dth[1] == pytest.approx(2 * math.pi * 0.5 * 10.0)
    assert ddth[2] == pytest.approx(-((2 * math.pi * 0.5) ** 2) * 10.0)
    assert b.peak_speed_deg_s() == pytest.approx(2 * math.pi * 0.5 * 10.0)
    assert b.range_deg() == (10.0, 30.0)


def test_saturated_sinusoid_plateaus_and_g1_is_a_sinusoid() -> None:
    b = SaturatedSinusoid(0.0, 20.0, 1.0, saturation=2.0)
    # g (-cos) >= 1 for |2 pi t - pi| <= pi/3: plateau at high over t in [1/3, 2/3]
    th, dth, _ = b.evaluate(np.array([0.0, 0.1, 0.4, 0.5, 0.6, 0.9]))
    assert np.allclose(th[[0, 1, 5]], 0.0) and np.allclose(th[2:5], 20.0)
    assert np.allclose(dth[[0, 2, 3, 4]], 0.0)
    assert b.peak_speed_deg_s() == pytest.approx(math.pi * 1.0 * 2.0 * 20.0)
    assert b.peak_accel_deg_s2() == math.inf  # velocity steps at the plateau edges
    t = np.linspace(0, 2, 101)
    plain = SaturatedSinusoid(0.0, 20.0, 0.5, saturation=1.0).evaluate(t)
    ref = Sinusoid(10.0, 10.0, 0.5).evaluate(t)
    for a, r in zip(plain, ref, strict=True):
        assert np.allclose(a, r, atol=1e-9)


def test_trapezoid_shape() -> None:
    b = Trapezoid(3.2, 25.0, 2.6, ramp_fraction=0.25)
    period = 1 / 2.6
    ramp = 0.25 * period
    th, dth, _ = b.evaluate(np.array([ramp, 0.5 * period, period - 0.05 * period]))
    assert np.allclose(th, [25.0, 25.0, 3.2])
    assert np.allclose(dth, 0.0, atol=1e-9)
    assert b.peak_speed_deg_s() == pytest.approx(math.pi * 21.8 / (2 * ramp))


def test_stepped_square_ramps_peak_at_the_speed_limit_and_holds() -> None:
    b = SteppedSquare(3.0, (8.0, 24.0), hold_s=1.0, speed_limit_deg_s=40.0)
    r1 = math.pi * 5.0 / 80.0  # cosine blend peaking at 40 deg/s
    th, _, _ = b.evaluate(np.array([r1 + 0.5, 2 * r1 + 1.5]))
    assert np.allclose(th, [8.0, 3.0])
    assert b.peak_speed_deg_s() == pytest.approx(40.0)
    t = np.linspace(0, b.duration_s, 200_001)
    assert np.max(np.abs(b.evaluate(t)[1])) == pytest.approx(40.0, rel=1e-6)


def test_stepped_square_tiny_steps_are_stretched_to_the_minimum_ramp() -> None:
    b = SteppedSquare(0.0, (0.5,), hold_s=0.0, speed_limit_deg_s=60.0)
    assert b.duration_s == pytest.approx(2 * MIN_RAMP_S)
    assert b.peak_speed_deg_s() == pytest.approx(math.pi * 0.5 / (2 * MIN_RAMP_S))


def test_convex_rise_is_monotone_fast_then_easing() -> None:
    b = Convex(0.0, 10.0, 4.0, hold_fraction=0.25)  # rise over the first 1 s
    t = np.linspace(0.0, 1.0, 10_001)
    th, dth, ddth = b.evaluate(t)
    assert np.all(np.diff(th) >= 0) and th[-1] == pytest.approx(10.0)
    assert t[np.argmax(dth)] == pytest.approx(0.25, abs=1e-3)  # speed peaks in the first quarter
    assert np.all(ddth[t > 0.26] <= 1e-9)  # concave down afterwards: easing into the plateau
    assert th[np.searchsorted(t, 0.5)] > 7.5  # well past the midpoint at half time (convex, not S-shaped)
    assert b.peak_speed_deg_s() == pytest.approx(CONVEX_PEAK_SPEED_FACTOR * 10.0 / 1.0)
    # mirrored return: fast leave, easing into low
    th2, _, _ = b.evaluate(np.array([2.5, 3.0]))
    assert th2[0] < 2.5 and th2[1] == pytest.approx(0.0)


def test_range_extension_visits_both_ranges_in_order() -> None:
    b = RangeExtension(0.2, 16.0, 19.0, 8.0, cycles_per_step=2)
    t = np.linspace(0, b.duration_s, 50_001)
    th, _, _ = b.evaluate(t)
    first = t < 2 * 8.0
    assert th[first].min() == pytest.approx(0.2) and th[first].max() == pytest.approx(16.0)
    second = (t > 2 * 8.0 + 2.0) & (t < b.duration_s - 2.0)
    assert th[second].min() == pytest.approx(16.0) and th[second].max() == pytest.approx(19.0)
    assert b.end_deg == 0.2 and b.range_deg() == (0.2, 19.0)


@pytest.mark.parametrize("name", EXAMPLES)
def test_analytic_peak_speed_matches_finite_difference(name: str) -> None:
    b = EXAMPLES[name]
    dt = b.duration_s / 400_000
    th, _, _ = b.evaluate(np.arange(400_001) * dt)
    assert np.max(np.abs(np.diff(th) / dt)) == pytest.approx(b.peak_speed_deg_s(), rel=2e-3, abs=1e-9)


@pytest.mark.parametrize("name", EXAMPLES)
def test_derivatives_match_finite_differences(name: str) -> None:
    b = EXAMPLES[name]
    rng = np.random.default_rng(0)
    t = rng.uniform(0.0, b.duration_s, 2000)
    h = 1e-6
    th_p, dth_p, _ = b.evaluate(t + h)
    th_m, dth_m, _ = b.evaluate(t - h)
    _, dth, ddth = b.evaluate(t)
    scale_v = max(b.peak_speed_deg_s(), 1.0)
    assert np.allclose((th_p - th_m) / (2 * h), dth, atol=1e-4 * scale_v)
    assert np.allclose((dth_p - dth_m) / (2 * h), ddth, atol=1e-4 * max(np.abs(ddth).max(), 1.0))


@pytest.mark.parametrize(
    "name", [n for n in EXAMPLES if not n.startswith("saturated")] + ["saturated_sinusoid_g1"]
)
def test_velocity_is_continuous_everywhere(name: str) -> None:
    b = EXAMPLES[name]
    dt = b.duration_s / 200_000
    _, dth, _ = b.evaluate(np.arange(200_001) * dt)
    accel = b.peak_accel_deg_s2()
    assert np.max(np.abs(np.diff(dth))) <= accel * dt * 1.01 + 1e-9


# -------------------------------------------------------------------------------------------------- sequence


def test_sequence_inserts_ramps_at_the_lower_speed_limit() -> None:
    s = Sequence((Hold(0.0, 1.0, speed_limit_deg_s=30.0), Hold(10.0, 1.0, speed_limit_deg_s=60.0)))
    ramp = math.pi * 10.0 / (2 * 30.0)
    assert s.duration_s == pytest.approx(2.0 + ramp)
    assert s.peak_speed_deg_s() == pytest.approx(30.0)
    th, dth, _ = s.evaluate(np.array([0.5, 1.0 + ramp / 2, 1.0 + ramp + 0.5]))
    assert np.allclose(th, [0.0, 5.0, 10.0]) and dth[1] == pytest.approx(30.0)
    # equal angles: no ramp
    assert Sequence((Hold(0.0, 1.0), Hold(0.0, 2.0))).duration_s == pytest.approx(3.0)


def test_sequence_start_deg_ramp_and_segment_at() -> None:
    s = Sequence((Sinusoid(20.0, 10.0, 0.5, repetitions=3), Hold(10.0, 1.0)), start_deg=-40.0)
    ramp = math.pi * 50.0 / (2 * 200.0)  # first block's 200 deg/s default
    assert s.first_angle_deg == -40.0 and s.end_deg == 10.0
    assert s.duration_s == pytest.approx(ramp + 6.0 + 1.0)
    assert s.segment_at(ramp / 2) == (0, 0)  # ramps count as the following block
    assert s.segment_at(ramp + 4.5) == (0, 2)
    assert s.segment_at(ramp + 6.5) == (1, 0)
    assert s.segment_at(100.0) == (1, 0) and s.segment_at(-1.0) == (0, 0)
    assert s.evaluate(-1.0)[0] == -40.0 and s.evaluate(1e3)[0] == 10.0


def test_segment_at_is_the_sampled_plans_block_and_repetition_at_every_time() -> None:
    # segment_at (one time, plain Python, for the live status) against _locate (arrays, for sample())
    s = Sequence(
        (
            Sinusoid(20.0, 10.0, 0.5, repetitions=3),
            Hold(10.0, 1.0),
            Convex(0.2, 16.0, 9.0, repetitions=2),
            SteppedSquare(2.0, (4.0, 8.0), 1.5, repetitions=2),
        ),
        start_deg=-40.0,
    )
    t = np.concatenate((np.linspace(-1.0, s.duration_s + 1.0, 4001), s._starts_s, s._starts_s - 1e-12))
    blocks, reps = s._locate(t)
    assert [s.segment_at(x) for x in t] == list(zip(blocks.tolist(), reps.tolist(), strict=True))
    with pytest.raises(ValueError, match="t_s must be a finite time"):
        s.segment_at(float("nan"))


def test_sequence_is_continuous_at_joins() -> None:
    s = Sequence(
        (
            Hold(0.0, 0.5),
            Trapezoid(5.0, 20.0, 1.0),
            SteppedSquare(3.0, (10.0,), hold_s=0.3),
            Convex(0.2, 16.0, 4.0),
        ),
        start_deg=-5.0,
    )
    starts = s._starts_s[1:]
    eps = 1e-9
    a = s.evaluate(starts - eps)
    b = s.evaluate(starts + eps)
    assert np.allclose(a[0], b[0], atol=1e-6) and np.allclose(a[1], b[1], atol=1e-5)
    assert np.allclose(b[1], 0.0, atol=1e-5)  # every join is at rest


def test_sample_arrays() -> None:
    s = Sequence((Hold(0.0, 1.0), Sinusoid(10.0, 5.0, 1.0, repetitions=2)))
    r = s.sample(0.01)
    n = len(r.t_s)
    assert all(
        len(a) == n for a in (r.theta_deg, r.dtheta_deg_s, r.ddtheta_deg_s2, r.block_index, r.repetition)
    )
    assert r.t_s[-1] <= s.duration_s + 1e-12 and r.t_s[1] == pytest.approx(0.01)
    assert np.all(np.diff(r.block_index) >= 0)
    assert set(r.repetition[r.block_index == 1]) == {0, 1}
    assert not r.theta_deg.flags.writeable
    th, _, _ = s.evaluate(r.t_s.reshape(-1, 1))
    assert th.shape == (n, 1)
    with pytest.raises(ValueError, match="dt_s"):
        s.sample(0.0)


def test_validate_names_block_kind_and_field() -> None:
    s = Sequence(
        (Hold(0.0, 1.0), Sinusoid(20.0, 10.0, 4.0, speed_limit_deg_s=300.0), Trapezoid(0.0, 70.0, 0.5))
    )
    with pytest.raises(
        ValueError,
        match=r"^block 2 \(trapezoid\): high_deg=70 is outside the allowed angle range \[-10, 60\] deg$",
    ):
        s.validate(-10, 60, 600)
    with pytest.raises(
        ValueError, match=r"^block 1 \(sinusoid\): peak speed 251.3 deg/s exceeds the speed limit 120 deg/s"
    ):
        s.validate(-10, 80, 120)
    with pytest.raises(ValueError, match=r"^block 0 \(sinusoid\): center_deg - amplitude_deg=10 is outside"):
        Sequence((Sinusoid(20.0, 10.0, 0.1),)).validate(15, 80, 600)
    with pytest.raises(ValueError, match=r"^ramp into block 1 \(sinusoid\): peak acceleration"):
        s.validate(-10, 80, 600, accel_limit_deg_s2=1.0)
    with pytest.raises(ValueError, match=r"block 1 \(stepped_square\): levels_deg\[1\]=61"):
        Sequence((Hold(0.0, 1.0), SteppedSquare(0.0, (10.0, 61.0)))).validate(-10, 60, 600)


def test_validate_ramps_start_and_limits() -> None:
    s = Sequence((Hold(0.0, 1.0, speed_limit_deg_s=100.0), Hold(50.0, 1.0, speed_limit_deg_s=100.0)))
    with pytest.raises(
        ValueError, match=r"ramp into block 1 \(hold\): peak speed 100 deg/s exceeds the speed limit 50"
    ):
        s.validate(-10, 60, 50)
    with pytest.raises(ValueError, match="start_deg=-20 is outside"):
        Sequence((Hold(0.0, 1.0),), start_deg=-20.0).validate(-10, 60, 100)
    sat = Sequence((SaturatedSinusoid(0.0, 10.0, 0.5, saturation=3.0),))
    sat.validate(-10, 60, 600)
    with pytest.raises(ValueError, match="velocity steps"):
        sat.validate(-10, 60, 600, accel_limit_deg_s2=1e4)
    with pytest.raises(ValueError, match="theta_max_deg"):
        s.validate(10, 0, 100)
    with pytest.raises(ValueError, match="speed_limit_deg_s"):
        s.validate(-10, 60, 0)
    with pytest.raises(ValueError, match="accel_limit_deg_s2"):
        s.validate(-10, 60, 100, accel_limit_deg_s2=-1)


def test_sequence_constructor_errors() -> None:
    with pytest.raises(ValueError, match="blocks has 0 entries"):
        Sequence(())
    with pytest.raises(ValueError, match=r"blocks\[1\] is a dict"):
        Sequence((Hold(0.0, 1.0), {"kind": "hold"}))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="start_deg"):
        Sequence((Hold(0.0, 1.0),), start_deg=500.0)


# ---------------------------------------------------------------------------------------------- block errors


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: Sinusoid(0.0, 200.0, 0.1), "amplitude_deg"),
        (lambda: Sinusoid(0.0, 10.0, 0.0), "frequency_hz"),
        (lambda: Sinusoid(0.0, 10.0, 0.1, cycles=0), "cycles"),
        (lambda: Sinusoid(0.0, 10.0, 0.1, cycles=1.5), "cycles"),
        (lambda: Sinusoid(0.0, 10.0, 0.1, repetitions=1001), "repetitions"),
        (lambda: Sinusoid(0.0, 10.0, 0.1, repetitions=True), "repetitions"),
        (lambda: Sinusoid(0.0, 10.0, 0.1, speed_limit_deg_s=0.0), "speed_limit_deg_s"),
        (lambda: Sinusoid(0.0, 10.0, 0.1, speed_limit_deg_s=601.0), "speed_limit_deg_s"),
        (lambda: Sinusoid(float("nan"), 10.0, 0.1), "center_deg"),
        (lambda: Sinusoid("a", 10.0, 0.1), "center_deg"),
        (lambda: Sinusoid(0.0, 10.0, 5.0), "speed_limit_deg_s"),  # peak 314 > default 200
        (lambda: SaturatedSinusoid(10.0, 10.0, 0.5), "high_deg"),
        (lambda: SaturatedSinusoid(0.0, 10.0, 0.5, saturation=0.5), "saturation"),
        (lambda: Trapezoid(0.0, 10.0, 0.5, ramp_fraction=0.6), "ramp_fraction"),
        (lambda: Trapezoid(-190.0, 10.0, 0.5), "low_deg"),
        (lambda: SteppedSquare(0.0, ()), "levels_deg"),
        (lambda: SteppedSquare(0.0, (10.0, 200.0)), r"levels_deg\[1\]"),
        (lambda: SteppedSquare(0.0, "10"), "levels_deg"),
        (lambda: SteppedSquare(0.0, (10.0,), hold_s=-1.0), "hold_s"),
        (lambda: Convex(0.0, 10.0, 4.0, hold_fraction=0.5), "hold_fraction"),
        (lambda: Convex(0.0, 10.0, 0.05), "period_s"),
        (lambda: Convex(0.0, 16.0, 2.0), "period_s"),  # rise needs 0.56 s at 60 deg/s: period >= 2.25 s
        (lambda: RangeExtension(0.0, 16.0, 15.0, 10.0), "extended_high_deg"),
        (lambda: RangeExtension(0.0, 16.0, 19.0, 2.0), "period_s"),
        (lambda: RangeExtension(0.0, 16.0, 19.0, 10.0, cycles_per_step=0), "cycles_per_step"),
        (lambda: Hold(0.0, 0.0), "duration_s"),
        (lambda: Hold(0.0, 1.0, repetitions=2), "repetitions"),
    ],
)
def test_block_field_errors_name_the_field(make, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        make()


def test_convex_too_short_period_message_gives_the_minimum() -> None:
    need = CONVEX_PEAK_SPEED_FACTOR * 16.0 / 60.0
    with pytest.raises(
        ValueError, match=rf"period_s=2 is too short.*period_s must be >= {2 * need / 0.5:.4g} s"
    ):
        Convex(0.0, 16.0, 2.0)
    Convex(0.0, 16.0, 2 * need / 0.5 * (1 + 1e-9))  # just long enough


def test_out_of_range_message_lists_the_range() -> None:
    with pytest.raises(ValueError, match=r"ramp_fraction=0.6 is outside the allowed range \[0.01, 0.5\]"):
        Trapezoid(0.0, 10.0, 0.5, ramp_fraction=0.6)


# ------------------------------------------------------------------------------------------------ wire format


@pytest.mark.parametrize("name", EXAMPLES)
def test_block_dict_round_trip_is_exact(name: str) -> None:
    b = EXAMPLES[name]
    d = b.to_dict()
    assert d["kind"] == b.kind
    back = block_from_dict(json.loads(json.dumps(d)))
    assert back == b and back.to_dict() == d and type(back) is type(b)


def test_every_kind_is_registered() -> None:
    assert set(BLOCK_KINDS) == {
        "sinusoid",
        "saturated_sinusoid",
        "trapezoid",
        "stepped_square",
        "convex",
        "range_extension",
        "hold",
    }
    assert {type(b).kind for b in EXAMPLES.values()} == set(BLOCK_KINDS)


def test_ints_become_floats_so_round_trips_are_exact() -> None:
    b = block_from_dict({"kind": "trapezoid", "low_deg": 3, "high_deg": 25, "frequency_hz": 1})
    assert b.low_deg == 3.0 and isinstance(b.to_dict()["low_deg"], float)


@pytest.mark.parametrize(
    ("d", "msg"),
    [
        ({"kind": "spiral"}, r"kind='spiral' is not a block kind; allowed: convex, hold, range_extension"),
        ({"angle_deg": 1.0, "duration_s": 1.0}, "kind=None is not a block kind"),
        (
            {"kind": "hold", "angle_deg": 1.0, "duration_s": 1.0, "speed": 3},
            r"hold: unknown field\(s\) speed",
        ),
        ({"kind": "hold", "angle_deg": 1.0}, r"hold: missing field\(s\) duration_s"),
        ({"kind": "hold", "angle_deg": "1", "duration_s": 1.0}, "angle_deg='1' must be a number"),
        ({"kind": "hold", "angle_deg": True, "duration_s": 1.0}, "angle_deg=True must be a number"),
        (
            {"kind": "sinusoid", "center_deg": 0, "amplitude_deg": 1, "frequency_hz": 1, "cycles": 2.0},
            "cycles=2.0 must be a whole number",
        ),
        (
            {"kind": "stepped_square", "low_deg": 0, "levels_deg": [1, "2"]},
            "levels_deg=.* must be a list of numbers",
        ),
        ({"kind": "stepped_square", "low_deg": 0, "levels_deg": 5}, "levels_deg=5 must be a list of numbers"),
        ({"kind": "hold", "angle_deg": 1.0, "duration_s": -1.0}, "duration_s=-1.0 is outside"),
        ([1, 2], "must be a JSON object"),
        ({"kind": ["hold"]}, r"kind=\['hold'\] is not a block kind"),
    ],
)
def test_block_from_dict_is_strict(d, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        block_from_dict(d)


def test_sequence_dict_round_trip_and_errors() -> None:
    s = Sequence(tuple(EXAMPLES.values()), start_deg=1.0)
    d = s.to_dict()
    back = sequence_from_dict(json.loads(json.dumps(d)))
    assert back == s and back.to_dict() == d and back.duration_s == s.duration_s
    assert (
        sequence_from_dict({"blocks": [{"kind": "hold", "angle_deg": 0, "duration_s": 1}]}).start_deg is None
    )
    for bad, msg in [
        ({"blocks": [], "x": 1}, r"unknown field\(s\) x"),
        ({}, "missing field blocks"),
        ({"blocks": {}}, "blocks=.* must be a list"),
        (
            {"blocks": [{"kind": "hold", "angle_deg": 0, "duration_s": 1}], "start_deg": "0"},
            "start_deg='0' must be a number",
        ),
        ({"blocks": [{"kind": "hold", "angle_deg": 0}]}, r"blocks\[0\]: hold: missing field"),
        ({"blocks": []}, "blocks has 0 entries"),
        ("[]", "must be a JSON object"),
    ]:
        with pytest.raises(ValueError, match=msg):
            sequence_from_dict(bad)


# ---------------------------------------------------------------------------------------- paper experiments


def test_paper_trajectories_validate_on_the_device_range() -> None:
    plans = paper_trajectories()
    assert set(plans) == {
        "fig17a_trapezoid",
        "fig17b_stepped_square",
        "fig17c_convex_low",
        "fig17d_convex_high",
        "range_extension",
    }
    for s in plans.values():
        s.validate(-10.0, 60.0, 600.0)
        assert sequence_from_dict(s.to_dict()) == s
    a = plans["fig17a_trapezoid"]
    assert a.blocks[1].frequency_hz == 2.6 and a.range_deg() == (3.2, 25.0)
    assert max(plans["fig17b_stepped_square"].blocks[1].levels_deg) >= 20.0
    c, d = plans["fig17c_convex_low"].blocks[1], plans["fig17d_convex_high"].blocks[1]
    assert (c.low_deg, c.high_deg) == (d.low_deg, d.high_deg) == (0.2, 16.0) and c.period_s > d.period_s
    assert plans["range_extension"].range_deg() == (0.2, 19.0)


# ------------------------------------------------------------------------------------------------ properties

angle = st.floats(-60.0, 60.0, allow_nan=False)
span = st.floats(0.5, 40.0, allow_nan=False)
limit = st.floats(20.0, 600.0, allow_nan=False)


@st.composite
def blocks(draw):
    kind = draw(st.sampled_from(sorted(BLOCK_KINDS)))
    lo, d, v = draw(angle), draw(span), draw(limit)
    reps = draw(st.integers(1, 2))
    try:
        if kind == "sinusoid":
            return Sinusoid(lo + d, d, draw(st.floats(0.05, 2.0)), draw(st.integers(1, 2)), reps, v)
        if kind == "saturated_sinusoid":
            f, g = draw(st.floats(0.05, 2.0)), draw(st.floats(1.0, 5.0))
            return SaturatedSinusoid(lo, lo + d, f, draw(st.integers(1, 2)), g, reps, v)
        if kind == "trapezoid":
            f, rf = draw(st.floats(0.1, 3.0)), draw(st.floats(0.05, 0.5))
            return Trapezoid(lo, lo + d, f, draw(st.integers(1, 3)), rf, reps, v)
        if kind == "stepped_square":
            levels = tuple(draw(st.lists(angle, min_size=1, max_size=4)))
            return SteppedSquare(lo, levels, draw(st.floats(0.0, 1.0)), reps, v)
        if kind == "convex":
            return Convex(
                lo,
                lo + d,
                draw(st.floats(0.5, 8.0)),
                draw(st.integers(1, 2)),
                draw(st.floats(0.0, 0.45)),
                reps,
                v,
            )
        if kind == "range_extension":
            d2 = draw(span)
            return RangeExtension(
                lo, lo + d, lo + d + d2, draw(st.floats(0.5, 8.0)), draw(st.integers(1, 2)), reps, v
            )
        return Hold(lo, draw(st.floats(0.01, 2.0)), 1, v)
    except ValueError:
        assume(False)  # too fast for its own speed limit / period too short: not a valid block


sequences = st.builds(
    lambda bs, start: Sequence(tuple(bs), start_deg=start),
    st.lists(blocks(), min_size=1, max_size=4),
    st.none() | angle,
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow]
)
@given(sequences)
def test_sampled_plan_stays_inside_its_validated_range_and_speed_limit(s: Sequence) -> None:
    lo, hi = s.range_deg()
    vmax = max(b.speed_limit_deg_s for b in s.blocks)
    s.validate(lo, max(hi, lo + 1.0), vmax)  # a zero-width patient range is refused, so widen plain holds
    r = s.sample(0.002)
    assert r.theta_deg.min() >= lo - 1e-9 and r.theta_deg.max() <= hi + 1e-9
    # every sample respects the limit of the block it belongs to (ramps run at the lower adjacent limit)
    own = np.array([b.speed_limit_deg_s for b in s.blocks])[r.block_index]
    assert np.all(np.abs(r.dtheta_deg_s) <= own * (1 + 1e-9) + 1e-9)
    if hi - lo > 0.1:
        with pytest.raises(ValueError, match="outside the allowed angle range"):
            s.validate(lo + 0.05, hi, vmax)  # set-points outside are refused, never clipped


@settings(
    max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.filter_too_much]
)
@given(sequences)
def test_generated_sequences_round_trip_through_json(s: Sequence) -> None:
    back = sequence_from_dict(json.loads(json.dumps(s.to_dict())))
    assert back == s
    t = np.linspace(-0.5, s.duration_s + 0.5, 301)
    for a, b in zip(back.evaluate(t), s.evaluate(t), strict=True):
        assert np.array_equal(a, b)


def test_tiny_segments_and_zero_duration() -> None:
    b = SteppedSquare(0.0, (0.0, 5.0), hold_s=1e-300)
    th, dth, ddth = b.evaluate(np.linspace(0, b.duration_s, 11))
    assert np.all(np.isfinite(ddth)) and th[-1] == 0.0
    with pytest.raises(ValueError, match="zero duration"):
        SteppedSquare(1.0, (1.0,), hold_s=0.0)
    with pytest.raises(TypeError):
        Hold(0.0)  # type: ignore[call-arg]
