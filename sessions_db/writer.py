"""The telemetry writer: one thread that drains the engine's telemetry queue into the database.

The control loop never waits on the database: it only puts chunks (≤ 1 s each) on its bounded queue. This
thread takes whatever is there, encodes each chunk (``sessions_db.telemetry``) and commits the batch in one
short transaction, so a ``kill -9`` loses at most the chunk(s) not yet committed (≤ about 1 s). Session
outcomes from ``engine.add_session_listener`` are queued here too and applied *after* the telemetry that
preceded them, so the run's metrics are computed from everything it recorded.

Storage trouble (a full disk, an unwritable or unreachable database): nothing is given up. Telemetry that
could not be stored waits in memory (at most ``pending_max`` chunks, about two minutes at 1 kHz; older ones
are dropped past that and counted, and the run's ``samples_expected`` then shows the loss), outcomes and
alarms wait in order, and every ``retry_s`` the writer tries again. ``failing`` names the error meanwhile
(the health check answers 503 and the dashboard shows it); once a write succeeds everything waiting is
stored, the run's outcome with it, and the station is free for the next session.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import select

from sessions_db import runs
from sessions_db.db import Database
from sessions_db.models import SessionRun
from sessions_db.outcomes import TripEvents, apply_outcome, store_alarm

log = logging.getLogger("rehab.telemetry_writer")


class TelemetryWriter:
    """``source``: the engine's telemetry queue (``get(timeout=)``, ``get_nowait()``), or None."""

    def __init__(
        self,
        db: Database,
        source: Any,
        *,
        station: str,
        batch_max: int = 32,
        poll_s: float = 0.2,
        retry_s: float = 1.0,
        pending_max: int = 120,
        on_outcome_applied: Callable[[Any], None] | None = None,
    ) -> None:
        self.db, self.source, self.station = db, source, station
        self.batch_max, self.poll_s, self.retry_s, self.pending_max = batch_max, poll_s, retry_s, pending_max
        self._pending: collections.deque[Any] = collections.deque()  # chunks taken, not yet stored
        self._waiting: collections.deque[Any] = collections.deque()  # outcomes and alarms, not yet stored
        self.failing: str | None = None  # the storage error while writes fail, else None
        self.failing_since: float | None = None  # time.monotonic() of the first failure of this spell
        self.on_outcome_applied = on_outcome_applied
        self._outcomes: queue.Queue[Any] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq: dict[int, int] = {}
        self._running_ids: set[int] = set()
        self._trips = TripEvents()  # one safety event per trip (alarm and outcome, sessions_db.outcomes)
        self._idle = threading.Condition()
        self._busy = False
        self.chunks_written = 0
        self.chunks_dropped = 0
        self.bytes_written = 0
        self.samples_written = 0
        self.cpu_s = 0.0
        self.errors = 0

    # -- lifecycle --------------------------------------------------------------------------------------

    def start(self) -> None:
        # The first run's end computes its metrics with control_core.metrics, whose scipy imports hold
        # the GIL for ~0.5 s: pay that here, at start-up, not in the middle of serving a session.
        import control_core.metrics  # noqa: F401

        self._thread = threading.Thread(target=self._run, name="telemetry-writer", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        try:
            self._step(None)  # whatever arrived last
        except Exception:  # noqa: BLE001 - storage trouble at shutdown: the restart marks the run interrupted
            log.exception("telemetry writer stopped with data it could not store")

    def on_outcome(self, outcome: Any) -> None:
        """Session listener (called off the loop thread): apply after the run's telemetry."""
        self._outcomes.put(outcome)

    def on_alarm(self, alarm: Any) -> None:
        """Alarm listener (ALM-1): stored as a safety event, in order with the telemetry and outcomes."""
        self._outcomes.put(alarm)

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until the queues are empty and written (tests, shutdown, benchmarks)."""
        deadline = time.monotonic() + timeout_s
        with self._idle:
            while (
                self._busy
                or not self._outcomes.empty()
                or not self._source_empty()
                or self._pending
                or self._waiting
            ):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(min(left, 0.05))
        return True

    # -- work -------------------------------------------------------------------------------------------

    def _source_empty(self) -> bool:
        if self.source is None:
            return True
        try:
            return bool(self.source.empty())
        except AttributeError:
            return True

    def _run(self) -> None:
        while not self._stop.is_set():
            first = None
            if self.failing is not None:
                self._stop.wait(self.retry_s)  # storage trouble: try again in a moment, not in a hot loop
            elif self.source is not None:
                try:
                    first = self.source.get(timeout=self.poll_s)
                except queue.Empty:
                    first = None
            elif self._outcomes.empty():
                self._stop.wait(self.poll_s)
            with self._idle:
                self._busy = True
            try:
                self._step(first)
                if self.failing is not None:
                    log.warning("storage works again: everything waiting was stored")
                self.failing = self.failing_since = None
            except Exception as exc:  # the writer must survive a bad chunk or a database hiccup
                self.errors += 1
                if self.failing is None:
                    self.failing_since = time.monotonic()
                    log.exception("telemetry writer cannot store: keeping the data, retrying")
                self.failing = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
            finally:
                with self._idle:
                    self._busy = False
                    self._idle.notify_all()

    @property
    def pending(self) -> tuple[int, int]:
        """(telemetry chunks, outcomes and alarms) waiting to be stored."""
        return len(self._pending), len(self._waiting)

    def _keep(self, batch: list[Any]) -> None:
        """Queue chunks for storing; past ``pending_max`` the oldest are dropped (counted)."""
        self._pending.extend(batch)
        while len(self._pending) > self.pending_max:
            self._pending.popleft()
            self.chunks_dropped += 1

    def _take(self, first: Any) -> list[Any]:
        batch = [first] if first is not None else []
        while self.source is not None and len(batch) < self.batch_max:
            try:
                batch.append(self.source.get_nowait())
            except queue.Empty:
                break
        return batch

    def _step(self, first: Any) -> None:
        self._keep(self._take(first))
        while True:  # in line before storing: each waits for the telemetry taken before it
            try:
                self._waiting.append(self._outcomes.get_nowait())
            except queue.Empty:
                break
        self._store_pending()
        while self._waiting:
            self._drain_all()
            self._apply(self._waiting[0])  # raises on storage trouble: it stays first in line
            self._waiting.popleft()

    def _store_pending(self) -> None:
        while self._pending:
            batch = [self._pending[i] for i in range(min(self.batch_max, len(self._pending)))]
            self._write(batch)  # raises on storage trouble: the batch stays pending
            for _ in batch:
                self._pending.popleft()

    def _drain_all(self) -> None:
        while True:
            batch = self._take(None)
            self._keep(batch)
            if not self._pending:
                return
            self._store_pending()

    def _known_running(self, run_id: int) -> bool:
        if run_id in self._running_ids:
            return True
        with self.db.read_session() as s:
            status = s.scalar(select(SessionRun.status).where(SessionRun.id == run_id))
        if status == "running":
            self._running_ids.add(run_id)
            return True
        return False

    def _write(self, batch: list[Any]) -> None:
        """Store ``batch`` in one transaction; the counters and sequence numbers move only once it is
        committed (a failed batch is written again, whole, with the same numbers)."""
        t0 = time.thread_time()
        seqs: dict[int, int] = {}
        chunks = samples = nbytes = dropped = 0
        with self.db.transaction() as s:
            for chunk in batch:
                try:
                    run_id = int(chunk.run_id)
                except (TypeError, ValueError):
                    dropped += 1
                    continue
                if not self._known_running(run_id) or not len(chunk):
                    dropped += 1
                    continue
                seq = seqs.get(run_id, self._seq.get(run_id))
                if seq is None:
                    seq = runs.next_seq(s, run_id)
                seqs[run_id] = seq + 1
                nbytes += runs.add_telemetry(s, run_id, seq, float(chunk.t0_s), chunk.channels)
                chunks += 1
                samples += len(chunk)
        self._seq.update(seqs)
        self.chunks_written += chunks
        self.samples_written += samples
        self.bytes_written += nbytes
        self.chunks_dropped += dropped
        self.cpu_s += time.thread_time() - t0

    def _apply(self, outcome: Any) -> None:
        if not hasattr(outcome, "status"):  # an engine Alarm
            with self.db.transaction() as s:
                store_alarm(s, outcome, station=self.station, trips=self._trips)
            return
        with self.db.transaction() as s:
            run = apply_outcome(s, outcome, station=self.station, trips=self._trips)
        if run is not None:
            self._running_ids.discard(run.id)
            self._seq.pop(run.id, None)
        if self.on_outcome_applied is not None:
            self.on_outcome_applied(outcome)
