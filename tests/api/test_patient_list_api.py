"""GET /api/patients/overview: the patient list with each patient's last and next session and status,
filtered by text, status and side, those needing attention first; only the clinician's own patients."""

from __future__ import annotations

import datetime as dt

import apikit  # noqa: E402
from apikit import T0, Api, new_patient, new_plan
from sqlalchemy import select

from sessions_db.models import PlanVersion, SafetyEvent, ScheduledSession, SessionRun

api, clock, settings, fast_argon2 = apikit.FIXTURES


def _run(
    api: Api, patient_id: int, plan: dict, days_ago: float, status: str = "completed", kind: str = "therapy"
) -> None:
    with api.db.transaction() as s:
        v = s.scalar(select(PlanVersion).where(PlanVersion.plan_id == plan["id"]))
        at = T0 - dt.timedelta(days=days_ago)
        s.add(
            SessionRun(
                patient_id=patient_id, plan_version_id=v.id if kind == "therapy" else None, station="st-1",
                status=status, kind=kind, started_at=at, ended_at=at + dt.timedelta(minutes=9),
            )
        )  # fmt: skip


def test_the_list_says_last_and_next_session_and_status_and_filters(api: Api) -> None:
    never = new_patient(api, suffix="never", display_name="Nora Never", affected_side="right")
    recent = new_patient(api, suffix="recent", display_name="Rita Recent")
    lapsed = new_patient(api, suffix="lapsed", display_name="Lars Lapsed", affected_side="right")
    alarm = new_patient(api, suffix="alarm", display_name="Alma Alarm")
    booked = new_patient(api, suffix="booked", display_name="Bea Booked")
    theirs = new_patient(api, "bob", suffix="bob")
    plans = {p["id"]: new_plan(api, p["id"]) for p in (recent, lapsed, alarm, booked)}
    _run(api, recent["id"], plans[recent["id"]], days_ago=3)
    _run(api, recent["id"], plans[recent["id"]], days_ago=1, status="stopped_by_safety")
    _run(api, lapsed["id"], plans[lapsed["id"]], days_ago=45)
    _run(api, lapsed["id"], plans[lapsed["id"]], days_ago=2, kind="calibration")  # not a session
    _run(api, never["id"], plans[lapsed["id"]], days_ago=1, kind="calibration")
    _run(api, booked["id"], plans[booked["id"]], days_ago=60)
    _run(api, alarm["id"], plans[alarm["id"]], days_ago=2)
    with api.db.transaction() as s:
        s.add(SafetyEvent(patient_id=alarm["id"], station="st-1", at=T0, kind="trip", priority="high",
                          cause_code="estop"))  # fmt: skip
        s.add(SafetyEvent(patient_id=recent["id"], station="st-1", at=T0, kind="trip", priority="high",
                          cause_code="estop", acknowledged_at=T0))  # fmt: skip
        v = s.scalar(select(PlanVersion).where(PlanVersion.plan_id == plans[booked["id"]]["id"]))
        for hours, status in ((-30, "completed"), (30, "cancelled"), (50, "scheduled"), (26, "scheduled")):
            start = T0 + dt.timedelta(hours=hours)
            s.add(ScheduledSession(patient_id=booked["id"], plan_version_id=v.id, station="st-1", status=status,
                                   starts_at=start, ends_at=start + dt.timedelta(minutes=20)))  # fmt: skip

    r = api.as_("alice", "GET", "/api/patients/overview")
    assert r.status_code == 200, r.text
    body = r.json()
    rows = {i["patient"]["id"]: i for i in body["items"]}
    assert body["total"] == 5 and theirs["id"] not in rows
    assert [i["patient"]["id"] for i in body["items"]][0] == alarm["id"]  # attention first
    assert body["items"][1]["patient"]["id"] == booked["id"]  # then by the next session
    assert {k: rows[k]["status"] for k in rows} == {
        never["id"]: "new", recent["id"]: "active", lapsed["id"]: "inactive", alarm["id"]: "attention",
        booked["id"]: "active",
    }  # fmt: skip
    assert (
        rows[recent["id"]]["last_run_status"] == "stopped_by_safety"
        and rows[recent["id"]]["runs_recent"] == 2
    )
    assert rows[recent["id"]]["open_alarms"] == 0 and rows[alarm["id"]]["open_alarms"] == 1
    assert dt.datetime.fromisoformat(rows[lapsed["id"]]["last_run_at"]) == T0 - dt.timedelta(days=45)
    nxt = dt.datetime.fromisoformat(rows[booked["id"]]["next_session_at"])
    assert nxt == T0 + dt.timedelta(hours=26)  # the earliest still booked; cancelled and past ones not
    assert rows[never["id"]]["last_run_at"] is None and rows[never["id"]]["next_session_at"] is None

    def ids(**query: str | int) -> list[int]:
        r = api.as_("alice", "GET", "/api/patients/overview", params=query)
        assert r.status_code == 200, r.text
        return [i["patient"]["id"] for i in r.json()["items"]]

    assert ids(status="inactive") == [lapsed["id"]]
    assert ids(status="new") == [never["id"]]
    assert set(ids(side="right")) == {never["id"], lapsed["id"]}
    assert ids(q="RITA") == [recent["id"]]  # the name, any case
    assert ids(q="-lapsed") == [lapsed["id"]]  # part of the code
    assert ids(q="%") == [] and ids(q="_") == []  # LIKE's wildcards are text here
    assert ids(limit=2, offset=1) == [booked["id"], ids()[2]]
    admin = api.as_("admin", "GET", "/api/patients/overview").json()
    assert admin["total"] == 6


def test_bad_filters_are_422_naming_the_parameter(api: Api) -> None:
    for query, name in (
        ({"status": "sleeping"}, "status"),
        ({"side": "both"}, "side"),
        ({"q": "x" * 101}, "q"),
        ({"q": ""}, "q"),
        ({"limit": 0}, "limit"),
        ({"offset": -1}, "offset"),
    ):
        r = api.as_("alice", "GET", "/api/patients/overview", params=query)
        assert r.status_code == 422, (query, r.text)
        assert name in r.text, (query, r.text)
    assert api.client.get("/api/patients/overview").status_code == 401
