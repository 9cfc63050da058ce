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

    def snapshot(self) -> Any:
        return {"state": self.state, "run_id": self.run_id}

    def stop(self) -> None:
        pass


@pytest.fixture
def station(tmp_path: Any, clock: Any) -> Iterator[tuple[Api, StationEngine]]:
    """The full app (``backend.app.create_app``) on the stand-in engine, with alice, bob and admin."""
    from backend.app import create_app

    eng = StationEngine()
    app = create_app(
        Settings(data_dir=tmp_path, station="st-1", viser_port=0, stop_port=-1, early_start_min=90.0),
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
    eng.state = "running"
    r = a.client.post("/api/engine/stop", content=b'{"reason": "' + b"x" * (2 * 1024 * 1024) + b'"}')
    assert r.status_code == 202 and r.json()["command"] == "stop"  # taken, with its default reason
    assert type(eng.commands[-1]).__name__ == "Stop" and eng.commands[-1].reason == "clinician"

    def chunks() -> Any:
        for _ in range(40):
            yield b"x" * 65536

    assert a.client.post("/api/engine/stop", content=chunks()).status_code == 202

    def small() -> Any:
        yield b'{"reason": "api"}'

    assert (
        a.client.post(
            "/api/engine/stop", content=small(), headers={"content-type": "application/json"}
        ).status_code
        == 202
    )
    assert eng.commands[-1].reason == "api"  # a chunked stop within the limit keeps its reason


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


# -- the engine's state and commands: who may read and command them -------------------------------------


def test_Access_engine_state_and_presets_need_a_login_and_estop_stays_open(
    station: tuple[Api, StationEngine],
) -> None:
    a, eng = station
    for path in ("/api/engine", "/api/engine/presets"):
        assert a.client.get(path).status_code == 401, path
        assert a.as_("bob", "GET", path).status_code == 200, path
    assert a.client.post("/api/engine/estop").status_code == 202
    assert a.client.post("/api/engine/stop").status_code == 202


def _engine_audit(a: Api) -> list[tuple[str, int | None]]:
    from sqlalchemy import select

    from sessions_db.models import AuditLog

    with a.db.read_session() as s:
        rows = s.scalars(select(AuditLog).where(AuditLog.action.in_(("engine.pause", "engine.resume"))))
        return [(r.action, r.actor_id) for r in rows]


def test_Access_only_the_sessions_clinician_or_an_admin_pauses_and_resumes_it_LOG_2(
    station: tuple[Api, StationEngine],
) -> None:
    a, eng = station
    _, _, sid = new_scheduled(a)
    assert a.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).status_code == 201
    assert eng.state == "running"
    r = a.as_("bob", "POST", "/api/engine/pause")
    assert r.status_code == 403 and "started this session" in r.text
    assert a.as_("alice", "POST", "/api/engine/pause").status_code == 202
    eng.state = "paused"  # the stand-in engine applies no pause itself
    assert a.as_("bob", "POST", "/api/engine/resume").status_code == 403
    assert a.as_("admin", "POST", "/api/engine/resume").status_code == 202
    assert _engine_audit(a) == [("engine.pause", a.ids["alice"]), ("engine.resume", a.ids["admin"])]


def test_Access_a_demo_run_is_paused_by_whoever_started_it(station: tuple[Api, StationEngine]) -> None:
    a, eng = station
    assert (
        a.as_("alice", "POST", "/api/engine/demo-run", json={"preset": "fig17c_convex_low"}).status_code
        == 202
    )
    assert eng.state == "running"
    assert a.as_("bob", "POST", "/api/engine/pause").status_code == 403
    assert a.as_("alice", "POST", "/api/engine/pause").status_code == 202


# -- accounts: the last administrator, the password policy, one's own password -----------------------------


def test_Access_the_last_active_administrator_cannot_demote_or_deactivate_itself(api: Api) -> None:
    me = api.ids["admin"]
    for change in ({"role": "clinician"}, {"active": False}):
        r = api.as_("admin", "PATCH", f"/api/clinicians/{me}", json=change)
        assert r.status_code == 409 and "last active administrator" in r.text, change
    assert (
        api.as_("admin", "PATCH", f"/api/clinicians/{api.ids['bob']}", json={"role": "admin"}).status_code
        == 200
    )
    assert api.as_("admin", "PATCH", f"/api/clinicians/{me}", json={"role": "clinician"}).status_code == 200
    r = api.as_("bob", "PATCH", f"/api/clinicians/{api.ids['bob']}", json={"active": False})
    assert r.status_code == 409  # bob is the last one now


def test_Access_password_policy(api: Api) -> None:
    def create(username: str, password: str) -> Any:
        body = {"username": username, "display_name": "N", "password": password}
        return api.as_("admin", "POST", "/api/clinicians", json=body)

    for pw, why in (
        ("aaaaaaaaaa", "repeated"),
        ("abababababab", "repeated"),
        ("carol.smith", "user name"),
        ("CAROL.SMITH", "user name"),
        ("password123", "commonest"),
        ("Qwertyuiop", "commonest"),
        ("short1", "at least 10"),
    ):
        r = create("carol.smith", pw)
        assert r.status_code == 422 and why in r.text, (pw, r.text)
    assert create("carol.smith", "a fine long passphrase").status_code == 201
    r = api.as_("admin", "PATCH", f"/api/clinicians/{api.ids['bob']}", json={"password": "bob"})
    assert r.status_code == 422
    r = api.as_("admin", "PATCH", f"/api/clinicians/{api.ids['bob']}", json={"password": "zzzzzzzzzzzz"})
    assert r.status_code == 422 and "repeated" in r.text


def test_Access_LOG_2_a_clinician_changes_their_own_password_and_other_logins_end(api: Api) -> None:
    from sqlalchemy import select

    from sessions_db.models import AuditLog

    h = api.h("alice")
    other = api.client.post("/api/auth/token", json={"username": "alice", "password": PASSWORD}).json()
    other_h = {"Authorization": f"Bearer {other['access_token']}"}
    new = "a brand new passphrase"
    r = api.client.post(
        "/api/auth/password", headers=h, json={"current_password": "wrong one!", "new_password": new}
    )
    assert r.status_code == 422 and "current_password" in r.text
    r = api.client.post(
        "/api/auth/password", headers=h, json={"current_password": PASSWORD, "new_password": "alice"}
    )
    assert r.status_code == 422 and "new_password" in r.text
    r = api.client.post(
        "/api/auth/password", headers=h, json={"current_password": PASSWORD, "new_password": new}
    )
    assert r.status_code == 204
    assert api.client.get("/api/auth/me", headers=h).status_code == 200  # this login stays
    assert api.client.get("/api/auth/me", headers=other_h).status_code == 401  # the others end
    assert (
        api.client.post("/api/auth/token", json={"username": "alice", "password": PASSWORD}).status_code
        == 401
    )
    assert api.client.post("/api/auth/token", json={"username": "alice", "password": new}).status_code == 200
    with api.db.read_session() as s:
        row = s.scalars(select(AuditLog).where(AuditLog.action == "auth.password_change")).one()
        assert row.actor_id == api.ids["alice"] and PASSWORD not in str(row.new) and new not in str(row.new)
    assert (
        api.client.post(
            "/api/auth/password", json={"current_password": new, "new_password": "x" * 12}
        ).status_code
        == 401
    )


# -- answers are not kept by browsers or proxies, not sniffed; the report runs nothing ---------------------


def test_api_answers_are_no_store_and_nosniff_and_the_report_has_a_csp(api: Api) -> None:
    p = new_patient(api)
    for path in ("", ".csv", ".html"):
        r = api.as_("alice", "GET", f"/api/patients/{p['id']}/progress{path}")
        assert r.status_code == 200, path
        assert r.headers["cache-control"] == "no-store" and r.headers["x-content-type-options"] == "nosniff"
    csp = api.as_("alice", "GET", f"/api/patients/{p['id']}/progress.html").headers["content-security-policy"]
    assert "default-src 'none'" in csp and "script-src" not in csp and "frame-ancestors 'none'" in csp
    for r in (api.client.get("/api/patients"), api.as_("alice", "GET", "/api/patients/999")):
        assert r.status_code in (401, 404) and r.headers["cache-control"] == "no-store"


# -- strict input types ------------------------------------------------------------------------------------


def test_no_booleans_or_strings_as_numbers_no_numbers_as_booleans_no_nul_in_text(api: Api) -> None:
    base = {**apikit.PATIENT, "code": "P-strict"}
    for field, value in (
        ("theta_max_deg", True),
        ("theta_max_deg", "40"),
        ("p_max_bar", False),
        ("display_name", "Ann\x00Example"),
        ("notes", "a\x00"),
        ("code", 12),
    ):
        r = api.as_("alice", "POST", "/api/patients", json={**base, field: value})
        assert r.status_code == 422 and field in r.text, (field, value, r.text)
    assert api.as_("alice", "POST", "/api/patients", json={**base, "theta_max_deg": 40}).status_code == 201
    bob = api.ids["bob"]
    for change in ({"active": 0}, {"active": "false"}, {"display_name": "B\x00"}):
        r = api.as_("admin", "PATCH", f"/api/clinicians/{bob}", json=change)
        assert r.status_code == 422, change
    assert api.as_("bob", "GET", "/api/auth/me").status_code == 200  # still active
    p = new_patient(api)
    plan = {"patient_id": p["id"], "name": "n", "blocks": [{**apikit.CONVEX, "cycles": "2"}]}
    assert api.as_("alice", "POST", "/api/plans", json=plan).status_code == 422
    plan["blocks"] = [{**apikit.CONVEX, "cycles": True}]
    assert api.as_("alice", "POST", "/api/plans", json=plan).status_code == 422
    r = api.client.post("/api/auth/token", json={"username": "alice\x00", "password": PASSWORD})
    assert r.status_code == 422


# -- booking policy -----------------------------------------------------------------------------------------


@pytest.fixture
def policy_eapi(tmp_path: Any, clock: Any, engine: FakeEngine) -> Iterator[Api]:
    """The API with the booking policy's default (``early_start_min`` 15 min)."""
    yield from apikit.make_api(
        Settings(data_dir=tmp_path, station="st-1"), clock, engine_factory=lambda: engine
    )


def test_a_session_starts_at_most_15_minutes_before_its_booking(policy_eapi: Api, engine: FakeEngine) -> None:
    a = policy_eapi
    assert Settings().early_start_min == 15.0
    _, _, sid = new_scheduled(a)  # booked 09:00; the clock reads 08:00
    a.clock.advance(minutes=44)
    a.tokens.clear()  # logged off after inactivity meanwhile: log in again
    r = a.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid})
    assert r.status_code == 409 and "08:45 UTC" in r.text and "15 min early" in r.text
    assert engine.commands == []
    a.clock.advance(minutes=1)
    assert a.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).status_code == 201


# -- telemetry loss is recorded and shown ------------------------------------------------------------------


def test_a_completed_run_with_lost_telemetry_is_shown_with_its_gap(eapi: Api, engine: FakeEngine) -> None:
    from backend.engine.types import SessionOutcome

    p, _, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play(2.0)
    _flush(eapi)
    # the loop ran 3000 periods; one second of them never reached the database
    engine.state = "idle"
    eapi.app.state.clinical.writer.on_outcome(
        SessionOutcome(str(run_id), "completed", {"periods": 3000, "rate_hz": 1000.0}, None)
    )
    _flush(eapi)
    run = eapi.as_("alice", "GET", f"/api/runs/{run_id}").json()
    assert run["status"] == "completed" and run["telemetry_complete"] is False
    assert (run["samples"], run["samples_expected"], run["samples_lost"]) == (2000, 3000, 1000)
    (row,) = eapi.as_("alice", "GET", f"/api/patients/{p['id']}/progress").json()["sessions"]
    assert row["telemetry_complete"] is False and row["samples_lost"] == 1000
    html = eapi.as_("alice", "GET", f"/api/patients/{p['id']}/progress.html").text
    assert "completed (telemetry gap: 1000 samples lost)" in html
    csv_text = eapi.as_("alice", "GET", f"/api/patients/{p['id']}/progress.csv").text
    assert "samples_lost,telemetry_complete" in csv_text.splitlines()[0] and ",1000,False" in csv_text


def test_the_data_layers_energised_states_are_the_engines() -> None:
    from backend.engine.layout import STATE_NAMES
    from sessions_db.outcomes import ENERGISED_STATES

    assert [STATE_NAMES[int(s)] for s in ENERGISED_STATES] == ["running", "paused"]


# -- storage trouble ---------------------------------------------------------------------------------------


def test_storage_trouble_degrades_health_keeps_the_data_and_frees_the_station_when_it_ends(
    eapi: Api, engine: FakeEngine, monkeypatch: Any
) -> None:
    import sqlite3
    import time

    writer = eapi.app.state.clinical.writer
    writer.retry_s = 0.02
    p, plan, sid = new_scheduled(eapi)
    run_id = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    engine.play(2.0)
    _flush(eapi)
    assert eapi.client.get("/api/health").status_code == 200
    real = type(writer.db).transaction

    def full(_self: Any) -> Any:
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(type(writer.db), "transaction", full)  # the disk fills up mid-session
    engine.play(2.0)
    engine.finish("completed")
    deadline = time.monotonic() + 10
    while writer.pending[1] == 0 or writer.failing is None:  # the writer thread meets the full disk
        assert time.monotonic() < deadline
        time.sleep(0.01)
    r = eapi.client.get("/api/health")
    assert r.status_code == 503 and r.json()["status"] == "degraded"
    storage = r.json()["storage"]
    assert storage["ok"] is False and "disk is full" in storage["error"] and storage["pending_outcomes"] == 1
    assert storage["pending_chunks"] == 2
    assert eapi.as_("alice", "GET", f"/api/runs/{run_id}").json()["status"] == "running"  # not yet stored
    body = {
        "patient_id": p["id"],
        "plan_id": plan["id"],
        "station": "st-1",
        "starts_at": "2026-03-02T09:30:00Z",
    }
    sid2 = eapi.as_("alice", "POST", "/api/schedule", json=body).json()["id"]
    r = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid2})
    assert r.status_code == 503 and "cannot record" in r.text
    r = eapi.client.post("/api/auth/token", json={"username": "bob", "password": PASSWORD})
    assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"  # not a bare 500
    monkeypatch.setattr(type(writer.db), "transaction", real)  # space again
    _flush(eapi)
    assert writer.failing is None and eapi.client.get("/api/health").status_code == 200
    run = eapi.as_("alice", "GET", f"/api/runs/{run_id}").json()
    assert run["status"] == "completed" and run["samples"] == 4000  # nothing lost while it waited
    assert eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid2}).status_code == 201


# -- the contract ----------------------------------------------------------------------------------------


def test_openapi_declares_security_error_problems_links_and_paging() -> None:
    from backend.app import create_app

    doc = create_app(Settings(viser_port=0)).openapi()
    assert set(doc["components"]["securitySchemes"]) == {"bearerAuth", "cookieAuth"}
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    problem_ref = {"$ref": "#/components/schemas/Problem"}
    for path, item in doc["paths"].items():
        for method, op in item.items():
            responses = op["responses"]
            assert any(k.startswith("2") for k in responses), (method, path)
            ok = next(k for k in responses if k.startswith("2"))
            assert responses[ok].get("content") or ok == "204" or method == "post", (method, path)
            for status, r in responses.items():
                if status[0] in "45" and (path, status) != ("/api/health", "503"):  # health: its own body
                    assert r["content"]["application/problem+json"]["schema"] == problem_ref, (
                        method,
                        path,
                        status,
                    )
            if path.startswith(
                ("/api/patients", "/api/plans", "/api/runs", "/api/audit", "/api/engine/pause")
            ):
                assert op["security"] == [{"bearerAuth": []}, {"cookieAuth": []}], (method, path)
                assert {"401", "403"} <= set(responses), (method, path)
    assert {"401", "403"}.isdisjoint(doc["paths"]["/api/engine/estop"]["post"]["responses"])
    assert "429" in doc["paths"]["/api/auth/token"]["post"]["responses"]
    assert "503" in doc["paths"]["/api/health"]["get"]["responses"]
    assert "413" in doc["paths"]["/api/patients"]["post"]["responses"]
    link = doc["paths"]["/api/patients"]["post"]["responses"]["201"]["links"]["GetPatient"]
    assert link["parameters"] == {"patient_id": "$response.body#/id"}
    assert doc["paths"]["/api/engine"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    for path in (
        "/api/audit",
        "/api/events",
        "/api/runs",
        "/api/patients",
        "/api/plans",
        "/api/schedule",
        "/api/clinicians",
    ):
        names = {p["name"] for p in doc["paths"][path]["get"]["parameters"]}
        assert {"limit", "offset"} <= names, path
    range_deg = doc["components"]["schemas"]["PreviewResponse"]["properties"]["range_deg"]
    assert range_deg["type"] == "array" and "prefixItems" not in range_deg


def test_a_json_body_that_is_not_utf8_answers_422_naming_the_body(api: Api) -> None:
    """Bytes that are not UTF-8 under a JSON content type: the same 422 as a body that is not JSON, on a
    login route and a data route alike (FastAPI's own answer is an undocumented 400)."""
    for path, headers in (("/api/auth/token", {}), ("/api/patients", api.h("alice"))):
        r = api.client.post(path, headers={**headers, "content-type": "application/json"}, content=b"\xb3-")
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", path
        assert r.json()["detail"] == "body: the request body is not valid UTF-8 JSON"
        assert r.json()["errors"][0]["loc"] == ["body"]
    new_patient(api)  # nothing stored, the server goes on


def test_every_error_is_a_problem(api: Api) -> None:
    r = api.client.get("/api/patients")
    assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
    assert r.headers["www-authenticate"] == "Bearer"
    assert r.json() == {
        "type": "about:blank",
        "title": "Unauthorized",
        "status": 401,
        "detail": "not logged in",
    }
    r = api.as_("alice", "GET", "/api/patients/12345")
    assert r.status_code == 404 and r.json()["errors"][0]["loc"] == ["path", "patient_id"]
    r = api.as_("alice", "POST", "/api/patients", json={"code": "x"})
    body = r.json()
    assert r.status_code == 422 and body["title"] == "Unprocessable Entity" and len(body["errors"]) > 3
    assert {e["loc"][-1] for e in body["errors"]} >= {"display_name", "theta_max_deg"}
    assert api.as_("alice", "GET", "/api/audit").json()["status"] == 403
    assert api.client.get("/api/nowhere").json()["status"] == 404


def test_audit_log_pages_and_filters_by_action_and_time(api: Api) -> None:
    for user in ("alice", "alice", "alice", "bob"):
        new_patient(api, user)
    rows = api.as_("admin", "GET", "/api/audit", params={"action": "patient.create"}).json()
    assert len(rows) == 4
    page = api.as_(
        "admin", "GET", "/api/audit", params={"action": "patient.create", "limit": 2, "offset": 2}
    ).json()
    assert [r["id"] for r in page] == [r["id"] for r in rows[2:4]]
    cut = rows[1]["at"]  # newest first
    later = api.as_("admin", "GET", "/api/audit", params={"action": "patient.create", "since": cut}).json()
    assert [r["id"] for r in later] == [r["id"] for r in rows[:2]]
    earlier = api.as_("admin", "GET", "/api/audit", params={"action": "patient.create", "until": cut}).json()
    assert [r["id"] for r in earlier] == [r["id"] for r in rows[2:]]
    assert (
        api.as_("admin", "GET", "/api/audit", params={"since": "9999-12-31T23:59:59-12:00"}).status_code
        == 422
    )


def test_health_reports_a_nearly_full_disk_before_any_write_fails(api: Api, monkeypatch: Any) -> None:
    from collections import namedtuple

    import backend.api.health

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(
        backend.api.health.shutil, "disk_usage", lambda _p: usage(10**9, 10**9 - 2**20, 2**20)
    )
    r = api.client.get("/api/health")
    assert r.status_code == 503 and "1 MiB free" in r.json()["storage"]["error"]
    monkeypatch.undo()  # space again
    r = api.client.get("/api/health")
    assert r.status_code == 200, r.text


def test_LOG_2_who_supervises_a_run_is_audited_once_not_every_heartbeat(
    station: tuple[Api, StationEngine],
) -> None:
    from sqlalchemy import select

    from sessions_db.models import AuditLog

    a, eng = station
    _, _, sid = new_scheduled(a)
    run_id = a.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()["id"]
    for _ in range(5):
        assert a.as_("alice", "POST", "/api/engine/heartbeat").status_code == 202
    assert a.as_("admin", "POST", "/api/engine/heartbeat").status_code == 202
    with a.db.read_session() as s:
        rows = s.scalars(
            select(AuditLog).where(AuditLog.action == "engine.supervise").order_by(AuditLog.id)
        ).all()
        got = [(r.actor_id, r.new["run_id"]) for r in rows]
    assert got == [(a.ids["alice"], str(run_id)), (a.ids["admin"], str(run_id))]
