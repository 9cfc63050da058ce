"""Robot assessments through the API, with the engine's loop code on a simulated patient
(``run_plan_offline``: the live engine's state machine, safety supervisor, controller and telemetry
against a virtual clock): the run is analysed off the loop and stored as the patient's next version, a
stopped run stores nothing and says why, and bad input, a wrong state, a range too narrow or another
clinician's patient are refused."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import apikit  # noqa: E402
import pytest
from apikit import Api, FakeClock, make_api, new_patient
from fake_engine import FakeEngine
from test_calibrations_api import SimEngine, settle

from backend.engine.commands import LoadPlan, Start
from backend.settings import Settings
from control_core.assessments import prom_truth
from control_core.patient import PATIENT_PRESETS, PT_B, pack_patient
from control_core.plant import PlantParams

api, clock, settings, fast_argon2 = apikit.FIXTURES
engine, eapi = apikit.ENGINE_FIXTURES

SEVERE = PATIENT_PRESETS["severe"]
# the forearm of the simulated patient, as a clinician would enter it from anthropometric tables
FOREARM = {
    "limb_mass_kg": SEVERE.limb_mass_kg,
    "limb_com_m": SEVERE.limb_com_m,
    "limb_inertia_kgm2": SEVERE.limb_inertia_kgm2,
}


class RelaxedSimEngine(SimEngine):
    """The simulated engine with the patient relaxed, as asked before an assessment (no voluntary effort
    towards the reference: a patient who helps the motion makes their range look larger)."""

    def play(self, seconds: float | None = None, lag_deg: float = 0.3, gain: float = 1.0) -> None:
        from backend.engine.offline import run_plan_offline

        assert self.load is not None and self.state == "running"
        load = self.load
        r = run_plan_offline(
            load.run_id, load.sequence, load.limits, self.plant, load.controller_params, voluntary=False
        )
        for chunk in r.chunks:
            self.telemetry.put(chunk)
        self.state, self.load = "idle", None
        for fn in self.listeners:
            fn(r.outcome)


@pytest.fixture
def sim() -> SimEngine:
    s = RelaxedSimEngine()
    s.plant = PlantParams(patient=SEVERE)
    return s


@pytest.fixture
def sapi(settings: Settings, clock: FakeClock, sim: SimEngine) -> Iterator[Api]:
    yield from make_api(settings, clock, engine_factory=lambda: sim)


def assess(a: Api, sim: SimEngine, pid: int, body: dict[str, Any]) -> dict[str, Any]:
    r = a.as_("alice", "POST", f"/api/patients/{pid}/assessments", json=body)
    assert r.status_code == 201, r.text
    sim.play()
    settle(a)
    return r.json()


def test_a_passive_range_assessment_completes_and_stores_the_simulated_patients_range(
    sapi: Api, sim: SimEngine
) -> None:
    p = new_patient(sapi, theta_min_deg=-10.0, theta_max_deg=50.0, suffix="wide")
    body = {"kind": "prom", "settings": {"stop_torque_nm": 0.5, **FOREARM}}
    run = assess(sapi, sim, p["id"], body)
    assert run["kind"] == "assessment" and run["plan_version_id"] is None
    load = next(c for c in sim.commands if isinstance(c, LoadPlan))
    assert isinstance(sim.commands[-1], Start)
    assert (load.limits.theta_min_deg, load.limits.theta_max_deg) == (-10.0, 50.0)
    lo, hi = load.sequence.range_deg()
    assert lo >= -10.0 and hi <= 50.0 and load.sequence.peak_speed_deg_s() <= 10.0 + 1e-9

    stored = sapi.as_("alice", "GET", f"/api/runs/{run['id']}").json()
    assert stored["status"] == "completed" and stored["calibration_note"]["stored"] is True
    a = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments/latest?kind=prom").json()
    assert a["version"] == 1 and a["kind"] == "prom" and a["usable"] is True and a["reason"] == ""
    assert a["run_id"] == run["id"] and a["created_by"] == sapi.ids["alice"]
    truth = prom_truth(sim.plant, -10.0, 50.0, 0.5, 10.0)
    assert truth["extension"] > -10.0 and truth["flexion"] < 50.0  # both ends set by the resistance
    got = {f["quantity"]: f for f in a["findings"]}
    for end in ("flexion", "extension"):
        f = got[f"prom_{end}_deg"]
        assert f["value"] == pytest.approx(truth[end], abs=1.5) and f["limited_by"] == "resistance"
        assert f["unit"] == "deg" and 0.0 < f["uncertainty"] < 3.0
    assert got["prom_range_deg"]["value"] == pytest.approx(truth["range"], abs=3.0)
    ex, fl = got["prom_extension_deg"]["value"], got["prom_flexion_deg"]["value"]
    assert a["summary"] == f"passive range {ex:.0f}°-{fl:.0f}° ({fl - ex:.0f}°)"
    assert a["settings"]["settings"]["stop_torque_nm"] == 0.5
    assert a["settings"]["limits"] == {"theta_min_deg": -10.0, "theta_max_deg": 50.0, "speed_cap_deg_s": 60.0}

    status = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments/status").json()
    assert status["latest"]["prom"] == a and "stretch" not in status["latest"]
    assert status["last_runs"]["prom"]["stored"] is True and status["last_runs"]["prom"]["version"] == 1
    # the progress report: the assessment's trend, and no therapy session counted
    prog = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/progress").json()
    assert prog["sessions"] == []
    (point,) = prog["assessments"]["prom"]
    assert point["version"] == 1 and point["values"]["prom_range_deg"] == got["prom_range_deg"]["value"]


def test_a_stretch_assessment_stores_its_velocity_dependent_slope(sapi: Api, sim: SimEngine) -> None:
    p = new_patient(sapi, theta_min_deg=0.0, theta_max_deg=50.0, speed_limit_deg_s=120.0, suffix="fast")
    first = assess(sapi, sim, p["id"], {"kind": "prom", "settings": FOREARM})
    assess(sapi, sim, p["id"], {"kind": "stretch", "settings": FOREARM})
    load = [c for c in sim.commands if isinstance(c, LoadPlan)][-1]
    assert load.sequence.peak_speed_deg_s() <= 0.9 * 120.0 + 1e-9
    a = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments/latest?kind=stretch").json()
    assert a["version"] == 2 and a["usable"] is True, a
    got = {f["quantity"]: f for f in a["findings"]}
    slope = got["stretch_slope_nms_per_rad"]
    b_true = float(pack_patient(SEVERE)[PT_B])
    assert slope["unit"] == "N·m·s/rad" and slope["value"] == pytest.approx(b_true, rel=0.2)
    assert 0.0 < slope["uncertainty"] < 0.2
    assert a["summary"].startswith(f"velocity-dependent resistance {slope['value']:.2f} N·m·s/rad")
    listed = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments").json()
    assert [x["version"] for x in listed] == [2, 1] and listed[1]["run_id"] == first["id"]
    only = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments?kind=stretch").json()
    assert [x["version"] for x in only] == [2]


def test_a_stopped_assessment_stores_nothing_and_says_why(sapi: Api, sim: SimEngine) -> None:
    p = new_patient(sapi)
    run = sapi.as_("alice", "POST", f"/api/patients/{p['id']}/assessments", json={"kind": "prom"}).json()
    FakeEngine.play(sim, 2.0)  # two seconds of it, then the clinician stops it
    assert sapi.as_("alice", "POST", f"/api/runs/{run['id']}/stop", json={}).status_code == 202
    settle(sapi)
    assert sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments").json() == []
    r = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments/latest?kind=prom")
    assert r.status_code == 404 and "no prom assessment yet" in r.json()["detail"]
    last = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments/status").json()["last_runs"]["prom"]
    assert last["status"] == "stopped" and last["stored"] is False and last["analysing"] is False
    assert last["reason"] == "the assessment was stopped before it ended: no assessment was stored"


def test_a_safety_stop_during_an_assessment_stores_nothing_and_names_the_trip(
    sapi: Api, sim: SimEngine
) -> None:
    from backend.engine.types import FaultRecord

    p = new_patient(sapi)
    sapi.as_("alice", "POST", f"/api/patients/{p['id']}/assessments", json={"kind": "prom"})
    FakeEngine.play(sim, 2.0)
    sim.finish(
        "stopped_by_safety",
        FaultRecord("speed_limit", "LIM-3", 3.0, 2.0, "2026-03-02T08:00:02.000+00:00", 1, {}),
    )
    settle(sapi)
    last = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments/status").json()["last_runs"]["prom"]
    assert last["stored"] is False
    assert (
        last["reason"] == "a safety stop ended the assessment (LIM-3 speed_limit): no assessment was stored"
    )


def test_assessment_refuses_bad_input_wrong_state_narrow_range_and_another_clinicians_patient(
    eapi: Api, engine: FakeEngine
) -> None:
    p = new_patient(eapi)
    url = f"/api/patients/{p['id']}/assessments"
    for bad in ("/api/patients/0/assessments", "/api/patients/abc/assessments"):
        r = eapi.as_("alice", "POST", bad, json={"kind": "prom"})
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    for body, message in (
        ({}, "kind"),
        ({"kind": "grip"}, "kind"),
        ({"kind": "prom", "extra": 1}, "extra"),
        ({"kind": "prom", "settings": {"stop_torque_nm": 99}}, "stop_torque_nm=99"),
        ({"kind": "prom", "settings": {"stop_torque_nm": "1"}}, "stop_torque_nm"),
        ({"kind": "prom", "settings": {"speed": 5}}, "speed"),
        ({"kind": "prom", "settings": []}, "settings"),
        ({"kind": "stretch", "settings": {"speeds_deg_s": [30, 40, 900]}}, "speeds_deg_s[2]=900"),
    ):
        r = eapi.as_("alice", "POST", url, json=body)
        assert r.status_code == 422 and message in r.text, (body, r.text)
    r = eapi.as_("alice", "POST", "/api/patients/999/assessments", json={"kind": "prom"})
    assert r.status_code == 404
    for method, path in (("POST", url), ("GET", url), ("GET", url + "/latest"), ("GET", url + "/status")):
        r = eapi.as_("bob", method, path, json={"kind": "prom"} if method == "POST" else None)
        assert r.status_code == 404 and f"patient {p['id']} not found" in r.json()["detail"], (method, path)
    r = eapi.as_("alice", "GET", url + "?kind=grip")
    assert r.status_code == 422
    narrow = new_patient(eapi, theta_min_deg=10.0, theta_max_deg=18.0, suffix="narrow")
    r = eapi.as_("alice", "POST", f"/api/patients/{narrow['id']}/assessments", json={"kind": "prom"})
    assert r.status_code == 422 and "too narrow for a passive range of motion" in r.json()["detail"]
    # the default patient's cap (60 deg/s) allows one of the stretch speeds
    r = eapi.as_("alice", "POST", url, json={"kind": "stretch"})
    assert (
        r.status_code == 422 and "the speed cap 60 deg/s allows 1 of the stretch speeds" in r.json()["detail"]
    )
    engine.state = "fault"
    r = eapi.as_("alice", "POST", url, json={"kind": "prom"})
    assert r.status_code == 409 and "the engine is fault" in r.json()["detail"]
    engine.state = "idle"
    assert eapi.as_("alice", "POST", url, json={"kind": "prom"}).status_code == 201
    r = eapi.as_("alice", "POST", url, json={"kind": "prom"})  # one run at a time on a station
    assert r.status_code == 409
    engine.finish("stopped")


def test_assessment_without_an_engine_is_409(api: Api) -> None:
    p = new_patient(api)
    r = api.as_("alice", "POST", f"/api/patients/{p['id']}/assessments", json={"kind": "prom"})
    assert r.status_code == 409 and "no engine" in r.json()["detail"]


def test_an_assessment_refused_by_the_engine_is_409_and_the_run_says_why(
    eapi: Api, engine: FakeEngine
) -> None:
    q = new_patient(eapi)
    engine.refuse_next = True
    r = eapi.as_("alice", "POST", f"/api/patients/{q['id']}/assessments", json={"kind": "prom"})
    assert r.status_code == 409 and "refused the assessment" in r.json()["detail"]
    last = eapi.as_("alice", "GET", f"/api/patients/{q['id']}/assessments/status").json()["last_runs"]["prom"]
    assert last["status"] == "aborted" and last["stored"] is False and "refused" in last["reason"]


def test_a_calibrated_patient_is_assessed_under_the_calibrations_controller(
    sapi: Api, sim: SimEngine
) -> None:
    from test_calibrations_api import calibrate

    from control_core.calibration import Calibration

    p = new_patient(sapi, theta_min_deg=-10.0, theta_max_deg=50.0, suffix="cal")
    calibrate(sapi, sim, p["id"])
    cal = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/latest").json()
    assert cal["usable"] is True, cal
    run = assess(sapi, sim, p["id"], {"kind": "prom", "settings": {"stop_torque_nm": 0.5, **FOREARM}})
    load = [c for c in sim.commands if isinstance(c, LoadPlan)][-1]
    expected = Calibration.from_dict(cal["estimates"]).controller()
    assert (
        load.controller_params.feedforward == expected.feedforward and load.controller_params.mode == "ff-fb"
    )
    note = sapi.as_("alice", "GET", f"/api/runs/{run['id']}").json()["calibration_note"]
    assert note["calibration_version"] == 1 and note["stored"] is True
    a = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/assessments/latest").json()
    truth = prom_truth(sim.plant, -10.0, 50.0, 0.5, 10.0)
    got = {f["quantity"]: f["value"] for f in a["findings"]}
    assert a["usable"] is True and got["prom_flexion_deg"] == pytest.approx(truth["flexion"], abs=1.5)
    # the calibration's run is not an assessment: the assessment is version 1
    assert a["version"] == 1
