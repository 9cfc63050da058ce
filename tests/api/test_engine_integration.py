"""A run on the real engine (backend.app.create_app, simulated arm): start through the clinical API, the
writer stores the telemetry, the listener the outcome, metrics per block (the contract end to end)."""

from __future__ import annotations

import datetime as dt
import time

import apikit  # noqa: E402
import pytest
from apikit import PATIENT, Api, FakeClock, TestClient

import backend.auth
from backend.settings import Settings
from sessions_db.clinicians import create_clinician

# real time on a shared 2-core machine: a test that lost the CPU is retried (reported as R), never skipped
pytestmark = pytest.mark.flaky(reruns=2)

fast_argon2 = apikit.fast_argon2  # pytest fixture (see apikit)


def test_run_through_the_real_engine_completes_with_metrics(tmp_path) -> None:
    from backend.app import create_app

    settings = Settings(data_dir=tmp_path, station="st-1", viser_port=0)
    app = create_app(settings, viewer=False)
    with TestClient(app) as client:
        api = Api(client, app, FakeClock())
        with api.db.transaction() as s:
            create_clinician(
                s,
                username="alice",
                display_name="A",
                password_hash=backend.auth.hash_password(apikit.PASSWORD),
            )
        api.clock.now = app.state.clinical.clock()  # the real clock: the engine runs in real time
        app.state.clinical.clock = api.clock
        p = api.as_(
            "alice", "POST", "/api/patients", json={**PATIENT, "speed_limit_deg_s": 120.0, "p_max_bar": 5.0}
        ).json()
        plan = api.as_(
            "alice",
            "POST",
            "/api/plans",
            json={
                "patient_id": p["id"],
                "name": "short",
                "blocks": [
                    {"kind": "hold", "angle_deg": 2.0, "duration_s": 0.5},
                    {"kind": "convex", "low_deg": 2.0, "high_deg": 12.0, "period_s": 3.0, "cycles": 1},
                ],
            },
        ).json()
        sid = api.as_(
            "alice",
            "POST",
            "/api/schedule",
            json={
                "patient_id": p["id"],
                "plan_id": plan["id"],
                "station": "st-1",
                "starts_at": api.clock.now.isoformat(),
            },
        ).json()["id"]
        api.as_("alice", "POST", "/api/engine/heartbeat")
        r = api.as_("alice", "POST", "/api/runs", json={"scheduled_session_id": sid})
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]
        deadline = time.monotonic() + 90
        run = r.json()
        while run["status"] == "running" and time.monotonic() < deadline:
            api.as_("alice", "POST", "/api/engine/heartbeat")  # the supervising client (WDG-4)
            time.sleep(0.1)  # a real-time run on a real loop thread: poll its state
            run = api.as_("alice", "GET", f"/api/runs/{run_id}").json()
        assert app.state.clinical.writer.flush(10.0)
        run = api.as_("alice", "GET", f"/api/runs/{run_id}").json()
        assert run["status"] == "completed", (run["status"], run["fault_record"])
        assert run["samples"] >= 3500 and run["timing_summary"]["rate_hz"] == 1000.0
        # every energised period's row stored (plus the armed and stopping rows around them), and the run
        # ends where its data ends
        assert run["samples_expected"] >= run["timing_summary"]["periods"]
        assert run["telemetry_complete"] is True and run["samples_lost"] == 0, (
            run["samples"],
            run["samples_expected"],
        )
        span = (
            dt.datetime.fromisoformat(run["ended_at"]) - dt.datetime.fromisoformat(run["started_at"])
        ).total_seconds()
        assert run["timing_summary"]["periods"] / 1000.0 <= span < run["samples"] / 1000.0 + 0.5
        assert 10.0 < run["range_max_deg"] < 14.0 and run["rmse_deg"] < 3.0
        metrics = api.as_("alice", "GET", f"/api/runs/{run_id}/metrics").json()
        assert {(m["block_index"], m["kind"]) for m in metrics} == {(0, "hold"), (1, "convex")}
        csv_text = api.as_("alice", "GET", f"/api/runs/{run_id}/telemetry.csv?every=100").text
        lines = csv_text.splitlines()
        assert lines[0].startswith("t_s,state,state_name,theta_d_deg,theta_deg")
        header = lines[0].split(",")
        names = {row.split(",")[header.index("state_name")] for row in lines[1:]}
        assert "running" in names and names <= {"idle", "armed", "running", "paused", "stopping"}, names


def test_a_calibration_on_the_real_engine_is_estimated_and_stored(tmp_path) -> None:
    """The calibration run through the whole station: the loop thread plays it under the supervisor with
    heartbeats, the writer stores it, the calibrator estimates it off both and stores version 1."""
    from backend.app import create_app
    from control_core.calibration import Calibration, calibration_truth
    from control_core.plant import PlantParams

    settings = Settings(data_dir=tmp_path, station="st-1", viser_port=0)
    app = create_app(settings, viewer=False)
    with TestClient(app) as client:
        api = Api(client, app, FakeClock())
        with api.db.transaction() as s:
            create_clinician(
                s,
                username="alice",
                display_name="A",
                password_hash=backend.auth.hash_password(apikit.PASSWORD),
            )
        p = api.as_("alice", "POST", "/api/patients", json=PATIENT).json()
        api.as_("alice", "POST", "/api/engine/heartbeat")
        r = api.as_("alice", "POST", f"/api/patients/{p['id']}/calibrations")
        assert r.status_code == 201, r.text
        run = r.json()
        deadline = time.monotonic() + 120
        while run["status"] == "running" and time.monotonic() < deadline:
            api.as_("alice", "POST", "/api/engine/heartbeat")  # the supervising client (WDG-4)
            time.sleep(0.1)  # a real-time run on a real loop thread: poll its state
            run = api.as_("alice", "GET", f"/api/runs/{run['id']}").json()
        assert app.state.clinical.writer.flush(10.0)
        assert app.state.clinical.extras["calibrator"].flush(60.0)
        run = api.as_("alice", "GET", f"/api/runs/{run['id']}").json()
        assert run["status"] == "completed", (run["status"], run["fault_record"])
        assert run["kind"] == "calibration" and run["calibration_note"]["stored"] is True
        cal = api.as_("alice", "GET", f"/api/patients/{p['id']}/calibrations/latest").json()
        assert cal["version"] == 1 and cal["usable"] is True, cal["reason"]
        est = Calibration.from_dict(cal["estimates"])
        truth = calibration_truth(PlantParams(), est.holding_angles_deg)
        assert abs(est.inertia_kgm2 / truth["inertia_model_frame_kgm2"] - 1.0) < 0.2
