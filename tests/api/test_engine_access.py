"""Who may command the engine when the clinical layer runs (Access, STOP-1, STOP-3, LOG-2)."""

from __future__ import annotations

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


@pytest.fixture
def served(tmp_path):
    from backend.app import create_app

    app = create_app(Settings(data_dir=tmp_path, viser_port=0, missed_deadline_limit=20), viewer=False)
    with TestClient(app) as client:
        with app.state.clinical.db.transaction() as s:
            alice = create_clinician(
                s,
                username="alice",
                display_name="A",
                password_hash=backend.auth.hash_password(apikit.PASSWORD),
            )
            s.flush()
            alice_id = alice.id
        tok = client.post("/api/auth/token", json={"username": "alice", "password": apikit.PASSWORD}).json()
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
        if client.get("/api/engine").json()["state"] == "fault":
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
