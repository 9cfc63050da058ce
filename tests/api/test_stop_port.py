"""The stop port (backend.api.stop_port): e-stops and stops served outside the event loop, with the API
routes' contract (STOP-1 never refused, LOG-2 audited)."""

from __future__ import annotations

import http.client
import json
import socket

import apikit
import pytest
from apikit import TestClient, log_in_client
from sqlalchemy import select

from backend.api.stop_port import StopPort
from backend.settings import Settings
from sessions_db.models import AuditLog

fast_argon2 = apikit.fast_argon2  # pytest fixture (see apikit)


@pytest.fixture
def served(tmp_path):
    from backend.app import create_app

    app = create_app(Settings(data_dir=tmp_path, viser_port=0), viewer=False)
    with TestClient(app) as client:
        log_in_client(client, app)  # GET /api/engine needs a login; the stop port's stops do not
        yield client, app


def _post(port: int, path: str = "/api/engine/estop", body: bytes = b"", method: str = "POST"):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, path, body=body, headers={"Content-Type": "text/plain"})
        r = conn.getresponse()
        return r.status, json.loads(r.read() or b"null")
    finally:
        conn.close()


def _wait_state(client, state: str) -> dict:
    for _ in range(2000):  # the loop applies a stop at its next period (polling, no sleeps)
        e = client.get("/api/engine").json()
        if e["state"] == state:
            return e
    raise AssertionError(f"engine never reached {state}: {e['state']}")


def _audited(app, action: str) -> AuditLog:
    """The one audit row of ``action`` (LOG-2)."""
    with app.state.clinical.db.transaction() as s:
        row = s.scalars(select(AuditLog).where(AuditLog.action == action)).one()
        s.expunge(row)
        return row


def test_STOP_1_LOG_2_an_estop_on_the_stop_port_latches_a_fault_and_is_audited(served) -> None:
    client, app = served
    info = client.get("/api/engine").json()["stop_port"]
    assert info["host"] == "127.0.0.1" and info["port"] > 0
    status, answer = _post(info["port"], body=b'{"source": "hardware"}')
    assert status == 202 and answer["command"] == "estop" and answer["source"] == "hardware"
    e = _wait_state(client, "fault")
    assert e["last_stop"]["submitted_ns"] >= answer["submitted_ns"]  # this very stop reached the loop
    row = _audited(app, "engine.estop")
    assert row.actor_id is None
    assert row.new == {"source": "hardware", "via": "stop-port", "authenticated": False}


@pytest.mark.parametrize(
    ("body", "source", "given"),
    [
        (b"", "api", None),
        (b"not json", "other", "<not JSON>"),
        (b'{"source": "the patient"}', "other", '"the patient"'[1:-1]),
        (b"x" * 2000, "other", "<body over 1024 bytes>"),
    ],
)
def test_STOP_1_the_stop_port_never_refuses_for_the_body(served, body: bytes, source: str, given) -> None:
    client, _ = served
    port = client.get("/api/engine").json()["stop_port"]["port"]
    status, answer = _post(port, body=body)
    assert status == 202 and (answer["source"], answer["source_given"]) == (source, given)
    _wait_state(client, "fault")


def test_STOP_1_a_chunked_body_still_stops(served) -> None:
    client, _ = served
    port = client.get("/api/engine").json()["stop_port"]["port"]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request("POST", "/api/engine/estop", body=iter([b'{"source": ', b'"hardware"}']))  # chunked
        r = conn.getresponse()
        answer = json.loads(r.read())
        assert r.status == 202 and (answer["source"], answer["source_given"]) == (
            "other",
            "<chunked body, not read>",
        )
    finally:
        conn.close()
    _wait_state(client, "fault")


def test_STOP_2_LOG_2_a_stop_on_the_stop_port_ends_the_run_as_stopped_and_is_audited(served) -> None:
    from backend.engine import PatientLimits
    from backend.engine.commands import LoadPlan, Start
    from control_core.trajectories import Hold, Sequence

    client, app = served
    engine = app.state.engine
    ended = []
    engine.add_session_listener(ended.append)
    engine.submit(LoadPlan("port-stop-1", Sequence([Hold(5.0, 30.0)]), PatientLimits(-5.0, 40.0, 200.0, 6.0)))
    engine.submit(Start())
    _wait_state(client, "running")
    port = client.get("/api/engine").json()["stop_port"]["port"]
    status, answer = _post(port, "/api/engine/stop", body=b'{"reason": "clinician"}')
    assert status == 202 and answer["command"] == "stop"
    assert (answer["reason"], answer["reason_given"]) == ("clinician", None)
    for _ in range(2000):  # the outcome comes from the loop's thread at the run's end (no sleeps)
        e = client.get("/api/engine").json()
        if ended and e["state"] in ("stopping", "idle"):
            break
    assert [o.status for o in ended] == ["stopped"]  # a stop, not a fault: nothing to re-arm
    assert e["state"] in ("stopping", "idle") and e["last_stop"]["submitted_ns"] >= answer["submitted_ns"]
    assert e["last_stop"]["vented_ns"] >= e["last_stop"]["seen_ns"] > 0
    row = _audited(app, "engine.stop")
    assert row.actor_id is None
    assert row.new == {"reason": "clinician", "via": "stop-port", "authenticated": False}


@pytest.mark.parametrize(
    ("body", "reason", "given"),
    [
        (b"", "clinician", None),
        (b'{"reason": "plan_replaced"}', "plan_replaced", None),
        (b"not json", "other", "<not JSON>"),
        (b'{"reason": 7}', "other", "7"),
        (b"[1]", "other", "<not a JSON object>"),
        (b"x" * 2000, "other", "<body over 1024 bytes>"),
    ],
)
def test_STOP_1_a_stop_on_the_stop_port_is_never_refused_for_its_body(served, body, reason, given) -> None:
    client, app = served
    port = client.get("/api/engine").json()["stop_port"]["port"]
    status, answer = _post(port, "/stop", body=body)
    assert status == 202 and (answer["reason"], answer["reason_given"]) == (reason, given)
    for _ in range(2000):  # the engine saw it (an idle engine has nothing to stop, and stays idle)
        last = client.get("/api/engine").json()["last_stop"]
        if last and last["submitted_ns"] >= answer["submitted_ns"]:
            break
    assert last["submitted_ns"] >= answer["submitted_ns"]
    row = _audited(app, "engine.stop")
    assert row.new["reason"] == reason and row.new.get("reason_given") == given


def test_the_stop_port_serves_nothing_else(served) -> None:
    client, _ = served
    port = client.get("/api/engine").json()["stop_port"]["port"]
    status, answer = _post(port, "/api/patients")
    assert status == 404 and "POST /api/engine/estop and POST /api/engine/stop" in answer["detail"]
    status, answer = _post(port, method="GET")
    assert status == 405
    assert client.get("/api/engine").json()["state"] == "idle"  # neither stopped anything


def test_a_taken_stop_port_stops_start_up_naming_it_and_shutdown_frees_it(served) -> None:
    client, app = served
    port = client.get("/api/engine").json()["stop_port"]["port"]
    with pytest.raises(OSError, match=f"stop_port={port}: cannot listen on 127.0.0.1"):
        StopPort(app.state.engine, "127.0.0.1", port).start()
    app.state.stop_port.stop()
    with socket.socket() as s:  # freed: it binds again
        s.bind(("127.0.0.1", port))


def test_stop_port_minus_one_is_off(tmp_path) -> None:
    from backend.app import create_app

    app = create_app(Settings(data_dir=tmp_path, viser_port=0, stop_port=-1), viewer=False)
    with TestClient(app) as client:
        log_in_client(client, app)
        assert client.get("/api/engine").json()["stop_port"] is None


@pytest.mark.parametrize("command", ["serve", "demo"])
def test_a_taken_fixed_stop_port_is_one_line_before_start_up(
    command: str, tmp_path, monkeypatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from backend.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        monkeypatch.setenv("REHAB_STOP_PORT", str(port))
        argv = [command, "--data-dir", str(tmp_path), "--port", "1"]
        if command == "demo":
            argv += ["--weeks", "1"]
        with pytest.raises(SystemExit) as exc:
            main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert f"stop_port={port}: cannot listen on 127.0.0.1" in err, err
