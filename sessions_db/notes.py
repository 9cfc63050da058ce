"""Session notes and therapy goals with goal attainment scaling (GAS), stored with the patient and
audited like plans (same transaction as the change).

* A note: pain and fatigue as the patient rates them (0-10, either may be left out) and a comment, at a
  time, optionally for one run of the patient. Comments are free clinical text: the audit log records that
  they changed, not what they say (LOG-3).
* A goal: a title, the five attainment levels (-2 much less than expected … 0 the expected outcome … +2
  much more than expected, Kiresuk & Sherman 1968) described for this patient, a weight (1-10), a status.
  Its ratings (-2 … +2) are kept over time.
* :func:`gas_t_score`: the GAS summary T-score of goals' latest ratings, 50 when every goal is rated at its
  expected level, with the customary inter-goal correlation rho = 0.3.
"""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from sessions_db import audit
from sessions_db.errors import Invalid, NotFound
from sessions_db.models import Clinician, GoalRating, Patient, SessionNote, SessionRun, TherapyGoal, utcnow
from sessions_db.patients import get_patient

GAS_LEVELS = ("-2", "-1", "0", "1", "2")
GOAL_STATUSES = ("active", "achieved", "dropped")
GAS_RHO = 0.3


def _note_audit(n: SessionNote) -> dict[str, Any]:
    return {
        "patient_id": n.patient_id,
        "run_id": n.run_id,
        "pain": n.pain,
        "fatigue": n.fatigue,
        "comment": audit.REDACTED if n.comment else "",
    }


def _check_run(session: Session, patient: Patient, run_id: int | None) -> None:
    if run_id is None:
        return
    run = session.get(SessionRun, run_id)
    if run is None or run.patient_id != patient.id:
        raise NotFound("run_id", f"run {run_id} is not a session of this patient")


def list_notes(session: Session, actor: Clinician, patient_id: int, *, limit: int = 500) -> list[SessionNote]:
    get_patient(session, actor, patient_id)
    q = (
        select(SessionNote)
        .where(SessionNote.patient_id == patient_id)
        .order_by(SessionNote.at.desc(), SessionNote.id.desc())
        .limit(limit)
    )
    return list(session.scalars(q))


def create_note(session: Session, actor: Clinician, patient_id: int, values: dict[str, Any]) -> SessionNote:
    patient = get_patient(session, actor, patient_id)
    _check_run(session, patient, values.get("run_id"))
    now = utcnow()
    n = SessionNote(
        patient_id=patient.id,
        run_id=values.get("run_id"),
        clinician_id=actor.id,
        at=values.get("at") or now,
        pain=values.get("pain"),
        fatigue=values.get("fatigue"),
        comment=values.get("comment") or "",
        updated_at=now,
    )
    session.add(n)
    session.flush()
    audit.record(
        session,
        actor_id=actor.id,
        action="note.create",
        entity="session_note",
        entity_id=n.id,
        new=_note_audit(n),
    )
    return n


def get_note(session: Session, actor: Clinician, note_id: int) -> SessionNote:
    n = session.get(SessionNote, note_id)
    if n is None:
        raise NotFound("note", f"note {note_id} not found")
    get_patient(session, actor, n.patient_id)  # not theirs: 404 as well
    return n


def update_note(session: Session, actor: Clinician, n: SessionNote, changes: dict[str, Any]) -> SessionNote:
    before = _note_audit(n)
    if "run_id" in changes:
        _check_run(session, session.get(Patient, n.patient_id), changes["run_id"])  # type: ignore[arg-type]
    for k in ("run_id", "at", "pain", "fatigue", "comment"):
        if k in changes:
            setattr(n, k, changes[k] if k != "comment" else (changes[k] or ""))
    n.updated_at = utcnow()
    session.flush()
    old, new = audit.diff(before, _note_audit(n))
    if "comment" in changes and "comment" not in new:  # a changed comment shows as changed, redacted
        old["comment"], new["comment"] = audit.REDACTED, audit.REDACTED
    audit.record(
        session,
        actor_id=actor.id,
        action="note.update",
        entity="session_note",
        entity_id=n.id,
        old=old,
        new=new,
    )
    return n


# -- goals ----------------------------------------------------------------------------------------------


def _goal_audit(g: TherapyGoal) -> dict[str, Any]:
    return {
        "patient_id": g.patient_id,
        "title": g.title,
        "levels": dict(g.levels),
        "weight": g.weight,
        "status": g.status,
    }


def _levels(levels: dict[str, Any]) -> dict[str, str]:
    keys = {str(int(k)) if str(k).lstrip("+-").isdigit() else str(k): v for k, v in levels.items()}
    missing = [k for k in GAS_LEVELS if not str(keys.get(k) or "").strip()]
    extra = sorted(set(keys) - set(GAS_LEVELS))
    if missing or extra:
        raise Invalid(
            "levels",
            "levels must describe each attainment level -2, -1, 0, +1 and +2"
            + (f" (missing: {', '.join(missing)})" if missing else "")
            + (f" (unknown: {', '.join(extra)})" if extra else ""),
        )
    return {k: str(keys[k]).strip() for k in GAS_LEVELS}


def list_goals(session: Session, actor: Clinician, patient_id: int) -> list[TherapyGoal]:
    get_patient(session, actor, patient_id)
    q = select(TherapyGoal).where(TherapyGoal.patient_id == patient_id).order_by(TherapyGoal.id)
    return list(session.scalars(q))


def create_goal(session: Session, actor: Clinician, patient_id: int, values: dict[str, Any]) -> TherapyGoal:
    patient = get_patient(session, actor, patient_id)
    now = utcnow()
    g = TherapyGoal(
        patient_id=patient.id,
        clinician_id=actor.id,
        title=values["title"].strip(),
        levels=_levels(values["levels"]),
        weight=int(values.get("weight") or 1),
        status="active",
        created_at=now,
        updated_at=now,
    )
    session.add(g)
    session.flush()
    audit.record(
        session,
        actor_id=actor.id,
        action="goal.create",
        entity="therapy_goal",
        entity_id=g.id,
        new=_goal_audit(g),
    )
    return g


def get_goal(session: Session, actor: Clinician, goal_id: int) -> TherapyGoal:
    g = session.get(TherapyGoal, goal_id)
    if g is None:
        raise NotFound("goal", f"goal {goal_id} not found")
    get_patient(session, actor, g.patient_id)
    return g


def update_goal(session: Session, actor: Clinician, g: TherapyGoal, changes: dict[str, Any]) -> TherapyGoal:
    before = _goal_audit(g)
    if "title" in changes:
        g.title = changes["title"].strip()
    if "levels" in changes:
        g.levels = _levels(changes["levels"])
    if "weight" in changes:
        g.weight = int(changes["weight"])
    if "status" in changes:
        g.status = changes["status"]
    g.updated_at = utcnow()
    session.flush()
    old, new = audit.diff(before, _goal_audit(g))
    audit.record(
        session,
        actor_id=actor.id,
        action="goal.update",
        entity="therapy_goal",
        entity_id=g.id,
        old=old,
        new=new,
    )
    return g


def rate_goal(session: Session, actor: Clinician, g: TherapyGoal, values: dict[str, Any]) -> GoalRating:
    _check_run(session, session.get(Patient, g.patient_id), values.get("run_id"))  # type: ignore[arg-type]
    r = GoalRating(
        goal_id=g.id,
        run_id=values.get("run_id"),
        clinician_id=actor.id,
        at=values.get("at") or utcnow(),
        score=int(values["score"]),
        comment=values.get("comment") or "",
    )
    session.add(r)
    session.flush()
    session.refresh(g, ["ratings"])
    audit.record(
        session,
        actor_id=actor.id,
        action="goal.rate",
        entity="therapy_goal",
        entity_id=g.id,
        new={
            "score": r.score,
            "run_id": r.run_id,
            "at": r.at,
            "comment": audit.REDACTED if r.comment else "",
        },
    )
    return r


def latest_score(g: TherapyGoal) -> int | None:
    return g.ratings[-1].score if g.ratings else None


def gas_t_score(goals: list[TherapyGoal], rho: float = GAS_RHO) -> float | None:
    """Kiresuk-Sherman T = 50 + 10 Σ w x / sqrt((1 - ρ) Σ w² + ρ (Σ w)²) over the goals with a rating
    (dropped goals left out); None when no goal is rated."""
    rated = [(g.weight, latest_score(g)) for g in goals if g.status != "dropped" and g.ratings]
    if not rated:
        return None
    sw = sum(w for w, _ in rated)
    sw2 = sum(w * w for w, _ in rated)
    swx = sum(w * x for w, x in rated)  # type: ignore[operator,misc]
    return round(50.0 + 10.0 * swx / math.sqrt((1.0 - rho) * sw2 + rho * sw * sw), 1)
