"""The running threads of a started app are the ones docs/architecture.md's thread table lists."""

from __future__ import annotations

import http.client
import re
import socket
import threading
import warnings
from pathlib import Path

from backend.app import create_app
from backend.settings import Settings

with warnings.catch_warnings():  # starlette 1.x deprecates its httpx-based TestClient at import
    warnings.filterwarnings("ignore", message="Using `httpx` with")
    from fastapi.testclient import TestClient

DOC = Path(__file__).resolve().parents[2] / "docs" / "architecture.md"


def thread_table() -> dict[str, str]:
    """{name pattern (regex): when} from the table under "## Threads in the server"."""
    text = DOC.read_text()
    section = text.split("## Threads in the server", 1)[1].split("\n## ", 1)[0]
    rows: dict[str, str] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 5 or not cells[0].startswith("`"):
            continue
        name = cells[0].strip("`")
        # the placeholders of numbered threads: Thread-N, ThreadPoolExecutor-N_M
        pattern = re.escape(name).replace(r"\-N", r"\-\d+").replace("_M", r"_\d+")
        rows[f"^{pattern}$"] = cells[1]
    return rows


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_the_running_threads_of_a_started_app_match_the_architecture_table(tmp_path) -> None:
    table = thread_table()
    assert len(table) >= 10, "the thread table was not found in docs/architecture.md"
    before = {t.ident for t in threading.enumerate()}
    app = create_app(Settings(data_dir=tmp_path, viser_port=_free_port(), stop_port=0))
    with TestClient(app) as client:
        port = app.state.stop_port.port
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)  # one kept-alive stop-port client
        conn.request("GET", "/api/engine/estop")
        assert conn.getresponse().status == 405
        assert client.get("/api/health").status_code in (200, 503)  # the API's event loop answers
        started = [t.name for t in threading.enumerate() if t.ident not in before]
        conn.close()
    # the test client's own event-loop thread stands in for uvicorn's main thread
    started = [n for n in started if not n.startswith("asyncio-portal-")]
    unlisted = [n for n in started if not any(re.match(p, n) for p in table)]
    assert not unlisted, f"threads not in docs/architecture.md: {unlisted}"
    expected = [p for p, when in table.items() if when == "always" and p != "^MainThread$"]
    expected += ["^telemetry-writer$", "^rehab-stop-port$", "^rehab-viewer$", r"^Thread-\d+ \(<lambda>\)$"]
    expected += [r"^Thread-\d+ \(process_request_thread\)$"]
    missing = [p for p in expected if not any(re.match(p, n) for n in started)]
    assert not missing, f"threads the table says run, not running: {missing} (running: {started})"
