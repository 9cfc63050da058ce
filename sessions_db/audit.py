"""The append-only audit log (LOG-1, LOG-2, LOG-3).

``record`` adds the audit row to the caller's session, so it commits or rolls back with the change it
describes (same transaction). Rows hold who, when, what and old -> new; fields that could identify a
patient or carry a secret are replaced by ``"<redacted>"`` (LOG-3), so the log shows *that* they changed.
The database refuses UPDATE and DELETE on the table (triggers created by the migration).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy.orm import Session

from sessions_db.models import AuditLog, utcnow

REDACTED = "<redacted>"
SECRET_OR_IDENTIFYING = frozenset(
    {
        "display_name",
        "notes",
        "password",
        "password_hash",
        "token",
        "token_sha256",
        "csrf_sha256",
        "csrf_token",
    }
)


def redact(values: dict[str, Any] | None, entity: str = "") -> dict[str, Any] | None:
    if values is None:
        return None
    out: dict[str, Any] = {}
    for key, value in values.items():
        # A clinician's display name is staff data, not a patient identifier; passwords are always hidden.
        keep = entity == "clinician" and key == "display_name"
        out[key] = REDACTED if key in SECRET_OR_IDENTIFYING and not keep else _jsonable(value)
    return out


def _jsonable(value: Any) -> Any:
    if isinstance(value, dt.datetime):
        return value.isoformat()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def diff(old: dict[str, Any], new: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The fields that changed, as (old values, new values)."""
    keys = [k for k in new if old.get(k) != new[k]]
    return {k: old.get(k) for k in keys}, {k: new[k] for k in keys}


def record(
    session: Session,
    *,
    actor_id: int | None,
    action: str,
    entity: str,
    entity_id: int | None,
    old: dict[str, Any] | None = None,
    new: dict[str, Any] | None = None,
    at: dt.datetime | None = None,
) -> AuditLog:
    row = AuditLog(
        at=at or utcnow(),
        actor_id=actor_id,
        action=action,
        entity=entity,
        entity_id=entity_id,
        old=redact(old, entity),
        new=redact(new, entity),
    )
    session.add(row)
    return row
