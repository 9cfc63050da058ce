"""control_core.pam: eqs. 8-20 against hand-computed values, the friction treatment, presets, bad input."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from control_core import pam
from control_core.pam import (
    MAX_ORDER,
    PRESETS,
    PamParams,
    active_force,
    dynamics,
    load_pam,
    pack,
    pam_substep_k,
    simulate_pam,
    simulate_pam_k,
    state_space,
)

TABLE1 = load_pam("paper-table1")
DMSP = load_pam("dmsp-10-200n")


def check_pam(params: PamParams) -> None:
    """Conformance of one parameter set: shapes, finite outputs, F_active ≥ 0, end stops, determinism."""
    n = params.order
    a, b, c = state_space(params)
    assert a.shape == (n + 2, n + 2) and b.shape == (n + 2, 1) and c.shape == (1, n + 2)
    assert np.all(np.isfinite(a))
    # A passive spring-dashpot chain: no eigenvalue in the right half plane.
    assert np.max(np.linalg.eigvals(a).real) <= 1e-9 * np.max(np.abs(a))
    xs = np.linspace(-0.01, 0.06, 41)
    ps = np.linspace(0.0, params.p_cap_bar, 17)
    f = active_force(xs[:, None], ps[None, :], params)
    assert np.all(np.isfinite(f)) and np.all(f >= 0.0)
    t = np.linspace(0.0, 2.0, 401)
    p_in = 0.5 * params.p_max_bar * (1.0 - np.cos(2 * np.pi * 1.0 * t))
    f_in = 10.0 * np.sin(2 * np.pi * 1.5 * t)
    for kw in ({"pressure_bar": p_in}, {"force_n": f_in}):
        r1 = simulate_pam(t, params, **kw)
        r2 = simulate_pam(t, params, **kw)
        assert r1.x_m.shape == t.shape and r1.v_mps.shape == t.shape
        assert np.all(np.isfinite(r1.x_m)) and np.all(np.isfinite(r1.v_mps))
        assert np.array_equal(r1.x_m, r2.x_m) and np.array_equal(r1.v_mps, r2.v_mps)
        assert r1.x_m[0] == 0.0 and r1.v_mps[0] == 0.0
        if params.contraction_max_m is not None:
            assert r1.x_m.max() <= params.contraction_max_m
        if params.stretch_max_m is not None:
            assert r1.x_m.min() >= -params.stretch_max_m


# Table 1 as printed diverges in a simulation (x ~ 1e227 m after 2 s; docs/model.md): compiled code
# overflows silently, and numpy's scalars in the plain-Python path (REHAB_NO_JIT=1) warn on the same
# overflow and on the inf - inf that follows it.
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_conforms(name: str) -> None:
    check_pam(load_pam(name))


# --- eqs. 15-17 ----------------------------------------------------------------------------------------


def test_state_space_table1_matches_eq15_by_hand() -> None:
    a, b, c = state_space(TABLE1)
    m = 0.0893
    expected = np.array(
        [
            [-1.49 / 0.06, 0, 0, 0, 0, 1],
            [0, -0.328 / 0.09, 0, 0, 0, 1],
            [0, 0, -7.144e-3 / 0.447, 0, 0, 1],
            [0, 0, 0, -2.5e-4 / 0.857, 0, 1],
            [0, 0, 0, 0, 0, 1],
            [-1.49 / m, -0.328 / m, -7.144e-3 / m, -2.5e-4 / m, -0.1768 / m, 0],
        ]
    )
    np.testing.assert_allclose(a, expected, rtol=1e-15)
    # A few entries written out as decimals (hand arithmetic), so the test does not share the formula.
    assert a[0, 0] == pytest.approx(-24.833333, rel=1e-6)
    assert a[5, 0] == pytest.approx(-16.685330, rel=1e-6)
    assert a[5, 4] == pytest.approx(-1.979843, rel=1e-6)
    np.testing.assert_array_equal(b, np.array([[0, 0, 0, 0, 0, 1.0]]).T)  # eq. 16
    np.testing.assert_array_equal(c, np.array([[0, 0, 0, 0, 1.0, 0]]))  # eq. 17


def test_state_space_order_2_by_hand() -> None:
    p = PamParams(
        name="n2",
        m_eq_kg=0.5,
        zeta_n=1.0,
        k_n_per_m=100.0,
        k_h_n_per_m=(200.0, 50.0),
        c_h_ns_per_m=(4.0, 25.0),
        fa_coef=(0.0, 0.0, 100.0),
        fb_coef=(0.0, 0.0, 0.0),
    )
    a, b, c = state_space(p)
    expected = np.array(
        [
            [-50.0, 0.0, 0.0, 1.0],
            [0.0, -2.0, 0.0, 1.0],
            [0.0, 0.0, 0.0, 1.0],
            [-400.0, -100.0, -200.0, 0.0],
        ]
    )
    np.testing.assert_array_equal(a, expected)
    np.testing.assert_array_equal(b[:, 0], [0, 0, 0, 1.0])
    np.testing.assert_array_equal(c[0], [0, 0, 1.0, 0])


def test_state_space_order_1_and_max() -> None:
    base = dataclasses.replace(DMSP, k_h_n_per_m=(10.0,), c_h_ns_per_m=(2.0,))
    a, _, _ = state_space(base)
    np.testing.assert_allclose(a, [[-5.0, 0, 1], [0, 0, 1], [-10.0 / 0.05, -300.0 / 0.05, 0]])
    big = dataclasses.replace(DMSP, k_h_n_per_m=(1.0,) * MAX_ORDER, c_h_ns_per_m=(1.0,) * MAX_ORDER)
    assert state_space(big)[0].shape == (MAX_ORDER + 2, MAX_ORDER + 2)


def test_dynamics_is_eq8_9() -> None:
    # X = [x1 x2 x3 x4 x xdot]; by hand for Table 1 with xdot > 0 (friction -ζ).
    state = np.array([0.01, -0.02, 0.03, 0.0, 0.05, 0.2])
    d = dynamics(0.0, state, 5.0, TABLE1)
    m = 0.0893
    np.testing.assert_allclose(
        d[:4], 0.2 - np.array([1.49 / 0.06, 0.328 / 0.09, 7.144e-3 / 0.447, 0]) * [0.01, -0.02, 0.03, 0.0]
    )
    assert d[4] == 0.2
    acc = (-0.1768 * 0.05 - (1.49 * 0.01 - 0.328 * 0.02 + 7.144e-3 * 0.03) + 5.0 - 0.0700597) / m
    assert d[5] == pytest.approx(acc, rel=1e-12)


# --- force map (eqs. 19-20) ----------------------------------------------------------------------------


def test_force_map_eq20_hand_values() -> None:
    # f_a(0.02) = -14.046·0.0004 + 31.265·0.02 + 39.584 = 40.2036816 N/bar
    # f_b(0.02) = 56.842·0.0004 - 183.05·0.02 - 17.489 = -21.1272632 N
    assert pam.fa(0.02, TABLE1) == pytest.approx(40.2036816, abs=1e-9)
    assert pam.fb(0.02, TABLE1) == pytest.approx(-21.1272632, abs=1e-9)
    assert active_force(0.02, 3.0, TABLE1) == pytest.approx(99.4837816, abs=1e-9)
    # x = 0, P = 6: 6·39.584 - 17.489 = 220.015 N
    assert active_force(0.0, 6.0, TABLE1) == pytest.approx(220.015, abs=1e-9)
    # vented: f_b(0) = -17.489 < 0, so the muscle pushes nothing: clamp to 0 (eq. 12, F_active ≥ 0)
    assert active_force(0.0, 0.0, TABLE1) == 0.0
    assert active_force(0.02, 0.4, TABLE1) == 0.0  # 0.4·40.20 - 21.13 < 0
    # dmsp preset: 6·105 - 10 = 620 N at 0 % contraction (docs/model.md: ~630 N)
    assert active_force(0.0, 6.0, DMSP) == pytest.approx(620.0)


def test_table1_sign_decision_fb_constant_negative() -> None:
    # Table 1 prints +17.489, eq. 20 prints -17.489: the preset follows eq. 20 (the vented muscle pulls 0).
    assert TABLE1.fb_coef == (56.842, -183.05, -17.489)
    assert TABLE1.fa_coef == (-14.046, 31.265, 39.584)


def test_force_map_vectorised_and_kernel_agree() -> None:
    x = np.linspace(-0.01, 0.05, 13)
    p = np.linspace(0.0, 8.0, 13)
    f = active_force(x, p, DMSP)
    pp = pack(DMSP)
    assert f.shape == (13,)
    np.testing.assert_allclose(f, [pam.active_force_k(xi, pi, pp) for xi, pi in zip(x, p, strict=True)])


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-0.05, 0.2, allow_nan=False),
    p=st.floats(0.0, 8.0, allow_nan=False),
    name=st.sampled_from(PRESETS),
)
def test_active_force_never_negative(x: float, p: float, name: str) -> None:
    params = load_pam(name)
    f = float(active_force(x, p, params))
    assert f >= 0.0 and math.isfinite(f)
    assert pam.active_force_k(x, p, pack(params)) >= 0.0


# --- friction at ẋ = 0 (the kernel) --------------------------------------------------------------------


def _state(params: PamParams, x: float = 0.0, v: float = 0.0) -> np.ndarray:
    s = np.zeros(2 + MAX_ORDER)
    s[0], s[1] = x, v
    return s


@pytest.mark.parametrize("params", [TABLE1, DMSP], ids=["paper-table1", "dmsp"])
@pytest.mark.parametrize("frac", [0.0, 0.5, 0.99, -0.99])
def test_sticks_exactly_below_zeta(params: PamParams, frac: float) -> None:
    pp = pack(params)
    s = _state(params)
    f = frac * params.zeta_n
    for _ in range(5000):
        pam_substep_k(s, f, False, 1e-4, pp)
        assert s[1] == 0.0 and s[0] == 0.0
    assert np.all(s[2:] == 0.0)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_slides_above_zeta_with_acceleration_f_minus_zeta_over_m(sign: float) -> None:
    p = TABLE1  # k, k_h are tiny: over a few ms the spring forces are negligible
    pp = pack(p)
    f = sign * 3.0 * p.zeta_n
    dt = 1e-5
    s = _state(p)
    pam_substep_k(s, f, False, dt, pp)
    acc = sign * (3.0 - 1.0) * p.zeta_n / p.m_eq_kg
    assert s[1] == pytest.approx(acc * dt, rel=1e-12)
    for _ in range(199):
        pam_substep_k(s, f, False, dt, pp)
    t = 200 * dt
    assert s[1] == pytest.approx(acc * t, rel=1e-4)
    assert s[0] == pytest.approx(0.5 * acc * t * t, rel=2e-2)


def test_coulomb_friction_sticks_without_chatter() -> None:
    """Push, release: the muscle slides back, stops where |net force| ≤ ζ and stays (creep aside)."""
    p = DMSP
    pp = pack(p)
    s = _state(p)
    dt = 1e-4
    v = []
    f_net = []  # the non-friction force acting during each step
    for i in range(30000):
        f = 8.0 if i < 10000 else 0.0
        f_net.append(f - p.k_n_per_m * s[0] - pam.maxwell_force_k(s[2:], pp))
        pam_substep_k(s, f, False, dt, pp)
        v.append(s[1])
    v = np.array(v)
    f_net = np.array(f_net)
    sgn = np.sign(v)
    nz = sgn[sgn != 0]
    flips = int(np.count_nonzero(np.diff(nz) != 0))
    # a damped return has at most a handful of reversals; chattering would give thousands
    assert flips <= 4
    # a reversal within one step (no stick in between) only happens when |net force| > ζ: physical
    direct = np.nonzero(sgn[1:] * sgn[:-1] < 0)[0] + 1
    assert np.all(np.abs(f_net[direct]) > p.zeta_n)
    # whenever the muscle was at rest and |net force| ≤ ζ, it stayed at rest
    was_rest = np.r_[True, v[:-1] == 0.0]
    held = was_rest & (np.abs(f_net) <= p.zeta_n)
    assert held.sum() > 1000 and np.all(v[held] == 0.0)
    # it ends stuck: final net spring force within ζ and velocity exactly 0
    assert v[-1] == 0.0
    net = p.k_n_per_m * s[0] + pam.maxwell_force_k(s[2:], pp)
    assert abs(net) <= p.zeta_n + 1e-9


def test_stick_slip_under_slow_oscillation_does_not_chatter() -> None:
    t = np.arange(0.0, 10.0, 1e-3)
    f = 1.5 * DMSP.zeta_n * np.sin(2 * np.pi * 0.5 * t)
    r = simulate_pam(t, DMSP, force_n=f)
    sgn = np.sign(r.v_mps)
    assert not np.any(sgn[1:] * sgn[:-1] < 0)
    nz = sgn[sgn != 0]
    # two reversals per period over 5 periods
    assert np.count_nonzero(np.diff(nz) != 0) <= 12
    assert np.count_nonzero(r.v_mps == 0.0) > 100  # it does stick near each reversal


# --- the kernel against scipy's solve_ivp of `dynamics` ------------------------------------------------


def test_kernel_matches_solve_ivp_away_from_zero_velocity() -> None:
    """A segment with ẋ > 0 throughout (sign(ẋ) constant): dmsp, order 4, no end stops, ramp force.

    The kernel is first order (semi-implicit Euler with an exact Maxwell update, force held over each
    step). Measured at dt = 1e-5 s over 0.1 s: x within 3e-5 of the travel, ẋ within 7e-4 of its range
    (the error sits in the initial transient), x_h within 2e-6. Asserted: 1e-4, 2e-3 and 1e-4.
    """
    p = dataclasses.replace(DMSP, contraction_max_m=None, stretch_max_m=None)
    x0, v0 = 0.0, 0.3
    t_end, dt = 0.1, 1e-5

    def force(t: float) -> float:
        return 5.0 + 300.0 * t

    sol = solve_ivp(
        lambda t, y: dynamics(t, y, force(t), p),
        (0.0, t_end),
        np.r_[np.zeros(p.order), x0, v0],
        method="LSODA",
        rtol=1e-10,
        atol=1e-12,
        dense_output=True,
    )
    assert sol.success
    pp = pack(p)
    s = _state(p, x0, v0)
    n = round(t_end / dt)
    ts = np.arange(1, n + 1) * dt
    xs = np.empty(n)
    vs = np.empty(n)
    for i in range(n):
        pam_substep_k(s, force(i * dt), False, dt, pp)
        xs[i], vs[i] = s[0], s[1]
    ref = sol.sol(ts)
    xh_ref = sol.sol(t_end)[: p.order]
    assert ref[-1].min() > 0.05, "precondition: the segment stays away from ẋ = 0"
    assert vs.min() > 0.05
    np.testing.assert_array_less(np.abs(xs - ref[p.order]), 1e-4 * np.ptp(ref[p.order]))
    np.testing.assert_array_less(np.abs(vs - ref[p.order + 1]), 2e-3 * np.ptp(ref[p.order + 1]))
    assert np.all(np.abs(s[2 : 2 + p.order] - xh_ref) < 1e-4 * np.abs(ref[: p.order]).max(axis=1))


def test_compiled_kernel_equals_reference_path() -> None:
    py = getattr(simulate_pam_k, "py_func", None)
    if py is None or py is simulate_pam_k:
        pytest.skip("JIT disabled: the reference path is the only path")
    t = np.linspace(0.0, 0.3, 61)
    u = 3.0 * (1 - np.cos(2 * np.pi * 3 * t))
    pp = pack(DMSP)
    # the kernel starts from the contraction in out_x[0], so both paths get the same start
    out = [np.zeros_like(t) for _ in range(4)]
    simulate_pam_k(t, u, True, 1e-4, pp, out[0], out[1])
    py(t, u, True, 1e-4, pp, out[2], out[3])
    # LLVM's libm and CPython's differ in the last bits on some CPUs, and 3000 integration steps grow
    # that; a wrong branch or term in either path differs by millimetres, far above these bounds
    np.testing.assert_allclose(out[0], out[2], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out[1], out[3], rtol=1e-9, atol=1e-10)


# --- end stops, zero-order hold, determinism -----------------------------------------------------------


def test_dmsp_end_stops_hold() -> None:
    t = np.linspace(0.0, 2.0, 2001)
    cap = simulate_pam(t, DMSP, pressure_bar=np.full_like(t, 8.0))
    assert cap.x_m.max() <= DMSP.contraction_max_m  # at the cap it contracts to about 25 %
    assert cap.x_m[-1] > 0.9 * DMSP.contraction_max_m
    pull = simulate_pam(t, DMSP, force_n=np.full_like(t, 500.0))
    assert pull.x_m.max() == DMSP.contraction_max_m
    assert np.all(pull.x_m <= DMSP.contraction_max_m)
    assert np.all(pull.v_mps[pull.x_m == DMSP.contraction_max_m] <= 0.0)
    push = simulate_pam(t, DMSP, force_n=np.full_like(t, -500.0))
    assert push.x_m.min() == -DMSP.stretch_max_m
    assert np.all(push.x_m >= -DMSP.stretch_max_m)
    assert np.all(push.v_mps[push.x_m == -DMSP.stretch_max_m] >= 0.0)


def test_table1_has_no_end_stops() -> None:
    assert TABLE1.contraction_max_m is None and TABLE1.stretch_max_m is None
    t = np.linspace(0.0, 0.5, 51)
    r = simulate_pam(t, TABLE1, force_n=np.full_like(t, 50.0))
    assert r.x_m[-1] > 50.0  # 50 N on 0.09 kg with k ≈ 0.18 N/m: it just keeps going


def test_zero_order_hold_between_samples() -> None:
    """A step that changes at a sample takes effect over the following interval only."""
    t = np.array([0.0, 0.1, 0.2])
    r = simulate_pam(t, DMSP, force_n=np.array([0.0, 8.0, 0.0]))
    assert r.x_m[1] == 0.0 and r.v_mps[1] == 0.0  # u[0] = 0 held over [0, 0.1)
    assert r.x_m[2] > 0.0
    r2 = simulate_pam(t, DMSP, force_n=np.array([0.0, 8.0, 1e6]))  # the last sample is never applied
    assert np.array_equal(r.x_m, r2.x_m)


def test_simulation_is_deterministic_and_substep_independent_of_sampling() -> None:
    t = np.linspace(0.0, 3.0, 3001)
    f = 6.0 * (1 - np.cos(2 * np.pi * 0.7 * t))
    a = simulate_pam(t, DMSP, force_n=f)
    b = simulate_pam(t, DMSP, force_n=f)
    assert np.array_equal(a.x_m, b.x_m) and np.array_equal(a.v_mps, b.v_mps)
    coarse = simulate_pam(t[::10], DMSP, force_n=f[::10])  # ZOH at 100 Hz: close to 1 kHz input
    assert np.max(np.abs(coarse.x_m - a.x_m[::10])) < 0.05 * np.ptp(a.x_m)


def test_simulate_pam_bad_input() -> None:
    t = np.linspace(0, 1, 11)
    with pytest.raises(ValueError, match="exactly one input"):
        simulate_pam(t, DMSP)
    with pytest.raises(ValueError, match="exactly one input"):
        simulate_pam(t, DMSP, force_n=t, pressure_bar=t)
    with pytest.raises(ValueError, match="'t'.*strictly increasing"):
        simulate_pam(t[::-1], DMSP, force_n=t)
    with pytest.raises(ValueError, match="'t' needs at least 2"):
        simulate_pam(t[:1], DMSP, force_n=t[:1])
    with pytest.raises(ValueError, match="'force_n' has 5 samples"):
        simulate_pam(t, DMSP, force_n=t[:5])
    bad = t.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="'force_n' has non-finite"):
        simulate_pam(t, DMSP, force_n=bad)
    with pytest.raises(ValueError, match="'pressure_bar' must be within"):
        simulate_pam(t, DMSP, pressure_bar=np.full_like(t, 9.0))
    with pytest.raises(ValueError, match="'pressure_bar' must be within"):
        simulate_pam(t, DMSP, pressure_bar=np.full_like(t, -0.1))
    with pytest.raises(ValueError, match="dt_max_s"):
        simulate_pam(t, DMSP, force_n=t, dt_max_s=0.0)


# --- PamParams validation ------------------------------------------------------------------------------


def _d(**over: object) -> dict[str, object]:
    d = DMSP.to_dict()
    d.update(over)
    return d


@pytest.mark.parametrize(
    ("over", "field_"),
    [
        ({"m_eq_kg": -1.0}, "m_eq_kg"),
        ({"m_eq_kg": 0.0}, "m_eq_kg"),
        ({"m_eq_kg": float("nan")}, "m_eq_kg"),
        ({"zeta_n": -0.1}, "zeta_n"),
        ({"zeta_n": float("nan")}, "zeta_n"),
        ({"zeta_n": float("inf")}, "zeta_n"),
        ({"k_n_per_m": -5.0}, "k_n_per_m"),
        ({"k_n_per_m": "stiff"}, "k_n_per_m"),
        ({"k_h_n_per_m": [1.0, -2.0, 3.0, 4.0]}, r"k_h_n_per_m\[1\]"),
        ({"c_h_ns_per_m": [1.0, 2.0, float("nan"), 4.0]}, r"c_h_ns_per_m\[2\]"),
        ({"c_h_ns_per_m": [1.0, 2.0, 0.0, 4.0]}, r"c_h_ns_per_m\[2\]"),
        ({"k_h_n_per_m": [], "c_h_ns_per_m": []}, "order N"),
        ({"k_h_n_per_m": [1.0] * 11, "c_h_ns_per_m": [1.0] * 11}, "order N"),
        ({"c_h_ns_per_m": [1.0, 2.0, 3.0]}, "c_h_ns_per_m"),
        ({"fa_coef": [1.0, 2.0]}, "fa_coef"),
        ({"fb_coef": [1.0, float("nan"), 2.0]}, r"fb_coef\[1\]"),
        ({"p_max_bar": 9.0}, "p_max_bar"),
        ({"p_cap_bar": -1.0}, "p_cap_bar"),
        ({"contraction_max_m": 0.5}, "contraction_max_m"),
        ({"stretch_max_m": -0.001}, "stretch_max_m"),
        ({"nominal_length_m": 0.0}, "nominal_length_m"),
    ],
)
def test_pam_params_value_errors_name_the_field(over: dict[str, object], field_: str) -> None:
    with pytest.raises(ValueError, match=field_):
        PamParams.from_dict(_d(**over))


def test_pam_params_unknown_and_missing_fields() -> None:
    with pytest.raises(ValueError, match="unknown PAM parameter.*'stiffnes'"):
        PamParams.from_dict(_d(stiffnes=3.0))
    d = _d()
    del d["zeta_n"]
    with pytest.raises(ValueError, match="missing PAM parameter.*zeta_n"):
        PamParams.from_dict(d)
    with pytest.raises(ValueError, match="k_h_n_per_m must be a list"):
        PamParams.from_dict(_d(k_h_n_per_m=5.0))


def test_pam_params_frozen_and_round_trip() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        DMSP.m_eq_kg = 1.0  # type: ignore[misc]
    assert PamParams.from_dict(DMSP.to_dict()) == DMSP
    assert PamParams.from_dict(json.loads(json.dumps(TABLE1.to_dict()))) == TABLE1
    assert TABLE1.order == 4 and TABLE1.zeta_n == pytest.approx(0.08 * 0.0893 * 9.807, rel=1e-4)


# --- load_pam ------------------------------------------------------------------------------------------


def test_load_pam_presets_and_files(tmp_path) -> None:
    assert load_pam("paper-table1").name == "paper-table1"
    assert load_pam("dmsp-10-200n").order == 4
    js = tmp_path / "m.json"
    js.write_text(json.dumps(_d(name="mine", zeta_n=2.5)))
    assert load_pam(js).zeta_n == 2.5 and load_pam(str(js)).name == "mine"
    nested = tmp_path / "ident.json"
    nested.write_text(json.dumps({"pam": _d(name="fit"), "metrics": {"a": 1}}))
    assert load_pam(nested).name == "fit"
    toml = tmp_path / "m.toml"
    toml.write_text(
        'name = "toml-muscle"\nm_eq_kg = 0.1\nzeta_n = 1.0\nk_n_per_m = 200.0\n'
        "k_h_n_per_m = [100.0, 10.0]\nc_h_ns_per_m = [1.0, 5.0]\n"
        "fa_coef = [0.0, -1000.0, 100.0]\nfb_coef = [0.0, 0.0, -5.0]\ncontraction_max_m = 0.04\n"
    )
    t = load_pam(toml)
    assert t.name == "toml-muscle" and t.order == 2 and t.contraction_max_m == 0.04
    assert t.stretch_max_m is None


def test_load_pam_errors(tmp_path) -> None:
    with pytest.raises(ValueError, match="neither a preset"):
        load_pam("paper-table2")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json.*not a valid parameter file"):
        load_pam(bad)
    arr = tmp_path / "arr.json"
    arr.write_text("[1, 2]")
    with pytest.raises(ValueError, match="object/table"):
        load_pam(arr)
    badtoml = tmp_path / "bad.toml"
    badtoml.write_text("m_eq_kg = = 1")
    with pytest.raises(ValueError, match="bad.toml"):
        load_pam(badtoml)
    neg = tmp_path / "neg.json"
    neg.write_text(json.dumps(_d(m_eq_kg=-0.1)))
    with pytest.raises(ValueError, match="m_eq_kg"):
        load_pam(neg)
