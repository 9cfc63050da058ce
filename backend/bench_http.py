"""The benchmarks' load generator client: one keep-alive HTTP/1.1 connection that sends prepared GETs.

A load generator must cost far less CPU than the server it measures. On a 2-core machine httpx spends
~1-2 ms of CPU per request, as much as the server, so it caps the rate it can offer (``rehab bench loop``
on httpx offered 600 requests/s and got 204 through). This client spends a few tens of µs per request.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from collections.abc import Iterator

ERRORS = (TimeoutError, OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError)
"""What a request on a :class:`Conn` can raise when the server is slow, gone or answers garbage."""


@contextlib.contextmanager
def measuring_switch_interval(seconds: float = 1e-3) -> Iterator[None]:
    """The bench process's GIL switch interval while it measures. Its other threads (the dashboard's
    heartbeat, the e-stop sender) otherwise hold the GIL for up to CPython's 5 ms before the load's
    event loop may read a response, and that wait lands in the measured latency: ``rehab bench api``'s
    read p99 was 52-167 ms with 5 ms and 15-40 ms with 1 ms against the same server.
    The server sets its own (backend.app, the lifespan)."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(min(before, seconds))
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def get_requests(host: str, headers: dict[str, str], urls: list[str]) -> list[bytes]:
    """Prepared ``GET`` requests of ``urls`` for :meth:`Conn.get`."""
    extra = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
    return [f"GET {u} HTTP/1.1\r\nHost: {host}\r\n{extra}\r\n".encode() for u in urls]


class Conn:
    """One keep-alive connection; ``get`` sends a prepared request and reads a Content-Length body."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, host: str, port: int) -> Conn:
        return cls(*await asyncio.open_connection(host, port))

    async def get(self, request: bytes) -> int:
        """The response's status code (its body is read and dropped)."""
        self.writer.write(request)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = 0
        for line in head.split(b"\r\n")[1:]:
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        if length:
            await self.reader.readexactly(length)
        return status

    def close(self) -> None:
        self.writer.close()
