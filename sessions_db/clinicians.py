"""Clinicians (staff accounts) and their revocable server-side login sessions."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from sessions_db import audit
from sessions_db.errors import Conflict, Invalid, NotFound
from sessions_db.models import ROLES, AuthSession, Clinician, utcnow

_FIELDS = ("username", "display_name", "role", "active")


def _public(c: Clinician) -> dict[str, Any]:
    return {k: getattr(c, k) for k in _FIELDS}


def create_clinician(
    session: Session,
    *,
    username: str,
    display_name: str,
    password_hash: str,
    role: str = "clinician",
    actor_id: int | None = None,
) -> Clinician:
    if role not in ROLES:
        raise Invalid("role", f"role={role!r} must be one of {', '.join(ROLES)}")
    if session.scalar(select(Clinician.id).where(Clinician.username == username)) is not None:
        raise Conflict("username", f"username {username!r} is already taken")
    c = Clinician(username=username, display_name=display_name, password_hash=password_hash, role=role)
    session.add(c)
    session.flush()
    audit.record(
        session,
        actor_id=actor_id,
        action="clinician.create",
        entity="clinician",
        entity_id=c.id,
        new=_public(c),
    )
    return c


def get_clinician(session: Session, clinician_id: int) -> Clinician:
    c = session.get(Clinician, clinician_id)
    if c is None:
        raise NotFound("clinician_id", f"clinician {clinician_id} not found")
    return c


def get_by_username(session: Session, username: str) -> Clinician | None:
    return session.scalar(select(Clinician).where(Clinician.username == username))


def list_clinicians(session: Session, *, offset: int = 0, limit: int = 500) -> list[Clinician]:
    return list(session.scalars(select(Clinician).order_by(Clinician.id).offset(offset).limit(limit)))


def update_clinician(
    session: Session, c: Clinician, changes: dict[str, Any], *, actor_id: int | None
) -> Clinician:
    if "role" in changes and changes["role"] not in ROLES:
        raise Invalid("role", f"role={changes['role']!r} must be one of {', '.join(ROLES)}")
    demoted = changes.get("role", c.role) != "admin" or not changes.get("active", c.active)
    if c.role == "admin" and c.active and demoted and _other_active_admins(session, c.id) == 0:
        field = "role" if changes.get("role", c.role) != "admin" else "active"
        raise Conflict(
            field, "the last active administrator cannot be demoted or deactivated: make another one first"
        )
    old = _public(c)
    password_changed = "password_hash" in changes
    for k, v in changes.items():
        setattr(c, k, v)
    new = _public(c)
    o, n = audit.diff(old, new)
    if password_changed:
        o["password"], n["password"] = "<redacted>", "<redacted>"
    if not c.active or password_changed:
        revoke_all(session, c.id)
    audit.record(
        session,
        actor_id=actor_id,
        action="clinician.update",
        entity="clinician",
        entity_id=c.id,
        old=o,
        new=n,
    )
    return c


def _other_active_admins(session: Session, clinician_id: int) -> int:
    q = select(Clinician.id).where(
        Clinician.role == "admin", Clinician.active.is_(True), Clinician.id != clinician_id
    )
    if session.get_bind().dialect.name == "postgresql":
        q = q.with_for_update()  # two administrators demoting each other at once: one of them waits
    return len(session.scalars(q).all())


def change_password(
    session: Session, c: Clinician, password_hash: str, *, keep_auth_session_id: int, now: dt.datetime
) -> None:
    """The clinician's own password change: every other login of theirs is revoked, this one kept (audited)."""
    c.password_hash = password_hash
    session.execute(
        update(AuthSession)
        .where(
            AuthSession.clinician_id == c.id,
            AuthSession.revoked_at.is_(None),
            AuthSession.id != keep_auth_session_id,
        )
        .values(revoked_at=now)
    )
    audit.record(
        session,
        actor_id=c.id,
        action="auth.password_change",
        entity="clinician",
        entity_id=c.id,
        old={"password": "<redacted>"},
        new={"password": "<redacted>", "other_sessions": "revoked"},
        at=now,
    )


# -- login sessions ------------------------------------------------------------------------------------


def create_auth_session(
    session: Session,
    *,
    clinician_id: int,
    kind: str,
    token_sha256: str,
    csrf_sha256: str | None,
    now: dt.datetime,
) -> AuthSession:
    s = AuthSession(
        clinician_id=clinician_id,
        kind=kind,
        token_sha256=token_sha256,
        csrf_sha256=csrf_sha256,
        created_at=now,
        last_seen_at=now,
    )
    session.add(s)
    session.flush()
    return s


def touch_auth_session(session: Session, auth_session_id: int, now: dt.datetime) -> None:
    session.execute(update(AuthSession).where(AuthSession.id == auth_session_id).values(last_seen_at=now))


def revoke_auth_session(session: Session, auth_session_id: int, now: dt.datetime | None = None) -> None:
    session.execute(
        update(AuthSession)
        .where(AuthSession.id == auth_session_id, AuthSession.revoked_at.is_(None))
        .values(revoked_at=now or utcnow())
    )


def revoke_all(session: Session, clinician_id: int, now: dt.datetime | None = None) -> None:
    session.execute(
        update(AuthSession)
        .where(AuthSession.clinician_id == clinician_id, AuthSession.revoked_at.is_(None))
        .values(revoked_at=now or utcnow())
    )


def lookup_login(conn: Any, token_sha256: str) -> tuple[Clinician, int, str, dt.datetime, str | None] | None:
    """The clinician of a live (not revoked) login and (session id, kind, last seen, CSRF digest).

    One Core query on ``conn`` (a Connection or a Session): this runs on every authenticated request, so
    it avoids the ORM identity map; the returned ``Clinician`` is a detached copy for reading.
    """
    row = conn.execute(
        select(
            AuthSession.id,
            AuthSession.kind,
            AuthSession.last_seen_at,
            AuthSession.csrf_sha256,
            Clinician.id,
            Clinician.username,
            Clinician.display_name,
            Clinician.role,
            Clinician.active,
            Clinician.created_at,
        )
        .join(Clinician, AuthSession.clinician_id == Clinician.id)
        .where(AuthSession.token_sha256 == token_sha256, AuthSession.revoked_at.is_(None))
    ).first()
    if row is None:
        return None
    sid, kind, last_seen, csrf, cid, username, display_name, role, active, created_at = row
    user = Clinician(
        id=cid,
        username=username,
        display_name=display_name,
        role=role,
        active=active,
        created_at=created_at,
        password_hash="",
    )
    return user, sid, kind, last_seen, csrf
