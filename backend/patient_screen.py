"""The patient's screen: session-scoped links and what the patient's page shows (docs/web.md, Patient screen).

A clinician opens a link for one running session run (``POST /api/runs/{run_id}/patient-link``); the
tablet or second monitor facing the patient opens ``/patient#<token>``. The link is its own narrow
credential:

* the token is 32 random bytes (``secrets.token_urlsafe``); only its SHA-256 is kept, in this server's
  memory (:class:`PatientLinks`). It is bound to one run and works only while this station's engine runs
  that run (armed, running, paused or stopping). When the run ends (completed, stopped, tripped by a
  safety stop or an e-stop) the link expires at once and for good: the API answers 410. A server restart
  ends the run anyway (FLT-1: a run left running is recorded as interrupted), and with it every link.
* it reads what the patient's page shows and sends one thing: a pause request. It is never a login: the
  clinician routes look tokens up in the login sessions only, where a patient token does not exist.
* a new link for the same run replaces the previous one (a lost tablet is cut off by opening a new link).

:class:`RepetitionTracker` turns the live samples into the page's game: per repetition a goal (the top of
the block's range), a star when the arm came within reach of it, and the tracking accuracy (how closely
the arm followed the set-point). It keeps O(1) state whatever the plan's length.
"""

from __future__ import annotations

import collections
import datetime as dt
import hashlib
import math
import secrets
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

#: Engine states in which a run is still on: the link works.
ACTIVE_STATES = frozenset({"armed", "running", "paused", "stopping"})
TOKEN_BYTES = 32
TOKEN_MIN, TOKEN_MAX = 32, 64  # characters of a token the lookup accepts (token_urlsafe(32): 43)
_TOKEN_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")
MAX_LINKS = 256  # links kept (live and expired, so an expired one answers 410, not 401); oldest dropped
#: Failed token lookups from one client address: this many in FAIL_WINDOW_S, then 429 until they age out.
FAIL_FREE, FAIL_WINDOW_S = 30, 60.0
#: Pause requests of one link: at most this many in PAUSE_WINDOW_S (a child tapping the button).
PAUSE_FREE, PAUSE_WINDOW_S = 10, 60.0
#: A repetition earns its star when the arm came this close to its goal: the larger of these [deg, share].
REACH_TOL_DEG, REACH_TOL_SHARE = 2.0, 0.15
ACCURACY_SCALE_MIN_DEG = 5.0  # the smallest range the accuracy is measured against [deg]


def digest_of(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def token_shape_ok(token: str) -> bool:
    return TOKEN_MIN <= len(token) <= TOKEN_MAX and set(token) <= _TOKEN_CHARS


def first_name(display_name: str) -> str:
    """The patient's first name for the greeting (the first word of the display name, at most 32 chars)."""
    words = display_name.strip().split()
    return words[0][:32] if words else ""


def _number(v: Any) -> float | None:
    """``v`` as a finite float, or None (a missing channel, NaN sent as null, a non-number)."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


@dataclass
class _Rep:
    block: int
    rep: int
    goal_deg: float
    tol_deg: float
    scale_deg: float
    max_theta: float = -math.inf
    sq_err: float = 0.0
    n: int = 0

    @property
    def reached(self) -> bool:
        return self.max_theta >= self.goal_deg - self.tol_deg

    @property
    def accuracy(self) -> float | None:
        if not self.n:
            return None
        rms = math.sqrt(self.sq_err / self.n)
        return max(0.0, 1.0 - rms / self.scale_deg)


class RepetitionTracker:
    """Repetitions, goals, stars and tracking accuracy of one run from its live samples.

    ``sequence``: the run's plan (``control_core.trajectories.Sequence``). Samples are fed in time order;
    any sample not newer than the last one taken is skipped, so several pages feeding the same tracker
    count each sample once. Samples outside the plan (the approach to the start pose, ``plan_t_s`` < 0)
    are not counted."""

    def __init__(self, sequence: Any) -> None:
        self.sequence = sequence
        self.blocks = len(sequence.blocks)
        self.repetitions_total = sum(int(b.repetitions) for b in sequence.blocks)
        self._goals = []
        for b in sequence.blocks:
            lo, hi = b.range_deg()
            span = hi - lo
            self._goals.append(
                (hi, max(REACH_TOL_DEG, REACH_TOL_SHARE * span), max(ACCURACY_SCALE_MIN_DEG, span))
            )
        self.last_t = -math.inf
        self.current: _Rep | None = None
        self.done = 0  # repetitions finished
        self.stars = 0
        self.last_accuracy: float | None = None
        self._lock = threading.Lock()

    def _rep(self, block: int, rep: int) -> _Rep:
        goal, tol, scale = self._goals[block]
        return _Rep(block, rep, goal, tol, scale)

    def feed(self, samples: Iterable[dict[str, Any]]) -> None:
        with self._lock:
            for s in samples:
                values = [_number(s.get(k)) for k in ("t_s", "plan_t_s", "theta_deg", "theta_d_deg")]
                if None in values:
                    continue
                t, pt, th, thd = (float(v) for v in values if v is not None)
                if t <= self.last_t:
                    continue
                self.last_t = t
                if pt < 0:
                    continue
                block, rep = self.sequence.segment_at(pt)
                cur = self.current
                if cur is None or (cur.block, cur.rep) != (block, rep):
                    if cur is not None:
                        self._finish(cur)
                    cur = self.current = self._rep(block, rep)
                cur.max_theta = max(cur.max_theta, th)
                cur.sq_err += (thd - th) ** 2
                cur.n += 1

    def _finish(self, rep: _Rep) -> None:
        self.done += 1
        self.stars += rep.reached
        self.last_accuracy = rep.accuracy

    def summary(self) -> dict[str, Any]:
        with self._lock:
            cur = self.current
            return {
                "blocks": self.blocks,
                "block": cur.block + 1 if cur else None,
                "repetition": cur.rep + 1 if cur else None,
                "repetitions": int(self.sequence.blocks[cur.block].repetitions) if cur else None,
                "repetitions_total": self.repetitions_total,
                "repetitions_done": self.done,
                "goal_deg": cur.goal_deg if cur else None,
                "goal_reached": bool(cur.reached) if cur else False,
                # the star of the repetition under way counts as soon as it is earned
                "stars": self.stars + (1 if cur is not None and cur.reached else 0),
                "accuracy": self.last_accuracy,
                "accuracy_now": cur.accuracy if cur else None,
            }


@dataclass
class PatientLink:
    digest: str
    run_id: int
    created_by: int
    created_at: dt.datetime
    first_name: str
    range_deg: tuple[float, float]
    tracker: RepetitionTracker | None
    replaced: bool = False
    ended: dict[str, Any] | None = None  # how the run ended, once the link has expired
    pause_requests: int = 0
    last_pause_request_at: dt.datetime | None = None
    pause_pending: bool = False  # asked, and the clinician has not resumed since
    seen_paused: bool = False
    pause_times: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=PAUSE_FREE)
    )

    @property
    def expired(self) -> bool:
        return self.replaced or self.ended is not None


class LinkRefused(Exception):
    """A token that does not open a view: ``status`` 401 (unknown), 410 (expired) or 429 (too many)."""

    def __init__(self, status: int, detail: str, link: PatientLink | None = None, retry_after_s: int = 0):
        super().__init__(detail)
        self.status, self.detail, self.link, self.retry_after_s = status, detail, link, retry_after_s


class PatientLinks:
    """This server's patient links (only each token's SHA-256 is kept), thread-safe."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._by_digest: collections.OrderedDict[str, PatientLink] = collections.OrderedDict()
        self._by_run: dict[int, str] = {}
        self._failures: dict[str, collections.deque[float]] = {}
        self._lock = threading.Lock()
        self._clock = clock

    def create(
        self,
        run_id: int,
        *,
        created_by: int,
        now: dt.datetime,
        first_name: str,
        range_deg: tuple[float, float],
        sequence: Any,
    ) -> tuple[str, PatientLink]:
        """A new link for ``run_id`` (replacing the run's previous one): (token, link)."""
        token = secrets.token_urlsafe(TOKEN_BYTES)
        tracker = RepetitionTracker(sequence) if sequence is not None else None
        link = PatientLink(digest_of(token), run_id, created_by, now, first_name, range_deg, tracker)
        with self._lock:
            old = self._by_run.get(run_id)
            if old is not None and old in self._by_digest:
                self._by_digest[old].replaced = True
            self._by_digest[link.digest] = link
            self._by_run[run_id] = link.digest
            while len(self._by_digest) > MAX_LINKS:
                _, dropped = self._by_digest.popitem(last=False)
                if self._by_run.get(dropped.run_id) == dropped.digest:
                    del self._by_run[dropped.run_id]
        return token, link

    def for_run(self, run_id: int) -> PatientLink | None:
        with self._lock:
            digest = self._by_run.get(run_id)
            return self._by_digest.get(digest) if digest else None

    def lookup(self, token: str, address: str) -> PatientLink:
        """The link of ``token``; :class:`LinkRefused` 401 for a token that is not one, 429 when this
        address has sent too many such tokens lately. An expired link is returned (the caller answers
        410 with how the run ended)."""
        now = self._clock()
        with self._lock:
            fails = self._failures.get(address)
            if fails is not None:
                while fails and fails[0] < now - FAIL_WINDOW_S:
                    fails.popleft()
                if len(fails) >= FAIL_FREE:
                    wait = int(math.ceil(fails[0] + FAIL_WINDOW_S - now))
                    raise LinkRefused(
                        429,
                        f"too many invalid patient screen links from this address: wait {wait} s",
                        retry_after_s=max(wait, 1),
                    )
            link = self._by_digest.get(digest_of(token)) if token_shape_ok(token) else None
            if link is None:
                if len(self._failures) > 10_000:
                    self._failures.clear()
                self._failures.setdefault(address, collections.deque()).append(now)
                raise LinkRefused(
                    401,
                    "this patient screen link is not valid: ask the therapist for a new one "
                    "(it may be mistyped, or from before the server restarted)",
                )
            return link

    def pause_allowed(self, link: PatientLink) -> tuple[bool, int]:
        """Whether ``link`` may send one more pause request now (and the seconds to wait if not)."""
        now = self._clock()
        with self._lock:
            times = link.pause_times
            if len(times) >= PAUSE_FREE and times[0] > now - PAUSE_WINDOW_S:
                return False, max(1, int(math.ceil(times[0] + PAUSE_WINDOW_S - now)))
            times.append(now)
            return True, 0


def refresh(link: PatientLink, snapshot: Any) -> None:
    """Expire ``link`` if the engine (``snapshot``, None when there is none) no longer runs its run, keeping
    how it ended; and settle a pause request the clinician has answered by resuming."""
    if link.ended is not None:
        return
    mine = snapshot is not None and str(snapshot.run_id) == str(link.run_id)
    if not mine or snapshot.state not in ACTIVE_STATES:
        trip = (snapshot.trip or None) if mine else None
        cause = trip.get("cause") if isinstance(trip, dict) else None
        link.ended = {"estop": cause == "estop", "safety_stop": trip is not None, "cause": cause}
        link.pause_pending = False
        return
    if link.pause_pending:
        if snapshot.state == "paused":
            link.seen_paused = True
        elif snapshot.state == "running" and link.seen_paused:
            link.pause_pending = link.seen_paused = False
