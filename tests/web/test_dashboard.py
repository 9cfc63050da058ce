"""The clinician dashboard in a real browser (Debian's Chromium through Playwright) against the live server.

Scenarios: log in (wrong credentials, expiry, log-out); create a patient (a limit above the
engineering cap refused beside its field, LIM-4); build a plan with its live preview (API validation beside
the field); schedule, move and run a short session on the simulated arm to completion, with its summary and
telemetry CSV; E-STOP during a session (vented, latched, the alarm shown until acknowledged, ALM-1), then
re-arm (STOP-3); the progress report with its charts and CSV; a clinician cannot open another clinician's
patient (Access: 404). A screenshot of each page goes to ``artifacts/screenshots/``; any console error fails.
"""

from __future__ import annotations

import datetime as dt
import itertools
import re
import time
from pathlib import Path

import httpx
import pytest
import webkit
from playwright.sync_api import expect

# real time on a shared 2-core machine: a test that lost the CPU is retried (reported as R), never skipped
pytestmark = [pytest.mark.browser, pytest.mark.flaky(reruns=2)]


def field_error(page, label: str, scope=None):  # noqa: ANN001, ANN201
    """The error slot beside the input labelled ``label`` (its aria-describedby)."""
    root = scope if scope is not None else page
    el = root.get_by_label(label, exact=True)
    err_id = el.get_attribute("aria-describedby").split()[-1]
    return page.locator(f"#{err_id}")


# Each booking a few minutes after the last: a retried test (pytest-rerunfailures) must not overlap the
# slot its first attempt left booked on the station (409), or the retry is no retry.
_SLOTS = itertools.count()


def slot_offset() -> dt.timedelta:
    return dt.timedelta(minutes=5 * next(_SLOTS))


def book(api: httpx.Client, patient_id: int, plan_id: int, minutes_ahead: float) -> dict:
    at = webkit.local_now() + dt.timedelta(minutes=minutes_ahead) + slot_offset()  # later today, locally
    r = api.post(
        "/api/schedule",
        json={
            "patient_id": patient_id,
            "plan_id": plan_id,
            "station": webkit.STATION,
            "starts_at": at.astimezone(dt.UTC).isoformat(),
        },
    )
    assert r.status_code == 201, r.text
    return r.json()


_CODES = itertools.count(1)


def new_patient(api: httpx.Client, code: str, **kw: float) -> dict:
    """A new patient whose code starts with ``code``: unique per call, so a retried test (the timing
    tests are retried, pytest-rerunfailures) does not collide with its own first attempt."""
    code = f"{code}-{next(_CODES)}"
    body = {
        "code": code,
        "display_name": f"Patient {code}",
        "affected_side": "right",
        "theta_min_deg": 0.0,
        "theta_max_deg": 40.0,
        "speed_limit_deg_s": 90.0,
        "p_max_bar": 5.0,
        **kw,
    }
    r = api.post("/api/patients", json=body)
    assert r.status_code == 201, r.text
    return r.json()


def new_plan(api: httpx.Client, patient_id: int, blocks: list[dict], name: str = "plan") -> dict:
    r = api.post("/api/plans", json={"patient_id": patient_id, "name": name, "blocks": blocks})
    assert r.status_code == 201, r.text
    return r.json()


def wait_run_status(api: httpx.Client, patient_id: int, status: str, timeout_s: float = 15.0) -> dict:
    """The patient's newest run once its stored status is ``status`` (or as it is at the timeout): the
    telemetry writer stores a trip's alarm first and the run's outcome after it."""
    deadline = time.monotonic() + timeout_s
    while True:
        run = api.get("/api/runs", params={"patient_id": patient_id}).json()[0]
        if run["status"] == status or time.monotonic() > deadline:
            return run
        time.sleep(0.1)


def wait_engine(srv: webkit.LiveServer, states: tuple[str, ...], timeout_s: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        e = srv.engine()
        if e["state"] in states or time.monotonic() > deadline:
            return e
        time.sleep(0.1)


@pytest.fixture(autouse=True)
def engine_idle(live_server: webkit.LiveServer) -> None:
    """Each test starts with the engine idle (an earlier failure may have left it latched)."""
    e = live_server.engine()
    if e["state"] in ("running", "paused"):
        live_server.operator().post("/api/engine/stop", json={"reason": "api"}, timeout=5)
        e = wait_engine(live_server, ("idle", "fault", "armed"))
    if e["state"] == "fault":
        live_server.operator().post("/api/engine/rearm", json={"user": "test-setup"}, timeout=5)
        wait_engine(live_server, ("idle", "armed"))


def test_log_in_wrong_credentials_expiry_and_log_out(browser, live_server) -> None:
    b, page = browser, browser.page
    b.allow(r"status of 401")
    b.goto("#/", "login")
    expect(page.get_by_label("User name")).to_be_focused()
    # keyboard: user name -> password -> the button
    page.keyboard.press("Tab")
    expect(page.get_by_label("Password")).to_be_focused()
    page.keyboard.press("Tab")
    expect(page.get_by_role("button", name="Log in")).to_be_focused()
    b.shot("login")
    # the readouts' number format: a dash for no value, never a negative zero from a noisy sensor
    got = page.evaluate(
        "async () => { const { fmt } = await import('./js/dom.js');"
        " return [fmt(-0.004, 2), fmt(-0.006, 2), fmt(-0.04, 1, 'bar'), fmt(null), fmt(2.345, 1)]; }"
    )
    assert got == ["0.00", "-0.01", "0.0 bar", "–", "2.3"], got
    b.login("alice", "not the password")
    expect(page.locator("#login-msg")).to_have_text("Wrong user name or password.")
    expect(page.get_by_label("Password")).to_have_value("")
    b.shot("login-wrong")

    b.login()
    b.wait_page("today")
    expect(page.locator("#who-name")).to_have_text("Dr Alice Ames")
    # the session is revoked on the server (as when it expires): the next request answers 401
    cookies = {c["name"]: c["value"] for c in b.context.cookies()}
    r = httpx.post(
        f"{live_server.url}/api/auth/logout",
        cookies={"rehab_session": cookies["rehab_session"]},
        headers={"X-CSRF-Token": cookies["rehab_csrf"]},
    )
    assert r.status_code == 204
    page.locator("#nav").get_by_role("link", name="Schedule").click()
    b.wait_page("login")
    expect(page.locator("#login-msg")).to_have_text("Your session expired: log in again.")
    b.shot("login-expired")

    b.login()
    b.wait_page("schedule")  # back where the clinician was
    page.get_by_role("button", name="Log out").click()
    b.wait_page("login")
    expect(page.locator("#login-msg")).to_have_text("You are logged out.")
    expect(page.locator("#nav")).to_be_hidden()


def test_create_patient_and_build_plan_with_live_preview(browser) -> None:
    b, page = browser, browser.page
    b.allow(r"status of 422")
    b.login()
    b.wait_page("today")
    b.shot("today")
    page.get_by_role("link", name="New patient").click()
    b.wait_page("patient-new")
    page.get_by_label("Patient code (pseudonymous)").fill("WEB-01")
    page.get_by_label("Name", exact=True).fill("Web Test Patient")
    page.get_by_label("Affected side").select_option("left")
    page.get_by_label("Allowed range from [°]").fill("0")
    page.get_by_label("Allowed range to [°]").fill("40")
    page.get_by_label("Speed cap [°/s]").fill("60")
    page.get_by_label("Pressure cap [bar]").fill("8")  # above the 6 bar engineering cap (LIM-4)
    page.get_by_role("button", name="Create patient").click()
    expect(field_error(page, "Pressure cap [bar]")).to_contain_text("beyond what the device allows")
    expect(page.get_by_label("Pressure cap [bar]")).to_have_attribute("aria-invalid", "true")
    b.shot("patient-new-refused")
    page.get_by_label("Pressure cap [bar]").fill("4")
    page.get_by_role("button", name="Create patient").click()
    b.wait_page("patient")
    expect(page.get_by_role("heading", level=1)).to_have_text("Web Test Patient")

    page.get_by_role("link", name="New plan").click()
    b.wait_page("plan-new")
    # the unsaved plan is previewed against the patient's limits before it is first saved
    expect(page.locator("#preview-status")).to_have_text("Within the patient's limits.")
    expect(page.locator("#preview-plot canvas")).to_have_count(1)
    blk0 = page.locator("[data-block='0']")
    blk0.get_by_label("Period [s]").fill("4")
    blk0.get_by_label("Cycles").fill("1")
    page.get_by_label("Block kind to add").select_option("hold")
    page.get_by_role("button", name="Add block").click()
    page.get_by_label("Block kind to add").select_option("trapezoid")
    page.get_by_role("button", name="Add block").click()
    expect(page.locator("[data-block]")).to_have_count(3)
    page.get_by_role("button", name="Remove block 3").click()
    page.get_by_role("button", name="Move block 2 up").click()
    expect(page.locator("[data-block='0'] h3")).to_contain_text("Hold")
    expect(page.locator("[data-block='1'] h3")).to_contain_text("Convex")
    page.get_by_label("Plan name").fill("Short convex")
    page.get_by_role("button", name="Create plan").click()
    b.wait_page("plan")
    expect(page.locator("#preview-status")).to_have_text("Within the patient's limits.")
    expect(page.locator("#preview-plot canvas")).to_have_count(1)
    expect(page.locator("#preview-facts")).to_contain_text("Peak speed")

    convex = page.locator("[data-block='1']")
    convex.get_by_label("High [°]").fill("35")
    convex.get_by_label("Period [s]").fill("3")  # too short for a 33 deg move at 60 deg/s: said beside it
    expect(field_error(page, "Period [s]", convex)).to_contain_text("a period of 3 s is too short")
    convex.get_by_label("Period [s]").fill("20")
    convex.get_by_label("High [°]").fill("55")  # outside the patient's 0..40 deg: the preview says where
    expect(page.locator("#preview-status")).to_contain_text("Outside the patient's limits")
    expect(field_error(page, "High [°]", convex)).to_contain_text("outside")
    convex.get_by_label("High [°]").fill("12")
    convex.get_by_label("Period [s]").fill("0.01")  # below the schema's minimum: pydantic's 422, beside it
    expect(field_error(page, "Period [s]", convex)).to_have_text("must be at least 0.1")
    b.shot("plan-invalid")
    convex.get_by_label("Period [s]").fill("5")
    expect(page.locator("#preview-status")).to_have_text("Within the patient's limits.")
    expect(field_error(page, "Period [s]", convex)).to_have_text("")
    page.get_by_role("button", name="Save as new version").click()
    expect(page.locator(".pagehead")).to_contain_text("from version 2")
    b.shot("plan-editor")


def test_schedule_move_and_run_a_short_session_to_completion(browser, live_server) -> None:
    b, page = browser, browser.page
    api = live_server.api("alice")
    p = new_patient(api, "RUN-01")
    plan = new_plan(api, p["id"], webkit.SHORT_PLAN, name="short session")
    b.login()
    b.wait_page("today")
    page.locator("#nav").get_by_role("link", name="Schedule").click()
    b.wait_page("schedule")
    form = page.locator("#new-session")
    form.get_by_label("Patient").select_option(str(p["id"]))
    expect(form.get_by_label("Plan")).to_have_value(str(plan["id"]))
    start = webkit.local_now() + dt.timedelta(minutes=30) + slot_offset()  # the form takes local times
    form.get_by_label("Day").fill(start.strftime("%Y-%m-%d"))
    form.get_by_label("Time").fill(start.strftime("%H:%M"))
    form.get_by_label("Station").fill(webkit.STATION)
    form.get_by_role("button", name="Book session").click()
    booked = page.locator("#slot-details")
    expect(booked).to_contain_text(p["code"])
    # move it 1 h later (the API has cancel + book; the dashboard does both)
    later = start + dt.timedelta(hours=1)
    if later.date() != start.date():  # keep the test on one calendar day
        later = start - dt.timedelta(hours=1)
    booked.get_by_label("New time").fill(later.strftime("%H:%M"))
    booked.get_by_role("button", name="Move session").click()
    expect(booked).to_contain_text(later.strftime("%H:%M"))
    b.shot("schedule-day")
    page.get_by_label("View", exact=True).select_option("week")
    expect(page.locator("#calendar .cal")).to_have_attribute("aria-label", re.compile("^Week of"))
    b.shot("schedule-week")
    rows = api.get("/api/schedule", params={"patient_id": p["id"], "include_cancelled": True}).json()
    assert sorted(r["status"] for r in rows) == ["cancelled", "scheduled"]
    sched = next(r for r in rows if r["status"] == "scheduled")
    assert sched["starts_at"].startswith(later.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M"))

    # run it; a run the loop stops because this shared machine missed its deadlines (WDG-1) is re-booked
    for attempt in range(3):
        b.goto(f"#/live?scheduled={sched['id']}", "live")
        expect(page.locator("#live-scheduled")).to_have_value(str(sched["id"]))
        expect(page.locator("#live-state")).to_have_attribute("data-state", re.compile("idle|armed"))
        expect(page.locator("#viewer-box")).to_contain_text("3D view hidden")  # the clinician's choice, kept
        page.get_by_role("button", name="Start").click()
        expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=10000)
        if attempt == 0:
            expect(page.locator("#ro-block")).not_to_have_text("–", timeout=5000)
            # no layout jumps while the data streams: the boxes stay where they are
            boxes = ["#live-angle", "#live-pressure", "#btn-estop", ".readouts", "#loop-health"]
            before = [page.locator(s).first.bounding_box() for s in boxes]
            webkit.wait_js(page, "() => window.__rehab.liveStats.drawn > 60")
            after = [page.locator(s).first.bounding_box() for s in boxes]
            assert before == after
            b.shot("live-running", full_page=False)
        expect(page.locator("#live-summary-link")).to_be_visible(timeout=40000)
        run = api.get("/api/runs", params={"patient_id": p["id"]}).json()[0]
        if run["status"] == "completed":
            break
        cause = (run["fault_record"] or {}).get("safety_id")
        assert run["status"] == "stopped_by_safety" and cause == "WDG-1", run
        print(f"attempt {attempt}: the loop missed its deadlines (WDG-1) on this machine; booking again")
        live_server.operator().post("/api/engine/rearm", json={"user": "test"})
        wait_engine(live_server, ("idle", "armed"))
        sched = book(api, p["id"], plan["id"], minutes_ahead=300 + 20 * attempt)
    expect(page.locator("#live-ended")).to_contain_text("completed")
    b.shot("live-ended")
    page.locator("#live-summary-link").click()
    b.wait_page("run")
    expect(page.locator("#run-angle canvas")).to_have_count(1, timeout=10000)
    expect(page.locator(".pagehead")).to_contain_text("completed")
    b.shot("session-summary")
    with page.expect_download() as dl:
        page.locator("#run-csv").click()
    text = Path(dl.value.path()).read_text()
    head = text.split("\n", 1)[0].split(",")
    assert {"t_s", "theta_deg", "theta_d_deg", "p1_bar", "p2_bar"} <= set(head)
    assert text.count("\n") > 5000  # ~7 s at 1 kHz


def start_a_session(b, live_server, code: str, minutes_ahead: float) -> tuple[httpx.Client, dict]:  # noqa: ANN001
    """A new patient ``code`` with a 32 s convex plan, booked later today, started from the live page."""
    api = live_server.api("alice")
    p = new_patient(api, code)
    plan = new_plan(
        api, p["id"], [{"kind": "convex", "low_deg": 2.5, "high_deg": 14.0, "period_s": 8.0, "cycles": 4}]
    )
    sched = book(api, p["id"], plan["id"], minutes_ahead=minutes_ahead)
    b.login()
    b.wait_page("today")
    b.goto(f"#/live?scheduled={sched['id']}", "live")
    b.page.get_by_role("button", name="Start").click()
    expect(b.page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=10000)
    return api, p


def test_estop_during_a_session_latches_vented_shows_the_alarm_then_rearm(browser, live_server) -> None:
    b, page = browser, browser.page
    api, p = start_a_session(b, live_server, "ESTOP-01", minutes_ahead=200)
    webkit.wait_js(page, "() => window.__rehab.liveStats.drawn > 30")
    page.get_by_role("button", name="Pause").click()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "paused", timeout=5000)
    expect(page.get_by_role("button", name="Pause")).to_be_disabled()
    page.get_by_role("button", name="Resume").click()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=5000)
    page.keyboard.press("Escape")  # the E-STOP shortcut
    state = page.locator("#live-state")
    expect(state).to_have_attribute("data-state", "fault", timeout=5000)
    expect(state).to_contain_text("latched")
    expect(state).to_contain_text("vented")
    e = live_server.engine()
    assert e["state"] == "fault" and e["trip"] is not None
    assert e["last_sample"]["p1_cmd_bar"] == 0.0 and e["last_sample"]["p2_cmd_bar"] == 0.0
    expect(page.locator("#alarms [data-kind='engine']")).to_contain_text("vented")
    expect(page.get_by_role("button", name="Start")).to_be_disabled()
    # the stored alarm (safety event of the run) is shown until acknowledged (ALM-1)
    alarm = page.locator("#alarms [data-event]")
    expect(alarm.first).to_be_visible(timeout=15000)
    b.shot("live-estop")
    run = wait_run_status(api, p["id"], "stopped_by_safety")
    assert run["status"] == "stopped_by_safety"
    n = alarm.count()
    alarm.first.get_by_role("button", name="Acknowledge").click()
    expect(alarm).to_have_count(n - 1)
    ev = api.get(f"/api/patients/{p['id']}/events").json()
    assert ev and ev[0]["acknowledged_at"] is not None
    # re-arm: still vented, nothing moves until a new session is started (STOP-3)
    page.get_by_role("button", name="Re-arm").click()
    expect(state).to_have_attribute("data-state", re.compile("idle|armed"), timeout=5000)
    expect(page.locator("#alarms [data-kind='engine']")).to_have_count(0)
    assert live_server.engine()["state"] in ("idle", "armed")
    b.shot("live-rearmed")


def test_stop_during_a_session_goes_through_the_stop_port_and_ends_the_run_as_stopped(
    browser, live_server
) -> None:
    """The Stop button sends its stop to the stop port too (outside the API's event loop, STOP-2 under
    load), then the acknowledged REST stop; whichever reaches the loop first, the run ends as stopped
    with no error on the page, and both are audited, the REST one with who stopped (LOG-2)."""
    import json
    import sqlite3

    b, page = browser, browser.page
    api, p = start_a_session(b, live_server, "STOP-01", minutes_ahead=250)
    state = page.locator("#live-state")
    page.get_by_role("button", name="Stop", exact=True).click()
    expect(state).to_have_attribute("data-state", re.compile("stopping|idle"), timeout=5000)
    expect(page.locator("#live-msg")).to_have_text("")
    for _ in range(200):  # the outcome is stored by the telemetry writer after the run ends
        run = api.get("/api/runs", params={"patient_id": p["id"]}).json()[0]
        if run["status"] != "running":
            break
        time.sleep(0.05)
    assert run["status"] == "stopped", run["status"]
    path = live_server.database_url.removeprefix("sqlite:///")
    with sqlite3.connect(path) as db:
        rows = [
            json.loads(r[0]) for r in db.execute("SELECT new FROM audit_log WHERE action = 'engine.stop'")
        ]
    assert {"reason": "clinician", "via": "stop-port", "authenticated": False} in rows, rows
    assert {"reason": "clinician", "authenticated": True} in rows, rows


def test_progress_report_charts_csv_and_print(browser, ids) -> None:
    b, page = browser, browser.page
    b.login()
    b.wait_page("today")
    b.goto(f"#/report/{ids['hist']}", "report")
    for chart in ("#chart-range", "#chart-error", "#chart-assistance"):
        expect(page.locator(f"{chart} canvas")).to_have_count(1)
    expect(page.locator("#r-sessions")).to_have_text("200")
    expect(page.locator("#report-sessions tbody tr")).to_have_count(200)
    expect(page.locator(".flags li")).to_have_count(5)  # seeded: sessions 7, 47, ... missed periods
    b.shot("report")
    with page.expect_download() as dl:
        page.locator("#report-csv").click()
    lines = Path(dl.value.path()).read_text().strip().split("\n")
    assert lines[0].startswith("run_id,started_at,status") and len(lines) == 201
    page.emulate_media(media="print")
    expect(page.locator("header.top")).to_be_hidden()
    expect(page.locator("#report-csv")).to_be_hidden()
    b.shot("report-print")
    page.emulate_media(media="screen")
    # the patient page with its plans, history and proposal controls
    b.goto(f"#/patient/{ids['hist']}", "patient")
    expect(page.locator("[data-plan]")).to_have_count(1)
    expect(page.locator("[data-run]")).to_have_count(20)
    page.get_by_role("button", name="Show all 200 sessions").click()
    expect(page.locator("[data-run]")).to_have_count(200)
    b.shot("patient")


def test_a_clinician_cannot_open_another_clinicians_patient(browser, ids, live_server) -> None:
    b, page = browser, browser.page
    b.allow(r"status of 404")
    b.login("alice")
    b.wait_page("today")
    expect(page.locator("main")).not_to_contain_text("BOB-01")
    for hash_ in (f"#/patient/{ids['other']}", f"#/report/{ids['other']}"):
        b.goto(hash_)
        expect(page.get_by_role("heading", level=1)).to_have_text("Not found")
        expect(page.locator("main")).not_to_contain_text("Bob's Patient")
    b.shot("not-found")
    api = live_server.api("alice")
    assert api.get(f"/api/patients/{ids['other']}").status_code == 404
    assert live_server.api("bob").get(f"/api/patients/{ids['other']}").status_code == 200


@pytest.mark.parametrize("browser", [{"width": 820, "height": 1180}], indirect=True)
def test_tablet_width_keeps_pages_usable_and_the_estop_on_screen(browser, ids) -> None:
    b, page = browser, browser.page
    b.login()
    b.wait_page("today")
    for name, hash_ in (
        ("today", "#/today"),
        ("live", "#/live"),
        ("report", f"#/report/{ids['hist']}"),
        ("schedule", "#/schedule"),
    ):
        b.goto(hash_, name)
        overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
        assert overflow <= 0, f"{name} scrolls sideways by {overflow}px at tablet width"
        b.shot(f"tablet-{name}")
    b.goto("#/live", "live")
    page.mouse.wheel(0, 2000)
    box = page.locator("#btn-estop").bounding_box()
    assert box and box["y"] >= 0 and box["y"] + box["height"] <= 1180 and box["height"] >= 60


def test_live_page_embeds_the_3d_view_from_the_reported_port(browser, live_server) -> None:
    b, page = browser, browser.page
    b.show_3d(True)
    b.login()
    b.wait_page("today")
    b.goto("#/live", "live")
    frame = page.locator("iframe#viewer")
    # another site than the dashboard's (localhost vs 127.0.0.1): Chromium renders it in its own process
    expect(frame).to_have_attribute("src", f"http://localhost:{live_server.viser_port}/")
    expect(frame).to_have_attribute("title", re.compile("3D view"))
    expect(page.frame_locator("iframe#viewer").locator("canvas").first).to_be_attached(timeout=20000)
    b.shot("live-3d", full_page=False)
    # the plan editor plays a plan on the simulated arm in the 3D view (a demo run: no session recorded)
    api = live_server.api("alice")
    p = new_patient(api, "PLAY-01")
    plan = new_plan(api, p["id"], webkit.SHORT_PLAN, name="playback")
    b.goto(f"#/plan/{plan['id']}", "plan")
    # a playback the loop stops because this shared machine missed its deadlines (WDG-1), before or after
    # it was seen running, is played again
    attempts = 5
    for attempt in range(attempts):
        page.get_by_role("button", name="Play on the simulated arm (3D)").click()
        expect(page.locator("iframe#plan-viewer-frame")).to_have_attribute(
            "src", f"http://localhost:{live_server.viser_port}/"
        )
        e = wait_engine(live_server, ("running", "fault"), timeout_s=30)
        if e["state"] == "running":
            e = wait_engine(live_server, ("idle", "fault"), timeout_s=40)
        if e["state"] == "idle":  # ran to its end, the page's heartbeat kept up
            break
        assert e["state"] == "fault", e["state"]
        assert (e["trip"] or {}).get("safety_id") == "WDG-1" and attempt < attempts - 1, e["trip"]
        print(
            f"attempt {attempt}: the loop missed its deadlines on this machine ({e['trip']}); playing again"
        )
        live_server.operator().post("/api/engine/rearm", json={"user": "test"})
        wait_engine(live_server, ("idle", "armed"))
        b.goto(f"#/plan/{plan['id']}", "plan")
    b.shot("plan-playback-3d", full_page=False)


def test_progression_proposal_edit_then_accept(browser, ids) -> None:
    b, page = browser, browser.page
    b.login()
    b.wait_page("today")
    b.goto(f"#/patient/{ids['prog']}", "patient")
    proposal = page.locator("[data-proposal='2']")
    expect(proposal).to_contain_text("Progression proposal: version 2")
    expect(proposal).to_contain_text("block 1 high_deg 14 → 16")
    b.shot("patient-proposal")
    proposal.get_by_role("link", name="Edit proposal").click()
    b.wait_page("plan")
    expect(page.locator(".pagehead")).to_contain_text("editing proposal v2")
    expect(page.locator("[data-block='0']").get_by_label("High [°]")).to_have_value("16")
    expect(page.locator("#preview-status")).to_have_text("Within the patient's limits.")
    b.shot("plan-edit-proposal")
    page.get_by_role("link", name="Back to the patient").click()
    b.wait_page("patient")
    page.locator("[data-proposal='2']").get_by_role("button", name="Accept proposal").click()
    expect(page.locator("[data-proposal]")).to_have_count(0)
    expect(page.locator("[data-plan]")).to_contain_text("active version 2")


def test_log_off_after_inactivity_without_input(browser, live_server) -> None:
    """The page's own polls would keep the server's inactivity timer alive: the page logs itself off after
    the server's inactivity bound without keyboard or pointer input (shortened here), and says why."""
    b, page = browser, browser.page
    b.login()
    b.wait_page("today")
    cookie = {c["name"]: c["value"] for c in b.context.cookies()}["rehab_session"]
    page.evaluate(
        "() => { window.__rehab.ctx.inactivityS = 1; window.__rehab.ctx.lastInput = Date.now() - 5000; }"
    )
    b.wait_page("login")
    expect(page.locator("#login-msg")).to_have_text("You were logged off after inactivity: log in again.")
    r = httpx.get(f"{live_server.url}/api/auth/me", cookies={"rehab_session": cookie})
    assert r.status_code == 401  # the server session is revoked, not only forgotten by the page


def test_calibrate_the_arm_from_the_patient_page_and_see_the_result(browser, live_server) -> None:
    """Before the first session the patient's page asks for a calibration; its button starts one that the
    live page follows (stop, E-STOP, heartbeats) and, once estimated, the page shows it in words."""
    b, page = browser, browser.page
    api = live_server.api("alice")
    p = new_patient(api, "CAL-01", speed_limit_deg_s=60.0)
    b.login()
    b.wait_page("today")
    b.goto(f"#/patient/{p['id']}", "patient")
    expect(page.locator("#cal-step")).to_contain_text(
        "calibrate the arm for this patient (about 30 s of gentle motion)"
    )
    page.get_by_role("button", name="Calibrate the arm").click()
    b.wait_page("live")
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=10000)
    expect(page.locator("#live-run")).to_contain_text(re.compile(r"Calibration run \d+"))
    expect(page.locator("#live-calibration-link")).to_be_visible(timeout=90000)
    run = api.get("/api/runs", params={"patient_id": p["id"]}).json()[0]
    assert run["kind"] == "calibration" and run["status"] == "completed", run  # a WDG-1 stop is retried
    page.locator("#live-calibration-link").click()
    b.wait_page("patient")
    expect(page.locator("[data-calibration='1']")).to_contain_text("holding the arm takes", timeout=30000)
    expect(page.locator("[data-calibration='1']")).to_contain_text("usable")
    expect(page.locator("#cal-step")).to_have_count(0)
    expect(page.locator("#btn-calibrate")).to_have_text("Calibrate again")
    b.shot("patient-calibrated")


def test_assess_the_passive_range_from_the_patient_page_and_see_the_result(browser, live_server) -> None:
    """The patient page's Assessments section starts a passive range assessment that the live page follows
    (stop, E-STOP, heartbeats); once analysed, the page shows the range in a therapist's words."""
    b, page = browser, browser.page
    api = live_server.api("alice")
    p = new_patient(api, "ASM-01", speed_limit_deg_s=60.0)
    b.login()
    b.wait_page("today")
    b.goto(f"#/patient/{p['id']}", "patient")
    prom = page.locator("[data-assessment-kind='prom']")
    expect(prom).to_contain_text("Not assessed yet.")
    page.get_by_role("button", name="Assess the passive range").click()
    b.wait_page("live")
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=10000)
    expect(page.locator("#live-run")).to_contain_text(re.compile(r"Assessment run \d+"))
    expect(page.locator("#live-assessment-link")).to_be_visible(timeout=90000)
    run = api.get("/api/runs", params={"patient_id": p["id"]}).json()[0]
    assert run["kind"] == "assessment" and run["status"] == "completed", run  # a WDG-1 stop is retried
    page.locator("#live-assessment-link").click()
    b.wait_page("patient")
    result = prom.locator("[data-assessment='1']")
    expect(result).to_contain_text(re.compile(r"Passive range -?\d+°–\d+° \(\d+°\)"), timeout=30000)
    stored = api.get(f"/api/patients/{p['id']}/assessments/latest", params={"kind": "prom"}).json()
    got = {f["quantity"]: f["value"] for f in stored["findings"]}
    # the simulated arm has no patient: nothing resists, the arm goes to the allowed limits
    assert abs(got["prom_extension_deg"] - 0.0) <= 3.0 and abs(got["prom_flexion_deg"] - 40.0) <= 3.0
    lo, hi = round(got["prom_extension_deg"]), round(got["prom_flexion_deg"])  # as the page rounds: no "-0"
    span = round(got["prom_flexion_deg"] - got["prom_extension_deg"])
    expect(result).to_contain_text(f"{lo}°–{hi}° ({span}°)")
    expect(result).to_contain_text("flexion, extension at the allowed limit")
    expect(result).to_contain_text("usable")
    expect(page.locator("[data-assessment-kind='stretch']")).to_contain_text("Not assessed yet.")
    b.shot("patient-assessed")
    # the progress report lists it among the robot assessments, in the same words
    b.goto(f"#/report/{p['id']}", "report")
    row = page.locator("#report-assessments [data-assessment='1']")
    expect(row).to_contain_text("Passive range of motion")
    expect(row).to_contain_text(f"{lo}°–{hi}° ({span}°)")
