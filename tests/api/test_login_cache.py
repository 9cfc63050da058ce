"""backend.auth.LoginCache: one lookup per token at a time, stale entries refreshed off the request path,
and no revoked login put back by a lookup that raced its revocation (Access)."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from backend.auth import LoginCache

LOGIN = ("clinician", 7, "bearer", "last-seen", "csrf")


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Lookups:
    """A lookup the test releases by hand (an asyncio.Event), counting calls."""

    def __init__(self, result: Any = LOGIN) -> None:
        self.calls, self.result = 0, result
        self.release = asyncio.Event()

    async def __call__(self) -> Any:
        self.calls += 1
        await self.release.wait()
        return self.result


def _cached_login() -> tuple[Clock, LoginCache]:
    """A cache (fresh 0.5 s, at most 1 s) holding LOGIN, verified now, and the clock it reads."""
    clock = Clock()
    cache = LoginCache(fresh_s=0.5, max_age_s=1.0, clock=clock)
    cache.put("d", list(LOGIN))
    return clock, cache


def test_concurrent_misses_share_one_lookup() -> None:
    async def main() -> None:
        cache, lookups = LoginCache(clock=Clock()), Lookups()
        waiters = [asyncio.ensure_future(cache.load("d", lookups)) for _ in range(32)]
        await asyncio.sleep(0)
        lookups.release.set()
        assert await asyncio.gather(*waiters) == [LOGIN] * 32
        assert lookups.calls == 1
        entry, stale = cache.get("d")
        assert entry is not None and tuple(entry[:5]) == LOGIN and not stale

    asyncio.run(main())


def test_stale_entry_is_served_while_one_background_lookup_refreshes_it() -> None:
    async def main() -> None:
        clock, cache = _cached_login()
        clock.t += 0.6
        entry, stale = cache.get("d")
        assert entry is not None and stale
        lookups = Lookups(result=(*LOGIN[:3], "seen later", "csrf"))
        refreshes = {cache.refresh_soon("d", lookups) for _ in range(10)}
        assert len(refreshes) == 1  # one background lookup for all ten
        lookups.release.set()
        await refreshes.pop()
        assert lookups.calls == 1
        entry, stale = cache.get("d")
        assert entry is not None and entry[3] == "seen later" and not stale

    asyncio.run(main())


def test_Access_revocation_elsewhere_applies_within_max_age() -> None:
    async def main() -> None:
        clock, cache = _cached_login()
        clock.t += 1.01  # nobody refreshed it: past max_age it is not served at all
        assert cache.get("d") == (None, False)
        cache.put("d", list(LOGIN))
        clock.t += 0.7
        revoked = Lookups(result=None)  # another station revoked the session meanwhile
        revoked.release.set()
        await cache.refresh_soon("d", revoked)
        assert cache.get("d") == (None, False)

    asyncio.run(main())


@pytest.mark.parametrize("revoke", ["drop", "clear"])
def test_Access_lookup_racing_a_revocation_does_not_put_it_back(revoke: str) -> None:
    async def main() -> None:
        cache, lookups = LoginCache(clock=Clock()), Lookups()  # read before the log-out committed
        waiter = asyncio.ensure_future(cache.load("d", lookups))
        await asyncio.sleep(0)
        cache.drop("d") if revoke == "drop" else cache.clear()  # log-out on this server
        lookups.release.set()
        assert await waiter == LOGIN  # the request that was already in flight
        assert cache.get("d") == (None, False)  # but the cache does not resurrect the login

    asyncio.run(main())


def test_a_cancelled_request_does_not_cancel_the_shared_lookup() -> None:
    async def main() -> None:
        cache, lookups = LoginCache(clock=Clock()), Lookups()
        first = asyncio.ensure_future(cache.load("d", lookups))
        second = asyncio.ensure_future(cache.load("d", lookups))
        await asyncio.sleep(0)
        first.cancel()
        lookups.release.set()
        assert await second == LOGIN
        assert lookups.calls == 1 and cache.get("d")[0] is not None

    asyncio.run(main())


def test_bad_ages_are_refused() -> None:
    with pytest.raises(ValueError, match="fresh_s <= max_age_s"):
        LoginCache(fresh_s=2.0, max_age_s=1.0)
