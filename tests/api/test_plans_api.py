"""/api/plans: versioned plans validated by control_core.trajectories, the preview, the progression rule."""

from __future__ import annotations

import apikit  # noqa: E402
import pytest
from apikit import CONVEX, RULE, Api, new_patient, new_plan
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
    d = r.json()["errors"][0]
    assert d["loc"] == ["body", "blocks"] and "block 0 (convex)" in d["msg"] and "high_deg=16" in d["msg"]


def test_plan_faster_than_the_patients_speed_limit_refused(api: Api) -> None:
    p = new_patient(api, speed_limit_deg_s=10.0)
    r = api.as_("alice", "POST", "/api/plans", json={"patient_id": p["id"], "name": "x", "blocks": [CONVEX]})
    assert r.status_code == 422 and "speed" in r.json()["errors"][0]["msg"]


def test_a_plan_is_stored_only_if_the_engine_can_run_it(api: Api) -> None:
    """Storage and the engine share one duration limit: 1 h is stored and sampled, 1.5 h refused by both."""
    from backend.engine.plans import MAX_PLAN_S, sample_plan
    from sessions_db.limits import MAX_PLAN_DURATION_S
    from sessions_db.plans import build_sequence

    assert MAX_PLAN_DURATION_S == MAX_PLAN_S == 3600.0
    p = new_patient(api)
    hour = [{"kind": "hold", "angle_deg": 5.0, "duration_s": 1800.0}] * 2
    plan = new_plan(api, p["id"], blocks=hour)
    samples = sample_plan(build_sequence(plan["versions"][0]["blocks"]), 0.5)
    assert samples.shape == (7201, 3)
    longer = hour + [{"kind": "hold", "angle_deg": 5.0, "duration_s": 1800.0}]
    r = api.as_("alice", "POST", "/api/plans", json={"patient_id": p["id"], "name": "x", "blocks": longer})
    assert r.status_code == 422
    assert r.json()["errors"][0]["loc"] == ["body", "blocks"] and "more than 3600 s" in r.text
    with pytest.raises(ValueError, match="above the maximum 3600 s"):
        sample_plan(build_sequence(longer), 0.5)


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
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "blocks[0]"]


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


def test_preview_of_an_unsaved_plan_body_against_a_patient_or_the_caps(api: Api) -> None:
    p = new_patient(api, theta_max_deg=30.0)
    body = {"patient_id": p["id"], "name": "draft", "blocks": [CONVEX], "progression": RULE, "dt_s": 0.1}
    r = api.as_("alice", "POST", "/api/plans/preview", json=body)
    got = r.json()
    assert r.status_code == 200 and got["within_limits"] and got["problem"] is None
    assert got["duration_s"] == 18.0 and len(got["t_s"]) == len(got["dtheta_deg_s"]) == 181
    assert got["limits_source"] == "patient" and got["patient_limits"]["theta_max_deg"] == 30.0
    # the same shape as the stored plan's preview
    plan = new_plan(api, p["id"])
    stored = api.as_("alice", "POST", f"/api/plans/{plan['id']}/preview", json={"dt_s": 0.1}).json()
    assert stored == got
    # beyond the patient's range: previewed, the block and field named
    over = {
        **body,
        "blocks": [{"kind": "hold", "angle_deg": 2.0, "duration_s": 1.0}, {**CONVEX, "high_deg": 35.0}],
    }
    got = api.as_("alice", "POST", "/api/plans/preview", json=over).json()
    assert not got["within_limits"] and "high_deg=35" in got["problem"]
    assert got["problem_field"] == "blocks[1].high_deg"
    fast = {**body, "blocks": [{**CONVEX, "period_s": 0.5, "speed_limit_deg_s": 600.0}]}
    got = api.as_("alice", "POST", "/api/plans/preview", json=fast).json()
    assert not got["within_limits"] and got["problem_field"] == "blocks[0].speed_limit_deg_s"
    # no patient: the device's engineering caps (60 deg, 120 deg/s, 6 bar)
    got = api.as_("bob", "POST", "/api/plans/preview", json={"blocks": [{**CONVEX, "high_deg": 35.0}]}).json()
    assert got["within_limits"] and got["limits_source"] == "engineering_caps"
    assert got["patient_limits"] == {
        "theta_min_deg": -10.0,
        "theta_max_deg": 60.0,
        "speed_limit_deg_s": 120.0,
        "p_max_bar": 6.0,
    }
    with api.db.read_session() as s:  # nothing stored by a preview
        actions = list(s.scalars(select(AuditLog.action).where(AuditLog.entity == "plan")))
    assert actions == ["plan.create"]


def test_preview_of_an_unsaved_plan_refuses_bad_input_naming_the_field_and_hides_others_patients(
    api: Api,
) -> None:
    p = new_patient(api)
    assert (
        api.as_(
            "bob", "POST", "/api/plans/preview", json={"patient_id": p["id"], "blocks": [CONVEX]}
        ).status_code
        == 404
    )
    assert (
        api.as_(
            "bob", "POST", "/api/plans/preview", json={"patient_id": 2**31 - 1, "blocks": [CONVEX]}
        ).status_code
        == 404
    )
    assert api.client.post("/api/plans/preview", json={"blocks": [CONVEX]}).status_code == 401
    long_hold = {"kind": "hold", "angle_deg": 5.0, "duration_s": 3600.0}
    cases = [
        ({"blocks": []}, ["body", "blocks"]),
        ({}, ["body", "blocks"]),
        ({"blocks": [{**CONVEX, "period_s": -1}]}, ["body", "blocks", 0, "convex", "period_s"]),
        ({"blocks": [{"kind": "zigzag"}]}, ["body", "blocks", 0]),
        ({"blocks": [CONVEX], "dt_s": 0}, ["body", "dt_s"]),
        ({"blocks": [CONVEX], "patient_id": 2**31}, ["body", "patient_id"]),
        ({"blocks": [CONVEX], "bogus": 1}, ["body", "bogus"]),
        ({"blocks": [{**CONVEX, "period_s": 0.2, "speed_limit_deg_s": 20.0}]}, ["body", "blocks[0]"]),
        ({"blocks": [long_hold] * 3}, ["body", "blocks"]),  # longer than a session may last (1 h)
    ]
    for body, loc in cases:
        r = api.as_("alice", "POST", "/api/plans/preview", json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["errors"][0]["loc"] == loc, (body, r.text)
    plan = new_plan(api, p["id"])  # the stored plan's preview of unsaved blocks too (was a 500 past 55 h)
    forever = [{"kind": "stepped_square", "low_deg": 1.0, "levels_deg": [2.0] * 100, "hold_s": 3600.0}]
    r = api.as_("alice", "POST", f"/api/plans/{plan['id']}/preview", json={"blocks": forever})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "blocks"]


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
