"""Keeping the loop's CPU awake on a virtual machine (backend.engine.keep_awake): when it is on, how the
spinner runs (SCHED_IDLE, on the loop's CPU, never at the loop's priority) and that the engine pins and
releases it."""

from __future__ import annotations

import os
import threading

import pytest

from backend.app import make_arm_factory
from backend.engine.engine import Engine
from backend.engine.keep_awake import KeepAwake, decide, under_hypervisor
from backend.settings import load_settings


@pytest.mark.parametrize(
    "mode, realtime, cpus, hypervisor, cpu, why",
    [
        ("auto", True, {0, 1}, True, 1, "on: a virtual machine (auto)"),
        ("auto", True, {0, 1}, False, None, "off: not a virtual machine (auto)"),
        ("auto", False, {0, 1}, True, None, "off: the loop has no real-time priority (auto)"),
        ("auto", True, {3}, True, None, "off: one CPU only (auto)"),
        ("on", False, {2}, False, 2, "on (REHAB_LOOP_KEEP_AWAKE=on)"),
        ("off", True, {0, 1}, True, None, "off (REHAB_LOOP_KEEP_AWAKE=off)"),
        ("on", True, set(), True, None, "off: no CPU to pin the loop to"),
    ],
)
def test_when_the_cpu_is_kept_awake(mode, realtime, cpus, hypervisor, cpu, why) -> None:  # noqa: ANN001
    assert decide(mode, realtime, cpus, hypervisor) == (cpu, why)


def test_an_unknown_mode_is_an_error_naming_it() -> None:
    with pytest.raises(ValueError, match="loop_keep_awake must be one of auto, on, off, not 'sometimes'"):
        decide("sometimes", True, {0, 1}, True)


def test_a_hypervisor_is_read_from_the_cpu_flags(tmp_path) -> None:  # noqa: ANN001
    vm, metal = tmp_path / "vm", tmp_path / "metal"
    vm.write_text("processor\t: 0\nflags\t\t: fpu vme hypervisor lahf_lm\n")
    metal.write_text("processor\t: 0\nflags\t\t: fpu vme lahf_lm\n")
    assert under_hypervisor(str(vm)) and not under_hypervisor(str(metal))
    assert not under_hypervisor(str(tmp_path / "missing"))


def test_the_spinner_runs_at_idle_priority_on_its_cpu_and_stops() -> None:
    cpu = max(os.sched_getaffinity(0))
    awake = KeepAwake(cpu)
    awake.start()
    try:
        spinner = next(t for t in threading.enumerate() if t.name == "rehab-keep-awake")
        assert awake.spinning and awake.error is None
        assert spinner.native_id is not None
        # the spinner sets its own policy first: wait for it (a condition, not a timed wait)
        for _ in range(10_000):
            if os.sched_getscheduler(spinner.native_id) == os.SCHED_IDLE:
                break
            threading.Event().wait(0.001)
        assert os.sched_getscheduler(spinner.native_id) == os.SCHED_IDLE
        assert os.sched_getaffinity(spinner.native_id) == {cpu}
    finally:
        awake.stop()
    assert not awake.spinning


def test_the_engine_pins_its_loop_and_keeps_that_cpu_awake_and_stops_the_spinner() -> None:
    settings = load_settings(viser_port=0, loop_keep_awake="on")
    eng = Engine(settings, make_arm_factory(settings), heartbeat_required=False)
    with eng:
        info = eng.snapshot().loop["keep_awake"]
        cpu = max(os.sched_getaffinity(0))
        assert info == {"on": True, "cpu": cpu, "reason": "on (REHAB_LOOP_KEEP_AWAKE=on)"}
        loop = eng._threads[0]
        assert loop.native_id is not None and os.sched_getaffinity(loop.native_id) == {cpu}
        awake = eng._keep_awake
        assert awake is not None and awake.spinning
    assert not awake.spinning and eng._keep_awake is None
    off = load_settings(viser_port=0, loop_keep_awake="off")
    with Engine(off, make_arm_factory(off), heartbeat_required=False) as eng:
        assert eng.snapshot().loop["keep_awake"]["on"] is False and eng._keep_awake is None
