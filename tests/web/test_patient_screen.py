"""The patient's screen in real browsers: the clinician opens it from the live session; a second browser
(a tablet: no login, touch, portrait) shows the target and the arm moving, sends a pause request that the
clinician sees and answers, shows the E-STOP after an e-stop and "session ended" when the run ends; it
offers no control other than the pause request, and its link answers 410 afterwards."""

from __future__ import annotations

import datetime as dt
import itertools
import re
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import webkit
from playwright.sync_api import expect

pytestmark = [pytest.mark.browser, pytest.mark.flaky(reruns=2)]

_N = itertools.count(1)
TABLET = {"width": 800, "height": 1280}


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


@pytest.fixture
def tablet(playwright_instance: Any, tmp_path) -> Iterator[Any]:  # noqa: ANN001
    """A second Chromium with no login: the patient's tablet (touch, portrait)."""
    ctx = playwright_instance.chromium.launch_persistent_context(
        str(tmp_path / "tablet-profile"),
        executable_path=str(webkit.CHROMIUM),
        args=webkit.CHROMIUM_ARGS,
        headless=True,
        viewport=TABLET,
        has_touch=True,
        is_mobile=True,
        locale="en-GB",
    )
    ctx.set_default_timeout(15000)
    page = ctx.pages[0] if ctx.pages else ctx.new_page()
    errors: list[str] = []
    webkit.console_guard(page, errors)
    try:
        yield page
    finally:
        ctx.close()
    # the browser logs the expected 410 of an expired link; anything else is a fault of the page
    bad = [e for e in errors if not re.search(r"status of 410|WebSocket connection .* failed", e)]
    assert not bad, "console errors on the patient's screen:\n" + "\n".join(bad)


def start_session(b, live_server, code: str, blocks: list[dict], minutes_ahead: float) -> httpx.Client:  # noqa: ANN001
    api = live_server.api("alice")
    code = f"{code}-{next(_N)}"
    p = api.post(
        "/api/patients",
        json={
            "code": code,
            "display_name": "Greta Example",
            "affected_side": "right",
            "theta_min_deg": 0.0,
            "theta_max_deg": 40.0,
            "speed_limit_deg_s": 90.0,
            "p_max_bar": 5.0,
        },
    ).json()
    plan = api.post("/api/plans", json={"patient_id": p["id"], "name": "screen", "blocks": blocks}).json()
    at = webkit.local_now() + dt.timedelta(minutes=minutes_ahead + 7 * next(_N))
    r = api.post(
        "/api/schedule",
        json={
            "patient_id": p["id"],
            "plan_id": plan["id"],
            "station": webkit.STATION,
            "starts_at": at.astimezone(dt.UTC).isoformat(),
        },
    )
    assert r.status_code == 201, r.text
    b.login()
    b.wait_page("today")
    b.goto(f"#/live?scheduled={r.json()['id']}", "live")
    b.page.get_by_role("button", name="Start").click()
    expect(b.page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=10000)
    return api


def open_patient_screen(b) -> str:  # noqa: ANN001
    page = b.page
    page.get_by_role("button", name="Patient screen").click()
    url = page.locator("#patient-screen-url")
    expect(url).to_have_value(re.compile(r"/patient\?lang=en#[A-Za-z0-9_-]{43}$"))
    expect(page.locator("#patient-screen-qr")).to_be_visible()
    webkit.wait_js(page, "() => document.getElementById('patient-screen-qr').naturalWidth > 100")  # it drew
    return str(url.input_value())


def ball_deg(tab) -> float:  # noqa: ANN001
    return float(tab.locator("#ps-ball").get_attribute("data-deg"))


def test_patient_screen_shows_the_arm_moving_takes_a_pause_request_and_the_estop(
    browser, tablet, live_server
) -> None:
    b, page = browser, browser.page
    start_session(
        b,
        live_server,
        "SCREEN-01",
        [
            {
                "kind": "convex",
                "low_deg": 2.5,
                "high_deg": 20.0,
                "period_s": 6.0,
                "cycles": 1,
                "repetitions": 6,
            }
        ],
        minutes_ahead=320,
    )
    url = open_patient_screen(b)
    token = url.rsplit("#", 1)[1]
    tablet.goto(url)
    expect(tablet.locator("#ps-state")).to_have_text("Moving", timeout=10000)
    expect(tablet.locator("#ps-hello")).to_have_text("Hello Greta")
    expect(tablet.locator("#ps-flag")).to_have_attribute("data-deg", "20.0", timeout=10000)  # the goal
    expect(tablet.locator("#ps-goal")).to_contain_text(re.compile("reach the star at 20°|Star reached"))
    expect(tablet.locator("#ps-zone")).to_have_attribute("data-deg", re.compile(r"^-?\d"))
    seen = {round(ball_deg(tablet))}
    deadline = time.monotonic() + 10
    while len(seen) < 4 and time.monotonic() < deadline:  # the ball follows the arm over its range
        tablet.wait_for_timeout(200)
        seen.add(round(ball_deg(tablet)))
    assert len(seen) >= 4, (
        seen,
        live_server.engine()["state"],
        tablet.evaluate("() => window.__patientScreen.view"),
    )
    expect(tablet.locator("#ps-rep")).to_have_text(re.compile(r"^[1-6] of 6$"))
    expect(tablet.locator("#ps-stars")).to_have_text(re.compile(r"^★ [1-6] / 6$"), timeout=15000)  # earned
    # no control but the pause request; no navigation, no form
    assert tablet.locator("button").count() == 1
    assert tablet.locator("a, input, select, textarea, iframe").count() == 0
    assert "Example" not in tablet.locator("body").inner_text()  # the first name only
    b.shot("live-patient-screen", full_page=False)
    tablet.screenshot(path=str(b.shots / f"{b.test}--patient-screen-tablet.png"))
    # portrait and landscape: the arc, the score and the button on screen without scrolling
    for size in (TABLET, {"width": TABLET["height"], "height": TABLET["width"]}):
        tablet.set_viewport_size(size)
        for sel in ("#ps-gauge", "#ps-stars", "#ps-pause"):
            box = tablet.locator(sel).bounding_box()
            assert box and box["y"] >= 0 and box["y"] + box["height"] <= size["height"], (size, sel, box)
            assert box["x"] >= 0 and box["x"] + box["width"] <= size["width"], (size, sel, box)
    tablet.screenshot(path=str(b.shots / f"{b.test}--patient-screen-landscape.png"))
    tablet.set_viewport_size(TABLET)

    # the pause request: the run pauses, the clinician sees the request and resumes
    tablet.get_by_role("button", name="I need a pause").tap()
    expect(tablet.locator("#ps-state")).to_have_text("Paused", timeout=5000)
    expect(tablet.locator("#ps-pause-note")).to_contain_text("therapist has been told")
    expect(tablet.get_by_role("button", name="I need a pause")).to_be_disabled()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "paused", timeout=5000)
    ask = page.locator("#patient-pause-request")
    expect(ask).to_contain_text("asked for a pause", timeout=5000)
    b.shot("live-patient-pause-request", full_page=False)
    page.get_by_role("button", name="Resume").click()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=5000)
    expect(ask).to_be_hidden(timeout=5000)
    expect(tablet.locator("#ps-state")).to_have_text("Moving", timeout=5000)
    expect(tablet.get_by_role("button", name="I need a pause")).to_be_enabled()

    # the E-STOP on the clinician's page: the patient's screen says so, and that the session ended
    page.locator("#btn-estop").click()
    expect(tablet.locator("#ps-estop")).to_be_visible(timeout=5000)
    expect(tablet.locator("#ps-estop")).to_contain_text("E-STOP")
    expect(tablet.locator("#ps-ended")).to_contain_text("Session ended")
    expect(tablet.locator("#ps-ended")).to_contain_text("emergency stop")
    tablet.screenshot(path=str(b.shots / f"{b.test}--patient-screen-estop.png"))
    r = httpx.get(f"{live_server.url}/api/patient-view/{token}")
    assert r.status_code == 410 and r.json()["session"]["estop"] is True
    assert httpx.post(f"{live_server.url}/api/patient-view/{token}/pause-request").status_code == 410


def test_patient_screen_says_session_ended_when_the_run_completes(browser, tablet, live_server) -> None:
    b = browser
    for attempt in range(3):  # a run the loop stops on this shared machine (WDG-1) is run again
        start_session(b, live_server, "SCREEN-02", webkit.SHORT_PLAN, minutes_ahead=360 + 30 * attempt)
        url = open_patient_screen(b)
        tablet.goto(url)
        expect(tablet.locator("#ps-state")).to_have_text(re.compile("Moving|Getting ready"), timeout=10000)
        expect(tablet.locator("#ps-ended")).to_be_visible(timeout=40000)
        r = httpx.get(f"{live_server.url}/api/patient-view/{url.rsplit('#', 1)[1]}")
        assert r.status_code == 410
        for _ in range(100):  # the outcome is stored just after the engine ends the run
            how = httpx.get(f"{live_server.url}/api/patient-view/{url.rsplit('#', 1)[1]}").json()["session"][
                "how"
            ]
            if how != "ending":
                break
            time.sleep(0.05)
        if how == "completed":
            break
        print(f"attempt {attempt}: the run ended {how} on this machine; running it again")
        live_server.operator().post("/api/engine/rearm", json={"user": "test"})
        wait_engine(live_server, ("idle", "armed"))
    assert how == "completed"
    ended = tablet.locator("#ps-ended")
    expect(ended).to_contain_text("Session ended")
    expect(ended).to_contain_text("Well done")
    expect(tablet.locator("#ps-estop")).to_be_hidden()
    expect(tablet.get_by_role("button", name="I need a pause")).to_be_disabled()
    tablet.screenshot(path=str(b.shots / f"{b.test}--patient-screen-ended.png"))
