"""Stops on a port of their own: ``POST /api/engine/estop`` and ``POST /api/engine/stop`` served by threads
that never wait for the web server's event loop.

On the API port a stop queues behind every request the event loop already holds (under load, tens of ms
at p99). Here a stdlib ``ThreadingHTTPServer`` accepts in its own thread (blocking in ``accept``/``recv``
without the GIL), reads at most ``ESTOP_BODY_MAX`` bytes, requests the e-stop (``Engine.request_estop``,
the one e-stop call) or submits the stop, answers, and only then writes the audit row. Never refused (STOP-1), the body read
leniently (an e-stop's ``source``, a stop's ``reason``: an unknown one stops as ``other``), every stop
audited (LOG-2) with ``"via": "stop-port"``. A stop here ends the run as ``stopped`` like the API's; it
needs no login, as on the API (a stop is never refused for want of one). Nothing else is served here
(404), no other method (405). The host is the API's (loopback by default).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING, Any

from backend.api.engine import (
    ESTOP_BODY_MAX,
    estop_accepted,
    estop_source,
    request_estop,
    stop_accepted,
    stop_reason,
)

if TYPE_CHECKING:
    from backend.engine.contract import EngineHandle

log = logging.getLogger("rehab.stop_port")
ESTOP_PATHS = ("/api/engine/estop", "/estop")
STOP_PATHS = ("/api/engine/stop", "/stop")
# A kept-alive client (a button box, the dashboard) reuses its connection: no TCP set-up before a stop.
# An idle or silent connection holds only its own thread, and only this long.
READ_TIMEOUT_S = 30.0

CHUNKED = b"<chunked>"  # _body's answer for a chunked upload (not read; the stop is still applied)
NOT_READ = "<chunked body, not read>"
SERVED = f"POST {ESTOP_PATHS[0]} and POST {STOP_PATHS[0]}"
#: ``(action, answer)`` -> None, called after the answer (the audit row): action ``estop`` or ``stop``
AuditFn = Callable[[str, dict[str, Any]], None]


def _cannot_listen(host: str, port: int, exc: OSError) -> str:
    return f"stop_port={port}: cannot listen on {host}: {exc.strerror}"


def check_port_free(host: str, port: int) -> None:
    """Before start-up (``rehab serve``/``demo``): a fixed e-stop port that is taken is a ValueError
    naming it, one line, rather than a failed lifespan's traceback. Port 0 (any) or -1 (off): nothing."""
    if port <= 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds it
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ValueError(_cannot_listen(host, port, exc)) from None


class StopPort:
    """Owns the listener; ``start`` binds (``port`` 0: any free port, read back in ``port``)."""

    def __init__(self, engine: EngineHandle, host: str, port: int, audit: AuditFn | None = None) -> None:
        self.engine, self.host, self.requested_port, self.audit = engine, host, port, audit
        self.port: int | None = None
        self.stops = 0
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        try:
            server = _Server((self.host, self.requested_port), _Handler)
        except OSError as exc:
            raise OSError(_cannot_listen(self.host, self.requested_port, exc)) from None
        server.owner = self
        self._server = server
        self.port = int(server.server_address[1])
        self._thread = threading.Thread(
            target=server.serve_forever, kwargs={"poll_interval": 0.25}, name="rehab-stop-port", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def describe(self) -> dict[str, Any] | None:
        return None if self.port is None else {"host": self.host, "port": self.port, "stops": self.stops}

    def estop(self, raw: bytes | None) -> dict[str, Any]:
        """Request the e-stop first (the engine's one e-stop call, never refused by a full mailbox); the
        answer's body."""
        source, given = estop_source(raw) if raw is not CHUNKED else ("other", NOT_READ)
        t = request_estop(self.engine, source)
        self.stops += 1
        return estop_accepted(t, source, given)

    def stop_run(self, raw: bytes | None) -> dict[str, Any]:
        """Submit the stop first (the run ends as ``stopped``); the answer's body."""
        from backend.engine.commands import Stop

        reason, given = stop_reason(raw) if raw is not CHUNKED else ("other", NOT_READ)
        t = time.monotonic_ns()
        self.engine.submit(Stop(reason))  # a stop the mailbox cannot take escalates to an e-stop
        self.stops += 1
        return stop_accepted(t, reason, given)


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    owner: StopPort

    def handle_error(self, request: Any, client_address: Any) -> None:  # one line, never a traceback
        log.warning("stop port: request from %s failed", client_address[0], exc_info=False)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    timeout = READ_TIMEOUT_S
    protocol_version = "HTTP/1.1"
    server_version = "rehab-stop-port"
    sys_version = ""

    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        path = self.path.split("?", 1)[0]
        owner = self.server.owner
        submit = owner.estop if path in ESTOP_PATHS else owner.stop_run if path in STOP_PATHS else None
        if submit is None:
            self._answer(404, {"detail": f"only {SERVED} are served on this port"})
            return
        raw = self._body()
        try:
            answer = submit(raw)
        except Exception as exc:  # noqa: BLE001 - no engine (shutting down): say so, do not crash
            self._answer(503, {"detail": f"the engine did not take the stop: {exc}"})
            return
        self._answer(202, answer)
        if owner.audit is not None:
            try:
                owner.audit(answer["command"], answer)
            except Exception as exc:  # noqa: BLE001 - the stop is in; a failed audit row is logged
                log.error("stop port: the %s was applied but not audited: %s", answer["command"], exc)

    def do_GET(self) -> None:  # noqa: N802
        self._answer(405, {"detail": f"use {SERVED}"}, allow="POST")

    do_PUT = do_DELETE = do_PATCH = do_HEAD = do_GET  # noqa: N815

    def _body(self) -> bytes | None:
        """At most ESTOP_BODY_MAX bytes of the body (None past that, or chunked: the rest is not read)."""
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True  # what follows on this connection is not a request
            return CHUNKED
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            return b""
        if n > ESTOP_BODY_MAX:
            self.close_connection = True
            return None
        try:
            return self.rfile.read(max(0, n))
        except OSError:
            return None

    def _answer(self, status: int, body: dict[str, Any], allow: str | None = None) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        if allow:
            self.send_header("Allow", allow)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(data)

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - no access log (LOG-3)
        pass
