"""Fixtures for the clinical API: an app on a temp SQLite database, an injected clock, fast Argon2id."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from apikit import Api, FakeClock, make_api
from argon2 import PasswordHasher

import backend.auth
from backend.settings import Settings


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
    return Settings(data_dir=tmp_path, station="st-1")


@pytest.fixture
def api(settings: Settings, clock: FakeClock) -> Iterator[Api]:
    yield from make_api(settings, clock)
