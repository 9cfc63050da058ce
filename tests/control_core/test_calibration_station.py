"""The station's calibration (motion and controller) and the check of a session against a calibration,
as pure computation (the engine's runs of them: tests/api/test_calibrations_api.py)."""

from __future__ import annotations

import numpy as np
import pytest

from control_core.calibration import (
    Calibration,
    calibration_controller,
    check_session,
    data_from_channels,
    station_calibration,
)

CAL = Calibration(
    inertia_kgm2=0.019,
    inertia_se=0.0005,
    damping_nms_per_rad=0.2,
    coulomb_nm=0.15,
    g_sin_nm=0.9,
    g_cos_nm=-0.06,
    k_lin_nm_per_rad=0.0,
    c0_nm=0.0,
    holding_angles_deg=(7.0, 20.0, 32.0),
    holding_torque_nm=(0.05, 0.28, 0.5),
    holding_se_nm=0.002,
    gravity_nm=0.9,
    gravity_beta_deg=-4.0,
    valve_tau_s=(0.012, 0.012),
    valve_dead_s=(0.001, 0.001),
    valve_fit_r2=(0.999, 0.999),
    sensor_latency_s=0.006,
    fit_r2=0.97,
    theta_min_deg=4.0,
    theta_max_deg=36.0,
)


@pytest.mark.parametrize(("lo", "hi", "cap"), [(0.0, 40.0, 60.0), (5.0, 30.0, 30.0), (10.0, 55.0, 120.0)])
def test_LIM_3_station_calibration_moves_inside_the_range_well_below_the_speed_cap(
    lo: float, hi: float, cap: float
) -> None:
    seq, ctl = station_calibration(lo, hi, cap)
    s = seq.sample(1e-3)
    assert seq.start_deg is None  # the engine approaches from wherever the arm is
    assert lo <= s.theta_deg.min() and s.theta_deg.max() <= hi
    assert np.abs(s.dtheta_deg_s).max() <= 0.5 * cap + 1e-6
    assert s.t_s[-1] <= 40.0
    assert ctl.mode == "pid" and not ctl.learn and ctl.feedforward is None and ctl.dither_bar == 0.1
    shipped = calibration_controller()
    assert ctl.pid1.kp == shipped.pid1.kp and ctl.pid1.kd > shipped.pid1.kd  # the shipped damping kept


def test_station_calibration_refuses_a_range_too_narrow() -> None:
    with pytest.raises(ValueError, match="too narrow to calibrate"):
        station_calibration(10.0, 14.0, 60.0)


def test_calibration_round_trips_and_names_what_is_missing_or_unknown() -> None:
    assert Calibration.from_dict(CAL.to_dict()) == CAL
    d = CAL.to_dict()
    del d["fit_r2"]
    with pytest.raises(ValueError, match=r"\['fit_r2'\] missing"):
        Calibration.from_dict(d)
    with pytest.raises(ValueError, match="unknown calibration field"):
        Calibration.from_dict({**CAL.to_dict(), "mass": 1.0})
    with pytest.raises(ValueError, match="JSON object"):
        Calibration.from_dict([1, 2])  # type: ignore[arg-type]


def test_a_calibration_is_not_usable_when_its_fit_is_poor_or_uncertain() -> None:
    from dataclasses import replace

    assert CAL.unusable_reason() is None
    assert "explains only 30 %" in (replace(CAL, fit_r2=0.3).unusable_reason() or "")
    assert "inertia is too uncertain" in (replace(CAL, inertia_se=0.01).unusable_reason() or "")
    assert "not positive" in (replace(CAL, inertia_kgm2=-0.01).unusable_reason() or "")
    assert "holding torque is too uncertain" in (replace(CAL, holding_se_nm=0.5).unusable_reason() or "")


def _session(hold_scale: float, n: int = 20_000) -> dict[str, np.ndarray]:
    """A slow sinusoid whose pressures give the holding torque ``hold_scale`` × the calibration's."""
    from control_core.calibration import muscle_torques_nm
    from control_core.elbow import ElbowParams

    t = np.arange(n) * 1e-3
    th = 15.0 + 8.0 * np.sin(2 * np.pi * 0.25 * t)
    need = hold_scale * CAL.holding_at(th)
    om = np.radians(8.0 * 2 * np.pi * 0.25 * np.cos(2 * np.pi * 0.25 * t))
    need = need + CAL.coulomb_nm * np.tanh(om / 0.05) + CAL.damping_nms_per_rad * om
    # find the biceps pressure (triceps at 2 bar) whose model torque is ``need``
    p1 = np.full(n, 2.0)
    p2 = np.full(n, 2.0)
    for _ in range(30):
        t1, t2 = muscle_torques_nm(th, p1, p2, ElbowParams())
        t1b, _ = muscle_torques_nm(th, p1 + 1e-3, p2, ElbowParams())
        p1 = p1 - ((t1 - t2) - need) / ((t1b - t1) / 1e-3)
    return {"t_s": t, "state": np.full(n, 2.0), "theta_deg": th, "p1_bar": p1, "p2_bar": p2}


def test_check_session_matches_the_same_arm_and_warns_on_a_heavier_one() -> None:
    same = check_session(CAL, _session(1.0))
    assert same.checked and not same.mismatch
    assert np.allclose(same.session_nm, same.calibration_nm, atol=0.02)
    heavier = check_session(CAL, _session(1.6))
    assert heavier.checked and heavier.mismatch


def test_check_session_says_when_it_cannot_tell() -> None:
    short = {k: v[:1000] for k, v in _session(1.0).items()}
    c = check_session(CAL, short)
    assert not c.checked and not c.mismatch and "too short" in c.reason
    still = _session(1.0)
    still["theta_deg"] = np.full_like(still["theta_deg"], 15.0)  # a session that only holds
    c = check_session(CAL, still)
    assert not c.checked and "did not move through the calibrated mid-range" in c.reason
    assert not check_session(CAL, {"t_s": np.arange(5.0)}).checked


def test_data_from_channels_keeps_the_running_rows_and_names_what_is_missing() -> None:
    n = 3000
    ch = {
        k: np.zeros(n)
        for k in ("t_s", "theta_deg", "x1_m", "x2_m", "p1_bar", "p2_bar", "p1_cmd_bar", "p2_cmd_bar")
    }
    ch["t_s"] = np.arange(n) * 1e-3
    ch["state"] = np.r_[np.full(500, 1.0), np.full(n - 500, 2.0)]
    d = data_from_channels(ch)
    assert len(d.t_s) == n - 500 and d.t_s[0] == pytest.approx(0.5)
    del ch["p2_cmd_bar"]
    with pytest.raises(ValueError, match="no p2_cmd_bar"):
        data_from_channels(ch)
