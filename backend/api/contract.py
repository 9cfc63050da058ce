"""The published contract: the OpenAPI document an integrator codes against.

FastAPI builds the operations from the routes; this adds what it cannot see:

* Security schemes (``bearerAuth``: ``Authorization: Bearer`` from ``POST /api/auth/token``;
  ``cookieAuth``: the browser's session cookie, state changes echoing ``X-CSRF-Token``) on every
  operation that needs a login, found from the route's dependencies.
* Every error status an operation can answer, each an RFC 9457 problem (``Problem``,
  ``application/problem+json``): 401/403 where a login is needed, 404 where a path names a record, 409 for
  commands, 413 for bodies, 422 where anything is validated, 429 on log-ins, 503 where storage is needed,
  500 everywhere.
* Links from the operations that create a record to the ones that read it (``$response.body#/id``).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute

from backend.api.errors import PROBLEM, Problem

SECURITY_SCHEMES = {
    "bearerAuth": {
        "type": "http",
        "scheme": "bearer",
        "description": "a token from POST /api/auth/token (API clients); no CSRF header needed",
    },
    "cookieAuth": {
        "type": "apiKey",
        "in": "cookie",
        "name": "rehab_session",
        "description": "the browser session from POST /api/auth/login; POST/PUT/PATCH/DELETE echo the "
        "login's csrf_token in the X-CSRF-Token header",
    },
}
ERROR_TEXT = {
    401: "not logged in, or the login expired or was revoked",
    403: "logged in, but not allowed (role, ownership, or a missing CSRF token)",
    404: "no such record, or not one the caller may see",
    409: "the request contradicts the stored state (an overlap, a duplicate, the engine's state)",
    413: "the request body is larger than max_body_bytes",
    422: "a value is not valid: the fields at fault are listed under errors",
    429: "too many tries: wait Retry-After seconds",
    500: "an unforeseen error (logged on the server)",
    503: "the station cannot serve this now: storage trouble, or no engine",
}
#: (method, path) of an operation that creates a record -> (link name, operation it feeds, its path param)
LINKS = {
    ("post", "/api/patients"): ("GetPatient", "get", "/api/patients/{patient_id}", "patient_id"),
    ("post", "/api/plans"): ("GetPlan", "get", "/api/plans/{plan_id}", "plan_id"),
    ("post", "/api/schedule"): ("GetScheduled", "get", "/api/schedule/{scheduled_id}", "scheduled_id"),
    ("post", "/api/runs"): ("GetRun", "get", "/api/runs/{run_id}", "run_id"),
    ("post", "/api/clinicians"): ("GetClinician", "get", "/api/clinicians/{clinician_id}", "clinician_id"),
}
_LOGIN_DEPENDENCIES = {"get_auth", "get_current_user", "get_admin", "engine_operator"}
_NEVER_REFUSED = {("post", "/api/engine/estop"), ("post", "/api/engine/stop")}


def _calls(dependant: Any) -> set[str]:
    out = set()
    for d in dependant.dependencies:
        out.add(getattr(d.call, "__name__", ""))
        out |= _calls(d)
    return out


def _problem_response(status: int) -> dict[str, Any]:
    return {
        "description": ERROR_TEXT[status],
        "content": {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}},
    }


def build(app: FastAPI) -> dict[str, Any]:
    doc = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    components = doc.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    schemas["Problem"] = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    for name, sub in schemas["Problem"].pop("$defs", {}).items():
        schemas.setdefault(name, sub)
    schemas.pop("HTTPValidationError", None)
    schemas.pop("ValidationError", None)
    components["securitySchemes"] = SECURITY_SCHEMES
    clinical = any(getattr(r, "path", None) == "/api/auth/token" for r in app.routes)  # logins exist
    for route in app.routes:
        if not isinstance(route, APIRoute):
            continue
        item = doc["paths"].get(route.path_format, {})
        calls = _calls(route.dependant)
        for method in route.methods or ():
            m = method.lower()
            op = item.get(m)
            if op is None:
                continue
            responses = op.setdefault("responses", {})
            statuses = {500}
            if (m, route.path_format) not in _NEVER_REFUSED:
                if clinical and calls & _LOGIN_DEPENDENCIES:
                    op["security"] = [{"bearerAuth": []}, {"cookieAuth": []}]
                    statuses |= {401, 403, 404}  # 404: any id given (path, query or body) may not be visible
                if route.dependant.path_params:
                    statuses.add(404)
                if route.dependant.body_params or route.dependant.query_params or route.dependant.path_params:
                    statuses.add(422)
                if m in ("post", "put", "patch", "delete"):
                    statuses |= {409, 413, 503}
                if route.path_format.startswith("/api/auth/"):
                    statuses |= {401, 429}
            else:
                op["security"] = [{}, {"bearerAuth": []}, {"cookieAuth": []}]  # a login is optional
            if "422" in responses:
                del responses["422"]
            for status in sorted(statuses):
                responses.setdefault(str(status), _problem_response(status))
            link = LINKS.get((m, route.path_format))
            if link is not None:
                name, _method, target, param = link
                ok = next((k for k in responses if k.startswith("2")), None)
                if ok is not None:
                    target_op = doc["paths"].get(target, {}).get("get", {})
                    responses[ok].setdefault("links", {})[name] = {
                        "operationId": target_op.get("operationId"),
                        "parameters": {param: "$response.body#/id"},
                        "description": f"the new record: {target}",
                    }
    return doc


def install(app: FastAPI) -> None:
    """``app.openapi()`` serves :func:`build`'s document (built once)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = build(app)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
