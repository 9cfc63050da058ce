"""The dashboard as a therapist uses it, in Chromium: the printed report, loop health after a run that
missed periods, plan playback's Stop, the schedule's layout, plain-language messages, layout at tablet and
laptop widths, languages and dark mode, compression, notes and goals."""

from __future__ import annotations

import datetime as dt
import re
import time

import pytest
import webkit
from playwright.sync_api import expect
from test_dashboard import book, engine_idle, field_error, new_patient, new_plan, wait_engine  # noqa: F401 (engine_idle: autouse)

pytestmark = [pytest.mark.browser, pytest.mark.flaky(reruns=2)]

A4_CSS_PX = 718  # A4 (210 mm) less 1 cm margins each side, at 96 px/in: the width a print lays out in

CANVAS_SIZES = """() => [...document.querySelectorAll('.chart canvas')].map((c) => {
  const r = c.getBoundingClientRect(); return [c.closest('.chart').id, r.width, r.height]; })"""


def test_printed_report_keeps_its_charts_and_flags_a_session_below_the_allowed_minimum(browser, ids) -> None:
    b, page = browser, browser.page
    b.login()
    b.wait_page("today")
    b.goto(f"#/report/{ids['low']}", "report")
    expect(page.locator("#chart-range canvas")).to_have_count(1)
    # the allowed minimum is drawn as well as the maximum, and the session at -1.1 deg is flagged
    expect(page.locator("#chart-range .u-legend")).to_contain_text("allowed min")
    expect(page.locator("#chart-range .u-legend")).to_contain_text("allowed max")
    expect(page.locator("#r-outside")).to_have_text("1")
    expect(page.locator("#range-flags li")).to_have_count(1)
    expect(page.locator("#range-flags li")).to_contain_text(
        "-1.1° , below the allowed minimum 0.0°".replace(" ,", ",")
    )
    expect(page.locator("#report-sessions tr.outside")).to_have_count(1)
    # the server's printable page is linked from the report
    expect(page.locator("#report-html")).to_have_attribute(
        "href", f"/api/patients/{ids['low']}/progress.html"
    )

    b.goto(f"#/report/{ids['hist']}", "report")
    expect(page.locator("#chart-assistance canvas")).to_have_count(1)
    page.set_viewport_size({"width": A4_CSS_PX, "height": 1000})
    page.emulate_media(media="print")
    main_w = page.evaluate("document.querySelector('main').getBoundingClientRect().width")
    sizes = {name: (w, hgt) for name, w, hgt in page.evaluate(CANVAS_SIZES)}
    assert set(sizes) == {"chart-range", "chart-error", "chart-assistance"}, sizes
    # the range chart spans the page, the two others half of it each; all keep a readable height
    assert sizes["chart-range"][0] >= 0.9 * main_w and sizes["chart-range"][1] >= 100, (main_w, sizes)
    for name in ("chart-error", "chart-assistance"):
        assert sizes[name][0] >= 0.4 * main_w and sizes[name][1] >= 60, (main_w, sizes)
    overflow = page.evaluate("document.documentElement.scrollWidth - document.documentElement.clientWidth")
    assert overflow <= 0, f"the printed report is {overflow}px wider than the paper"
    pdf = page.pdf(format="A4", margin={"top": "1cm", "bottom": "1cm", "left": "1cm", "right": "1cm"})
    (b.shots / f"{b.test}--report.pdf").write_bytes(pdf)
    assert pdf.startswith(b"%PDF") and len(pdf) > 50_000  # charts as images, not only their legends
    b.shot("report-print")

    # the server's progress.html prints its whole table, unclipped, and flags the session below the minimum
    page.goto(f"{b.base}/api/patients/{ids['low']}/progress.html")
    expect(page.locator("tr.outside")).to_have_count(1)
    expect(page.locator("body")).to_contain_text("below the allowed minimum")
    page.goto(f"{b.base}/api/patients/{ids['hist']}/progress.html")
    right = page.evaluate(
        "Math.max(...[...document.querySelectorAll('table')].map((t) => t.getBoundingClientRect().right))"
    )
    width = page.evaluate("document.documentElement.clientWidth")
    assert right <= width, f"the table is clipped: its right edge {right}px on a {width}px page"
    assert page.evaluate("document.documentElement.scrollWidth") <= width
    b.shot("progress-html-print")


def open_live_after(b, run_id: int) -> None:  # noqa: ANN001
    """The live page as it is right after ``run_id`` ended in this tab."""
    b.goto("#/today", "today")
    b.page.evaluate(f"() => sessionStorage.setItem('rehab.run', '{run_id}')")
    b.goto("#/live", "live")


def test_loop_health_after_a_run_that_missed_periods_or_had_an_outage_is_not_ok(
    browser, live_server, ids
) -> None:
    b, page = browser, browser.page
    api = live_server.api("alice")
    runs = api.get("/api/runs", params={"patient_id": ids["hist"], "limit": 1000}).json()
    missed = next(r for r in runs if (r["timing_summary"] or {}).get("missed_periods", 0) > 0)
    clean = next(r for r in runs if (r["timing_summary"] or {}).get("missed_periods") == 0)
    low = api.get("/api/runs", params={"patient_id": ids["low"], "limit": 10}).json()
    outage = next(r for r in low if (r["timing_summary"] or {}).get("outages"))
    b.login()
    b.wait_page("today")
    health = page.locator("#loop-health")

    open_live_after(b, missed["id"])
    expect(health).to_have_attribute("data-level", "warn")
    expect(health.locator("b")).to_contain_text(
        f"last session (run {missed['id']}): 2 missed control periods"
    )
    expect(page.locator("#ro-missed")).to_have_text("2")
    # the sentence is shown whole, not cut off
    assert page.evaluate(
        "(() => { const el = document.querySelector('#loop-health b');"
        " return el.scrollWidth <= el.clientWidth + 1; })()"
    )
    b.shot("loop-health-missed", full_page=False)

    open_live_after(b, outage["id"])
    expect(health).to_have_attribute("data-level", "warn")
    expect(health.locator("b")).to_contain_text("1 outage (longest 35 ms)")

    # a run with no outage (only its budget recorded) is OK
    kept = next(r for r in low if r["timing_summary"].get("outages") == 0)
    open_live_after(b, kept["id"])
    expect(health).to_have_attribute("data-level", "ok")
    expect(health.locator("b")).to_have_text(f"OK: the last session (run {kept['id']}) kept every period")

    open_live_after(b, clean["id"])
    expect(health).to_have_attribute("data-level", "ok")
    expect(health.locator("b")).to_have_text(f"OK: the last session (run {clean['id']}) kept every period")
    expect(page.locator("#ro-missed")).to_have_text("0")


LONG_PLAN = [{"kind": "convex", "low_deg": 2.5, "high_deg": 14.0, "period_s": 8.0, "cycles": 4}]


def test_plan_playback_has_a_stop_that_ends_it_without_latching(browser, live_server) -> None:
    b, page = browser, browser.page
    api = live_server.api("alice")
    p = new_patient(api, "PSTOP")
    plan = new_plan(api, p["id"], LONG_PLAN, name="playback stop")
    b.login()
    b.wait_page("today")
    b.goto(f"#/plan/{plan['id']}", "plan")
    stop = page.locator("#play-stop")
    expect(stop).to_be_disabled()
    for attempt in range(3):
        page.get_by_role("button", name="Play on the simulated arm (3D)").click()
        e = wait_engine(live_server, ("running", "fault"), timeout_s=40)
        if e["state"] == "running":
            break
        assert (e["trip"] or {}).get("safety_id") == "WDG-1" and attempt < 2, e["trip"]
        live_server.operator().post("/api/engine/rearm", json={"user": "test"})
        wait_engine(live_server, ("idle", "armed"))
        b.goto("#/today", "today")
        b.goto(f"#/plan/{plan['id']}", "plan")
    expect(stop).to_be_enabled(timeout=5000)
    expect(page.get_by_role("button", name="Play on the simulated arm (3D)")).to_be_disabled()
    stop.click()
    e = wait_engine(live_server, ("idle", "armed", "fault"), timeout_s=10)
    assert e["state"] in ("idle", "armed") and e["trip"] is None, e  # stopped, not latched
    expect(stop).to_be_disabled(timeout=5000)
    expect(page.get_by_role("button", name="Play on the simulated arm (3D)")).to_be_enabled()


def test_schedule_draws_bookings_minutes_apart_side_by_side(browser, live_server) -> None:
    b, page = browser, browser.page
    api = live_server.api("alice")
    p = new_patient(api, "SCHED")
    plan = new_plan(api, p["id"], webkit.SHORT_PLAN, name="short")
    start = webkit.local_now().replace(second=0, microsecond=0) + dt.timedelta(hours=1)
    if start.date() != webkit.local_now().date():
        start -= dt.timedelta(hours=2)
    ids = []
    for k in range(3):  # 3 bookings 4 minutes apart: their boxes (at least 18 px tall) would overlap
        r = api.post(
            "/api/schedule",
            json={
                "patient_id": p["id"],
                "plan_id": plan["id"],
                "station": f"room-{p['id']}",
                "starts_at": (start + dt.timedelta(minutes=4 * k)).astimezone(dt.UTC).isoformat(),
            },
        )
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    b.login()
    b.wait_page("today")
    b.goto(f"#/schedule?view=day&day={start.strftime('%Y-%m-%d')}", "schedule")
    boxes = []
    for i in ids:
        slot = page.locator(f"[data-slot='{i}']")
        expect(slot).to_be_visible()
        boxes.append(slot.bounding_box())

    def overlap(a: dict, c: dict) -> bool:
        return not (
            a["x"] + a["width"] <= c["x"] + 0.5
            or c["x"] + c["width"] <= a["x"] + 0.5
            or a["y"] + a["height"] <= c["y"] + 0.5
            or c["y"] + c["height"] <= a["y"] + 0.5
        )

    for i, a in enumerate(boxes):
        for c in boxes[i + 1 :]:
            assert not overlap(a, c), boxes
    assert all(x["width"] >= 20 for x in boxes), boxes
    b.shot("schedule-side-by-side")


def hint_of(page, label: str, scope) -> str:  # noqa: ANN001
    el = scope.get_by_label(label, exact=True)
    hint_id = el.get_attribute("aria-describedby").split()[0]
    return page.locator(f"#{hint_id}").inner_text()


def test_plan_errors_in_plain_words_all_at_once_with_the_patients_range_as_hints(
    browser, live_server
) -> None:
    b, page = browser, browser.page
    b.allow(r"status of 422")
    api = live_server.api("alice")
    p = new_patient(api, "MSG", theta_max_deg=25.0, speed_limit_deg_s=60.0)
    blocks = [
        {"kind": "hold", "angle_deg": 5.0, "duration_s": 2.0},
        {"kind": "convex", "low_deg": 2.0, "high_deg": 12.0, "period_s": 10.0, "cycles": 1},
    ]
    plan = new_plan(api, p["id"], blocks, name="messages")
    b.login()
    b.wait_page("today")
    b.goto(f"#/plan/{plan['id']}", "plan")
    status = page.locator("#preview-status")
    expect(status).to_have_text("Within the patient's limits.")
    hold, convex = page.locator("[data-block='0']"), page.locator("[data-block='1']")
    # the hints give the patient's allowed range and speed cap, not the API's bounds (-180 to 180)
    assert hint_of(page, "High [°]", convex) == "allowed 0 to 25°"
    assert hint_of(page, "Angle [°]", hold) == "allowed 0 to 25°"
    assert hint_of(page, "Speed limit [°/s]", convex) == "up to the patient's 60°/s"
    # two blocks outside the range: both said at once, numbered as the page numbers them
    hold.get_by_label("Angle [°]").fill("30")
    convex.get_by_label("High [°]").fill("40")
    expect(status).to_contain_text(
        "Block 1 (Hold): Angle 30° is outside the patient's allowed range 0 to 25°"
    )
    expect(status).to_contain_text(
        "Block 2 (Convex): High 40° is outside the patient's allowed range 0 to 25°"
    )
    expect(field_error(page, "Angle [°]", hold)).to_contain_text("outside the patient's allowed range")
    expect(field_error(page, "High [°]", convex)).to_contain_text("outside the patient's allowed range")
    text = status.inner_text()
    for engineer in ("block 0", "blocks[", "_deg", "stepped_square", "(convex)"):
        assert engineer not in text, text
    b.shot("plan-plain-errors")
    # a value below the schema's minimum and a too-short period: plain words beside both fields
    hold.get_by_label("Angle [°]").fill("5")
    convex.get_by_label("High [°]").fill("20")
    convex.get_by_label("Period [s]").fill("2")
    expect(field_error(page, "Period [s]", convex)).to_contain_text(
        "a period of 2 s is too short for a 18° move at the speed cap of 60°/s"
    )
    hold.get_by_label("Duration [s]").fill("-1")
    expect(field_error(page, "Duration [s]", hold)).to_have_text(
        re.compile(r"^must be (at least|more than) ")
    )
    expect(status).to_contain_text("Block 1, Duration")


OVERFLOW = "document.documentElement.scrollWidth - document.documentElement.clientWidth"
SMALL_TARGETS = """() => [...document.querySelectorAll('button, a.button, select, input:not([type=checkbox]), #nav a')]
  .filter((el) => el.offsetParent !== null && !el.closest('.cal'))
  .map((el) => [el.id || el.textContent.trim().slice(0, 30) || el.tagName, el.getBoundingClientRect().height])
  .filter(([, hgt]) => hgt < 44)"""


@pytest.mark.parametrize(
    "browser",
    [{"width": 1024, "height": 768}, {"width": 1180, "height": 820}],
    indirect=True,
    ids=["1024", "1180"],
)
def test_laptop_and_landscape_tablet_no_sideways_scroll_sticky_estop_and_44px_targets(browser, ids) -> None:
    b, page = browser, browser.page
    b.login()
    b.wait_page("today")
    width = page.viewport_size["width"]
    for name, hash_ in (
        ("today", "#/today"),
        ("patient", f"#/patient/{ids['hist']}"),
        ("report", f"#/report/{ids['hist']}"),
        ("schedule", "#/schedule"),
        ("live", "#/live"),
        ("plan", f"#/plan/{ids['hist_plan']}"),
    ):
        b.goto(hash_, name)
        assert page.evaluate(OVERFLOW) <= 0, (
            f"{name} scrolls sideways by {page.evaluate(OVERFLOW)}px at {width}px"
        )
        small = page.evaluate(SMALL_TARGETS)
        assert not small, f"{name}: touch targets under 44 px: {small}"
    # on the live page the E-STOP, the state bar and the header's E-STOP stay in sight however far it scrolls
    b.goto("#/live", "live")
    page.mouse.wheel(0, 3000)
    webkit.wait_js(page, "() => window.scrollY > 100")
    vh = page.viewport_size["height"]
    for sel in ("#btn-estop", "#live-state", "#estop-mini"):
        box = page.locator(sel).bounding_box()
        assert box and box["y"] >= 0 and box["y"] + box["height"] <= vh, (
            sel,
            box,
            page.evaluate("window.scrollY"),
        )
    b.shot("live-scrolled", full_page=False)


def test_title_focus_ring_not_shown_on_route_change(browser, ids) -> None:
    b, page = browser, browser.page
    b.login()
    b.wait_page("today")
    page.keyboard.press("Tab")  # keyboard use: :focus-visible would show on programmatic focus
    page.locator("#nav").get_by_role("link", name="Schedule").focus()
    page.keyboard.press("Enter")
    b.wait_page("schedule")
    assert page.evaluate("document.activeElement.tagName") == "H1"
    assert page.evaluate("getComputedStyle(document.activeElement).outlineStyle") == "none"
    page.emulate_media(media="print")
    assert page.evaluate("getComputedStyle(document.activeElement).outlineStyle") == "none"


def test_run_summary_in_therapist_words(browser, live_server, ids) -> None:
    b, page = browser, browser.page
    api = live_server.api("alice")
    runs = api.get("/api/runs", params={"patient_id": ids["hist"], "limit": 1000}).json()
    missed = next(r for r in runs if (r["timing_summary"] or {}).get("missed_periods", 0) > 0)
    b.login()
    b.wait_page("today")
    b.goto(f"#/run/{missed['id']}", "run")
    expect(page.locator("#run-loop-verdict")).to_contain_text("did not keep time: 2 missed control periods")
    expect(page.locator("#run-safety")).to_contain_text("No safety stop")
    text = page.locator("main").inner_text()
    for raw in ("t_s", "periods_to_vent", "lateness_p99_us", "safety_id"):
        assert raw not in text, raw


def test_language_switch_german_catalogue_numbers_and_dates_then_english(browser, ids) -> None:
    b, page = browser, browser.page
    b.login()
    b.wait_page("today")
    nav = page.locator("#nav")
    expect(nav.get_by_role("link", name="Today")).to_be_visible()
    page.get_by_label("Language").select_option("de")
    b.wait_page("today")
    expect(nav.get_by_role("link", name="Heute")).to_be_visible()
    expect(nav.get_by_role("link", name="Terminplan")).to_be_visible()
    expect(page.locator("#logout")).to_have_text("Abmelden")
    expect(page.locator("html")).to_have_attribute("lang", "de")
    b.goto(f"#/report/{ids['hist']}", "report")
    # numbers with the German decimal comma, dates in German
    expect(page.locator("#r-gain")).to_have_text(re.compile(r"^\d+,\d °$"))
    expect(page.get_by_role("heading", level=1)).to_have_text("Verlaufsbericht: History Patient")
    expect(page.locator("#report-csv")).to_have_text("CSV exportieren")
    got = page.evaluate(
        "async () => { const d = await import('./js/dom.js');"
        " return [d.fmt(2.345, 1), d.fmt(-0.004, 2), d.pct(0.125, 1), d.when('2026-03-05T10:30:00Z')]; }"
    )
    assert got[:3] == ["2,3", "0,00", "12,5 %"], got
    assert "März" in got[3] or "03.2026" in got[3], got
    b.goto("#/schedule", "schedule")
    expect(page.get_by_role("heading", level=1)).to_have_text("Terminplan")
    expect(page.get_by_role("button", name="Sitzung buchen")).to_be_visible()
    expect(page.get_by_label("Dauer [s]")).to_be_visible()
    b.goto(f"#/plan/{ids['hist_plan']}", "plan")
    expect(page.get_by_role("button", name="Auf dem simulierten Arm abspielen (3D)")).to_be_visible()
    expect(page.get_by_role("button", name="Als neue Version speichern")).to_be_visible()
    expect(page.locator("#pv-h")).to_have_text("Vorschau: θd(t) und Geschwindigkeit")
    b.goto(f"#/patient/{ids['hist']}", "patient")
    expect(page.locator("#pt-history")).to_have_text("Sitzungsverlauf")
    expect(page.locator("#pt-events")).to_have_text("Sicherheitsereignisse")
    expect(page.get_by_role("link", name="Verlaufsbericht")).to_be_visible()
    b.goto("#/live", "live")
    expect(page.get_by_role("button", name="Wieder freigeben", exact=True)).to_be_hidden()
    expect(page.locator("#live-state")).to_have_text(re.compile("Bereit|Scharf|Verbindung"))
    b.shot("german-live", full_page=False)
    page.reload()  # the choice is remembered in this browser
    b.wait_page("live")
    expect(nav.get_by_role("link", name="Heute")).to_be_visible()
    page.get_by_label("Sprache").select_option("en")
    b.wait_page("live")
    expect(nav.get_by_role("link", name="Today")).to_be_visible()
    assert page.evaluate("async () => (await import('./js/dom.js')).fmt(2.345, 1)") == "2.3"


def test_dark_mode_follows_the_browser_preference(browser, ids) -> None:
    b, page = browser, browser.page
    page.emulate_media(color_scheme="dark")
    b.login()
    b.wait_page("today")
    lum = """(sel) => { const c = getComputedStyle(document.querySelector(sel)).backgroundColor.match(/[\\d.]+/g).map(Number);
      return (0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]) / 255; }"""
    assert page.evaluate(lum, "html") < 0.15
    b.goto(f"#/report/{ids['hist']}", "report")
    assert page.evaluate(lum, ".panel") < 0.2
    ink = page.evaluate("getComputedStyle(document.querySelector('main h1')).color")
    assert page.evaluate(lum.replace("backgroundColor", "color"), "main h1") > 0.7, ink
    b.shot("dark-report", full_page=False)
    page.emulate_media(color_scheme="light")
    assert page.evaluate(lum, "html") > 0.85


def test_login_page_does_not_load_the_charts_and_today_fetches_only_what_it_shows(browser) -> None:
    b, page = browser, browser.page
    urls: list[str] = []
    page.on("request", lambda r: urls.append(r.url))
    b.goto("#/login", "login")
    assert not [u for u in urls if "uplot" in u.lower() or "charts.js" in u], urls
    # bytes on the wire, cold: compressed (gzip) files
    sent = page.evaluate(
        "performance.getEntriesByType('resource').concat(performance.getEntriesByType('navigation'))"
        ".reduce((a, e) => a + e.transferSize, 0)"
    )
    print(f"log-in page cold: {sent / 1024:.1f} KiB on the wire")
    assert 0 < sent < 120_000, sent
    urls.clear()
    b.login()
    b.wait_page("today")
    api = [u.split(b.base, 1)[1] for u in urls if "/api/" in u]
    assert not [u for u in api if u.split("?")[0] == "/api/plans"], api  # not every plan of every patient
    assert not [u for u in api if u.startswith("/api/runs?") and "limit=200" in u], api


def test_session_note_and_goal_attainment_are_stored_and_shown_in_the_report(
    browser, live_server, ids
) -> None:
    b, page = browser, browser.page
    b.allow(r"status of 422")
    api = live_server.api("alice")
    p = new_patient(api, "GOAL")
    b.login()
    b.wait_page("today")
    # a goal with its five levels, rated from the patient page
    b.goto(f"#/patient/{p['id']}", "patient")
    goals = page.locator("#goals")
    expect(goals).to_contain_text("No goals yet.")
    goals.get_by_text("Add a goal").click()
    form = page.locator("#goal-new")
    form.get_by_label("Goal", exact=True).fill("Elbow extension to 20°")
    form.get_by_role("button", name="Add goal").click()  # levels missing: refused, nothing stored
    expect(field_error(page, "-2: much less than expected", form)).to_have_text("describe this level")
    assert api.get(f"/api/patients/{p['id']}/goals").json()["goals"] == []
    for k, text in (("-2", "no extension"), ("-1", "10°"), ("0", "20°"), ("+1", "25°"), ("+2", "30°")):
        form.get_by_label(re.compile(rf"^{re.escape(k)}: ")).fill(text)
    form.get_by_label("Weight (1-10)").fill("2")
    form.get_by_role("button", name="Add goal").click()
    goal = goals.locator("[data-goal]")
    expect(goal).to_have_count(1)
    goal.get_by_role("button", name=re.compile(r"^Rate \+1: ")).click()
    expect(goal.locator(".goal-score")).to_contain_text("+1 (more than expected)")
    expect(page.locator("#gas-t")).to_contain_text("T-score 60.0")  # one goal at +1: 50 + 10
    b.shot("patient-goals")

    # the note of a session, on its summary
    runs = api.get("/api/runs", params={"patient_id": ids["low"], "limit": 10}).json()
    run = runs[0]
    b.goto(f"#/run/{run['id']}", "run")
    note = page.locator("#session-note")
    note.get_by_label("Pain (0 none – 10 worst)").fill("12")
    note.get_by_role("button", name="Add note").click()
    expect(field_error(page, "Pain (0 none – 10 worst)", note)).to_have_text("must be at most 10")
    note.get_by_label("Pain (0 none – 10 worst)").fill("3")
    note.get_by_label("Fatigue (0 none – 10 exhausted)").fill("6")
    note.get_by_label("Comment").fill("tired after the second block")
    note.get_by_role("button", name="Add note").click()
    expect(note.get_by_role("button", name="Save note")).to_be_visible()
    stored = api.get(f"/api/patients/{ids['low']}/notes").json()
    assert [(n["run_id"], n["pain"], n["fatigue"]) for n in stored] == [(run["id"], 3, 6)], stored
    b.goto(f"#/run/{run['id']}", "run")  # shown again when the summary is opened again
    expect(page.locator("#session-note").get_by_label("Comment")).to_have_value(
        "tired after the second block"
    )

    b.goto(f"#/report/{ids['low']}", "report")
    expect(page.locator("#report-notes tbody tr")).to_have_count(1)
    expect(page.locator("#report-notes")).to_contain_text("tired after the second block")
    b.goto(f"#/report/{p['id']}", "report")
    expect(page.locator("#r-gas")).to_contain_text("T-score 60.0")
    expect(page.locator("#report-goal-table")).to_contain_text("Elbow extension to 20°")


def test_STOP_1_3d_view_stays_visible_during_a_session_the_plot_keeps_drawing_and_the_estop_shows_at_once(
    browser, live_server
) -> None:
    b, page = browser, browser.page
    b.show_3d(True)
    api = live_server.api("alice")
    p = new_patient(api, "VIEW3D")
    plan = new_plan(api, p["id"], LONG_PLAN, name="3d")
    sched = book(api, p["id"], plan["id"], minutes_ahead=480)
    b.login()
    b.wait_page("today")
    b.goto(f"#/live?scheduled={sched['id']}", "live")
    expect(page.frame_locator("iframe#viewer").locator("canvas").first).to_be_attached(timeout=30000)
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=10000)
    webkit.wait_js(page, "() => window.__rehab.liveStats.drawn > 30")
    d0 = page.evaluate("window.__rehab.liveStats.drawn")
    t0 = time.monotonic()
    # about six seconds of motion (300 plot frames at 50/s) with the 3D view rendering beside the plot;
    # at under 15 frames/s this takes over 20 s and the poll fails
    webkit.wait_js(page, f"() => window.__rehab.liveStats.drawn > {d0 + 300}", timeout_s=20)
    stats = page.evaluate(
        """() => { const s = window.__rehab.liveStats; const l = s.lags.slice().sort((a, b) => a - b);
        return { drawn: s.drawn, fired: s.guard.fired, p95: l.length ? l[Math.floor(l.length * 0.95)] : null }; }"""
    )
    fps = (stats["drawn"] - d0) / (time.monotonic() - t0)
    print(f"with the 3D view shown: plot {fps:.0f} frames/s, sample-to-screen p95 {stats['p95']:.0f} ms")
    state = page.locator("#live-state").get_attribute("data-state")
    assert page.locator("iframe#viewer").count() == 1 and stats["fired"] == 0, (stats, state)
    assert fps >= 15, fps
    b.shot("live-3d-session", full_page=False)
    # E-STOP click to the fault shown on the state bar, with the 3D view rendering
    ms = page.evaluate(
        """() => new Promise((resolve, reject) => {
          const bar = document.getElementById('live-state');
          const t0 = performance.now();
          const obs = new MutationObserver(() => {
            if (bar.dataset.state === 'fault') { obs.disconnect(); resolve(performance.now() - t0); }
          });
          obs.observe(bar, { attributes: true, attributeFilter: ['data-state'] });
          document.getElementById('btn-estop').click();
          setTimeout(() => { obs.disconnect(); reject(new Error('no fault shown within 5 s')); }, 5000);
        })"""
    )
    print(f"E-STOP click to fault shown: {ms:.0f} ms")
    assert ms < 1000, ms
    e = wait_engine(live_server, ("fault",), timeout_s=5)
    assert e["last_sample"]["p1_cmd_bar"] == 0.0 and e["last_sample"]["p2_cmd_bar"] == 0.0
    page.get_by_role("button", name="Re-arm").click()
    wait_engine(live_server, ("idle", "armed"), timeout_s=10)


def test_patient_list_shows_last_and_next_session_status_and_filters_in_both_languages(
    browser, live_server, ids
) -> None:
    b, page = browser, browser.page
    api = live_server.api("alice")
    fresh = new_patient(api, "LIST")  # never treated: "new"
    b.login()
    b.wait_page("today")
    page.locator("#nav").get_by_role("link", name="Patients").click()
    b.wait_page("patients")
    rows = page.locator("#patient-list tbody tr[data-patient]")
    hist = page.locator(f"#patient-list tr[data-patient='{ids['hist']}']")
    expect(hist).to_be_visible()
    expect(hist).to_contain_text("History Patient")
    expect(hist.locator("td").nth(4)).not_to_contain_text("never treated")  # a last session, with its status
    expect(page.locator(f"#patient-list tr[data-patient='{ids['other']}']")).to_have_count(0)  # bob's
    b.shot("patient-list")
    # the status filter: only never-treated patients, the fresh one among them
    page.get_by_label("Status").select_option("new")
    expect(page.locator(f"#patient-list tr[data-patient='{fresh['id']}']")).to_be_visible()
    expect(hist).to_have_count(0)
    statuses = rows.evaluate_all("rs => [...new Set(rs.map((r) => r.dataset.status))]")
    assert statuses == ["new"], statuses
    expect(page.locator(f"#patient-list tr[data-patient='{fresh['id']}']")).to_contain_text("never treated")
    page.get_by_label("Status").select_option("")
    # the search: part of the code, any case
    page.get_by_label("Search patients").fill(fresh["code"].lower())
    expect(rows).to_have_count(1)
    expect(rows.first).to_have_attribute("data-patient", str(fresh["id"]))
    page.get_by_label("Search patients").fill("no such patient at all")
    expect(page.locator("#patient-list")).to_contain_text("No patient matches.")
    # German: the list's words and the status names
    page.get_by_label("Language").select_option("de")
    b.wait_page("patients")
    expect(page.get_by_role("heading", level=1)).to_have_text("Patienten")
    expect(page.locator("#patient-list thead")).to_contain_text("Letzte Sitzung")
    expect(page.locator("#patient-list thead")).to_contain_text("Nächste Sitzung")
    expect(hist.locator("[class~='badge']").last).to_have_text(
        re.compile("aktiv|inaktiv|braucht Aufmerksamkeit")
    )
    b.goto("#/today", "today")
    expect(page.locator("#today-patients")).to_have_text("Patienten")
    page.get_by_label("Sprache").select_option("en")
    b.wait_page("today")
