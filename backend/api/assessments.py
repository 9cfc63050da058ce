"""``/api/patients/{id}/assessments``: robot assessments of a patient on this station, and their versions.

``POST`` builds the assessment's plan inside the patient's allowed range and below their speed cap
(``control_core.station_assessments.station_plan``; refused 422 naming the limit when it cannot be done
there) and starts it on the engine like a session: the engine must be idle or armed, the same
supervising heartbeats and safety checks apply, no plan or booking is needed. The arm runs the patient's
newest usable calibration's controller when there is one, the shipped controller otherwise. When the
run completes, the calibrator (backend/calibrator.py) analyses its telemetry off the loop and stores the
patient's next version; a stopped or tripped run stores none and its run says why.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query

from backend.api.deps import ClinicalDep, EngineDep, NowDep, SessionDep, id_path
from backend.api.runs import (
    patient_limits,
    refused_by_engine,
    require_engine_free,
    require_recording,
    run_public,
)
from backend.api.schemas import (
    AssessmentPublic,
    AssessmentRunPublic,
    AssessmentStart,
    AssessmentStatus,
    RunPublic,
)
from backend.auth import CurrentUser
from backend.reports import assessment_summary
from sessions_db import assessments as data
from sessions_db import calibrations
from sessions_db.errors import Conflict, Invalid
from sessions_db.models import AssessmentRow
from sessions_db.patients import get_patient

router = APIRouter(prefix="/api/patients", tags=["assessments"])
PatientId = Annotated[int, id_path("patient id")]
KindQuery = Annotated[
    Literal["prom", "stretch"] | None, Query(description="prom or stretch; none: every kind")
]


def assessment_public(row: AssessmentRow) -> AssessmentPublic:
    findings = [f for f in (row.findings or []) if isinstance(f, dict)]
    return AssessmentPublic(
        id=row.id,
        patient_id=row.patient_id,
        version=row.version,
        kind=row.kind,  # type: ignore[arg-type]
        station=row.station,
        run_id=row.run_id,
        created_by=row.created_by,
        created_at=row.created_at,
        settings=dict(row.settings or {}),
        findings=findings,  # type: ignore[arg-type]
        notes=[str(n) for n in (row.notes or [])],
        usable=row.usable,
        reason=row.reason,
        summary=assessment_summary(row.kind, findings),
    )


def _controller(db: Any, patient_id: int) -> tuple[Any, int | None]:
    """The patient's newest usable calibration's controller and version, or the shipped one (None)."""
    from control_core.calibration import Calibration

    row = calibrations.latest(db, patient_id, usable_only=True)
    if row is None:
        return None, None
    try:
        return Calibration.from_dict(dict(row.estimates)).controller(), row.version
    except (TypeError, ValueError):
        return None, None


@router.post("/{patient_id}/assessments", response_model=RunPublic, status_code=201)
def start_assessment(
    patient_id: PatientId,
    body: AssessmentStart,
    user: CurrentUser,
    db: SessionDep,
    clinical: ClinicalDep,
    engine: EngineDep,
    now: NowDep,
) -> RunPublic:
    """Assess this patient: start an assessment run (kind ``assessment``) on this station's engine (idle
    or armed). Follow it with ``GET /api/runs/{id}`` and send heartbeats while it runs (WDG-4), as for a
    session. Once it completes, the assessment appears in ``GET /api/patients/{id}/assessments``
    (``.../assessments/status`` says when it is being analysed, or why a stopped run gave none)."""
    from control_core.station_assessments import StationSettings, station_plan

    patient = get_patient(db, user, patient_id)
    try:
        given = body.settings.model_dump(exclude_none=True) if body.settings else {}
        settings = StationSettings.from_dict(given)
    except (TypeError, ValueError) as exc:
        raise Invalid("settings", str(exc)) from None
    try:
        plan = station_plan(
            body.kind, patient.theta_min_deg, patient.theta_max_deg, patient.speed_limit_deg_s, settings
        )
    except ValueError as exc:
        raise Invalid("patient_id", f"this patient's limits do not allow the assessment: {exc}") from None
    if engine is None:
        raise Conflict("station", "no engine runs in this server")
    require_recording(clinical, "an assessment")
    require_engine_free(engine)
    from backend.engine.commands import LoadPlan, Start

    controller, cal_version = _controller(db, patient.id)
    note = {**plan.to_note(), "calibration_version": cal_version}
    run = data.start_assessment_run(db, user, patient, clinical.station, note, now=now)
    db.commit()  # the run exists before the engine sees it: a crash now leaves it "interrupted"
    try:
        engine.submit(
            LoadPlan(str(run.id), plan.sequence, patient_limits(patient), controller_params=controller)
        )
        engine.submit(Start())
    except Exception as exc:  # noqa: BLE001 - refused by the engine: record it, answer 409
        refused = refused_by_engine(db, run, user.id, exc, "assessment")
        data.no_assessment(db, run, f"the engine refused the assessment ({exc}): no assessment was stored")
        db.commit()
        raise refused from None
    return run_public(run, engine)


@router.get("/{patient_id}/assessments", response_model=list[AssessmentPublic])
def list_assessments(
    patient_id: PatientId, user: CurrentUser, db: SessionDep, kind: KindQuery = None
) -> list[AssessmentPublic]:
    """The patient's assessments (of ``kind``, or every kind), newest first (every version is kept)."""
    return [assessment_public(r) for r in data.list_assessments(db, user, patient_id, kind)]


@router.get("/{patient_id}/assessments/latest", response_model=AssessmentPublic)
def latest_assessment(
    patient_id: PatientId, user: CurrentUser, db: SessionDep, kind: KindQuery = None
) -> AssessmentPublic:
    """The patient's newest assessment (of ``kind``), usable or not (404: none yet)."""
    return assessment_public(data.get_latest(db, user, patient_id, kind))


@router.get("/{patient_id}/assessments/status", response_model=AssessmentStatus)
def assessment_status(patient_id: PatientId, user: CurrentUser, db: SessionDep) -> AssessmentStatus:
    """The patient's assessments at a glance: the newest of each kind and the last run of each kind (and
    why it gave none)."""
    rows = data.list_assessments(db, user, patient_id)
    latest: dict[str, AssessmentPublic] = {}
    for r in rows:
        latest.setdefault(r.kind, assessment_public(r))
    last_runs = {}
    for kind, run in data.last_assessment_runs(db, patient_id).items():
        note: dict[str, Any] = run.calibration_note or {}
        answered = "stored" in note
        last_runs[kind] = AssessmentRunPublic(
            id=run.id,
            kind=kind,  # type: ignore[arg-type]
            status=run.status,
            started_at=run.started_at,
            ended_at=run.ended_at,
            analysing=run.status != "running" and not answered,
            stored=note.get("stored") if answered else None,
            version=note.get("version"),
            reason=note.get("reason"),
        )
    return AssessmentStatus(patient_id=patient_id, latest=latest, last_runs=last_runs)
