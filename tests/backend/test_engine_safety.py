"""The safety supervisor and the state machine on a scripted arm with a virtual clock (the IDs of docs/safety-requirements.md).

Every trip must vent within 2 periods: the arm records each output tagged with the period index of the
read before it, so "the fault appears in read k" -> "first vented output at k or k+1".
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from engine_doubles import ArrayPlan, reading
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.arms.base import FLAG_DEVICE_VENTED, FLAG_LINK_ERROR
from backend.arms.scripted import ScriptedArm
from backend.engine.clock import VirtualClock
from backend.engine.commands import (
    EStop,
    Heartbeat,
    InjectFault,
    LoadPlan,
    Pause,
    Rearm,
    Resume,
    SetGains,
    Start,
    Stop,
)
from backend.engine.controllers import HoldController
from backend.engine.host import LoopHost
from backend.engine.layout import (
    ESTOP_SOURCES,
    F_VENTED,
    K_ESTOP_REQ,
    K_ESTOP_SRC,
    K_ESTOP_T,
    S_DISCARDED,
    S_ESTOPS,
    S_LAST_CMD_NS,
    S_STOP_LAT_NS,
    S_STOP_SEEN_NS,
    S_THD,
    U_GUARD,
)
from backend.engine.types import PatientLimits

LIMITS = PatientLimits(theta_min_deg=0.0, theta_max_deg=40.0, speed_limit_deg_s=60.0, p_max_bar=4.0)


class Faults:
    """A script whose readings change from period ``k`` on."""

    def __init__(self, theta: float = 10.0):
        self.theta = theta
        self.k: int | None = None
        self.change: dict = {}

    def __call__(self, k, out):
        kw = dict(theta=self.theta, p1=0.5, p2=0.5, flags=0, age=0.0)
        if self.k is not None and k >= self.k:
            kw.update(self.change(k) if callable(self.change) else self.change)
        return reading(k, **kw)

    def at(self, k: int, change) -> None:
        self.k, self.change = k, change


def make_host(script=None, controller=None, heartbeat=False, **kw):
    arm = ScriptedArm(script or Faults())
    ctl = controller or HoldController(1.0, 1.0)
    outcomes, alarms = [], []
    host = LoopHost(
        arm,
        clock=VirtualClock(),
        controller_factory=lambda p: ctl,
        heartbeat_required=heartbeat,
        on_outcome=outcomes.append,
        on_alarm=alarms.append,
        **kw,
    )
    host.outcomes, host.alarm_list = outcomes, alarms  # type: ignore[attr-defined]
    return host, arm


def start_running(host, plan=None, limits=LIMITS, periods=5):
    host.submit(LoadPlan("run-1", plan or ArrayPlan.hold(10.0, 5.0), limits))
    host.run_periods(2)
    assert host.state_name == "armed"
    host.submit(Start())
    host.run_periods(periods)
    assert host.state_name == "running"


def assert_trip_vents(host, arm, k0: int, cause: str) -> None:
    host.run_periods(5)
    assert host.state_name == "fault"
    assert host.trip_info()["cause"] == cause
    first = arm.first_vent_after(k0)
    assert first is not None and first - k0 <= 1, f"vented at read {first}, fault appeared at read {k0}"
    assert all(o.vented for o in arm.outputs if o.k >= first)
    assert host.outcomes[-1].status == "stopped_by_safety"


# -- start-up ----------------------------------------------------------------------------------------------


def test_FLT_1_starts_vented_and_disarmed():
    host, arm = make_host()
    host.run_periods(20)
    assert host.state_name == "idle"
    assert arm.outputs and all(o.vented for o in arm.outputs)


# -- stops -----------------------------------------------------------------------------------------------


def test_STOP_2_estop_vents_within_two_periods():
    host, arm = make_host()
    start_running(host)
    assert not arm.outputs[-1].vented
    k = arm.k
    host.submit(EStop("test"))
    assert_trip_vents(host, arm, k + 1, "estop")
    assert host.fault_record().periods_to_vent == 0


def test_STOP_2_stop_vents_within_two_periods_and_ends_as_stopped():
    host, arm = make_host()
    start_running(host)
    k = arm.k
    host.submit(Stop())
    host.run_periods(3)
    first = arm.first_vent_after(k + 1)
    assert first is not None and first - (k + 1) <= 1
    assert host.outcomes[-1].status == "stopped"
    host.run_periods(300)
    assert host.state_name == "idle"


@pytest.mark.parametrize("where", ["idle", "armed", "running", "paused"])
def test_STOP_1_estop_overrides_every_mode(where):
    host, arm = make_host()
    if where != "idle":
        host.submit(LoadPlan("run-1", ArrayPlan.hold(10.0, 5.0), LIMITS))
        host.run_periods(2)
    if where in ("running", "paused"):
        host.submit(Start())
        host.run_periods(3)
    if where == "paused":
        host.submit(Pause())
        host.run_periods(3)
        assert host.state_name == "paused"
    host.submit(EStop())
    host.run_periods(2)
    assert host.state_name == "fault"


@pytest.mark.parametrize("where", ["armed", "running"])
def test_ALM_1_a_trip_that_ends_a_run_is_one_alarm_which_its_outcome_names(where):
    """The clinical layer stores one safety event per trip: the outcome carries the alarm it was sent."""
    host, arm = make_host()
    start_running(host, ArrayPlan.hold(10.0, 0.05))  # an earlier session, completed
    host.run_periods(400)
    assert host.outcomes[-1].status == "completed" and host.outcomes[-1].alarm is None
    host.submit(LoadPlan("run-2", ArrayPlan.hold(10.0, 5.0), LIMITS))
    host.run_periods(2)
    if where == "running":
        host.submit(Start())
        host.run_periods(3)
    host.submit(EStop("test"))
    host.run_periods(2)
    (alarm,) = host.alarm_list
    out = host.outcomes[-1]
    assert (out.run_id, out.status) == ("run-2", "stopped_by_safety" if where == "running" else "aborted")
    assert out.alarm is alarm and alarm.run_id == "run-2" and alarm.code == "estop"
    host.submit(Rearm("dr-test"))
    host.run_periods(2)
    host.submit(EStop("test"))  # idle: an alarm, no run ended
    host.run_periods(2)
    assert len(host.alarm_list) == 2 and host.outcomes[-1] is out


def test_STOP_1_while_latched_no_command_changes_valve_output():
    host, arm = make_host()
    start_running(host)
    host.submit(EStop())
    host.run_periods(3)
    n = len(arm.outputs)
    for cmd in (
        Start(),
        Resume(),
        LoadPlan("run-2", ArrayPlan.hold(10.0, 1.0), LIMITS),
        Start(),
        SetGains(1, 0, 0),
    ):
        host.submit(cmd)
        host.run_periods(3)
    assert host.state_name == "fault"
    assert all(o.vented for o in arm.outputs[n:])


def test_STOP_3_rearm_never_restarts_motion():
    host, arm = make_host()
    start_running(host)
    host.submit(EStop())
    host.run_periods(3)
    host.submit(Rearm("dr-a"))
    host.run_periods(50)
    assert host.state_name == "idle"
    assert all(o.vented for o in arm.outputs[-50:])
    assert ("rearm" in [e[1] for e in host.events]) and host.events[-1][2] in ("dr-a", "run-1")
    host.submit(Start())  # no plan: refused
    host.run_periods(10)
    assert host.state_name == "idle" and arm.outputs[-1].vented
    start_running(host)  # only a new plan and a new start move the arm
    assert not arm.outputs[-1].vented


def test_STOP_4_stop_discards_commands_queued_before_it():
    host, arm = make_host()
    host.submit(LoadPlan("run-1", ArrayPlan.hold(10.0, 5.0), LIMITS))
    host.submit(Start())
    host.submit(Stop())
    host.submit(Heartbeat())
    host.run_periods(10)
    assert host.state_name == "idle"
    assert all(o.vented for o in arm.outputs)
    assert host.S[S_DISCARDED] == 2  # S_DISCARDED: the load and the start


def test_STOP_4_estop_discards_queued_start_in_same_period():
    host, arm = make_host()
    host.submit(LoadPlan("run-1", ArrayPlan.hold(10.0, 5.0), LIMITS))
    host.run_periods(2)
    host.submit(Start())
    host.submit(EStop())
    host.run_periods(5)
    assert host.state_name == "fault" and all(o.vented for o in arm.outputs)


def test_pause_holds_and_resume_continues():
    host, arm = make_host()
    start_running(host, ArrayPlan.ramp(10.0, 20.0, 2.0))
    host.run_periods(500)
    host.submit(Pause())
    host.run_periods(2)
    thd = host.S[S_THD]
    host.run_periods(300)
    assert host.state_name == "paused" and host.S[S_THD] == thd
    host.submit(Resume())
    host.run_periods(10)
    assert host.state_name == "running" and host.S[S_THD] > thd


def test_plan_completes_and_returns_weights_and_timing():
    host, arm = make_host()
    start_running(host, ArrayPlan.hold(10.0, 0.5))
    host.run_periods(700)
    out = host.outcomes[-1]
    assert out.status == "completed"
    assert out.cmac_weights is not None and out.cmac_weights[0] > 400
    assert out.timing_summary["periods"] >= 500 and out.timing_summary["missed_periods"] == 0
    assert arm.outputs[-1].vented


# -- watchdogs -------------------------------------------------------------------------------------------


class DtRecorder(HoldController):
    """HoldController that records the dt and the reference of every step."""

    def __init__(self):
        super().__init__(1.0, 1.0)
        self.dts: list[float] = []
        self.refs: list[float] = []

    def step(self, M, thd, dthd, ddthd, dt_s, U):
        self.dts.append(dt_s)
        self.refs.append(thd)
        super().step(M, thd, dthd, ddthd, dt_s, U)


def test_WDG_1_an_outage_beyond_the_budget_trips_and_tells_the_therapist_what_to_do():
    host, arm = make_host()
    start_running(host)
    budget_ms = host.timing_summary(session=True)["outage_budget_ms"]
    assert 5.0 < budget_ms < 12.0  # LIMITS: 60 deg/s, 4 bar on the default arm model (docs/safety.md)
    host.clock._k = 0
    host.clock.jitter_ns = {3: int((budget_ms + 1.0) * 1e6)}  # the last command holds ~budget + 2 ms
    k0 = arm.k + 3
    assert_trip_vents(host, arm, k0, "loop_outage")
    alarm = host.alarm_list[-1]
    assert alarm.safety_id == "WDG-1"
    held_ms = host.trip_info()["value"]
    assert held_ms == pytest.approx(budget_ms + 2.0, abs=0.01)
    assert f"paused the control loop for {held_ms:.0f} ms" in alarm.message
    assert "the arm was made safe" in alarm.message and "re-arm to continue" in alarm.message
    timing = host.outcomes[-1].timing_summary
    assert timing["outages"] == 1 and timing["longest_outage_ms"] == pytest.approx(held_ms)


def test_WDG_1_an_outage_within_the_budget_is_recorded_and_the_run_goes_on():
    host, arm = make_host()
    start_running(host)
    budget_ms = host.timing_summary(session=True)["outage_budget_ms"]
    host.clock._k = 0
    host.clock.jitter_ns = {3: 4_000_000, 10: 1_100_000}  # 4 and 1 periods skipped
    host.run_periods(30)
    assert host.state_name == "running" and budget_ms > 5.0
    t = host.timing_summary(session=True)
    assert t["outages"] == 2 and t["missed_periods"] == 5
    assert t["longest_outage_ms"] == pytest.approx(5.0) and t["outage_total_ms"] == pytest.approx(7.1)
    live = host.timing_summary(session=False)
    assert live["outages"] == 2 and live["longest_outage_ms"] == pytest.approx(5.0)


def test_WDG_1_lateness_within_a_period_is_no_outage():
    host, arm = make_host()
    start_running(host)
    host.clock._k = 0
    host.clock.jitter_ns = {3: 900_000}
    host.run_periods(10)
    t = host.timing_summary(session=True)
    assert t["outages"] == 0 and t["missed_periods"] == 0 and t["longest_outage_ms"] == 0.0


def test_WDG_1_after_an_outage_the_controller_and_the_reference_use_the_elapsed_time():
    ctl = DtRecorder()
    host, arm = make_host(controller=ctl)
    plan = ArrayPlan(10.0 + 0.001 * np.arange(2000))  # 1 deg/s: one plan sample per ms, 0.001 deg apart
    start_running(host, plan=plan, periods=50)
    assert set(ctl.dts) == {host.dt_s}  # no outage: exactly the nominal period, every step
    n = len(ctl.refs)
    host.clock._k = 0
    host.clock.jitter_ns = {2: 3_000_000}  # the second period from here starts 3 periods late
    host.run_periods(5)
    dts = ctl.dts[n:]
    assert dts[0] == host.dt_s and dts[1] == pytest.approx(4 * host.dt_s) and dts[2] == host.dt_s
    refs = ctl.refs[n - 1 :]
    steps = np.round(np.diff(refs) / 0.001).astype(int)
    assert list(steps[:3]) == [1, 4, 1]  # the reference skipped to where the path is now


def test_WDG_1_the_outage_budget_follows_the_arm_and_the_patients_limits():
    from backend.engine.outage import OUTAGE_BOUND_DEG, budget_for, excursion_deg
    from control_core.plant import PlantParams

    plant = PlantParams()

    def budget(speed=60.0, p_max=6.0, cap=0.045):
        return budget_for(
            plant,
            speed_limit_deg_s=speed,
            speed_margin_deg_s=max(20.0, 0.25 * speed),
            p_max_bar=p_max,
            angle_margin_deg=3.0,
            cap_s=cap,
        )

    b = budget()
    # the worst case at the budget is the bound (bisection), and just past it beyond the bound
    assert b.excursion_deg == pytest.approx(OUTAGE_BOUND_DEG, abs=1e-6)
    assert excursion_deg(b.budget_s * 1.01, b.v_max_deg_s, b.a_max_deg_s2, b.tau_s) > OUTAGE_BOUND_DEG
    assert b.tau_s == plant.valves.tau_s and b.v_max_deg_s == 80.0
    # faster patients and higher pressures move the arm farther: a shorter budget
    assert budget(speed=200.0).budget_s < b.budget_s < budget(speed=30.0).budget_s
    assert b.budget_s < budget(p_max=3.0).budget_s
    assert budget(cap=0.005).budget_s == 0.005  # the configured cap bounds it
    # the speed term alone: v t; the valve lag makes the pressure term grow as t^3 at first
    assert excursion_deg(1e-3, 80.0, 0.0, 0.012) == pytest.approx(0.08)
    assert excursion_deg(1e-4, 0.0, 6e4, 0.012) == pytest.approx(6e4 * 1e-12 / (6 * 0.012), rel=5e-3)


def test_WDG_1_the_outage_cap_is_bounded():
    with pytest.raises(ValueError, match="outage_cap_ms"):
        make_host(outage_cap_ms=50.0)
    with pytest.raises(ValueError, match="outage_cap_ms"):
        make_host(outage_cap_ms=1.0)
    host, _ = make_host(outage_cap_ms=3.0)
    start_running(host)
    assert host.timing_summary(session=True)["outage_budget_ms"] == pytest.approx(3.0)
    from backend.settings import load_settings

    with pytest.raises(ValueError, match="outage_budget_ms .*less than or equal to 45"):
        load_settings(outage_budget_ms=60.0)


def test_WDG_1_an_injected_stall_is_an_outage():
    from backend.engine.commands import InjectStall

    host, arm = make_host()
    start_running(host)
    host.submit(InjectStall(3.0))
    host.run_periods(5)
    t = host.timing_summary(session=True)
    assert host.state_name == "running" and t["outages"] == 1
    assert t["longest_outage_ms"] == pytest.approx(4.0)
    host.submit(InjectStall(40.0))
    host.run_periods(5)
    assert host.state_name == "fault" and host.trip_info()["cause"] == "loop_outage"
    with pytest.raises(ValueError, match="ms="):
        InjectStall(0.0)


def test_WDG_3_stale_sensor_trips():
    f = Faults()
    host, arm = make_host(f)
    start_running(host)
    k0 = arm.k + 1
    f.at(k0, lambda k: {"age": (k - k0 + 1) * 1e-3})
    host.run_periods(10)
    assert host.trip_info()["cause"] == "sensor_stale"
    first = arm.first_vent_after(k0)
    assert first - k0 <= 3 + 1  # age > 3 T first seen at read k0+3; vented in that period


def test_WDG_3_read_exception_counts_as_stale():
    f = Faults()
    host, arm = make_host(f)
    start_running(host)

    def boom(k):
        raise OSError("link down")

    f.at(arm.k + 1, boom)
    k0 = arm.k + 1
    host.run_periods(5)
    assert host.trip_info()["cause"] == "sensor_stale" and host.read_errors >= 1
    assert arm.first_vent_after(k0) - k0 <= 1


def test_WDG_4_heartbeat_loss_is_a_protective_stop():
    host, arm = make_host(heartbeat=True, heartbeat_timeout_s=0.5)
    start_running(host)
    for _ in range(4):  # heartbeats keep it running
        host.run_periods(200)
        host.submit(Heartbeat())
    assert host.state_name == "running"
    k0 = arm.k
    host.run_periods(600)
    assert host.state_name == "fault" and host.trip_info()["cause"] == "heartbeat_lost"
    first = arm.first_vent_after(k0)
    assert 490 <= first - k0 <= 502


class Raising(HoldController):
    def __init__(self, after: int):
        super().__init__()
        self.after = after

    def step(self, *a):
        if self.steps >= self.after:
            raise ZeroDivisionError("boom")
        super().step(*a)


def test_WDG_5_exception_in_control_step_vents_at_once():
    host, arm = make_host(controller=Raising(after=20))
    start_running(host)
    host.run_periods(30)
    assert host.trip_info()["cause"] == "control_exception"
    k_exc = next(o.k for o in arm.outputs if o.vented and o.k > 5)
    # the period whose step raised never reached the valves with a command
    assert not any((not o.vented) and o.k >= k_exc for o in arm.outputs)
    assert "ZeroDivisionError" in host.alarms[-1].message


def test_WDG_5_injected_fault_vents():
    host, arm = make_host()
    start_running(host)
    k = arm.k
    host.submit(InjectFault())
    assert_trip_vents(host, arm, k + 1, "control_exception")


# -- limits ----------------------------------------------------------------------------------------------


class Wild:
    """A controller that outputs whatever hypothesis gives it."""

    def __init__(self, values):
        self.values = list(values)
        self.i = 0

    def reset(self, w):
        pass

    def get_weights(self):
        return None

    def set_gains(self, *a):
        pass

    def step(self, M, thd, dthd, ddthd, dt, U):
        a, b = self.values[self.i % len(self.values)]
        self.i += 1
        U[:] = 0.0
        U[0], U[1] = a, b


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e6, 1e6),
    st.sampled_from([math.nan, 7.0, -1.0]),
)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(finite_or_not, finite_or_not), min_size=1, max_size=40), st.floats(0.0, 6.0))
def test_LIM_1_commands_clamped_and_nonfinite_never_reach_valves(values, pmax):
    host, arm = make_host(lambda k, o: reading(k, 10.0, 0.0, 0.0), controller=Wild(values))
    host.submit(LoadPlan("run-1", ArrayPlan.hold(10.0, 5.0), PatientLimits(0.0, 40.0, 60.0, pmax)))
    host.run_periods(2)
    host.submit(Start())
    host.run_periods(len(values) + 2)
    for o in arm.outputs:
        assert math.isfinite(o.p1_bar) and math.isfinite(o.p2_bar)
        assert 0.0 <= o.p1_bar <= pmax and 0.0 <= o.p2_bar <= pmax <= 6.0
    if any(not (math.isfinite(a) and math.isfinite(b)) for a, b in values):
        assert host.state_name == "fault" and host.trip_info()["cause"] == "nonfinite_command"


def test_LIM_1_patient_cap_above_hardware_cap_is_refused():
    with pytest.raises(ValueError, match="p_max_bar"):
        PatientLimits(0.0, 40.0, 60.0, 6.5)


def test_LIM_1_nonfinite_measurement_trips():
    f = Faults()
    host, arm = make_host(f)
    start_running(host)
    k0 = arm.k + 1
    f.at(k0, {"theta": math.nan})
    assert_trip_vents(host, arm, k0, "nonfinite_measurement")


def test_LIM_1_measured_pressure_above_cap_trips():
    f = Faults()
    host, arm = make_host(f)
    start_running(host)
    k0 = arm.k + 1
    f.at(k0, {"p1": 4.6})
    assert_trip_vents(host, arm, k0, "pressure_out_of_range")


def test_LIM_2_angle_outside_patient_range_stops_within_one_period():
    f = Faults()
    host, arm = make_host(f)
    start_running(
        host, ArrayPlan.hold(10.0, 5.0), PatientLimits(5.0, 15.0, 60.0, 4.0, tracking_error_max_deg=20)
    )
    k0 = arm.k + 1
    f.at(k0, {"theta": 18.5})  # 15 + 3 deg margin exceeded
    assert_trip_vents(host, arm, k0, "angle_outside_patient_range")


def test_LIM_2_setpoints_outside_the_range_are_refused_not_clipped():
    host, arm = make_host()
    with pytest.raises(ValueError, match="outside"):
        host.submit(LoadPlan("run-1", ArrayPlan.ramp(10.0, 45.0, 2.0), LIMITS))
    host.run_periods(5)
    assert host.state_name == "idle"


def test_LIM_3_speed_above_limit_stops():
    f = Faults()
    host, arm = make_host(f)
    start_running(host, limits=PatientLimits(0.0, 40.0, 60.0, 4.0, tracking_error_max_deg=30))
    k0 = arm.k + 1
    f.at(k0, lambda k: {"theta": 10.0 + 0.2 * (k - k0 + 1)})  # 200 deg/s > 60 + 20
    host.run_periods(20)
    assert host.trip_info()["cause"] == "speed_above_limit"
    # the speed estimate spans 8 samples: over the bound after ~4; vented in the period it crossed
    k_trip = int(host.trip_info()["period"])
    assert arm.first_vent_after(k0) <= k0 + 6
    assert any(o.vented for o in arm.outputs if o.k <= k0 + 6) and k_trip > 0


def test_tracking_error_bound_trips():
    f = Faults()
    host, arm = make_host(f)
    start_running(host)
    k0 = arm.k + 1
    f.at(k0, lambda k: {"theta": 10.0 - 0.05 * (k - k0 + 1)})  # drifts away slowly (50 deg/s)
    host.run_periods(400)
    assert host.trip_info()["cause"] == "tracking_error"


def test_LIM_6_implausible_sensor_trips_even_when_idle():
    f = Faults()
    host, arm = make_host(f)
    host.run_periods(5)
    f.at(arm.k + 1, {"theta": 400.0})
    host.run_periods(3)
    assert host.state_name == "fault" and host.trip_info()["cause"] == "sensor_implausible"


def test_LIM_6_stuck_sensor_while_commanded_to_move_trips():
    f = Faults()
    host, arm = make_host(f)
    start_running(host, ArrayPlan.ramp(10.0, 30.0, 3.0), PatientLimits(0.0, 40.0, 60.0, 4.0, 30.0))
    host.run_periods(1500)
    assert host.state_name == "fault" and host.trip_info()["cause"] == "sensor_stuck"


def test_LIM_5_gains_apply_at_a_period_boundary():
    ctl = HoldController(1.0, 1.0, kp=0.0)
    host, arm = make_host(controller=ctl)
    start_running(host)
    host.submit(SetGains(kp=0.5, ki=0.0, kd=0.0))
    assert ctl.kp == 0.0  # not yet: only at the boundary
    host.run_periods(1)
    assert ctl.kp == 0.5
    with pytest.raises(ValueError, match="kp"):
        host.submit(SetGains(kp=-1.0, ki=0.0, kd=0.0))


# -- faults ----------------------------------------------------------------------------------------------


def test_FLT_2_link_error_flag_trips():
    f = Faults()
    host, arm = make_host(f)
    start_running(host)
    k0 = arm.k + 1
    f.at(k0, {"flags": FLAG_LINK_ERROR})
    assert_trip_vents(host, arm, k0, "device_link_error")


def test_WDG_2_device_vented_by_itself_trips():
    f = Faults()
    host, arm = make_host(f)
    start_running(host)
    k0 = arm.k + 1
    f.at(k0, {"flags": FLAG_DEVICE_VENTED})
    assert_trip_vents(host, arm, k0, "device_vented")


def test_FLT_3_fault_keeps_the_last_seconds_of_loop_data():
    f = Faults()
    host, arm = make_host(f)
    start_running(host, ArrayPlan.hold(10.0, 10.0))
    host.run_periods(6000)
    k0 = arm.k + 1
    f.at(k0, {"theta": 25.0})  # a jump: speed (and tracking) out of bounds
    host.run_periods(3)
    rec = host.outcomes[-1].fault_record
    assert rec is not None and rec.cause == "speed_above_limit" and rec.safety_id == "LIM-3"
    assert rec.channels["t_s"].size == 5000
    assert rec.channels["t_s"][-1] - rec.channels["t_s"][0] == pytest.approx(4.999, abs=2e-3)
    assert (rec.channels["flags"][-1].astype(int) & F_VENTED) and rec.periods_to_vent == 0
    assert host.alarms[-1].code == "speed_above_limit" and host.alarms[-1].run_id == "run-1"


def test_timing_statistics_live_and_per_session():
    host, arm = make_host()
    start_running(host)
    host.clock._k = 0
    host.clock.jitter_ns = {10: 150_000, 20: 40_000}
    host.run_periods(100)
    t = host.timing_summary(session=True)
    assert t["lateness_max_us"] == pytest.approx(150.0)
    assert t["lateness_p50_us"] == 0.0 and t["missed_periods"] == 0
    ring = host.ring_tail(0.1)
    assert np.isclose(ring["lateness_us"], 150.0).sum() == 1


def test_reset_stats_restarts_live_timing_at_a_boundary_not_the_session_figures():
    from backend.engine.commands import ResetStats

    host, arm = make_host()
    start_running(host)
    host.clock._k = 0
    host.clock.jitter_ns = {3: 500_000}
    host.run_periods(50)
    assert host.timing_summary(session=False)["lateness_max_us"] == pytest.approx(500.0)
    host.submit(ResetStats())
    host.run_periods(10)
    live = host.timing_summary(session=False)
    assert live["lateness_max_us"] == 0.0 and live["periods"] == 10
    assert host.timing_summary(session=True)["lateness_max_us"] == pytest.approx(500.0)


def test_STOP_1_the_compiled_estop_request_vents_with_the_source_and_time_it_was_requested_with():
    """``core.request_estop`` (the twin of ``LoopHost.request_estop`` for a full mailbox and for compiled
    callers) writes the source and time, then the counter: the loop vents at its next boundary."""
    from backend.engine import core

    host, arm = make_host()
    start_running(host)
    k = arm.k
    t = host.clock.now_ns()
    dashboard = ESTOP_SOURCES.index("dashboard")
    core.request_estop(host.K, dashboard, t)
    assert host.K[K_ESTOP_SRC] == dashboard and host.K[K_ESTOP_T] == t and host.K[K_ESTOP_REQ] == 1
    assert_trip_vents(host, arm, k + 1, "estop")
    assert host.trip_info()["value"] == dashboard
    assert host.S[S_LAST_CMD_NS] == t and host.S[S_STOP_LAT_NS] == host.S[S_STOP_SEEN_NS] - t
    core.request_estop(host.K, 99, 0)  # not a source: recorded as the first one ("api"); no time: now
    estops = host.S[S_ESTOPS]
    host.run_periods(2)
    assert host.S[S_ESTOPS] == estops + 1 and host.state_name == "fault"


def test_STOP_1_request_estop_is_never_refused_by_a_full_mailbox_and_names_a_bad_source():
    from backend.engine.layout import K_MB_R, K_MB_W, MB_N

    host, arm = make_host()
    start_running(host)
    with pytest.raises(ValueError, match="source='nobody'"):
        host.request_estop("nobody")
    host.K[K_MB_W] = int(host.K[K_MB_R]) + MB_N  # the loop has not taken a command for a while
    before = int(host.K[K_ESTOP_REQ])
    t = host.request_estop("hardware")
    assert host.K[K_ESTOP_REQ] == before + 1 and host.K[K_ESTOP_T] == t
    assert host.K[K_ESTOP_SRC] == ESTOP_SOURCES.index("hardware")
    host.K[K_MB_W] = host.K[K_MB_R]  # (the test's filled mailbox holds nothing real)
    k = arm.k
    assert_trip_vents(host, arm, k + 1, "estop")
    assert host.trip_info()["value"] == ESTOP_SOURCES.index("hardware")


class GuardTrips(HoldController):
    """HoldController whose instability guard reports a trip from its ``at``-th step on (CTL-1)."""

    def __init__(self, at: int):
        super().__init__(1.0, 1.0)
        self.at = at

    def step(self, M, thd, dthd, ddthd, dt_s, U):
        super().step(M, thd, dthd, ddthd, dt_s, U)
        U[U_GUARD] = 2.0 if self.steps >= self.at else 0.0


def test_CTL_1_the_supervisor_stops_a_session_whose_controller_keeps_oscillating():
    """The controller's guard (control_core.controllers.guard) reports a trip: the supervisor vents in
    that period, latches the fault as controller_oscillation (CTL-1) and tells the therapist in plain
    words what happened and what to do."""
    host, arm = make_host(controller=GuardTrips(at=12))
    start_running(host)
    host.run_periods(20)
    assert host.state_name == "fault" and host.trip_info()["cause"] == "controller_oscillation"
    assert host.outcomes[-1].status == "stopped_by_safety"
    alarm = host.alarm_list[-1]
    assert alarm.safety_id == "CTL-1" and "shake" in alarm.message and "re-arm" in alarm.message
    assert all(o.vented for o in arm.outputs[-5:])


def test_CTL_1_a_softened_controller_runs_on():
    """Level 1 (learning frozen, gains lowered) is the controller's own business: no trip."""

    class Softened(HoldController):
        def step(self, M, thd, dthd, ddthd, dt_s, U):
            super().step(M, thd, dthd, ddthd, dt_s, U)
            U[U_GUARD] = 1.0

    host, _ = make_host(controller=Softened(1.0, 1.0))
    start_running(host, periods=30)
    assert host.state_name == "running"
