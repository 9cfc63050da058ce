"""Session notes and therapy goals (goal attainment scaling) of a patient: ``/api/patients/{id}/notes``,
``/api/patients/{id}/goals``, ``/api/notes/{id}``, ``/api/goals/{id}`` and ``/api/goals/{id}/ratings``.

A clinician reaches only their own patients' notes and goals (anything else is 404, as for the patient);
every change is audited in its own transaction with the change (sessions_db.notes).
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field

from backend.api.deps import SessionDep, id_path
from backend.auth import CurrentUser
from sessions_db import notes as data
from sessions_db.models import GoalRating, SessionNote, TherapyGoal

router = APIRouter(tags=["notes and goals"])
PatientId = Annotated[int, id_path("patient id")]
NoteId = Annotated[int, id_path("note id")]
GoalId = Annotated[int, id_path("goal id")]

Rating010 = Annotated[
    int, Field(ge=0, le=10, description="as the patient rates it: 0 none … 10 worst imaginable")
]
Comment = Annotated[str, Field(max_length=4000)]
Score = Annotated[
    int, Field(ge=-2, le=2, description="goal attainment: -2 much less … 0 expected … +2 much more")
]


class NoteCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    run_id: int | None = Field(default=None, ge=1, description="the run this note is about (optional)")
    at: AwareDatetime | None = Field(default=None, description="when (default: now); with its time zone")
    pain: Rating010 | None = None
    fatigue: Rating010 | None = None
    comment: Comment = ""


class NoteUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    run_id: int | None = Field(default=None, ge=1)
    at: AwareDatetime | None = None
    pain: Rating010 | None = None
    fatigue: Rating010 | None = None
    comment: Comment | None = None


class NotePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    patient_id: int
    run_id: int | None
    clinician_id: int
    at: dt.datetime
    pain: int | None
    fatigue: int | None
    comment: str
    updated_at: dt.datetime


class GoalLevels(BaseModel):
    """What each attainment level means for this patient (all five described)."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    much_less: str = Field(alias="-2", min_length=1, max_length=500)
    less: str = Field(alias="-1", min_length=1, max_length=500)
    expected: str = Field(alias="0", min_length=1, max_length=500)
    more: str = Field(alias="1", min_length=1, max_length=500)
    much_more: str = Field(alias="2", min_length=1, max_length=500)

    def as_dict(self) -> dict[str, str]:
        return self.model_dump(by_alias=True)


class GoalCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    title: str = Field(min_length=1, max_length=200)
    levels: GoalLevels
    weight: int = Field(default=1, ge=1, le=10)


class GoalUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    title: str | None = Field(default=None, min_length=1, max_length=200)
    levels: GoalLevels | None = None
    weight: int | None = Field(default=None, ge=1, le=10)
    status: Literal["active", "achieved", "dropped"] | None = None


class RatingCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    score: Score
    run_id: int | None = Field(default=None, ge=1)
    at: AwareDatetime | None = None
    comment: Comment = ""


class RatingPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    goal_id: int
    run_id: int | None
    clinician_id: int
    at: dt.datetime
    score: int
    comment: str


class GoalPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: int
    patient_id: int
    title: str
    levels: dict[str, str]
    weight: int
    status: str
    created_at: dt.datetime
    updated_at: dt.datetime
    ratings: list[RatingPublic]
    latest_score: int | None = None


class GoalsPublic(BaseModel):
    goals: list[GoalPublic]
    t_score: float | None = Field(description="GAS summary T-score of the latest ratings (50: as expected)")


def _goal(g: TherapyGoal) -> GoalPublic:
    out = GoalPublic.model_validate(g)
    out.latest_score = data.latest_score(g)
    return out


@router.get("/api/patients/{patient_id}/notes", response_model=list[NotePublic])
def list_notes(
    patient_id: PatientId,
    user: CurrentUser,
    db: SessionDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 500,
) -> list[SessionNote]:
    return data.list_notes(db, user, patient_id, limit=limit)


@router.post("/api/patients/{patient_id}/notes", response_model=NotePublic, status_code=201)
def create_note(patient_id: PatientId, body: NoteCreate, user: CurrentUser, db: SessionDep) -> SessionNote:
    n = data.create_note(db, user, patient_id, body.model_dump())
    db.commit()
    return n


@router.patch("/api/notes/{note_id}", response_model=NotePublic)
def update_note(note_id: NoteId, body: NoteUpdate, user: CurrentUser, db: SessionDep) -> SessionNote:
    n = data.get_note(db, user, note_id)
    data.update_note(db, user, n, body.model_dump(exclude_unset=True))
    db.commit()
    return n


@router.get("/api/patients/{patient_id}/goals", response_model=GoalsPublic)
def list_goals(patient_id: PatientId, user: CurrentUser, db: SessionDep) -> GoalsPublic:
    goals = data.list_goals(db, user, patient_id)
    return GoalsPublic(goals=[_goal(g) for g in goals], t_score=data.gas_t_score(goals))


@router.post("/api/patients/{patient_id}/goals", response_model=GoalPublic, status_code=201)
def create_goal(patient_id: PatientId, body: GoalCreate, user: CurrentUser, db: SessionDep) -> GoalPublic:
    values = body.model_dump()
    values["levels"] = body.levels.as_dict()
    g = data.create_goal(db, user, patient_id, values)
    db.commit()
    return _goal(g)


@router.patch("/api/goals/{goal_id}", response_model=GoalPublic)
def update_goal(goal_id: GoalId, body: GoalUpdate, user: CurrentUser, db: SessionDep) -> GoalPublic:
    g = data.get_goal(db, user, goal_id)
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    if body.levels is not None:
        changes["levels"] = body.levels.as_dict()
    data.update_goal(db, user, g, changes)
    db.commit()
    return _goal(g)


@router.post("/api/goals/{goal_id}/ratings", response_model=RatingPublic, status_code=201)
def rate_goal(goal_id: GoalId, body: RatingCreate, user: CurrentUser, db: SessionDep) -> GoalRating:
    g = data.get_goal(db, user, goal_id)
    r = data.rate_goal(db, user, g, body.model_dump())
    db.commit()
    return r
