"""The engine's protocol (backend.engine.contract.EngineHandle): the real engine and the tests' fake share it.

mypy checks the conformance statically (``make lint``; the conformance functions in the contract module
and in fake_engine.py); these tests check the same at run time, so a member renamed on one side only fails
the suite too.
"""

from __future__ import annotations

import inspect

import pytest
from fake_engine import FakeEngine

from backend.engine.contract import EngineHandle, LiveFeed, LiveSubscription
from backend.engine.engine import Engine
from backend.engine.telemetry import LiveHub, Subscription
from backend.settings import load_settings


def _members(proto: type) -> list[str]:
    return sorted(
        n
        for n, v in vars(proto).items()
        if not n.startswith("_") and (inspect.isfunction(v) or isinstance(v, property))
    )


def _params(fn: object) -> list[tuple[str, object]]:
    sig = inspect.signature(fn)  # type: ignore[arg-type]
    return [(p.name, p.default) for p in sig.parameters.values() if p.name != "self"]


def test_the_protocol_names_what_the_api_uses() -> None:
    assert _members(EngineHandle) == [
        "add_alarm_listener",
        "add_session_listener",
        "arm_name",
        "live",
        "progress",
        "request_estop",
        "snapshot",
        "start",
        "stop",
        "submit",
        "telemetry",
    ]


@pytest.mark.parametrize("impl", [Engine, FakeEngine], ids=["real", "fake"])
def test_an_engine_has_every_method_of_the_protocol_with_its_parameters(impl: type) -> None:
    for name in _members(EngineHandle):
        member = vars(EngineHandle)[name]
        if isinstance(member, property):
            continue  # attributes: checked on instances below
        got = getattr(impl, name, None)
        assert callable(got), f"{impl.__name__} has no method {name}"
        want = _params(member)
        have = _params(got)
        assert [n for n, _ in have[: len(want)]] == [n for n, _ in want], (impl.__name__, name, have)
        extra = have[len(want) :]
        assert all(d is not inspect.Parameter.empty for _, d in extra), (impl.__name__, name, extra)


def test_the_real_and_fake_engines_are_engine_handles() -> None:
    real = Engine(load_settings(), arm_factory=lambda: None)  # built, not started: no loop runs
    fake = FakeEngine()
    for engine in (real, fake):
        assert isinstance(engine, EngineHandle), type(engine).__name__
        assert isinstance(engine.arm_name, str)
    assert _params(LiveHub.subscribe)[:2] == _params(LiveFeed.subscribe)
    for sub in (Subscription, type(fake.live.subscribe())):
        assert _params(sub.next_batch) == _params(LiveSubscription.next_batch), sub
        assert callable(sub.close)
