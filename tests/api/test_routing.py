"""The app's routes (backend.api.routing) and the auth dependencies' one authentication per request."""

from __future__ import annotations

from typing import Any

import apikit
import pytest
from apikit import Api
from fastapi import APIRouter, FastAPI
from fastapi.routing import APIRoute
from starlette.routing import Mount

import backend.auth
from backend.api import clinical, engine
from backend.api.routing import add_routes
from backend.app import create_app
from backend.auth import AdminUser, AuthDep, CurrentUser

api, clock, settings, fast_argon2 = apikit.FIXTURES


def test_the_app_matches_every_api_route_itself_in_the_routers_order(settings: Any) -> None:
    app = create_app(settings, viewer=False)
    # no included-router wrapper, which FastAPI >= 0.137 searches route by route on every request
    assert all(hasattr(r, "path") for r in app.routes), [type(r).__name__ for r in app.routes]
    expected = [r for m in (engine, *clinical.ROUTERS) for r in m.router.routes]
    first = app.routes.index(expected[0])
    assert app.routes[first : first + len(expected)] == expected  # the same route objects, in order
    # the dashboard's catch-all mount stays after every API route
    assert isinstance(app.routes[-1], Mount) and app.routes[-1].name == "web"


def test_add_routes_refuses_a_router_that_includes_another() -> None:
    outer, inner = APIRouter(), APIRouter(prefix="/inner")

    @inner.get("/x")
    def x() -> dict[str, int]:
        return {}

    outer.include_router(inner)
    with pytest.raises(TypeError, match="a router of routes only"):
        add_routes(FastAPI(), outer)


def test_a_request_is_authenticated_once_whichever_auth_dependencies_it_has(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[str] = []
    real = backend.auth.authenticate

    async def counting(request: Any, state: Any, now: Any) -> Any:
        calls.append(request.url.path)
        return await real(request, state, now)

    monkeypatch.setattr(backend.auth, "authenticate", counting)

    async def all_three(auth: AuthDep, user: CurrentUser, admin: AdminUser) -> dict[str, str]:
        return {"auth": auth.user.username, "user": user.username, "admin": admin.username}

    # before the dashboard's mount at "/", which would take the path first
    api.app.router.routes.insert(0, APIRoute("/api/_test/all-three", all_three, methods=["GET"]))
    r = api.as_("admin", "GET", "/api/_test/all-three")
    assert r.status_code == 200, r.text
    assert r.json() == {"auth": "admin", "user": "admin", "admin": "admin"}
    assert calls == ["/api/_test/all-three"]
    # and a refusal is still a refusal: alice is no admin
    assert api.as_("alice", "GET", "/api/_test/all-three").status_code == 403
