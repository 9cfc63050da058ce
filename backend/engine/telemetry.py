"""Telemetry out of the loop: ring -> chunks (for the data layer) and a live fan-out (WebSocket, viser).

The loop writes one row per period into a preallocated ring and publishes the row counter after the row.
A publisher thread (never the loop) copies new rows out every ``poll_s``, cuts them into
:class:`TelemetryChunk` s of at most 1 s per run, puts them on a bounded queue (a full queue drops the
chunk and counts it: the loop never waits), and hands the newest row to :class:`LiveHub`, which keeps a
short latest-wins queue per subscriber, so a slow or stalled client only loses its own samples.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import queue
import threading
from collections import deque
from typing import Any

import numpy as np

from backend.engine.layout import C_SESSION, C_T, CHANNELS, K_RING_W, LIVE_CHANNELS, STATE_NAMES
from backend.engine.types import TelemetryChunk

#: The fields of a live sample: the layout's live channels (``state`` as its name), and ``run_id``.
LIVE_FIELDS = LIVE_CHANNELS
_LIVE_IDX = [CHANNELS.index(f) for f in LIVE_FIELDS]


def live_sample(row: np.ndarray, run_id: str | None) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for f, i in zip(LIVE_FIELDS, _LIVE_IDX, strict=True):
        v = float(row[i])
        d[f] = v if math.isfinite(v) else None  # JSON has no NaN
    d["state"] = STATE_NAMES[int(d["state"])]
    d["flags"] = int(d["flags"])
    d["run_id"] = run_id
    return d


class Subscription:
    """One consumer of the live stream: a bounded latest-wins queue; ``put`` never blocks."""

    def __init__(self, hub: LiveHub, maxlen: int, loop: asyncio.AbstractEventLoop | None):
        self.hub = hub
        self.q: deque[dict[str, Any]] = deque(maxlen=maxlen)
        self.loop = loop
        self.aevent = asyncio.Event() if loop is not None else None
        self.tevent = threading.Event()
        self.delivered = 0
        self.dropped = 0

    def put(self, sample: dict[str, Any]) -> None:
        if len(self.q) == self.q.maxlen:
            self.dropped += 1
        self.q.append(sample)
        self.tevent.set()
        if self.loop is not None and self.aevent is not None:
            try:
                self.loop.call_soon_threadsafe(self.aevent.set)
            except RuntimeError:  # its event loop is gone
                self.hub.unsubscribe(self)

    def drain(self) -> list[dict[str, Any]]:
        out = []
        while self.q:
            out.append(self.q.popleft())
        self.delivered += len(out)
        return out

    async def next_batch(self, timeout: float | None = None) -> list[dict[str, Any]]:
        """Wait (asyncio) for samples and return all that are queued."""
        assert self.aevent is not None
        if not self.q:
            self.aevent.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.aevent.wait(), timeout)
        return self.drain()

    def latest(self) -> dict[str, Any] | None:
        """Thread consumers (viser): the newest sample, dropping older ones."""
        if not self.q:
            return None
        s = self.q[-1]
        self.q.clear()
        self.delivered += 1
        return s

    def close(self) -> None:
        self.hub.unsubscribe(self)


class LiveHub:
    def __init__(self) -> None:
        self._subs: set[Subscription] = set()
        self._lock = threading.Lock()
        self.published = 0

    def subscribe(self, maxlen: int = 32, loop: asyncio.AbstractEventLoop | None = None) -> Subscription:
        sub = Subscription(self, maxlen, loop)
        with self._lock:
            self._subs.add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subs.discard(sub)

    @property
    def count(self) -> int:
        return len(self._subs)

    def publish(self, sample: dict[str, Any]) -> None:
        with self._lock:
            subs = list(self._subs)
        self.published += 1
        for s in subs:
            s.put(sample)


class Publisher:
    """Copies rows out of the loop's ring (call :meth:`poll` from one thread, never the loop)."""

    def __init__(self, host: Any, out: queue.Queue | None, hub: LiveHub | None, chunk_s: float = 1.0):
        self.host = host
        self.out = out
        self.hub = hub
        self.chunk_n = max(1, int(round(chunk_s * host.rate_hz)))
        self._r = int(host.K[K_RING_W])
        self._buf: list[np.ndarray] = []
        self._buf_n = 0
        self._buf_session = 0
        self._run_t0: dict[int, float] = {}
        self.chunks: list[TelemetryChunk] | None = None  # offline: collect instead of queueing
        self.overruns = 0
        self.closed_session = 0  # every chunk of this session (and earlier ones) has been handed out
        self.chunks_out = 0
        self.chunks_dropped = 0
        self.last_row: np.ndarray | None = None

    def poll(self) -> int:
        """Take the rows written since the last poll; returns how many."""
        host = self.host
        ring = host.RING
        cap = ring.shape[0]
        w = int(host.K[K_RING_W])
        r = self._r
        if w - r > cap:
            self.overruns += w - r - cap
            r = w - cap
        if w == r:
            return 0
        rows = ring[np.arange(r, w) % cap]  # fancy indexing copies
        w2 = int(host.K[K_RING_W])
        if w2 - r > cap:  # the loop lapped rows while we copied them: drop the overwritten ones
            lost = w2 - cap - r
            self.overruns += lost
            rows = rows[lost:]
        self._r = w
        if rows.shape[0]:
            self._chunk(rows)
            self.last_row = rows[-1]
            if self.hub is not None:
                s = int(rows[-1, C_SESSION])
                self.hub.publish(live_sample(rows[-1], host.session_runs.get(s) if s else None))
        return rows.shape[0]

    def _chunk(self, rows: np.ndarray) -> None:
        sess = rows[:, C_SESSION].astype(np.int64)
        i = 0
        n = rows.shape[0]
        while i < n:
            s = int(sess[i])
            j = i
            while j < n and sess[j] == s:
                j += 1
            if s != self._buf_session:
                self.flush()
                if self._buf_session:
                    self.closed_session = max(self.closed_session, self._buf_session)
                self._buf_session = s
            if s:
                part = rows[i:j]
                if s not in self._run_t0:
                    self._run_t0[s] = float(part[0, C_T])
                while part.shape[0]:
                    room = self.chunk_n - self._buf_n
                    self._buf.append(part[:room])
                    self._buf_n += min(room, part.shape[0])
                    part = part[room:]
                    if self._buf_n >= self.chunk_n:
                        self.flush()
            i = j

    def flush(self) -> None:
        if not self._buf:
            return
        rows = np.concatenate(self._buf)
        self._buf, self._buf_n = [], 0
        s = self._buf_session
        run_id = self.host.session_runs.get(s)
        if run_id is None:
            return
        t0_run = self._run_t0.get(s, float(rows[0, C_T]))
        channels = {name: rows[:, k].copy() for k, name in enumerate(CHANNELS) if name != "session"}
        channels["t_s"] = np.round(channels["t_s"] - t0_run, 9)
        for a in channels.values():
            a.flags.writeable = False
        chunk = TelemetryChunk(run_id, float(channels["t_s"][0]), channels)
        self.chunks_out += 1
        if self.chunks is not None:
            self.chunks.append(chunk)
        elif self.out is not None:
            try:
                self.out.put_nowait(chunk)
            except queue.Full:
                self.chunks_dropped += 1
