"""backend.auth and /api/auth: Argon2id, cookie sessions with CSRF, bearer tokens, inactivity, rate limit."""

from __future__ import annotations

import logging

import apikit  # noqa: E402
from apikit import PASSWORD, Api, new_patient
from sqlalchemy import select

from sessions_db.models import AuditLog, AuthSession, Clinician

# pytest fixtures (see apikit for why they are not in a conftest.py)
api, clock, settings, fast_argon2 = apikit.FIXTURES


def _cookie_login(api: Api, user: str = "alice") -> str:
    r = api.client.post("/api/auth/login", json={"username": user, "password": PASSWORD})
    assert r.status_code == 200, r.text
    return r.json()["csrf_token"]


def test_Access_passwords_hashed_with_argon2id(api: Api) -> None:
    with api.db.read_session() as s:
        hashes = list(s.scalars(select(Clinician.password_hash)))
    assert hashes and all(h.startswith("$argon2id$") for h in hashes)
    assert all(PASSWORD not in h for h in hashes)


def test_Access_cookie_is_httponly_samesite_and_token_stored_hashed(api: Api) -> None:
    r = api.client.post("/api/auth/login", json={"username": "alice", "password": PASSWORD})
    cookies = r.headers.get_list("set-cookie")
    session_cookie = next(c for c in cookies if c.startswith("rehab_session="))
    assert "HttpOnly" in session_cookie and "SameSite=strict" in session_cookie
    assert "Secure" not in session_cookie  # plain http here; Secure is set when served over TLS
    token = session_cookie.split(";")[0].split("=", 1)[1]
    with api.db.read_session() as s:
        stored = list(s.scalars(select(AuthSession.token_sha256)))
    assert token not in stored and len(stored[0]) == 64
    assert api.client.get("/api/auth/me").json()["username"] == "alice"


def test_Access_csrf_token_required_on_state_changing_cookie_requests(api: Api) -> None:
    csrf = _cookie_login(api)
    body = {
        "code": "C1",
        "display_name": "x",
        "affected_side": "left",
        "theta_min_deg": 0,
        "theta_max_deg": 30,
        "speed_limit_deg_s": 30,
        "p_max_bar": 3,
    }
    assert api.client.post("/api/patients", json=body).status_code == 403
    assert api.client.post("/api/patients", json=body, headers={"X-CSRF-Token": "wrong"}).status_code == 403
    assert api.client.post("/api/patients", json=body, headers={"X-CSRF-Token": csrf}).status_code == 201
    assert api.client.get("/api/patients").status_code == 200  # reads need no CSRF token


def test_bearer_tokens_need_no_csrf(api: Api) -> None:
    new_patient(api)  # POST with a bearer token and no CSRF header
    api.client.cookies.clear()
    assert api.client.get("/api/patients").status_code == 401


def test_LOG_2_login_logout_and_failures_audited(api: Api) -> None:
    csrf = _cookie_login(api)
    assert api.client.post("/api/auth/logout", headers={"X-CSRF-Token": csrf}).status_code == 204
    assert api.client.get("/api/auth/me").status_code == 401  # revoked server-side
    r = api.client.post("/api/auth/login", json={"username": "alice", "password": "wrong password"})
    assert r.status_code == 401
    with api.db.read_session() as s:
        actions = [a for a in s.scalars(select(AuditLog.action).where(AuditLog.action.like("auth.%")))]
    assert actions == ["auth.login", "auth.logout", "auth.login_failed"]


def test_Access_sessions_revocable_by_deactivation(api: Api) -> None:
    h = api.h("alice")
    assert (
        api.as_("admin", "PATCH", f"/api/clinicians/{api.ids['alice']}", json={"active": False}).status_code
        == 200
    )
    assert api.client.get("/api/auth/me", headers=h).status_code == 401
    assert (
        api.client.post("/api/auth/token", json={"username": "alice", "password": PASSWORD}).status_code
        == 401
    )


def test_Access_automatic_logoff_after_inactivity(api: Api) -> None:
    h = api.h("alice")
    api.clock.advance(minutes=14)
    assert api.client.get("/api/auth/me", headers=h).status_code == 200  # activity resets the timer
    api.clock.advance(minutes=14)
    assert api.client.get("/api/auth/me", headers=h).status_code == 200
    api.clock.advance(minutes=15, seconds=31)
    r = api.client.get("/api/auth/me", headers=h)
    assert r.status_code == 401 and "inactivity" in r.json()["detail"]
    api.clock.advance(seconds=1)
    assert api.client.get("/api/auth/me", headers=h).status_code == 401  # stays revoked
    with api.db.read_session() as s:
        assert s.scalar(select(AuditLog).where(AuditLog.action == "auth.logout_inactivity")) is not None


def test_login_rate_limited_per_user(api: Api) -> None:
    for _ in range(5):
        assert (
            api.client.post("/api/auth/token", json={"username": "bob", "password": "nope"}).status_code
            == 401
        )
    r = api.client.post("/api/auth/token", json={"username": "bob", "password": PASSWORD})
    assert r.status_code == 429 and int(r.headers["retry-after"]) > 0
    api.clock.advance(minutes=16)
    assert (
        api.client.post("/api/auth/token", json={"username": "bob", "password": PASSWORD}).status_code == 200
    )


def test_unknown_user_and_wrong_password_answer_alike(api: Api) -> None:
    a = api.client.post("/api/auth/token", json={"username": "nobody", "password": "x"})
    b = api.client.post("/api/auth/token", json={"username": "alice", "password": "x"})
    assert a.status_code == b.status_code == 401 and a.json() == b.json()


def test_LOG_3_no_passwords_tokens_or_patient_identifiers_in_logs(api: Api, caplog) -> None:
    caplog.set_level(logging.DEBUG)
    token = api.h("alice")["Authorization"].split()[1]
    p = new_patient(api, display_name="Zebulon Quartermaine", notes="phone 555-0199")
    api.as_("alice", "PATCH", f"/api/patients/{p['id']}", json={"display_name": "Zebulon Q."})
    api.client.post("/api/auth/token", json={"username": "alice", "password": "hunter2-typo"})
    r = api.client.post("/api/auth/token", json={"username": "alice", "password": "x" * 300})
    assert r.status_code == 422 and "x" * 300 not in r.text  # the submitted value is not echoed back
    with api.db.read_session() as s:
        audit_text = " ".join(repr((a.action, a.old, a.new)) for a in s.scalars(select(AuditLog)))
    logs = caplog.text
    for secret in (PASSWORD, "hunter2-typo", token, "Zebulon", "555-0199"):
        assert secret not in audit_text
        assert secret not in logs


def test_admin_only_routes_forbid_clinicians(api: Api) -> None:
    assert api.as_("alice", "GET", "/api/clinicians").status_code == 403
    assert api.as_("alice", "GET", "/api/audit").status_code == 403
    assert api.as_("admin", "GET", "/api/clinicians").status_code == 200
    r = api.as_(
        "admin",
        "POST",
        "/api/clinicians",
        json={"username": "carol", "display_name": "Carol", "password": "long enough pw"},
    )
    assert r.status_code == 201 and r.json()["role"] == "clinician"
    r = api.as_(
        "admin",
        "POST",
        "/api/clinicians",
        json={"username": "carol", "display_name": "C", "password": "long enough pw"},
    )
    assert r.status_code == 409 and r.json()["errors"][0]["loc"][-1] == "username"


def test_LOG_2_engine_commands_can_be_audited(api: Api) -> None:
    from backend.api.clinical import audit_engine_command

    audit_engine_command(api.app, "rearm", actor_id=api.ids["alice"], detail={"source": "dashboard"})
    with api.db.read_session() as s:
        row = s.scalar(select(AuditLog).where(AuditLog.action == "engine.rearm"))
    assert row is not None and row.actor_id == api.ids["alice"] and row.new == {"source": "dashboard"}
