"""The patient's screen: link creation (who, which run), the token's reach (its run only, never a clinician
route), its expiry when the run ends (completed, stopped, e-stopped), the view's game (goal, stars,
accuracy), the live stream, and the pause request reaching the clinician."""

from __future__ import annotations

import logging
from typing import Any

import apikit  # noqa: E402
import pytest
from apikit import Api, new_scheduled
from fake_engine import FakeEngine
from sqlalchemy import select
from starlette.websockets import WebSocketDisconnect

from backend import logs
from backend.engine.commands import Command, Pause, Resume
from backend.engine.types import EngineSnapshot
from backend.patient_screen import FAIL_FREE, RepetitionTracker
from control_core.trajectories import Convex, Sequence
from sessions_db.models import AuditLog

api, clock, settings, fast_argon2 = apikit.FIXTURES
_, eapi = apikit.ENGINE_FIXTURES


class ScreenEngine(FakeEngine):
    """The stand-in engine with a last sample, a trip, and pause/resume that change its state."""

    def __init__(self) -> None:
        super().__init__()
        self.sample: dict[str, float] = {}
        self.trip: dict[str, Any] | None = None

    def snapshot(self) -> EngineSnapshot:
        snap = super().snapshot()
        return EngineSnapshot(**{**snap.__dict__, "last_sample": dict(self.sample), "trip": self.trip})

    def submit(self, command: Command) -> None:
        super().submit(command)
        if isinstance(command, Pause):
            self.state = "paused"
        elif isinstance(command, Resume):
            self.state = "running"


@pytest.fixture
def engine() -> ScreenEngine:
    return ScreenEngine()


def _flush(api: Api) -> None:
    assert api.app.state.clinical.writer.flush(10.0)


def _start(eapi: Api, user: str = "alice") -> tuple[dict[str, Any], int]:
    p, _, sid = new_scheduled(eapi, user=user)
    r = eapi.as_(user, "POST", "/api/runs", json={"scheduled_session_id": sid})
    assert r.status_code == 201, r.text
    return p, r.json()["id"]


def _link(eapi: Api, run_id: int, user: str = "alice") -> str:
    r = eapi.as_(user, "POST", f"/api/runs/{run_id}/patient-link")
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["expires"] == "when the session ends" and body["qr_svg_data_uri"].startswith(
        "data:image/svg+xml"
    )
    url = body["url"]
    assert "/patient#" in url
    return str(url.split("#", 1)[1])


def test_patient_link_needs_the_clinician_of_a_running_run(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    assert eapi.client.post(f"/api/runs/{run_id}/patient-link").status_code == 401
    r = eapi.as_("bob", "POST", f"/api/runs/{run_id}/patient-link")  # another clinician's patient
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert eapi.as_("bob", "GET", f"/api/runs/{run_id}/patient-link").status_code == 404
    assert eapi.as_("admin", "POST", f"/api/runs/{run_id}/patient-link").status_code == 201
    _link(eapi, run_id)
    engine.finish("completed")
    _flush(eapi)
    r = eapi.as_("alice", "POST", f"/api/runs/{run_id}/patient-link")
    assert r.status_code == 409 and "not running" in r.json()["detail"]
    with eapi.db.read_session() as s:
        actions = list(s.scalars(select(AuditLog.action).where(AuditLog.action == "run.patient_link")))
    assert actions == ["run.patient_link", "run.patient_link"]


def test_patient_link_is_refused_for_a_run_this_engine_does_not_run(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    engine.run_id = "demo-other"  # the engine runs something else (the stored run is still "running")
    r = eapi.as_("alice", "POST", f"/api/runs/{run_id}/patient-link")
    assert r.status_code == 409 and "engine" in r.json()["detail"]


def test_patient_token_is_no_login_and_is_refused_on_clinician_routes(
    eapi: Api, engine: ScreenEngine
) -> None:
    p, run_id = _start(eapi)
    token = _link(eapi, run_id)
    bearer = {"Authorization": f"Bearer {token}"}
    for method, url in (
        ("GET", f"/api/runs/{run_id}"),
        ("GET", f"/api/patients/{p['id']}"),
        ("GET", f"/api/runs/{run_id}/patient-link"),
        ("POST", f"/api/runs/{run_id}/patient-link"),
        ("POST", f"/api/runs/{run_id}/stop"),
    ):
        r = eapi.client.request(method, url, headers=bearer, json={} if method == "POST" else None)
        assert r.status_code == 401, (method, url, r.text)
    eapi.client.cookies.set("rehab_session", token)
    try:
        assert eapi.client.get(f"/api/runs/{run_id}").status_code == 401
    finally:
        eapi.client.cookies.clear()
    # and a clinician's login does not open the patient routes
    alice = eapi.h("alice")["Authorization"].removeprefix("Bearer ")
    r = eapi.client.get(f"/api/patient-view/{alice}")
    assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
    assert "not valid" in r.json()["detail"]


def test_patient_view_shows_target_angle_goal_stars_and_no_clinician_data(
    eapi: Api, engine: ScreenEngine
) -> None:
    p, run_id = _start(eapi)
    token = _link(eapi, run_id)
    engine.sample = {"theta_deg": 7.5, "theta_d_deg": 8.0}
    r = eapi.client.get(f"/api/patient-view/{token}")
    assert r.status_code == 200, r.text
    v = r.json()
    assert v["ended"] is False and v["state"] == "running"
    assert (v["angle_deg"], v["target_deg"]) == (7.5, 8.0)
    assert (v["range_min_deg"], v["range_max_deg"]) == (0.0, 40.0)
    assert v["first_name"] == "Ann" and "Example" not in r.text and p["code"] not in r.text
    assert v["blocks"] == 1 and v["repetitions_total"] == 1 and v["stars"] == 0
    assert not {"clinician", "created_by", "username", "display_name", "notes"} & set(v)


def test_link_works_only_for_its_run_and_expires_when_it_completes(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    token = _link(eapi, run_id)
    assert eapi.client.get(f"/api/patient-view/{token}").status_code == 200
    engine.play(2.0)
    engine.finish("completed")
    r = eapi.client.get(f"/api/patient-view/{token}")  # at once, before the outcome is stored
    assert r.status_code == 410 and r.json()["session"]["ended"] is True
    _flush(eapi)
    r = eapi.client.get(f"/api/patient-view/{token}")
    assert r.status_code == 410 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["session"] == {"ended": True, "how": "completed", "estop": False}
    assert "ended" in r.json()["detail"]
    assert eapi.client.post(f"/api/patient-view/{token}/pause-request").status_code == 410
    # the next run on the engine is not the link's: it stays expired
    p2 = apikit.new_patient(eapi, suffix="2")
    plan2 = apikit.new_plan(eapi, p2["id"])
    booking = {
        "patient_id": p2["id"],
        "plan_id": plan2["id"],
        "station": "st-1",
        "starts_at": "2026-03-02T09:30:00Z",
    }
    sid2 = eapi.as_("alice", "POST", "/api/schedule", json=booking).json()["id"]
    run2 = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid2}).json()["id"]
    assert eapi.client.get(f"/api/patient-view/{token}").status_code == 410
    token2 = _link(eapi, run2)
    assert eapi.client.get(f"/api/patient-view/{token2}").status_code == 200
    status = eapi.as_("alice", "GET", f"/api/runs/{run_id}/patient-link").json()
    assert status["exists"] is True and status["active"] is False


def test_link_expires_when_the_run_is_stopped(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    token = _link(eapi, run_id)
    assert eapi.as_("alice", "POST", f"/api/runs/{run_id}/stop", json={}).status_code == 202
    _flush(eapi)
    r = eapi.client.get(f"/api/patient-view/{token}")
    assert r.status_code == 410 and r.json()["session"]["how"] == "stopped"


def test_link_expires_on_an_estop_and_says_it_was_one(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    token = _link(eapi, run_id)
    engine.trip = {"cause": "estop", "safety_id": "STOP-1", "value": 1.0, "t_s": 1.0, "period": 1}
    engine.finish("stopped_by_safety")  # the fake engine latches: state fault, the run still its own
    r = eapi.client.get(f"/api/patient-view/{token}")
    assert r.status_code == 410 and r.json()["session"]["estop"] is True
    engine.trip = None  # re-armed: the trip is cleared, the stored record still says e-stop
    _flush(eapi)
    assert eapi.client.get(f"/api/patient-view/{token}").json()["session"] == {
        "ended": True,
        "how": "stopped_by_safety",
        "estop": True,
    }


def test_a_new_link_replaces_the_previous_one(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    first = _link(eapi, run_id)
    second = _link(eapi, run_id)
    r = eapi.client.get(f"/api/patient-view/{first}")
    assert r.status_code == 410 and r.json()["session"]["how"] == "replaced"
    assert eapi.client.get(f"/api/patient-view/{second}").status_code == 200


def test_pause_request_pauses_and_reaches_the_clinicians_view(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    token = _link(eapi, run_id)
    before = eapi.as_("alice", "GET", f"/api/runs/{run_id}/patient-link").json()
    assert before["active"] is True and before["pause_requests"]["count"] == 0
    r = eapi.client.post(f"/api/patient-view/{token}/pause-request")
    assert r.status_code == 202 and r.json() == {"accepted": True, "paused": True, "state": "paused"}
    assert isinstance(engine.commands[-1], Pause)
    seen = eapi.as_("alice", "GET", f"/api/runs/{run_id}/patient-link").json()["pause_requests"]
    assert seen["count"] == 1 and seen["pending"] is True and seen["last_at"].startswith("2026-03-02T08:00")
    assert eapi.client.get(f"/api/patient-view/{token}").json()["pause_requested"] is True
    # a second request while paused sends no second command
    n = len(engine.commands)
    assert eapi.client.post(f"/api/patient-view/{token}/pause-request").json()["paused"] is True
    assert len(engine.commands) == n
    # the clinician resumes: the request is answered
    engine.submit(Resume())  # as POST /api/engine/resume does
    assert (
        eapi.as_("alice", "GET", f"/api/runs/{run_id}/patient-link").json()["pause_requests"]["pending"]
        is False
    )
    with eapi.db.read_session() as s:
        rows = list(s.scalars(select(AuditLog).where(AuditLog.action == "run.patient_pause_request")))
    assert [(r.actor_id, r.entity_id, r.new["paused"]) for r in rows] == [
        (None, run_id, True),
        (None, run_id, True),
    ]


def test_pause_requests_are_rate_limited(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    token = _link(eapi, run_id)
    codes = [eapi.client.post(f"/api/patient-view/{token}/pause-request").status_code for _ in range(12)]
    assert codes[:10] == [202] * 10 and codes[10:] == [429, 429]


def test_bad_tokens_answer_401_and_an_address_sending_many_is_slowed(eapi: Api) -> None:
    for bad in ("x", "a" * 43, "a.b;c", "ä" * 40):
        r = eapi.client.get(f"/api/patient-view/{bad}")
        assert r.status_code == 401, bad
        assert r.json()["status"] == 401 and r.json()["title"] == "Unauthorized"
    for _ in range(FAIL_FREE - 4):
        assert eapi.client.get("/api/patient-view/" + "b" * 43).status_code == 401
    r = eapi.client.get("/api/patient-view/" + "c" * 43)
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1


def test_live_stream_sends_samples_and_the_view_then_ends_with_the_run(
    eapi: Api, engine: ScreenEngine
) -> None:
    _, run_id = _start(eapi)
    token = _link(eapi, run_id)
    rid = str(run_id)
    with eapi.client.websocket_connect(f"/api/patient-view/{token}/live") as ws:
        first = ws.receive_json()
        assert first["type"] == "view" and first["state"] == "running"
        for i in range(3):
            engine.live.publish(
                {
                    "run_id": rid,
                    "t_s": 1.0 + i,
                    "plan_t_s": 1.0 + i,
                    "theta_deg": 2.0 + i,
                    "theta_d_deg": 2.5 + i,
                    "state": "running",
                }
            )
        engine.live.publish(
            {"run_id": "other", "t_s": 9.0, "plan_t_s": 9.0, "theta_deg": 30.0, "theta_d_deg": 30.0}
        )
        samples: list[dict[str, Any]] = []
        for _ in range(10):
            msg = ws.receive_json()
            if msg["type"] == "samples":
                samples += msg["samples"]
            if len(samples) >= 3:
                break
        assert [s["theta_deg"] for s in samples] == [2.0, 3.0, 4.0]
        assert set(samples[0]) == {"t_s", "theta_deg", "theta_d_deg", "state"}
        engine.finish("completed")
        for _ in range(10):
            msg = ws.receive_json()
            if msg["type"] == "ended":
                break
        assert msg["type"] == "ended" and msg["estop"] is False
        with pytest.raises(WebSocketDisconnect) as gone:
            ws.receive_json()
        assert gone.value.code == 4410
    with (
        pytest.raises(WebSocketDisconnect) as refused,
        eapi.client.websocket_connect(f"/api/patient-view/{token}/live") as ws,
    ):
        ws.receive_json()
    assert refused.value.code == 4410


def test_tracker_counts_a_star_per_repetition_that_reaches_its_goal() -> None:
    # two repetitions of 0 -> 20 deg; the arm reaches 19.5 in the first and only 12 in the second
    seq = Sequence((Convex(low_deg=0.0, high_deg=20.0, period_s=10.0, repetitions=2),))
    tr = RepetitionTracker(seq)
    assert tr.repetitions_total == 2 and tr.summary()["goal_deg"] is None
    t = [i * 0.1 for i in range(200)]
    thd, _, _ = seq.evaluate(t)
    samples = []
    for ti, d in zip(t, thd, strict=True):
        th = d - 0.5 if ti < 10 else min(d, 12.0)
        samples.append({"t_s": ti, "plan_t_s": ti, "theta_d_deg": float(d), "theta_deg": float(th)})
    tr.feed(samples[:100])
    now = tr.summary()
    assert now["repetition"] == 1 and now["goal_deg"] == 20.0 and now["goal_reached"] and now["stars"] == 1
    tr.feed(samples)  # again and further: the samples already taken are not counted twice
    s = tr.summary()
    assert s["repetition"] == 2 and s["repetitions_done"] == 1 and s["stars"] == 1 and not s["goal_reached"]
    assert s["accuracy"] == pytest.approx(1 - 0.5 / 20.0, abs=0.01)
    assert s["accuracy_now"] < s["accuracy"]
    tr.feed([{"t_s": 30.0, "plan_t_s": -1.0, "theta_deg": 1.0, "theta_d_deg": 1.0}])  # the approach
    assert tr.summary()["repetitions_done"] == 1


def test_patient_link_language_is_checked_and_carried_in_the_url(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    r = eapi.as_("alice", "POST", f"/api/runs/{run_id}/patient-link", json={"lang": "fr"})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "lang"]
    r = eapi.as_("alice", "POST", f"/api/runs/{run_id}/patient-link", json={"lang": "de"})
    assert r.status_code == 201 and "/patient?lang=de#" in r.json()["url"]


def test_LOG_3_patient_token_is_taken_out_of_access_log_lines() -> None:
    record = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5", "GET", "/api/patient-view/SECRETtoken_abc-123/live?x=1", "1.1", 200),
        None,
    )
    assert logs.RedactTokens().filter(record)
    line = record.getMessage()
    assert "SECRETtoken" not in line and "/api/patient-view/<token>/live?x=1" in line
    assert logs.redact("/api/runs/3") == "/api/runs/3"
    handler = logs.configure("INFO")  # the server's one handler carries the filter
    try:
        assert any(isinstance(f, logs.RedactTokens) for f in handler.filters)
    finally:
        logs.reset()


def test_live_stream_checks_origin_and_token(eapi: Api, engine: ScreenEngine) -> None:
    _, run_id = _start(eapi)
    token = _link(eapi, run_id)
    evil = {"origin": "http://evil.example"}
    with (
        pytest.raises(WebSocketDisconnect) as refused,
        eapi.client.websocket_connect(f"/api/patient-view/{token}/live", headers=evil) as ws,
    ):
        ws.receive_json()
    assert refused.value.code == 1008
    with (
        pytest.raises(WebSocketDisconnect) as bad,
        eapi.client.websocket_connect("/api/patient-view/" + "z" * 43 + "/live") as ws,
    ):
        ws.receive_json()
    assert bad.value.code == 4401
