"""/api/patients: the authorisation matrix (Access), LIM-4 caps, bounded inputs, LOG-1 audit of changes."""

from __future__ import annotations

import apikit  # noqa: E402
import pytest
from apikit import PATIENT, Api, new_patient, new_plan
from sqlalchemy import select

from sessions_db.models import AuditLog

# pytest fixtures (see apikit for why they are not in a conftest.py)
api, clock, settings, fast_argon2 = apikit.FIXTURES


def test_Access_clinician_reaches_only_own_patients_else_404(api: Api) -> None:
    pa = new_patient(api, "alice")
    pb = new_patient(api, "bob")
    plan_b = new_plan(api, pb["id"], "bob")
    assert [p["id"] for p in api.as_("alice", "GET", "/api/patients").json()] == [pa["id"]]
    assert {p["id"] for p in api.as_("admin", "GET", "/api/patients").json()} == {pa["id"], pb["id"]}
    missing = 999_999
    for url in (
        f"/api/patients/{pb['id']}",
        f"/api/patients/{pb['id']}/progress",
        f"/api/patients/{pb['id']}/progress.html",
        f"/api/plans/{plan_b['id']}",
        f"/api/patients/{pb['id']}/events",
    ):
        foreign = api.as_("alice", "GET", url)
        absent = api.as_(
            "alice", "GET", url.replace(str(pb["id"]), str(missing)).replace(str(plan_b["id"]), str(missing))
        )
        assert foreign.status_code == 404 == absent.status_code, url
    # changing: same answer as for a record that does not exist
    assert api.as_("alice", "PATCH", f"/api/patients/{pb['id']}", json={"notes": "x"}).status_code == 404
    assert (
        api.as_(
            "alice",
            "POST",
            f"/api/plans/{plan_b['id']}/versions",
            json={"blocks": plan_b["versions"][0]["blocks"]},
        ).status_code
        == 404
    )
    assert (
        api.as_(
            "alice",
            "POST",
            "/api/plans",
            json={"patient_id": pb["id"], "name": "x", "blocks": plan_b["versions"][0]["blocks"]},
        ).status_code
        == 404
    )
    assert (
        api.as_(
            "alice",
            "POST",
            "/api/schedule",
            json={
                "patient_id": pb["id"],
                "plan_id": plan_b["id"],
                "station": "st-1",
                "starts_at": "2026-03-02T10:00:00Z",
            },
        ).status_code
        == 404
    )
    assert [p["id"] for p in api.as_("alice", "GET", "/api/plans").json()] == []
    # and B's patient is untouched
    assert api.as_("bob", "GET", f"/api/patients/{pb['id']}").json()["notes"] == ""
    assert api.as_("admin", "PATCH", f"/api/patients/{pb['id']}", json={"notes": "seen"}).status_code == 200


def test_only_admin_reassigns_a_patient(api: Api) -> None:
    p = new_patient(api, "alice")
    r = api.as_("alice", "PATCH", f"/api/patients/{p['id']}", json={"clinician_id": api.ids["bob"]})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"][-1] == "clinician_id"
    r = api.as_("admin", "PATCH", f"/api/patients/{p['id']}", json={"clinician_id": api.ids["bob"]})
    assert r.status_code == 200
    assert api.as_("alice", "GET", f"/api/patients/{p['id']}").status_code == 404
    assert api.as_("bob", "GET", f"/api/patients/{p['id']}").status_code == 200


@pytest.mark.parametrize(
    ("field", "value"),
    [("theta_max_deg", 60.5), ("theta_min_deg", -11.0), ("speed_limit_deg_s", 121.0), ("p_max_bar", 6.2)],
)
def test_LIM_4_limits_above_engineering_caps_refused_422_and_audited(
    api: Api, field: str, value: float
) -> None:
    r = api.as_("alice", "POST", "/api/patients", json={**PATIENT, field: value})
    assert r.status_code == 422
    assert (
        r.json()["errors"][0]["loc"] == ["body", field] and "engineering cap" in r.json()["errors"][0]["msg"]
    )
    p = new_patient(api)
    r = api.as_("alice", "PATCH", f"/api/patients/{p['id']}", json={field: value})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", field]
    assert api.as_("alice", "GET", f"/api/patients/{p['id']}").json()[field] == PATIENT[field]  # unchanged
    with api.db.read_session() as s:
        refused = list(s.scalars(select(AuditLog).where(AuditLog.action == "limits.refused")))
    assert [(a.new["field"], a.new["value"], a.actor_id) for a in refused] == [
        (field, value, api.ids["alice"])
    ] * 2
    assert refused[1].entity_id == p["id"]


def test_LIM_4_limits_at_the_caps_accepted(api: Api) -> None:
    r = api.as_(
        "alice",
        "POST",
        "/api/patients",
        json={**PATIENT, "theta_min_deg": -10, "theta_max_deg": 60, "speed_limit_deg_s": 120, "p_max_bar": 6},
    )
    assert r.status_code == 201


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"speed_limit_deg_s": -5}, "speed_limit_deg_s"),
        ({"theta_max_deg": 1e308}, "theta_max_deg"),
        ({"p_max_bar": "NaN"}, "p_max_bar"),
        ({"affected_side": "both"}, "affected_side"),
        ({"code": "x" * 33}, "code"),
        ({"clinician_id": 2**64}, "clinician_id"),
        ({"theta_min_deg": 30, "theta_max_deg": 20}, "theta_max_deg"),
        ({"surprise": 1}, "surprise"),
    ],
)
def test_Data_bad_patient_input_is_422_naming_the_field(api: Api, body: dict, field: str) -> None:
    r = api.as_("alice", "POST", "/api/patients", json={**PATIENT, **body})
    assert r.status_code == 422, r.text
    assert field in [str(x) for x in r.json()["errors"][0]["loc"]]


def test_Data_ids_beyond_64_bits_are_422_not_500(api: Api) -> None:
    for url in (
        f"/api/patients/{2**64}",
        f"/api/patients/{2**63}",
        "/api/patients/-1",
        f"/api/plans/{2**40}",
        f"/api/runs/{2**70}/metrics",
        "/api/patients/abc",
    ):
        r = api.as_("alice", "GET", url)
        assert r.status_code == 422, url
    assert api.as_("alice", "GET", "/api/patients?limit=100000").status_code == 422


def test_LOG_1_patient_changes_audited_old_to_new(api: Api) -> None:
    p = new_patient(api)
    api.as_(
        "alice", "PATCH", f"/api/patients/{p['id']}", json={"speed_limit_deg_s": 45, "affected_side": "right"}
    )
    with api.db.read_session() as s:
        rows = list(
            s.scalars(
                select(AuditLog)
                .where(AuditLog.entity == "patient", AuditLog.entity_id == p["id"])
                .order_by(AuditLog.id)
            )
        )
    assert [r.action for r in rows] == ["patient.create", "patient.limits_change"]
    assert rows[1].old == {"affected_side": "left", "speed_limit_deg_s": 60.0}
    assert rows[1].new == {"affected_side": "right", "speed_limit_deg_s": 45.0}
    assert rows[1].actor_id == api.ids["alice"]


def test_duplicate_code_is_409(api: Api) -> None:
    new_patient(api, suffix="dup")
    r = api.as_("alice", "POST", "/api/patients", json={**PATIENT, "code": "P-3-alice-dup"})
    assert r.status_code == 409 and r.json()["errors"][0]["loc"][-1] == "code"
