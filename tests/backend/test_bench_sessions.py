"""``rehab bench sessions`` and ``rehab bench faults``: the outcome classifier, the outside probe's gap
arithmetic, a seconds-long run of each on the simulated arm, and the device emulator the benches start
and always stop (no orphan process, its port freed). Timing targets are printed by the benches, never
asserted here."""

from __future__ import annotations

import functools
import json
import math
import socket

import pytest

from backend import bench_clinic, bench_faults, bench_sessions
from backend.arms.emulator import DeviceEmulator
from backend.bench_device import EmulatorProcess
from backend.bench_loop import served
from backend.bench_sessions import COMPLETED, GapCounter, classify, tally
from backend.cli import main

T = 1e-3
BUDGET = 7.9e-3


def test_a_completed_session_is_counted_as_completed():
    assert classify("completed", None) == {"outcome": COMPLETED, "cause": None, "safety_id": None}
    # a trip left from before does not make a completed session a stopped one
    assert classify("completed", {"cause": "loop_outage", "safety_id": "WDG-1"})["outcome"] == COMPLETED


def test_a_trip_is_counted_under_its_cause_and_safety_id():
    out = classify("stopped_by_safety", {"cause": "sensor_stale", "safety_id": "WDG-3", "value": 0.01})
    assert out == {"outcome": "sensor_stale (WDG-3)", "cause": "sensor_stale", "safety_id": "WDG-3"}
    assert classify("stopped_by_safety", None)["outcome"] == "unknown"
    assert classify("stopped", None)["outcome"] == "stopped"
    assert classify("aborted", None)["outcome"] == "aborted"
    assert classify(None, None)["outcome"] == "unknown"  # its end never seen


def test_outcomes_are_tallied_by_cause_most_frequent_first():
    runs = [
        classify("completed", None),
        classify("stopped_by_safety", {"cause": "loop_outage", "safety_id": "WDG-1"}),
        classify("completed", None),
        classify("stopped_by_safety", {"cause": "heartbeat_lost", "safety_id": "WDG-4"}),
        classify("stopped_by_safety", {"cause": "loop_outage", "safety_id": "WDG-1"}),
        classify("completed", None),
    ]
    counts = tally([r["outcome"] for r in runs])
    assert counts == {"completed": 3, "loop_outage (WDG-1)": 2, "heartbeat_lost (WDG-4)": 1}
    assert list(counts) == ["completed", "loop_outage (WDG-1)", "heartbeat_lost (WDG-4)"]


def feed(g: GapCounter, readings):
    return [g.add(t, n, running) for t, n, running in readings]


def test_WDG_1_the_probe_finds_a_gap_in_the_loops_own_clock_and_period_count():
    g = GapCounter(T, BUDGET)
    # 5 ms polls of a loop running every period, then 12 ms in which only 2 periods ran
    readings = [(0.005 * i, 5 * i, True) for i in range(10)]
    readings += [(0.045 + 0.012, 45 + 2, True), (0.045 + 0.017, 45 + 7, True)]
    gaps = feed(g, readings)
    assert g.outages == 1 and g.over_budget == 1
    assert max(gaps) == pytest.approx(0.012 - 0.002 + T)  # 10 ms without a period: an 11 ms outage
    assert g.longest_s == pytest.approx(0.011)
    # a short outage (3 periods skipped) is an outage within the budget
    feed(g, [(0.062 + 0.005, 52 + 2, True)])
    assert g.outages == 2 and g.over_budget == 1


def test_the_probe_never_counts_a_snapshot_that_read_its_period_count_late_as_a_gap():
    g = GapCounter(T, BUDGET)
    # the second reading's counters were read 6 periods after its row: the next interval gives them back
    feed(g, [(0.000, 0, True), (0.005, 11, True), (0.010, 10, True), (0.015, 15, True)])
    assert g.outages == 0


def test_the_probe_counts_gaps_between_sessions_apart():
    g = GapCounter(T, BUDGET)
    feed(g, [(0.0, 0, True), (0.05, 20, False), (0.10, 70, False), (0.15, 120, True)])
    assert g.outages == 0 and len(g.gaps) == 1  # a hand-over (vented) is no outage of a session


def test_a_reset_of_the_statistics_starts_the_probe_afresh():
    g = GapCounter(T, BUDGET)
    feed(g, [(1.0, 1000, True), (1.005, 3, True), (1.010, 8, True)])
    assert g.outages == 0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["bench", "sessions", "--runs", "0"], "--runs=0 is outside [1, 1000]"),
        (["bench", "sessions", "--minutes", "0.01"], "--minutes=0.01 is outside [0.05, 600]"),
        (["bench", "sessions", "--minutes", "nan"], "--minutes=nan is outside"),
        (["bench", "faults", "--runs", "-3"], "--runs=-3 is outside [1, 1000]"),
        (["bench", "loop", "--arm", "can"], "invalid choice: 'can'"),
        (["bench", "loop", "--arm", "udp"], "the engine starts on the simulated arm only"),
    ],
)
def test_bench_sessions_and_faults_refuse_bad_options(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and needle in err, err


def test_bench_sessions_plays_a_short_session_and_reports_how_it_ended(tmp_path, capsys):
    out = tmp_path / "sessions.json"
    fig = bench_sessions.run(1, 0.05, str(out), arm="sim", rps=100.0, progress=False)
    saved = json.loads(out.read_text())
    for key in (
        "runs",
        "outcomes",
        "completed",
        "engine_outages",
        "engine_longest_outage_ms",
        "probe_outages",
        "probe_outages_over_budget",
        "probe_longest_gap_ms",
        "probe_polls",
        "outage_budget_ms",
        "lateness_p99_us",
        "api_rps",
        "arm",
    ):
        assert key in saved, key
    (run,) = saved["runs"]
    assert run["outcome"] == COMPLETED or run["safety_id"] or run["outcome"] in ("stopped", "aborted"), run
    assert saved["completed"] == (run["outcome"] == COMPLETED)
    assert sum(saved["outcomes"].values()) == 1 and saved["outcomes"][run["outcome"]] == 1
    assert saved["probe_polls"] > 10 and saved["outage_budget_ms"] == pytest.approx(7.855, abs=0.01)
    assert fig["arm"] == "sim"
    table = capsys.readouterr().out
    assert "bench-session-0" in table and run["outcome"] in table and "outside probe" in table
    assert not [c for c in children() if " serve " in c]  # the server it started is gone


@pytest.mark.flaky(reruns=2)  # a real-time loop on a shared machine: a stall there trips the session
def test_bench_sessions_on_the_device_emulator_runs_a_clinics_session_and_reports_the_link(tmp_path, capsys):
    """The whole station on the udp arm: an administrator, a clinician, a patient, a plan, a booking and
    a run through the clinical API; the run completes, is stored as completed with all its samples, and
    the engine's and the device link's figures are there and plausible."""
    out = tmp_path / "sessions-udp.json"
    fig = bench_sessions.run(1, 0.05, str(out), arm="udp", rps=100.0, progress=False)
    saved = json.loads(out.read_text())
    assert saved["arm"] == fig["arm"] == "udp" and saved["driven_through"] == "clinical API"
    (run,) = saved["runs"]
    assert run["outcome"] == COMPLETED and run["run_status"] == COMPLETED, run
    assert saved["outcomes"] == {COMPLETED: 1} and saved["completed"] == 1
    assert run["alarms"] == [] and saved["alarms"] == 0 and run["stop_cause"] is None
    assert run["telemetry_complete"] is True and run["samples"] >= 0.95 * run["plan_s"] * 1000, run
    assert run["duration_s"] >= run["plan_s"] - 1.0 and run["lateness_p99_us"] is not None
    assert run["outages"] == 0 or run["longest_outage_ms"] < saved["outage_budget_ms"]
    assert saved["probe_polls"] > 10 and saved["outage_budget_ms"] > 0
    assert saved["lateness_p99_us"] is not None and saved["api_rps"] > 10
    # one measurement a period both ways on loopback: frames flow, none lost, the data under a ms or two
    assert saved["link_frames_received"] >= 0.9 * run["plan_s"] * 1000 and saved["link_frames_sent"] > 0
    assert saved["link_frames_missing"] is not None and saved["link_loss_pct"] < 1.0
    assert saved["link_age_polls"] > 10 and 0 < saved["link_age_p50_ms"] <= saved["link_age_max_ms"] < 10.0
    assert saved["device"].startswith("udp://127.0.0.1:") and saved["device_frames"]["tx"] > 0
    table = capsys.readouterr().out
    assert "through the clinical API" in table and "device link" in table and run["run_id"] in table
    assert not [c for c in children() if " serve " in c or "device-emulator" in c]


def test_bench_sessions_on_a_device_that_does_not_answer_stops_with_one_line(monkeypatch, capsys):
    """An emulator that drops every frame it receives never answers: the bench names the device and
    stops (exit 2, one line, no traceback), and stops the server and the emulator it started."""
    monkeypatch.setattr(bench_clinic, "DEVICE_TIMEOUT_S", 2.0)
    mute = functools.partial(bench_sessions.run, emulator_args=("--rx-loss", "1"))
    monkeypatch.setattr(bench_sessions, "run", mute)
    with pytest.raises(SystemExit) as exc:
        main(["bench", "sessions", "--arm", "udp", "--runs", "1", "--minutes", "0.05", "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "no fresh data from the device udp://127.0.0.1:" in err and "claim waiting" in err, err
    assert not [c for c in children() if " serve " in c or "device-emulator" in c]


def test_bench_faults_injects_each_sim_fault_and_reports_its_trip(tmp_path):
    out = tmp_path / "faults.json"
    fig = bench_faults.run(1, str(out), arm="sim", progress=False)
    saved = json.loads(out.read_text())
    assert set(saved["faults"]) == set(bench_faults.SIM_FAULTS) == set(fig["faults"])
    for name, f in saved["faults"].items():
        assert f["runs"] == 1 and sum(f["causes"].values()) == 1, (name, f)
        assert f["expected"] == "{} ({})".format(*bench_faults.EXPECTED[name])
        assert 0 <= f["tripped_within_bound"] <= 1 and f["bound_ms"] > 0
        if f["tripped_within_bound"]:
            assert f["causes"] == {f["expected"]: 1} and f["detection_ms"][0] <= f["bound_ms"]


def test_fault_bounds_follow_the_engines_limits():
    assert bench_faults.bound_ms("sensor_freeze", 1.0, 3, 7.9) == 4.0
    assert bench_faults.bound_ms("pressure_overshoot", 1.0, 3, 7.9) == 1.0
    assert bench_faults.bound_ms("loop_stall", 1.0, 3, 7.9) == pytest.approx(7.9 + 3.0 + 2.0)
    with pytest.raises(ValueError, match="unknown fault"):
        bench_faults.bound_ms("cosmic_ray", 1.0, 3, 7.9)


def test_WDG_2_the_boards_hardware_estop_vents_and_latches_as_its_watchdog_does():
    dev = DeviceEmulator()
    dev.vented, dev.cmd = False, (2.0, 2.0)
    dev.request_hardware_estop()  # from a signal handler: served at the next period
    assert not dev.vented
    dev.tick(1.0)
    assert dev.vented and dev.latched and dev.cmd == (0.0, 0.0) and dev.stats["hardware_estops"] == 1


def udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_the_benchs_device_emulator_is_stopped_and_its_port_freed():
    emu = EmulatorProcess()
    port = emu.port
    assert emu.proc.poll() is None and not udp_port_free(port)
    assert emu.close() is not None  # it exited
    assert udp_port_free(port)
    assert emu.close() == emu.proc.returncode  # a second close is harmless


@pytest.mark.parametrize("clinical", [False, True], ids=["engine-only", "clinical"])
def test_a_bench_on_the_udp_arm_stops_the_server_and_the_emulator_when_interrupted(clinical):
    """Ctrl-C (or an error) inside the benchmark: the server and the emulator it started are gone (the
    clinical station too, whose administrator was created before it started)."""
    with pytest.raises(KeyboardInterrupt), served("udp", clinical=clinical) as srv:
        emu, server = srv.emulator, srv.server
        assert emu.proc.poll() is None and server.poll() is None
        assert (srv.admin_password is not None) == clinical
        raise KeyboardInterrupt
    assert server.poll() is not None and emu.proc.poll() is not None
    assert udp_port_free(emu.port)
    assert not [c for c in children() if " serve " in c or "device-emulator" in c]


def children() -> list[str]:
    """This process's child processes (their command lines), from /proc."""
    import os
    from pathlib import Path

    me, out = os.getpid(), []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == me and fields[0] != "Z":
                out.append((stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode())
        except (OSError, IndexError, ValueError):
            continue
    return out


def test_WDG_2_bench_faults_on_the_device_emulator_reports_each_fault_and_the_links_recovery(tmp_path):
    out = tmp_path / "faults-udp.json"
    bench_faults.run(1, str(out), arm="udp", progress=False)
    saved = json.loads(out.read_text())
    assert set(saved["faults"]) == set(bench_faults.UDP_FAULTS)
    for name, f in saved["faults"].items():
        assert f["runs"] == 1 and sum(f["causes"].values()) == 1, (name, f)
    assert set(saved["restarts"]) == set(bench_faults.RESTARTS)
    for name, r in saved["restarts"].items():
        assert r["runs"] == 1 and len(r["ms"]) <= 1 and r["target_ms"] > 0, (name, r)
    assert not [c for c in children() if "device-emulator" in c]  # every emulator it started is gone


def test_bench_faults_counts_a_session_that_did_not_start_apart_from_a_missed_trip() -> None:
    """A session that never ran had nothing injected: it is not a fault the engine missed."""
    out = bench_faults._new("sensor_freeze")
    bench_faults._record(out, None, None, math.inf, bench_faults.NOT_STARTED)
    bench_faults._record(out, None, None, 4.0)
    bench_faults._record(out, {"cause": "sensor_stale", "safety_id": "WDG-3"}, 3.0, 4.0)
    assert out["causes"] == {bench_faults.NOT_STARTED: 1, "no trip": 1, "sensor_stale (WDG-3)": 1}
    assert out["runs"] == 3 and out["tripped_within_bound"] == 1 and out["detection_ms"] == [3.0]
