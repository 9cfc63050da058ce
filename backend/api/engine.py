"""Live-engine endpoints: ``GET /api/engine``, stops, re-arm, heartbeat, a demo run on the simulated arm,
and the live stream ``WS /api/live``.

Bad input answers 4xx naming the field (422), a command the engine's state does not allow answers 409,
an engine that is not taking commands 503; never a 500.

Who may command the engine: with the clinical layer, a logged-in clinician (401 otherwise; cookie
sessions echo the CSRF token) for heartbeat, pause, resume, re-arm, demo runs and statistics. Stops and
e-stops are never refused for want of a login — a stop is always safe and must always get through
(STOP-1) — but they, and re-arms, are audited with whoever sent them (LOG-2). Engine-only apps
(``clinical=False``: tests, benchmarks, ``rehab serve --no-clinical``) have no users.

An e-stop is never refused for its body either: ``POST /api/engine/estop`` documents ``{"source": one of
ESTOP_SOURCES}`` in the OpenAPI but reads its body itself, leniently (:func:`estop_source`), so a missing,
unknown, mistyped or unreadable source still stops the arm, as ``other``, with what was sent recorded
(truncated) in the audit row and the answer.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import inspect
import json
import math
import time
from typing import TYPE_CHECKING, Any, Literal, get_args
from urllib.parse import urlsplit

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.datastructures import State

if TYPE_CHECKING:
    from backend.engine.commands import Command
    from backend.engine.contract import EngineHandle

from backend.api.schemas import Angle, Blocks, Strict

router = APIRouter(prefix="/api", tags=["engine"])

MAX_RUN_ID = 64


def _engine(request: Request) -> EngineHandle:
    engine = getattr(request.app.state, "engine", None)
    if engine is None:
        raise HTTPException(
            503, detail=[{"loc": ["engine"], "msg": "no engine runs in this server", "type": "unavailable"}]
        )
    return engine


def _err(status: int, field: str, msg: str, typ: str = "value_error") -> JSONResponse:
    from backend.api.errors import field_error

    return field_error(status, ["body", field], msg, typ)


_PLAIN = (str, int, bool, type(None))


def _jsonable(v: Any) -> Any:
    # Most values of a snapshot are plain; they are tested first (this runs for every GET /api/engine).
    if type(v) in _PLAIN:
        return v
    if type(v) is float:
        return v if math.isfinite(v) else None
    names = _field_names(type(v))  # type: ignore[arg-type]  # a class is hashable; typeshed's Hashable says no
    if names is not None:
        return {name: _jsonable(getattr(v, name)) for name in names}
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


@functools.cache
def _field_names(cls: type) -> tuple[str, ...] | None:
    """A dataclass's field names (None for any other class), looked up once per class."""
    return tuple(f.name for f in dataclasses.fields(cls)) if dataclasses.is_dataclass(cls) else None


_CACHE_S = 0.001  # GET /api/engine under load: one snapshot per millisecond (one loop period) at most


def snapshot_json(engine: EngineHandle, cache: State) -> dict[str, Any]:
    """``engine.snapshot()`` as JSON; the last one is kept in ``cache`` (the app's state) for ``_CACHE_S``."""
    now = time.monotonic()
    cached = getattr(cache, "engine_snapshot", None)
    if cached is not None and cached[0] is engine and now - cached[1] < _CACHE_S:
        return cached[2]
    out = _jsonable(engine.snapshot())
    cache.engine_snapshot = (engine, now, out)
    return out


async def engine_operator(request: Request) -> Any:
    """The logged-in clinician commanding the engine (401/403 from the auth rules), or None in an
    engine-only app."""
    clinical = getattr(request.app.state, "clinical", None)
    if clinical is None:
        return None
    from backend.auth import get_auth

    return (await get_auth(request)).user


async def stop_sender(request: Request) -> Any:
    """Like :func:`engine_operator`, but a stop is never refused: an unauthenticated stop is taken and
    audited as such."""
    try:
        return await engine_operator(request)
    except HTTPException:
        return None


Operator = Depends(engine_operator)


async def _audit(request: Request, action: str, user: Any, detail: dict[str, Any]) -> None:
    """LOG-2, after the command is queued (the audit write never delays a stop)."""
    if getattr(request.app.state, "clinical", None) is None:
        return
    from backend.api.clinical import audit_engine_command

    detail = {**detail, "authenticated": user is not None}
    await run_in_threadpool(
        audit_engine_command, request.app, action, actor_id=getattr(user, "id", None), detail=detail
    )


def _submit(engine: EngineHandle, cmd: Command) -> None:
    from backend.engine import EngineBusy

    try:
        engine.submit(cmd)
    except EngineBusy as exc:
        raise HTTPException(503, detail=[{"loc": ["engine"], "msg": str(exc), "type": "busy"}]) from None


# -- schemas ---------------------------------------------------------------------------------------------


class LimitsIn(Strict):
    theta_min_deg: float = Field(0.0, ge=-30.0, le=150.0)
    theta_max_deg: float = Field(40.0, ge=-30.0, le=150.0)
    speed_limit_deg_s: float = Field(200.0, ge=1.0, le=600.0)
    p_max_bar: float = Field(6.0, ge=0.0, le=6.0)
    tracking_error_max_deg: float = Field(10.0, ge=0.5, le=45.0)


class DemoPlanIn(Strict):
    """A plan in wire form (``Sequence.to_dict``): its blocks are typed and counted (at most 100, each
    list in them bounded) before any block is built."""

    blocks: Blocks
    start_deg: Angle | None = None


class DemoRunIn(Strict):
    """A plan on the simulated arm: a paper preset by name, or a plan in the wire format (``Sequence.to_dict``)."""

    preset: str | None = Field(
        None, max_length=64, description="a name from control_core.trajectories.paper_trajectories()"
    )
    plan: DemoPlanIn | None = Field(
        None, description="a Sequence in wire form: {'blocks': [...], 'start_deg': ...}"
    )
    limits: LimitsIn = Field(default_factory=lambda: LimitsIn.model_validate({}))
    run_id: str | None = Field(None, min_length=1, max_length=MAX_RUN_ID, pattern=r"^[A-Za-z0-9_.:\-]+$")


#: Who sends an e-stop: the engine's ``ESTOP_SOURCES`` (``backend.engine.layout``; a test keeps them equal).
EStopSource = Literal["api", "dashboard", "hardware", "viewer", "test", "other"]
ESTOP_SOURCE_NAMES: tuple[str, ...] = get_args(EStopSource)
ESTOP_BODY_MAX = 1024  # bytes of an e-stop body that are read for its source; a longer body is not parsed
GIVEN_MAX = 32  # characters of an unknown source kept in the audit row and the answer


class EStopIn(BaseModel):
    """``POST /api/engine/estop``: never refused (STOP-1). A missing body or field is ``api``; anything else
    than one of the listed sources (another string, a number, a body that is not a JSON object or longer
    than 1 KiB) still e-stops, recorded as ``other`` with what was sent (``source_given``)."""

    model_config = ConfigDict(extra="forbid")
    source: EStopSource = Field("api", description="who sends the e-stop")


class EStopAccepted(BaseModel):
    accepted: bool = True
    command: str
    submitted_ns: int = Field(description="CLOCK_MONOTONIC time the command was queued [ns]")
    source: EStopSource = Field(description="the source the engine and the audit record")
    source_given: str | None = Field(
        None, description="what was sent instead of a listed source (truncated to 32 characters), else null"
    )


def _given(value: Any) -> str:
    """A printable, truncated copy of a value that was sent instead of a listed source (audit, answer)."""
    text = value if isinstance(value, str) else json.dumps(value, allow_nan=True, default=str)
    text = "".join(c if c.isprintable() else "?" for c in text)
    return text if len(text) <= GIVEN_MAX else text[: GIVEN_MAX - 1] + "…"


def estop_source(raw: bytes | None, default: str = "api") -> tuple[str, str | None]:
    """(source for the engine, what was sent instead of a listed source or None) from an e-stop body.

    Never raises: an e-stop is never refused for its body (STOP-1). ``raw`` None: longer than
    ``ESTOP_BODY_MAX``."""
    return lenient_field(raw, "source", ESTOP_SOURCE_NAMES, default)


def request_estop(engine: EngineHandle, source: str) -> int:
    """Every e-stop path's one call: the engine's :meth:`~backend.engine.engine.Engine.request_estop`, the
    only writer of the e-stop request; its CLOCK_MONOTONIC time [ns]. ``EngineBusy`` when no loop runs."""
    return int(engine.request_estop(source))


def stop_reason(raw: bytes | None) -> tuple[str, str | None]:
    """:func:`estop_source` for a stop's ``reason`` (the e-stop port's ``POST /api/engine/stop``): a missing
    reason is ``clinician``, as on the API route; anything else than a listed one stops as ``other``."""
    from backend.engine.layout import STOP_REASONS

    return lenient_field(raw, "reason", STOP_REASONS, "clinician")


def lenient_field(
    raw: bytes | None, key: str, names: tuple[str, ...], default: str
) -> tuple[str, str | None]:
    """(the body's ``key`` if it is one of ``names``, else ``other``; what was sent instead, or None).
    Never raises."""
    if raw is None:
        return "other", f"<body over {ESTOP_BODY_MAX} bytes>"
    if not raw.strip():
        return default, None
    try:
        msg = json.loads(raw)
    except (ValueError, RecursionError):
        return "other", "<not JSON>"
    return field_of(msg, key, names, default)


def estop_detail(source: str, given: str | None, **extra: Any) -> dict[str, Any]:
    """The audit detail of an e-stop (LOG-2): its source, what was sent instead of a listed one, ``extra``."""
    return _detail("source", source, given, extra)


def stop_detail(reason: str, given: str | None, **extra: Any) -> dict[str, Any]:
    """:func:`estop_detail` for a stop and its reason (the API route's detail, plus what was sent)."""
    return _detail("reason", reason, given, extra)


def _detail(key: str, value: str, given: str | None, extra: dict[str, Any]) -> dict[str, Any]:
    detail: dict[str, Any] = {key: value, **extra}
    if given is not None:
        detail[f"{key}_given"] = given
    return detail


def source_of(msg: Any, default: str) -> tuple[str, str | None]:
    """:func:`estop_source` of a parsed message (the WebSocket's ``{"type": "estop", "source"?}`` too)."""
    return field_of(msg, "source", ESTOP_SOURCE_NAMES, default)


def field_of(msg: Any, key: str, names: tuple[str, ...], default: str) -> tuple[str, str | None]:
    """:func:`lenient_field` of a parsed message."""
    if not isinstance(msg, dict):
        return "other", "<not a JSON object>"
    if msg.get(key) is None:
        return default, None
    value = msg[key]
    if isinstance(value, str) and value in names:
        return value, None
    return "other", _given(value)


async def _estop_body(request: Request) -> bytes | None:
    """The body, at most ``ESTOP_BODY_MAX`` bytes (None past that: the rest is not read)."""
    buf = b""
    try:
        async for chunk in request.stream():
            buf += chunk
            if len(buf) > ESTOP_BODY_MAX:
                return None
    except Exception:  # noqa: BLE001 - a broken upload still e-stops (the source is then unknown)
        return None
    return buf


class StopIn(Strict):
    reason: str = Field("clinician", max_length=16)


class RearmIn(Strict):
    user: str | None = Field(
        None,
        min_length=1,
        max_length=128,
        description="engine-only apps: who re-arms; with the clinical layer the logged-in clinician is recorded",
    )


class Accepted(BaseModel):
    accepted: bool = True
    command: str
    submitted_ns: int = Field(description="CLOCK_MONOTONIC time the command was queued [ns]")


def _accepted(name: str, t_ns: int) -> dict[str, Any]:
    return {"accepted": True, "command": name, "submitted_ns": t_ns}


def estop_accepted(t_ns: int, source: str, given: str | None) -> dict[str, Any]:
    """The answer to an e-stop (``EStopAccepted``), on the API port and on the e-stop port."""
    return {**_accepted("estop", t_ns), "source": source, "source_given": given}


def stop_accepted(t_ns: int, reason: str, given: str | None) -> dict[str, Any]:
    """The stop port's answer to a stop: :func:`estop_accepted`'s, with the reason."""
    return {**_accepted("stop", t_ns), "reason": reason, "reason_given": given}


# -- routes ----------------------------------------------------------------------------------------------


class EngineStatePublic(BaseModel):
    """``GET /api/engine``: the engine's snapshot (documented fields; the snapshot carries more, for
    diagnostics: timing, loop, trip, alarms, viewer, stop port, storage)."""

    model_config = ConfigDict(extra="allow")
    state: str = Field(description="idle | armed | running | paused | stopping | fault")
    run_id: str | None = Field(None, description="the engine's run: a session run's id, or a demo run's name")
    t_s: float | None = Field(None, description="engine time of the run [s]")
    storage: dict[str, Any] | None = Field(
        None, description="the clinical record's storage (see GET /api/health): ok false is an alarm"
    )


class DemoRunAccepted(BaseModel):
    accepted: bool = True
    run_id: str
    duration_s: float = Field(description="the plan's duration [s]")


@router.get(
    "/engine",
    response_model=None,
    responses={200: {"model": EngineStatePublic, "description": "the engine's state"}},
)
async def get_engine(request: Request, user: Any = Operator) -> JSONResponse:
    """State, arm, rate, loop mode (and whether real-time priority was granted), timing, trip, alarms.

    With the clinical layer: for a logged-in clinician (the live run, angle and pressures are patient data)."""
    out = dict(snapshot_json(_engine(request), request.app.state))
    view = getattr(request.app.state, "viewer", None)
    out["viewer"] = (
        {"host": view.host, "port": view.port, "frames": view.frames, "unchanged": view.unchanged}
        if view is not None
        else None
    )
    stop_port = getattr(request.app.state, "stop_port", None)
    out["stop_port"] = stop_port.describe() if stop_port is not None else None
    clinical = getattr(request.app.state, "clinical", None)
    if clinical is not None:  # storage trouble is an alarm the therapist sees beside the engine's
        from backend.api.health import storage_health

        out["storage"] = storage_health(clinical).model_dump()
    return JSONResponse(out)  # already JSON-safe (snapshot_json): no second conversion on this hot read


_ESTOP_BODY_DOC = {
    "requestBody": {
        "required": False,
        "description": inspect.cleandoc(EStopIn.__doc__ or ""),
        "content": {"application/json": {"schema": EStopIn.model_json_schema()}},
    }
}


@router.post("/engine/estop", status_code=202, response_model=EStopAccepted, openapi_extra=_ESTOP_BODY_DOC)
async def estop(request: Request) -> Any:
    """Emergency stop (any state): vents within 2 periods of reaching the loop and latches a fault.

    Never refused (STOP-1): the body is read here, leniently, not validated before the stop (see
    ``EStopIn``); an unknown source stops as ``other`` and is audited with what was sent (LOG-2).
    The command is queued before the sender is looked up: a login-cache miss (a database read in the
    threadpool) must not delay a stop."""
    from backend.engine import EngineBusy

    engine = _engine(request)
    raw = await _estop_body(request)
    source, given = estop_source(raw)
    try:
        t = request_estop(engine, source)
    except EngineBusy as exc:
        raise HTTPException(503, detail=[{"loc": ["engine"], "msg": str(exc), "type": "busy"}]) from None
    sender = await stop_sender(request)
    await _audit(request, "estop", sender, estop_detail(source, given))
    return estop_accepted(t, source, given)


@router.post("/engine/stop", status_code=202, response_model=Accepted)
async def stop(request: Request, body: StopIn | None = None) -> Any:
    """Stop the current run (vents; the run ends as ``stopped``); queued before the sender is looked up."""
    from backend.engine.commands import Stop

    engine = _engine(request)
    try:
        cmd = Stop(body.reason if body else "clinician")
    except ValueError as exc:
        return _err(422, "reason", str(exc))
    t = time.monotonic_ns()
    _submit(engine, cmd)
    await _audit(request, "stop", await stop_sender(request), {"reason": cmd.reason})
    return _accepted("stop", t)


@router.post("/engine/rearm", status_code=202, response_model=Accepted)
async def rearm(request: Request, body: RearmIn | None = None, user: Any = Operator) -> Any:
    """Clear a latched fault (the arm stays vented; motion needs a new plan and a new start, STOP-3)."""
    from backend.engine.commands import Rearm

    engine = _engine(request)
    who = user.username if user is not None else (body.user if body is not None else None)
    if who is None:
        return _err(422, "user", "say who re-arms (STOP-3: an explicit, logged clinician re-arm)")
    state = engine.progress().state
    if state != "fault":
        return _err(409, "state", f"the engine is {state}: only a fault is re-armed", "conflict")
    t = time.monotonic_ns()
    _submit(engine, Rearm(who))
    await _audit(request, "rearm", user, {"user": who})
    return _accepted("rearm", t)


@router.post("/engine/heartbeat", status_code=202, response_model=Accepted)
async def heartbeat(request: Request, user: Any = Operator) -> Any:
    """The supervising dashboard is alive (WDG-4: a running session stops when these stop).

    Audited once per clinician and run (``engine.supervise``: who supervised which run), not each beat."""
    from backend.engine.commands import Heartbeat

    engine = _engine(request)
    t = time.monotonic_ns()
    _submit(engine, Heartbeat())
    if user is not None:
        run_id = getattr(engine.progress(), "run_id", None)
        seen = getattr(request.app.state, "supervisors", None)
        if seen is None:
            seen = request.app.state.supervisors = set()
        if run_id is not None and (user.id, str(run_id)) not in seen:
            if len(seen) >= 1024:
                seen.clear()
            seen.add((user.id, str(run_id)))
            await _audit(request, "supervise", user, {"run_id": str(run_id)})
    return _accepted("heartbeat", t)


def _run_owner(request: Request, run_id: Any) -> int | None:
    """Who started the engine's run: the clinical run's ``started_by``, or the demo run's sender."""
    owners = getattr(request.app.state, "demo_run_owners", {})
    if run_id in owners:
        return owners[run_id]
    clinical = getattr(request.app.state, "clinical", None)
    try:
        rid = int(run_id)
    except (TypeError, ValueError):
        return None
    if clinical is None or not 1 <= rid <= 2**31 - 1:
        return None
    from sessions_db.models import SessionRun

    with clinical.db.read_session() as s:
        run = s.get(SessionRun, rid)
        return run.started_by if run is not None else None


async def _refuse_unless_owner(request: Request, engine: Any, user: Any) -> JSONResponse | None:
    """403 unless ``user`` started the running session or is an admin (engine-only apps: no users)."""
    if user is None or user.role == "admin":
        return None
    owner = await run_in_threadpool(_run_owner, request, engine.progress().run_id)
    if owner is not None and owner != user.id:
        return _err(
            403,
            "run",
            "only the clinician who started this session, or an admin, pauses or resumes it",
            "forbidden",
        )
    return None


@router.post("/engine/pause", status_code=202, response_model=Accepted)
async def pause(request: Request, user: Any = Operator) -> Any:
    """Pause the running session (the clinician who started it, or an admin; audited, LOG-2)."""
    from backend.engine.commands import Pause

    engine = _engine(request)
    progress = engine.progress()
    if progress.state != "running":
        return _err(409, "state", "only a running session is paused", "conflict")
    refused = await _refuse_unless_owner(request, engine, user)
    if refused is not None:
        return refused
    t = time.monotonic_ns()
    _submit(engine, Pause())
    await _audit(request, "pause", user, {"run_id": str(progress.run_id)})
    return _accepted("pause", t)


@router.post("/engine/resume", status_code=202, response_model=Accepted)
async def resume(request: Request, user: Any = Operator) -> Any:
    """Resume the paused session (the clinician who started it, or an admin; audited, LOG-2)."""
    from backend.engine.commands import Resume

    engine = _engine(request)
    progress = engine.progress()
    if progress.state != "paused":
        return _err(409, "state", "only a paused session is resumed", "conflict")
    refused = await _refuse_unless_owner(request, engine, user)
    if refused is not None:
        return refused
    t = time.monotonic_ns()
    _submit(engine, Resume())
    await _audit(request, "resume", user, {"run_id": str(progress.run_id)})
    return _accepted("resume", t)


@router.post("/engine/reset-stats", status_code=202, response_model=Accepted)
async def reset_stats(request: Request, user: Any = Operator) -> Any:
    """Restart the live timing statistics at the next period boundary (benchmarks, diagnostics)."""
    from backend.engine.commands import ResetStats

    t = time.monotonic_ns()
    _submit(_engine(request), ResetStats())
    return _accepted("reset_stats", t)


@router.get("/engine/presets", response_model=dict[str, DemoPlanIn], response_model_exclude_none=True)
def presets(user: Any = Operator) -> dict[str, Any]:
    from control_core.trajectories import paper_trajectories

    return {name: seq.to_dict() for name, seq in paper_trajectories().items()}


@router.post("/engine/demo-run", status_code=202, response_model=DemoRunAccepted)
def demo_run(request: Request, body: DemoRunIn, user: Any = Operator) -> Any:
    """Start a plan on the simulated arm (usable without the clinical API): a preset or a wire-form plan."""
    from backend.engine import PatientLimits
    from backend.engine.commands import LoadPlan, Start
    from control_core.trajectories import paper_trajectories, sequence_from_dict

    engine = _engine(request)
    if engine.arm_name != "sim":
        return _err(
            409, "arm", f"demo runs use the simulated arm; this engine drives {engine.arm_name!r}", "conflict"
        )
    if (body.preset is None) == (body.plan is None):
        return _err(422, "plan", "give exactly one of 'preset' and 'plan'")
    if body.preset is not None:
        named = paper_trajectories()
        if body.preset not in named:
            return _err(422, "preset", f"unknown preset {body.preset!r}; known: {', '.join(sorted(named))}")
        seq = named[body.preset]
    else:
        try:
            assert body.plan is not None  # DemoRunIn requires a preset or a plan
            seq = sequence_from_dict(body.plan.model_dump(exclude_none=True))
        except (ValueError, TypeError) as exc:
            return _err(422, "plan", str(exc))
    try:
        limits = PatientLimits(**body.limits.model_dump())
    except ValueError as exc:
        return _err(422, "limits", str(exc))
    state = engine.progress().state
    if state not in ("idle", "armed"):
        return _err(409, "state", f"the engine is {state}: stop or re-arm it first", "conflict")
    run_id = body.run_id or f"demo-{time.strftime('%Y%m%dT%H%M%S')}-{time.monotonic_ns() % 10_000:04d}"
    try:
        _submit(engine, LoadPlan(run_id, seq, limits))
    except ValueError as exc:
        return _err(422, "plan", str(exc))
    _submit(engine, Start())
    if user is not None:  # who may pause and resume it
        owners = getattr(request.app.state, "demo_run_owners", None)
        if owners is None:
            owners = request.app.state.demo_run_owners = {}
        while len(owners) >= 64:
            owners.pop(next(iter(owners)))
        owners[run_id] = user.id
    return {"accepted": True, "run_id": run_id, "duration_s": float(getattr(seq, "duration_s", 0.0))}


# -- live stream -----------------------------------------------------------------------------------------


def origin_allowed(origin: str | None, host_header: str | None) -> bool:
    """Browsers send Origin: it must name this server (same host:port); non-browser clients send none."""
    if origin is None:
        return True
    try:
        o = urlsplit(origin)
    except ValueError:
        return False
    if o.scheme not in ("http", "https") or not o.netloc:
        return False
    return host_header is not None and o.netloc.lower() == host_header.lower()


@router.websocket("/live")
async def live(ws: WebSocket) -> None:
    """Live samples (JSON lists of samples, >= 50 per second). Send {"type": "heartbeat"} to supervise."""
    engine = getattr(ws.app.state, "engine", None)
    if not origin_allowed(ws.headers.get("origin"), ws.headers.get("host")):
        await ws.close(code=1008, reason="origin not allowed")
        return
    if engine is None:
        await ws.close(code=1013, reason="no engine")
        return
    logged_in, user = await _ws_login(ws)
    if not logged_in:
        await ws.close(code=1008, reason="not logged in")
        return
    await ws.accept()
    sub = engine.live.subscribe(maxlen=16, loop=asyncio.get_running_loop())
    receiver = asyncio.create_task(_receive(ws, engine, user))
    try:
        while not receiver.done():
            batch = await sub.next_batch(timeout=1.0)
            if batch:
                await ws.send_text(json.dumps({"type": "samples", "samples": batch}, allow_nan=False))
    except (WebSocketDisconnect, RuntimeError, ValueError):
        pass
    finally:
        sub.close()
        receiver.cancel()
        with contextlib.suppress(BaseException):
            await receiver


class _Handshake:
    """The parts of a WebSocket handshake the auth rules read (a GET: no CSRF token is due)."""

    method = "GET"

    def __init__(self, ws: WebSocket) -> None:
        self.headers = ws.headers
        self.cookies = ws.cookies


async def _ws_login(ws: WebSocket) -> tuple[bool, Any]:
    """With the clinical layer the live stream (patient data, and the heartbeat that keeps a session
    going, WDG-4) needs a logged-in clinician: the browser sends its session cookie on the handshake.
    (logged in, the clinician or None)."""
    clinical = getattr(ws.app.state, "clinical", None)
    if clinical is None:
        return True, None
    from backend.auth import authenticate

    try:
        auth = await authenticate(_Handshake(ws), clinical, clinical.clock())  # type: ignore[arg-type]
    except HTTPException:
        return False, None
    return True, auth.user


async def _receive(ws: WebSocket, engine: EngineHandle, user: Any = None) -> None:
    from backend.engine.commands import Heartbeat

    while True:
        try:
            text = await ws.receive_text()
        except (WebSocketDisconnect, RuntimeError):
            return
        try:
            msg = json.loads(text)
            kind = msg.get("type") if isinstance(msg, dict) else None
        except (ValueError, RecursionError):
            msg, kind = None, None
        try:
            if kind == "heartbeat":
                engine.submit(Heartbeat())
            elif kind == "estop":  # {"type": "estop", "source"?}: never refused, like the REST e-stop
                source, given = source_of(msg, "dashboard")
                request_estop(engine, source)
                await _ws_audit(ws, user, estop_detail(source, given, via="websocket"))
        except Exception:  # noqa: BLE001 - a client message never ends the stream
            pass


async def _ws_audit(ws: WebSocket, user: Any, detail: dict[str, Any]) -> None:
    """LOG-2 for an e-stop over the live stream, after it was submitted."""
    if getattr(ws.app.state, "clinical", None) is None:
        return
    from backend.api.clinical import audit_engine_command

    detail = {**detail, "authenticated": user is not None}
    await run_in_threadpool(
        audit_engine_command, ws.app, "estop", actor_id=getattr(user, "id", None), detail=detail
    )
