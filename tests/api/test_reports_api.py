"""backend.reports via /api/patients/{id}/progress(.csv|.html): content, authorisation, speed at 200 sessions."""

from __future__ import annotations

import datetime as dt
import time

import apikit  # noqa: E402
from apikit import Api, new_patient, new_plan

from sessions_db.models import PlanVersion, SafetyEvent, ScheduledSession, SessionRun

# pytest fixtures (see apikit for why they are not in a conftest.py)
api, clock, settings, fast_argon2 = apikit.FIXTURES


def _history(api: Api, patient_id: int, plan_id: int, n: int) -> None:
    with api.db.transaction() as s:
        v = s.query(PlanVersion).filter_by(plan_id=plan_id).one()
        t0 = dt.datetime(2026, 1, 1, 9, tzinfo=dt.UTC)
        for i in range(n):
            at = t0 + dt.timedelta(days=i // 2, hours=i % 2)
            sch = ScheduledSession(
                patient_id=patient_id,
                plan_version_id=v.id,
                station="st-1",
                starts_at=at,
                ends_at=at + dt.timedelta(minutes=10),
                status="started",
            )
            s.add(sch)
            s.flush()
            s.add(
                SessionRun(
                    scheduled_session_id=sch.id,
                    patient_id=patient_id,
                    plan_version_id=v.id,
                    station="st-1",
                    status="completed" if i % 10 else "stopped_by_safety",
                    started_at=at,
                    ended_at=at + dt.timedelta(minutes=9),
                    samples=540_000,
                    range_min_deg=0.2,
                    range_max_deg=10 + 0.05 * i,
                    rmse_deg=2.0 - 0.005 * i,
                    steady_state_error_deg=1.0 - 0.002 * i,
                    assistance_share=0.7 - 0.001 * i,
                    peak_pressure_bar=3.0,
                )
            )
            if i % 10 == 0:
                s.add(
                    SafetyEvent(
                        patient_id=patient_id,
                        station="st-1",
                        at=at,
                        kind="stopped_by_safety",
                        priority="high",
                        cause_code="speed_above_limit",
                        message="",
                    )
                )


def test_progress_json_shows_range_error_assistance_adherence_events(api: Api) -> None:
    p = new_patient(api)
    plan = new_plan(api, p["id"])
    _history(api, p["id"], plan["id"], 20)
    api.clock.advance(days=365)
    api.tokens.clear()  # the old token was logged off for inactivity
    r = api.as_("alice", "GET", f"/api/patients/{p['id']}/progress").json()
    assert len(r["sessions"]) == 20
    assert r["range"]["first_max_deg"] == 10.0 and r["range"]["gain_deg"] == 0.95
    assert r["error"]["rmse_trend_deg_per_session"] < 0 and r["assistance"]["trend_per_session"] < 0
    assert r["adherence"] == {"scheduled_to_date": 20, "completed": 18, "rate": 0.9}
    assert r["safety_events"] == {"total": 2, "unacknowledged": 2, "by_kind": {"stopped_by_safety": 2}}


def test_progress_csv_and_printable_html(api: Api) -> None:
    p = new_patient(api, display_name="<script>alert(1)</script>")
    plan = new_plan(api, p["id"])
    _history(api, p["id"], plan["id"], 5)
    r = api.as_("alice", "GET", f"/api/patients/{p['id']}/progress.csv")
    lines = r.text.strip().splitlines()
    assert r.headers["content-type"].startswith("text/csv") and len(lines) == 6
    assert lines[0].startswith("run_id,started_at,status")
    h = api.as_("alice", "GET", f"/api/patients/{p['id']}/progress.html")
    assert h.headers["content-type"].startswith("text/html")
    assert "<svg" in h.text and "@media print" in h.text
    assert "<script>" not in h.text and "&lt;script&gt;" in h.text
    assert api.as_("bob", "GET", f"/api/patients/{p['id']}/progress.csv").status_code == 404


def test_progress_report_of_200_sessions_under_200_ms(api: Api) -> None:
    p = new_patient(api)
    plan = new_plan(api, p["id"])
    _history(api, p["id"], plan["id"], 200)
    h = api.h("alice")
    api.client.get(f"/api/patients/{p['id']}/progress", headers=h)  # warm
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        r = api.client.get(f"/api/patients/{p['id']}/progress.html", headers=h)
        times.append(time.perf_counter() - t0)
        assert r.status_code == 200 and r.text.count("<tr>") > 200
    assert min(times) < 0.2, times
