"""Assessments on the simulated patient (control_core.assessments): each recovers its quantity, refuses
what it cannot do inside the limits, and repeats across noise seeds (ICC)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from control_core.assessments import (
    AssessmentLimits,
    assess,
    icc,
    isometric_strength,
    passive_rom,
    retest_scores,
    stretch_resistance,
)
from control_core.patient import load_patient
from control_core.plant import PlantParams


def plant(preset: str, seed: int = 0) -> PlantParams:
    return PlantParams(patient=load_patient(preset), seed=seed)


@pytest.mark.parametrize("preset", ["none", "mild", "severe"])
def test_passive_rom_within_2_deg(preset: str) -> None:
    a = passive_rom(plant(preset))
    for q in ("prom_flexion_deg", "prom_extension_deg", "prom_range_deg"):
        f = a.finding(q)
        assert f.met, f


def test_passive_rom_stops_at_the_resistance_not_the_limit() -> None:
    # severe: 1 N·m of resistance is reached 32 deg above the 10 deg rest angle, well inside -5..55 deg;
    # the arm must turn back there (within the stop rule's lag), not at the allowed limit
    a = passive_rom(plant("severe"))
    th = a.details["run"].result["theta_deg"]
    assert th.max() < 46.0 and th.min() > -5.5
    assert any("flexion: stopped at" in n for n in a.notes)
    assert a.finding("prom_flexion_deg").truth == pytest.approx(10.0 + math.degrees(1.0 / 1.775), abs=0.01)
    # the relaxed arm without stiffness goes to the limits and says so
    b = passive_rom(plant("none"))
    assert any("allowed limit 55 deg reached" in n for n in b.notes)


@pytest.mark.parametrize("preset", ["mild", "severe"])
def test_stretch_slope_within_20_percent(preset: str) -> None:
    a = stretch_resistance(plant(preset))
    slope = a.finding("stretch_slope_nms_per_rad")
    assert slope.truth and abs(slope.estimate - slope.truth) <= 0.2 * slope.truth, slope
    assert a.finding("stretch_threshold_deg_s").met
    assert a.finding("stretch_catch_deg").met


def test_no_spasticity_gives_no_slope_and_no_catch() -> None:
    a = stretch_resistance(plant("none"))
    assert a.finding("stretch_slope_nms_per_rad").met
    assert a.finding("stretch_catch_deg").estimate is None
    assert a.finding("stretch_threshold_deg_s").estimate is None


@pytest.mark.parametrize("preset", ["mild", "severe"])
def test_isometric_strength_within_10_percent(preset: str) -> None:
    a = isometric_strength(plant(preset))
    for f in a.findings:
        assert f.truth and abs(f.estimate - f.truth) <= 0.1 * f.truth, f


def test_all_runs_stretch_and_holds_inside_the_range_found() -> None:
    out = assess("all", plant("moderate"))
    assert [a.kind for a in out] == ["prom", "stretch", "isometric"]
    prom = out[0]
    hi = prom.finding("prom_flexion_deg").estimate
    lo = prom.finding("prom_extension_deg").estimate
    for a in out[1:]:
        th = a.details["run"].result["theta_d_deg"]
        start = int(2.0 / 1e-3)  # after the way in from where the vented arm rests
        assert th[start:].max() <= hi - 1.0 + 1e-6 and th[start:].min() >= lo + 1.0 - 1e-6
        assert all(f.met for f in a.findings), a.findings


@pytest.mark.parametrize(
    ("fn", "limits", "message"),
    [
        (passive_rom, AssessmentLimits(10.0, 15.0, 100.0), "too narrow for a range of motion"),
        (passive_rom, AssessmentLimits(-5.0, 55.0, 1.0), "too low for a range of motion"),
        (stretch_resistance, AssessmentLimits(10.0, 25.0, 150.0), "too narrow for a stretch test"),
        (stretch_resistance, AssessmentLimits(-5.0, 55.0, 60.0), "allows 1 of the stretch speeds"),
        (isometric_strength, AssessmentLimits(10.0, 14.0, 150.0), "too narrow for holds"),
        (isometric_strength, AssessmentLimits(-5.0, 55.0, 5.0), "below the holds' wobble speed"),
        (passive_rom, AssessmentLimits(-20.0, 55.0, 100.0), "leaves the device's range"),
    ],
)
def test_assessments_refuse_what_cannot_be_done_safely(fn, limits: AssessmentLimits, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=message):
        fn(plant("mild"), limits)


def test_bad_limits_and_kinds_are_refused() -> None:
    with pytest.raises(ValueError, match="theta_max_deg=5 must be above theta_min_deg=10"):
        AssessmentLimits(10.0, 5.0, 100.0)
    with pytest.raises(ValueError, match="speed_cap_deg_s"):
        AssessmentLimits(0.0, 40.0, float("nan"))
    with pytest.raises(ValueError, match="assessment 'grip' is not one of"):
        assess("grip", plant("mild"))


def test_icc_matches_shrout_and_fleiss_table_4() -> None:
    # Shrout & Fleiss (1979), Psychol. Bull. 86(2), table 2 data (6 targets × 4 judges) and table 4:
    # ICC(2,1) = 0.29, ICC(3,1) = 0.71
    x = np.array([[9, 2, 5, 8], [6, 1, 3, 2], [8, 4, 6, 8], [7, 1, 2, 6], [10, 5, 6, 9], [6, 2, 4, 7]])
    assert icc(x, "2,1") == pytest.approx(0.29, abs=0.005)
    assert icc(x, "3,1") == pytest.approx(0.71, abs=0.005)
    with pytest.raises(ValueError, match="at least 2 of each"):
        icc(x[:1])


SUBJECTS = [plant(p) for p in ("none", "mild", "moderate", "severe")]


@pytest.mark.parametrize(
    ("kind", "quantity"),
    [
        ("prom", "prom_range_deg"),
        ("stretch", "stretch_slope_nms_per_rad"),
        ("isometric", "isometric_flex_mean_nm"),
    ],
)
def test_ICC_2_1_across_noise_seeds_at_least_0p9(kind: str, quantity: str) -> None:
    scores, value = retest_scores(kind, quantity, SUBJECTS, seeds=(1, 2, 3))
    assert value >= 0.9, (scores, value)
    # the seeds do change the noise: repeats are not copies
    assert np.ptp(scores, axis=1).max() > 0.0


def test_another_noise_seed_changes_the_numbers_not_the_verdict() -> None:
    a = isometric_strength(plant("moderate", seed=7))
    b = isometric_strength(replace(plant("moderate"), seed=8))
    assert a.findings[0].estimate != b.findings[0].estimate
    assert all(f.met for f in a.findings + b.findings)


def test_a_run_stopped_early_equals_the_full_run_up_to_the_stop() -> None:
    # the range of motion's stop rule rests on this: the simulation is deterministic and causal, so a plan
    # that turns back at a moment gives the very samples of the full plan up to that moment
    from control_core.assessments import _hold, _move, run

    p = plant("moderate")
    full = np.concatenate([_hold(10.0, 0.5), _move(10.0, 40.0, 10.0), _hold(40.0, 0.5)])
    stop = np.concatenate([_hold(10.0, 0.5), _move(10.0, 20.0, 10.0), _hold(20.0, 0.5)])
    k = 500 + int(0.15 / 1e-3) + int(8.0 / 10.0 / 1e-3)  # the cruise at 10 deg/s until 10 + 8 deg
    np.testing.assert_array_equal(full[:k], stop[:k])
    a, b = run(p, full), run(p, stop)
    np.testing.assert_array_equal(a.result.data[:k], b.result.data[:k])


def test_a_run_the_instability_guard_stops_is_refused() -> None:
    from control_core.population import sample_plants

    # plant 5 of population 0 (a 26 ms valve lag and a 9 ms link delay) under the uncalibrated controller
    with pytest.raises(ValueError, match="instability guard stopped the run at .* needs its own calibration"):
        passive_rom(sample_plants(6, 0)[5])


def test_the_pressures_read_are_the_sensors_own() -> None:
    # the closed loop records the chambers' pressures; the analysis adds the pressure sensors' noise with
    # the simulator's own draws, so it reads what the controller read
    import math as m

    from control_core.assessments import measured
    from control_core.plant import ArmPlant

    p = replace(plant("mild"), seed=11)
    arm = ArmPlant(p)
    read, true, t = [], [], []
    for i in range(300):
        meas = arm.measure()
        s = arm.true_state()
        read.append((meas.p1_bar, meas.p2_bar))
        true.append((s.p1_bar, s.p2_bar))
        t.append(i * 1e-3)
        arm.step(2.0 + m.sin(i / 30.0), 1.5, 1e-3)

    class Record:
        def __getitem__(self, name: str) -> np.ndarray:
            cols = {"t_s": np.array(t), "p1_bar": np.array(true)[:, 0], "p2_bar": np.array(true)[:, 1]}
            return cols[name] if name in cols else np.zeros(len(t))

    got = measured(Record(), p)  # type: ignore[arg-type]
    np.testing.assert_allclose(np.c_[got["p1_bar"], got["p2_bar"]], np.array(read), atol=1e-12)
