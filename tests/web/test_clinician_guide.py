"""The screenshots of docs/clinician-guide.md, made from the running server with its demo data at every
run of the browser tests, and a check that every picture the guide shows was made here at the size the
guide has it. They are written beside the other test artefacts; ``REHAB_GUIDE_SHOTS=write`` writes them
into docs/clinician-guide/ instead (to refresh the guide after the pages changed)."""

from __future__ import annotations

import os
import re
import struct
import time
from pathlib import Path

import pytest
import webkit
from playwright.sync_api import expect
from test_dashboard import book, engine_idle, new_patient, new_plan  # noqa: F401 (engine_idle: autouse)

pytestmark = [pytest.mark.browser, pytest.mark.flaky(reruns=2)]

GUIDE = webkit.REPO / "docs" / "clinician-guide.md"
GUIDE_SHOTS = webkit.REPO / "docs" / "clinician-guide"
SHOTS = (
    GUIDE_SHOTS if os.environ.get("REHAB_GUIDE_SHOTS") == "write" else webkit.ARTIFACTS / "clinician-guide"
)


def test_clinician_guide_screenshots_are_made_from_the_demo(browser, live_server, ids) -> None:
    b, page = browser, browser.page
    SHOTS.mkdir(parents=True, exist_ok=True)
    t0 = time.time()

    def shot(name: str) -> None:
        page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=False)

    b.goto("#/login", "login")
    shot("01-login")
    b.login()
    b.wait_page("today")
    shot("02-today")
    b.goto(f"#/patient/{ids['hist']}", "patient")
    shot("03-patient")
    b.goto(f"#/plan/{ids['hist_plan']}", "plan")
    expect(page.locator("#preview-plot canvas")).to_have_count(1)
    shot("04-plan")
    b.goto("#/schedule", "schedule")
    shot("05-schedule")
    b.goto(f"#/report/{ids['hist']}", "report")
    expect(page.locator("#chart-range canvas")).to_have_count(1)
    shot("07-report")
    run = live_server.api("alice").get("/api/runs", params={"patient_id": ids["hist"], "limit": 1}).json()[0]
    b.goto(f"#/run/{run['id']}", "run")
    shot("08-run")
    # a session started, then the E-STOP: latched, vented, the alarm shown until acknowledged
    api = live_server.api("alice")
    p = new_patient(api, "GUIDE")
    plan = new_plan(
        api, p["id"], [{"kind": "convex", "low_deg": 2.5, "high_deg": 14.0, "period_s": 8.0, "cycles": 4}]
    )
    sched = book(api, p["id"], plan["id"], minutes_ahead=420)
    b.goto(f"#/live?scheduled={sched['id']}", "live")
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=10000)
    webkit.wait_js(page, "() => window.__rehab.liveStats.drawn > 60")
    shot("06-live")
    page.locator("#btn-estop").click()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "fault", timeout=5000)
    expect(page.locator("#alarms [data-event]").first).to_be_visible(timeout=15000)
    shot("09-estop")
    page.get_by_role("button", name="Re-arm").click()
    expect(page.locator("#live-state")).to_have_attribute(
        "data-state", re.compile("idle|armed"), timeout=5000
    )

    shown = re.findall(r"\]\((clinician-guide/[\w-]+\.png)\)", GUIDE.read_text(encoding="utf-8"))
    assert shown, "the guide shows no screenshot"
    for rel in shown:
        made, kept = SHOTS / Path(rel).name, GUIDE.parent / rel
        assert made.is_file() and made.stat().st_mtime >= t0 - 1, f"{rel} was not made by this test"
        assert kept.is_file(), f"the guide shows {rel}, which is not in docs/ (REHAB_GUIDE_SHOTS=write)"
        assert png_size(made) == png_size(kept), f"{rel} is no longer the size the guide shows"


def png_size(path: Path) -> tuple[int, int]:
    """A PNG's width and height (its IHDR chunk)."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])
