"""``/api/patients/{id}/progress``: the progress report as JSON, CSV or printable HTML."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter
from fastapi.responses import HTMLResponse, Response

from backend import reports
from backend.api.deps import NowDep, SessionDep, id_path
from backend.api.schemas import ProgressReport
from backend.auth import CurrentUser
from sessions_db.patients import get_patient

router = APIRouter(prefix="/api/patients", tags=["progress"])
#: The printable report is self-contained (inline styles and SVG): it may load nothing, run nothing, be
#: framed by nothing and submit nowhere.
REPORT_CSP = (
    "default-src 'none'; style-src 'unsafe-inline'; img-src data:; base-uri 'none'; "
    "form-action 'none'; frame-ancestors 'none'"
)
PatientId = Annotated[int, id_path("patient id")]


@router.get("/{patient_id}/progress", response_model=ProgressReport)
def progress_json(patient_id: PatientId, user: CurrentUser, db: SessionDep, now: NowDep) -> dict[str, Any]:
    """Range over sessions, error and assistance trends, adherence and safety events."""
    return reports.progress(db, get_patient(db, user, patient_id), now)


@router.get(
    "/{patient_id}/progress.csv",
    response_class=Response,
    responses={
        200: {"description": "one row per session", "content": {"text/csv": {"schema": {"type": "string"}}}}
    },
)
def progress_csv(patient_id: PatientId, user: CurrentUser, db: SessionDep, now: NowDep) -> Response:
    p = get_patient(db, user, patient_id)
    return Response(
        reports.to_csv(reports.progress(db, p, now)),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="progress-{p.code}.csv"'},
    )


@router.get("/{patient_id}/progress.html", response_class=HTMLResponse)
def progress_html(patient_id: PatientId, user: CurrentUser, db: SessionDep, now: NowDep) -> HTMLResponse:
    p = get_patient(db, user, patient_id)
    return HTMLResponse(
        reports.to_html(reports.progress(db, p, now), p.display_name),
        headers={"Content-Security-Policy": REPORT_CSP},
    )
