"""The clinical API under abuse and as a contract: station events, bounded bodies and collections, date
overflows, engine access, headers, strict types, booking policy."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from typing import Any

import apikit  # noqa: E402
import pytest
from apikit import PASSWORD, Api, TestClient, new_patient, new_scheduled
from fake_engine import FakeEngine

from backend.auth import hash_password
from backend.engine.types import Alarm
from backend.settings import Settings
from sessions_db.clinicians import create_clinician

api, clock, settings, fast_argon2 = apikit.FIXTURES
engine, eapi = apikit.ENGINE_FIXTURES


class StationEngine(FakeEngine):
    """The stand-in engine, served by the product's own app factory (engine routes included)."""

    arm_name = "sim"
    realtime: dict[str, Any] = {}

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass


@pytest.fixture
def station(tmp_path: Any, clock: Any) -> Iterator[tuple[Api, StationEngine]]:
    """The full app (``backend.app.create_app``) on the stand-in engine, with alice, bob and admin."""
    from backend.app import create_app

    eng = StationEngine()
    app = create_app(
        Settings(data_dir=tmp_path, station="st-1", viser_port=0, stop_port=-1),
        engine_factory=lambda _s: eng,
        viewer=False,
    )
    with TestClient(app) as client:
        app.state.clinical.clock = clock
        a = Api(client, app, clock)
        with a.db.transaction() as s:
            for name, role in (("admin", "admin"), ("alice", "clinician"), ("bob", "clinician")):
                c = create_clinician(
                    s,
                    username=name,
                    display_name=name.title(),
                    password_hash=hash_password(PASSWORD),
                    role=role,
                )
                s.flush()
                a.ids[name] = c.id
        yield a, eng


def _flush(api: Api) -> None:
    assert api.app.state.clinical.writer.flush(10.0)


def test_ALM_1_an_estop_while_idle_is_not_stored_on_the_last_runs_patient(
    eapi: Api, engine: FakeEngine
) -> None:
    p, _, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play(2.0)
    engine.finish("stopped")
    _flush(eapi)
    later = (dt.datetime.now(dt.UTC) + dt.timedelta(minutes=5)).isoformat()
    eapi.app.state.clinical.writer.on_alarm(Alarm(9, "high", later, "estop", "STOP-1", str(run_id), "e-stop"))
    _flush(eapi)
    assert eapi.as_("alice", "GET", f"/api/patients/{p['id']}/events").json() == []
    station = [e for e in eapi.as_("alice", "GET", "/api/events").json() if e["cause_code"] == "estop"]
    assert [(e["run_id"], e["patient_id"], e["station"]) for e in station] == [(None, None, "st-1")]
    # bob sees the station's e-stop too (no patient data in it), not alice's patients' events
    assert [e["cause_code"] for e in eapi.as_("bob", "GET", "/api/events").json()] == ["estop"]


# -- bodies and collections bounded before they are parsed or built ----------------------------------------


def test_a_body_above_the_limit_answers_413_before_it_is_read(api: Api) -> None:
    h = api.h("alice")
    big = b'{"code": "' + b"x" * (2 * 1024 * 1024) + b'"}'
    r = api.client.post("/api/patients", headers={**h, "content-type": "application/json"}, content=big)
    assert r.status_code == 413 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["status"] == 413 and "1048576 bytes" in r.json()["detail"]

    def chunks() -> Any:  # no Content-Length: counted as it arrives
        for _ in range(40):
            yield b"x" * 65536

    r = api.client.post("/api/patients", headers={**h, "content-type": "application/json"}, content=chunks())
    assert r.status_code == 413
    new_patient(api)  # the server goes on


def test_STOP_1_an_estop_with_a_large_body_is_never_refused(station: tuple[Api, StationEngine]) -> None:
    a, eng = station
    r = a.client.post("/api/engine/estop", content=b"{" + b" " * (2 * 1024 * 1024) + b"}")
    assert r.status_code == 202 and r.json()["command"] == "estop"
    assert type(eng.commands[-1]).__name__ == "EStop"


def test_demo_run_counts_blocks_before_building_any(
    station: tuple[Api, StationEngine], monkeypatch: Any
) -> None:
    eapi, engine = station
    import control_core.trajectories

    def never(*_a: Any, **_k: Any) -> Any:
        raise AssertionError("a block was built before the count was checked")

    monkeypatch.setattr(control_core.trajectories, "sequence_from_dict", never)
    hold = {"kind": "hold", "angle_deg": 10.0, "duration_s": 1.0}
    r = eapi.as_("alice", "POST", "/api/engine/demo-run", json={"plan": {"blocks": [hold] * 5000}})
    assert r.status_code == 422 and "blocks" in r.text


# -- dates: overflows and loose forms answer 422 --------------------------------------------------------


def test_schedule_days_and_times_out_of_range_answer_422(api: Api) -> None:
    for day in ("9999-12-31", "0001-01-01", "0", "1700000000", "2026-3-2", "2026-02-30", "tomorrow"):
        r = api.as_("alice", "GET", "/api/schedule", params={"day": day})
        assert r.status_code == 422, (day, r.status_code)
    assert api.as_("alice", "GET", "/api/schedule", params={"day": "2026-03-02"}).status_code == 200
    p = new_patient(api)
    plan = apikit.new_plan(api, p["id"])
    for at in ("9999-12-31T23:59:59-12:00", "0001-01-01T00:00:00+01:00", "9999-12-31T23:00:00Z"):
        body = {"patient_id": p["id"], "plan_id": plan["id"], "station": "st-1", "starts_at": at}
        r = api.as_("alice", "POST", "/api/schedule", json=body)
        assert r.status_code == 422, (at, r.status_code, r.text)
