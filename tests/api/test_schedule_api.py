"""/api/schedule: booking, overlaps refused, no past sessions, lists by day / station / patient."""

from __future__ import annotations

import apikit  # noqa: E402
from apikit import Api, new_patient, new_plan

from sessions_db import runs
from sessions_db.models import ScheduledSession

# pytest fixtures (see apikit for why they are not in a conftest.py)
api, clock, settings, fast_argon2 = apikit.FIXTURES


def _book(
    api: Api, pid: int, plan_id: int, at: str, station: str = "st-1", user: str = "alice", **kw
) -> object:
    return api.as_(
        user,
        "POST",
        "/api/schedule",
        json={"patient_id": pid, "plan_id": plan_id, "station": station, "starts_at": at, **kw},
    )


def test_schedule_and_overlap_refused_on_station_and_patient(api: Api) -> None:
    p1, p2 = new_patient(api, suffix="a"), new_patient(api, suffix="b")
    plan1, plan2 = new_plan(api, p1["id"]), new_plan(api, p2["id"])
    r = _book(api, p1["id"], plan1["id"], "2026-03-02T09:00:00Z", duration_s=600)
    assert r.status_code == 201 and r.json()["ends_at"] == "2026-03-02T09:10:00Z"
    r = _book(api, p2["id"], plan2["id"], "2026-03-02T09:05:00Z")  # same station
    assert r.status_code == 409 and r.json()["errors"][0]["loc"][-1] == "station"
    r = _book(api, p1["id"], plan1["id"], "2026-03-02T09:05:00Z", station="st-2")  # same patient
    assert r.status_code == 409 and r.json()["errors"][0]["loc"][-1] == "patient_id"
    assert _book(api, p2["id"], plan2["id"], "2026-03-02T09:10:00Z").status_code == 201  # back to back
    assert _book(api, p2["id"], plan2["id"], "2026-03-02T09:05:00+01:00", station="st-3").status_code == 201


def test_cancelled_slot_can_be_rebooked(api: Api) -> None:
    p = new_patient(api)
    plan = new_plan(api, p["id"])
    sid = _book(api, p["id"], plan["id"], "2026-03-02T09:00:00Z").json()["id"]
    assert api.as_("alice", "POST", f"/api/schedule/{sid}/cancel").json()["status"] == "cancelled"
    assert api.as_("alice", "POST", f"/api/schedule/{sid}/cancel").status_code == 409
    assert _book(api, p["id"], plan["id"], "2026-03-02T09:00:00Z").status_code == 201


def _ran(api: Api, sid: int, status: str) -> None:
    """The booked session was started and its run ended as ``status`` (the run API is tested elsewhere)."""
    with api.db.transaction() as s:
        run = runs.start_run(s, None, s.get(ScheduledSession, sid), now=api.clock())
        runs.finish_run(s, run, status=status)


def test_aborted_session_frees_its_slot_for_a_redo_a_completed_one_keeps_it(api: Api) -> None:
    p1, p2 = new_patient(api, suffix="a"), new_patient(api, suffix="b")
    plan1, plan2 = new_plan(api, p1["id"]), new_plan(api, p2["id"])
    aborted = _book(api, p1["id"], plan1["id"], "2026-03-02T09:00:00Z", duration_s=600).json()["id"]
    _ran(api, aborted, "aborted")
    redo = _book(api, p1["id"], plan1["id"], "2026-03-02T09:00:00Z", duration_s=600)
    assert redo.status_code == 201, redo.text
    assert api.as_("alice", "GET", f"/api/schedule/{aborted}").json()["status"] == "started"
    done = _book(api, p2["id"], plan2["id"], "2026-03-02T10:00:00Z", duration_s=600).json()["id"]
    _ran(api, done, "completed")
    r = _book(api, p1["id"], plan1["id"], "2026-03-02T10:05:00Z")
    assert r.status_code == 409 and r.json()["errors"][0]["loc"][-1] == "station"
    msg = r.json()["errors"][0]["msg"]
    assert f"overlaps scheduled session {done} (" in msg and "completed" in msg and "keeps its slot" in msg
    r = _book(api, p2["id"], plan2["id"], "2026-03-02T10:05:00Z", station="st-2")
    assert r.status_code == 409 and r.json()["errors"][0]["loc"][-1] == "patient_id"


def test_past_far_future_and_naive_times_refused(api: Api) -> None:
    p = new_patient(api)
    plan = new_plan(api, p["id"])
    r = _book(api, p["id"], plan["id"], "2026-03-01T09:00:00Z")  # the injected clock says 2026-03-02 08:00
    assert r.status_code == 422 and r.json()["errors"][0]["loc"][-1] == "starts_at" and "past" in r.text
    assert _book(api, p["id"], plan["id"], "2026-03-02T09:00:00").status_code == 422  # no time zone
    assert _book(api, p["id"], plan["id"], "9999-12-31T23:59:59Z").status_code == 422
    assert _book(api, p["id"], plan["id"], "2026-03-02T09:00:00Z", duration_s=1e9).status_code == 422
    assert _book(api, p["id"], plan["id"], "2026-03-02T09:00:00Z", station="bad station!").status_code == 422


def test_list_by_day_station_and_patient(api: Api) -> None:
    p1, p2 = new_patient(api, suffix="a"), new_patient(api, suffix="b")
    plan1, plan2 = new_plan(api, p1["id"]), new_plan(api, p2["id"])
    _book(api, p1["id"], plan1["id"], "2026-03-02T09:00:00Z")
    _book(api, p2["id"], plan2["id"], "2026-03-02T09:00:00Z", station="st-2")
    _book(api, p1["id"], plan1["id"], "2026-03-03T09:00:00Z")

    def get(q: str) -> list[tuple]:
        return [
            (s["patient_id"], s["station"], s["starts_at"][:10])
            for s in api.as_("alice", "GET", f"/api/schedule{q}").json()
        ]

    assert len(get("")) == 3
    assert get("?day=2026-03-02") == [(p1["id"], "st-1", "2026-03-02"), (p2["id"], "st-2", "2026-03-02")]
    assert get("?station=st-2") == [(p2["id"], "st-2", "2026-03-02")]
    assert get(f"?patient_id={p1['id']}&day=2026-03-03") == [(p1["id"], "st-1", "2026-03-03")]
    assert api.as_("bob", "GET", "/api/schedule").json() == []
    assert api.as_("alice", "GET", "/api/schedule?day=2026-13-45").status_code == 422
