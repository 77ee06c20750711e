"""Errors as ``application/problem+json`` (RFC 9457), for every error the service can give.

* :class:`Problem` is the body schema (documented in OpenAPI on every route).
* :class:`ServiceError` is what routers raise: status, a human sentence, a problem type slug and
  optional headers (``Retry-After``, ``WWW-Authenticate``, ``Location``).
* :func:`install` registers the handlers: HTTP exceptions keep their headers (``Allow`` on 405),
  validation errors become 422 (400 for a body that is not JSON) with the field named,
  planshift's own exceptions map to 4xx, and anything unexpected to a 500 with a request id and
  no traceback (the traceback goes to the log).
* :func:`problem_responses` builds the OpenAPI ``responses`` entries for a route.
"""
from __future__ import annotations

import http
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("planshift.service")

PROBLEM_JSON = "application/problem+json"
TYPE_PREFIX = "urn:planshift:problem:"


class FieldError(BaseModel):
    """One invalid field of a request."""

    loc: list[str | int] = Field(description="Where: e.g. ['body', 'target', '3'].")
    msg: str = Field(description="What is wrong with it.")
    type: str = Field(description="pydantic's error type, e.g. 'finite_number'.")


class Problem(BaseModel):
    """RFC 9457 problem details."""

    model_config = ConfigDict(extra="allow")

    type: str = Field("about:blank", description="A URI naming the kind of problem, e.g. urn:planshift:problem:not-found.")
    title: str = Field(description="Short summary of the kind of problem (the HTTP reason phrase for about:blank).")
    status: int = Field(ge=400, le=599, description="The HTTP status code.")
    detail: str = Field(description="A human sentence about this occurrence.")
    instance: str | None = Field(None, description="The request path.")
    errors: list[FieldError] | None = Field(None, description="For validation problems: every invalid field.")
    request_id: str | None = Field(None, description="Quote it when reporting a 500.")


class ServiceError(Exception):
    """An error a router raises on purpose; becomes a problem+json response."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        slug: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.slug = slug
        self.headers = headers or {}
        self.extra = extra


def phrase(status: int) -> str:
    try:
        return http.HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def problem_response(
    request: Request | None,
    status: int,
    detail: str,
    *,
    slug: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": TYPE_PREFIX + slug if slug else "about:blank",
        "title": phrase(status),
        "status": status,
        "detail": detail,
    }
    if request is not None:
        body["instance"] = request.url.path
        rid = getattr(request.state, "request_id", None)
        if rid:
            body["request_id"] = rid
    body.update({k: v for k, v in extra.items() if v is not None})
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


_DEFAULT_DETAIL = {
    400: "The request is malformed.",
    401: "This route needs a valid API key.",
    404: "There is no such resource.",
    405: "This method is not allowed on this route.",
    406: "The service cannot produce a representation the request accepts.",
    408: "The request body did not arrive in time.",
    413: "The request body is too large.",
    415: "The request body must be application/json.",
    429: "Too many requests; retry later.",
}


def _sentence(text: str) -> str:
    """End with a full stop; the first word may be a field path (``seed: ...``), so case is kept."""
    text = text.strip()
    return text if not text or text.endswith((".", "!", "?")) else text + "."


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route accepts at this path (Starlette names only the first matching route's).

    ``app.state.route_table`` is a list of (compiled path regex, methods) that :func:`service.main.create_app`
    builds from the routers.
    """
    methods: set[str] = set()
    for regex, route_methods in getattr(request.app.state, "route_table", []):
        if regex.match(request.url.path):
            methods |= set(route_methods)
    return sorted(methods)


async def _http_exception(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    if exc.status_code == 405:
        allowed = _allowed_methods(request)
        if allowed:
            exc.headers = {**(exc.headers or {}), "Allow": ", ".join(allowed)}
    detail = exc.detail if isinstance(exc.detail, str) and exc.detail != phrase(exc.status_code) else None
    if exc.status_code == 404 and detail in (None, "Not Found"):
        detail = f"There is no route {request.url.path}."
    if exc.status_code == 405 and detail in (None, "Method Not Allowed"):
        allow = (exc.headers or {}).get("Allow") or (exc.headers or {}).get("allow")
        detail = f"{request.method} is not allowed on {request.url.path}" + (f"; allowed: {allow}." if allow else ".")
    detail = detail or _DEFAULT_DETAIL.get(exc.status_code, phrase(exc.status_code) + ".")
    return problem_response(request, exc.status_code, _sentence(detail), headers=dict(exc.headers or {}))


def _loc(loc: tuple[Any, ...] | list[Any]) -> list[str | int]:
    return [p if isinstance(p, int) else str(p) for p in loc]


def _where(loc: list[str | int]) -> str:
    parts = loc[1:] if loc and loc[0] == "body" and len(loc) > 1 else loc
    where = ".".join(str(p) for p in parts)
    if loc and loc[0] in ("path", "query", "header") and len(loc) > 1:
        where = f"{loc[0]} parameter {'.'.join(str(p) for p in loc[1:])}"
    return where or "request body"


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    if isinstance(exc.body, (bytes, bytearray)) and exc.body:
        # FastAPI parses a body as JSON only under a JSON content type (application/json, */*+json)
        # and hands any other one to validation as bytes, which then reads "body: Input should be a
        # valid dictionary": `curl -d '{...}'` (form-encoded by default) met that sentence
        sent = request.headers.get("content-type")
        how = f"as {sent}" if sent else "without a Content-Type"
        return problem_response(request, 415, f"The request body must be JSON, sent with Content-Type: "
                                f"application/json; this one was sent {how}.", slug="unsupported-media-type")
    errors = list(exc.errors())
    if any(e.get("type") == "json_invalid" for e in errors):
        e = next(e for e in errors if e.get("type") == "json_invalid")
        reason = (e.get("ctx") or {}).get("error", "")
        detail = "The request body is not valid JSON" + (f" ({reason})." if reason else ".")
        return problem_response(request, 400, detail, slug="malformed-json")
    fields = [
        {"loc": _loc(e.get("loc", ())), "msg": str(e.get("msg", "invalid")), "type": str(e.get("type", "value_error"))}
        for e in errors[:50]
    ]
    first = fields[0] if fields else {"loc": [], "msg": "invalid request"}
    detail = f"{_where(first['loc'])}: {first['msg']}"
    if len(errors) > 1:
        detail += f" (and {len(errors) - 1} more invalid field{'s' if len(errors) > 2 else ''})"
    return problem_response(request, 422, _sentence(detail), slug="validation-error", errors=fields)


async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
    return problem_response(request, exc.status, _sentence(exc.detail), slug=exc.slug, headers=exc.headers, **exc.extra)


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    from service import db

    rid = getattr(request.state, "request_id", None)
    if db.is_disk_full(exc):
        log.error("storage full", exc_info=(type(exc), exc, exc.__traceback__), extra={"request_id": rid})
        core = getattr(request.app.state, "core", None)
        if core is not None:
            err = core.storage_full()
            return await _service_error(request, err)
    if db.is_unreachable(exc):
        log.error("database unreachable", exc_info=(type(exc), exc, exc.__traceback__), extra={"request_id": rid})
        return problem_response(request, 503, "The database is not reachable; retry later.", slug="store-unavailable",
                                headers={"Retry-After": "5"})
    log.error(
        "unhandled error", exc_info=(type(exc), exc, exc.__traceback__), extra={"request_id": rid, "path": request.url.path}
    )
    return problem_response(
        request, 500, "Internal error; the service log has the details under this request_id.", slug="internal-error"
    )


async def _library_error(request: Request, exc: Exception) -> JSONResponse:
    """planshift's own exceptions: what the caller asked for cannot be done, in one sentence."""
    from planshift import InvalidInputError, SolverError, UnreachableTargetError

    if isinstance(exc, UnreachableTargetError):
        return problem_response(request, 422, _sentence(exc.reason), slug="unreachable-target", reason=exc.reason)
    if isinstance(exc, InvalidInputError):
        return problem_response(request, 422, _sentence(str(exc)), slug="invalid-input")
    if isinstance(exc, SolverError):
        return problem_response(
            request, 422, _sentence(f"the solver did not converge for this request: {exc}"), slug="solver-failed",
            solver=exc.solver or None, solver_status=exc.status or None,
        )
    return await _unexpected(request, exc)


def install(app: FastAPI) -> None:
    """Register every problem handler on ``app``."""
    from planshift import PlanshiftError

    app.add_exception_handler(PlanshiftError, _library_error)
    app.add_exception_handler(StarletteHTTPException, _http_exception)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(ServiceError, _service_error)  # type: ignore[arg-type]
    app.add_exception_handler(Exception, _unexpected)


_DESCRIPTIONS = {
    400: "The body is not valid JSON.",
    401: "Missing or wrong API key (only when PLANSHIFT_API_KEY is set).",
    404: "No resource with that id.",
    409: "The resource is in a state that does not allow this (e.g. a model still learning).",
    413: "The request body is larger than the service's limit.",
    422: "A field is invalid (wrong type, out of range, NaN/inf, over a limit), or the planner refuses the target.",
    429: "Too many learning jobs or rollouts at once; see Retry-After.",
    408: "The request body did not arrive within the service's time limit (PLANSHIFT_BODY_TIMEOUT_S).",
    500: "An internal error (never caused by bad input); quote request_id.",
    503: "The database or the job queue is not reachable, or (/readyz) the storage is full; see Retry-After.",
    507: "The service's storage is full; nothing was stored.",
}


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for the given error codes, each a problem+json body."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        entry: dict[str, Any] = {
            "description": _DESCRIPTIONS.get(code, phrase(code)),
            "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        if code in (429, 503, 507):
            entry["headers"] = {"Retry-After": {"description": "Seconds to wait.", "schema": {"type": "integer"}}}
        if code == 401:
            entry["headers"] = {"WWW-Authenticate": {"description": "Bearer.", "schema": {"type": "string"}}}
        out[code] = entry
    return out


def openapi_components() -> dict[str, Any]:
    """JSON schemas of :class:`Problem` and :class:`FieldError`, for ``components.schemas``."""
    schema = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    defs = schema.pop("$defs", {})
    return {"Problem": schema, **defs}
