"""The clinician dashboard: the static files of ``web/`` served by the app at ``/`` (docs/web.md).

* ``GET /`` answers ``web/index.html`` with a Content-Security-Policy built for this server: scripts,
  styles and fetches only from this origin, the live WebSocket only to this host, and frames only from the
  viser 3D view's port (read from ``app.state.viewer``, which reports the port actually bound).
* Every other file of ``web/`` is served as is (plain HTML/CSS/ES modules, vendored libraries in
  ``web/vendor/``: no build step). Paths under ``/api/`` are never answered from here, so an unknown API
  path still answers the API's JSON 404.
* Files are sent with ``Cache-Control: no-cache`` (revalidated by ETag), so an update shows at once.
* Answers of 1 KiB and more (files and the API's JSON) are gzip-compressed for a client that accepts it
  (the chart library: 145 KB -> about 42 KB); small answers, such as a stop's, are sent as they are.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import HTMLResponse
from starlette.middleware.gzip import GZipMiddleware
from starlette.staticfiles import StaticFiles
from starlette.types import Receive, Scope, Send


def find_web_dir() -> Path:
    """The dashboard's files: ``web/`` beside the packages in a checkout (and an editable install), the
    ``backend/dashboard`` package data in an installed wheel."""
    here = Path(__file__).resolve().parent
    for candidate in (here.parent / "web", here / "dashboard"):
        if (candidate / "index.html").is_file():
            return candidate
    return here.parent / "web"


WEB_DIR = find_web_dir()
LOOPBACK_NAMES = {"127.0.0.1", "localhost"}
GZIP_MIN_BYTES = 1024  # smaller answers gain little and would pay the compressor's latency


def content_security_policy(request: Request) -> str:
    host = request.headers.get("host", "127.0.0.1")
    ws = "wss" if request.url.scheme == "https" else "ws"
    hostname = host.rsplit(":", 1)[0] if not host.endswith("]") else host

    def origins(service: Any) -> list[str]:
        """``service``'s origins under the names the page may reach it by (its port on this host)."""
        port = getattr(service, "port", None)
        if not port:
            return []
        names = {hostname}
        bound = getattr(service, "host", None)
        if bound and bound not in ("0.0.0.0", "::"):
            names.add(bound)
        if names & LOOPBACK_NAMES:  # the dashboard frames the view under the other loopback name
            names |= LOOPBACK_NAMES
        return [f"http://{n}:{port}" for n in sorted(names)]

    frames = ["'self'", *origins(getattr(request.app.state, "viewer", None))]
    # the dashboard's stop and e-stop also go to the stop port (backend.api.stop_port)
    stops = origins(getattr(request.app.state, "stop_port", None))
    return "; ".join(
        (
            "default-src 'self'",
            "script-src 'self'",
            "style-src 'self'",
            "img-src 'self' data: blob:",
            " ".join(["connect-src 'self'", f"{ws}://{host}", *stops]),
            f"frame-src {' '.join(frames)}",
            "frame-ancestors 'none'",
            "base-uri 'none'",
            "form-action 'self'",
            "object-src 'none'",
        )
    )


def patient_security_policy(request: Request) -> str:
    """The patient's screen: this origin only (its live WebSocket to this host), no frames at all."""
    host = request.headers.get("host", "127.0.0.1")
    ws = "wss" if request.url.scheme == "https" else "ws"
    return "; ".join(
        (
            "default-src 'self'",
            "script-src 'self'",
            "style-src 'self'",
            "img-src 'self' data:",
            f"connect-src 'self' {ws}://{host}",
            "frame-src 'none'",
            "frame-ancestors 'none'",
            "base-uri 'none'",
            "form-action 'none'",
            "object-src 'none'",
        )
    )


class _WebFiles(StaticFiles):
    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if path.startswith("/api/") or path == "/api":
            raise HTTPException(status_code=404, detail="Not Found")
        await super().__call__(scope, receive, send)

    def file_response(self, *args: Any, **kwargs: Any) -> Any:
        response = super().file_response(*args, **kwargs)
        response.headers["Cache-Control"] = "no-cache"
        response.headers["X-Content-Type-Options"] = "nosniff"
        return response


def mount(app: FastAPI, web_dir: Path = WEB_DIR) -> None:
    """Serve ``web_dir`` at ``/`` (call after every API router is included: routes match in order)."""
    index = web_dir / "index.html"

    @app.get("/", include_in_schema=False, response_class=HTMLResponse)
    def dashboard(request: Request) -> HTMLResponse:
        return HTMLResponse(
            index.read_text(encoding="utf-8"),
            headers={
                "Content-Security-Policy": content_security_policy(request),
                "Cache-Control": "no-cache",
                "X-Content-Type-Options": "nosniff",
                "Referrer-Policy": "same-origin",
            },
        )

    patient_page = web_dir / "patient.html"

    @app.get("/patient", include_in_schema=False, response_class=HTMLResponse)
    def patient_screen(request: Request) -> HTMLResponse:
        """The patient's screen (``/patient#<token>``): its own page, not the dashboard's, and a policy
        without frames or other ports (it reaches nothing but its own API routes)."""
        return HTMLResponse(
            patient_page.read_text(encoding="utf-8"),
            headers={
                "Content-Security-Policy": patient_security_policy(request),
                "Cache-Control": "no-cache",
                "X-Content-Type-Options": "nosniff",
                "Referrer-Policy": "no-referrer",
            },
        )

    app.mount("/", _WebFiles(directory=web_dir, check_dir=False), name="web")
    app.add_middleware(GZipMiddleware, minimum_size=GZIP_MIN_BYTES, compresslevel=6)


# -- the API shapes the dashboard uses, generated from the server's OpenAPI ------------------------------

SCHEMA_FILE = WEB_DIR / "api-schema.json"
_DROP = ("title",)


def _clean(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _clean(v) for k, v in sorted(node.items()) if k not in _DROP}
    if isinstance(node, list):
        return [_clean(v) for v in node]
    return node


def _ref_name(node: Any) -> str | None:
    if isinstance(node, dict):
        if "$ref" in node:
            return str(node["$ref"]).rsplit("/", 1)[-1]
        if node.get("type") == "array":
            inner = _ref_name(node.get("items"))
            return f"{inner}[]" if inner else None
        for key in ("anyOf", "oneOf"):
            for sub in node.get(key, ()):
                name = _ref_name(sub)
                if name:
                    return name
    return None


def api_schema(openapi: dict[str, Any]) -> dict[str, Any]:
    """``web/api-schema.json``: every /api operation (request and answer schema names, parameters) and
    every component schema of ``openapi`` (titles dropped, keys sorted), so the file changes exactly when
    a shape the dashboard can use changes."""
    ops: dict[str, Any] = {}
    for path, item in sorted(openapi.get("paths", {}).items()):
        if not path.startswith("/api"):
            continue
        for method, op in sorted(item.items()):
            if method not in ("get", "post", "put", "patch", "delete"):
                continue
            body = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
            answer = None
            for status, resp in sorted(op.get("responses", {}).items()):
                if str(status).startswith("2"):
                    answer = _ref_name(resp.get("content", {}).get("application/json", {}).get("schema"))
                    break
            ops[f"{method.upper()} {path}"] = {
                "request": _ref_name(body),
                "response": answer,
                "query": sorted(p["name"] for p in op.get("parameters", ()) if p.get("in") == "query"),
            }
    return {
        "about": "generated from the server's /openapi.json by `python -m backend.web write-schema`; "
        "tests/web/test_schema_drift.py fails when it differs from the server",
        "info": {k: openapi.get("info", {}).get(k) for k in ("title", "version")},
        "operations": ops,
        "schemas": _clean(openapi.get("components", {}).get("schemas", {})),
    }


def schema_text(openapi: dict[str, Any]) -> str:
    import json

    return json.dumps(api_schema(openapi), indent=1, sort_keys=True, ensure_ascii=False) + "\n"


def _main(argv: list[str] | None = None) -> int:
    import argparse

    from backend.app import create_app
    from backend.settings import load_settings

    parser = argparse.ArgumentParser(prog="python -m backend.web", description="dashboard tools")
    parser.add_argument("command", choices=["write-schema", "check-schema"])
    args = parser.parse_args(argv)
    text = schema_text(create_app(load_settings(viser_port=0)).openapi())
    if args.command == "write-schema":
        SCHEMA_FILE.write_text(text, encoding="utf-8")
        print(f"wrote {SCHEMA_FILE}")
        return 0
    same = SCHEMA_FILE.exists() and SCHEMA_FILE.read_text(encoding="utf-8") == text
    print("web/api-schema.json matches the server" if same else "web/api-schema.json differs: write-schema")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(_main())
