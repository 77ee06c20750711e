"""FastAPI dependencies, as ``Annotated`` aliases the routers declare in their signatures."""
from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from service.core import Core
from service.problems import ServiceError
from service.settings import Settings, get_settings

async def app_settings(request: Request) -> Settings:
    """The settings the app was created with (:func:`service.main.create_app`), else the cached
    environment's.  Read from the app rather than installed as a dependency override: with any
    override FastAPI re-inspects every dependency's signature on every request (~0.4 ms of a plan
    request, py-spy, issue 13).  ``async``: nothing here blocks, so no thread-pool hop."""
    return getattr(request.app.state, "settings", None) or get_settings()


SettingsDep = Annotated[Settings, Depends(app_settings)]


async def get_core(request: Request) -> Core:
    # async: a plain attribute read, which a sync dependency would send through the thread pool
    return request.app.state.core


CoreDep = Annotated[Core, Depends(get_core)]

_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer <PLANSHIFT_API_KEY>")
_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="X-API-Key: <PLANSHIFT_API_KEY>")


async def require_api_key(
    settings: SettingsDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)] = None,
    header: Annotated[str | None, Security(_header)] = None,
) -> None:
    """401 unless the request carries the configured key (no-op when PLANSHIFT_API_KEY is unset)."""
    if settings.api_key is None:
        return
    given = bearer.credentials if bearer is not None else header
    challenge = {"WWW-Authenticate": 'Bearer realm="planshift"'}
    if not given:
        raise ServiceError(401, "this route needs an API key: send 'Authorization: Bearer KEY' or 'X-API-Key: KEY'",
                           slug="unauthorized", headers=challenge)
    expected = settings.api_key.get_secret_value().encode()
    if not hmac.compare_digest(given.encode("utf-8", "surrogateescape"), expected):
        raise ServiceError(401, "the API key is not valid", slug="unauthorized", headers=challenge)
