"""Kinematics of the antagonistic elbow against hand-computed values (eqs. 1-5, 21)."""

import math

import numpy as np
import pytest

from control_core.elbow import ElbowParams, biceps_length, contractions, moment_arm_biceps, triceps_length


@pytest.fixture
def e() -> ElbowParams:
    return ElbowParams()


def test_eq3_biceps_length_by_hand(e: ElbowParams) -> None:
    th = math.radians(30.0)
    l11 = 0.20 - (0.025 * math.sin(th) - 0.02 * math.cos(th))
    l12 = 0.025 * math.cos(th) + 0.02 * math.sin(th) - 0.025
    assert biceps_length(th, e) == pytest.approx(math.hypot(l11, l12), rel=1e-12)


def test_eq1_equals_eq3_at_zero_when_d1_equals_d2(e: ElbowParams) -> None:
    assert e.l10_m == pytest.approx(e.d5_m + e.d6_m, rel=1e-12)


def test_eq5_moment_arm_is_minus_dL1_dtheta(e: ElbowParams) -> None:
    for deg in (-10.0, 0.0, 25.0, 60.0):
        th, h = math.radians(deg), 1e-6
        numeric = -(biceps_length(th + h, e) - biceps_length(th - h, e)) / (2 * h)
        assert moment_arm_biceps(th, e) == pytest.approx(numeric, rel=1e-6)


def test_eq5_law_of_cosines_matches_eq3(e: ElbowParams) -> None:
    a, b = math.hypot(e.d1_m, e.d5_m), math.hypot(e.d2_m, e.d6_m)
    th = math.radians(45.0)
    al = math.pi - math.atan(e.d1_m / e.d5_m) - math.atan(e.d2_m / e.d6_m) - th
    assert biceps_length(th, e) == pytest.approx(
        math.sqrt(a * a + b * b - 2 * a * b * math.cos(al)), rel=1e-12
    )


def test_eq2_triceps_length_and_contraction_signs(e: ElbowParams) -> None:
    assert triceps_length(math.radians(10), e) == pytest.approx(0.22 + 0.022 * math.radians(10), rel=1e-12)
    x1a, x2a = contractions(0.0, e)
    x1b, x2b = contractions(math.radians(30), e)
    assert x1b > x1a  # flexion shortens the biceps (contraction grows)
    assert x2b < x2a  # and lengthens the triceps


def test_contraction_stays_within_muscle_limits_over_device_range(e: ElbowParams) -> None:
    th = np.radians(np.linspace(e.theta_min_deg, e.theta_max_deg, 101))
    for x, m in zip(contractions(th, e), (e.biceps, e.triceps), strict=True):
        assert np.all(x <= m.contraction_max_m)
        assert np.all(x >= -m.stretch_max_m)


@pytest.mark.parametrize(
    ("field", "value"), [("d3_m", -0.01), ("inertia_kgm2", float("nan")), ("theta_max_deg", -20.0)]
)
def test_bad_elbow_parameter_names_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        ElbowParams(**{field: value})


def test_moment_arm_rate_matches_finite_difference(e: ElbowParams) -> None:
    from control_core.elbow import pack_elbow
    from control_core.plant import moment_arm_rate_k

    ev = pack_elbow(e)
    for deg in (-10.0, 10.0, 45.0, 60.0):
        th, h = math.radians(deg), 1e-6
        numeric = (moment_arm_biceps(th + h, e) - moment_arm_biceps(th - h, e)) / (2 * h)
        assert moment_arm_rate_k(th, moment_arm_biceps(th, e), ev) == pytest.approx(numeric, rel=1e-5)


def test_kinematics_rate_is_the_kinematics_and_the_moment_arm_rate(e: ElbowParams) -> None:
    """The controller's one-cos mapping (kinematics_rate_o) gives kinematics_o's contractions and moment
    arms exactly, and moment_arm_rate_o's d l_F/dθ, over the device range and beyond it."""
    from control_core.elbow import pack_elbow
    from control_core.plant import kinematics_o, kinematics_rate_o, moment_arm_rate_o

    ev = pack_elbow(e)
    for deg in np.linspace(-20.0, 80.0, 401):
        th = math.radians(float(deg))
        x1, x2, m1, m2, dm1 = kinematics_rate_o(th, ev, 0)
        assert (x1, x2, m1, m2) == kinematics_o(th, ev, 0)
        assert dm1 == moment_arm_rate_o(th, m1, ev, 0)
