"""backend.web: the dashboard served at ``/`` by the app (no browser, no lifespan: the engine is not needed)."""

from __future__ import annotations

import warnings

import pytest

with warnings.catch_warnings():  # starlette 1.x deprecates its httpx-based TestClient at import
    warnings.filterwarnings("ignore", message="Using `httpx` with")
    from fastapi.testclient import TestClient

from backend.app import create_app
from backend.settings import load_settings


@pytest.fixture(scope="module")
def client() -> TestClient:
    app = create_app(load_settings(viser_port=0))
    app.state.viewer = type("V", (), {"host": "127.0.0.1", "port": 8765})()
    app.state.stop_port = type("S", (), {"host": "127.0.0.1", "port": 8766})()
    return TestClient(app)  # not entered: no lifespan, no engine


def test_index_has_a_strict_csp_framing_only_the_3d_view(client: TestClient) -> None:
    r = client.get("/", headers={"host": "127.0.0.1:8000"})
    assert r.status_code == 200 and "<main" in r.text and 'src="js/main.js"' in r.text
    csp = r.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "script-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert "connect-src 'self' ws://127.0.0.1:8000" in csp
    # the view is framed under the other loopback name too (its own process, see docs/web.md)
    assert "http://127.0.0.1:8765" in csp and "http://localhost:8765" in csp
    # the dashboard's e-stop reaches the e-stop port (connect-src), and only there
    connect = next(d for d in csp.split("; ") if d.startswith("connect-src"))
    assert "http://127.0.0.1:8766" in connect and "http://localhost:8766" in connect
    assert "8765" not in connect
    frames = next(d for d in csp.split("; ") if d.startswith("frame-src"))
    assert "8766" not in frames
    assert "unsafe-inline" not in csp and "unsafe-eval" not in csp
    assert r.headers["cache-control"] == "no-cache" and r.headers["x-content-type-options"] == "nosniff"


def test_static_files_are_served_and_revalidated(client: TestClient) -> None:
    r = client.get("/js/main.js")
    assert r.status_code == 200 and "javascript" in r.headers["content-type"]
    assert r.headers["cache-control"] == "no-cache" and "etag" in r.headers
    assert client.get("/vendor/uplot/uPlot.esm.js").status_code == 200
    assert client.get("/api-schema.json").json()["operations"]


def test_api_paths_never_fall_through_to_the_files(client: TestClient) -> None:
    r = client.get("/api/no-such-endpoint")
    assert r.status_code == 404 and r.json()["detail"] == "Not Found"  # a problem (RFC 9457)
    assert client.get("/api").status_code == 404
    assert client.get("/openapi.json").status_code == 200  # the API's own routes still answer
    assert client.get("/no-such-file.js").status_code == 404
    assert client.get("/../backend/app.py").status_code == 404
    assert client.get("/%2e%2e/backend/app.py").status_code == 404


def test_files_and_json_are_gzip_compressed_small_answers_are_not(client: TestClient) -> None:
    gz = {"accept-encoding": "gzip"}
    with client.stream("GET", "/vendor/uplot/uPlot.esm.js", headers=gz) as r:
        wire = sum(len(chunk) for chunk in r.iter_raw())  # the bytes as sent, before decoding
    assert r.status_code == 200 and r.headers.get("content-encoding") == "gzip"
    assert "accept-encoding" in r.headers.get("vary", "").lower()
    assert wire < 50_000, wire  # 145 KB -> ~42 KB
    assert r.headers["cache-control"] == "no-cache" and "etag" in r.headers
    r = client.get("/openapi.json", headers=gz)
    assert r.headers.get("content-encoding") == "gzip"  # the API's JSON too
    r = client.get("/favicon.svg", headers=gz)
    assert r.status_code == 200 and "content-encoding" not in r.headers  # under 1 KiB: sent as it is
    r = client.get("/vendor/uplot/uPlot.esm.js", headers={"accept-encoding": "identity"})
    assert "content-encoding" not in r.headers and len(r.content) > 140_000


def test_patient_screen_page_has_its_own_policy_without_frames_or_other_ports(client: TestClient) -> None:
    r = client.get("/patient", headers={"host": "127.0.0.1:8000"})
    assert r.status_code == 200 and 'src="js/patient-screen.js"' in r.text
    assert "js/main.js" not in r.text  # not the dashboard: no login, no navigation
    csp = r.headers["content-security-policy"]
    assert "connect-src 'self' ws://127.0.0.1:8000" in csp and "frame-src 'none'" in csp
    assert "8765" not in csp and "8766" not in csp  # neither the 3D view nor the e-stop port
    assert "form-action 'none'" in csp and "unsafe-inline" not in csp and "unsafe-eval" not in csp
    assert r.headers["referrer-policy"] == "no-referrer" and r.headers["cache-control"] == "no-cache"
