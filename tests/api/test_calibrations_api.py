"""Calibrating the arm for a patient through the API, with the engine's loop code on a simulated arm
(``run_plan_offline``: the live engine's state machine, safety supervisor, controller and telemetry
against a virtual clock): the run is estimated off the loop and stored as the patient's next version,
later sessions use its controller, and a session on an arm that changed warns."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import apikit  # noqa: E402
import pytest
from apikit import Api, FakeClock, make_api, new_patient, new_plan
from fake_engine import FakeEngine

from backend.engine.commands import LoadPlan, Start
from backend.settings import Settings
from control_core.calibration import Calibration, calibration_truth
from control_core.patient import PATIENT_PRESETS
from control_core.plant import PlantParams

api, clock, settings, fast_argon2 = apikit.FIXTURES
engine, eapi = apikit.ENGINE_FIXTURES

# a plan through the middle of the patient's range (0-40°), where a session is compared with the calibration
THROUGH_MID_RANGE = [{"kind": "convex", "low_deg": 10.0, "high_deg": 30.0, "period_s": 6.0, "cycles": 3}]
# the bench arm alone, and with a mild patient's forearm, tone and voluntary effort (control_core.patient)
ARMS = {"bench arm": PlantParams(), "mild patient": PlantParams(patient=PATIENT_PRESETS["mild"])}


def heavier(plant: PlantParams) -> PlantParams:
    """``plant`` with 0.4 kg more forearm (a splint, a weight cuff) 15 cm from the elbow."""
    pt = plant.patient
    return replace(
        plant,
        patient=replace(
            pt, limb_mass_kg=pt.limb_mass_kg + 0.4, limb_inertia_kgm2=pt.limb_inertia_kgm2 + 0.4 * 0.15**2
        ),
    )


class SimEngine(FakeEngine):
    """The stand-in engine whose ``play`` runs the loaded plan to its end on the simulated ``plant`` with
    the engine's own loop code, and reports its telemetry and outcome as the engine does."""

    def __init__(self) -> None:
        super().__init__()
        self.plant = PlantParams()
        self.load: LoadPlan | None = None

    def submit(self, command: Any) -> None:
        super().submit(command)
        if isinstance(command, LoadPlan):
            self.load = command

    def play(self, seconds: float | None = None, lag_deg: float = 0.3, gain: float = 1.0) -> None:
        from backend.engine.offline import run_plan_offline

        assert self.load is not None and self.state == "running"
        load = self.load
        r = run_plan_offline(
            load.run_id, load.sequence, load.limits, self.plant, load.controller_params, load.cmac_weights
        )
        for chunk in r.chunks:
            self.telemetry.put(chunk)
        self.state, self.load = "idle", None
        for fn in self.listeners:
            fn(r.outcome)


@pytest.fixture
def sim() -> SimEngine:
    return SimEngine()


@pytest.fixture
def sapi(settings: Settings, clock: FakeClock, sim: SimEngine) -> Iterator[Api]:
    yield from make_api(settings, clock, engine_factory=lambda: sim)


def settle(a: Api) -> None:
    """Wait (with a timeout) until the writer stored the run and the calibrator processed it."""
    state = a.app.state.clinical
    assert state.writer.flush(30.0)
    assert state.extras["calibrator"].flush(60.0)


def calibrate(a: Api, sim: SimEngine, pid: int) -> dict[str, Any]:
    r = a.as_("alice", "POST", f"/api/patients/{pid}/calibrations")
    assert r.status_code == 201, r.text
    sim.play()
    settle(a)
    return r.json()


def book_and_run(a: Api, sim: SimEngine, pid: int, plan_id: int, at: str) -> dict[str, Any]:
    r = a.as_(
        "alice",
        "POST",
        "/api/schedule",
        json={"patient_id": pid, "plan_id": plan_id, "station": "st-1", "starts_at": at},
    )
    assert r.status_code == 201, r.text
    r = a.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": r.json()["id"]})
    assert r.status_code == 201, r.text
    sim.play()
    settle(a)
    return a.as_("alice", "GET", f"/api/runs/{r.json()['id']}").json()


def test_calibration_run_completes_and_stores_estimates_close_to_the_simulated_arm(
    sapi: Api, sim: SimEngine
) -> None:
    p = new_patient(sapi)
    before = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/status").json()
    assert before["latest"] is None and before["in_use"] is None and before["last_run"] is None
    run = calibrate(sapi, sim, p["id"])
    assert run["kind"] == "calibration" and run["plan_version_id"] is None
    load = next(c for c in sim.commands if isinstance(c, LoadPlan))
    assert isinstance(sim.commands[-1], Start)
    # the calibration controller (no CMAC, dither) inside the patient's limits
    assert load.controller_params.mode == "pid" and load.controller_params.dither_bar > 0
    assert (load.limits.theta_min_deg, load.limits.theta_max_deg) == (0.0, 40.0)
    assert load.sequence.duration_s <= 40.0

    stored = sapi.as_("alice", "GET", f"/api/runs/{run['id']}").json()
    assert stored["status"] == "completed" and stored["calibration_note"]["stored"] is True
    cal = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/latest").json()
    assert cal["version"] == 1 and cal["usable"] is True and cal["reason"] == ""
    assert cal["run_id"] == run["id"] and cal["created_by"] == sapi.ids["alice"]
    est = Calibration.from_dict(cal["estimates"])
    truth = calibration_truth(sim.plant, est.holding_angles_deg)
    assert est.inertia_kgm2 == pytest.approx(truth["inertia_model_frame_kgm2"], rel=0.15)
    assert est.holding_torque_nm[1] == pytest.approx(truth["holding_torque_model_frame_nm"][1], rel=0.10)
    assert est.valve_tau_mean_s == pytest.approx(truth["valve_tau_s"], rel=0.15)
    assert set(cal["summary"]) == {"arm", "holding", "valves", "quality"}

    status = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/status").json()
    assert status["in_use"]["version"] == 1 and status["warning"] is None
    assert status["last_run"] == {
        "id": run["id"],
        "status": "completed",
        "started_at": status["last_run"]["started_at"],
        "ended_at": status["last_run"]["ended_at"],
        "estimating": False,
        "stored": True,
        "version": 1,
        "reason": None,
    }
    # a second calibration is a new version; the first stays as it was
    calibrate(sapi, sim, p["id"])
    listed = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations").json()
    assert [c["version"] for c in listed] == [2, 1] and listed[1] == cal


def test_a_stopped_calibration_stores_nothing_and_says_why(sapi: Api, sim: SimEngine) -> None:
    p = new_patient(sapi)
    run = sapi.as_("alice", "POST", f"/api/patients/{p['id']}/calibrations").json()
    FakeEngine.play(sim, 2.0)  # two seconds of it, then the clinician stops it
    assert sapi.as_("alice", "POST", f"/api/runs/{run['id']}/stop", json={}).status_code == 202
    settle(sapi)
    assert sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations").json() == []
    r = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/latest")
    assert r.status_code == 404 and "no calibration yet" in r.json()["detail"]
    last = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/status").json()["last_run"]
    assert last["status"] == "stopped" and last["stored"] is False
    assert last["reason"] == "the calibration was stopped before it ended: no calibration was stored"


def test_a_safety_stop_during_calibration_stores_nothing_and_names_the_trip(
    sapi: Api, sim: SimEngine
) -> None:
    from backend.engine.types import FaultRecord

    p = new_patient(sapi)
    sapi.as_("alice", "POST", f"/api/patients/{p['id']}/calibrations")
    FakeEngine.play(sim, 2.0)
    sim.finish(
        "stopped_by_safety",
        FaultRecord("controller_oscillation", "CTL-1", 3.0, 2.0, "2026-03-02T08:00:02.000+00:00", 1, {}),
    )
    settle(sapi)
    last = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/status").json()["last_run"]
    assert last["stored"] is False
    assert last["reason"] == (
        "a safety stop ended the calibration (CTL-1 controller_oscillation): no calibration was stored"
    )
    assert sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations").json() == []


@pytest.mark.parametrize("arm", ARMS)
def test_later_sessions_use_the_calibrated_controller_and_the_same_arm_gives_no_warning(
    sapi: Api, sim: SimEngine, arm: str
) -> None:
    sim.plant = ARMS[arm]
    p = new_patient(sapi)
    plan = new_plan(sapi, p["id"], blocks=THROUGH_MID_RANGE)
    first = book_and_run(sapi, sim, p["id"], plan["id"], "2026-03-02T09:00:00Z")  # before any calibration
    load = [c for c in sim.commands if isinstance(c, LoadPlan)][-1]
    assert load.controller_params is None and first["calibration_note"] is None  # the shipped controller
    calibrate(sapi, sim, p["id"])
    cal = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/latest").json()
    run = book_and_run(sapi, sim, p["id"], plan["id"], "2026-03-02T09:10:00Z")
    load = [c for c in sim.commands if isinstance(c, LoadPlan)][-1]
    expected = Calibration.from_dict(cal["estimates"]).controller()
    assert load.controller_params.feedforward == expected.feedforward
    assert load.controller_params.pid1 == expected.pid1 and load.controller_params.mode == "ff-fb"
    assert run["status"] == "completed"
    note = run["calibration_note"]
    assert note["calibration_id"] == cal["id"] and note["version"] == 1
    assert note["check"]["checked"] is True and note["check"]["mismatch"] is False and note["warning"] is None
    status = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/status").json()
    assert status["warning"] is None
    # the progress report counts the therapy sessions, not the calibration
    prog = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/progress").json()
    assert [s["run_id"] for s in prog["sessions"]] == [first["id"], run["id"]]


def test_a_session_that_stays_below_the_calibrated_mid_range_is_not_compared(
    sapi: Api, sim: SimEngine
) -> None:
    p = new_patient(sapi)
    plan = new_plan(sapi, p["id"])  # convex 0.2-16°: below the calibration's middle (about 20°)
    calibrate(sapi, sim, p["id"])
    sim.plant = heavier(sim.plant)
    run = book_and_run(sapi, sim, p["id"], plan["id"], "2026-03-02T09:00:00Z")
    check = run["calibration_note"]["check"]
    assert check["checked"] is False and check["mismatch"] is False
    assert check["reason"].startswith("the session did not move through the calibrated mid-range")
    assert sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/status").json()["warning"] is None


@pytest.mark.parametrize("arm", ARMS)
def test_a_session_on_a_heavier_forearm_warns_to_calibrate_again(sapi: Api, sim: SimEngine, arm: str) -> None:
    sim.plant = ARMS[arm]
    p = new_patient(sapi)
    plan = new_plan(sapi, p["id"], blocks=THROUGH_MID_RANGE)
    calibrate(sapi, sim, p["id"])
    cal = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/latest").json()
    sim.plant = heavier(ARMS[arm])  # the arm changed since it was calibrated
    run = book_and_run(sapi, sim, p["id"], plan["id"], "2026-03-02T09:00:00Z")
    assert run["status"] == "completed"
    assert run["calibration_note"]["check"]["mismatch"] is True
    warning = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/status").json()["warning"]
    assert warning["run_id"] == run["id"]
    assert warning["message"].startswith(
        f"the arm no longer matches this patient's calibration from {cal['created_at'][:10]} (version 1)"
    )
    assert warning["message"].endswith("Calibrate again before the next session")
    # a new calibration on the arm as it is now clears the warning
    calibrate(sapi, sim, p["id"])
    status = sapi.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/status").json()
    assert status["in_use"]["version"] == 2 and status["warning"] is None


def test_calibration_refuses_bad_input_wrong_state_and_another_clinicians_patient(
    eapi: Api, engine: FakeEngine
) -> None:
    p = new_patient(eapi)
    url = f"/api/patients/{p['id']}/calibrations"
    for bad in ("/api/patients/0/calibrations", "/api/patients/abc/calibrations"):
        r = eapi.as_("alice", "POST", bad)
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    r = eapi.as_("alice", "POST", "/api/patients/999/calibrations")
    assert r.status_code == 404
    for method, path in (("POST", url), ("GET", url), ("GET", url + "/latest"), ("GET", url + "/status")):
        r = eapi.as_("bob", method, path)  # not bob's patient: as if it did not exist
        assert r.status_code == 404 and f"patient {p['id']} not found" in r.json()["detail"], (method, path)
    narrow = new_patient(eapi, theta_min_deg=10.0, theta_max_deg=14.0, suffix="narrow")
    r = eapi.as_("alice", "POST", f"/api/patients/{narrow['id']}/calibrations")
    assert r.status_code == 422 and "too narrow to calibrate" in r.json()["detail"]
    engine.state = "fault"
    r = eapi.as_("alice", "POST", url)
    assert r.status_code == 409 and "the engine is fault" in r.json()["detail"]
    engine.state = "idle"
    assert eapi.as_("alice", "POST", url).status_code == 201
    r = eapi.as_("alice", "POST", url)  # one run at a time on a station
    assert r.status_code == 409
    engine.finish("stopped")


def test_calibration_without_an_engine_is_409(api: Api) -> None:
    p = new_patient(api)
    r = api.as_("alice", "POST", f"/api/patients/{p['id']}/calibrations")
    assert r.status_code == 409 and "no engine" in r.json()["detail"]


def test_calibration_refused_by_the_engine_is_409_and_the_run_says_why(eapi: Api, engine: FakeEngine) -> None:
    q = new_patient(eapi)
    engine.refuse_next = True
    r = eapi.as_("alice", "POST", f"/api/patients/{q['id']}/calibrations")
    assert r.status_code == 409 and "refused the calibration" in r.json()["detail"]
    last = eapi.as_("alice", "GET", f"/api/patients/{q['id']}/calibrations/status").json()["last_run"]
    assert last["status"] == "aborted" and last["stored"] is False and "refused" in last["reason"]
