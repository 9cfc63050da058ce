"""Sensor noise on the muscle commands: the noise estimate, the noise gain of the PID and its
differentiator (checked against the closed loop), and the bandwidth chosen to keep chatter within budget."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from control_core import trajectories as T
from control_core.controllers import ControllerParams
from control_core.controllers.noise import (
    COMMAND_NOISE_BUDGET_BAR,
    FILTER_HZ_MAX,
    FILTER_HZ_MIN,
    command_noise_bar,
    differentiator_hz,
    hold_periods,
    sensor_noise,
)
from control_core.plant import PlantParams
from control_core.simulate import simulate_session

KP, KD = 258.0, 20.5  # the shipped gains [bar/m, bar·s/m]


@pytest.mark.parametrize(("sigma", "hold"), [(2e-5, 2), (7e-5, 2), (1e-4, 1), (3e-5, 5)])
def test_sensor_noise_recovers_held_white_noise_under_a_slow_drift(sigma: float, hold: int) -> None:
    rng = np.random.default_rng(3)
    n = 1800
    drift = 1e-3 * np.sin(np.linspace(0.0, 2.0, n))  # the arm settling: 1 mm over the record
    sampled = drift[::hold] + sigma * rng.standard_normal(drift[::hold].size)  # the sensor's samples
    held = np.repeat(sampled, hold)[:n]  # as the loop reads them: each held until the next
    assert sensor_noise(held) == pytest.approx(sigma, rel=0.12)


def test_sensor_noise_of_a_still_noiseless_reading_is_zero_and_bad_input_is_refused() -> None:
    assert sensor_noise(np.full(200, 0.01)) == 0.0
    with pytest.raises(ValueError, match="at least 100"):
        sensor_noise(np.array([1.0, np.nan] * 60))


@pytest.mark.parametrize("hold", [1, 2, 4])
def test_hold_periods_counts_the_loop_periods_a_sample_is_held(hold: int) -> None:
    rng = np.random.default_rng(5)
    held = np.repeat(1e-5 * rng.standard_normal(1000 // hold + 1), hold)[:1000]
    assert hold_periods(held) == pytest.approx(hold, rel=0.02)


def test_command_noise_is_linear_in_the_noise_and_grows_with_the_bandwidth() -> None:
    a = command_noise_bar(KP, KD, 2e-5, 83.0)
    assert command_noise_bar(KP, KD, 6e-5, 83.0) == pytest.approx(3 * a, rel=1e-9)
    assert command_noise_bar(KP, 2 * KD, 2e-5, 83.0) > 1.8 * a  # the derivative dominates up there
    bands = [command_noise_bar(KP, KD, 2e-5, f) for f in (50.0, 60.0, 70.0, 83.0)]
    assert bands == sorted(bands) and bands[0] < 0.6 * bands[-1]


def test_the_model_predicts_the_closed_loops_command_chatter() -> None:
    """The chatter the noise causes on a held arm, simulated (with minus without noise, in quadrature),
    against command_noise_bar: the model follows the kernel's differentiator and PID."""
    seq = T.Sequence((T.Hold(20.0, 4.0),), start_deg=20.0)
    s = seq.sample(1e-3)
    ref = np.stack([s.theta_deg, s.dtheta_deg_s, s.ddtheta_deg_s2], axis=1)
    sos = signal.butter(2, 5.0, btype="highpass", fs=1e3, output="sos")
    for kd_scale, filter_hz, noise in ((1.0, 83.0, 6e-5), (1.8, 83.0, 4e-5), (1.0, 55.0, 6e-5)):
        base = ControllerParams()
        ctrl = replace(
            base,
            filter_hz=filter_hz,
            pid1=replace(base.pid1, kd=KD * kd_scale),
            pid2=replace(base.pid2, kd=KD * kd_scale),
            learn=False,
            guard=replace(base.guard, enabled=False),
        )  # fmt: skip  (the gains as given)
        p = PlantParams()
        quiet = replace(
            p, sensors=replace(p.sensors, length_noise_m=0.0, angle_noise_deg=0.0, pressure_noise_bar=0.0)
        )
        noisy = replace(quiet, sensors=replace(quiet.sensors, length_noise_m=noise))

        def chatter(plant: PlantParams, ctrl: ControllerParams = ctrl) -> float:
            hp = signal.sosfilt(sos, simulate_session(ref, plant, ctrl)["p1_cmd_bar"])[1500:]
            return float(np.sqrt(np.mean(hp * hp)))

        measured = np.sqrt(max(chatter(noisy) ** 2 - chatter(quiet) ** 2, 0.0))
        predicted = command_noise_bar(KP, KD * kd_scale, noise, filter_hz)
        assert measured == pytest.approx(predicted, rel=0.25), (kd_scale, filter_hz, measured, predicted)


def test_the_bandwidth_is_the_shipped_one_on_the_nominal_arm_and_narrower_where_noise_would_chatter() -> None:
    nominal = PlantParams().sensors.length_noise_m
    assert differentiator_hz(KP, KD, nominal) == FILTER_HZ_MAX
    noisy = differentiator_hz(KP, KD, 2 * nominal)
    assert FILTER_HZ_MIN < noisy < FILTER_HZ_MAX
    assert command_noise_bar(KP, KD, 2 * nominal, noisy) == pytest.approx(COMMAND_NOISE_BUDGET_BAR, rel=0.01)
    assert differentiator_hz(KP, 10 * KD, 10 * nominal) == FILTER_HZ_MIN  # the narrowest: as far as it goes
