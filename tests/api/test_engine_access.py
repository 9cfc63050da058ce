"""Who may command the engine when the clinical layer runs (Access, STOP-1, STOP-3, LOG-2)."""

from __future__ import annotations

import json

import apikit  # noqa: E402
import pytest
from apikit import TestClient
from sqlalchemy import select
from starlette.websockets import WebSocketDisconnect

import backend.auth
from backend.settings import Settings
from sessions_db.clinicians import create_clinician
from sessions_db.models import AuditLog

fast_argon2 = apikit.fast_argon2  # pytest fixture (see apikit)


def _alice(client, app):  # noqa: ANN001, ANN202
    """Create clinician alice in the app's database and log her in: (her id, the token answer)."""
    with app.state.clinical.db.transaction() as s:
        alice = create_clinician(
            s, username="alice", display_name="A", password_hash=backend.auth.hash_password(apikit.PASSWORD)
        )
        s.flush()
        alice_id = alice.id
    tok = client.post("/api/auth/token", json={"username": "alice", "password": apikit.PASSWORD}).json()
    return alice_id, tok


@pytest.fixture
def served(tmp_path):
    from backend.app import create_app

    app = create_app(Settings(data_dir=tmp_path, viser_port=0), viewer=False)
    with TestClient(app) as client:
        alice_id, tok = _alice(client, app)
        yield client, app, {"Authorization": f"Bearer {tok['access_token']}"}, alice_id


def _engine_audit(app) -> list[tuple[str, int | None, dict]]:
    with app.state.clinical.db.transaction() as s:
        rows = s.scalars(select(AuditLog).where(AuditLog.action.like("engine.%")).order_by(AuditLog.id)).all()
        return [(r.action, r.actor_id, r.new) for r in rows]


def test_Access_engine_commands_need_a_logged_in_clinician(served) -> None:
    client, _, auth, _ = served
    for path in (
        "/api/engine/heartbeat",
        "/api/engine/pause",
        "/api/engine/resume",
        "/api/engine/reset-stats",
    ):
        assert client.post(path).status_code == 401, path
    assert client.post("/api/engine/demo-run", json={"preset": "fig17c_convex_low"}).status_code == 401
    assert client.post("/api/engine/heartbeat", headers=auth).status_code == 202


def test_STOP_1_stops_are_never_refused_for_want_of_a_login_and_LOG_2_audits_them(served) -> None:
    client, app, auth, alice_id = served
    assert client.post("/api/engine/estop", json={"source": "dashboard"}).status_code == 202
    assert client.post("/api/engine/stop", headers=auth).status_code == 202
    log = _engine_audit(app)
    assert log[0][:2] == ("engine.estop", None) and log[0][2]["authenticated"] is False
    assert ("engine.stop", alice_id) == log[1][:2] and log[1][2]["authenticated"] is True


def test_STOP_3_LOG_2_rearm_is_by_the_logged_in_clinician_and_audited(served) -> None:
    client, app, auth, alice_id = served
    client.post("/api/engine/estop", json={"source": "dashboard"})
    for _ in range(200):  # the e-stop reaches the loop within a couple of periods
        if client.get("/api/engine", headers=auth).json()["state"] == "fault":
            break
    assert client.post("/api/engine/rearm", json={"user": "mallory"}).status_code == 401
    assert client.post("/api/engine/rearm", json={"user": "mallory"}, headers=auth).status_code == 202
    action, actor, detail = _engine_audit(app)[-1]
    assert (action, actor, detail["user"]) == ("engine.rearm", alice_id, "alice")  # not the claimed name


def test_Access_live_stream_needs_a_login(served) -> None:
    client, _, auth, _ = served
    with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect("/api/live") as ws:
        ws.receive_text()
    assert exc.value.code == 1008
    with client.websocket_connect("/api/live", headers=auth) as ws:
        assert '"samples"' in ws.receive_text()


# -- the e-stop's body: a fixed list of sources in the schema, never a refusal (STOP-1, LOG-2) --------------


@pytest.fixture
def faked(tmp_path):
    """The clinical API and the engine routes on a stand-in engine that records every command."""
    from fake_engine import FakeEngine

    from backend.api import engine as engine_api
    from backend.api.clinical import create_clinical_app

    fake = FakeEngine()
    app = create_clinical_app(Settings(data_dir=tmp_path, station="st-1"), engine_factory=lambda: fake)
    app.include_router(engine_api.router)
    with TestClient(app) as client:
        alice_id, tok = _alice(client, app)
        yield client, app, fake, {"Authorization": f"Bearer {tok['access_token']}"}, alice_id


ESTOP_BODIES = [
    ({"json": {"source": "dashboard"}}, "dashboard", None),
    ({"json": {"source": "test", "extra": 1}}, "test", None),  # unknown fields are ignored, not refused
    ({}, "api", None),  # no body: the documented default
    ({"json": {}}, "api", None),
    ({"json": {"source": None}}, "api", None),
    ({"json": {"source": "keyboard"}}, "other", "keyboard"),
    ({"json": {"source": "nobody"}}, "other", "nobody"),
    ({"json": {"source": 12}}, "other", "12"),
    ({"json": {"source": ["viewer"]}}, "other", '["viewer"]'),
    ({"json": {"source": "x" * 500}}, "other", "x" * 31 + "…"),
    ({"json": {"source": "tab\there"}}, "other", "tab?here"),
    ({"json": [1, 2]}, "other", "<not a JSON object>"),
    ({"content": b"{not json", "headers": {"content-type": "application/json"}}, "other", "<not JSON>"),
    ({"content": b"dashboard", "headers": {"content-type": "text/plain"}}, "other", "<not JSON>"),
    ({"content": b"\xff\xfe", "headers": {"content-type": "application/json"}}, "other", "<not JSON>"),
    ({"content": b"[" * 5000}, "other", "<body over 1024 bytes>"),
    ({"json": {"source": "dashboard", "pad": "y" * 2000}}, "other", "<body over 1024 bytes>"),
]


@pytest.mark.parametrize(("kw", "source", "given"), ESTOP_BODIES)
def test_STOP_1_an_estop_is_never_refused_for_its_body_and_LOG_2_records_what_was_sent(
    faked, kw, source, given
) -> None:
    from backend.engine.commands import EStop

    client, app, fake, _, _ = faked
    r = client.post("/api/engine/estop", **kw)
    assert r.status_code == 202, r.text
    assert (r.json()["source"], r.json()["source_given"]) == (source, given)
    (cmd,) = fake.commands
    assert isinstance(cmd, EStop) and cmd.source == source
    detail = {"source": source, "authenticated": False} | ({"source_given": given} if given else {})
    assert _engine_audit(app) == [("engine.estop", None, detail)]


def test_STOP_1_a_bogus_estop_source_from_a_clinician_stops_and_is_audited_as_theirs(faked) -> None:
    client, app, fake, auth, alice_id = faked
    r = client.post("/api/engine/estop", json={"source": "panic-button"}, headers=auth)
    assert r.status_code == 202 and r.json()["source"] == "other"
    assert [type(c).__name__ for c in fake.commands] == ["EStop"]
    detail = {"source": "other", "source_given": "panic-button", "authenticated": True}
    assert _engine_audit(app) == [("engine.estop", alice_id, detail)]


def test_STOP_1_websocket_estop_takes_an_optional_source_never_refused_and_LOG_2_audits_it(faked) -> None:
    client, app, fake, auth, alice_id = faked
    with client.websocket_connect("/api/live", headers=auth) as ws:
        for msg in ({"type": "estop"}, {"type": "estop", "source": "viewer"}, {"type": "estop", "source": 7}):
            ws.send_text(json.dumps(msg))
            assert ws.receive_json()["samples"] == [{"command": "EStop"}]  # the server submitted it
        ws.send_text('{"type": "heartbeat"}')  # handled after the last e-stop's audit row was written
        assert ws.receive_json()["samples"] == [{"command": "Heartbeat"}]
    assert [getattr(c, "source", None) for c in fake.commands] == ["dashboard", "viewer", "other", None]
    via = {"via": "websocket", "authenticated": True}
    assert _engine_audit(app) == [
        ("engine.estop", alice_id, {"source": "dashboard", **via}),
        ("engine.estop", alice_id, {"source": "viewer", **via}),
        ("engine.estop", alice_id, {"source": "other", "source_given": "7", **via}),
    ]


def test_estop_sources_in_the_schema_are_the_engines() -> None:
    from backend.api.engine import ESTOP_SOURCE_NAMES
    from backend.engine.layout import ESTOP_SOURCES

    assert ESTOP_SOURCE_NAMES == ESTOP_SOURCES


@pytest.mark.parametrize(
    ("path", "body", "kind"),
    [("/api/engine/estop", {"source": "api"}, "EStop"), ("/api/engine/stop", {}, "Stop")],
)
def test_STOP_1_a_stop_is_queued_before_the_sender_is_looked_up(faked, monkeypatch, path, body, kind) -> None:
    """The sender's lookup can wait on the database (a login-cache miss); the stop must not wait with it."""
    client, app, fake, auth, alice_id = faked
    import backend.api.engine as engine_api

    seen: list[list[str]] = []
    real = engine_api.stop_sender

    async def sender_after_the_stop(request):  # noqa: ANN001, ANN202
        seen.append([type(c).__name__ for c in fake.commands])
        return await real(request)

    monkeypatch.setattr(engine_api, "stop_sender", sender_after_the_stop)
    r = client.post(path, json=body, headers=auth)
    assert r.status_code == 202, r.text
    assert seen == [[kind]]  # looked up once, with the stop already queued
