"""Session notes and therapy goals with goal attainment scaling: stored with the patient, reached only by
the patient's clinician (Access: 404), bounded inputs (422 naming the field), every change audited
(LOG-1) with free text redacted (LOG-3), the GAS T-score."""

from __future__ import annotations

import apikit  # noqa: E402
import pytest
from apikit import Api, new_patient
from sqlalchemy import select

from sessions_db.models import AuditLog

api, clock, settings, fast_argon2 = apikit.FIXTURES

LEVELS = {
    "-2": "no active elbow extension",
    "-1": "extends to 10°",
    "0": "extends to 20° (expected in 4 weeks)",
    "1": "extends to 25°",
    "2": "extends to 30°",
}


def audit_rows(api: Api, action: str) -> list[AuditLog]:
    with api.db.transaction() as s:
        return list(s.scalars(select(AuditLog).where(AuditLog.action == action).order_by(AuditLog.id)))


def test_LOG_1_a_note_is_stored_with_the_patient_and_its_changes_are_audited_redacted(api: Api) -> None:
    p = new_patient(api, "alice")
    r = api.as_(
        "alice",
        "POST",
        f"/api/patients/{p['id']}/notes",
        json={"pain": 3, "fatigue": 6, "comment": "felt tired"},
    )
    assert r.status_code == 201, r.text
    note = r.json()
    assert (note["pain"], note["fatigue"], note["comment"], note["run_id"]) == (3, 6, "felt tired", None)
    r = api.as_("alice", "PATCH", f"/api/notes/{note['id']}", json={"pain": 5, "comment": "tired, elbow ok"})
    assert r.status_code == 200 and r.json()["pain"] == 5 and r.json()["fatigue"] == 6
    listed = api.as_("alice", "GET", f"/api/patients/{p['id']}/notes").json()
    assert [(n["id"], n["pain"], n["comment"]) for n in listed] == [(note["id"], 5, "tired, elbow ok")]
    created, updated = audit_rows(api, "note.create"), audit_rows(api, "note.update")
    assert len(created) == 1 and created[0].new["pain"] == 3 and created[0].new["comment"] == "<redacted>"
    assert updated[0].old == {"pain": 3, "comment": "<redacted>"} and updated[0].new == {
        "pain": 5,
        "comment": "<redacted>",
    }
    assert "tired" not in repr([r.old for r in created + updated] + [r.new for r in created + updated])


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"pain": 11}, "pain"),
        ({"fatigue": -1}, "fatigue"),
        ({"pain": 2.5}, "pain"),
        ({"comment": "x" * 4001}, "comment"),
        ({"at": "2026-12-18T09:00:00"}, "at"),
        ({"mood": 3}, "mood"),
    ],
)
def test_bad_note_input_is_refused_naming_the_field_and_nothing_is_stored(
    api: Api, body: dict, field: str
) -> None:
    p = new_patient(api, "alice")
    r = api.as_("alice", "POST", f"/api/patients/{p['id']}/notes", json=body)
    assert r.status_code == 422, r.text
    assert any(field in [str(x) for x in d["loc"]] for d in r.json()["errors"]), r.json()
    assert api.as_("alice", "GET", f"/api/patients/{p['id']}/notes").json() == []


def test_Access_notes_and_goals_of_another_clinicians_patient_answer_404(api: Api) -> None:
    pb = new_patient(api, "bob")
    note = api.as_("bob", "POST", f"/api/patients/{pb['id']}/notes", json={"pain": 1}).json()
    goal = api.as_(
        "bob", "POST", f"/api/patients/{pb['id']}/goals", json={"title": "reach", "levels": LEVELS}
    ).json()
    for method, url, body in (
        ("GET", f"/api/patients/{pb['id']}/notes", None),
        ("POST", f"/api/patients/{pb['id']}/notes", {"pain": 2}),
        ("PATCH", f"/api/notes/{note['id']}", {"pain": 9}),
        ("GET", f"/api/patients/{pb['id']}/goals", None),
        ("PATCH", f"/api/goals/{goal['id']}", {"title": "x"}),
        ("POST", f"/api/goals/{goal['id']}/ratings", {"score": 1}),
        ("PATCH", "/api/notes/999999", {"pain": 1}),
    ):
        assert api.as_("alice", method, url, json=body).status_code == 404, (method, url)
    assert api.as_("bob", "GET", f"/api/patients/{pb['id']}/notes").json()[0]["pain"] == 1


def test_goal_attainment_scaling_levels_ratings_and_t_score(api: Api) -> None:
    p = new_patient(api, "alice")
    url = f"/api/patients/{p['id']}/goals"
    assert (
        api.as_("alice", "POST", url, json={"title": "reach", "levels": {**LEVELS, "2": ""}}).status_code
        == 422
    )
    assert (
        api.as_("alice", "POST", url, json={"title": "reach", "levels": LEVELS, "weight": 0}).status_code
        == 422
    )
    g1 = api.as_(
        "alice", "POST", url, json={"title": "elbow extension", "levels": LEVELS, "weight": 2}
    ).json()
    g2 = api.as_("alice", "POST", url, json={"title": "lift a cup", "levels": LEVELS}).json()
    assert api.as_("alice", "GET", url).json()["t_score"] is None  # nothing rated yet
    assert api.as_("alice", "POST", f"/api/goals/{g1['id']}/ratings", json={"score": 3}).status_code == 422
    for gid, score in ((g1["id"], -1), (g1["id"], 1), (g2["id"], 0)):
        r = api.as_("alice", "POST", f"/api/goals/{gid}/ratings", json={"score": score})
        assert r.status_code == 201, r.text
    out = api.as_("alice", "GET", url).json()
    by = {g["id"]: g for g in out["goals"]}
    assert by[g1["id"]]["latest_score"] == 1 and [r["score"] for r in by[g1["id"]]["ratings"]] == [-1, 1]
    # T = 50 + 10 * (2*1 + 1*0) / sqrt(0.7 * (4 + 1) + 0.3 * 9) = 50 + 20 / sqrt(6.2)
    assert out["t_score"] == pytest.approx(50 + 20 / 6.2**0.5, abs=0.05)
    # all at the expected level: T = 50; a dropped goal leaves the score
    api.as_("alice", "POST", f"/api/goals/{g1['id']}/ratings", json={"score": 0})
    assert api.as_("alice", "GET", url).json()["t_score"] == 50.0
    api.as_("alice", "POST", f"/api/goals/{g2['id']}/ratings", json={"score": -2})
    r = api.as_("alice", "PATCH", f"/api/goals/{g2['id']}", json={"status": "dropped"})
    assert r.status_code == 200 and r.json()["status"] == "dropped"
    assert api.as_("alice", "GET", url).json()["t_score"] == 50.0
    assert [a.new for a in audit_rows(api, "goal.update")] == [{"status": "dropped"}]
    assert len(audit_rows(api, "goal.rate")) == 5 and len(audit_rows(api, "goal.create")) == 2
