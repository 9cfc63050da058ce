"""The patient's screen: ``/api/runs/{run_id}/patient-link`` for the clinician, ``/api/patient-view/{token}``
(its state, its live stream, its pause request) for the page facing the patient (``backend.patient_screen``).

The token routes take no login and accept no clinician credential; a clinician's login never opens them
and a patient token never opens a clinician route. Their errors are the API's problem shape: 401 for a
token that is not one, 410 once the run has ended (with how it ended: ``session``), 429 when an address
sends many bad tokens. A pause request pauses the run at once (the set-point holds, as the clinician's
Pause): a patient who asks for a pause should not wait for the clinician to reach the button. Only the
clinician resumes; the clinician's live page shows the request.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from typing import TYPE_CHECKING, Annotated, Any, Literal

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from backend.api.deps import ClinicalDep, EngineDep, NowDep, SessionDep, id_path
from backend.api.errors import PROBLEM
from backend.api.schemas import Strict
from backend.auth import CurrentUser, client_address
from backend.patient_screen import LinkRefused, PatientLink, PatientLinks, first_name, refresh
from sessions_db import audit
from sessions_db import runs as data
from sessions_db.errors import Conflict
from sessions_db.models import Patient, PlanVersion, SessionRun

if TYPE_CHECKING:
    from backend.engine.contract import EngineHandle

router = APIRouter(tags=["patient screen"])
RunId = Annotated[int, id_path("session run id")]
PAGE_PATH = "/patient"
EXPIRES = "when the session ends"
VIEW_EVERY_S = 0.5  # the live stream's state messages
SAMPLE_HZ = 30.0  # the live stream's samples at most (the page draws a ball, not a plot)


# -- schemas ---------------------------------------------------------------------------------------------


class PatientLinkCreate(Strict):
    lang: Literal["en", "de"] | None = Field(
        None, description="the patient's page language (the clinic's); else the tablet browser's"
    )


class PatientLinkCreated(BaseModel):
    url: str = Field(description="the patient's page with its token (after #: never sent to a server)")
    expires: str = Field(EXPIRES, description="the link works while the session runs, and never after")
    qr_svg_data_uri: str = Field(
        description="the URL as a QR code, an SVG image as a data: URI (for an img), for a tablet's camera"
    )
    created_at: str = Field(description="UTC, ISO 8601")


class PauseRequestInfo(BaseModel):
    count: int = Field(description="pause requests the patient sent")
    last_at: str | None = Field(description="the last one, UTC ISO 8601")
    pending: bool = Field(description="asked and not yet answered by a resume")


class PatientLinkStatus(BaseModel):
    """The clinician's view of the run's patient screen link (``exists`` false: none was opened)."""

    exists: bool
    active: bool = Field(False, description="the link works now (the run is on)")
    created_at: str | None = None
    pause_requests: PauseRequestInfo | None = None


class PatientView(BaseModel):
    """What the patient's page shows. Angles in degrees; ``repetition`` and ``block`` count from 1."""

    ended: bool = False
    first_name: str = Field(description="the patient's first name, for the greeting")
    state: str = Field(description="armed | running | paused | stopping")
    angle_deg: float | None = Field(None, description="the arm's angle now")
    target_deg: float | None = Field(None, description="the set-point now")
    range_min_deg: float
    range_max_deg: float
    block: int | None = None
    blocks: int | None = None
    repetition: int | None = None
    repetitions: int | None = Field(None, description="repetitions of the current block")
    repetitions_total: int | None = None
    repetitions_done: int | None = None
    goal_deg: float | None = Field(None, description="this repetition's goal: the top of its range")
    goal_reached: bool = False
    stars: int = Field(0, description="repetitions whose goal was reached")
    accuracy: float | None = Field(None, description="how closely the last repetition followed (0-1)")
    accuracy_now: float | None = Field(None, description="the same, for the repetition under way")
    pause_requested: bool = Field(False, description="the patient asked for a pause, not answered yet")


class PauseRequestAccepted(BaseModel):
    accepted: bool = True
    paused: bool = Field(description="the run is paused now")
    state: str


def _problem_doc(description: str) -> dict[str, Any]:
    """An error answer documented as the API's problem (``Problem``, ``application/problem+json``)."""
    return {
        "description": description,
        "content": {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}},
    }


_TOKEN_ERRORS: dict[int | str, dict[str, Any]] = {
    401: _problem_doc("not a valid patient screen link"),
    410: _problem_doc(
        "the session has ended (or the link was replaced): the link expired. The problem carries the "
        "extension member session: {ended: true, how, estop}; how is completed | stopped | "
        "stopped_by_safety | aborted | interrupted, ending (not stored yet) or replaced (a newer link of "
        "the same run); estop: the session was ended by an e-stop",
    ),
    429: _problem_doc("too many invalid links from this address, or pause requests from this link"),
}


# -- helpers ---------------------------------------------------------------------------------------------


def _links(request: Request | WebSocket) -> PatientLinks:
    return request.app.state.clinical.patient_links


def _iso(t: Any) -> str | None:
    return None if t is None else t.isoformat().replace("+00:00", "Z")


def _snapshot(engine: EngineHandle | None) -> Any:
    if engine is None:
        return None
    try:
        return engine.snapshot()
    except Exception:  # noqa: BLE001 - an engine that cannot answer runs no session the link could show
        return None


def _ended(app: Any, link: PatientLink) -> dict[str, Any]:
    """How the link's run ended: the stored status (``ending`` until the writer has stored it)."""
    if link.replaced and link.ended is None:
        return {"ended": True, "how": "replaced", "estop": False}
    how = "ending"
    with app.state.clinical.db.read_session() as s:
        run = s.get(SessionRun, link.run_id)
        if run is not None and run.status != "running":
            how = run.status
            cause = (run.fault_record or {}).get("cause") if isinstance(run.fault_record, dict) else None
            if cause == "estop":
                link.ended = {**(link.ended or {}), "estop": True}
    return {"ended": True, "how": how, "estop": bool((link.ended or {}).get("estop"))}


def _refused(exc: LinkRefused, session: dict[str, Any] | None = None) -> JSONResponse:
    from backend.api.errors import problem

    headers = {"Retry-After": str(exc.retry_after_s)} if exc.status == 429 else None
    response = problem(exc.status, exc.detail, headers=headers)
    if session is not None:
        body = json.loads(bytes(response.body))
        body["session"] = session
        response = JSONResponse(status_code=exc.status, content=body, media_type=PROBLEM)
    return response


def _open(request: Request | WebSocket, token: str) -> tuple[PatientLink, Any]:
    """The live link of ``token`` (refreshed against the engine) and the engine's snapshot it was
    checked against, or :class:`LinkRefused`."""
    link = _links(request).lookup(token, client_address(request))  # type: ignore[arg-type]
    snap = None
    if not link.expired:
        snap = _snapshot(getattr(request.app.state, "engine", None))
        refresh(link, snap)
    if link.replaced:
        raise LinkRefused(410, "this patient screen link was replaced by a newer one", link)
    if link.ended is not None:
        raise LinkRefused(410, "this session has ended: the patient screen link no longer works", link)
    return link, snap


async def _open_or_answer(request: Request, token: str) -> tuple[PatientLink, Any] | JSONResponse:
    try:
        return _open(request, token)
    except LinkRefused as exc:
        if exc.status != 410 or exc.link is None:
            return _refused(exc)
        return _refused(exc, await run_in_threadpool(_ended, request.app, exc.link))


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def view_of(link: PatientLink, snapshot: Any) -> dict[str, Any]:
    sample = getattr(snapshot, "last_sample", None) or {}
    out: dict[str, Any] = {
        "ended": False,
        "first_name": link.first_name,
        "state": snapshot.state,
        "angle_deg": _finite(sample.get("theta_deg")),
        "target_deg": _finite(sample.get("theta_d_deg")),
        "range_min_deg": link.range_deg[0],
        "range_max_deg": link.range_deg[1],
        "pause_requested": link.pause_pending,
    }
    if link.tracker is not None:
        out.update(link.tracker.summary())
    return out


# -- the clinician's routes ------------------------------------------------------------------------------


def _qr_svg_data_uri(url: str) -> str:
    import segno

    return str(segno.make(url, error="m").svg_data_uri(scale=4, border=4, dark="#000", light="#fff"))


@router.post("/api/runs/{run_id}/patient-link", response_model=PatientLinkCreated, status_code=201)
def create_patient_link(
    run_id: RunId,
    request: Request,
    user: CurrentUser,
    db: SessionDep,
    clinical: ClinicalDep,
    engine: EngineDep,
    now: NowDep,
    body: PatientLinkCreate | None = None,
) -> PatientLinkCreated:
    """A link for the patient's screen of this running session (the clinician who may reach the run).

    The link carries no clinician credential; it works while the run is on this station's engine and
    expires when it ends. A new link replaces the run's previous one. Audited (``run.patient_link``)."""
    run = data.get_run(db, user, run_id)
    if run.status != "running":
        raise Conflict("run_id", f"session run {run_id} is {run.status}, not running")
    progress = engine.progress() if engine is not None else None
    if (
        progress is None
        or str(progress.run_id) != str(run.id)
        or progress.state not in ("armed", "running", "paused")
    ):
        raise Conflict("run_id", f"session run {run_id} is not running on this station's engine")
    patient = db.get(Patient, run.patient_id)
    assert patient is not None
    sequence = None
    version = db.get(PlanVersion, run.plan_version_id) if run.plan_version_id is not None else None
    if version is not None:
        from sessions_db.plans import build_sequence

        sequence = build_sequence(version.blocks)
    token, link = clinical.patient_links.create(
        run.id,
        created_by=user.id,
        now=now,
        first_name=first_name(patient.display_name),
        range_deg=(float(patient.theta_min_deg), float(patient.theta_max_deg)),
        sequence=sequence,
    )
    audit.record(
        db,
        actor_id=user.id,
        action="run.patient_link",
        entity="session_run",
        entity_id=run.id,
        new={},
        at=now,
    )
    db.commit()
    lang = f"?lang={body.lang}" if body is not None and body.lang else ""
    url = f"{str(request.base_url).rstrip('/')}{PAGE_PATH}{lang}#{token}"
    return PatientLinkCreated(
        url=url, expires=EXPIRES, qr_svg_data_uri=_qr_svg_data_uri(url), created_at=_iso(now) or ""
    )


@router.get("/api/runs/{run_id}/patient-link", response_model=PatientLinkStatus)
def patient_link_status(
    run_id: RunId, user: CurrentUser, db: SessionDep, clinical: ClinicalDep, engine: EngineDep
) -> PatientLinkStatus:
    """Whether the run has a patient screen link, whether it works, and the patient's pause requests."""
    run = data.get_run(db, user, run_id)
    link = clinical.patient_links.for_run(run.id)
    if link is None:
        return PatientLinkStatus(exists=False, active=False)
    if not link.expired:
        refresh(link, _snapshot(engine))
    return PatientLinkStatus(
        exists=True,
        active=not link.expired,
        created_at=_iso(link.created_at),
        pause_requests=PauseRequestInfo(
            count=link.pause_requests, last_at=_iso(link.last_pause_request_at), pending=link.pause_pending
        ),
    )


# -- the patient's routes --------------------------------------------------------------------------------


@router.get("/api/patient-view/{token}", response_model=PatientView, responses=_TOKEN_ERRORS)
async def patient_view(token: str, request: Request) -> Any:
    """The patient's page: target, angle, repetition and its goal, stars, accuracy, state, E-STOP."""
    opened = await _open_or_answer(request, token)
    if isinstance(opened, JSONResponse):
        return opened
    return JSONResponse(view_of(*opened))


@router.post(
    "/api/patient-view/{token}/pause-request",
    response_model=PauseRequestAccepted,
    status_code=202,
    responses=_TOKEN_ERRORS,
)
async def pause_request(token: str, request: Request) -> Any:
    """The patient asks for a pause: a running session pauses at once (the set-point holds); the
    clinician's live page shows the request and only the clinician resumes. Audited
    (``run.patient_pause_request``)."""
    from backend.engine import EngineBusy
    from backend.engine.commands import Pause

    opened = await _open_or_answer(request, token)
    if isinstance(opened, JSONResponse):
        return opened
    link = opened[0]
    ok, wait = _links(request).pause_allowed(link)
    if not ok:
        return _refused(
            LinkRefused(
                429, f"many pause requests: the therapist has been told; wait {wait} s", retry_after_s=wait
            )
        )
    engine = request.app.state.engine
    state = engine.progress().state
    paused = state == "paused"
    if state == "running":
        try:
            engine.submit(Pause())
            paused = True
        except (EngineBusy, ValueError):
            paused = False
    clinical = request.app.state.clinical
    now = clinical.clock()
    link.pause_requests += 1
    link.last_pause_request_at = now
    link.pause_pending = True
    link.seen_paused = state == "paused"  # a resume from now on answers the request

    def record() -> None:
        with clinical.db.transaction() as s:
            audit.record(
                s,
                actor_id=None,
                action="run.patient_pause_request",
                entity="session_run",
                entity_id=link.run_id,
                new={"via": "patient-screen", "engine_state": state, "paused": paused},
                at=now,
            )

    await run_in_threadpool(record)
    return JSONResponse(
        status_code=202, content={"accepted": True, "paused": paused, "state": "paused" if paused else state}
    )


@router.websocket("/api/patient-view/{token}/live")
async def patient_live(ws: WebSocket, token: str) -> None:
    """The patient's page live: ``{"type": "samples", "samples": [{t_s, theta_deg, theta_d_deg, state}]}``
    at most 30 a second, ``{"type": "view", ...PatientView}`` every 0.5 s, and when the run ends
    ``{"type": "ended", "ended": true, "how", "estop"}`` before the stream closes (code 4410). Nothing sent to it is
    read as a command: the page's only request, the pause, is ``POST .../pause-request``."""
    from backend.api.engine import origin_allowed

    if not origin_allowed(ws.headers.get("origin"), ws.headers.get("host")):
        await ws.close(code=1008, reason="origin not allowed")
        return
    try:
        link = _open(ws, token)[0]
    except LinkRefused as exc:
        await ws.close(code=4000 + exc.status, reason="session ended" if exc.status == 410 else "not valid")
        return
    engine = ws.app.state.engine
    await ws.accept()
    sub = engine.live.subscribe(maxlen=64, loop=asyncio.get_running_loop())
    drain = asyncio.create_task(_drain(ws))
    run_key = str(link.run_id)
    last_sent = -math.inf
    next_view = 0.0
    try:
        while not drain.done():
            batch = await sub.next_batch(timeout=VIEW_EVERY_S)
            mine = [s for s in batch if s.get("run_id") == run_key]
            if mine and link.tracker is not None:
                link.tracker.feed(mine)
            out = []
            for s in mine:
                t = s.get("t_s")
                if isinstance(t, int | float) and t >= last_sent + 1.0 / SAMPLE_HZ:
                    last_sent = t
                    out.append({k: s.get(k) for k in ("t_s", "theta_deg", "theta_d_deg", "state")})
            if out:
                await ws.send_text(json.dumps({"type": "samples", "samples": out}, allow_nan=False))
            if time.monotonic() >= next_view:
                next_view = time.monotonic() + VIEW_EVERY_S
                snap = _snapshot(engine)
                refresh(link, snap)
                if link.expired:
                    ended = await run_in_threadpool(_ended, ws.app, link)
                    await ws.send_text(json.dumps({"type": "ended", **ended}))
                    await ws.close(code=4410, reason="session ended")
                    return
                await ws.send_text(json.dumps({"type": "view", **view_of(link, snap)}, allow_nan=False))
    except (WebSocketDisconnect, RuntimeError, ValueError):
        pass
    finally:
        sub.close()
        drain.cancel()
        with contextlib.suppress(BaseException):
            await drain


async def _drain(ws: WebSocket) -> None:
    """Read (and drop) what the page sends, to notice when it goes."""
    while True:
        try:
            await ws.receive_text()
        except (WebSocketDisconnect, RuntimeError):
            return
