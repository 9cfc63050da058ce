"""The patient's torque from the muscles (control_core.torque) against the simulated truth and by hand."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from control_core.assessments import torque_accuracy
from control_core.elbow import ElbowParams, contractions, moment_arm_biceps
from control_core.pam import active_force, load_pam
from control_core.patient import load_patient
from control_core.plant import PlantParams
from control_core.population import sample_plants
from control_core.torque import (
    NOMINAL_FORCE_MAP_SD,
    EstimatorSettings,
    TorqueModel,
    estimate_patient_torque,
    maxwell_states,
)

DT = 1e-3


def _static(theta_deg: float, p1: float, p2: float, n: int = 1000) -> dict[str, np.ndarray]:
    x1, x2 = contractions(math.radians(theta_deg), ElbowParams())
    return {
        "theta_deg": np.full(n, theta_deg),
        "x1_m": np.full(n, float(x1)),
        "x2_m": np.full(n, float(x2)),
        "p1_bar": np.full(n, p1),
        "p2_bar": np.full(n, p2),
    }


def test_a_still_arm_is_weight_less_the_muscles_by_hand() -> None:
    # θ = 20°, 3 bar biceps, 2 bar triceps, nothing moving: τ_p = W sin(θ+β) - (T1 l_F - T2 d3) (eqs. 4-5,
    # 18-20) with the spring-dashpot modules relaxed
    e = ElbowParams()
    model = TorqueModel(limb_mass_kg=1.6, limb_com_m=0.15)
    est = estimate_patient_torque(DT, **_static(20.0, 3.0, 2.0), model=model)
    th = math.radians(20.0)
    x1, x2 = contractions(th, e)
    m = e.biceps
    t1 = float(active_force(x1, 3.0, m)) - m.k_n_per_m * x1
    t2 = float(active_force(x2, 2.0, m)) - m.k_n_per_m * x2
    w = (
        (e.forearm_mass_kg * e.com_distance_m + 1.6 * 0.15)
        * e.gravity_mps2
        * math.sin(th + math.radians(e.beta_deg))
    )
    expected = w - (t1 * moment_arm_biceps(th, e) - t2 * e.d3_m)
    assert est.patient_nm[500] == pytest.approx(expected, abs=1e-9)
    # at rest the friction's sign is unknown: the band ±F_c is in the uncertainty
    f_c = m.zeta_n * (moment_arm_biceps(th, e) + e.d3_m)
    assert est.sd_nm[500] > f_c / math.sqrt(3.0) * 0.99


def test_the_force_scale_turns_each_muscle_into_its_own_frame() -> None:
    base = estimate_patient_torque(DT, **_static(20.0, 3.0, 2.0))
    scaled = estimate_patient_torque(DT, **_static(20.0, 3.0, 2.0), model=TorqueModel(force_scale=(1.1, 1.0)))
    th = math.radians(20.0)
    x1, _ = contractions(th, ElbowParams())
    extra = (
        0.1 * float(active_force(x1, 3.0, load_pam("dmsp-10-200n"))) * moment_arm_biceps(th, ElbowParams())
    )
    assert base.patient_nm[500] - scaled.patient_nm[500] == pytest.approx(extra, rel=1e-9)


def test_maxwell_states_settle_at_c_over_k_times_the_speed() -> None:
    # eq. 9 at constant ẋ = v: x_h → v c_h / k_h
    p = load_pam("dmsp-10-200n")
    v = 0.01
    x = v * np.arange(20000) * DT
    xh = maxwell_states(x, DT, p)
    np.testing.assert_allclose(
        xh[-1], [v * c / k for k, c in zip(p.k_h_n_per_m, p.c_h_ns_per_m, strict=True)], rtol=1e-3
    )


def test_pressure_noise_and_force_map_spread_widen_the_interval() -> None:
    quiet = estimate_patient_torque(
        DT,
        **_static(20.0, 3.0, 2.0),
        settings=EstimatorSettings(pressure_noise_bar=0.0, model_sd_nm=0.0, rest_speed_deg_s=0.01),
    )
    noisy = estimate_patient_torque(
        DT,
        **_static(20.0, 3.0, 2.0),
        settings=EstimatorSettings(pressure_noise_bar=0.05, model_sd_nm=0.0, rest_speed_deg_s=0.01),
    )
    spread = estimate_patient_torque(
        DT,
        **_static(20.0, 3.0, 2.0),
        model=TorqueModel(force_map_rel_sd=NOMINAL_FORCE_MAP_SD),
        settings=EstimatorSettings(pressure_noise_bar=0.0, model_sd_nm=0.0, rest_speed_deg_s=0.01),
    )
    # still: only the friction band, the same in all three
    assert noisy.sd_nm[500] > quiet.sd_nm[500]
    assert spread.sd_nm[500] > noisy.sd_nm[500]


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("p1_bar", np.full(999, 1.0), "p1_bar must have 1000 samples"),
        ("x2_m", np.r_[np.zeros(999), np.nan], "x2_m has a non-finite value at sample 999"),
    ],
)
def test_bad_series_are_refused_by_name(field: str, value: np.ndarray, message: str) -> None:
    data = _static(20.0, 3.0, 2.0)
    data[field] = value
    with pytest.raises(ValueError, match=message):
        estimate_patient_torque(DT, **data)


def test_a_run_too_short_or_a_cutoff_above_nyquist_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 0.2 s"):
        estimate_patient_torque(DT, **_static(20.0, 3.0, 2.0, n=100))
    with pytest.raises(ValueError, match="Nyquist"):
        estimate_patient_torque(
            0.02, **_static(20.0, 3.0, 2.0, n=100), settings=EstimatorSettings(cutoff_hz=24.0)
        )
    with pytest.raises(ValueError, match="force_scale\\[1\\]"):
        TorqueModel(force_scale=(1.0, 0.0))


@pytest.mark.parametrize("preset", ["none", "mild", "severe"])
def test_patient_torque_within_10_percent_or_0p1_nm_on_the_presets(preset: str) -> None:
    acc = torque_accuracy(PlantParams(patient=load_patient(preset)))
    assert acc.met, acc
    assert acc.rms_motion_nm < 0.04, acc
    assert acc.coverage_95 > 0.9, acc


def test_patient_torque_within_tolerance_on_a_population_sample() -> None:
    # plants 0-3 of population 0, each muscle characterised (its own force map in the model)
    for plant in sample_plants(4, 0):
        acc = torque_accuracy(plant, model=TorqueModel.from_plant(plant, "own"))
        assert acc.met, (plant.elbow.biceps.description, acc)


def test_the_nominal_muscle_model_misses_a_muscle_of_another_strength() -> None:
    # the absolute scale is not observable from the arm alone: a 10 % stronger biceps read through the
    # nominal force map puts its co-contraction share into the patient's torque
    p = PlantParams(patient=load_patient("mild"))
    bic = p.elbow.biceps
    strong = replace(
        p,
        elbow=replace(
            p.elbow,
            biceps=replace(
                bic, fa_coef=tuple(1.1 * a for a in bic.fa_coef), fb_coef=tuple(1.1 * b for b in bic.fb_coef)
            ),
        ),
    )
    nominal = torque_accuracy(strong, model=TorqueModel.from_plant(strong, "nominal"))
    own = torque_accuracy(strong, model=TorqueModel.from_plant(strong, "own"))
    assert own.met and not nominal.met
    assert nominal.rms_motion_nm > 3 * own.rms_motion_nm


def test_friction_has_its_sign_while_moving_and_a_band_while_stuck() -> None:
    # a constant 20 deg/s flexion, then a stop: moving, friction opposes the motion (+F_c in what the
    # motion needs) and no band; stuck, no friction estimate and the band ±F_c
    n = 2000
    th = np.r_[10.0 + 20.0 * np.arange(n) * DT, np.full(n, 10.0 + 20.0 * n * DT)]
    x1, x2 = contractions(np.radians(th), ElbowParams())
    est = estimate_patient_torque(
        DT, th, np.asarray(x1), np.asarray(x2), np.full(2 * n, 2.0), np.full(2 * n, 2.0)
    )
    e = ElbowParams()
    f_c = e.biceps.zeta_n * moment_arm_biceps(est.theta_rad, e) + e.triceps.zeta_n * e.d3_m
    assert est.friction_band_nm[n // 2] == pytest.approx(0.0, abs=1e-9)
    assert est.friction_band_nm[n + n // 2] == pytest.approx(f_c[n + n // 2], rel=1e-6)
    # what the motion needs while moving, against a still arm at that angle: + F_c + C ω
    k = n // 2
    still = estimate_patient_torque(DT, **_static(float(th[k]), 2.0, 2.0, n=1000))
    c_omega = e.damping_nms_per_rad * math.radians(20.0)
    assert est.needed_nm[k] - still.needed_nm[500] == pytest.approx(f_c[k] + c_omega, rel=0.02)
