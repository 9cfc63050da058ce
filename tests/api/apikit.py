"""Fixtures and helpers of the API tests (imported as ``apikit``: the test directories are not packages).

The fixtures live here, not in a conftest.py: with ``--doctest-modules`` every bare conftest.py is imported
as the module ``conftest`` and two of them (tests/web has one) clash. Test modules bind them with
``FIXTURES``-style assignments (``api, clock, settings, fast_argon2 = apikit.FIXTURES``).
"""

from __future__ import annotations

import datetime as dt
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from argon2 import PasswordHasher

with warnings.catch_warnings():  # starlette 1.x deprecates its httpx-based TestClient at import
    warnings.filterwarnings("ignore", message="Using `httpx` with")
    from fastapi.testclient import TestClient

from fake_engine import FakeEngine

import backend.auth
from backend.api.clinical import create_clinical_app
from backend.settings import Settings
from sessions_db.clinicians import create_clinician

PASSWORD = "correct horse battery"
T0 = dt.datetime(2026, 3, 2, 8, 0, tzinfo=dt.UTC)


@dataclass
class FakeClock:
    now: dt.datetime = T0

    def __call__(self) -> dt.datetime:
        return self.now

    def advance(self, **kw: float) -> None:
        self.now += dt.timedelta(**kw)


@dataclass
class Api:
    client: TestClient
    app: Any
    clock: FakeClock
    ids: dict[str, int] = field(default_factory=dict)
    tokens: dict[str, str] = field(default_factory=dict)

    @property
    def db(self) -> Any:
        return self.app.state.clinical.db

    def h(self, user: str) -> dict[str, str]:
        if user not in self.tokens:
            r = self.client.post("/api/auth/token", json={"username": user, "password": PASSWORD})
            assert r.status_code == 200, r.text
            self.tokens[user] = r.json()["access_token"]
        return {"Authorization": f"Bearer {self.tokens[user]}"}

    def as_(self, user: str, method: str, url: str, **kw: Any) -> Any:
        return self.client.request(method, url, headers=self.h(user), **kw)


def make_api(
    settings: Settings, clock: FakeClock, engine_factory: Any = None, seed_users: bool = True
) -> Iterator[Api]:
    app = create_clinical_app(settings, clock=clock, engine_factory=engine_factory)
    with TestClient(app) as client:
        api = Api(client, app, clock)
        if not seed_users:
            yield api
            return
        with api.db.transaction() as s:
            for name, role in (("admin", "admin"), ("alice", "clinician"), ("bob", "clinician")):
                c = create_clinician(
                    s,
                    username=name,
                    display_name=name.title(),
                    password_hash=backend.auth.hash_password(PASSWORD),
                    role=role,
                )
                s.flush()
                api.ids[name] = c.id
        yield api


PATIENT = {
    "code": "P-001",
    "display_name": "Ann Example",
    "affected_side": "left",
    "notes": "",
    "theta_min_deg": 0.0,
    "theta_max_deg": 40.0,
    "speed_limit_deg_s": 60.0,
    "p_max_bar": 4.0,
}
CONVEX = {
    "kind": "convex",
    "low_deg": 0.2,
    "high_deg": 16.0,
    "period_s": 9.0,
    "cycles": 2,
    "hold_fraction": 0.25,
}
RULE = {
    "after_sessions": 2,
    "max_steady_state_error_deg": 2.0,
    "max_assistance_share": 0.8,
    "extend_deg": 3.0,
}


def new_patient(api: Api, user: str = "alice", **kw: Any) -> dict[str, Any]:
    body = {**PATIENT, "code": f"P-{len(api.ids)}-{user}-{kw.pop('suffix', '')}", **kw}
    r = api.as_(user, "POST", "/api/patients", json=body)
    assert r.status_code == 201, r.text
    api.ids[f"n{len(api.ids)}"] = r.json()["id"]
    return r.json()


def new_plan(
    api: Api, patient_id: int, user: str = "alice", blocks: list[Any] | None = None
) -> dict[str, Any]:
    r = api.as_(
        user,
        "POST",
        "/api/plans",
        json={
            "patient_id": patient_id,
            "name": "convex low",
            "blocks": blocks or [CONVEX],
            "progression": RULE,
        },
    )
    assert r.status_code == 201, r.text
    return r.json()


def new_scheduled(
    api: Api, station: str = "st-1", user: str = "alice", **pkw: Any
) -> tuple[dict[str, Any], dict[str, Any], int]:
    """A patient of ``user``, a plan for them, and that plan booked on ``station``: (patient, plan, booking id)."""
    p = new_patient(api, user, **pkw)
    plan = new_plan(api, p["id"], user)
    r = api.as_(
        user,
        "POST",
        "/api/schedule",
        json={
            "patient_id": p["id"],
            "plan_id": plan["id"],
            "station": station,
            "starts_at": "2026-03-02T09:00:00Z",
        },
    )
    assert r.status_code == 201, r.text
    return p, plan, r.json()["id"]


@pytest.fixture(autouse=True)
def fast_argon2(monkeypatch: pytest.MonkeyPatch) -> None:
    # Still Argon2id; cheap parameters keep the suite fast (production uses the RFC 9106 defaults).
    monkeypatch.setattr(backend.auth, "HASHER", PasswordHasher(time_cost=1, memory_cost=1024, parallelism=1))
    monkeypatch.setattr(backend.auth, "_DUMMY_HASH", None)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def settings(tmp_path) -> Settings:
    # new_scheduled books 09:00 and the clock reads 08:00: sessions here may start up to 90 min early
    # (the booking policy itself is tested with its default, test_api_hardening.py)
    return Settings(data_dir=tmp_path, station="st-1", early_start_min=90.0)


@pytest.fixture
def api(settings: Settings, clock: FakeClock) -> Iterator[Api]:
    yield from make_api(settings, clock)


@pytest.fixture
def engine() -> FakeEngine:
    return FakeEngine()


@pytest.fixture
def eapi(settings: Settings, clock: FakeClock, engine: FakeEngine) -> Iterator[Api]:
    """The API with the stand-in engine (fake_engine.FakeEngine) as this station's engine."""
    yield from make_api(settings, clock, engine_factory=lambda: engine)


FIXTURES = (api, clock, settings, fast_argon2)
ENGINE_FIXTURES = (engine, eapi)


def log_in_client(client: TestClient, app: Any, username: str = "alice") -> int:
    """Create clinician ``username`` in ``app``'s database and log ``client`` in as them (a bearer token on
    every later request): their id."""
    with app.state.clinical.db.transaction() as s:
        c = create_clinician(
            s,
            username=username,
            display_name=username.title(),
            password_hash=backend.auth.hash_password(PASSWORD),
        )
        s.flush()
        cid = c.id
    r = client.post("/api/auth/token", json={"username": username, "password": PASSWORD})
    assert r.status_code == 200, r.text
    client.headers["Authorization"] = f"Bearer {r.json()['access_token']}"
    return cid
