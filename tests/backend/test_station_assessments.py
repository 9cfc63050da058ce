"""Station assessments (control_core.station_assessments): plans inside the patient's limits or refused
naming the limit, strict settings, and the analysis of records the engine's loop code made on simulated
patients (``run_plan_offline``, the patient relaxed)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from backend.engine.commands import PatientLimits
from backend.engine.offline import run_plan_offline
from control_core.assessments import prom_truth
from control_core.controllers.joint import ControllerParams
from control_core.patient import PATIENT_PRESETS, PT_B, pack_patient
from control_core.plant import PlantParams
from control_core.population import sample_plants
from control_core.station_assessments import StationSettings, analyse, plan_from_note, station_plan


def record(plant: PlantParams, kind: str, lo: float, hi: float, cap: float, st: StationSettings) -> Any:
    plan = station_plan(kind, lo, hi, cap, st)
    r = run_plan_offline("1", plan.sequence, PatientLimits(lo, hi, cap, 5.0), plant, voluntary=False)
    assert r.outcome.status == "completed"
    ch: dict[str, list[np.ndarray]] = {}
    for c in r.chunks:
        for k, a in c.channels.items():
            ch.setdefault(k, []).append(a)
    channels = {k: np.concatenate(a) for k, a in ch.items()}
    return analyse(plan, channels, st.torque_model(ControllerParams().elbow, plant.sensors.mocap_latency_s))


def forearm(plant: PlantParams, **kw: float) -> StationSettings:
    p = plant.patient
    return StationSettings(
        limb_mass_kg=p.limb_mass_kg, limb_com_m=p.limb_com_m, limb_inertia_kgm2=p.limb_inertia_kgm2, **kw
    )


@pytest.mark.parametrize(("kind", "lo", "hi", "cap"), [("prom", 0, 40, 60), ("stretch", -5, 55, 120)])
def test_plans_stay_inside_the_patients_range_and_below_the_speed_cap(kind, lo, hi, cap) -> None:
    plan = station_plan(kind, lo, hi, cap)
    a, b = plan.sequence.range_deg()
    assert lo <= a and b <= hi and plan.sequence.peak_speed_deg_s() <= 0.9 * cap + 1e-9
    assert plan_from_note(plan.to_note()).sequence == plan.sequence  # a restart analyses the same plan


@pytest.mark.parametrize(
    ("kind", "lo", "hi", "cap", "message"),
    [
        ("prom", 10, 18, 60, "too narrow for a passive range of motion (at least 10 deg)"),
        ("prom", 0, 40, 2, "the speed cap 2 deg/s is too low for a passive range of motion"),
        ("stretch", 0, 15, 120, "too narrow for a stretch test (at least 20 deg)"),
        ("stretch", 0, 40, 60, "the speed cap 60 deg/s allows 1 of the stretch speeds"),
        ("isometric", 0, 40, 60, "kind='isometric' is not an assessment the station runs"),
    ],
)
def test_a_plan_that_cannot_be_done_inside_the_limits_is_refused_naming_the_limit(
    kind, lo, hi, cap, message
) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        station_plan(kind, lo, hi, cap)


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"stop_torque_nm": 0.0}, "stop_torque_nm"),
        ({"stop_torque_nm": True}, "stop_torque_nm=True must be a number"),
        ({"speeds_deg_s": [30, "fast"]}, "speeds_deg_s"),
        ({"limb_mass_kg": float("nan")}, "limb_mass_kg"),
        ({"grip": 1}, "unknown setting"),
        ([], "settings must be an object"),
    ],
)
def test_settings_are_strict(given, message) -> None:
    with pytest.raises(ValueError, match=message):
        StationSettings.from_dict(given)


@pytest.mark.parametrize("preset", ["mild", "moderate", "severe"])
def test_passive_range_of_a_relaxed_simulated_patient(preset: str) -> None:
    plant = PlantParams(patient=PATIENT_PRESETS[preset])
    res = record(plant, "prom", -10.0, 50.0, 60.0, forearm(plant, stop_torque_nm=0.5))
    truth = prom_truth(plant, -10.0, 50.0, 0.5, 10.0)
    assert res.usable, res.reason
    for end in ("flexion", "extension"):
        assert res.finding(f"prom_{end}_deg")["value"] == pytest.approx(truth[end], abs=1.5)


def test_stretch_slope_of_a_severe_simulated_patient() -> None:
    plant = PlantParams(patient=PATIENT_PRESETS["severe"])
    res = record(plant, "stretch", 0.0, 50.0, 120.0, forearm(plant))
    assert res.usable, res.reason
    b = res.finding("stretch_slope_nms_per_rad")
    assert b["value"] == pytest.approx(float(pack_patient(plant.patient)[PT_B]), rel=0.2)


def test_a_passive_range_end_where_the_move_began_is_not_usable() -> None:
    # population plant 1: its muscles' force maps differ from the nominal model the station estimates with
    plant = sample_plants(2, 0)[1]
    res = record(plant, "prom", -10.0, 50.0, 60.0, forearm(plant, stop_torque_nm=0.5))
    assert not res.usable
    assert "the resistance already reached 0.5 N·m where the flexion move began" in res.reason
