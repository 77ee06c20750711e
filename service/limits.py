"""Pure ASGI middleware that runs before any routing or parsing: the API key, the body's size and its deadline.

* :class:`AuthMiddleware` checks the API key first, from the headers alone: an unauthenticated
  request gets 401 whatever its method, path or body, and its body is never read (so a client
  without the key can neither make the server buffer bodies nor learn which routes exist).
* :class:`BodyLimitMiddleware`: a declared ``Content-Length`` over the limit is refused without
  reading the body; a chunked body is read up to the limit and refused as soon as it goes over; a
  body that has not fully arrived within ``body_timeout_s`` gets 408.  Below the limit the body is
  buffered and replayed to the application, so the routes never see a partial body.

Every refusal here closes the connection (``Connection: close``): the unread rest of the body is not
waited for.
"""
from __future__ import annotations

import asyncio
import hmac
import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problems import PROBLEM_JSON, TYPE_PREFIX

#: Routes open without a key (health for orchestrators and the balancer, metrics for Prometheus, docs).
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/metrics", "/openapi.json", "/docs", "/docs/oauth2-redirect",
                        "/redoc"})


async def send_problem(scope: Scope, send: Send, status: int, title: str, detail: str, slug: str,
                       headers: list[tuple[bytes, bytes]] | None = None) -> None:
    problem = {"type": TYPE_PREFIX + slug, "title": title, "status": status, "detail": detail,
               "instance": scope.get("path", "")}
    rid = (scope.get("state") or {}).get("request_id")
    if rid:
        problem["request_id"] = rid
    body = json.dumps(problem).encode()
    await send({
        "type": "http.response.start",
        "status": status,
        "headers": [(b"content-type", PROBLEM_JSON.encode()), (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"), *(headers or [])],
    })
    await send({"type": "http.response.body", "body": body})


class AuthMiddleware:
    """401 before anything else unless the request carries the key (a no-op without PLANSHIFT_API_KEY)."""

    CHALLENGE = [(b"www-authenticate", b'Bearer realm="planshift"')]

    def __init__(self, app: ASGIApp, api_key: str | None) -> None:
        self.app = app
        self.key = None if api_key is None else api_key.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self.key is None or scope["path"] in OPEN_PATHS:
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        given = headers.get(b"x-api-key")
        auth = headers.get(b"authorization")
        if auth is not None:
            scheme, _, credentials = auth.partition(b" ")
            given = credentials.strip() if scheme.lower() == b"bearer" and credentials.strip() else None
        if not given:
            await send_problem(scope, send, 401, "Unauthorized",
                               "This route needs an API key: send 'Authorization: Bearer KEY' or 'X-API-Key: KEY'.",
                               "unauthorized", self.CHALLENGE)
            return
        if not hmac.compare_digest(given, self.key):
            await send_problem(scope, send, 401, "Unauthorized", "The API key is not valid.", "unauthorized",
                               self.CHALLENGE)
            return
        await self.app(scope, receive, send)


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_body_bytes: int, body_timeout_s: float = 20.0) -> None:
        self.app = app
        self.max = max_body_bytes
        self.timeout = body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS", "TRACE"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                n = int(declared)
                if n < 0:
                    raise ValueError
            except ValueError:
                await send_problem(scope, send, 400, "Bad Request", "The Content-Length header is not a number.",
                                   "bad-content-length")
                return
            if n > self.max:
                await send_problem(scope, send, 413, "Content Too Large",
                                   f"The request body has {n} bytes; the limit is {self.max}.", "body-too-large")
                return
        chunks: list[bytes] = []
        size = 0
        deadline = asyncio.get_running_loop().time() + self.timeout
        while True:
            try:
                # a deadline on the running task, not wait_for's: that wraps receive() in a task of its
                # own, ~36 us of every request with a body (issue 13)
                async with asyncio.timeout_at(deadline):
                    message = await receive()
            except TimeoutError:
                await send_problem(scope, send, 408, "Request Timeout",
                                   f"The request body did not arrive within {self.timeout:g} s.", "body-timeout")
                return
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max:
                await send_problem(scope, send, 413, "Content Too Large",
                                   f"The request body is larger than the limit of {self.max} bytes.", "body-too-large")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)
