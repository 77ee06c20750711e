"""The application factory and the server entry point.

``create_app(settings)`` builds the FastAPI app: middleware (request id + metrics, API key, body
limit and deadline), problem+json handlers, and one router per resource, with the API key required
on every route but health, metrics and docs when one is configured.  ``serve(host, port, data_dir)``
opens the store (refusing with one sentence when it cannot: :class:`service.core.StartupError`) and
then runs the app under uvicorn (``planshift serve`` calls it).

No trailing-slash redirects: ``/v1/models/`` is a 404, not a 307 to a URL built from the request's
``Host`` header.
"""
from __future__ import annotations

import logging.config
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI
from fastapi.openapi.utils import get_openapi

from planshift import __version__
from service import logs, problems
from service.core import Core, StartupError
from service.deps import require_api_key
from service.limits import AuthMiddleware, BodyLimitMiddleware
from service.metrics import RequestMiddleware
from service.routers import health, jobs, models, plans, rollouts
from service.settings import Settings, get_settings

log = logging.getLogger("planshift.service")

#: the routers in the order the OpenAPI schema lists them (the order they are matched in is create_app's)
DOCUMENTED = (health.router, models.router, jobs.router, plans.router, rollouts.router)

DESCRIPTION = """Learn hierarchical planning spaces from motion, then plan through mode transitions.

Learning runs as a job: `POST /v1/models` answers 202 with a `job_id` to poll at `GET /v1/jobs/{job_id}`.
Every error is `application/problem+json` (RFC 9457) with a sentence in `detail`.
"""


def create_app(settings: Settings | None = None, core: Core | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        nonlocal core
        core = core or Core(settings)
        app.state.core = core
        log.info("service started", extra={"form": core.form, "database": "sqlite" if core.store.sqlite else "postgresql",
                                           "schema": core.store.revision, "auth": settings.api_key is not None,
                                           "max_concurrent_jobs": settings.max_concurrent_jobs,
                                           "recovered": core.store.recovered})
        try:
            yield
        finally:
            core.close()
            log.info("service stopped")

    app = FastAPI(title="planshift", version=__version__, description=DESCRIPTION, lifespan=lifespan,
                  generate_unique_id_function=lambda route: route.name, redirect_slashes=False)
    app.state.settings = settings  # service.deps.app_settings: what the routes' SettingsDep gives
    problems.install(app)

    auth = [Depends(require_api_key)] if settings.api_key is not None else []
    # FastAPI's router tries the included routers in the order they were included, and every one
    # tried before the match costs the request: the plans router goes first, as the one a robot
    # calls in a loop (~35 us of the ~0.3 ms FastAPI and the middleware take of a plan request,
    # issue 13).  The schema keeps the reading order, DOCUMENTED.
    for r in (plans.router, models.router, jobs.router, rollouts.router):
        app.include_router(r, dependencies=auth)
    app.include_router(health.router)
    app.state.route_table = [
        (route.path_regex, route.methods)
        for r in DOCUMENTED
        for route in r.routes
        if getattr(route, "methods", None)
    ]

    # added innermost first: request id + metrics, then the key, then the body (limit, deadline)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes,
                       body_timeout_s=settings.body_timeout_s)
    key = settings.api_key.get_secret_value() if settings.api_key is not None else None
    app.add_middleware(AuthMiddleware, api_key=key)
    app.add_middleware(RequestMiddleware)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            place = {id(r): k for k, r in enumerate(DOCUMENTED)}
            routes = sorted(app.routes, key=lambda r: place.get(id(getattr(r, "original_router", None)), -1))
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=routes)
            schema.setdefault("components", {}).setdefault("schemas", {}).update(problems.openapi_components())
            apply_limits(schema, settings)
            document_storage_errors(schema)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def document_storage_errors(schema: dict[str, Any]) -> None:
    """Every /v1 route may meet an unreachable store (503); a write, a full one (507); a body, its deadline (408)."""
    for path, ops in schema.get("paths", {}).items():
        if not path.startswith("/v1/"):
            continue
        for method, op in ops.items():
            codes = [503] + ([507] if method in ("post", "delete") else []) + ([408] if "requestBody" in op else [])
            for code, entry in problems.problem_responses(*codes).items():
                op.setdefault("responses", {}).setdefault(str(code), entry)


def apply_limits(schema: dict[str, Any], settings: Settings) -> None:
    """Write the configured limits into the OpenAPI schema, so that it states what the service accepts.

    The request models carry hard ceilings; an operator's tighter limits (PLANSHIFT_MAX_*) are checked
    by the routers and published here.
    """
    comps = schema["components"]["schemas"]

    def cap(obj: dict[str, Any], limit: int, key: str = "maximum") -> None:
        for alt in obj.get("anyOf", [obj]):
            if alt.get("type") in ("integer", "array"):
                alt[key] = min(alt.get(key, limit), limit)

    budget = comps.get("Budget", {}).get("properties", {})
    for name, prop in budget.items():
        cap(prop, settings.max_babble_steps if name == "babble_steps" else settings.max_explore_steps)
    if "RolloutCreate" in comps:
        cap(comps["RolloutCreate"]["properties"]["max_steps"], settings.max_rollout_steps)
    if "Arm" in comps:
        cap(comps["Arm"]["properties"]["links"], settings.max_joints, "maxItems")
    if "Scene" in comps:
        cap(comps["Scene"]["properties"]["objects"], settings.max_objects, "maxItems")


def load_settings(**values: Any) -> Settings:
    """Settings from the environment and ``values``; an invalid one is a StartupError naming it."""
    from pydantic import ValidationError

    try:
        return Settings(**values)
    except ValidationError as exc:
        e = exc.errors()[0]
        name = "PLANSHIFT_" + "_".join(str(p) for p in e.get("loc", ())).upper()
        raise StartupError(f"{name}: {e.get('msg', 'invalid')}") from None


def serve(host: str = "127.0.0.1", port: int = 8000, data_dir: str | Path | None = None, **overrides: Any) -> None:
    """Open the store, then run the service under uvicorn until interrupted.

    Raises
    ------
    StartupError : the settings, the data directory, the database or the queue cannot be used
        (one sentence; ``planshift serve`` prints it and exits 2).
    """
    import uvicorn

    from service import metrics
    from service.http import protocol_class

    values = dict(overrides)
    if data_dir is not None:
        values["data_dir"] = Path(data_dir)
    settings = load_settings(**values)
    log_config = logs.config(settings.log_level, settings.log_format)
    logging.config.dictConfig(log_config)
    metrics.get()  # the multiprocess directory, before anything else imports prometheus_client
    core = Core(settings)  # before the port is bound: a refusal is one line and exit 2, never a traceback
    try:
        uvicorn.run(
            create_app(settings, core), host=host, port=port, log_config=log_config, access_log=False,
            timeout_graceful_shutdown=10, server_header=False, timeout_keep_alive=settings.keep_alive_s,
            http=protocol_class(settings.header_timeout_s),
        )
    finally:
        core.close()
