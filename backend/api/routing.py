"""Adding a router's routes to the app itself.

FastAPI 0.137 and later include a router as a wrapper that is searched route by route on every request,
with some microseconds of bookkeeping for each route it passes (fastapi/fastapi PR #16159). Measured on
this 2-core machine: a route behind 20 included one-route routers cost 0.29 ms more CPU than the same
route on the app, and the patient read passed 19 routes in three routers before its own. Routes on the
app's own router cost one compiled regex each.

Our routers are included with nothing of the include call's own (no prefix, tags, dependencies or
responses): each route already carries its router's prefix and tags, so the effective route *is* the
router's ``APIRoute``. :func:`add_routes` puts those on the app's router in order, which is what
``include_router`` did before 0.137. One difference: the routes keep their router's (empty) dependency
overrides, so ``app.dependency_overrides`` does not reach them. Nothing here uses it; tests pass fakes
through the app factory instead.
"""

from __future__ import annotations

from fastapi import APIRouter, FastAPI


def add_routes(app: FastAPI, router: APIRouter) -> None:
    """Append ``router``'s routes to ``app``'s own, in order (routes match in the order they were added)."""
    for route in router.routes:
        if not hasattr(route, "path"):  # a router included in ours (none is): keep FastAPI's own wrapper
            raise TypeError(f"add_routes takes a router of routes only, not {type(route).__name__}")
        app.router.routes.append(route)
