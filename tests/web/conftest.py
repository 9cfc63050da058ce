"""Fixtures of the browser tests: one live server for the session, a fresh Chromium per test.

The tests need Debian's Chromium (``/usr/bin/chromium``, or ``REHAB_CHROMIUM``); Playwright never
downloads a browser. Without Chromium they are skipped with a message, except in CI (``CI`` set), where
they must run and fail instead.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import webkit


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        in_here = Path(str(item.fspath)).parent == here and "browser" in item.keywords
        if in_here and not webkit.CHROMIUM.exists() and not os.environ.get("CI"):
            item.add_marker(
                pytest.mark.skip(
                    reason=f"browser tests need Debian's Chromium at {webkit.CHROMIUM} "
                    "(apt-get install chromium; or set REHAB_CHROMIUM); in CI they run and fail instead"
                )
            )


@pytest.fixture(scope="session")
def artifacts() -> Path:
    d = webkit.ARTIFACTS / "screenshots"
    d.mkdir(parents=True, exist_ok=True)
    return d


#: Why the live server did not start, once it has failed: every later browser test (and every rerun)
#: fails at once with the same reason instead of waiting for another start-up timeout.
_start_failure: list[str] = []


@pytest.fixture(scope="session")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[webkit.LiveServer]:
    if _start_failure:
        pytest.fail(f"the live server did not start earlier in this run: {_start_failure[0]}")
    data = tmp_path_factory.mktemp("web-data")
    srv = webkit.LiveServer(data, data / "server.log")
    srv.seeded = webkit.seed(srv.database_url, history=200)  # type: ignore[attr-defined]
    try:
        srv.start()
    except RuntimeError as exc:
        _start_failure.append(str(exc)[:2000])
        raise
    try:
        yield srv
    finally:
        srv.stop()
        assert webkit.port_free(srv.port) and webkit.port_free(srv.viser_port), (
            "the server did not free its ports"
        )


@pytest.fixture(scope="session")
def ids(live_server: webkit.LiveServer) -> dict[str, int]:
    return live_server.seeded.ids  # type: ignore[attr-defined, no-any-return]


@pytest.fixture(scope="session")
def playwright_instance() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


@dataclass
class Browser:
    """One fresh Chromium (its own user-data-dir) and page; console errors are collected and checked."""

    page: Any
    context: Any
    base: str
    shots: Path
    test: str
    errors: list[str] = field(default_factory=list)
    allowed: list[re.Pattern[str]] = field(default_factory=list)

    def goto(self, hash_: str, page_name: str | None = None) -> None:
        self.page.goto(f"{self.base}/{hash_}")
        if page_name:
            self.wait_page(page_name)

    def wait_page(self, name: str, timeout_ms: float = 15000) -> None:
        self.page.wait_for_selector(f"main[data-page='{name}'][data-ready]", timeout=timeout_ms)

    def login(self, user: str = "alice", password: str = webkit.PASSWORD) -> None:
        self.goto("#/login", "login")
        self.page.get_by_label("User name").fill(user)
        self.page.get_by_label("Password").fill(password)
        self.page.get_by_role("button", name="Log in").click()

    def shot(self, name: str, full_page: bool = True) -> Path:
        path = self.shots / f"{self.test}--{name}.png"
        self.page.screenshot(path=str(path), full_page=full_page)
        return path

    def show_3d(self, on: bool = True) -> None:
        """The live page's 3D view (viser, in an iframe) on or off for the next page loads. It is off by
        default in these tests: headless Chromium renders its WebGL on the CPU (SwiftShader) in the same
        process, which would slow every other check; one test turns it on."""
        script = f"localStorage.setItem('rehab.viewer', '{'on' if on else 'off'}')"
        # init scripts run in every frame: only the dashboard's own
        self.context.add_init_script(f"if (location.origin === {self.base!r}) {{ {script} }}")
        if self.page.url.startswith(self.base):
            self.page.evaluate(f"() => {script}")

    def allow(self, pattern: str) -> None:
        """An expected console error (e.g. the browser's own log line for a 4xx the test provokes)."""
        self.allowed.append(re.compile(pattern))

    def unexpected(self) -> list[str]:
        return [e for e in self.errors if not any(p.search(e) for p in self.allowed)]


@pytest.fixture
def browser(
    request: pytest.FixtureRequest,
    playwright_instance: Any,
    live_server: webkit.LiveServer,
    artifacts: Path,
    tmp_path: Path,
) -> Iterator[Browser]:
    viewport = getattr(request, "param", None) or {"width": 1280, "height": 800}
    context = playwright_instance.chromium.launch_persistent_context(
        str(tmp_path / "chromium-profile"),
        executable_path=str(webkit.CHROMIUM),
        args=webkit.CHROMIUM_ARGS,
        headless=True,
        viewport=viewport,
        accept_downloads=True,
        locale="en-GB",
        timezone_id=webkit.BROWSER_TIMEZONE_ID,  # where it is morning now (webkit.LOCAL_TZ)
    )
    context.set_default_timeout(15000)
    page = context.pages[0] if context.pages else context.new_page()
    b = Browser(page=page, context=context, base=live_server.url, shots=artifacts, test=request.node.name)
    webkit.console_guard(page, b.errors)
    b.show_3d(False)
    try:
        yield b
    finally:
        context.close()
    bad = b.unexpected()
    assert not bad, "console errors in the page:\n" + "\n".join(bad)
