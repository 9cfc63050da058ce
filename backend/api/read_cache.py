"""Hot reads answered from memory while the database has not changed.

A read of a patient, a plan, a run or a day's schedule cost 1.6-4.3 ms of server CPU on the bench machine,
more than half of it in the ORM: a session, its transaction, the query, loading the rows, validating and
serialising them. The dashboard polls these reads (and ``rehab bench api`` asks for 500 a second while a
session runs), but the records behind them change a few times a minute. So the server keeps each read's
response body, tagged with where the database stood (``Database.data_version``), and builds it again
once that has moved: the count of changes to clinical records (SQLite triggers, migration 0002) for most
reads, and every commit for a read that shows telemetry. A count of commits alone would throw every
entry away each second, when the telemetry writer commits.

Authorisation is not cached apart from the data: an entry's key carries the visibility scope the data
layer applied when it was built ("admin", or the clinician's id), so a request only ever gets an entry
built under its own user's filter; the login itself is checked on every request (``backend.auth``).
Where there is no data version (PostgreSQL, shared with other stations) nothing is cached.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any

from fastapi import Response
from sqlalchemy.orm import Session

from sessions_db.db import DataVersion

MAX_ENTRIES = 4096  # ~1 KB each; past this the cache starts again empty (a rebuild costs one read each)


@dataclass(frozen=True, slots=True)
class Entry:
    """A read's response: ``body`` (JSON) and, for responses that add live state, the public model."""

    body: bytes
    model: Any = None

    def response(self) -> Response:
        return json_response(self.body)


def json_response(body: bytes) -> Response:
    return Response(content=body, media_type="application/json")


class ReadCache:
    """``read(key, build)``: the entry of ``key`` if nothing it shows has changed since it was built, else
    ``build(session)`` on a fresh read session (and kept). ``data_version`` None: never kept."""

    def __init__(
        self, data_version: Callable[[], DataVersion | None] | None, open_session: Callable[[], Session]
    ):
        self._version = data_version or (lambda: None)
        self._open = open_session
        self._entries: dict[Hashable, tuple[int, Entry]] = {}
        self.hits = 0
        self.misses = 0

    def read(
        self, key: Hashable, build: Callable[[Session], Entry], *, shows_telemetry: bool = False
    ) -> Entry:
        """``shows_telemetry``: the read shows what the telemetry writer changes every second (a run's
        sample count), so any commit makes it old; else only a change to a clinical record does."""
        # The version is read before the data: a commit in between leaves the entry tagged older than
        # the data it holds, so it is built again next time, never served stale.
        version = self._version()
        tag = None if version is None else version.commits if shows_telemetry else version.records
        if tag is not None:
            found = self._entries.get(key)
            if found is not None and found[0] == tag:
                self.hits += 1
                return found[1]
        self.misses += 1
        with self._open() as session:
            entry = build(session)
        if tag is not None:
            if len(self._entries) >= MAX_ENTRIES:
                self._entries.clear()
            self._entries[key] = (tag, entry)
        return entry


def scope(user: Any) -> int | str:
    """The visibility scope the data layer applies for ``user``: an admin sees everything, a clinician
    their own patients (sessions_db.patients.visible)."""
    return "admin" if user.role == "admin" else int(user.id)
