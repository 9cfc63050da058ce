"""Logging of the server and the ``rehab`` command, configured from the settings (``log_level``,
``log_format``).

* ``text``: ``2026-12-18T07:01:02.345Z INFO rehab.engine [run 12] message`` on stderr, one line a record.
* ``json``: one JSON object a line (``ts``, ``level``, ``logger``, ``msg``, ``run_id`` where there is one,
  ``exc`` for an exception), for a log shipper or journald's ``--output=cat``.

The ``rehab.*`` loggers and uvicorn's (``uvicorn.error``, ``uvicorn.access``) reach one handler on the
root logger, so a station's log has one format. The engine's lines carry the run id of the session
running when they were written (:func:`attach_engine`); a patient screen's token is taken out of every
line. Nothing here logs a password, a token or a patient identifier (LOG-3).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import re
import sys
from typing import Any

HANDLER_NAME = "rehab"
LOGGERS = ("rehab", "uvicorn", "uvicorn.error", "uvicorn.access")


def _timestamp(created: float) -> str:
    return dt.datetime.fromtimestamp(created, dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        run = getattr(record, "run_id", None)
        line = f"{_timestamp(record.created)} {record.levelname} {record.name}"
        line += f" [run {run}] " if run is not None else " "
        line += record.getMessage()
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": _timestamp(record.created),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        run = getattr(record, "run_id", None)
        if run is not None:
            out["run_id"] = run
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False, default=str)


#: A patient screen's token in a request path (``/api/patient-view/<token>``): never written to a log (LOG-3).
_PATIENT_TOKEN = re.compile(r"(/api/patient-view/)[^/?#\s\"']+")


def redact(text: str) -> str:
    """``text`` with any patient screen token replaced by ``<token>``."""
    return _PATIENT_TOKEN.sub(r"\1<token>", text) if "/api/patient-view/" in text else text


class RedactTokens(logging.Filter):
    """Takes patient screen tokens out of a record (uvicorn's access lines carry the request path)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        return True


class StderrHandler(logging.StreamHandler):  # type: ignore[type-arg,unused-ignore]
    """Writes to the ``sys.stderr`` of the moment (a replaced stream is followed, never kept closed)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override,unused-ignore]
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, _value: Any) -> None:
        pass


def configure(level: str = "INFO", fmt: str = "text", stream: Any = None) -> logging.Handler:
    """Our handler on the root logger (replacing a previous one of ours), the ``rehab`` and uvicorn
    loggers at ``level``; other libraries' loggers stay at the root's level (WARNING)."""
    handler: logging.Handler = logging.StreamHandler(stream) if stream is not None else StderrHandler()
    handler.set_name(HANDLER_NAME)
    handler.addFilter(RedactTokens())
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == HANDLER_NAME]:
        root.removeHandler(old)
    root.addHandler(handler)
    if root.level == logging.NOTSET or root.level > logging.WARNING:
        root.setLevel(logging.WARNING)
    for name in LOGGERS:
        logger = logging.getLogger(name)
        if name != "rehab":  # uvicorn's own handlers (its default config) would print twice
            logger.handlers.clear()
        logger.propagate = True
        logger.setLevel(level)
    return handler


def reset() -> None:
    """Undo :func:`configure` (tests)."""
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == HANDLER_NAME]:
        root.removeHandler(old)
    for name in LOGGERS:
        logging.getLogger(name).setLevel(logging.NOTSET)


def configure_from(settings: Any) -> logging.Handler:
    return configure(settings.log_level, settings.log_format)


class RunIdFilter(logging.Filter):
    """Adds the running session's run id to the engine's records."""

    def __init__(self, engine: Any) -> None:
        super().__init__()
        self.engine = engine

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "run_id", None) is None:
            try:
                record.run_id = self.engine.progress().run_id
            except Exception:  # noqa: BLE001 - a log line must never fail for want of its run id
                record.run_id = None
        return True


def attach_engine(engine: Any) -> RunIdFilter | None:
    """The run id on ``rehab.engine``'s lines; returns the filter (:func:`detach_engine` removes it)."""
    if not hasattr(engine, "progress"):
        return None
    f = RunIdFilter(engine)
    logging.getLogger("rehab.engine").addFilter(f)
    return f


def detach_engine(f: RunIdFilter | None) -> None:
    if f is not None:
        logging.getLogger("rehab.engine").removeFilter(f)
