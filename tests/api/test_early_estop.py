"""The API port's e-stop is submitted by the HTTP protocol as its request is parsed (STOP-1 under load):
before the ASGI app's task exists, once, with the route's reading of the body; everything else is left to
the app."""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from typing import Any

import httpx
import pytest
import uvicorn
from fake_engine import FakeEngine
from uvicorn.server import ServerState

from backend.api.early_estop import SUBMITTED_KEY, SUBMITTER_KEY, EarlyEStopProtocol, EarlySubmission
from backend.api.engine import ESTOP_BODY_MAX, early_estop_submitter
from backend.app import create_app, run_server
from backend.engine.commands import EStop
from backend.settings import load_settings


class Transport:
    """What the protocol asks of an asyncio transport, and what it wrote."""

    def __init__(self) -> None:
        self.written = b""
        self.closed = False

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return {"sockname": ("127.0.0.1", 8000), "peername": ("127.0.0.1", 50000)}.get(name, default)

    def write(self, data: bytes) -> None:
        self.written += data

    def is_closing(self) -> bool:
        return self.closed

    def close(self) -> None:
        self.closed = True

    def pause_reading(self) -> None: ...

    def resume_reading(self) -> None: ...


def request(method: str, path: str, body: bytes = b"") -> bytes:
    head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: {len(body)}\r\n\r\n"
    return head.encode() + body


class Harness:
    """One protocol on a loop that has not run yet: what happens inside ``data_received`` is what happens
    before the app's task could run."""

    def __init__(self, submitter: Any = "record") -> None:
        self.submitted: list[bytes | None] = []
        self.app_saw: list[EarlySubmission | None] = []

        async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
            self.app_saw.append(scope["state"].get(SUBMITTED_KEY))
            await send({"type": "http.response.start", "status": 202, "headers": []})
            await send({"type": "http.response.body", "body": b"{}"})

        def record(raw: bytes | None) -> EarlySubmission:
            self.submitted.append(raw)
            return EarlySubmission(123, "dashboard", None)

        state = {} if submitter is None else {SUBMITTER_KEY: record if submitter == "record" else submitter}
        self.loop = asyncio.new_event_loop()
        config = uvicorn.Config(app, http=EarlyEStopProtocol, lifespan="off", log_level="warning")
        self.proto = EarlyEStopProtocol(config, ServerState(), state, _loop=self.loop)
        self.transport = Transport()
        self.proto.connection_made(self.transport)  # type: ignore[arg-type]

    def run_app(self) -> None:
        self.loop.run_until_complete(asyncio.gather(*self.proto.tasks))
        self.loop.close()


def test_STOP_1_the_api_ports_estop_is_submitted_while_its_request_is_parsed_before_the_app_runs() -> None:
    h = Harness()
    h.proto.data_received(request("POST", "/api/engine/estop", b'{"source": "dashboard"}'))
    assert h.submitted == [b'{"source": "dashboard"}'] and h.app_saw == []  # no loop iteration yet
    h.run_app()
    assert h.app_saw == [EarlySubmission(123, "dashboard", None)]  # the route finds it: no second submit
    assert h.transport.written.startswith(b"HTTP/1.1 202")


@pytest.mark.parametrize(
    "method, path",
    [
        ("GET", "/api/engine/estop"),
        ("POST", "/api/engine/stop"),
        ("POST", "/api/engine/estop/x"),
        ("POST", "/"),
    ],
)
def test_other_requests_are_left_to_the_app(method: str, path: str) -> None:
    h = Harness()
    h.proto.data_received(request(method, path, b"{}"))
    h.run_app()
    assert h.submitted == [] and h.app_saw == [None]


def test_without_a_submitter_or_when_it_fails_the_route_submits_the_estop(caplog) -> None:  # noqa: ANN001
    h = Harness(submitter=None)  # an app whose lifespan gave none (or another ASGI app)
    h.proto.data_received(request("POST", "/api/engine/estop"))
    h.run_app()
    assert h.app_saw == [None]

    def busy(raw: bytes | None) -> EarlySubmission:
        raise RuntimeError("engine is not taking commands")

    h = Harness(submitter=busy)
    with caplog.at_level(logging.WARNING, logger="rehab.early_estop"):
        h.proto.data_received(request("POST", "/api/engine/estop"))
    h.run_app()
    assert h.app_saw == [None] and h.transport.written.startswith(b"HTTP/1.1 202")  # the connection lives
    assert "early e-stop not submitted (RuntimeError: engine is not taking commands)" in caplog.text


def test_the_early_submitter_reads_the_body_as_the_route_does() -> None:
    engine = FakeEngine()
    submit = early_estop_submitter(engine)
    assert submit(b'{"source": "dashboard"}')[1:] == ("dashboard", None)
    assert submit(b"")[1:] == ("api", None)
    assert submit(b"{not json")[1:] == ("other", "<not JSON>")
    assert submit(b" " * (ESTOP_BODY_MAX + 1))[1:] == ("other", f"<body over {ESTOP_BODY_MAX} bytes>")
    assert [c.source for c in engine.commands] == ["dashboard", "api", "other", "other"]
    assert all(isinstance(c, EStop) for c in engine.commands)


class StubEngine(FakeEngine):
    def start(self) -> None: ...

    def stop(self) -> None: ...


def test_STOP_1_a_served_app_submits_the_api_ports_estop_once_through_the_protocol(tmp_path) -> None:  # noqa: ANN001
    """The whole path on a real server: the lifespan hands its submitter to uvicorn's protocol, the
    protocol submits, the route answers and does not submit again."""
    engine = StubEngine()
    settings = load_settings(viser_port=0, stop_port=-1, data_dir=tmp_path)
    app = create_app(settings, clinical=False, engine_factory=lambda s: engine)
    config = uvicorn.Config(app, host="127.0.0.1", port=0, http=EarlyEStopProtocol, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="test-uvicorn")
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not server.started and thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)  # polling a real server for a condition (not a timed wait)
        assert server.started
        port = server.servers[0].sockets[0].getsockname()[1]
        r = httpx.post(f"http://127.0.0.1:{port}/api/engine/estop", json={"source": "dashboard"}, timeout=10)
        assert r.status_code == 202 and r.json()["source"] == "dashboard", r.text
        assert [type(c) for c in engine.commands] == [EStop] and engine.commands[0].source == "dashboard"
        # a body the route stops reading (over ESTOP_BODY_MAX): the route submits, the protocol does not
        big = b'{"source": "' + b"x" * (4 * ESTOP_BODY_MAX) + b'"}'
        r = httpx.post(f"http://127.0.0.1:{port}/api/engine/estop", content=big, timeout=10)
        assert r.status_code == 202 and r.json()["source"] == "other", r.text
        assert [c.source for c in engine.commands] == ["dashboard", "other"]
    finally:
        server.should_exit = True
        thread.join(30)


def test_every_server_of_the_product_uses_the_early_estop_protocol(monkeypatch) -> None:  # noqa: ANN001
    seen: dict[str, Any] = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(kw))
    run_server(object(), "127.0.0.1", 8000, log_level="info")  # type: ignore[arg-type]
    assert seen == {
        "host": "127.0.0.1",
        "port": 8000,
        "http": EarlyEStopProtocol,
        "log_level": "info",
        "proxy_headers": False,  # X-Forwarded-For is the app's to read, from its configured proxies only
    }
