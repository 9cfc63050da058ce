"""The fast closed-loop path equals stepping ArmPlant + JointController by hand; and the accuracy
targets (docs/results.md) that the simulation meets (deterministic, so asserted)."""

import numpy as np
import pytest

from control_core import studies as S
from control_core.controllers import ControllerParams, JointController
from control_core.plant import ArmPlant, PlantParams
from control_core.simulate import simulate_session


def test_fast_path_equals_python_stepping() -> None:
    t = np.arange(0, 0.5, 1e-3)
    ref = np.stack([20 - 5 * np.cos(4 * t), 20 * np.sin(4 * t), 80 * np.cos(4 * t)], axis=1)
    fast = simulate_session(ref, theta0_deg=15.0)
    arm, jc = ArmPlant(PlantParams()), JointController(ControllerParams())
    arm.reset(15.0)
    theta = []
    for i in range(len(t)):
        theta.append(arm.true_state().theta_deg)
        cmd = jc.step(arm.measure(), tuple(ref[i]), 1e-3)
        arm.step(cmd.p1_bar, cmd.p2_bar, 1e-3, target_deg=ref[i, 0])
    np.testing.assert_allclose(fast["theta_deg"], theta, atol=1e-9)
    np.testing.assert_allclose(fast.weights, jc.get_weights(), atol=1e-12)


def _cycles_rmse(r, f_hz: float) -> list[float]:
    n = int(round(1 / f_hz / 1e-3))
    e = r.error_deg
    return [float(np.sqrt(np.mean(e[k : k + n] ** 2))) for k in range(0, len(e) - n + 1, n)]


@pytest.mark.parametrize(("f_hz", "target"), [(0.5, 0.3), (1.0, 0.5), (2.0, 1.0)])
def test_sinusoid_20deg_after_learning(f_hz: float, target: float) -> None:
    r = S.sinusoid_study(f_hz)
    assert r.metrics["rmse_deg"] <= target


def test_convex_plateaus_steady_state_error() -> None:
    low = S.STUDIES["fig17c"]().metrics["steady_state_error_deg"]
    high = S.STUDIES["fig17d"]().metrics["steady_state_error_deg"]
    assert low <= 0.1
    assert high <= 0.2


def test_pressures_and_contractions_within_limits_in_every_arm_study() -> None:
    for name in ("fig14", "fig17a", "fig17b", "range_extension"):
        m = S.STUDIES[name]().metrics
        assert m["p_min_bar"] >= 0.0 and m["p_max_bar"] <= 6.0, name
        assert m["x_max_m"] <= 0.05, name


def test_cmac_pid_beats_pid_only_within_10_cycles() -> None:
    ref = S.sampled_ref(
        S.T.Sequence((S.T.Sinusoid(25.0, 10.0, 0.5, cycles=10, speed_limit_deg_s=600.0),), start_deg=2.5)
    )
    rp = _cycles_rmse(simulate_session(ref, controller=ControllerParams(mode="pid")), 0.5)
    rf = _cycles_rmse(simulate_session(ref, controller=ControllerParams(mode="ff-fb")), 0.5)
    assert rf[-1] < rp[-1] / 5  # measured 7.0x (docs/results.md)


def test_trapezoid_2_6hz_lag_and_overshoot() -> None:
    r = S.STUDIES["fig17a"]()
    assert r.metrics["lag_ms"] <= 20.0
    assert r.metrics["overshoot_deg"] <= 1.0  # the largest over the edges: measured 0.84 deg
    w = slice(S.RUN_IN_PERIODS, None)
    s = r.series
    steps = S.M.step_metrics(s["t_s"][w], s["theta_d_deg"][w], s["theta_deg"][w], min_duration_s=0.05)
    assert steps["overshoot"].size >= 40  # every edge of the 26 cycles is measured
    assert float(steps["overshoot"].max()) == r.metrics["overshoot_deg"]


def test_fig15_study_disturbance_is_a_real_one_and_grows_with_its_torque() -> None:
    """The study's 1 N·m step (about the link's own gravity torque) moves the arm visibly: more than
    three times as far as the nominal targets' 0.3 N·m, which the loop keeps inside 0.2°."""
    from control_core.tuning import fig15_disturbance

    m = S.STUDIES["fig15"]().metrics
    assert S.DISTURBANCE_NM == 1.0
    big = m["disturbance_disturbance_peak_error_deg"]
    small = fig15_disturbance(ControllerParams(), 0)["disturbance_peak_error_deg"]
    assert 0.5 < big < 2.0
    assert small < 0.2 < 0.5 < big
    assert big > 3.0 * small


def test_fig15_recovery_holds_whatever_the_sensor_noise() -> None:
    """The disturbance deviates by about the 0.2° band, so one noise seed passing could be luck: the
    target must hold for each of the tuning's seeds."""
    from control_core.tuning import FIG15_SEEDS, fig15_disturbance

    for seed in FIG15_SEEDS:
        rec = fig15_disturbance(ControllerParams(), seed)
        assert rec["disturbance_peak_error_deg"] <= 1.0, seed
        assert rec["recovery_s"] <= 0.5, (seed, rec)


@pytest.mark.parametrize(("f_hz", "cycles", "bound"), [(0.5, 1000, 0.3), (2.0, 1000, 1.0)])
def test_no_divergence_over_1000_cycles(f_hz: float, cycles: int, bound: float) -> None:
    ref = S.sampled_ref(
        S.T.Sequence((S.T.Sinusoid(25.0, 10.0, f_hz, cycles=cycles, speed_limit_deg_s=600.0),), start_deg=2.5)
    )
    rf = _cycles_rmse(simulate_session(ref, controller=ControllerParams(mode="ff-fb")), f_hz)
    assert max(rf[-100:]) < bound


def test_fig17c_cascade_limits_the_rise_behind_a_faster_target() -> None:
    """§5.2 (3): the plan rises faster (14.8 °/s) than the cascade's 10 °/s; the governed reference runs
    at the limit for part of each rise and the arm still reaches each plateau (steady state ≤ 0.1°)."""
    r = S.STUDIES["fig17c"]()
    s = r.series
    dt = s["t_s"][1] - s["t_s"][0]
    rate_d = np.abs(np.gradient(s["theta_d_deg"], dt))
    rate_r = np.abs(np.gradient(s["theta_r_deg"], dt))
    assert rate_d.max() > 14.0
    assert rate_r.max() == pytest.approx(10.0, abs=0.2)
    assert np.mean(rate_r > 9.9) > 0.1  # the limit is where the rises are spent
    assert r.metrics["steady_state_error_deg"] <= 0.1
