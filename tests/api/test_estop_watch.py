"""The API port's e-stop seen on the socket by a compiled thread (STOP-1 under load): it requests the loop's
sticky e-stop while the event loop is busy, only for requests the route would read the same way, once per
request, and never lets a mark outlive the request it was made for."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from fake_engine import FakeEngine
from fastapi import FastAPI
from fastapi.routing import APIRoute
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.api import estop_watch as W
from backend.api.early_estop import EarlyEStopProtocol, EarlySubmission
from backend.api.engine import estop_source
from backend.app import create_app
from backend.engine.commands import EStop
from backend.engine.layout import ESTOP_SOURCES, K_ESTOP_REQ, K_ESTOP_SRC, K_ESTOP_T, NK
from backend.settings import load_settings


def http(
    path: str = "/api/engine/estop", body: bytes = b"", method: str = "POST", headers: str = ""
) -> bytes:
    head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}Content-Length: {len(body)}\r\n\r\n"
    return head.encode() + body


def match(raw: bytes) -> int:
    buf = np.frombuffer(raw, dtype=np.uint8).copy()
    return int(W.match_estop(buf, buf.size, W.NAMES, W.NAME_LENS))


DASHBOARD = ESTOP_SOURCES.index("dashboard")


@pytest.mark.parametrize(
    "raw, expected",
    [
        (http(body=b'{"source": "dashboard"}'), DASHBOARD),
        (http(body=b'{"source":"dashboard"}'), DASHBOARD),
        (http(body=b' {\n "source" :\t"test" } '), ESTOP_SOURCES.index("test")),
        (http(body=b""), ESTOP_SOURCES.index("api")),
        (http(body=b"{}"), ESTOP_SOURCES.index("api")),
        (http("/api/engine/estop?from=box", b'{"source": "hardware"}'), ESTOP_SOURCES.index("hardware")),
        (b"POST /api/engine/estop HTTP/1.0\r\n\r\n", ESTOP_SOURCES.index("api")),  # no length: no body
        (http(body=b'{"source": "dashboard"}', headers="content-type: application/json\r\n"), DASHBOARD),
        # not an e-stop
        (http("/api/engine/stop", b"{}"), W.NOT_ESTOP),
        (http("/api/engine/estopx"), W.NOT_ESTOP),
        (http("/api/engine/estop/x"), W.NOT_ESTOP),
        (http(method="GET"), W.NOT_ESTOP),
        (b"GET / HTTP/1.1\r\n\r\n", W.NOT_ESTOP),
        # e-stops the protocol and the route submit (a body they read otherwise, or not all here yet)
        (http(body=b'{"source": "nobody"}'), W.LEFT_TO_ROUTE),
        (http(body=b'{"source": "dash\\u0062oard"}'), W.LEFT_TO_ROUTE),
        (http(body=b'{"source": null}'), W.LEFT_TO_ROUTE),
        (http(body=b'{"source": "test", "x": 1}'), W.LEFT_TO_ROUTE),
        (http(body=b"[]"), W.LEFT_TO_ROUTE),
        (http(body=b" " * 1100), W.LEFT_TO_ROUTE),  # over ESTOP_BODY_MAX: the route says "other"
        (http(body=b'{"source": "test"}')[:-1], W.LEFT_TO_ROUTE),  # the body's last byte is still to come
        (http(body=b"{}")[:30], W.LEFT_TO_ROUTE),  # the headers too
        (http(body=b"{}", headers="Transfer-Encoding: chunked\r\n"), W.LEFT_TO_ROUTE),
        (http(headers="Connection: upgrade\r\nUpgrade: websocket\r\n"), W.LEFT_TO_ROUTE),
        (http(headers="Expect: 100-continue\r\n"), W.LEFT_TO_ROUTE),
        (http(headers="Content-Length: 0\r\n"), W.LEFT_TO_ROUTE),  # two lengths: the parser's 400
        (http(headers="Bad Name: x\r\n"), W.LEFT_TO_ROUTE),  # not a token: the parser's 400
        (http(headers="X: a\x01b\r\n"), W.LEFT_TO_ROUTE),
        (b"POST /api/engine/estop HTTP/2.0\r\n\r\n", W.LEFT_TO_ROUTE),
        (b"POST /api/engine/estop?a b HTTP/1.1\r\n\r\n", W.LEFT_TO_ROUTE),
        (b"POST /api/engine/estop HTTP/1.1\n\n", W.LEFT_TO_ROUTE),
        (b"POST /api/", W.LEFT_TO_ROUTE),
    ],
)
def test_the_watcher_takes_only_estops_the_route_reads_the_same_way(raw: bytes, expected: int) -> None:
    assert match(raw) == expected


BODY_PARTS = st.sampled_from(
    ["", " ", "{", "}", '"source"', ":", '"', ",", "\\", "null", "1", "x", *ESTOP_SOURCES, '"test"', "\t"]
)


@settings(max_examples=400, deadline=None)
@given(st.lists(BODY_PARTS, max_size=12).map("".join))
def test_a_source_the_watcher_submits_is_the_one_the_route_reads(body: str) -> None:
    """Whatever the body, the watcher either leaves it to the route or reads the same source."""
    raw = body.encode()
    got = match(http(body=raw))
    assert got != W.NOT_ESTOP
    if got >= 0:
        assert (ESTOP_SOURCES[got], None) == estop_source(raw)


@pytest.fixture
def pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    a, b = socket.socketpair()
    yield a, b
    a.close()
    b.close()


def tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A watcher's slots, the engine's counters and the watcher's own counters, all zero."""
    return (
        np.zeros((W.SLOTS, W.NF), dtype=np.int64),
        np.zeros(NK, dtype=np.int64),
        np.zeros(W.NC, dtype=np.int64),
    )


def peek(fd: int, SL: np.ndarray, K: np.ndarray, CT: np.ndarray) -> int:
    buf = np.zeros(W.PEEK_BYTES, dtype=np.uint8)
    return int(W.peek_once(fd, SL, K, CT, buf, W.NAMES, W.NAME_LENS, np.zeros(2, dtype=np.int64)))


def test_an_estop_waiting_on_the_socket_is_requested_and_its_request_marked_not_consumed(pair) -> None:  # noqa: ANN001
    server, client = pair
    fd = server.fileno()
    SL, K, CT = tables()
    SL[fd, [W.F_LIVE, W.F_BEGUN, W.F_DONE]] = (1, 5, 5)
    request = http(body=b'{"source": "dashboard"}')
    client.sendall(request)
    t0 = time.monotonic_ns()
    assert peek(fd, SL, K, CT) == DASHBOARD
    assert K[K_ESTOP_REQ] == 1 and K[K_ESTOP_SRC] == DASHBOARD and K[K_ESTOP_T] >= t0
    assert SL[fd, W.F_PEND] == 6 and SL[fd, W.F_PEND_T] == K[K_ESTOP_T]  # the request after number 5
    assert peek(fd, SL, K, CT) < 0 and K[K_ESTOP_REQ] == 1  # marked: not requested twice
    assert server.recv(4096) == request  # uvicorn still reads every byte


def test_the_watcher_leaves_alone_a_request_in_progress_a_dead_slot_and_other_requests(pair) -> None:  # noqa: ANN001
    server, client = pair
    fd = server.fileno()
    SL, K, CT = tables()
    client.sendall(http())
    assert peek(fd, SL, K, CT) < 0  # not a watched connection
    SL[fd, [W.F_LIVE, W.F_BEGUN, W.F_DONE]] = (1, 2, 1)
    assert peek(fd, SL, K, CT) < 0  # mid-request: these bytes would be a body
    assert CT[W.C_PEEKS] == 0
    server.recv(4096)
    SL[fd, W.F_DONE] = 2
    client.sendall(http("/api/engine"))
    assert peek(fd, SL, K, CT) == W.NOT_ESTOP and CT[W.C_PEEKS] == 1
    assert K[K_ESTOP_REQ] == 0 and SL[fd, W.F_PEND] == 0


def test_a_mark_is_taken_only_by_the_request_it_was_made_for() -> None:
    watcher = W.EStopWatcher(np.zeros(NK, dtype=np.int64))
    watched = W.Watched(watcher, 7, None)  # type: ignore[arg-type]
    SL = watcher.SL
    SL[7, [W.F_LIVE, W.F_BEGUN, W.F_DONE]] = (1, 10, 10)

    def mark(number: int) -> None:  # what the watcher writes, last of all the request's number
        SL[7, W.F_PEND_T], SL[7, W.F_PEND_SRC], SL[7, W.F_PEND] = 123, DASHBOARD, number

    mark(11)  # the watcher saw request 11 before the protocol parsed it
    watched.begin()
    assert watched.complete() == EarlySubmission(123, "dashboard", None)
    assert SL[7, W.F_PEND] == 0 and SL[7, W.F_DONE] == 11
    # the race: the protocol read and completed request 12 first (and submitted it itself); the watcher,
    # which had read "11 done", marks 12 after peeking at request 13's bytes
    watched.begin()
    assert watched.complete() is None
    mark(12)
    watched.begin()  # request 13: the stale mark is not its own, and is cleared
    assert watched.complete() is None and SL[7, W.F_PEND] == 0


def test_a_new_connection_on_a_slot_never_takes_a_mark_left_by_the_one_before() -> None:
    watcher = W.EStopWatcher(np.zeros(NK, dtype=np.int64))
    SL = watcher.SL
    with socket.socket() as s:
        fd = s.fileno() + 0
        SL[:, W.F_BEGUN] = 40
        SL[:, W.F_DONE] = 39  # the last connection on every slot died mid-request 40
        watcher.start()
        try:
            transport = type(
                "T", (), {"get_extra_info": lambda self, name: s if name == "socket" else None}
            )()
            watched = watcher.register(transport)
            assert watched is not None and watched.fd != fd  # a duplicate of its own
            assert SL[watched.fd, W.F_BEGUN] == SL[watched.fd, W.F_DONE] == 41  # past 40 and a mark of 41
            SL[watched.fd, W.F_PEND] = 41  # the old connection's last mark, written late
            watched.begin()
            assert watched.complete() is None
            assert watcher.describe()["connections"] == 1
            watched.close()
            assert watcher.describe()["connections"] == 0 and SL[watched.fd, W.F_LIVE] == 0
        finally:
            watcher.stop()
    assert not watcher.running


# -- a served app ------------------------------------------------------------------------------------------


class CountersEngine(FakeEngine):
    """The fake engine with the loop's shared counters: what the watcher writes into."""

    def __init__(self) -> None:
        super().__init__()
        self.K = np.zeros(NK, dtype=np.int64)

    def sticky_estop_counters(self) -> np.ndarray:
        return self.K


def until(condition: Any, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)  # polling another thread for a condition (not a timed wait)


class Served:
    """The app on a real uvicorn in a thread, with a route that holds the event loop until released."""

    def __init__(self, tmp_path: Any, real_engine: bool = False, **settings_kw: Any) -> None:
        self.engine = CountersEngine()
        settings_ = load_settings(viser_port=0, stop_port=-1, data_dir=tmp_path, **settings_kw)
        factory = None if real_engine else (lambda s: self.engine)
        self.app: FastAPI = create_app(settings_, clinical=False, engine_factory=factory)
        self.holding, self.release = threading.Event(), threading.Event()

        def hold() -> dict[str, bool]:  # runs on the event loop itself: nothing else is served meanwhile
            self.holding.set()
            self.release.wait(30)
            return {"held": True}

        async def hold_loop() -> dict[str, bool]:
            return hold()

        async def ping() -> dict[str, bool]:
            return {"pong": True}

        self.app.router.routes.insert(0, APIRoute("/test/hold", hold_loop, methods=["GET"]))
        self.app.router.routes.insert(0, APIRoute("/test/ping", ping, methods=["GET"]))
        config = uvicorn.Config(
            self.app, host="127.0.0.1", port=0, http=EarlyEStopProtocol, log_level="warning"
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="test-uvicorn")

    def __enter__(self) -> Served:
        self.thread.start()
        until(lambda: self.server.started or not self.thread.is_alive(), "the server")
        assert self.server.started
        self.port = self.server.servers[0].sockets[0].getsockname()[1]
        return self

    def __exit__(self, *exc: object) -> None:
        self.release.set()
        self.server.should_exit = True
        self.thread.join(30)

    @property
    def watcher(self) -> W.EStopWatcher | None:
        return self.app.state.estop_watcher

    def hold_the_event_loop(self) -> threading.Thread:
        self.holding.clear()
        self.release.clear()
        t = threading.Thread(target=httpx.get, args=(f"http://127.0.0.1:{self.port}/test/hold",), daemon=True)
        t.start()
        until(self.holding.is_set, "the event loop to be held")
        return t


def post(conn: socket.socket, body: bytes) -> None:
    conn.sendall(http(body=body))


def answer(conn: socket.socket, status: bytes = b"202") -> dict[str, Any]:
    """Read one whole answer off a kept-alive connection; its JSON body."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = conn.recv(65536)
        assert chunk, "the server closed the connection"
        data += chunk
    head, body = data.split(b"\r\n\r\n", 1)
    assert head.startswith(b"HTTP/1.1 " + status), head
    lengths = [
        line.split(b":", 1)[1] for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:")
    ]
    while len(body) < int(lengths[0]):
        body += conn.recv(65536)
    return json.loads(body)


def test_STOP_1_the_api_ports_estop_reaches_the_loop_while_the_event_loop_is_held(tmp_path) -> None:  # noqa: ANN001
    with Served(tmp_path) as srv, socket.create_connection(("127.0.0.1", srv.port)) as conn:
        K = srv.engine.K
        # a kept-alive connection, as the dashboard's or a button box's
        conn.sendall(http("/test/ping", method="GET"))
        answer(conn, b"200")
        until(lambda: srv.watcher.describe()["connections"] >= 1, "the connection to be watched")
        held = srv.hold_the_event_loop()
        post(conn, b'{"source": "dashboard"}')
        until(lambda: K[K_ESTOP_REQ] == 1, "the watcher's e-stop while the event loop is held")
        assert K[K_ESTOP_SRC] == DASHBOARD and srv.engine.commands == []
        srv.release.set()
        held.join(30)
        got = answer(conn)
        # the route answers with the watcher's submission; nothing was submitted twice
        assert got["source"] == "dashboard" and got["submitted_ns"] == K[K_ESTOP_T]
        assert srv.engine.commands == [] and K[K_ESTOP_REQ] == 1

        # the next e-stop on the same connection too; one the route must read is left to it
        held = srv.hold_the_event_loop()
        post(conn, b"")
        until(lambda: K[K_ESTOP_REQ] == 2, "the second e-stop")
        srv.release.set()
        held.join(30)
        assert answer(conn)["source"] == "api" and srv.engine.commands == []
        held = srv.hold_the_event_loop()
        peeks = srv.watcher.describe()["peeks"]
        post(conn, b'{"source": "someone"}')
        until(lambda: srv.watcher.describe()["peeks"] > peeks, "the watcher to look")
        assert K[K_ESTOP_REQ] == 2  # not its to submit
        srv.release.set()
        held.join(30)
        got = answer(conn)
        assert got["source"] == "other" and got["source_given"] == "someone"
        assert [type(c) for c in srv.engine.commands] == [EStop]  # the protocol submitted this one
        assert srv.watcher.describe()["estops"] == 2
    assert not srv.watcher.running  # the lifespan stopped it


def test_closed_and_upgraded_connections_are_no_longer_watched(tmp_path) -> None:  # noqa: ANN001
    with Served(tmp_path) as srv:
        watcher = srv.watcher
        assert watcher is not None
        with socket.create_connection(("127.0.0.1", srv.port)) as conn:
            conn.sendall(http("/test/ping", method="GET"))
            answer(conn, b"200")
            until(lambda: watcher.describe()["connections"] == 1, "the connection to be watched")
        until(lambda: watcher.describe()["connections"] == 0, "the closed connection to be let go")
        with socket.create_connection(("127.0.0.1", srv.port)) as ws:
            ws.sendall(
                b"GET /api/live HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: Upgrade\r\nUpgrade: websocket\r\n"
                b"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"
            )
            assert ws.recv(65536).startswith(b"HTTP/1.1 101")
            until(lambda: watcher.describe()["connections"] == 0, "the upgraded connection to be let go")


def test_the_watcher_can_be_turned_off(tmp_path) -> None:  # noqa: ANN001
    with Served(tmp_path, api_estop_watch=False) as srv:
        assert srv.watcher is None
        r = httpx.post(f"http://127.0.0.1:{srv.port}/api/engine/estop", json={"source": "dashboard"})
        assert r.status_code == 202 and [c.source for c in srv.engine.commands] == ["dashboard"]


def test_STOP_1_STOP_2_the_real_engine_latches_the_watchers_estop_while_the_event_loop_is_held(
    tmp_path,
) -> None:  # noqa: ANN001
    """End to end: the compiled loop takes the watcher's sticky e-stop (vented, fault latched, the source
    recorded) with uvicorn's event loop held; the route answers afterwards with the same submission."""
    with Served(tmp_path, real_engine=True) as srv, socket.create_connection(("127.0.0.1", srv.port)) as conn:
        engine = srv.app.state.engine
        conn.sendall(http("/test/ping", method="GET"))
        answer(conn, b"200")
        until(lambda: srv.watcher.describe()["connections"] >= 1, "the connection to be watched")
        held = srv.hold_the_event_loop()
        post(conn, b'{"source": "dashboard"}')
        until(lambda: engine.progress().state == "fault", "the loop to latch the e-stop")
        snap = engine.snapshot()
        assert snap.trip["cause"] == "estop" and snap.trip["value"] == DASHBOARD
        srv.release.set()
        held.join(30)
        got = answer(conn)
        assert got["source"] == "dashboard" and got["submitted_ns"] == snap.last_stop["submitted_ns"]
        info = httpx.get(f"http://127.0.0.1:{srv.port}/api/engine").json()
        watch = info["api_estop_watch"]
        assert watch["running"] and watch["estops"] == 1 and watch["connections"] >= 1
        assert info["counters"]["estops"] == 1  # one e-stop for one request
