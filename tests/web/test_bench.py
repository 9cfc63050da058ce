"""Benchmark mode of the browser tests (``REHAB_WEB_BENCH=1``): the dashboard's targets, measured and printed.

* first meaningful paint on loopback (target <= 1 s): the log-in page's first contentful paint and the time
  its form is complete; the Today page of a logged-in clinician on a fresh load;
* the live plot during a session on the simulated arm (target >= 30 frames/s, <= 100 ms sample to screen):
  redraws per second, and for each drawn sample the time from its loop period (engine clock, mapped to the
  page clock with the offset from the fastest ``GET /api/engine`` round trip, error <= RTT/2) to the start
  of the next animation frame (when the canvas is on screen); with the 3D view off and on;
* the progress report of a patient with 200 sessions (target <= 1 s): from navigation start to the page
  complete with its three charts drawn.

Figures go to stdout and ``artifacts/web-bench.json``.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import time

import pytest
import webkit
from playwright.sync_api import expect

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        os.environ.get("REHAB_WEB_BENCH") != "1", reason="benchmark mode: set REHAB_WEB_BENCH=1"
    ),
]

STATS = """() => {
  const s = window.__rehab.liveStats, f = s.frames, l = s.lags.slice().sort((a, b) => a - b);
  const q = (p) => l.length ? l[Math.min(l.length - 1, Math.floor(p * l.length))] : null;
  return { fps: f.length > 1 ? (f.length - 1) * 1000 / (f[f.length - 1] - f[0]) : 0, lag_p50_ms: q(0.5),
           lag_p95_ms: q(0.95), lag_max_ms: l.length ? l[l.length - 1] : null, lag_n: l.length,
           stream_msg_s: window.__rehab.link.sampleRate(), offset_rtt_ms: window.__rehab.link.bestRtt };
}"""
RESET = (
    "() => { const s = window.__rehab.liveStats; s.frames.length = 0; s.lags.length = 0; return s.drawn; }"
)


def _live_window(page, frames: int = 120) -> dict:  # noqa: ANN001
    """Reset the counters, wait for ``frames`` redraws (the frame window keeps the last 2 s), measure."""
    start = page.evaluate(RESET)
    webkit.wait_js(page, f"() => window.__rehab.liveStats.drawn >= {start + frames}", timeout_s=60)
    return page.evaluate(STATS)


def test_bench_first_paint_live_plot_and_report(browser, live_server, ids, capsys) -> None:  # noqa: ANN001
    b, page = browser, browser.page
    fig: dict[str, object] = {}
    # -- first meaningful paint ---------------------------------------------------------------------------
    loads = []
    for _ in range(3):
        page.goto(f"{live_server.url}/")
        b.wait_page("login")
        loads.append(
            page.evaluate(
                "() => ({fcp: (performance.getEntriesByName('first-contentful-paint')[0] || {}).startTime,"
                " ready: window.__rehab.marks.login})"
            )
        )
    fig["login_first_contentful_paint_ms"] = statistics.median(x["fcp"] for x in loads)
    fig["login_page_complete_ms"] = statistics.median(x["ready"] for x in loads)
    b.login()
    b.wait_page("today")
    todays = []
    for _ in range(3):
        page.reload()
        b.wait_page("today")
        todays.append(page.evaluate("() => window.__rehab.marks.today"))
    fig["today_page_complete_fresh_load_ms"] = statistics.median(todays)

    # -- live plot -------------------------------------------------------------------------------------------
    api = live_server.api("alice")
    p = api.post(
        "/api/patients",
        json={
            "code": "BENCH-01",
            "display_name": "Bench",
            "affected_side": "right",
            "theta_min_deg": 0,
            "theta_max_deg": 40,
            "speed_limit_deg_s": 90,
            "p_max_bar": 5,
        },
    ).json()
    plan = api.post(
        "/api/plans",
        json={
            "patient_id": p["id"],
            "name": "bench",
            "blocks": [{"kind": "convex", "low_deg": 2.5, "high_deg": 14.0, "period_s": 8.0, "cycles": 6}],
        },
    ).json()
    at = time.time() + 3600 * 6
    sched = api.post(
        "/api/schedule",
        json={
            "patient_id": p["id"],
            "plan_id": plan["id"],
            "station": webkit.STATION,
            "starts_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(at)),
        },
    ).json()
    # the clinician opens the live page with the 3D view on (it loads while the arm is at rest), starts
    b.show_3d(True)
    b.goto(f"#/live?scheduled={sched['id']}", "live")
    expect(page.frame_locator("iframe#viewer").locator("canvas").first).to_be_attached(timeout=60000)
    webkit.wait_js(page, "() => window.__rehab.liveStats.drawn > 30", timeout_s=60)
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=20000)
    webkit.wait_js(page, "() => window.__rehab.link.offsetMs !== null && window.__rehab.liveStats.drawn > 20")
    # 3D view on: until 150 redraws, or until the starvation guard hides it
    start = page.evaluate(RESET)
    t_on = page.evaluate("() => performance.now()")
    webkit.wait_js(
        page,
        f"() => window.__rehab.liveStats.guard.fired > 0 || window.__rehab.liveStats.drawn >= {start + 150}",
        timeout_s=60,
    )
    on = page.evaluate(STATS)
    g = page.evaluate("() => window.__rehab.liveStats.guard")
    on["starvation_guard_fired"] = g["fired"]
    on["guard_fired_after_ms"] = round(g["firedAt"] - t_on) if g.get("fired") else None
    fig["live_3d_on"] = on
    if page.evaluate("() => document.getElementById('viewer-on').checked"):
        page.evaluate("() => document.getElementById('viewer-on').click()")  # the 3D view off
    _live_window(page, frames=30)  # let the frame's process go first
    fig["live_3d_off"] = _live_window(page)
    e = live_server.engine()
    fig["session_state_after_both"] = e["state"] + (
        f" ({e['trip']['cause']}, {e['trip']['safety_id']})" if e["trip"] else ""
    )
    live_server.operator().post("/api/engine/stop", json={"reason": "api"})
    expect(page.locator("#live-state")).to_have_attribute(
        "data-state", re.compile("idle|fault"), timeout=15000
    )
    if live_server.engine()["state"] == "fault":
        live_server.operator().post("/api/engine/rearm", json={"user": "bench"})
    b.show_3d(False)

    # -- report of 200 sessions ------------------------------------------------------------------------
    reports = []
    for _ in range(5):
        page.goto(f"{live_server.url}/#/today")
        b.wait_page("today")
        page.goto(f"{live_server.url}/#/report/{ids['hist']}")
        page.reload()  # a fresh load of the report URL
        b.wait_page("report")
        expect(page.locator("#chart-assistance canvas")).to_have_count(1)
        reports.append(
            page.evaluate("() => ({load: window.__rehab.marks.report, route: window.__rehab.routeMs.report})")
        )
    fig["report_200_sessions_fresh_load_ms"] = statistics.median(r["load"] for r in reports)
    fig["report_200_sessions_fresh_load_max_ms"] = max(r["load"] for r in reports)
    fig["report_200_sessions_route_ms"] = statistics.median(r["route"] for r in reports)
    fig["server_startup_s"] = round(live_server.startup_s, 1)
    fig["load_average_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    fig["cpus"] = os.cpu_count()

    out = webkit.ARTIFACTS / "web-bench.json"
    out.write_text(json.dumps(fig, indent=1))
    off, on = fig["live_3d_off"], fig["live_3d_on"]
    with capsys.disabled():
        print("\n== dashboard benchmark (headless Chromium, --disable-gpu, loopback) ==")
        print(f"machine: {fig['cpus']} CPUs, load average {fig['load_average_1_5_15']} (1, 5, 15 min)")
        print(
            f"first contentful paint (log-in page)   {fig['login_first_contentful_paint_ms']:7.0f} ms   target <= 1000"
        )
        print(f"log-in page complete                   {fig['login_page_complete_ms']:7.0f} ms")
        print(
            f"Today page complete, fresh load        {fig['today_page_complete_fresh_load_ms']:7.0f} ms   target <= 1000"
        )
        for name, s in (("3D view off", off), ("3D view on ", on)):
            print(
                f"live plot, {name}: {s['fps']:5.1f} frames/s (stream {s['stream_msg_s']:.0f} msg/s), sample->screen "
                f"p50 {s['lag_p50_ms']:.0f} / p95 {s['lag_p95_ms']:.0f} / max {s['lag_max_ms']:.0f} ms "
                f"(n={s['lag_n']}, clock offset +-{s['offset_rtt_ms'] / 2:.0f} ms)   target >= 30 fps, <= 100 ms"
            )
        print(
            f"report, 200 sessions, fresh load       {fig['report_200_sessions_fresh_load_ms']:7.0f} ms "
            f"(max {fig['report_200_sessions_fresh_load_max_ms']:.0f}; its route {fig['report_200_sessions_route_ms']:.0f} ms)   target <= 1000"
        )
        print(
            f"  3D view on: starvation guard fired {on['starvation_guard_fired']} time(s) "
            f"(after {on['guard_fired_after_ms']} ms); engine {fig['session_state_after_both']} after both windows"
        )
        print(f"written to {out}")
    assert fig["login_first_contentful_paint_ms"] <= 1000
    assert fig["report_200_sessions_fresh_load_ms"] <= 1000
    assert off["fps"] >= 30 and off["lag_p95_ms"] <= 100
