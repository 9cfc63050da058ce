"""``/api/patients/{id}/calibrations``: calibrate the arm for a patient on this station, and its versions.

``POST`` starts a calibration run (about 30 s of gentle motion inside the patient's allowed range, below
their speed cap) on the engine like a session: the engine must be idle or armed, the same supervising
heartbeats and safety checks apply, no plan or booking is needed. When the run completes, the calibrator
(backend/calibrator.py) estimates it off the loop and stores the patient's next version; the patient's
later sessions then use the newest usable one's controller (backend/api/runs.py).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter

from backend.api.deps import ClinicalDep, EngineDep, NowDep, SessionDep, id_path
from backend.api.runs import (
    patient_limits,
    refused_by_engine,
    require_engine_free,
    require_recording,
    run_public,
)
from backend.api.schemas import (
    CalibrationPublic,
    CalibrationRunPublic,
    CalibrationStatus,
    CalibrationWarning,
    RunPublic,
)
from backend.auth import CurrentUser
from sessions_db import calibrations as data
from sessions_db.errors import Conflict, Invalid
from sessions_db.models import Calibration as CalibrationRow
from sessions_db.patients import get_patient

router = APIRouter(prefix="/api/patients", tags=["calibrations"])
PatientId = Annotated[int, id_path("patient id")]


def calibration_public(row: CalibrationRow) -> CalibrationPublic:
    from control_core.calibration import Calibration

    try:
        summary = Calibration.from_dict(dict(row.estimates)).summary()
    except (TypeError, ValueError) as exc:
        summary = {"quality": f"the stored estimates cannot be read ({exc})"}
    return CalibrationPublic(
        id=row.id,
        patient_id=row.patient_id,
        version=row.version,
        station=row.station,
        run_id=row.run_id,
        created_by=row.created_by,
        created_at=row.created_at,
        usable=row.usable,
        reason=row.reason,
        estimates=dict(row.estimates),
        summary=summary,
    )


@router.post("/{patient_id}/calibrations", response_model=RunPublic, status_code=201)
def start_calibration(
    patient_id: PatientId,
    user: CurrentUser,
    db: SessionDep,
    clinical: ClinicalDep,
    engine: EngineDep,
    now: NowDep,
) -> RunPublic:
    """Calibrate the arm for this patient: start a calibration run on this station's engine (idle or
    armed). The answer is the run (kind ``calibration``); follow it with ``GET /api/runs/{id}`` and send
    heartbeats while it runs (WDG-4), as for a session. Once it completes, the calibration appears in
    ``GET /api/patients/{id}/calibrations`` (``.../calibrations/status`` says when it is being estimated,
    or why a stopped run gave none)."""
    patient = get_patient(db, user, patient_id)
    if engine is None:
        raise Conflict("station", "no engine runs in this server")
    require_recording(clinical, "a calibration")
    require_engine_free(engine)
    from control_core.calibration import station_calibration

    try:
        sequence, controller = station_calibration(
            patient.theta_min_deg, patient.theta_max_deg, patient.speed_limit_deg_s
        )
    except ValueError as exc:
        raise Invalid("patient_id", f"this patient's limits do not allow a calibration: {exc}") from None
    from backend.engine.commands import LoadPlan, Start

    limits = patient_limits(patient)
    run = data.start_calibration_run(db, user, patient, clinical.station, now=now)
    db.commit()  # the run exists before the engine sees it: a crash now leaves it "interrupted"
    try:
        engine.submit(LoadPlan(str(run.id), sequence, limits, controller_params=controller))
        engine.submit(Start())
    except Exception as exc:  # noqa: BLE001 - refused by the engine: record it, answer 409
        refused = refused_by_engine(db, run, user.id, exc, "calibration")
        data.no_calibration(db, run, f"the engine refused the calibration ({exc}): no calibration was stored")
        db.commit()
        raise refused from None
    return run_public(run, engine)


@router.get("/{patient_id}/calibrations", response_model=list[CalibrationPublic])
def list_calibrations(patient_id: PatientId, user: CurrentUser, db: SessionDep) -> list[CalibrationPublic]:
    """The patient's calibrations, newest first (every version is kept)."""
    return [calibration_public(r) for r in data.list_calibrations(db, user, patient_id)]


@router.get("/{patient_id}/calibrations/latest", response_model=CalibrationPublic)
def latest_calibration(patient_id: PatientId, user: CurrentUser, db: SessionDep) -> CalibrationPublic:
    """The patient's newest calibration, usable or not (404: none yet)."""
    return calibration_public(data.get_latest(db, user, patient_id))


@router.get("/{patient_id}/calibrations/status", response_model=CalibrationStatus)
def calibration_status(patient_id: PatientId, user: CurrentUser, db: SessionDep) -> CalibrationStatus:
    """The patient's calibration at a glance: the newest, the one in use, the last calibration run (and
    why it gave none), and the warning of a later session that no longer matched it."""
    get_patient(db, user, patient_id)
    newest = data.latest(db, patient_id)
    in_use = data.latest(db, patient_id, usable_only=True)
    last = data.last_calibration_run(db, patient_id)
    last_run = None
    if last is not None:
        note: dict[str, Any] = last.calibration_note or {}
        last_run = CalibrationRunPublic(
            id=last.id,
            status=last.status,
            started_at=last.started_at,
            ended_at=last.ended_at,
            estimating=last.status != "running" and not note,
            stored=note.get("stored") if note else None,
            version=note.get("version"),
            reason=note.get("reason"),
        )
    warned = data.current_warning(db, patient_id)
    warning = None
    if warned is not None:
        run, message = warned
        warning = CalibrationWarning(run_id=run.id, at=run.ended_at, message=message)
    return CalibrationStatus(
        patient_id=patient_id,
        latest=calibration_public(newest) if newest else None,
        in_use=calibration_public(in_use) if in_use else None,
        last_run=last_run,
        warning=warning,
    )
