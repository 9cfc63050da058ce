"""``/api/auth``: log in (cookie session or bearer token), log out, who am I (LOG-2: all audited)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, Response, status

from backend.api.deps import ClinicalDep, NowDep, SessionDep
from backend.api.schemas import ClinicianPublic, LoginRequest, LoginResponse, TokenResponse
from backend.auth import (
    CSRF_COOKIE,
    SESSION_COOKIE,
    AuthDep,
    CurrentUser,
    new_token,
    verify_password,
)
from sessions_db import audit
from sessions_db.clinicians import create_auth_session, get_by_username, revoke_auth_session
from sessions_db.models import Clinician

router = APIRouter(prefix="/api/auth", tags=["auth"])


def _check_credentials(
    request: Request, body: LoginRequest, db: SessionDep, clinical: ClinicalDep, now: NowDep
) -> Clinician:
    address = request.client.host if request.client else "?"
    wait = clinical.limiter.retry_after_s(body.username, address, now)
    if wait > 0:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            detail="too many failed log-ins: try again later",
            headers={"Retry-After": str(int(wait) + 1)},
        )
    user = get_by_username(db, body.username)
    ok = (
        verify_password(user.password_hash if user else None, body.password)
        and user is not None
        and user.active
    )
    if not ok:
        clinical.limiter.failed(body.username, address, now)
        audit.record(
            db,
            actor_id=user.id if user else None,
            action="auth.login_failed",
            entity="clinician",
            entity_id=user.id if user else None,
            new={"known_user": user is not None},
            at=now,
        )
        db.commit()
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, detail="wrong user name or password")
    assert user is not None
    clinical.limiter.succeeded(body.username)
    return user


@router.post("/login", response_model=LoginResponse)
def login(
    request: Request,
    response: Response,
    body: LoginRequest,
    db: SessionDep,
    clinical: ClinicalDep,
    now: NowDep,
) -> LoginResponse:
    """Browser log-in: sets the HttpOnly session cookie and returns the CSRF token."""
    user = _check_credentials(request, body, db, clinical, now)
    token, digest = new_token()
    csrf, csrf_digest = new_token()
    create_auth_session(
        db, clinician_id=user.id, kind="cookie", token_sha256=digest, csrf_sha256=csrf_digest, now=now
    )
    audit.record(
        db,
        actor_id=user.id,
        action="auth.login",
        entity="clinician",
        entity_id=user.id,
        new={"kind": "cookie"},
        at=now,
    )
    db.commit()
    secure = request.url.scheme == "https"
    response.set_cookie(SESSION_COOKIE, token, httponly=True, samesite="strict", secure=secure, path="/")
    response.set_cookie(CSRF_COOKIE, csrf, httponly=False, samesite="strict", secure=secure, path="/")
    return LoginResponse(
        user=ClinicianPublic.model_validate(user), csrf_token=csrf, inactivity_logout_s=clinical.inactivity_s
    )


@router.post("/token", response_model=TokenResponse)
def token(
    request: Request, body: LoginRequest, db: SessionDep, clinical: ClinicalDep, now: NowDep
) -> TokenResponse:
    """API-client log-in: returns a bearer token (send as ``Authorization: Bearer <token>``)."""
    user = _check_credentials(request, body, db, clinical, now)
    tok, digest = new_token()
    create_auth_session(
        db, clinician_id=user.id, kind="bearer", token_sha256=digest, csrf_sha256=None, now=now
    )
    audit.record(
        db,
        actor_id=user.id,
        action="auth.login",
        entity="clinician",
        entity_id=user.id,
        new={"kind": "bearer"},
        at=now,
    )
    db.commit()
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


@router.get("/me", response_model=ClinicianPublic)
def me(user: CurrentUser) -> Clinician:
    return user
