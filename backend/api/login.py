"""``/api/auth``: log in (cookie session or bearer token), log out, who am I (LOG-2: all audited)."""

from __future__ import annotations

import datetime as dt
import math
from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response, status
from starlette.concurrency import run_in_threadpool

from backend.api.deps import ClinicalDep, ClinicalState, NowDep, SessionDep
from backend.api.schemas import ClinicianPublic, LoginRequest, LoginResponse, PasswordChange, TokenResponse
from backend.auth import (
    CSRF_COOKIE,
    SESSION_COOKIE,
    AuthContext,
    AuthDep,
    CurrentUser,
    HashGate,
    client_address,
    hash_password,
    new_token,
    password_problem,
    verify_password,
)
from sessions_db import audit
from sessions_db.clinicians import (
    change_password,
    create_auth_session,
    get_by_username,
    get_clinician,
    revoke_auth_session,
)
from sessions_db.errors import Invalid
from sessions_db.models import Clinician

router = APIRouter(prefix="/api/auth", tags=["auth"])


_TOO_MANY_AT_ONCE = "too many log-ins at once: try again in a moment"


def _prepare(clinical: ClinicalState, username: str, address: str, now: dt.datetime) -> tuple[float, Any]:
    """(seconds to wait, the account or None), in one short read transaction that ends before hashing."""
    with clinical.db.read_session() as s:
        wait = clinical.limiter.wait_s(s, username, address, now)
        user = get_by_username(s, username) if wait <= 0 else None
        s.expunge_all()
    return wait, user


def _failed(clinical: ClinicalState, user: Any, username: str, address: str, now: dt.datetime) -> None:
    with clinical.db.transaction() as s:
        clinical.limiter.failed(s, username, address, now)
        audit.record(
            s,
            actor_id=user.id if user else None,
            action="auth.login_failed",
            entity="clinician",
            entity_id=user.id if user else None,
            new={"known_user": user is not None},
            at=now,
        )


def _open_session(
    clinical: ClinicalState, user: Clinician, username: str, address: str, kind: str, now: dt.datetime
) -> tuple[str, str | None]:
    """Store the new login (and clear this account's failures from this address): (token, csrf)."""
    token, digest = new_token()
    csrf, csrf_digest = new_token() if kind == "cookie" else (None, None)
    with clinical.db.transaction() as s:
        clinical.limiter.succeeded(s, username, address)
        create_auth_session(
            s, clinician_id=user.id, kind=kind, token_sha256=digest, csrf_sha256=csrf_digest, now=now
        )
        audit.record(
            s,
            actor_id=user.id,
            action="auth.login",
            entity="clinician",
            entity_id=user.id,
            new={"kind": kind},
            at=now,
        )
    return token, csrf


def _too_many(wait_s: float, detail: str) -> HTTPException:
    return HTTPException(
        status.HTTP_429_TOO_MANY_REQUESTS, detail=detail, headers={"Retry-After": str(math.ceil(wait_s))}
    )


async def _log_in(request: Request, body: LoginRequest, clinical: ClinicalState, kind: str) -> Any:
    """Check the credentials and open a login of ``kind``: (user, token, csrf).

    The password hash runs in a worker thread under the hash gate and outside any database transaction:
    the throttle and account are read before it, the outcome written after it, each in a short
    transaction of its own."""
    now = clinical.clock()
    address = client_address(request)
    gate: HashGate = clinical.hash_gate
    if gate.full():
        raise _too_many(1, _TOO_MANY_AT_ONCE)
    wait, user = await run_in_threadpool(_prepare, clinical, body.username, address, now)
    if wait > 0:
        raise _too_many(wait, "too many failed log-ins from this address: try again later")
    ok = await gate.run(verify_password, user.password_hash if user else None, body.password)
    ok = ok and user is not None and user.active
    if not ok:
        await run_in_threadpool(_failed, clinical, user, body.username, address, now)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, detail="wrong user name or password")
    token, csrf = await run_in_threadpool(_open_session, clinical, user, body.username, address, kind, now)
    return user, token, csrf


@router.post("/login", response_model=LoginResponse)
async def login(
    request: Request, response: Response, body: LoginRequest, clinical: ClinicalDep
) -> LoginResponse:
    """Browser log-in: sets the HttpOnly session cookie and returns the CSRF token."""
    user, token, csrf = await _log_in(request, body, clinical, "cookie")
    secure = request.url.scheme == "https"
    response.set_cookie(SESSION_COOKIE, token, httponly=True, samesite="strict", secure=secure, path="/")
    response.set_cookie(CSRF_COOKIE, csrf, httponly=False, samesite="strict", secure=secure, path="/")
    return LoginResponse(
        user=ClinicianPublic.model_validate(user), csrf_token=csrf, inactivity_logout_s=clinical.inactivity_s
    )


@router.post("/token", response_model=TokenResponse)
async def token(request: Request, body: LoginRequest, clinical: ClinicalDep) -> TokenResponse:
    """API-client log-in: returns a bearer token (send as ``Authorization: Bearer <token>``)."""
    user, tok, _ = await _log_in(request, body, clinical, "bearer")
    return TokenResponse(
        access_token=tok, user=ClinicianPublic.model_validate(user), inactivity_logout_s=clinical.inactivity_s
    )


@router.post("/logout", status_code=204)
def logout(response: Response, auth: AuthDep, db: SessionDep, clinical: ClinicalDep, now: NowDep) -> Response:
    """Revoke the current session (cookie or bearer token)."""
    revoke_auth_session(db, auth.auth_session_id, now)
    audit.record(
        db,
        actor_id=auth.user.id,
        action="auth.logout",
        entity="clinician",
        entity_id=auth.user.id,
        new={"kind": auth.kind},
        at=now,
    )
    db.commit()
    # after the commit: a lookup between a drop and the commit would read the live row and cache it again
    clinical.login_cache.drop(auth.token_sha256)
    response.status_code = 204
    response.delete_cookie(SESSION_COOKIE, path="/")
    response.delete_cookie(CSRF_COOKIE, path="/")
    return response


def _store_password(clinical: ClinicalState, auth: AuthContext, password_hash: str, now: dt.datetime) -> None:
    with clinical.db.transaction() as s:
        user = get_clinician(s, auth.user.id)
        change_password(s, user, password_hash, keep_auth_session_id=auth.auth_session_id, now=now)


@router.post("/password", status_code=204)
async def change_own_password(
    request: Request, body: PasswordChange, auth: AuthDep, clinical: ClinicalDep
) -> Response:
    """Change one's own password (the current one required; audited). Every other login of the caller
    (other browsers, bearer tokens) is revoked; this one stays."""
    now = clinical.clock()
    user = auth.user
    address = client_address(request)
    wait, stored = await run_in_threadpool(_prepare, clinical, user.username, address, now)
    if wait > 0:
        raise _too_many(wait, "too many wrong passwords from this address: try again later")
    gate: HashGate = clinical.hash_gate
    if gate.full():
        raise _too_many(1, _TOO_MANY_AT_ONCE)
    if stored is None or not await gate.run(verify_password, stored.password_hash, body.current_password):
        await run_in_threadpool(_failed, clinical, stored, user.username, address, now)
        raise Invalid("current_password", "the current password is wrong")
    problem = password_problem(body.new_password, user.username)
    if problem is not None:
        raise Invalid("new_password", problem)
    new_hash = await gate.run(hash_password, body.new_password)
    await run_in_threadpool(_store_password, clinical, auth, new_hash, now)
    clinical.login_cache.clear()  # the revoked logins end at once on this station
    return Response(status_code=204)


@router.get("/me", response_model=ClinicianPublic)
def me(user: CurrentUser) -> Clinician:
    return user
