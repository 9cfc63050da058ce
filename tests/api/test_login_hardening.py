"""Log-in under abuse: hashing outside any database lock and bounded in concurrency, throttling that a
forwarded header cannot bypass and that cannot lock a clinician out, shared by the stations of a database."""

from __future__ import annotations

import sqlite3
import threading
import time
import warnings
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import apikit  # noqa: E402
import pytest
from apikit import PASSWORD, Api, FakeClock, make_api, new_patient
from sqlalchemy import select

import backend.api.login
from backend.settings import Settings
from sessions_db.models import LoginThrottle

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="Using `httpx` with")
    from fastapi.testclient import TestClient

api, clock, settings, fast_argon2 = apikit.FIXTURES
WRONG = {"username": "alice", "password": "not the password"}
RIGHT = {"username": "alice", "password": PASSWORD}


def _wait_for(cond: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)  # polling a condition a real thread sets, not a timing assumption


def _db_file(api: Api) -> str:
    return api.db.engine.url.database


def test_login_hash_runs_outside_any_database_write_lock(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[str] = []
    real = backend.api.login.verify_password

    def verify(password_hash: str | None, password: str) -> bool:
        conn = sqlite3.connect(_db_file(api), timeout=0, isolation_level=None)
        try:
            conn.execute("BEGIN IMMEDIATE")  # another writer, during the hash: must not find the lock taken
            conn.execute("ROLLBACK")
            seen.append("write ok")
        except sqlite3.OperationalError as exc:
            seen.append(str(exc))
        finally:
            conn.close()
        return real(password_hash, password)

    monkeypatch.setattr(backend.api.login, "verify_password", verify)
    assert api.client.post("/api/auth/token", json=WRONG).status_code == 401
    assert api.client.post("/api/auth/token", json=RIGHT).status_code == 200
    assert seen == ["write ok", "write ok"]


@pytest.fixture
def two_hashes(tmp_path: Any, clock: FakeClock) -> Iterator[Api]:
    yield from make_api(Settings(data_dir=tmp_path, station="st-1", login_hash_concurrency=2), clock)


def test_login_flood_hashes_two_at_a_time_and_writes_go_on(
    two_hashes: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    a = two_hashes
    h = a.h("alice")  # logged in before the flood
    release = threading.Event()
    lock = threading.Lock()
    state = {"now": 0, "max": 0}

    def verify(password_hash: str | None, password: str) -> bool:
        with lock:
            state["now"] += 1
            state["max"] = max(state["max"], state["now"])
        release.wait(10)
        with lock:
            state["now"] -= 1
        return False

    monkeypatch.setattr(backend.api.login, "verify_password", verify)
    gate = a.app.state.clinical.hash_gate
    with ThreadPoolExecutor(6) as pool:
        futures = [
            pool.submit(a.client.post, "/api/auth/token", json={"username": f"u{i}", "password": "x"})
            for i in range(6)
        ]
        _wait_for(lambda: state["now"] == 2 and gate.limiter.statistics().tasks_waiting == 4)
        # while six log-ins hash or wait, a clinician's write goes through at once
        p = a.client.post("/api/patients", headers=h, json={**apikit.PATIENT, "code": "P-flood"})
        assert p.status_code == 201, p.text
        release.set()
        assert [f.result().status_code for f in futures] == [401] * 6
    assert state["max"] == 2


def test_too_many_queued_logins_answer_429_without_hashing(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    gate = api.app.state.clinical.hash_gate
    monkeypatch.setattr(gate, "full", lambda: True)
    called: list[int] = []
    monkeypatch.setattr(backend.api.login, "verify_password", lambda *a: called.append(1) or False)
    r = api.client.post("/api/auth/token", json=RIGHT)
    assert r.status_code == 429 and r.headers["retry-after"] == "1" and called == []


def _client(api: Api, host: str) -> Iterator[TestClient]:
    """Another client of the same (running) app, from ``host``."""
    with TestClient(api.app, client=(host, 40000)) as c:
        yield c


def test_forwarded_for_is_ignored_from_a_client_that_is_not_a_configured_proxy(api: Api) -> None:
    # five failures, each "forwarded for" another address: all count against the real peer
    for i in range(5):
        r = api.client.post("/api/auth/token", json=WRONG, headers={"X-Forwarded-For": f"203.0.113.{i}"})
        assert r.status_code == 401
    r = api.client.post("/api/auth/token", json=RIGHT, headers={"X-Forwarded-For": "198.51.100.7"})
    assert r.status_code == 429
    with api.db.read_session() as s:
        keys = set(s.scalars(select(LoginThrottle.key)))
    assert keys == {"u:alice|a:testclient", "a:testclient"}


@pytest.fixture
def proxied(tmp_path: Any, clock: FakeClock) -> Iterator[Api]:
    yield from make_api(Settings(data_dir=tmp_path, station="st-1", trusted_proxies=("10.0.0.1",)), clock)


def test_forwarded_for_from_a_configured_proxy_names_the_client(proxied: Api) -> None:
    for c in _client(proxied, "10.0.0.1"):
        for _ in range(5):
            r = c.post("/api/auth/token", json=WRONG, headers={"X-Forwarded-For": "203.0.113.9"})
            assert r.status_code == 401
        assert (
            c.post("/api/auth/token", json=RIGHT, headers={"X-Forwarded-For": "203.0.113.9"}).status_code
            == 429
        )
        # the clinician at another workstation behind the same proxy logs in
        assert (
            c.post("/api/auth/token", json=RIGHT, headers={"X-Forwarded-For": "203.0.113.10"}).status_code
            == 200
        )
    with proxied.db.read_session() as s:
        assert "u:alice|a:203.0.113.9" in set(s.scalars(select(LoginThrottle.key)))


def test_failed_logins_delay_growingly_and_never_lock_out_another_address(api: Api) -> None:
    for c in _client(api, "192.0.2.66"):  # the attacker
        waits = []
        for _ in range(4):
            assert c.post("/api/auth/token", json=WRONG).status_code == 401
        for _ in range(4):
            assert c.post("/api/auth/token", json=WRONG).status_code == 401
            r = c.post("/api/auth/token", json=WRONG)
            assert r.status_code == 429
            waits.append(int(r.headers["retry-after"]))
            api.clock.advance(seconds=waits[-1])
        assert waits == [1, 2, 4, 8]
        assert c.post("/api/auth/token", json=WRONG).status_code == 401
        r = c.post("/api/auth/token", json=RIGHT)  # from this address, even the right one waits its turn
        assert r.status_code == 429 and r.headers["retry-after"] == "16"
    for c in _client(api, "192.0.2.10"):  # the clinician, at her workstation
        assert c.post("/api/auth/token", json=RIGHT).status_code == 200


def test_throttle_is_shared_by_the_stations_of_one_database(api: Api, settings: Settings) -> None:
    for _ in range(5):
        assert api.client.post("/api/auth/token", json=WRONG).status_code == 401
    other = Settings(data_dir=settings.data_dir, station="st-2")
    for b in make_api(other, api.clock, seed_users=False):
        r = b.client.post("/api/auth/token", json=RIGHT)
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1


def test_success_clears_the_account_failures_from_that_address(api: Api) -> None:
    for _ in range(4):
        assert api.client.post("/api/auth/token", json=WRONG).status_code == 401
    assert api.client.post("/api/auth/token", json=RIGHT).status_code == 200
    for _ in range(4):
        assert api.client.post("/api/auth/token", json=WRONG).status_code == 401
    assert api.client.post("/api/auth/token", json=RIGHT).status_code == 200
    new_patient(api)  # the login works


def test_served_app_leaves_forwarded_headers_to_the_app(monkeypatch: pytest.MonkeyPatch) -> None:
    import uvicorn

    from backend.app import run_server

    seen: dict[str, Any] = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(kw))
    run_server(object(), "127.0.0.1", 8000)  # type: ignore[arg-type]
    assert seen["proxy_headers"] is False


def test_trusted_proxies_setting_names_a_bad_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    from backend.settings import load_settings

    monkeypatch.setenv("REHAB_TRUSTED_PROXIES", '["10.0.0.1", "192.168.0.0/16"]')
    assert load_settings().trusted_proxies == ("10.0.0.1", "192.168.0.0/16")
    with pytest.raises(ValueError, match="trusted_proxies.*'proxy.local' is not an IP address"):
        load_settings(trusted_proxies=["proxy.local"])
    with pytest.raises(ValueError, match="early_start_min"):
        load_settings(early_start_min=-1)
