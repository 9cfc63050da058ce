"""PID (eq. 27), CMAC (eqs. 29-39) and the joint controller (eq. 41)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control_core._jit import JIT_ENABLED
from control_core.controllers import (
    CMAC,
    PID,
    CMACConfig,
    ControllerParams,
    JointController,
    PIDGains,
    phi_dense,
)
from control_core.controllers.joint import MODES
from control_core.plant import ArmPlant, Measurement


def test_pid_parts_by_hand() -> None:
    pid = PID(PIDGains(kp=2.0, ki=10.0, kd=0.5, out_min=-10, out_max=10, d_filter_tau_s=0.0))
    pid.step(1.0, 0.0, 0.1)
    out = pid.step(1.0, 0.2, 0.1)
    p, i, d = pid.components
    assert p == pytest.approx(1.6)
    assert i == pytest.approx(10.0 * (1.0 + 0.8) * 0.1)
    assert d == pytest.approx(-0.5 * 0.2 / 0.1)  # derivative on measurement
    assert out == pytest.approx(p + i + d)


def test_pid_no_kick_on_setpoint_step() -> None:
    pid = PID(PIDGains(kp=1.0, kd=5.0, out_min=-100, out_max=100, d_filter_tau_s=0.0))
    pid.step(0.0, 0.0, 0.01)
    pid.step(10.0, 0.0, 0.01)
    assert pid.components[2] == 0.0


def test_pid_integral_clamped_no_windup() -> None:
    pid = PID(PIDGains(kp=0.0, ki=100.0, out_min=-1.0, out_max=1.0))
    for _ in range(1000):
        pid.step(10.0, 0.0, 0.01)
    assert pid.components[1] == 1.0
    for _ in range(2):
        pid.step(-10.0, 0.0, 0.01)
    assert pid.components[1] < 1.0  # recovers at once, nothing wound up beyond the limit


def test_pid_bumpless_manual_to_auto() -> None:
    pid = PID(PIDGains(kp=1.0, ki=1.0, out_min=-5, out_max=5))
    pid.set_auto(False)
    pid.step(0.0, 0.0, 0.01, manual_output=2.0)
    pid.set_auto(True)
    assert pid.step(0.0, 0.0, 0.01) == pytest.approx(2.0)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)), min_size=1, max_size=50),
    st.floats(0.1, 100),
    st.floats(0, 100),
    st.floats(0, 10),
)
def test_pid_output_always_within_limits(seq, kp, ki, kd) -> None:
    pid = PID(PIDGains(kp=kp, ki=ki, kd=kd, out_min=-2.0, out_max=3.0))
    for sp, m in seq:
        assert -2.0 <= pid.step(sp, m, 1e-3) <= 3.0


def test_cmac_local_phi_equals_dense_reference() -> None:
    cfg = CMACConfig(s_min=(0.0, -1.0), s_max=(0.05, 1.0), r=(24, 16))
    c = CMAC(cfg)
    rng = np.random.default_rng(1)
    for _ in range(50):
        s = (float(rng.uniform(-0.005, 0.055)), float(rng.uniform(-1.1, 1.1)))
        np.testing.assert_allclose(c.phi(s), phi_dense(s, cfg), atol=1e-5)  # window truncation < 5e-6


def test_cmac_lookups_equal_the_dense_reference_within_the_window_truncation() -> None:
    """The control step's lookups (cmac_output_at_o, cmac_learn_at_o: windowed, separable, row sums)
    against eqs. 33 and 39 over all n_r fields (phi_dense), inside, at and beyond the input ranges, with
    the weight bound acting. What the window leaves out is below exp(-3²) of a field's peak."""
    from control_core.controllers.cmac import COLS_MAX, TRUNCATION_SIGMAS, cmac_learn_at_o, cmac_output_at_o

    for sigma in (0.8, 1.0, 0.45):
        cfg = CMACConfig(
            s_min=(0.0, -1.0),
            s_max=(0.05, 1.0),
            r=(24, 16),
            sigma_scale=sigma,
            eta=0.3,
            w_max=0.5,
            deadzone=0.01,
        )
        rng = np.random.default_rng(7)
        w = rng.uniform(-0.5, 0.5, cfg.n_r)  # within ±w_max; the large steps below push fields onto the bound
        ref_w = w.copy()
        cv, cols = cfg.packed(), np.zeros(COLS_MAX)
        left_out = 25 * math.exp(-(TRUNCATION_SIGMAS**2))  # a bound on Σ of the fields left out, per unit |w|
        for _ in range(300):
            s = (float(rng.uniform(-0.01, 0.06)), float(rng.uniform(-1.2, 1.2)))
            phi = phi_dense(s, cfg)
            assert abs(cmac_output_at_o(s[0], s[1], cv, 0, w, cols) - ref_w @ phi) <= 0.5 * left_out + 1e-12
            eps, fa = float(rng.choice([0.005, -2.0, 3.0])), float(rng.uniform(0.5, 2.0))  # 0.005: dead zone
            cmac_learn_at_o(s[0], s[1], cv, 0, w, cols, eps, fa)
            if abs(eps) <= cfg.deadzone:
                np.testing.assert_array_equal(w, ref_w)
            else:  # the same step as the dense rule, on every field, within what the window leaves out
                dense = np.clip(ref_w + cfg.eta * eps * fa * phi, -cfg.w_max, cfg.w_max)
                bound = cfg.eta * abs(eps) * fa * math.exp(-(TRUNCATION_SIGMAS**2)) + 1e-12
                np.testing.assert_allclose(w, dense, rtol=0, atol=bound)
            ref_w = w.copy()
        assert np.any(np.abs(w) == cfg.w_max)  # the bound acted


def test_cmac_window_follows_sigma() -> None:
    from control_core.controllers.cmac import window_of

    assert [window_of(s) for s in (0.1, 0.5, 0.8, 1.0)] == [0, 1, 2, 3]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e300])
def test_cmac_window_of_a_non_finite_or_absurd_input_is_empty(bad: float) -> None:
    """No field is active (output 0, no learning) rather than int() of NaN, undefined in compiled code."""
    from control_core.controllers.cmac import COLS_MAX, cmac_learn_at_o, cmac_output_at_o

    cfg = CMACConfig(s_min=(0.0, -1.0), s_max=(0.05, 1.0), r=(24, 16), eta=0.3)
    w = np.full(cfg.n_r, 0.25)
    cv, cols = cfg.packed(), np.zeros(COLS_MAX)
    for s in ((bad, 0.0), (0.02, bad)):
        assert cmac_output_at_o(s[0], s[1], cv, 0, w, cols) == 0.0
        cmac_learn_at_o(s[0], s[1], cv, 0, w, cols, 5.0, 1.0)
        assert np.all(w == 0.25)
        assert CMAC(cfg, weights=w).predict(s) == 0.0


def test_cmac_eq31_field_value_by_hand() -> None:
    cfg = CMACConfig(s_min=(0.0, 0.0), s_max=(1.0, 1.0), r=(10, 10), sigma_scale=1.0)
    phi = phi_dense((0.05, 0.1), cfg)  # halfway between centres 0 and 1 on s1, on centre 1 of s2
    j = 0 * 11 + 1
    assert phi[j] == pytest.approx(math.exp(-(0.05**2) / 0.1**2), rel=1e-12)
    assert cfg.n_r == 121


def test_cmac_delta_rule_eq39_and_weight_roundtrip() -> None:
    cfg = CMACConfig(s_min=(0.0, 0.0), s_max=(1.0, 1.0), r=(10, 10), eta=0.01, w_max=100.0)
    c = CMAC(cfg)
    s = (0.3, 0.7)
    c.update(s, eps=2.0, fa=3.0)
    np.testing.assert_allclose(c.w, 0.01 * 2.0 * 3.0 * phi_dense(s, cfg), atol=0.06 * 5e-6)  # local window
    c2 = CMAC(cfg, weights=c.w)
    assert c2.predict(s) == pytest.approx(c.predict(s))
    with pytest.raises(ValueError, match="shape"):
        CMAC(cfg, weights=np.zeros(3))


@pytest.mark.parametrize("mode", MODES)
def test_check_controller_conformance(mode: str) -> None:
    """Finite, within [0, P_max], deterministic, for every mode, including absurd measurements."""
    outs = []
    for _ in range(2):
        jc = JointController(ControllerParams(mode=mode))
        arm = ArmPlant()
        trace = []
        for i in range(300):
            m = arm.measure()
            cmd = jc.step(m, (20.0 + 5 * math.sin(i / 50), 0.0, 0.0), 1e-3)
            arm.step(cmd.p1_bar, cmd.p2_bar, 1e-3)
            trace.append((cmd.p1_bar, cmd.p2_bar))
        outs.append(np.array(trace))
        assert np.all((outs[-1] >= 0) & (outs[-1] <= 6.0))
    np.testing.assert_array_equal(outs[0], outs[1])


@pytest.mark.skipif(
    not JIT_ENABLED,
    reason="plain Python's math raises on inf (math domain error) where the compiled kernels the engine "
    "runs return NaN, as C does; LIM-1 is about the compiled path",
)
@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=3, max_size=30))
def test_LIM_1_non_finite_or_absurd_inputs_never_reach_the_valves(values) -> None:
    jc = JointController()
    for i in range(0, len(values) - 2, 3):
        m = Measurement(0.0, values[i], values[i + 1], values[i + 2], 0.0, 0.0, i)
        cmd = jc.step(m, (values[i], values[i + 1], values[i + 2]), 1e-3)
        assert 0.0 <= cmd.p1_bar <= 6.0 and 0.0 <= cmd.p2_bar <= 6.0


def test_speed_limited_cascade_limits_reference_speed() -> None:
    jc = JointController(ControllerParams(speed_limit_deg_s=20.0))
    arm = ArmPlant()
    prev = None
    for _ in range(500):
        cmd = jc.step(arm.measure(), (40.0, 0.0, 0.0), 1e-3)
        if prev is not None:
            assert abs(cmd.theta_r_deg - prev) / 1e-3 <= 20.0 + 1e-6
        prev = cmd.theta_r_deg
        arm.step(cmd.p1_bar, cmd.p2_bar, 1e-3)


def test_weights_save_and_load() -> None:
    jc = JointController()
    w = np.random.default_rng(0).normal(size=jc.get_weights().shape)
    jc.set_weights(w)
    np.testing.assert_array_equal(JointController(weights=jc.get_weights()).get_weights(), w)
    with pytest.raises(ValueError, match="non-finite"):
        jc.set_weights(np.full_like(w, np.nan))


def test_bad_controller_params_name_the_field() -> None:
    with pytest.raises(ValueError, match="mode"):
        ControllerParams(mode="fuzzy")
    with pytest.raises(ValueError, match="kp"):
        PIDGains(kp=-1.0)
    with pytest.raises(ValueError, match="eta"):
        CMACConfig(s_min=(0, 0), s_max=(1, 1), eta=float("nan"))
