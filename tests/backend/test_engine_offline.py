"""``run_plan_offline``: the live loop's code against a virtual clock (deterministic, faster than real time)."""

from __future__ import annotations

import numpy as np
import pytest

from backend.engine import PatientLimits, run_plan_offline
from backend.engine.layout import S_TICKS as S_ELAPSED_TICKS
from control_core.trajectories import Sequence, Sinusoid

PLAN = Sequence(
    [Sinusoid(center_deg=15.0, amplitude_deg=10.0, frequency_hz=0.5, cycles=2, speed_limit_deg_s=120.0)]
)
LIMITS = PatientLimits(0.0, 40.0, 200.0, 6.0)


def stack(chunks, name):
    return np.concatenate([c.channels[name] for c in chunks])


def test_offline_run_completes_in_chunks_of_at_most_one_second_and_returns_weights():
    run = run_plan_offline("off-a", PLAN, LIMITS)
    assert run.outcome.status == "completed" and run.outcome.run_id == "off-a"
    assert all(len(c) <= 1000 for c in run.chunks) and all(c.run_id == "off-a" for c in run.chunks)
    t = stack(run.chunks, "t_s")
    assert t[0] == 0.0 and np.allclose(np.diff(t), 1e-3)
    assert [c.t0_s for c in run.chunks] == [float(c.channels["t_s"][0]) for c in run.chunks]
    w = run.outcome.cmac_weights
    assert w is not None and w.shape[0] == 2 and np.isfinite(w).all() and np.abs(w).sum() > 0
    assert run.outcome.timing_summary["missed_periods"] == 0
    plan_t = stack(run.chunks, "plan_t_s")
    assert (plan_t >= 0).sum() == pytest.approx(PLAN.duration_s * 1000, abs=2)


def test_offline_runs_are_deterministic_and_weights_carry_over():
    a = run_plan_offline("r", PLAN, LIMITS, seed=3)
    b = run_plan_offline("r", PLAN, LIMITS, seed=3)
    assert np.array_equal(stack(a.chunks, "theta_deg"), stack(b.chunks, "theta_deg"))
    c = run_plan_offline("r2", PLAN, LIMITS, seed=3, cmac_weights=a.outcome.cmac_weights)
    assert not np.array_equal(c.outcome.cmac_weights, a.outcome.cmac_weights)


def test_weights_that_do_not_fit_the_controller_are_refused_when_the_plan_is_loaded():
    """Refused by submit(LoadPlan) with the shapes named, before they reach the loop thread (whose install
    would fail, and the run would never start)."""
    from backend.engine.host import WeightsDoNotFit

    with pytest.raises(WeightsDoNotFit, match=r"shape \(2, 100\), expected \(2, \d+\)"):
        run_plan_offline("r", PLAN, LIMITS, cmac_weights=np.zeros((2, 100)))
    with pytest.raises(WeightsDoNotFit, match="non-finite"):
        w = run_plan_offline("r", PLAN, LIMITS).outcome.cmac_weights
        run_plan_offline("r", PLAN, LIMITS, cmac_weights=np.where(w == w, np.nan, w))


def test_compiled_and_python_drivers_run_the_same_period_code():
    fast = run_plan_offline("r", PLAN, LIMITS, compiled=True)
    slow = run_plan_offline("r", PLAN, LIMITS, compiled=False)
    for name in ("theta_deg", "theta_d_deg", "p1_cmd_bar", "p2_cmd_bar", "flags"):
        assert np.allclose(stack(fast.chunks, name), stack(slow.chunks, name), atol=1e-9), name


def test_offline_run_at_2_khz_with_the_500_hz_motion_capture():
    run = run_plan_offline("r", PLAN, LIMITS, rate_hz=2000)
    assert run.outcome.status == "completed", run.outcome.fault_record and run.outcome.fault_record.cause
    assert all(len(c) <= 2000 for c in run.chunks)


def _run_with_stall(compiled: bool, stall_ms: float):
    """A live host on the simulated arm (virtual clock): the plan runs, one stall is injected mid-run."""
    from backend.arms.simulated import SimulatedArm
    from backend.engine.clock import VirtualClock
    from backend.engine.commands import InjectStall, LoadPlan, Start
    from backend.engine.controllers import default_controller_factory
    from backend.engine.host import LoopHost
    from backend.engine.telemetry import Publisher
    from control_core.plant import S_T

    arm = SimulatedArm(control_dt_s=1e-3)
    host = LoopHost(
        arm,
        clock=VirtualClock(),
        controller_factory=default_controller_factory,
        heartbeat_required=False,
        compiled=compiled,
    )
    pub = Publisher(host, None, None)
    pub.chunks = []
    host.begin()
    host.submit(LoadPlan("stall", PLAN, LIMITS))
    host.run_periods(2)
    host.submit(Start())
    for _ in range(3):
        host.run_periods(500)
        pub.poll()
    t_plant0, ticks0 = arm.plant.state[S_T], host.S[S_ELAPSED_TICKS]
    host.submit(InjectStall(stall_ms))
    host.run_periods(100)
    pub.poll()
    pub.flush()
    return host, arm.plant.state[S_T] - t_plant0, host.S[S_ELAPSED_TICKS] - ticks0, pub.chunks


@pytest.mark.parametrize("compiled", [True, False])
def test_WDG_1_the_simulated_arm_lives_through_an_outage_and_the_run_goes_on(compiled):
    host, plant_s, ticks, chunks = _run_with_stall(compiled, 2.0)
    assert host.state_name == "running"
    t = host.timing_summary(session=True)
    assert t["outages"] == 1 and t["missed_periods"] == 2 and t["longest_outage_ms"] == pytest.approx(3.0)
    # 100 periods ran, standing for 102 periods of time: the plant integrated all of it
    assert ticks == 102 and plant_s == pytest.approx(0.102)
    t_s = stack(chunks, "t_s")
    assert np.isclose(np.diff(t_s), 3e-3).sum() == 1  # one row 3 ms after the one before


def test_WDG_1_both_drivers_recover_from_an_outage_identically():
    a = _run_with_stall(True, 2.0)[3]
    b = _run_with_stall(False, 2.0)[3]
    for name in ("theta_deg", "theta_d_deg", "p1_cmd_bar", "p2_cmd_bar", "flags", "t_s"):
        assert np.allclose(stack(a, name), stack(b, name), atol=1e-9), name


def test_WDG_1_a_stall_beyond_the_budget_trips_the_simulated_arm():
    host = _run_with_stall(True, 30.0)[0]
    assert host.state_name == "fault" and host.trip_info()["cause"] == "loop_outage"
    assert host.trip_info()["value"] == pytest.approx(31.0)
