"""control_core.metrics: hand-computed values for every metric and the argument checks."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control_core.metrics import (
    assistance_split,
    identification_metrics,
    lag_s,
    max_abs_error,
    overshoot,
    plateaus,
    rise_time_s,
    rmse,
    segment_metrics,
    steady_state_errors,
    step_metrics,
    tracking_metrics,
)
from control_core.trajectories import Hold, Sequence, Sinusoid, SteppedSquare

DT = 1e-3


def step_signal(
    t_step: float = 1.0, size: float = 10.0, duration: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(round(duration / DT)) + 1) * DT
    return t, np.where(t >= t_step - 1e-12, size, 0.0)


def second_order(t: np.ndarray, t_step: float, size: float, zeta: float, wn: float) -> np.ndarray:
    tau = np.clip(t - t_step, 0.0, None)
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * tau) / math.sqrt(1 - zeta**2) * np.sin(wd * tau + math.acos(zeta))
    return size * y


# ------------------------------------------------------------------------------------------ error metrics


def test_identification_metrics_by_hand() -> None:
    d = identification_metrics([1.0, 2.0, 3.0, 4.0], [1.1, 1.9, 3.2, 4.0])
    assert d["mse"] == pytest.approx(0.06 / 4)
    assert d["rmse"] == pytest.approx(math.sqrt(0.015))
    assert d["mape"] == pytest.approx((0.1 + 0.05 + 0.2 / 3 + 0.0) / 4)
    assert d["r2"] == pytest.approx(1 - 0.06 / 5.0)  # SS_tot about the mean 2.5 is 5


def test_mape_skips_near_zero_samples_and_r2_of_a_constant_is_nan() -> None:
    # floor = 1 % of max |measured| = 0.04: the 0 and 1e-4 samples are skipped
    d = identification_metrics([0.0, 1e-4, 2.0, 4.0], [0.5, 0.5, 2.2, 4.4])
    assert d["mape"] == pytest.approx(0.1)
    assert identification_metrics([0.0, 1e-4, 2.0], [0.5, 0.5, 2.2], mape_floor=0.0)["mape"] > 100
    c = identification_metrics([2.0, 2.0], [2.0, 2.1])
    assert math.isnan(c["r2"]) and c["mape"] == pytest.approx(0.025)
    assert math.isnan(identification_metrics([0.0, 0.0], [1.0, 1.0])["mape"])


def test_rmse_and_max_abs_error() -> None:
    assert rmse([0.0, 0.0], [3.0, -4.0]) == pytest.approx(math.sqrt(12.5))
    assert max_abs_error([0.0, 0.0], [3.0, -4.0]) == 4.0
    assert rmse([1.0], [1.0]) == 0.0


@settings(max_examples=50, deadline=None, derandomize=True)
@given(st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=50), st.floats(-10, 10))
def test_error_metric_properties(y: list[float], offset: float) -> None:
    y_arr = np.array(y)
    perfect = identification_metrics(y_arr, y_arr)
    assert perfect["mse"] == 0.0
    assert perfect["mape"] == 0.0 or math.isnan(perfect["mape"])  # NaN when every sample is ~0
    assert perfect["r2"] == 1.0 or math.isnan(perfect["r2"])  # NaN when y is constant
    shifted = y_arr + offset
    assert rmse(y_arr, shifted) == pytest.approx(abs(offset), abs=1e-9)
    assert rmse(y_arr, shifted) <= max_abs_error(y_arr, shifted) + 1e-12


# ------------------------------------------------------------------------------------ plateaus and steps


def test_plateaus_of_a_step() -> None:
    t, ref = step_signal()
    assert plateaus(t, ref) == [(0, 1000), (1000, 3001)]
    short = np.where((t >= 1.0) & (t < 1.1), 5.0, 0.0)  # a 0.1 s plateau is below min_duration_s
    assert plateaus(t, short) == [(0, 1000), (1100, 3001)]
    assert plateaus(t, short, min_duration_s=0.05) == [(0, 1000), (1000, 1100), (1100, 3001)]
    assert plateaus(t, np.sin(t)) == []


def test_steady_state_errors_use_the_settled_part() -> None:
    t, ref = step_signal()
    err = np.where(t < 0.5, 0.5, 0.1)  # first plateau: 0.5 while settling, 0.1 after half of it
    err = np.where(t >= 1.0, np.where(t < 2.0, 1.0, -0.2), err)  # second plateau [1, 3]: settled after 2 s
    sse = steady_state_errors(t, ref, ref + err)
    assert sse == pytest.approx([0.1, 0.2])
    assert steady_state_errors(t, np.sin(t), np.sin(t)).size == 0


def test_rise_time_of_a_first_order_response() -> None:
    t, ref = step_signal()
    tau = 0.1
    meas = 10.0 * (1 - np.exp(-np.clip(t - 1.0, 0, None) / tau))
    rt = rise_time_s(t, ref, meas)
    assert rt == pytest.approx([tau * math.log(9)], abs=1e-4)
    assert overshoot(t, ref, meas) == pytest.approx([0.0])


def test_overshoot_of_an_underdamped_response_both_directions() -> None:
    zeta, wn = 0.5, 30.0
    expected = 10.0 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))  # 1.63 deg
    t, ref = step_signal()
    up = step_metrics(t, ref, second_order(t, 1.0, 10.0, zeta, wn))
    assert up["overshoot"] == pytest.approx([expected], rel=1e-3)
    assert up["step"] == pytest.approx([10.0]) and up["t_step_s"] == pytest.approx([0.999])
    down = step_metrics(t, 10.0 - ref, 10.0 - second_order(t, 1.0, 10.0, zeta, wn))
    assert down["overshoot"] == pytest.approx([expected], rel=1e-3) and down["step"] == pytest.approx([-10.0])


def test_a_step_that_never_reaches_90_percent_has_nan_rise_time() -> None:
    t, ref = step_signal()
    assert math.isnan(rise_time_s(t, ref, 0.5 * ref)[0])


# ------------------------------------------------------------------------------------------------------- lag


@pytest.mark.parametrize("delay_s", [0.0, 0.0373, 0.1234, 0.19])
def test_lag_recovers_a_pure_delay_within_1_ms(delay_s: float) -> None:
    s = Sequence((Sinusoid(20.0, 10.0, 0.7, cycles=3), SteppedSquare(3.0, (8.0, 20.0), hold_s=1.0)))
    t = np.arange(0, s.duration_s, DT)
    ref = s.evaluate(t)[0]
    meas = s.evaluate(t - delay_s)[0]
    assert lag_s(t, ref, meas) == pytest.approx(delay_s, abs=1e-3)


def test_lag_is_non_negative_and_nan_for_constants() -> None:
    t = np.arange(5000) * DT
    assert lag_s(t, np.sin(5 * t), np.sin(5 * (t + 0.05))) == 0.0  # measured leads: clamped to 0
    assert math.isnan(lag_s(t, np.ones_like(t), np.sin(t)))
    assert lag_s(t, np.sin(5 * t), np.sin(5 * (t - 0.3)), max_lag_s=0.2) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="uniformly sampled"):
        lag_s(t**2 + t, np.sin(t), np.sin(t))
    with pytest.raises(ValueError, match="max_lag_s"):
        lag_s(t, t, t, max_lag_s=-1.0)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.floats(0.0, 0.15), st.lists(st.floats(0.2, 3.0), min_size=1, max_size=3))
def test_lag_of_random_multisines(delay_s: float, freqs: list[float]) -> None:
    t = np.arange(8000) * DT

    def f(x):
        return sum(np.sin(2 * np.pi * fr * x + i) for i, fr in enumerate(freqs))

    assert lag_s(t, f(t), f(t - delay_s)) == pytest.approx(delay_s, abs=1e-3)


# ------------------------------------------------------------------------------------------------ assistance


def test_assistance_split() -> None:
    assert assistance_split([1.0, -1.0, 1.0], [0.5, -0.5, 0.0]) == pytest.approx(
        {"cmac_share": 0.75, "pid_share": 0.25}
    )
    assert assistance_split(np.zeros((3, 2)), np.zeros((3, 2))) == {"cmac_share": 0.5, "pid_share": 0.5}
    both = assistance_split(np.ones((4, 2)), 3 * np.ones((4, 2)))
    assert both["cmac_share"] + both["pid_share"] == pytest.approx(1.0) and both[
        "cmac_share"
    ] == pytest.approx(0.25)
    with pytest.raises(ValueError, match="u_pid has shape"):
        assistance_split([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="u_cmac is empty"):
        assistance_split([], [])
    with pytest.raises(ValueError, match="u_pid contains non-finite"):
        assistance_split([1.0], [math.nan])


# ------------------------------------------------------------------------------------------------- summaries


def test_tracking_metrics_of_a_delayed_stepped_square() -> None:
    s = Sequence((Hold(3.0, 1.0), SteppedSquare(3.0, (8.0, 20.0), hold_s=1.5)))
    r = s.sample(DT)
    meas = s.evaluate(r.t_s - 0.05)[0] + 0.01  # 50 ms late, 0.01 deg high
    d = tracking_metrics(r.t_s, r.theta_deg, meas)
    assert set(d) == {
        "rmse_deg",
        "max_error_deg",
        "steady_state_error_deg",
        "lag_ms",
        "overshoot_deg",
        "rise_time_s",
    }
    assert d["lag_ms"] == pytest.approx(50.0, abs=1.0)
    assert d["steady_state_error_deg"] == pytest.approx(0.01, abs=1e-9)
    assert d["overshoot_deg"] == pytest.approx(0.01, abs=1e-9)  # the constant offset is beyond the target
    # the reference ramps themselves: cosine blends at 60 deg/s, 10-90 % of 5 and 17 deg
    assert d["rise_time_s"] is not None and 0.05 < d["rise_time_s"] < 0.5
    assert d["max_error_deg"] >= d["rmse_deg"] > 0
    json.dumps(d)


def test_tracking_metrics_without_plateaus_or_steps_and_other_units() -> None:
    t = np.arange(2000) * DT
    d = tracking_metrics(t, 0.01 * np.sin(3 * t), 0.01 * np.sin(3 * t), unit="m")
    assert d["rmse_m"] == 0.0 and d["steady_state_error_m"] is None and d["overshoot_m"] is None
    assert d["rise_time_s"] is None and d["lag_ms"] == 0.0
    assert (
        tracking_metrics(np.array([0.0, 0.5, 2.0]), np.zeros(3), np.ones(3))["lag_ms"] is None
    )  # non-uniform
    with pytest.raises(ValueError, match="unit="):
        tracking_metrics(t, t, t, unit="deg/s")


def test_segment_metrics_per_block_and_per_repetition() -> None:
    s = Sequence((Hold(0.0, 1.0), Sinusoid(10.0, 10.0, 1.0, repetitions=2)))
    r = s.sample(DT)
    meas = r.theta_deg + np.where(r.block_index == 0, 0.5, 0.0)
    per_block = segment_metrics(r.t_s, r.theta_deg, meas, r.block_index)
    assert list(per_block) == [0, 1]
    assert per_block[0]["rmse_deg"] == pytest.approx(0.5) and per_block[1]["rmse_deg"] == 0.0
    sel = r.block_index == 1
    assert per_block[1] == tracking_metrics(r.t_s[sel], r.theta_deg[sel], meas[sel])
    per_rep = segment_metrics(r.t_s, r.theta_deg, meas, np.c_[r.block_index, r.repetition])
    assert list(per_rep) == [(0, 0), (1, 0), (1, 1)]
    with pytest.raises(ValueError, match="segment_ids has shape"):
        segment_metrics(r.t_s, r.theta_deg, meas, r.block_index[:-1])


# ----------------------------------------------------------------------------------------- argument checks


@pytest.mark.parametrize(
    ("call", "msg"),
    [
        (lambda: rmse([], []), "reference is empty"),
        (lambda: rmse([1.0, 2.0], [1.0]), "measured has 1 samples but reference has 2"),
        (lambda: identification_metrics([1.0], [1.0, 2.0]), "model has 2 samples but measured has 1"),
        (lambda: rmse([1.0, math.nan], [1.0, 2.0]), "reference contains non-finite values"),
        (lambda: rmse([[1.0]], [[1.0]]), "reference must be a 1-D array"),
        (lambda: plateaus([0.0, 1.0, 1.0], [0.0, 0.0, 0.0]), r"t must be strictly increasing \(t\[2\]=1"),
        (lambda: plateaus([0.0, 1.0], [0.0, 0.0], min_duration_s=-1), "min_duration_s"),
        (
            lambda: steady_state_errors([0.0, 1.0], [0.0, 0.0], [0.0, 0.0], settle_fraction=1.0),
            "settle_fraction",
        ),
        (lambda: tracking_metrics([0.0, 1.0], [0.0, 0.0], [0.0]), "measured has 1 samples but t has 2"),
        (lambda: lag_s([0.0], [], [0.0]), "reference is empty"),
    ],
)
def test_bad_arguments_name_the_argument(call, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        call()
