"""Error answers of the clinical API: always 4xx with the field named, never a traceback (and never the
submitted value echoed back: a mistyped password must not travel in an error body, LOG-3)."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from sessions_db.errors import DataError
from sessions_db.limits import LimitRefused


def field_error(status: int, loc: list[Any], msg: str, typ: str) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": [{"loc": loc, "msg": msg, "type": typ}]})


async def _validation(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    detail = [
        {
            "loc": list(e.get("loc", ())),
            "msg": str(e.get("msg", "invalid value")),
            "type": str(e.get("type", "")),
        }
        for e in exc.errors()
    ]
    return JSONResponse(status_code=422, content={"detail": detail})


async def _data_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, DataError)
    typ = {404: "not_found", 409: "conflict"}.get(exc.status, "value_error")
    where = "path" if exc.status == 404 else "body"
    return field_error(exc.status, [where, exc.field], exc.message, typ)


async def _limit_refused(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, LimitRefused)
    return field_error(422, ["body", exc.field], exc.message, "above_engineering_cap")


def install(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(DataError, _data_error)
    app.add_exception_handler(LimitRefused, _limit_refused)
