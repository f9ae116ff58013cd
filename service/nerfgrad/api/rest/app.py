"""The FastAPI app: its lifespan, middlewares and OpenAPI document, then the routes
(:mod:`nerfgrad.api.rest.routes`).
"""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from nerfgrad import __version__
from nerfgrad.api import errors
from nerfgrad.api.rest.middleware import BodyLimit, Observe
from nerfgrad.api.rest.openapi import (
    API_DOC,
    with_server_bounds,
)
from nerfgrad.api.rest.routes import add_health_routes, add_motion_routes, add_query_routes, add_scene_routes
from nerfgrad.serving.dataplane import GeometryService


def create_app(service: GeometryService, *, own_lifecycle: bool = True) -> FastAPI:
    """The FastAPI app over ``service``. With ``own_lifecycle`` the app's lifespan starts and stops
    the service (tests, a REST-only process); server.py passes False because it runs the service
    for both protocols."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if own_lifecycle:
            await service.start()
        try:
            yield
        finally:
            if own_lifecycle:
                await service.stop()

    # redirect_slashes off: "/scenes/%2e%2e%2f" (= "/scenes/../") is a 404, not a 307 to "/scenes/.."
    app = FastAPI(title="nerfgrad", version=__version__, description=API_DOC, lifespan=lifespan,
                  redirect_slashes=False)
    app.state.service = service
    errors.install(app)
    app.add_middleware(BodyLimit, max_bytes=service.limits.max_body_bytes)
    app.add_middleware(Observe)  # counts the 413s of BodyLimit and the 500s of the last resort
    app.add_middleware(errors.LastResort)  # outermost: whatever escapes is a 500 problem, logged once
    generate_openapi = app.openapi

    made_at = [-1]  # the service generation the document was made for: scenes that change change its bounds

    def openapi() -> dict[str, Any]:  # FastAPI's document, with this server's limits and scenes' bounds
        if app.openapi_schema is None or made_at[0] != service.generation:
            app.openapi_schema = None
            app.openapi_schema = with_server_bounds(generate_openapi(), service)
            made_at[0] = service.generation
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    for add in (add_health_routes, add_scene_routes, add_query_routes, add_motion_routes):
        add(app, service)
    return app
