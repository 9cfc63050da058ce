"""The hot-read cache (backend/api/read_cache.py): a cached read answers what the database holds now, to the
user it was built for only (Access), and nothing is cached without a data version."""

from __future__ import annotations

import sqlite3

import apikit  # noqa: E402
import numpy as np
from apikit import Api, new_patient, new_scheduled
from fake_engine import FakeEngine
from sqlalchemy.orm import Session

from backend.api.read_cache import Entry, ReadCache
from sessions_db import runs
from sessions_db.db import Database, DataVersion

api, clock, settings, fast_argon2 = apikit.FIXTURES
engine, eapi = apikit.ENGINE_FIXTURES


def _cache(api: Api) -> ReadCache:
    return api.app.state.clinical.read_cache


def test_a_repeated_read_is_a_hit_with_the_same_answer(api: Api) -> None:
    p, plan, _ = new_scheduled(api)
    urls = (f"/api/patients/{p['id']}", f"/api/plans/{plan['id']}", "/api/schedule?day=2026-03-02")
    first = [api.as_("alice", "GET", u) for u in urls]
    hits = _cache(api).hits
    again = [api.as_("alice", "GET", u) for u in urls]
    assert _cache(api).hits == hits + len(urls)
    for u, a, b in zip(urls, first, again, strict=True):
        assert a.status_code == b.status_code == 200, u
        assert a.headers["content-type"] == "application/json", u
        assert a.json() == b.json(), u
    assert first[0].json()["id"] == p["id"] and first[1].json()["versions"][0]["version"] == 1
    assert [s["plan_id"] for s in first[2].json()] == [plan["id"]]


def test_a_change_through_the_api_is_read_at_once(api: Api) -> None:
    p = new_patient(api, "alice")
    url = f"/api/patients/{p['id']}"
    assert api.as_("alice", "GET", url).json()["notes"] == ""
    assert api.as_("alice", "GET", url).json()["notes"] == ""  # cached now
    assert api.as_("alice", "PATCH", url, json={"notes": "tires after 10 min"}).status_code == 200
    assert api.as_("alice", "GET", url).json()["notes"] == "tires after 10 min"


def test_a_change_by_another_process_is_read_at_once(api: Api, settings) -> None:
    """Another connection (another process: an admin tool, a restore) commits: the version moves."""
    p = new_patient(api, "alice")
    url = f"/api/patients/{p['id']}"
    api.as_("alice", "GET", url)
    assert api.as_("alice", "GET", url).json()["display_name"] == "Ann Example"
    other = sqlite3.connect(api.db.engine.url.database)
    with other:
        other.execute("UPDATE patients SET display_name = 'Ann Changed' WHERE id = ?", (p["id"],))
    other.close()
    assert api.as_("alice", "GET", url).json()["display_name"] == "Ann Changed"


def test_Access_a_cached_read_is_not_served_to_another_clinician(api: Api) -> None:
    p, plan, _ = new_scheduled(api, user="alice")
    for user in ("bob", "admin"):  # logged in first, so that the reads below are alice's entries
        api.h(user)
    for url in (f"/api/patients/{p['id']}", f"/api/plans/{plan['id']}"):
        assert api.as_("alice", "GET", url).status_code == 200
        assert api.as_("alice", "GET", url).status_code == 200  # the entry exists
        assert api.as_("bob", "GET", url).status_code == 404, url
        assert api.as_("admin", "GET", url).status_code == 200, url
    for _ in range(2):
        assert len(api.as_("alice", "GET", "/api/schedule?day=2026-03-02").json()) == 1
    assert api.as_("bob", "GET", "/api/schedule?day=2026-03-02").json() == []
    # reassigned to bob by an admin: alice's cached read is gone with the version
    assert (
        api.as_(
            "admin", "PATCH", f"/api/patients/{p['id']}", json={"clinician_id": api.ids["bob"]}
        ).status_code
        == 200
    )
    assert api.as_("alice", "GET", f"/api/patients/{p['id']}").status_code == 404
    assert api.as_("bob", "GET", f"/api/patients/{p['id']}").status_code == 200


def test_a_running_runs_live_state_is_the_engines_now_not_the_cached_one(
    eapi: Api, engine: FakeEngine
) -> None:
    _, _, sid = new_scheduled(eapi)
    run = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()
    eapi.h("bob")
    url = f"/api/runs/{run['id']}"
    engine.t = 1.5
    a = eapi.as_("alice", "GET", url).json()
    hits = _cache(eapi).hits
    engine.t = 2.5
    b = eapi.as_("alice", "GET", url).json()
    assert _cache(eapi).hits == hits + 1
    assert (a["status"], a["live"]["t_s"], b["live"]["t_s"]) == ("running", 1.5, 2.5)
    assert eapi.as_("bob", "GET", url).status_code == 404
    assert _cache(eapi).hits == hits + 1  # bob's read was built under bob's filter, not alice's entry


def test_without_a_data_version_nothing_is_kept(tmp_path) -> None:
    """PostgreSQL (other stations commit without telling this one) has no data version: every read builds."""
    pg = Database("postgresql://u:p@127.0.0.1:1/x")  # never connects
    assert pg.data_version() is None
    builds: list[int] = []

    def build(_: Session) -> Entry:
        builds.append(1)
        return Entry(b"[]")

    cache = ReadCache(pg.data_version, Database(f"sqlite:///{tmp_path / 'n.db'}").read_session)
    cache.read("k", build)
    cache.read("k", build)
    assert len(builds) == 2 and cache.hits == 0


def _migrated(path) -> Database:
    db = Database(f"sqlite:///{path}")
    db.upgrade()
    with db.engine.begin() as c:
        c.exec_driver_sql(
            "INSERT INTO clinicians (username, display_name, password_hash, role, active, created_at) "
            "VALUES ('ann', 'Ann', 'x', 'clinician', 1, '2026-12-16 00:00:00')"
        )
    return db


def _name(s: Session) -> Entry:
    return Entry(s.connection().exec_driver_sql("SELECT display_name FROM clinicians").scalar().encode())


def test_a_commit_while_an_entry_is_built_leaves_it_stale_not_served(tmp_path) -> None:
    """The version is read before the data: an entry built across a commit is tagged with the older version."""
    db = _migrated(tmp_path / "c.db")
    cache = ReadCache(db.data_version, db.read_session)

    def build_with_commit(s: Session) -> Entry:
        with db.engine.begin() as c:  # another writer commits after the version was read
            c.exec_driver_sql("UPDATE clinicians SET display_name = 'Ann B'")
        return _name(s)

    assert cache.read("x", build_with_commit).body == b"Ann B"
    assert cache.read("x", _name).body == b"Ann B" and cache.hits == 0  # rebuilt, not served from the tag
    assert cache.read("x", _name).body == b"Ann B" and cache.hits == 1
    db.dispose()


def test_telemetry_and_logins_leave_record_reads_cached_and_rebuild_the_run_read(eapi: Api) -> None:
    """The telemetry writer commits every second and a login moves ``last_seen_at``: neither changes a
    patient, plan or schedule, so those entries stay; a run's read shows its sample count, so it is rebuilt."""
    p, plan, sid = new_scheduled(eapi)
    run = eapi.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid}).json()
    records = (f"/api/patients/{p['id']}", f"/api/plans/{plan['id']}", "/api/schedule?day=2026-03-02")
    run_url = f"/api/runs/{run['id']}"
    for url in (*records, run_url):
        eapi.as_("alice", "GET", url)
    assert eapi.as_("alice", "GET", run_url).json()["samples"] == 0
    with eapi.db.transaction() as s:  # what TelemetryWriter._write commits for one chunk
        runs.add_telemetry(s, run["id"], 0, 0.0, {"t": np.arange(250) * 1e-3, "theta": np.zeros(250)})
    eapi.h("bob")  # a login: an auth_sessions row
    hits, misses = _cache(eapi).hits, _cache(eapi).misses
    for url in records:
        assert eapi.as_("alice", "GET", url).status_code == 200
    assert (_cache(eapi).hits, _cache(eapi).misses) == (hits + 3, misses)
    assert eapi.as_("alice", "GET", run_url).json()["samples"] == 250
    assert _cache(eapi).misses == misses + 1


def test_a_data_version_that_cannot_be_read_means_no_cache_not_an_error(tmp_path) -> None:
    db = _migrated(tmp_path / "c.db")
    assert isinstance(db.data_version(), DataVersion)
    db._version_conn.close()  # type: ignore[union-attr]  # the connection broke under the cache
    assert db.data_version() is None  # this read goes to the database itself
    assert isinstance(db.data_version(), DataVersion)  # and the next one reconnects
    db.ping()
    db.dispose()


def test_reading_the_data_version_holds_no_snapshot(tmp_path) -> None:
    """A read snapshot held for the server's life would stop every WAL checkpoint from finishing."""
    db = _migrated(tmp_path / "c.db")
    db.data_version()
    with db.engine.begin() as c:  # a change after the version's read: a held snapshot would pin the WAL
        c.exec_driver_sql("UPDATE clinicians SET display_name = 'Ann B'")
    db.data_version()  # the generation is read again (the commit count moved)
    with db.engine.begin() as c:
        c.exec_driver_sql("UPDATE clinicians SET display_name = 'Ann C'")
    with db.engine.connect() as c:
        busy, log_frames, checkpointed = c.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)").one()
    assert (busy, log_frames, checkpointed) == (0, 0, 0)  # truncated: no reader held the WAL
    db.dispose()
