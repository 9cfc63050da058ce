"""/api/runs against the engine contract (a stand-in engine): start, status, stop, outcome, metrics, CSV."""

from __future__ import annotations

import csv
import io

import apikit  # noqa: E402
import numpy as np
import pytest
from apikit import CONVEX, Api, new_scheduled
from fake_engine import FakeEngine
from sqlalchemy import func, select

from backend.engine.commands import LoadPlan, Start, Stop
from backend.engine.types import FaultRecord
from sessions_db.models import AuditLog, SafetyEvent, SessionRun, TelemetryChunkRow

# pytest fixtures (see apikit for why they are not in a conftest.py)
api, clock, settings, fast_argon2 = apikit.FIXTURES
engine, eapi = apikit.ENGINE_FIXTURES


def _flush(api: Api) -> None:
    assert api.app.state.clinical.writer.flush(10.0)


def test_start_run_loads_plan_with_patient_limits_and_starts(eapi: Api, engine: FakeEngine) -> None:
    p, plan, sid = new_scheduled(eapi, speed_limit_deg_s=50.0, p_max_bar=3.5)
    r = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid})
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["status"] == "running" and run["live"]["state"] == "running"
    load, start = engine.commands
    assert isinstance(load, LoadPlan) and isinstance(start, Start) and load.run_id == str(run["id"])
    assert (load.limits.theta_max_deg, load.limits.speed_limit_deg_s, load.limits.p_max_bar) == (
        40.0,
        50.0,
        3.5,
    )
    assert load.sequence.duration_s == 18.0 and load.cmac_weights is None
    again = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid})
    assert again.status_code == 409


def test_completed_run_stores_telemetry_metrics_and_outcome(eapi: Api, engine: FakeEngine) -> None:
    p, plan, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play()
    engine.finish("completed")
    _flush(eapi)
    run = eapi.as_("alice", "GET", f"/api/runs/{run_id}").json()
    assert run["status"] == "completed" and run["samples"] == 18_000 and run["live"] is None
    assert run["timing_summary"] == {"p99_lateness_us": 12.0, "missed": 0.0}
    assert 15.0 < run["range_max_deg"] < 16.5 and 0.1 < run["rmse_deg"] < 0.3  # 0.3 deg lag while moving
    assert run["steady_state_error_deg"] is not None and run["steady_state_error_deg"] < 0.01
    metrics = eapi.as_("alice", "GET", f"/api/runs/{run_id}/metrics").json()
    assert [(m["block_index"], m["repetition"]) for m in metrics] == [(0, None), (0, 0)]
    assert metrics[0]["kind"] == "convex" and metrics[0]["peak_pressure_bar"] == pytest.approx(1.8, abs=0.05)
    assert 0 < metrics[0]["assistance_share"] < 1
    # the learned weights are handed to the patient's next run
    _, _, sid2 = (
        None,
        None,
        eapi.as_(
            "alice",
            "POST",
            "/api/schedule",
            json={
                "patient_id": p["id"],
                "plan_id": plan["id"],
                "station": "st-1",
                "starts_at": "2026-03-03T09:00:00Z",
            },
        ).json()["id"],
    )
    eapi.clock.advance(days=1)  # the next day's session, started in its time
    eapi.tokens.clear()
    assert eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid2}).status_code == 201
    assert np.array_equal(engine.commands[-2].cmac_weights, np.arange(6.0))


def _next_session(eapi: Api, p: dict, plan: dict, day: int) -> int:
    body = {
        "patient_id": p["id"],
        "plan_id": plan["id"],
        "station": "st-1",
        "starts_at": f"2026-03-{day:02d}T09:00:00Z",
    }
    sid = int(eapi.as_("alice", "POST", "/api/schedule", json=body).json()["id"])
    eapi.clock.now = eapi.clock.now.replace(day=day)  # that day, an hour before the booking
    eapi.tokens.clear()
    return sid


@pytest.mark.parametrize("stored", ["another grid", "unreadable"])
def test_stored_weights_that_cannot_seed_the_controller_start_the_run_without_them(
    eapi: Api, engine: FakeEngine, stored: str
) -> None:
    """Weights learned before a controller change (another CMAC grid), or bytes that are no saved array:
    the session starts without learned feedforward (not refused, no 500), and the audit log says why."""
    p, plan, sid = new_scheduled(eapi)
    first = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play()
    engine.finish("completed")  # stores the fake's weights, shape (6,)
    _flush(eapi)
    if stored == "another grid":
        engine.weights_shape = (2, 169)
    else:
        with eapi.db.transaction() as s:
            s.get(SessionRun, first).cmac_weights = b"\x93NUMPY garbage"
    r = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": _next_session(eapi, p, plan, 3)})
    assert r.status_code == 201, r.text
    load = [c for c in engine.commands if isinstance(c, LoadPlan)][-1]
    assert load.run_id == str(r.json()["id"]) and load.cmac_weights is None
    assert isinstance(engine.commands[-1], Start)
    with eapi.db.read_session() as s:
        why = s.scalars(select(AuditLog.new).where(AuditLog.action == "run.cmac_weights_not_used")).one()
    assert ("shape" if stored == "another grid" else "not a saved array") in why["reason"]


def test_telemetry_csv_download(eapi: Api, engine: FakeEngine) -> None:
    _, _, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play(3.0)
    engine.finish("completed")
    _flush(eapi)
    r = eapi.as_("alice", "GET", f"/api/runs/{run_id}/telemetry.csv?every=10")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(r.text)))
    assert rows[0][:5] == ["t_s", "state", "state_name", "theta_d_deg", "theta_deg"] and len(rows) == 1 + 300
    t = np.array([float(x[0]) for x in rows[1:]])
    assert np.allclose(np.diff(t), 0.01)
    # the integer codes are named beside them (the fake streams state 2 and flags 2)
    col = {name: [x[i] for x in rows[1:]] for i, name in enumerate(rows[0])}
    assert rows[0][rows[0].index("flags") + 1] == "flag_names"
    assert set(col["state"]) == {"2"} and set(col["state_name"]) == {"running"}
    assert set(col["flags"]) == {"2"} and set(col["flag_names"]) == {"energised"}
    assert eapi.as_("bob", "GET", f"/api/runs/{run_id}/telemetry.csv").status_code == 404


def test_telemetry_csv_names_every_state_code_and_flag_bit() -> None:
    from backend.api.runs import csv_columns
    from backend.engine import layout

    bits = [layout.F_VENTED, layout.F_ENERGISED, layout.F_TRIPPED, layout.F_APPROACH]
    bits += [layout.F_PAUSED, layout.F_STALE, layout.F_MISSED]
    assert bits == [1 << i for i in range(len(layout.FLAG_NAMES))]
    states = np.array([layout.IDLE, layout.RUNNING, layout.FAULT, 17.0])
    flags = np.array(
        [layout.F_VENTED, layout.F_ENERGISED | layout.F_APPROACH, layout.F_VENTED | 36, 0], float
    )
    names, cols = csv_columns({"t_s": np.arange(4.0), "state": states, "flags": flags})
    assert names == ["t_s", "state", "state_name", "flags", "flag_names"]
    assert cols[2] == ["idle", "running", "fault", ""]
    assert cols[4] == ["vented", "energised+approach", "vented+tripped+stale", ""]
    assert cols[1] == ["0", "2", "5", "17"] and cols[0] == ["0", "1", "2", "3"]


def test_LOG_2_stop_is_audited_and_run_ends_stopped(eapi: Api, engine: FakeEngine) -> None:
    _, _, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play(2.0)
    assert eapi.as_("bob", "POST", f"/api/runs/{run_id}/stop", json={}).status_code == 404
    r = eapi.as_("alice", "POST", f"/api/runs/{run_id}/stop", json={"reason": "clinician"})
    assert r.status_code == 202 and isinstance(engine.commands[-1], Stop)
    _flush(eapi)
    assert eapi.as_("alice", "GET", f"/api/runs/{run_id}").json()["status"] == "stopped"
    assert eapi.as_("alice", "POST", f"/api/runs/{run_id}/stop", json={}).status_code == 409
    with eapi.db.read_session() as s:
        actions = list(s.scalars(select(AuditLog.action).where(AuditLog.entity == "session_run")))
    assert actions == ["run.start", "run.stop", "run.end"]


def test_safety_stop_records_event_and_post_mortem(eapi: Api, engine: FakeEngine) -> None:
    p, _, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play(2.0)
    fr = FaultRecord(
        "speed_above_limit",
        "LIM-3",
        75.0,
        1.9,
        "2026-03-02T09:00:02Z",
        1,
        {"t_s": np.arange(100) / 1000, "theta_deg": np.linspace(0, 5, 100)},
    )
    engine.finish("stopped_by_safety", fr)
    _flush(eapi)
    run = eapi.as_("alice", "GET", f"/api/runs/{run_id}").json()
    assert run["status"] == "stopped_by_safety" and run["fault_record"]["safety_id"] == "LIM-3"
    events = eapi.as_("alice", "GET", f"/api/patients/{p['id']}/events").json()
    assert [(e["kind"], e["cause_code"], e["priority"]) for e in events] == [
        ("stopped_by_safety", "speed_above_limit", "high")
    ]
    r = eapi.as_("alice", "POST", f"/api/events/{events[0]['id']}/ack")
    assert r.status_code == 200 and r.json()["acknowledged_by"] == eapi.ids["alice"]
    assert eapi.as_("alice", "POST", f"/api/events/{events[0]['id']}/ack").status_code == 409
    assert eapi.as_("bob", "POST", f"/api/events/{events[0]['id']}/ack").status_code == 404


@pytest.mark.parametrize("alarm_first", [False, True], ids=["outcome_first", "alarm_first"])
def test_ALM_1_one_safety_trip_stores_one_safety_event(
    eapi: Api, engine: FakeEngine, alarm_first: bool
) -> None:
    """A trip reaches the clinical layer twice (the alarm, and the run's outcome carrying it): one event,
    with the alarm's time, cause and safety ID, naming the run that keeps the fault record."""
    from backend.engine.types import Alarm

    p, _, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play(2.0)
    fr = FaultRecord(
        "heartbeat_lost",
        "WDG-4",
        2.3,
        1.95,
        "2026-03-02T09:00:03.250+00:00",
        0,
        {"t_s": np.arange(100) / 1000, "theta_deg": np.linspace(0, 5, 100)},
    )
    engine.finish("stopped_by_safety", fr, alarm_first=alarm_first)
    _flush(eapi)
    (ev,) = eapi.as_("alice", "GET", f"/api/patients/{p['id']}/events").json()
    assert (ev["kind"], ev["cause_code"], ev["priority"], ev["run_id"]) == (
        "stopped_by_safety",
        "heartbeat_lost",
        "high",
        run_id,
    )
    assert (
        ev["at"].startswith("2026-03-02T09:00:03.25") and ev["message"] == "WDG-4 heartbeat_lost (value 2.3)"
    )
    run = eapi.as_("alice", "GET", f"/api/runs/{run_id}").json()
    assert run["fault_record"]["safety_id"] == "WDG-4" and run["fault_record"]["t_s"] == 1.95
    with eapi.db.read_session() as s:
        assert s.scalar(select(func.count()).select_from(SafetyEvent)) == 1
        post_mortem = s.scalar(
            select(TelemetryChunkRow.n_samples).where(
                TelemetryChunkRow.run_id == run_id, TelemetryChunkRow.seq == -1
            )
        )
        kinds = list(s.scalars(select(AuditLog.action).where(AuditLog.entity == "safety_event")))
    assert post_mortem == 100
    assert kinds == (
        ["safety.alarm", "safety.stopped_by_safety"] if alarm_first else ["safety.stopped_by_safety"]
    )
    # a later trip (re-armed, then an e-stop while idle) is another event, even when the engine names the
    # run: the station's, not the patient's (the run had ended)
    engine.alarm_listeners[0](
        Alarm(7, "high", "2026-03-02T09:05:00.000+00:00", "estop", "STOP-1", str(run_id), "estop (value 1)")
    )
    _flush(eapi)
    events = eapi.as_("alice", "GET", f"/api/patients/{p['id']}/events").json()
    assert [(e["kind"], e["cause_code"]) for e in events] == [("stopped_by_safety", "heartbeat_lost")]
    station = eapi.as_("alice", "GET", "/api/events").json()
    assert [(e["kind"], e["cause_code"], e["run_id"], e["patient_id"]) for e in station][0] == (
        "alarm",
        "estop",
        None,
        None,
    )


def test_engine_refusal_aborts_the_run_with_409(eapi: Api, engine: FakeEngine) -> None:
    _, _, sid = new_scheduled(eapi)
    engine.refuse_next = True
    r = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid})
    assert r.status_code == 409 and "arm not ready" in r.text
    with eapi.db.read_session() as s:
        assert s.scalar(select(SessionRun.status)) == "aborted"


def test_run_on_another_station_or_busy_engine_is_409(eapi: Api, engine: FakeEngine) -> None:
    _, _, sid = new_scheduled(eapi, station="st-9")
    r = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid})
    assert r.status_code == 409 and "st-9" in r.text
    engine.state = "fault"
    _, _, sid2 = new_scheduled(eapi, user="bob")
    assert eapi.as_("bob", "POST", "/api/runs", json={"scheduled_session_id": sid2}).status_code == 409


def test_run_without_engine_is_409(api: Api) -> None:
    _, _, sid = new_scheduled(api)
    r = api.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid})
    assert r.status_code == 409 and "no engine" in r.text


def test_progression_proposes_after_k_good_sessions(eapi: Api, engine: FakeEngine) -> None:
    p, plan, _ = new_scheduled(eapi)
    for day in (3, 4):
        sid = _next_session(eapi, p, plan, day)
        assert eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).status_code == 201
        engine.play()
        engine.finish("completed")
        _flush(eapi)
    got = eapi.as_("alice", "GET", f"/api/plans/{plan['id']}").json()
    assert [v["status"] for v in got["versions"]] == ["active", "proposed"]
    assert got["versions"][1]["blocks"][0]["high_deg"] == CONVEX["high_deg"] + 3.0
    d = eapi.as_("alice", "POST", f"/api/plans/{plan['id']}/progression").json()
    assert d["proposed"]["version"] == 2 and "awaits" in d["reason"]
    assert (
        eapi.as_("alice", "POST", f"/api/plans/{plan['id']}/versions/2/accept").json()["status"] == "active"
    )


def test_ALM_1_engine_alarms_stored_as_safety_events(eapi: Api, engine: FakeEngine) -> None:
    from backend.engine.types import Alarm

    p, _, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    writer = eapi.app.state.clinical.writer
    writer.on_alarm(
        Alarm(1, "high", "2026-03-02T09:00:01.5+00:00", "sensor_stale", "WDG-3", str(run_id), "no sample")
    )
    _flush(eapi)
    (ev,) = eapi.as_("alice", "GET", f"/api/patients/{p['id']}/events").json()
    assert (ev["kind"], ev["priority"], ev["cause_code"], ev["run_id"]) == (
        "alarm",
        "high",
        "sensor_stale",
        run_id,
    )
    assert ev["at"].startswith("2026-03-02T09:00:01.5") and "WDG-3" in ev["message"]
