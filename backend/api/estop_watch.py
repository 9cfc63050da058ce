"""The API port's e-stop, seen on its socket by a compiled thread that needs neither the event loop nor the GIL.

Under ``rehab bench loop``'s load (600 requests/s) the event loop holds tens of ms of ready callbacks, and no
socket is read until a pass over them ends; a Python thread beside it waits for the GIL (docs/engine.md).
:class:`EStopWatcher` runs one ``numba.njit(nogil=True)`` call, ``watch``, in a thread of its own. It waits in
``epoll_wait`` (edge-triggered) on every HTTP connection of the API port (registered by
:class:`~backend.api.early_estop.EarlyEStopProtocol` as a ``dup`` of the connection's socket, so its number
is never reused under it). When bytes arrive on a connection that is between requests, it *peeks* at them
(``MSG_PEEK``: uvicorn still reads them as before). If they are a complete ``POST /api/engine/estop`` whose
body is empty or ``{"source": <a listed source>}``, it requests the engine's sticky e-stop (source, time,
then the counter: ``K_ESTOP_SRC``, ``K_ESTOP_T``, ``K_ESTOP_REQ``), which the loop takes at its next period
boundary like a mailbox command. Anything else, including an e-stop with another body, is left to the
protocol and the route, which submit it as before.

One e-stop per request: the watcher marks the connection's slot with the number of the request it saw
(``F_PEND``), after requesting the stop. When the protocol completes a request, it takes the mark only if it
carries that request's number; the route then only audits and answers with the watcher's time and source.
Otherwise it submits the e-stop itself. A mark that raced with the protocol carries a number already
complete and is never taken (at worst the loop sees a second e-stop while already latched, which only
counts). Requests are numbered per slot across connections, so a mark left by a closed connection never
matches the next one's.
"""

# ruff: noqa: SIM110  (explicit loops compile to the tightest numba code)
from __future__ import annotations

import contextlib
import logging
import os
import platform
import select
import socket
import threading
from typing import Any

import numpy as np
from numba.core import types

from backend.api.early_estop import EarlySubmission
from backend.api.engine import ESTOP_BODY_MAX
from backend.engine.core import clock_ns, fence, jit
from backend.engine.layout import ESTOP_SOURCES, K_ESTOP_REQ, K_ESTOP_SRC, K_ESTOP_T

log = logging.getLogger("rehab.estop_watch")

_epoll_wait = types.ExternalFunction(
    "epoll_wait", types.int32(types.int32, types.intp, types.int32, types.int32)
)
_recv = types.ExternalFunction("recv", types.intp(types.int32, types.intp, types.uintp, types.int32))
MSG_PEEK, MSG_DONTWAIT = 0x2, 0x40

SLOTS = 4096  # connection slots, indexed by the dup'd descriptor; a connection on a higher one is not watched
F_LIVE, F_BEGUN, F_DONE, F_PEND, F_PEND_T, F_PEND_SRC = range(6)
NF = 8
C_STOP, C_PEEKS, C_EARLY, C_WAKES = range(4)
NC = 8
MAX_EVENTS = 64
POLL_MS = 250  # the stop flag is also checked on every wake-up (stop() writes to a pipe)
PEEK_BYTES = 2048
# struct epoll_event is packed on x86-64 (12 bytes, data at 4), naturally aligned elsewhere (16, data at 8)
EV_SIZE, EV_DATA = (12, 4) if platform.machine().lower() in ("x86_64", "amd64") else (16, 8)

NOT_ESTOP, LEFT_TO_ROUTE = -1, -2
_PREFIX = np.frombuffer(b"POST /api/engine/estop", dtype=np.uint8)
_SOURCE_KEY = np.frombuffer(b'"source"', dtype=np.uint8)
_VERSION = np.frombuffer(b" HTTP/1.", dtype=np.uint8)  # then 1 or 0
_CL = np.frombuffer(b"content-length", dtype=np.uint8)
_TE = np.frombuffer(b"transfer-encoding", dtype=np.uint8)
_UP = np.frombuffer(b"upgrade", dtype=np.uint8)
_EXPECT = np.frombuffer(b"expect", dtype=np.uint8)
_NAME_LEN = max(len(n) for n in ESTOP_SOURCES)
NAMES = np.zeros((len(ESTOP_SOURCES), _NAME_LEN), dtype=np.uint8)
NAME_LENS = np.array([len(n) for n in ESTOP_SOURCES], dtype=np.int64)
for _i, _n in enumerate(ESTOP_SOURCES):
    NAMES[_i, : len(_n)] = np.frombuffer(_n.encode(), dtype=np.uint8)
API = ESTOP_SOURCES.index("api")


@jit
def _lower(c: int) -> int:
    return c + 32 if 65 <= c <= 90 else c


@jit
def _is_ws(c: int) -> bool:
    return c == 32 or c == 9 or c == 10 or c == 13


@jit
def _equals(buf: np.ndarray, a: int, ref: np.ndarray, n: int) -> bool:
    """buf[a:a + n] equals ref[:n] (the caller has checked that buf holds them)."""
    for k in range(n):
        if buf[a + k] != ref[k]:
            return False
    return True


@jit
def _name_is(buf: np.ndarray, a: int, b: int, name: np.ndarray) -> bool:
    """buf[a:b] equals ``name``, ASCII case-insensitively."""
    if b - a != name.size:
        return False
    for i in range(name.size):
        if _lower(buf[a + i]) != name[i]:
            return False
    return True


@jit
def _is_tchar(c: int) -> bool:
    """An RFC 9110 token character (a header name's)."""
    if 48 <= c <= 57 or 65 <= c <= 90 or 97 <= c <= 122:
        return True
    return c in (33, 35, 36, 37, 38, 39, 42, 43, 45, 46, 94, 95, 96, 124, 126)


@jit
def _skip_ws(buf: np.ndarray, i: int, end: int) -> int:
    while i < end and _is_ws(buf[i]):
        i += 1
    return i


@jit
def body_source(buf: np.ndarray, a: int, b: int, names: np.ndarray, lens: np.ndarray) -> int:
    """The source of an e-stop body buf[a:b] when it is one the route reads the same way for certain: empty
    (or whitespace), ``{}`` or ``{"source": "<listed>"}`` with any whitespace; else ``LEFT_TO_ROUTE``."""
    i = _skip_ws(buf, a, b)
    if i == b:
        return API
    if buf[i] != 123:  # {
        return LEFT_TO_ROUTE
    i = _skip_ws(buf, i + 1, b)
    src = API
    if i < b and buf[i] == 34:  # "source"
        if b - i < _SOURCE_KEY.size or not _equals(buf, i, _SOURCE_KEY, _SOURCE_KEY.size):
            return LEFT_TO_ROUTE
        i = _skip_ws(buf, i + _SOURCE_KEY.size, b)
        if i >= b or buf[i] != 58:  # :
            return LEFT_TO_ROUTE
        i = _skip_ws(buf, i + 1, b)
        if i >= b or buf[i] != 34:
            return LEFT_TO_ROUTE
        j = i + 1
        while j < b and buf[j] != 34 and buf[j] != 92:  # up to the closing quote; an escape: the route's
            j += 1
        if j >= b or buf[j] != 34:
            return LEFT_TO_ROUTE
        src = LEFT_TO_ROUTE
        for n in range(lens.size):
            if j - i - 1 == lens[n] and _equals(buf, i + 1, names[n], lens[n]):
                src = n
        if src < 0:
            return LEFT_TO_ROUTE
        i = _skip_ws(buf, j + 1, b)
    if i >= b or buf[i] != 125:  # }
        return LEFT_TO_ROUTE
    if _skip_ws(buf, i + 1, b) != b:
        return LEFT_TO_ROUTE
    return src


@jit
def match_estop(buf: np.ndarray, n: int, names: np.ndarray, lens: np.ndarray) -> int:
    """What the first request in buf[:n] is: an e-stop with a source the watcher may submit (its
    ``ESTOP_SOURCES`` index), ``NOT_ESTOP``, or an e-stop (or maybe one) left to the protocol and the route
    (``LEFT_TO_ROUTE``: incomplete, chunked, an upgrade, ``Expect``, a body the route must read)."""
    if n < _PREFIX.size + 1:
        return LEFT_TO_ROUTE if n > 0 and buf[0] == 80 else NOT_ESTOP  # 'P': too short to tell
    if not _equals(buf, 0, _PREFIX, _PREFIX.size):
        return NOT_ESTOP
    c = buf[_PREFIX.size]
    if c != 32 and c != 63:  # ' ' or '?': the path is exactly /api/engine/estop
        return NOT_ESTOP
    # the request line: the path, maybe a query, " HTTP/1.x" CRLF
    i = _PREFIX.size
    while i < n and buf[i] != 10:
        i += 1
    if i >= n or buf[i - 1] != 13:
        return LEFT_TO_ROUTE
    v = i - 1 - 9  # where " HTTP/1.x" must start
    if v < _PREFIX.size:
        return LEFT_TO_ROUTE
    for k in range(_PREFIX.size + 1, v):  # the query: visible characters only, as the parser wants
        if buf[k] < 33 or buf[k] > 126:
            return LEFT_TO_ROUTE
    if c == 32 and v != _PREFIX.size:
        return LEFT_TO_ROUTE
    if not _equals(buf, v, _VERSION, _VERSION.size) or (buf[v + 8] != 49 and buf[v + 8] != 48):
        return LEFT_TO_ROUTE
    # headers, up to the empty line
    content_length = 0
    seen_length = False
    i += 1
    while True:
        e = i
        while e < n and buf[e] != 10:
            e += 1
        if e >= n:
            return LEFT_TO_ROUTE  # the headers are not all here yet
        if e == i + 1 and buf[i] == 13:
            i = e + 1  # the body starts here
            break
        if buf[e - 1] != 13:
            return LEFT_TO_ROUTE
        colon = i
        while colon < e and buf[colon] != 58:
            if not _is_tchar(buf[colon]):
                return LEFT_TO_ROUTE  # not a header name the parser takes
            colon += 1
        if colon == i or colon >= e:
            return LEFT_TO_ROUTE
        for k in range(colon + 1, e - 1):
            if (buf[k] < 32 and buf[k] != 9) or buf[k] == 127:
                return LEFT_TO_ROUTE  # a control character in a value: the parser refuses it
        if _name_is(buf, i, colon, _TE) or _name_is(buf, i, colon, _UP) or _name_is(buf, i, colon, _EXPECT):
            return LEFT_TO_ROUTE
        if _name_is(buf, i, colon, _CL):
            if seen_length:
                return LEFT_TO_ROUTE  # two lengths: the parser refuses the request
            seen_length = True
            a = _skip_ws(buf, colon + 1, e - 1)
            if a >= e - 1:
                return LEFT_TO_ROUTE
            value = 0
            while a < e - 1 and 48 <= buf[a] <= 57:
                value = value * 10 + (buf[a] - 48)
                if value > ESTOP_BODY_MAX:
                    return LEFT_TO_ROUTE
                a += 1
            if _skip_ws(buf, a, e - 1) != e - 1:
                return LEFT_TO_ROUTE
            content_length = value
        i = e + 1
    if i + content_length > n:
        return LEFT_TO_ROUTE  # the body is not all here yet
    return body_source(buf, i, i + content_length, names, lens)


@jit
def peek_once(
    fd: int,
    SL: np.ndarray,
    K: np.ndarray,
    CT: np.ndarray,
    buf: np.ndarray,
    names: np.ndarray,
    lens: np.ndarray,
    ts: np.ndarray,
) -> int:
    """Look at what waits on connection ``fd`` (not consuming it); when it is an e-stop the watcher may
    submit, request the sticky e-stop and mark the slot. The source index submitted, or < 0."""
    if fd < 0 or fd >= SL.shape[0] or SL[fd, F_LIVE] == 0:
        return NOT_ESTOP
    done = SL[fd, F_DONE]
    if SL[fd, F_BEGUN] != done or SL[fd, F_PEND] != 0:
        return NOT_ESTOP  # mid-request (its bytes are a body), or a mark not yet taken
    got = _recv(fd, buf.ctypes.data, buf.size, MSG_PEEK | MSG_DONTWAIT)  # type: ignore[call-overload]
    CT[C_PEEKS] += 1
    if got <= 0:
        return NOT_ESTOP
    src = match_estop(buf, got, names, lens)
    if src < 0:
        return src
    t = clock_ns(ts)
    K[K_ESTOP_SRC] = src
    K[K_ESTOP_T] = t
    fence()
    K[K_ESTOP_REQ] += 1  # the loop takes it at its next boundary
    fence()
    SL[fd, F_PEND_T] = t
    SL[fd, F_PEND_SRC] = src
    fence()
    SL[fd, F_PEND] = done + 1  # the number of the request seen, published last
    CT[C_EARLY] += 1
    return src


@jit
def watch(
    epfd: int,
    SL: np.ndarray,
    K: np.ndarray,
    CT: np.ndarray,
    ev32: np.ndarray,
    buf: np.ndarray,
    names: np.ndarray,
    lens: np.ndarray,
    ts: np.ndarray,
) -> int:
    """The watcher thread's whole life, without the GIL: wait for bytes on any connection, peek, repeat."""
    per = EV_SIZE // 4
    off = EV_DATA // 4
    while CT[C_STOP] == 0:
        n = _epoll_wait(epfd, ev32.ctypes.data, MAX_EVENTS, POLL_MS)  # type: ignore[call-overload]
        fence()
        CT[C_WAKES] += 1
        for e in range(n):  # n < 0 (EINTR): none
            if CT[C_STOP] != 0:
                break
            peek_once(ev32[e * per + off], SL, K, CT, buf, names, lens, ts)
    return 0


def _thread_args(epfd: int, SL: np.ndarray, K: np.ndarray, CT: np.ndarray) -> tuple[Any, ...]:
    """``watch``'s arguments: its event and peek buffers are its own."""
    return (
        epfd,
        SL,
        K,
        CT,
        np.zeros(MAX_EVENTS * EV_SIZE // 4, dtype=np.int32),
        np.zeros(PEEK_BYTES, dtype=np.uint8),
        NAMES,
        NAME_LENS,
        np.zeros(2, dtype=np.int64),
    )


def compile_watcher() -> None:
    """Compile (or load from numba's cache) the watcher's kernels: ``watch`` returns at once when stopped."""
    CT = np.zeros(NC, dtype=np.int64)
    CT[C_STOP] = 1
    with select.epoll() as ep:
        watch(*_thread_args(ep.fileno(), np.zeros((1, NF), dtype=np.int64), np.zeros(16, dtype=np.int64), CT))


class Watched:
    """One connection's slot, used by its protocol on the event loop (the watcher reads and marks it)."""

    __slots__ = ("watcher", "fd", "sock")

    def __init__(self, watcher: EStopWatcher, fd: int, sock: socket.socket) -> None:
        self.watcher, self.fd, self.sock = watcher, fd, sock

    def begin(self) -> None:
        """A request's first byte was parsed: until it is complete the watcher does not look."""
        self.watcher.SL[self.fd, F_BEGUN] += 1

    def complete(self) -> EarlySubmission | None:
        """The request is complete: the watcher's submission for it, if it made one (taken once)."""
        row = self.watcher.SL[self.fd]
        number = int(row[F_BEGUN])
        mark = int(row[F_PEND])
        submission = None
        if mark == number:
            submission = EarlySubmission(int(row[F_PEND_T]), ESTOP_SOURCES[int(row[F_PEND_SRC])], None)
        row[F_PEND] = 0
        row[F_DONE] = number
        return submission

    def close(self) -> None:
        self.watcher.unregister(self)


class EStopWatcher:
    """Owns the watcher thread, its epoll and the connections' slots; ``K`` is the engine's counters."""

    def __init__(self, K: np.ndarray) -> None:
        self.K = K
        self.SL = np.zeros((SLOTS, NF), dtype=np.int64)
        self.CT = np.zeros(NC, dtype=np.int64)
        self._lock = threading.Lock()  # registration (event loop) against stop (lifespan)
        self._epoll: select.epoll | None = None
        self._wake: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._open: dict[int, Watched] = {}

    def start(self) -> None:
        self._epoll = select.epoll()
        r, w = os.pipe()
        self._wake = (r, w)
        self._epoll.register(r, select.EPOLLIN)  # its number is never a live slot: only wakes the thread
        args = _thread_args(self._epoll.fileno(), self.SL, self.K, self.CT)
        self._thread = threading.Thread(target=watch, args=args, name="rehab-estop-watch", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def register(self, transport: Any) -> Watched | None:
        """Watch a new connection (its protocol's ``connection_made``); None when it cannot be (then the
        protocol submits its e-stops, as without a watcher)."""
        raw = transport.get_extra_info("socket") if transport is not None else None
        if raw is None:
            return None
        with self._lock:
            if self._epoll is None or not self.running:
                return None
            try:
                sock = socket.socket(raw.family, raw.type, raw.proto, fileno=os.dup(raw.fileno()))
            except OSError:
                return None
            fd = sock.fileno()
            if fd >= SLOTS:
                sock.close()
                return None
            row = self.SL[fd]
            number = max(int(row[F_BEGUN]), int(row[F_DONE])) + 1  # past every mark of an earlier one
            row[F_PEND] = 0
            row[F_BEGUN] = number
            row[F_DONE] = number
            row[F_LIVE] = 1
            try:
                self._epoll.register(fd, select.EPOLLIN | select.EPOLLET)
            except OSError:
                row[F_LIVE] = 0
                sock.close()
                return None
            watched = Watched(self, fd, sock)
            self._open[fd] = watched
            return watched

    def unregister(self, watched: Watched) -> None:
        """The connection is gone (or became a WebSocket): stop watching it and close the duplicate."""
        with self._lock:
            if self._open.get(watched.fd) is not watched:
                return
            del self._open[watched.fd]
            self.SL[watched.fd, F_LIVE] = 0
            self.SL[watched.fd, F_PEND] = 0
            if self._epoll is not None:
                with contextlib.suppress(OSError, ValueError):
                    self._epoll.unregister(watched.fd)
            watched.sock.close()

    def stop(self) -> None:
        with self._lock:
            self.CT[C_STOP] = 1
            if self._wake is not None:
                with contextlib.suppress(OSError):
                    os.write(self._wake[1], b"x")
        if self._thread is not None:
            self._thread.join(5.0)
        with self._lock:
            for watched in list(self._open.values()):
                self.SL[watched.fd, F_LIVE] = 0
                watched.sock.close()
            self._open.clear()
            if self._epoll is not None:
                self._epoll.close()
                self._epoll = None
            if self._wake is not None:
                for fd in self._wake:
                    with contextlib.suppress(OSError):
                        os.close(fd)
                self._wake = None

    def describe(self) -> dict[str, Any]:
        """For ``GET /api/engine``: whether it runs, the connections watched, what it has done."""
        return {
            "running": self.running,
            "connections": len(self._open),
            "estops": int(self.CT[C_EARLY]),
            "peeks": int(self.CT[C_PEEKS]),
            "wakes": int(self.CT[C_WAKES]),
        }
