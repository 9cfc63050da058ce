"""/api/plans: versioned plans validated by control_core.trajectories, the preview, the progression rule."""

from __future__ import annotations

import apikit  # noqa: E402
from apikit import CONVEX, Api, new_patient, new_plan
from sqlalchemy import select

from sessions_db.models import AuditLog

# pytest fixtures (see apikit for why they are not in a conftest.py)
api, clock, settings, fast_argon2 = apikit.FIXTURES


def test_plan_create_stores_canonical_blocks_and_version_1(api: Api) -> None:
    p = new_patient(api)
    plan = new_plan(api, p["id"])
    assert plan["active_version"] == 1
    (v,) = plan["versions"]
    assert v["blocks"][0] == {**CONVEX, "repetitions": 1, "speed_limit_deg_s": 60.0}


def test_new_version_supersedes_and_is_audited(api: Api) -> None:
    p = new_patient(api)
    plan = new_plan(api, p["id"])
    r = api.as_(
        "alice",
        "POST",
        f"/api/plans/{plan['id']}/versions",
        json={"blocks": [{**CONVEX, "high_deg": 19.0}], "note": "wider"},
    )
    assert r.status_code == 201 and r.json()["version"] == 2
    got = api.as_("alice", "GET", f"/api/plans/{plan['id']}").json()
    assert got["active_version"] == 2 and [v["status"] for v in got["versions"]] == ["superseded", "active"]
    with api.db.read_session() as s:
        actions = list(
            s.scalars(select(AuditLog.action).where(AuditLog.entity.in_(("plan", "plan_version"))))
        )
    assert actions == ["plan.create", "plan_version.active", "plan_version.supersede", "plan_version.active"]


def test_LIM_2_plan_outside_the_patients_range_refused_not_clipped(api: Api) -> None:
    p = new_patient(api, theta_max_deg=15.0)
    r = api.as_("alice", "POST", "/api/plans", json={"patient_id": p["id"], "name": "x", "blocks": [CONVEX]})
    assert r.status_code == 422
    d = r.json()["detail"][0]
    assert d["loc"] == ["body", "blocks"] and "block 0 (convex)" in d["msg"] and "high_deg=16" in d["msg"]


def test_plan_faster_than_the_patients_speed_limit_refused(api: Api) -> None:
    p = new_patient(api, speed_limit_deg_s=10.0)
    r = api.as_("alice", "POST", "/api/plans", json={"patient_id": p["id"], "name": "x", "blocks": [CONVEX]})
    assert r.status_code == 422 and "speed" in r.json()["detail"][0]["msg"]


def test_bad_blocks_are_422_naming_the_field(api: Api) -> None:
    p = new_patient(api)
    cases = [
        ({"kind": "zigzag", "low_deg": 0}, "kind"),
        ({**CONVEX, "period_s": -1}, "period_s"),
        ({**CONVEX, "cycles": 2**64}, "cycles"),
        ({**CONVEX, "bogus": 1}, "bogus"),
        ({"kind": "hold", "angle_deg": 5}, "duration_s"),
    ]
    for block, field in cases:
        r = api.as_(
            "alice", "POST", "/api/plans", json={"patient_id": p["id"], "name": "x", "blocks": [block]}
        )
        assert r.status_code == 422, (block, r.text)
        assert field in r.text, (field, r.text)
    r = api.as_("alice", "POST", "/api/plans", json={"patient_id": p["id"], "name": "x", "blocks": []})
    assert r.status_code == 422


def test_semantic_block_errors_from_control_core_are_422(api: Api) -> None:
    p = new_patient(api)
    # within the schema bounds, but control_core refuses it (convex period too short for its speed limit)
    blk = {**CONVEX, "period_s": 0.2, "speed_limit_deg_s": 20.0}
    r = api.as_("alice", "POST", "/api/plans", json={"patient_id": p["id"], "name": "x", "blocks": [blk]})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "blocks[0]"]


def test_preview_samples_the_plan_and_checks_limits(api: Api) -> None:
    p = new_patient(api)
    plan = new_plan(api, p["id"])
    r = api.as_("alice", "POST", f"/api/plans/{plan['id']}/preview", json={"dt_s": 0.1})
    body = r.json()
    assert r.status_code == 200 and body["within_limits"] and body["duration_s"] == 18.0
    assert len(body["t_s"]) == len(body["theta_deg"]) == 181
    assert abs(max(body["theta_deg"]) - 16.0) < 1e-6 and body["peak_speed_deg_s"] <= 60.0
    # unsaved edits beyond the patient's range: previewed, flagged, not stored
    r = api.as_(
        "alice",
        "POST",
        f"/api/plans/{plan['id']}/preview",
        json={"blocks": [{**CONVEX, "high_deg": 45.0}], "dt_s": 0.001},
    )
    assert r.status_code == 200 and not r.json()["within_limits"] and "45" in r.json()["problem"]
    assert len(r.json()["t_s"]) <= 20_000
    assert api.as_("alice", "GET", f"/api/plans/{plan['id']}").json()["active_version"] == 1


def test_proposed_version_accept_and_reject(api: Api) -> None:
    from sessions_db.models import Plan
    from sessions_db.plans import add_version

    p = new_patient(api)
    plan = new_plan(api, p["id"])
    with api.db.transaction() as s:
        add_version(
            s,
            None,
            s.get(Plan, plan["id"]),
            blocks=[{**CONVEX, "high_deg": 19.0}],
            progression=None,
            status="proposed",
        )
    assert api.as_("alice", "POST", f"/api/plans/{plan['id']}/versions/1/accept").status_code == 409
    r = api.as_("alice", "POST", f"/api/plans/{plan['id']}/versions/2/accept")
    assert r.status_code == 200 and r.json()["status"] == "active"
    assert api.as_("alice", "GET", f"/api/plans/{plan['id']}").json()["active_version"] == 2
    assert api.as_("bob", "POST", f"/api/plans/{plan['id']}/versions/2/reject").status_code == 404
