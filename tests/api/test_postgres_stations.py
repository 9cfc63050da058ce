"""Two stations (two servers) sharing one PostgreSQL database (skipped, with the reason, without one)."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import apikit  # noqa: E402
import pytest
from apikit import PATIENT, FakeClock, make_api
from sqlalchemy import create_engine, text

from backend.settings import Settings
from sessions_db.db import normalise_url

# pytest fixtures (see apikit for why they are not in a conftest.py)
api, clock, settings, fast_argon2 = apikit.FIXTURES


PG_URL = os.environ.get("REHAB_TEST_POSTGRES_URL")
pytestmark = [
    pytest.mark.postgres,
    pytest.mark.skipif(
        not PG_URL, reason="REHAB_TEST_POSTGRES_URL is not set (no PostgreSQL server; .ci/run provides one)"
    ),
]


@pytest.fixture
def pg_schema_url() -> Iterator[str]:
    assert PG_URL
    schema = f"t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(normalise_url(PG_URL))
    with admin.begin() as conn:
        conn.execute(text(f"CREATE SCHEMA {schema}"))
    sep = "&" if "?" in PG_URL else "?"
    yield f"{PG_URL}{sep}options=-csearch_path%3D{schema}"
    with admin.begin() as conn:
        conn.execute(text(f"DROP SCHEMA {schema} CASCADE"))
    admin.dispose()


def test_two_stations_share_patients_and_refuse_each_others_overlaps(pg_schema_url: str, tmp_path) -> None:
    clock = FakeClock()
    gen_a = make_api(Settings(data_dir=tmp_path / "a", database_url=pg_schema_url, station="st-a"), clock)
    api_a = next(gen_a)
    gen_b = make_api(
        Settings(data_dir=tmp_path / "b", database_url=pg_schema_url, station="st-b"), clock, seed_users=False
    )
    api_b = next(gen_b)
    api_b.ids.update(api_a.ids)
    try:
        assert api_a.db.dialect == "postgresql"
        p = api_a.as_("alice", "POST", "/api/patients", json={**PATIENT, "code": "PG1"}).json()
        assert api_b.as_("alice", "GET", f"/api/patients/{p['id']}").json()["code"] == "PG1"
        plan = api_b.as_(
            "alice",
            "POST",
            "/api/plans",
            json={
                "patient_id": p["id"],
                "name": "x",
                "blocks": [{"kind": "hold", "angle_deg": 5.0, "duration_s": 10.0}],
            },
        ).json()
        book = {
            "patient_id": p["id"],
            "plan_id": plan["id"],
            "starts_at": "2026-03-02T10:00:00Z",
            "duration_s": 600,
        }
        assert (
            api_a.as_("alice", "POST", "/api/schedule", json={**book, "station": "st-a"}).status_code == 201
        )
        r = api_b.as_("alice", "POST", "/api/schedule", json={**book, "station": "st-b"})
        assert r.status_code == 409 and r.json()["errors"][0]["loc"][-1] == "patient_id"
        assert api_b.as_("bob", "GET", f"/api/patients/{p['id']}").status_code == 404
        assert (
            api_b.as_("alice", "PATCH", f"/api/patients/{p['id']}", json={"p_max_bar": 6.5}).status_code
            == 422
        )
    finally:
        for gen in (gen_b, gen_a):
            with pytest.raises(StopIteration):
                next(gen)
