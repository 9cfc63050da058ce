"""The telemetry writer: one thread that drains the engine's telemetry queue into the database.

The control loop never waits on the database: it only puts chunks (≤ 1 s each) on its bounded queue. This
thread takes whatever is there, encodes each chunk (``sessions_db.telemetry``) and commits the batch in one
short transaction, so a ``kill -9`` loses at most the chunk(s) not yet committed (≤ about 1 s). Session
outcomes from ``engine.add_session_listener`` are queued here too and applied *after* the telemetry that
preceded them, so the run's metrics are computed from everything it recorded.
"""

from __future__ import annotations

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
        on_outcome_applied: Callable[[Any], None] | None = None,
    ) -> None:
        self.db, self.source, self.station = db, source, station
        self.batch_max, self.poll_s = batch_max, poll_s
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
        self._drain_all()  # whatever arrived last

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
            while self._busy or not self._outcomes.empty() or not self._source_empty():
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
            if self.source is not None:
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
            except Exception:  # the writer must survive a bad chunk or a database hiccup
                self.errors += 1
                log.exception("telemetry writer step failed")
            finally:
                with self._idle:
                    self._busy = False
                    self._idle.notify_all()

    def _take(self, first: Any) -> list[Any]:
        batch = [first] if first is not None else []
        while self.source is not None and len(batch) < self.batch_max:
            try:
                batch.append(self.source.get_nowait())
            except queue.Empty:
                break
        return batch

    def _step(self, first: Any) -> None:
        batch = self._take(first)
        if batch:
            self._write(batch)
        while True:
            try:
                outcome = self._outcomes.get_nowait()
            except queue.Empty:
                break
            self._drain_all()
            self._apply(outcome)

    def _drain_all(self) -> None:
        while True:
            batch = self._take(None)
            if not batch:
                return
            self._write(batch)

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
        t0 = time.thread_time()
        with self.db.transaction() as s:
            for chunk in batch:
                try:
                    run_id = int(chunk.run_id)
                except (TypeError, ValueError):
                    self.chunks_dropped += 1
                    continue
                if not self._known_running(run_id) or not len(chunk):
                    self.chunks_dropped += 1
                    continue
                if run_id not in self._seq:
                    self._seq[run_id] = runs.next_seq(s, run_id)
                seq = self._seq[run_id]
                self._seq[run_id] = seq + 1
                self.bytes_written += runs.add_telemetry(s, run_id, seq, float(chunk.t0_s), chunk.channels)
                self.chunks_written += 1
                self.samples_written += len(chunk)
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
