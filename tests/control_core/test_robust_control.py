"""The plant population, the calibration on the arm, the scheduled controller and the instability guard
(CTL-1, CTL-2) on plants other than the nominal one."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from control_core import trajectories as T
from control_core.calibration import (
    Calibration,
    calibration_sequence,
    calibration_truth,
    run_calibration,
)
from control_core.controllers import ControllerParams
from control_core.controllers.guard import GuardParams, guard_levels
from control_core.plant import PlantParams
from control_core.population import (
    RANGES,
    limb_from_anthropometrics,
    link_properties,
    plant_from_json,
    plant_to_json,
    sample_plants,
)
from control_core.robustness import sustained_oscillation_s
from control_core.simulate import simulate_session


def _sine(f_hz: float, cycles: int) -> np.ndarray:
    s = T.Sequence((T.Sinusoid(25.0, 10.0, f_hz, cycles=cycles, speed_limit_deg_s=600.0),), start_deg=2.5)
    smp = s.sample(1e-3)
    return np.stack([smp.theta_deg, smp.dtheta_deg_s, smp.ddtheta_deg_s2], axis=1)


def _with(p: PlantParams, inertia: float | None = None, valve_tau: float | None = None) -> PlantParams:
    e = p.elbow if inertia is None else replace(p.elbow, inertia_kgm2=inertia)
    v = p.valves if valve_tau is None else replace(p.valves, tau_s=valve_tau)
    return replace(p, elbow=e, valves=v)


def test_the_device_link_build_gives_the_elbow_defaults() -> None:
    m, com, j = link_properties()
    e = PlantParams().elbow
    assert m == pytest.approx(e.forearm_mass_kg, rel=1e-3)
    assert com == pytest.approx(e.com_distance_m, rel=2e-3)
    assert j == pytest.approx(e.inertia_kgm2, rel=5e-3)


def test_anthropometric_limb_scales_with_body_and_forearm() -> None:
    m, com, j = limb_from_anthropometrics(70.0, 0.26)  # Winter: 2.2 % of body mass, COM 0.682 L
    assert m == pytest.approx(1.54)
    assert com == pytest.approx(0.177, abs=1e-3)
    child = limb_from_anthropometrics(20.0, 0.17)
    heavy = limb_from_anthropometrics(130.0, 0.28)
    assert child[2] < j < heavy[2]
    with pytest.raises(ValueError, match="body_mass_kg"):
        limb_from_anthropometrics(5.0, 0.26)


def test_sampler_is_seeded_covers_its_ranges_and_round_trips_through_json() -> None:
    a, b = sample_plants(60, seed=3), sample_plants(60, seed=3)
    assert [p.to_dict() for p in a] == [p.to_dict() for p in b]
    assert [p.to_dict() for p in sample_plants(5, seed=4)] != [p.to_dict() for p in a[:5]]
    taus = [p.valves.tau_s for p in a if p.valves.mode == "proportional"]
    lo, hi = RANGES["valve_tau_s"][:2]
    assert lo <= min(taus) and max(taus) <= hi and max(taus) / min(taus) > 2.5
    assert any(p.valves.mode == "onoff_pwm" for p in a)
    assert max(p.link_delay_s for p in a) > 0.007
    masses = [p.patient.limb_mass_kg for p in a]
    assert min(masses) < 1.0 < 2.0 < max(masses)
    for p in a[:5]:
        assert plant_from_json(plant_to_json(p)).to_dict() == p.to_dict()


def test_plant_file_errors_name_the_field() -> None:
    d = plant_to_json(PlantParams())
    d["plant"]["valves"]["tau_s"] = -1.0
    with pytest.raises(ValueError, match="tau_s"):
        plant_from_json(d, "x.json")
    with pytest.raises(ValueError, match="JSON object"):
        plant_from_json([1, 2], "x.json")


def test_calibration_motion_stays_inside_the_range_and_the_speed_cap() -> None:
    seq = calibration_sequence(10.0, 35.0, 40.0, start_deg=10.0)
    s = seq.sample(1e-3)
    assert seq.duration_s <= 40.0
    assert s.theta_deg.min() >= 10.0 - 1e-9 and s.theta_deg.max() <= 35.0 + 1e-9
    assert np.abs(s.dtheta_deg_s).max() <= 40.0 + 1e-9
    with pytest.raises(ValueError, match="too narrow"):
        calibration_sequence(10.0, 12.0, 40.0)


@pytest.mark.parametrize("k", [0, 5, 9])
def test_CTL_2_calibration_estimates_match_the_plant(k: int) -> None:
    plant = PlantParams() if k == 0 else sample_plants(k + 1, seed=11)[k]
    run = run_calibration(plant, 0.0, 40.0, 60.0)
    c, t = run.calibration, calibration_truth(plant, run.calibration.holding_angles_deg)
    assert not run.guard_tripped
    assert c.inertia_kgm2 == pytest.approx(t["inertia_model_frame_kgm2"], rel=0.15)
    assert c.holding_torque_nm[1] == pytest.approx(t["holding_torque_model_frame_nm"][1], rel=0.10, abs=0.03)
    # the holding torque over the range, within 10 % of the arm's gravity torque at every angle
    miss = np.abs(np.subtract(c.holding_torque_nm, t["holding_torque_model_frame_nm"]))
    assert miss.max() <= 0.10 * t["gravity_amplitude_model_frame_nm"]
    if t["valve_tau_s"] is not None:
        assert c.valve_tau_mean_s == pytest.approx(t["valve_tau_s"], rel=0.15)
    assert Calibration.from_dict(c.to_dict()) == c


def test_CTL_2_calibrated_controller_holds_where_the_shipped_one_oscillates() -> None:
    """A light link (J × 0.3) puts the shipped gains into a limit cycle (7° RMSE, 0-6 bar swings); after
    its own calibration the scheduled controller tracks 1 Hz without one (0.19°)."""
    plant = _with(PlantParams(), inertia=0.006)
    ref = _sine(1.0, 20)
    shipped = simulate_session(ref, plant, ControllerParams(), guard=GuardParams(enabled=False))
    ctrl = run_calibration(plant).calibration.controller()
    tuned = simulate_session(ref, plant, ctrl)
    rmse = lambda r: float(np.sqrt(np.mean(r.error_deg[-5000:] ** 2)))  # noqa: E731
    assert sustained_oscillation_s(shipped) > 0.5 and rmse(shipped) > 1.5
    assert sustained_oscillation_s(tuned) == 0.0 and rmse(tuned) < 0.5
    assert tuned.guard_softened_s is None


@pytest.mark.parametrize(("inertia", "valve_tau", "trips"), [(0.006, None, True), (None, 0.048, False)])
def test_CTL_1_guard_acts_on_a_limit_cycle_within_half_a_second(inertia, valve_tau, trips) -> None:
    """With the shipped gains, J × 0.3 and valve × 4 go into limit cycles. Within 0.5 s of the onset the
    guard freezes learning and lowers the gains; on valve × 4 that ends the oscillation (no trip), on
    J × 0.3 it persists and the guard trips within 0.5 s more, venting the valves from then on."""
    plant = _with(PlantParams(), inertia, valve_tau)
    ref = _sine(1.0, 5)
    free = simulate_session(ref, plant, ControllerParams(), guard=GuardParams(enabled=False))
    onset = _onset_s(free)
    assert onset < 2.0  # the plant does oscillate without the guard
    r = simulate_session(ref, plant, ControllerParams())
    assert r.guard_softened_s is not None and r.guard_softened_s <= onset + 0.5
    if trips:
        assert r.guard_trip_s is not None
        assert r.guard_softened_s < r.guard_trip_s <= r.guard_softened_s + 0.5
        after = r["t_s"] > r.guard_trip_s
        assert np.all(r["p1_cmd_bar"][after] == 0.0) and np.all(r["p2_cmd_bar"][after] == 0.0)
    else:
        assert r.guard_trip_s is None
        assert _onset_s(r, after_s=r.guard_softened_s + 0.5) == float("inf")


def _onset_s(r, after_s: float = 0.0) -> float:
    """When the commands start to swing more than 2 bar peak-to-peak above 5 Hz for three 0.1 s windows
    in a row (a sustained oscillation, not the start's transient)."""
    from scipy import signal

    sos = signal.butter(2, 5.0, btype="highpass", fs=1000.0, output="sos")
    h = signal.sosfilt(sos, r["p1_cmd_bar"] - r["p2_cmd_bar"])
    blocks = h[: h.size // 100 * 100].reshape(-1, 100)
    over = blocks.max(axis=1) - blocks.min(axis=1) > 2.0
    for i in range(int(after_s / 0.1), over.size - 2):
        if over[i] and over[i + 1] and over[i + 2]:
            return i * 0.1
    return float("inf")


def test_CTL_1_guard_stays_quiet_on_fast_plans_and_the_nominal_arm() -> None:
    trap = T.paper_trajectories()["fig17a_trapezoid"].sample(1e-3)
    for ref in (_sine(2.0, 20), np.stack([trap.theta_deg, trap.dtheta_deg_s, trap.ddtheta_deg_s2], axis=1)):
        r = simulate_session(ref, PlantParams(), ControllerParams())
        assert r.guard_softened_s is None and r.guard_trip_s is None
        assert r.guard_peak_bar < 0.8 * GuardParams().on_bar


def test_guard_levels_offline_matches_the_loop_and_refuses_mismatched_input() -> None:
    plant = _with(PlantParams(), 0.006)
    r = simulate_session(_sine(1.0, 3), plant, ControllerParams(), guard=GuardParams(enabled=False))
    levels = guard_levels(r["p1_cmd_bar"] - r["p2_cmd_bar"], r["theta_d_deg"], 1e-3)
    assert levels.max() == 2
    with pytest.raises(ValueError, match="one value each"):
        guard_levels(np.zeros(5), np.zeros(4), 1e-3)
    with pytest.raises(ValueError, match="trip_s"):
        GuardParams(soften_s=0.5, trip_s=0.4)


def test_link_delay_delays_the_commands_by_whole_periods() -> None:
    ref = _sine(1.0, 2)
    a = simulate_session(ref, PlantParams(), ControllerParams())
    b = simulate_session(ref, replace(PlantParams(), link_delay_s=0.005), ControllerParams())
    # the valves see nothing for the first 5 periods, then the same arm responds later
    assert b["p1_bar"][4] == 0.0 and a["p1_bar"][4] > 0.0
    assert not np.allclose(a["theta_deg"], b["theta_deg"])


def test_sustained_oscillation_counts_what_lasts_not_the_start_up_or_the_base_pressure() -> None:
    t = np.arange(0.0, 6.0, 1e-3)
    base = np.full_like(t, 2.0)  # a constant level from t = 0: nothing swings
    burst = base + np.where(t < 1.0, 1.5 * np.sin(2 * np.pi * 20 * t), 0.0)  # the soft start and approach
    lasting = base + np.where((t >= 2.0) & (t < 4.0), 1.5 * np.sin(2 * np.pi * 20 * t), 0.0)
    for cmd, want in ((base, 0.0), (burst, 0.0), (lasting, 2.0)):
        r = {"p1_cmd_bar": cmd, "p2_cmd_bar": 4.0 - cmd}
        got = sustained_oscillation_s(r)  # type: ignore[arg-type]
        assert got == want if want == 0.0 else abs(got - want) <= 0.2 + 1e-9, (want, got)


def test_the_calibration_measures_the_length_noise_and_narrows_the_differentiator_only_where_it_chatters() -> (
    None
):
    nominal = PlantParams()
    cal = run_calibration(nominal).calibration
    assert cal.length_noise_m == pytest.approx(nominal.sensors.length_noise_m, rel=0.4)
    assert cal.length_rate_hz == pytest.approx(nominal.sensors.mocap_rate_hz, rel=0.05)
    assert cal.controller().filter_hz == ControllerParams().filter_hz  # the shipped arm keeps 83 Hz
    s = nominal.sensors
    noisy = replace(
        nominal,
        sensors=replace(s, length_noise_m=5 * s.length_noise_m, angle_noise_deg=3 * s.angle_noise_deg),
    )
    cal = run_calibration(noisy).calibration
    assert cal.length_noise_m == pytest.approx(noisy.sensors.length_noise_m, rel=0.25)
    ctrl = cal.controller()
    assert ctrl.filter_hz < 70.0
    ref = _sine(1.0, 12)
    wide = simulate_session(ref, noisy, replace(ctrl, filter_hz=ControllerParams().filter_hz))
    narrowed = simulate_session(ref, noisy, ctrl)
    assert sustained_oscillation_s(wide) > 0.5  # the noise alone would chatter past 2 bar
    assert sustained_oscillation_s(narrowed) == 0.0 and narrowed.guard_softened_s is None
    rmse = lambda r: float(np.sqrt(np.mean(r.error_deg[-5000:] ** 2)))  # noqa: E731
    assert rmse(narrowed) < rmse(wide) + 0.05  # at little cost in tracking (0.05°)
    older = Calibration.from_dict({k: v for k, v in cal.to_dict().items() if not k.startswith("length_")})
    assert older.controller().filter_hz == ControllerParams().filter_hz  # stored before: the shipped one
    assert json.loads(json.dumps(older.to_dict(), allow_nan=False))["length_noise_m"] is None
    assert math.isnan(Calibration.from_dict(older.to_dict()).length_noise_m)  # None read back as not measured


_NOMINAL_CAL = Calibration(
    inertia_kgm2=0.02,
    inertia_se=0.0005,
    damping_nms_per_rad=0.2,
    coulomb_nm=0.1,
    g_sin_nm=0.9,
    g_cos_nm=0.0,
    k_lin_nm_per_rad=0.0,
    c0_nm=0.0,
    holding_angles_deg=(8.0, 20.0, 32.0),
    holding_torque_nm=(0.1, 0.3, 0.5),
    holding_se_nm=0.002,
    gravity_nm=0.9,
    gravity_beta_deg=0.0,
    valve_tau_s=(0.012, 0.012),
    valve_dead_s=(0.001, 0.001),
    valve_fit_r2=(0.999, 0.999),
    sensor_latency_s=0.004,
    fit_r2=0.97,
    theta_min_deg=0.0,
    theta_max_deg=40.0,
)


def _timed(tau_s: float, dead_s: float) -> Calibration:
    """A calibration whose loop has the valves' lag ``tau_s`` and the dead time ``dead_s`` in all."""
    base = _NOMINAL_CAL
    return replace(
        base, valve_tau_s=(tau_s, tau_s), valve_dead_s=(dead_s - base.sensor_latency_s - 0.001,) * 2
    )


def test_CTL_2_time_scale_keeps_the_nominal_phase_lag_whatever_the_mix_of_lag_and_delay() -> None:
    """λ slows the loop so that its lag elements cost the nominal loop's phase at the scaled crossover: a
    dead time costs more phase than a lag of the same length, so of two arms with the same total lag
    the delay-heavy one is scheduled slower than the total alone says, the lag-heavy one faster."""
    from control_core.calibration import NOMINAL_DEAD_S, NOMINAL_VALVE_TAU_S, PHASE_MATCH_HZ

    w = 2 * math.pi * PHASE_MATCH_HZ
    nominal_phase = math.atan(w * NOMINAL_VALVE_TAU_S) + w * NOMINAL_DEAD_S
    assert _timed(NOMINAL_VALVE_TAU_S, NOMINAL_DEAD_S).time_scale() == pytest.approx(1.0, abs=1e-4)
    assert _timed(0.006, NOMINAL_DEAD_S).time_scale() == 1.0  # faster valves than the nominal: never faster
    total = 0.036  # twice the nominal lag: λ = 0.5 by the total alone
    delay_heavy, lag_heavy = _timed(0.010, total - 0.010), _timed(0.030, total - 0.030)
    assert delay_heavy.time_scale() < 0.5 < lag_heavy.time_scale()
    for cal in (delay_heavy, lag_heavy, _timed(0.045, 0.02)):
        lam = cal.time_scale()
        phase = math.atan(lam * w * cal.loop_tau_s) + lam * w * cal.loop_dead_s
        assert phase == pytest.approx(nominal_phase, rel=1e-4)
    # slower valves or more delay: a slower loop
    assert _timed(0.030, 0.010).time_scale() > _timed(0.040, 0.010).time_scale()
    assert _timed(0.030, 0.010).time_scale() > _timed(0.030, 0.020).time_scale()


def test_CTL_2_gains_grow_with_the_square_root_of_a_heavier_arm_and_ki_keeps_the_integral_time() -> None:
    """A heavier arm gets kp, ki, kd ∝ √ρ (ρ = J / J_nominal), not ∝ ρ: the muscles' compliance in series
    with a heavy forearm lowers the resonance the loop must stay clear of. A lighter arm keeps ρ. A slower
    loop (λ < 1) gets kp ∝ λ² and ki ∝ λ² too: the integral time kp/ki stays the nominal one, so a slow
    loop still pushes through the joint's friction on a plateau."""
    from control_core.calibration import NOMINAL_INERTIA_KGM2, ScheduleLaw

    law = ScheduleLaw()
    nominal = replace(_NOMINAL_CAL, inertia_kgm2=NOMINAL_INERTIA_KGM2).controller(law=law).pid1
    heavy = replace(_NOMINAL_CAL, inertia_kgm2=4 * NOMINAL_INERTIA_KGM2).controller(law=law).pid1
    light = replace(_NOMINAL_CAL, inertia_kgm2=0.5 * NOMINAL_INERTIA_KGM2).controller(law=law).pid1
    for g in ("kp", "ki", "kd"):
        assert getattr(heavy, g) == pytest.approx(2.0 * getattr(nominal, g), rel=1e-9)
        assert getattr(light, g) == pytest.approx(0.5 * getattr(nominal, g), rel=1e-9)
    slow = _timed(0.040, 0.012)
    lam = slow.time_scale()
    s = replace(slow, inertia_kgm2=NOMINAL_INERTIA_KGM2).controller(law=law).pid1
    assert s.kp == pytest.approx(nominal.kp * lam**2, rel=1e-9)
    assert s.kp / s.ki == pytest.approx(nominal.kp / nominal.ki, rel=1e-9)


def test_CTL_2_the_loop_compares_the_late_measurement_with_the_reference_of_then() -> None:
    """With 10 ms of motion-capture latency the loop that compares the measurement with the present
    reference makes the late image track: the arm itself leads by the latency (1 Hz: about 0.44° RMSE).
    The calibrated controller compares it with the reference of the measured latency ago."""
    plant = replace(PlantParams(), sensors=replace(PlantParams().sensors, mocap_latency_s=0.010))
    cal = run_calibration(plant).calibration
    assert cal.sensor_latency_s == pytest.approx(0.011, abs=0.002)  # 10 ms and the 500 Hz sample's hold
    ctrl = cal.controller()
    assert ctrl.sensing_delay_s == cal.sensor_latency_s
    ref = _sine(1.0, 30)
    rmse = lambda r: float(np.sqrt(np.mean(r.error_deg[-5000:] ** 2)))  # noqa: E731
    late = rmse(simulate_session(ref, plant, replace(ctrl, sensing_delay_s=0.0)))
    now = rmse(simulate_session(ref, plant, ctrl))
    assert late > 0.3
    assert now < 0.5 * late


def test_the_sensing_delay_shifts_the_desired_contractions_back_along_the_reference() -> None:
    """The desired contractions the muscles' loops see are those of θ_d − L θ̇_d + L² θ̈_d / 2."""
    from control_core.controllers import JointController
    from control_core.plant import Measurement

    th, om, al, L = 20.0, 50.0, -300.0, 0.008  # deg, deg/s, deg/s², s
    meas = Measurement(t_s=0.0, theta_deg=19.0, x1_m=0.01, x2_m=0.02, p1_bar=2.0, p2_bar=2.0, sample_index=0)
    shifted = JointController(ControllerParams(sensing_delay_s=L)).step(meas, (th, om, al), 1e-3)
    back = (th - L * om + 0.5 * L * L * al, om - L * al, al)
    at_then = JointController(ControllerParams()).step(meas, back, 1e-3)
    assert shifted.x1_d_m == pytest.approx(at_then.x1_d_m, abs=1e-12)
    assert shifted.x2_d_m == pytest.approx(at_then.x2_d_m, abs=1e-12)
    assert shifted.x1_d_m != pytest.approx(
        JointController(ControllerParams()).step(meas, (th, om, al), 1e-3).x1_d_m, abs=1e-7
    )
    with pytest.raises(ValueError, match="sensing_delay_s"):
        ControllerParams(sensing_delay_s=0.5)


def _integral_after(params: ControllerParams, rate_deg_s: float, steps: int = 50) -> float:
    from control_core.controllers import JointController
    from control_core.controllers.joint import CS_M1
    from control_core.controllers.pid import Q_I
    from control_core.plant import Measurement

    c = JointController(params)
    meas = Measurement(t_s=0.0, theta_deg=19.0, x1_m=0.012, x2_m=0.02, p1_bar=2.0, p2_bar=2.0, sample_index=0)
    for _ in range(steps):
        c.step(meas, (20.0, rate_deg_s, 0.0), 1e-3)
    return float(c.state[CS_M1 + Q_I])


def test_the_integral_is_boosted_only_while_the_reference_holds_still() -> None:
    plain, boosted = ControllerParams(), ControllerParams(hold_ki_factor=3.0)
    assert _integral_after(plain, 0.0) != 0.0
    assert _integral_after(boosted, 0.0) == pytest.approx(3.0 * _integral_after(plain, 0.0), rel=1e-9)
    assert _integral_after(boosted, 1.0) == pytest.approx(2.0 * _integral_after(plain, 1.0), rel=1e-9)
    assert _integral_after(boosted, 10.0) == pytest.approx(_integral_after(plain, 10.0), rel=1e-9)
    with pytest.raises(ValueError, match="hold_ki_factor"):
        ControllerParams(hold_ki_factor=0.5)


def test_CTL_2_a_slow_loop_pushes_through_plateau_friction() -> None:
    """An arm with 45 ms valves and 6 ms of link delay gets a loop about 2.5 times slower than the
    nominal. Its integral, boosted while the plan holds (ki ∝ λ there, λ² while it moves), brings the arm
    onto the fast convex plan's plateaus (fig. 17d) where friction held it short."""
    plant = replace(_with(PlantParams(), valve_tau=0.045), link_delay_s=0.006)
    cal = run_calibration(plant).calibration
    ctrl = replace(cal.controller(), speed_limit_deg_s=30.0)
    assert (
        ctrl.hold_ki_factor == pytest.approx(1.0 / cal.time_scale(), rel=1e-9) and ctrl.hold_ki_factor > 2.0
    )
    ref = T.paper_trajectories()["fig17d_convex_high"].sample(1e-3)
    ref = np.stack([ref.theta_deg, ref.dtheta_deg_s, ref.ddtheta_deg_s2], axis=1)

    def plateau_error(c: ControllerParams) -> float:
        from control_core.metrics import steady_state_errors

        r = simulate_session(ref, plant, c)
        w = slice(1200, None)
        return float(steady_state_errors(r["t_s"][w], r["theta_d_deg"][w], r["theta_deg"][w]).max())

    boosted, plain = plateau_error(ctrl), plateau_error(replace(ctrl, hold_ki_factor=1.0))
    assert boosted < 0.7 * plain


def test_CTL_2_a_heavy_forearm_after_its_calibration_tracks_without_the_guard() -> None:
    """The moderate preset's forearm triples the arm's inertia. Gains ∝ ρ put its loop into the guard's
    band within 0.2 s of a sinusoid (softened: learning frozen for the session); ∝ √ρ track 2 Hz within
    0.3° with the guard quiet."""
    from control_core.calibration import ScheduleLaw
    from control_core.patient import PATIENT_PRESETS

    plant = replace(PlantParams(), patient=PATIENT_PRESETS["moderate"])
    cal = run_calibration(plant).calibration
    assert cal.inertia_kgm2 > 2.5 * PlantParams().elbow.inertia_kgm2
    rmse = lambda r: float(np.sqrt(np.mean(r.error_deg[-5000:] ** 2)))  # noqa: E731
    for f_hz, within in ((1.0, 0.15), (2.0, 0.3)):
        r = simulate_session(_sine(f_hz, 20), plant, cal.controller())
        assert r.guard_softened_s is None and sustained_oscillation_s(r) == 0.0
        assert rmse(r) < within
    linear = simulate_session(_sine(1.0, 20), plant, cal.controller(law=ScheduleLaw(inertia_exponent=1.0)))
    assert linear.guard_softened_s is not None
