"""The API port's e-stop, submitted as its request is parsed, before the app's task runs.

uvicorn parses a request in the protocol's ``data_received`` (an I/O callback) and only then creates the
task that runs the ASGI app; that task's first step waits behind every callback the loop already holds
(under ``rehab bench loop``'s load of 600 requests/s, p50 2.9 ms and p99 24.5 ms: docs/engine.md).
:class:`EarlyEStopProtocol` submits the e-stop from the parser's message-complete callback instead, with
the source read from the body exactly as the route reads it. The route, once it has the body (so after
that callback, whichever packet the body came in), finds the submission in the request's state and only
audits and answers. When the route submits itself, it marks the request so, and the protocol does not
submit it again: one e-stop per request either way. Any other request, and this one when the app has no
submitter (tests' ``TestClient``) or the submitter fails, goes the ordinary way: the route submits.

Earlier still, when the app runs an :class:`~backend.api.estop_watch.EStopWatcher`, each connection
registers with it (``connection_made``; let go on ``connection_lost`` and on a WebSocket upgrade) and
numbers its requests (``on_message_begin``/``on_message_complete``). The watcher requests the e-stop from the
socket while the event loop is busy; at the request's completion the protocol takes the watcher's
submission for that request, if there is one, instead of submitting again.

Semantics do not change: the route never refuses an e-stop (STOP-1) — no login, no CSRF, no validation
before the stop — so submitting it before the app runs only removes that wait. A request for another
path, method or a WebSocket upgrade is untouched.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

log = logging.getLogger("rehab.early_estop")

ESTOP_PATH = "/api/engine/estop"
#: lifespan-state key of the app's submitter: ``(body or None) -> EarlySubmission``
SUBMITTER_KEY = "rehab.estop_submitter"
#: request-state key of an e-stop already submitted (by the protocol or the route)
SUBMITTED_KEY = "rehab.estop_submitted"
#: lifespan-state key of the app's :class:`~backend.api.estop_watch.EStopWatcher`, if it runs one
WATCHER_KEY = "rehab.estop_watcher"


class EarlySubmission(NamedTuple):
    submitted_ns: int  # CLOCK_MONOTONIC time the command was queued [ns]
    source: str
    source_given: str | None


Submitter = Callable[[bytes | None], EarlySubmission]


class EarlyEStopProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol, with the e-stop submitted as soon as its request is complete, or
    earlier, from the socket, by the app's e-stop watcher (each connection registers with it)."""

    _watched: Any = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        watcher = self.app_state.get(WATCHER_KEY)
        if watcher is not None:
            self._watched = watcher.register(transport)

    def connection_lost(self, exc: Exception | None) -> None:
        self._unwatch()
        super().connection_lost(exc)

    def handle_websocket_upgrade(self) -> None:
        self._unwatch()  # the WebSocket protocol takes the connection over: no HTTP requests on it now
        super().handle_websocket_upgrade()

    def _unwatch(self) -> None:
        watched, self._watched = self._watched, None
        if watched is not None:
            watched.close()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._watched is not None:
            self._watched.begin()

    def on_message_complete(self) -> None:
        super().on_message_complete()
        watched = self._watched.complete() if self._watched is not None else None
        scope = self.scope
        if scope.get("method") != "POST" or scope.get("path") != ESTOP_PATH:
            return
        if watched is not None and submitted_early(scope) is None:
            mark_submitted(scope, watched)  # the watcher submitted it from the socket: the route answers
            return
        submit = self.app_state.get(SUBMITTER_KEY)
        cycle = self.cycle
        if submit is None or cycle is None or cycle.response_complete or submitted_early(scope) is not None:
            return  # (the route submitted it already: it stopped reading a body over ESTOP_BODY_MAX)
        try:
            mark_submitted(scope, submit(bytes(cycle.body)))
        except Exception as exc:  # noqa: BLE001 - never break the connection: the route submits it itself
            log.warning("early e-stop not submitted (%s: %s); the route submits it", type(exc).__name__, exc)


def submitted_early(scope: Mapping[str, object]) -> EarlySubmission | None:
    """The e-stop already submitted for this request (by the protocol, or by the route), if it was."""
    state = scope.get("state")
    return state.get(SUBMITTED_KEY) if isinstance(state, dict) else None


def mark_submitted(scope: Mapping[str, object], submission: EarlySubmission) -> None:
    """This request's e-stop is submitted (by the protocol: the route finds it; by the route: the protocol
    must not submit it again)."""
    state = scope.get("state")  # every ASGI server that supports lifespan state gives each request one
    if isinstance(state, dict):
        state[SUBMITTED_KEY] = submission
