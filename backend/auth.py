"""Authentication and authorisation of the clinical API (Access, LOG-2, LOG-3 in docs/safety-requirements.md).

* Passwords: Argon2id (argon2-cffi ``PasswordHasher``, RFC 9106 low-memory profile); an unknown user name
  costs a verification against a dummy hash too, so timing does not reveal which names exist.
* Browser: ``POST /api/auth/login`` opens a server-side session (table ``auth_sessions``, only the SHA-256
  of the token is stored) and sets it in an ``HttpOnly; SameSite=Strict`` cookie (``Secure`` when served
  over TLS). State-changing requests authenticated by the cookie must echo the CSRF token (returned by the
  login and set in the readable ``rehab_csrf`` cookie) in the ``X-CSRF-Token`` header.
* API clients: ``POST /api/auth/token`` returns a bearer token (``Authorization: Bearer ...``); no CSRF
  check applies since browsers never attach it by themselves.
* Sessions are revocable (log-out, password change, deactivation) and end after ``inactivity_logout_min``
  without a request (the clock is injected, see ``ClinicalState.clock``). ``last_seen_at`` is written at
  most every ``TOUCH_EVERY_S`` so reads stay read-only; the inactivity bound is exact to that interval.
* Log-ins are throttled per user name + client address and per client address with growing delays,
  shared through the database (:class:`LoginThrottle`); the client address is the TCP peer's unless it is
  a configured proxy (``trusted_proxies``). Hashes run at most ``login_hash_concurrency`` at a time, in a
  worker thread, never inside a database transaction (:class:`HashGate`).
* Nothing here logs or audits a password, a token or a patient identifier (LOG-3).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import hashlib
import hmac
import ipaddress
import logging
import math
import secrets
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated, Any

import anyio
import anyio.to_thread
from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from fastapi import Depends, HTTPException, Request, status
from starlette.concurrency import run_in_threadpool

from backend.api.deps import UNSAFE_METHODS, ClinicalState
from sessions_db import audit, throttle
from sessions_db.clinicians import lookup_login, revoke_auth_session, touch_auth_session
from sessions_db.models import Clinician

log = logging.getLogger("rehab.auth")
SESSION_COOKIE = "rehab_session"
CSRF_COOKIE = "rehab_csrf"
CSRF_HEADER = "X-CSRF-Token"
TOUCH_EVERY_S = 30.0
_AUTH_SCOPE_KEY = "rehab.auth"  # the request's AuthContext, once authenticated

HASHER = PasswordHasher()  # Argon2id, t=3, m=64 MiB, p=4 (argon2-cffi defaults, RFC 9106)
_DUMMY_HASH: str | None = None


def hash_password(password: str) -> str:
    return HASHER.hash(password)


def verify_password(password_hash: str | None, password: str) -> bool:
    """Constant-work check; ``password_hash=None`` (unknown user) still runs one verification."""
    global _DUMMY_HASH
    if password_hash is None:
        if _DUMMY_HASH is None:
            _DUMMY_HASH = HASHER.hash(secrets.token_urlsafe(16))
        password_hash, ok_if_match = _DUMMY_HASH, False
    else:
        ok_if_match = True
    try:
        HASHER.verify(password_hash, password)
        return ok_if_match
    except (VerificationError, InvalidHashError):
        return False


PASSWORD_MIN, PASSWORD_MAX = 10, 256
#: Passwords of ten or more characters that lists of leaked passwords start with (compared lower-case).
COMMON_PASSWORDS = frozenset(
    {
        "1234567890", "12345678910", "0123456789", "0987654321", "1111111111", "123456789a", "a123456789",
        "1q2w3e4r5t", "q1w2e3r4t5", "1qaz2wsx3edc", "zaq12wsxcde", "qwertyuiop", "qwerty1234", "qwerty12345",
        "qwerty123456", "asdfghjkl1", "password12", "password123", "password1234", "password!!", "passw0rd123",
        "p@ssw0rd123", "iloveyou123", "welcome123", "welcome1234", "letmein123", "changeme123", "trustno1234",
        "sunshine123", "football123", "baseball123", "superman123", "princess123", "dragon12345",
        "monkey12345", "abcdefghij", "abc1234567", "abcd123456", "administrator", "admin12345",
        "admin123456", "rehab12345", "rehabpam123", "hospital123", "clinic12345",
    }
)  # fmt: skip


def password_problem(password: str, username: str) -> str | None:
    """Why ``password`` is not acceptable for ``username`` (None: it is): at least ten characters, not
    the user name, not a character or two repeated, not one of the commonest passwords."""
    if not PASSWORD_MIN <= len(password) <= PASSWORD_MAX:
        return f"the password must have {PASSWORD_MIN} to {PASSWORD_MAX} characters"
    low = password.lower()
    if username and username.lower() in (low, low[::-1]):
        return "the password must not be the user name"
    if len(set(low)) < 4:
        return "the password must not be one character or a few repeated"
    if low in COMMON_PASSWORDS:
        return "this password is one of the commonest: choose another"
    return None


def new_token() -> tuple[str, str]:
    """A fresh random token and the SHA-256 hex digest that the database stores."""
    token = secrets.token_urlsafe(32)
    return token, sha256(token)


def sha256(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def client_address(request: Request) -> str:
    """The client's address: the TCP peer's, or, from a configured proxy only, the one it forwarded
    (``trusted_proxies``: the app's proxy-headers middleware rewrites the peer before this runs)."""
    host = request.client.host if request.client else ""
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        return host[:64] or "?"


#: Five failed log-ins of one account from one address are free, twenty of any accounts from one address;
#: each failure past that doubles the wait before the next try from there (1 s, 2 s, 4 s, ..., 15 min).
PER_ACCOUNT = throttle.Rule(free=5)
PER_ADDRESS = throttle.Rule(free=20)


class LoginThrottle:
    """Growing delays after failed log-ins, per user name + client address and per client address, kept in
    the database (``sessions_db.throttle``) so the stations of one database share them.

    A wrong password from one address never delays the right one from another: an attacker can slow
    their own tries, not lock a clinician out. The per-address key bounds guessing across user names.
    """

    def __init__(
        self,
        per_account: throttle.Rule = PER_ACCOUNT,
        per_address: throttle.Rule = PER_ADDRESS,
        forget_after_s: float = 86_400.0,
    ) -> None:
        self.per_account, self.per_address, self.forget_after_s = per_account, per_address, forget_after_s

    @staticmethod
    def keys(username: str, address: str) -> tuple[str, str]:
        return f"u:{username.lower()}|a:{address}", f"a:{address}"

    def wait_s(self, session: Any, username: str, address: str, now: dt.datetime) -> float:
        return throttle.wait_s(session, self.keys(username, address), now, self.forget_after_s)

    def failed(self, session: Any, username: str, address: str, now: dt.datetime) -> float:
        account, addr = self.keys(username, address)
        rules = {account: self.per_account, addr: self.per_address}
        return throttle.record_failure(session, rules, now, self.forget_after_s)

    def succeeded(self, session: Any, username: str, address: str) -> None:
        throttle.clear(session, self.keys(username, address)[0])


class HashGate:
    """At most ``concurrency`` password hashes at once, each in a worker thread off the event loop, and
    at most ``max_waiting`` log-ins queued for one: a flood of log-ins slows log-ins, not the rest."""

    def __init__(self, concurrency: int = 1, max_waiting: int = 32) -> None:
        self.concurrency, self.max_waiting = concurrency, max_waiting
        self._limiter: anyio.CapacityLimiter | None = None

    @property
    def limiter(self) -> anyio.CapacityLimiter:
        if self._limiter is None:  # created on the event loop that uses it
            self._limiter = anyio.CapacityLimiter(self.concurrency)
        return self._limiter

    def full(self) -> bool:
        return self.limiter.statistics().tasks_waiting >= self.max_waiting

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await anyio.to_thread.run_sync(fn, *args, limiter=self.limiter)


@dataclass(frozen=True)
class AuthContext:
    user: Clinician
    auth_session_id: int
    kind: str  # cookie | bearer
    token_sha256: str = ""


_UNAUTHENTICATED = {"WWW-Authenticate": "Bearer"}


def _unauthorised(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail=detail, headers=_UNAUTHENTICATED)


class LoginCache:
    """Recently verified logins (token digest -> clinician and session), for at most ``max_age_s``.

    Saves the session lookup on most requests. Revocations made by this server (log-out, inactivity,
    deactivation, password change) take effect at once (the entries are dropped); one made by *another*
    station sharing the database takes effect within ``max_age_s``.

    An entry older than ``fresh_s`` is still served while one lookup refreshes it in the background, and
    concurrent misses of one token share one lookup: under load, an entry expiring had sent every request
    in flight (32 in the API bench) to the threadpool for the same database read at once, once a second.
    A lookup that started before a drop or clear does not put its (possibly revoked) result back.
    """

    def __init__(
        self,
        fresh_s: float = 0.5,
        max_age_s: float = 1.0,
        max_entries: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0.0 < fresh_s <= max_age_s:
            raise ValueError(f"LoginCache needs 0 < fresh_s <= max_age_s, got {fresh_s} and {max_age_s}")
        self.fresh_s, self.max_age_s, self.max_entries = fresh_s, max_age_s, max_entries
        self._clock = clock
        self._d: dict[str, list[Any]] = {}
        self._lock = threading.Lock()
        self._generation = 0  # bumped by drop and clear: a lookup begun before must not store its result
        self._inflight: dict[str, asyncio.Task[Any]] = {}  # touched only on the event loop

    def get(self, digest: str) -> tuple[list[Any] | None, bool]:
        """(entry or None, whether it is older than ``fresh_s`` and wants a refresh)."""
        with self._lock:
            e = self._d.get(digest)
            age = self._clock() - e[-1] if e is not None else math.inf
            if age > self.max_age_s:
                return None, False
            return e, age > self.fresh_s

    def put(self, digest: str, entry: list[Any], generation: int | None = None) -> None:
        with self._lock:
            if generation is not None and generation != self._generation:
                return  # dropped or cleared while it was being looked up
            if len(self._d) >= self.max_entries:
                self._d.clear()
            self._d[digest] = [*entry, self._clock()]

    def drop(self, digest: str) -> None:
        with self._lock:
            self._generation += 1
            self._d.pop(digest, None)

    def clear(self) -> None:
        with self._lock:
            self._generation += 1
            self._d.clear()

    async def load(self, digest: str, lookup: Callable[[], Awaitable[Any]]) -> Any:
        """The login of ``digest`` from ``lookup()`` (None: not a live login), one lookup per digest at a
        time; the result is cached (or the entry dropped). A cancelled caller does not cancel it."""
        return await asyncio.shield(self._start(digest, lookup))

    def refresh_soon(self, digest: str, lookup: Callable[[], Awaitable[Any]]) -> asyncio.Task[Any]:
        """Refresh ``digest``'s entry in the background unless a lookup for it is already running; the
        refresh (requests do not wait for it)."""
        task = self._start(digest, lookup)
        task.add_done_callback(_log_failed_refresh)
        return task

    def _start(self, digest: str, lookup: Callable[[], Awaitable[Any]]) -> asyncio.Task[Any]:
        task = self._inflight.get(digest)
        if task is None:
            with self._lock:
                generation = self._generation  # now, not when the task first runs
            task = asyncio.ensure_future(self._run(digest, lookup, generation))
            self._inflight[digest] = task
        return task

    async def _run(self, digest: str, lookup: Callable[[], Awaitable[Any]], generation: int) -> Any:
        try:
            found = await lookup()
            if found is None:
                self.drop(digest)
            else:
                self.put(digest, list(found), generation)
            return found
        finally:
            self._inflight.pop(digest, None)


def _log_failed_refresh(task: asyncio.Task[Any]) -> None:
    if not task.cancelled() and task.exception() is not None:  # the next miss looks it up again
        log.warning("background login refresh failed: %s", task.exception())


def _lookup(clinical: Any, digest: str) -> Any:
    with clinical.db.engine.connect() as conn:
        return lookup_login(conn, digest)


def _log_off_inactive(clinical: Any, user: Clinician, sid: int, idle_s: float, now: dt.datetime) -> None:
    with clinical.db.transaction() as s:
        revoke_auth_session(s, sid, now)
        audit.record(
            s,
            actor_id=user.id,
            action="auth.logout_inactivity",
            entity="clinician",
            entity_id=user.id,
            new={"idle_s": round(idle_s)},
            at=now,
        )


def _touch(clinical: Any, sid: int, now: dt.datetime) -> None:
    with clinical.db.transaction() as s:
        touch_auth_session(s, sid, now)


def request_token(request: Request) -> tuple[str, str]:
    header = request.headers.get("authorization", "")
    if header[:7].lower() == "bearer ":
        return header[7:].strip(), "bearer"
    return request.cookies.get(SESSION_COOKIE, ""), "cookie"


async def authenticate(request: Request, clinical: ClinicalState, now: dt.datetime) -> AuthContext:
    """Authenticate the request (bearer token or session cookie); async so that a cached login costs
    no threadpool hop, database work runs in the threadpool."""
    token, kind = request_token(request)
    if not token or len(token) > 128:
        raise _unauthorised("not logged in")
    digest = sha256(token)
    cache: LoginCache = clinical.login_cache

    def lookup() -> Awaitable[Any]:
        return run_in_threadpool(_lookup, clinical, digest)

    entry, wants_refresh = cache.get(digest)
    if entry is None:
        found = await cache.load(digest, lookup)
        if found is None:
            raise _unauthorised("session expired or revoked: log in again")
        entry = cache.get(digest)[0] or [*found, 0.0]
    elif wants_refresh:
        cache.refresh_soon(digest, lookup)
    user, sid, row_kind, last_seen, csrf = entry[:5]
    if row_kind != kind or not user.active:
        raise _unauthorised("session expired or revoked: log in again")
    idle_s = (now - last_seen).total_seconds()
    if idle_s > clinical.inactivity_s:
        cache.drop(digest)
        await run_in_threadpool(_log_off_inactive, clinical, user, sid, idle_s, now)
        raise _unauthorised("logged off after inactivity: log in again")
    if kind == "cookie" and request.method in UNSAFE_METHODS:
        sent = request.headers.get(CSRF_HEADER, "")
        if not csrf or not sent or not hmac.compare_digest(sha256(sent), csrf):
            raise HTTPException(status.HTTP_403_FORBIDDEN, detail=f"missing or wrong {CSRF_HEADER} header")
    if idle_s > TOUCH_EVERY_S:
        entry[3] = now  # before the write: the requests in flight beside this one must not write it too
        await run_in_threadpool(_touch, clinical, sid, now)
    return AuthContext(user=user, auth_session_id=sid, kind=kind, token_sha256=digest)


async def get_auth(request: Request) -> AuthContext:
    """The request's login, authenticated once per request. The auth dependencies take only the request:
    FastAPI spends tens of µs resolving each dependency, and the chain user -> login -> clinical state,
    clock cost ~0.2 ms of a cached read's 1.1-1.6 ms of CPU here (docs/data.md)."""
    done = request.scope.get(_AUTH_SCOPE_KEY)
    if done is None:
        clinical = request.app.state.clinical
        done = request.scope[_AUTH_SCOPE_KEY] = await authenticate(request, clinical, clinical.clock())
    return done


AuthDep = Annotated[AuthContext, Depends(get_auth)]


async def get_current_user(request: Request) -> Clinician:
    return (await get_auth(request)).user


CurrentUser = Annotated[Clinician, Depends(get_current_user)]


async def get_admin(request: Request) -> Clinician:
    user = await get_current_user(request)
    if user.role != "admin":
        raise HTTPException(status.HTTP_403_FORBIDDEN, detail="this needs the admin role")
    return user


AdminUser = Annotated[Clinician, Depends(get_admin)]
