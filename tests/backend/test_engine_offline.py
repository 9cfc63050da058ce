"""``run_plan_offline``: the live loop's code against a virtual clock (deterministic, faster than real time)."""

from __future__ import annotations

import numpy as np
import pytest

from backend.engine import PatientLimits, run_plan_offline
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
