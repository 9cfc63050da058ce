"""Error answers of the API: one shape for every 4xx and 5xx, RFC 9457 problem details.

``Content-Type: application/problem+json``, body ``{"type", "title", "status", "detail", "errors"?}``:
``detail`` is one sentence for a person, ``errors`` (when fields are at fault) lists
``{"loc": [...], "msg", "type"}``, each naming the field (``["body", "theta_max_deg"]``). Never a
traceback, and never the submitted value echoed back: a mistyped password must not travel in an error
body (LOG-3). Storage trouble (a full disk, an unreachable database) answers 503, anything unforeseen 500,
both in the same shape.
"""

from __future__ import annotations

import logging
import sqlite3
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from sqlalchemy.exc import DBAPIError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from sessions_db.errors import DataError
from sessions_db.limits import LimitRefused

log = logging.getLogger("rehab.api")
PROBLEM = "application/problem+json"


class FieldError(BaseModel):
    loc: list[str | int] = Field(
        description="where: ['body', 'field', ...], ['query', 'day'], ['path', 'id']"
    )
    msg: str
    type: str


class Problem(BaseModel):
    """RFC 9457 problem details: every 4xx and 5xx answer of the API."""

    type: str = Field("about:blank", description="about:blank: the status and title say what happened")
    title: str = Field(description="the HTTP status phrase")
    status: int
    detail: str = Field(description="what went wrong, for a person")
    errors: list[FieldError] | None = Field(None, description="the fields at fault, when there are any")


def problem(
    status: int,
    detail: str,
    errors: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    try:
        title = HTTPStatus(status).phrase
    except ValueError:
        title = "Error"
    body: dict[str, Any] = {"type": "about:blank", "title": title, "status": status, "detail": detail}
    if errors:
        body["errors"] = errors
    return JSONResponse(status_code=status, content=body, media_type=PROBLEM, headers=headers)


def field_error(status: int, loc: list[Any], msg: str, typ: str) -> JSONResponse:
    """A problem naming one field: ``detail`` is ``"<field>: <msg>"``, ``errors`` its one entry."""
    field = str(loc[-1]) if loc else ""
    detail = msg if not field or msg.startswith(field) else f"{field}: {msg}"
    return problem(status, detail, [{"loc": loc, "msg": msg, "type": typ}])


async def _validation(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = [
        {
            "loc": [str(p) if not isinstance(p, int) else p for p in e.get("loc", ())],
            "msg": str(e.get("msg", "invalid value")),
            "type": str(e.get("type", "")),
        }
        for e in exc.errors()
    ]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    where = ".".join(str(p) for p in first["loc"][1:] or first["loc"])
    detail = f"{where}: {first['msg']}" if where else str(first["msg"])
    if len(errors) > 1:
        detail += f" (and {len(errors) - 1} more)"
    return problem(422, detail, errors)


async def _data_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, DataError)
    typ = {404: "not_found", 409: "conflict"}.get(exc.status, "value_error")
    where = "path" if exc.status == 404 else "body"
    return field_error(exc.status, [where, exc.field], exc.message, typ)


async def _limit_refused(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, LimitRefused)
    return field_error(422, ["body", exc.field], exc.message, "above_engineering_cap")


# FastAPI's answer to a body it cannot decode at all (JSON that is not UTF-8): the same error as a body
# that is not JSON, a 422 naming the body, so every route keeps to its documented answers
UNREADABLE_BODY = "There was an error parsing the body"


async def _http(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    headers = dict(exc.headers) if exc.headers else None
    detail: Any = exc.detail
    if exc.status_code == 400 and detail == UNREADABLE_BODY:
        return field_error(422, ["body"], "body: the request body is not valid UTF-8 JSON", "json_invalid")
    if isinstance(detail, list) and detail and all(isinstance(d, dict) for d in detail):
        errors = [
            {"loc": list(d.get("loc", [])), "msg": str(d.get("msg", "")), "type": str(d.get("type", ""))}
            for d in detail
        ]
        return problem(exc.status_code, str(errors[0]["msg"]), errors, headers)
    return problem(exc.status_code, str(detail), None, headers)


async def _storage(_request: Request, exc: Exception) -> JSONResponse:
    log.error("storage trouble answering a request: %s", str(exc).splitlines()[0] if str(exc) else type(exc))
    return problem(
        503,
        "the clinical record cannot be read or written now (storage trouble); try again shortly",
        headers={"Retry-After": "5"},
    )


async def _unforeseen(_request: Request, exc: Exception) -> JSONResponse:
    log.exception("unforeseen error answering a request", exc_info=exc)
    return problem(500, "the server met an unforeseen error; it is logged")


def install(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(DataError, _data_error)
    app.add_exception_handler(LimitRefused, _limit_refused)
    app.add_exception_handler(StarletteHTTPException, _http)
    app.add_exception_handler(OperationalError, _storage)
    app.add_exception_handler(DBAPIError, _storage)
    app.add_exception_handler(sqlite3.OperationalError, _storage)
    app.add_exception_handler(Exception, _unforeseen)
