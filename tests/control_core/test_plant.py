"""The simulated arm: conformance, rest angle, muscles only pull, hard stops, determinism, and the
compiled kernel against the plain-Python reference and against solve_ivp."""

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from control_core import plant as P
from control_core.patient import PATIENT_PRESETS
from control_core.plant import ArmPlant, PlantParams, dynamics, rest_angle_deg
from control_core.sensors import SensorParams
from control_core.valves import ValveParams


def check_plant(params: PlantParams, steps: int = 300) -> None:
    """Conformance: finite, within range and caps, deterministic."""
    runs = []
    for _ in range(2):
        arm = ArmPlant(params)
        trace = []
        for i in range(steps):
            p1 = 6.0 * (i % 100 < 50)
            arm.step(p1, 6.0 - p1, 1e-3)
            m = arm.measure()
            trace.append((m.theta_deg, m.x1_m, m.x2_m, m.p1_bar, m.p2_bar))
        tr = np.array(trace)
        assert np.all(np.isfinite(tr))
        ts = arm.true_state()
        assert params.elbow.theta_min_deg <= ts.theta_deg <= params.elbow.theta_max_deg
        assert 0.0 <= ts.p1_bar <= params.valves.supply_bar + 1e-9
        runs.append(tr)
    np.testing.assert_array_equal(runs[0], runs[1])


@pytest.mark.parametrize("patient", list(PATIENT_PRESETS))
@pytest.mark.parametrize("valve", ["proportional", "onoff_pwm"])
def test_conformance_over_presets(patient: str, valve: str) -> None:
    check_plant(PlantParams(patient=PATIENT_PRESETS[patient], valves=ValveParams(mode=valve)))


def test_vented_arm_rests_at_about_2_5_deg() -> None:
    assert rest_angle_deg(PlantParams()) == pytest.approx(2.5, abs=0.05)
    arm = ArmPlant()
    for _ in range(500):
        arm.step(0.0, 0.0, 1e-3)
    assert arm.true_state().theta_deg == pytest.approx(2.5, abs=0.05)


def test_muscles_only_pull_vented_tension_is_zero_when_slack() -> None:
    mp = P._pam.pack(PlantParams().elbow.biceps)
    assert P.tension_k(0.02, 0.0, np.zeros(10), mp) == 0.0
    assert P.tension_k(0.02, 4.0, np.zeros(10), mp) > 0.0


def test_hard_stops_hold_at_device_range() -> None:
    arm = ArmPlant()
    for _ in range(1500):
        arm.step(6.0, 0.0, 1e-3)
    assert arm.true_state().theta_deg == pytest.approx(60.0, abs=1e-9)
    for _ in range(1500):
        arm.step(0.0, 6.0, 1e-3)
    assert arm.true_state().theta_deg == pytest.approx(-10.0, abs=1e-9)


def test_coulomb_friction_sticks_without_chatter() -> None:
    """Balanced pressures near rest: velocity stays exactly zero step after step."""
    params = PlantParams(sensors=SensorParams.ideal())
    arm = ArmPlant(params)
    for _ in range(200):
        arm.step(0.0, 0.0, 1e-3)
    th0 = arm.true_state().theta_deg
    for _ in range(200):
        arm.step(0.0, 0.0, 1e-3)
        assert arm.true_state().omega_deg_s == 0.0
    assert arm.true_state().theta_deg == th0


def test_compiled_kernel_equals_plain_python() -> None:
    pp = P.pack_plant(PlantParams())
    s1 = np.zeros(P.STATE_LEN)
    s1[P.S_TH] = math.radians(2.5)
    s2 = s1.copy()
    for i in range(50):
        P.plant_step_kernel(s1, 3.0 + (i % 7) * 0.3, 1.0, 1e-3, 0.1, 0.3, pp)
        P.plant_step_kernel.py_func(s2, 3.0 + (i % 7) * 0.3, 1.0, 1e-3, 0.1, 0.3, pp)
    np.testing.assert_allclose(s1, s2, rtol=1e-12, atol=1e-15)


def test_the_kinematics_cache_returns_what_a_computation_would() -> None:
    """The packed plant caches the kinematics of the last angle (the pose recorded after a step is where
    the next step starts). A hit must give the computed numbers; any other angle, e.g. after a reset or
    a state written from outside, is computed afresh."""
    arm = ArmPlant(PlantParams())
    ev = arm.packed[P.PO_ELBOW : P.PO_BIC]
    for i in range(120):
        if i == 40:
            arm.reset(30.0)
        if i == 80:
            arm.state[P.S_TH] = math.radians(12.0)  # behind the plant's back: not the angle cached
        arm.step(2.0 + (i % 9) * 0.4, 1.5, 1e-3)
        x1, x2, _, _ = P.kinematics_k(arm.state[P.S_TH], ev)
        assert (arm.hist[arm.head, P.H_X1], arm.hist[arm.head, P.H_X2]) == (x1, x2)
        cached = arm.packed[P.PO_KCACHE : P.PO_KCACHE + 6]
        assert cached[P.KC_TH] == arm.state[P.S_TH] and tuple(cached[1:]) == P.kinematics_sc_o(
            arm.state[P.S_TH], arm.packed, P.PO_ELBOW
        )


def test_kernel_matches_solve_ivp_reference_without_friction() -> None:
    """With friction and stops out of the way, the substep integrator agrees with RK45 on dynamics()."""
    e = PlantParams().elbow
    e = replace(e, biceps=replace(e.biceps, zeta_n=0.0), triceps=replace(e.triceps, zeta_n=0.0))
    params = PlantParams(elbow=e, substep_s=2e-5)
    arm = ArmPlant(params)
    arm.reset(20.0)
    n1 = e.biceps.order
    x = np.zeros(4 + 2 * n1)
    x[0] = math.radians(20.0)
    u = np.array([3.0, 2.0])
    for _ in range(200):
        arm.step(u[0], u[1], 1e-3)
    sol = solve_ivp(dynamics, (0.0, 0.2), x, args=(u, params, 1e-6), rtol=1e-9, atol=1e-12, method="LSODA")
    assert arm.true_state().theta_deg == pytest.approx(math.degrees(sol.y[0, -1]), abs=0.02)


def test_sensor_latency_and_hold() -> None:
    params = PlantParams(
        sensors=SensorParams(
            mocap_rate_hz=250.0,
            mocap_latency_s=0.004,
            angle_noise_deg=0.0,
            length_noise_m=0.0,
            pressure_noise_bar=0.0,
        )
    )
    arm = ArmPlant(params)
    seen = []
    for _ in range(40):
        arm.step(6.0, 0.0, 1e-3)
        seen.append(arm.measure().sample_index)
    assert sorted(set(seen)) == list(range(11))  # 250 Hz over t = 1..40 ms: a new sample every 4 periods


def test_sensor_noise_pairs_are_standard_normal_independent_and_reproducible() -> None:
    """Both halves of each Box-Muller transform are used (normal_pair_k): each half is N(0, 1), the two
    are uncorrelated, and a (seed, counter) gives the same pair on every call."""
    from control_core.sensors import normal_pair_k

    z = np.array([normal_pair_k(7, k) for k in range(20_000)])
    assert np.all(np.abs(z.mean(axis=0)) < 0.03) and np.all(np.abs(z.std(axis=0) - 1.0) < 0.03)
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 0.03
    assert abs(np.corrcoef(z[:-1, 0], z[1:, 0])[0, 1]) < 0.03  # neighbouring counters too
    assert normal_pair_k(7, 123) == normal_pair_k(7, 123) != normal_pair_k(8, 123)


def test_the_square_roots_that_replace_a_sine_agree_with_the_sine() -> None:
    """Two sines come from their cosines (a square root is cheaper than a second libm call): the second
    Box-Muller deviate, and the kinematics' sin α (eq. 5's moment arm). Both against math.sin."""
    from control_core.elbow import E_A, E_ALPHA0, E_B
    from control_core.sensors import _splitmix64, normal_pair_k

    mix = getattr(_splitmix64, "py_func", _splitmix64)
    with np.errstate(over="ignore"):
        for k in list(range(2000)) + [2**40 + 3]:
            base = np.uint64(7) * np.uint64(0x100000001B3) + np.uint64(k) * np.uint64(2)
            u1 = (float(mix(base) >> np.uint64(11)) + 0.5) / 9007199254740992.0
            u2 = (float(mix(base + np.uint64(1)) >> np.uint64(11)) + 0.5) / 9007199254740992.0
            r = math.sqrt(-2.0 * math.log(u1))
            z0, z1 = normal_pair_k(7, k)
            assert z0 == pytest.approx(r * math.cos(2 * math.pi * u2), rel=1e-15, abs=1e-15)
            assert z1 == pytest.approx(r * math.sin(2 * math.pi * u2), abs=1e-7)
    ev = P.pack_elbow(PlantParams().elbow)
    a, b = ev[E_A], ev[E_B]
    for th in np.radians(np.linspace(-10.0, 60.0, 141)):
        al = ev[E_ALPHA0] - th
        l1 = math.sqrt(a * a + b * b - 2 * a * b * math.cos(al))
        _, _, m1, _ = P.kinematics_k(th, ev)
        assert m1 == pytest.approx(a * b * math.sin(al) / l1, rel=1e-14)


def test_bad_plant_input_names_the_field() -> None:
    with pytest.raises(ValueError, match="substep_s"):
        PlantParams(substep_s=-1.0)
    with pytest.raises(ValueError, match="mocap_rate_hz"):
        SensorParams(mocap_rate_hz=0.0)
    with pytest.raises(ValueError, match="mode"):
        ValveParams(mode="magic")
    with pytest.raises(ValueError, match="theta0_deg"):
        ArmPlant().reset(170.0)
    with pytest.raises(ValueError, match="unknown plant parameter"):
        PlantParams.from_dict({"elbw": {}})
