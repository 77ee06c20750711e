"""Request body size limit as pure ASGI middleware (413 problem+json before any parsing).

A declared ``Content-Length`` over the limit is refused without reading the body; a chunked body is
read up to the limit and refused as soon as it goes over.  Below the limit the body is buffered
and replayed to the application, so the routes never see a partial body.
"""
from __future__ import annotations

import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problems import PROBLEM_JSON, TYPE_PREFIX


async def send_problem(scope: Scope, send: Send, status: int, title: str, detail: str, slug: str) -> None:
    body = json.dumps(
        {"type": TYPE_PREFIX + slug, "title": title, "status": status, "detail": detail,
         "instance": scope.get("path", "")}
    ).encode()
    await send({
        "type": "http.response.start",
        "status": status,
        "headers": [(b"content-type", PROBLEM_JSON.encode()), (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close")],
    })
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max = max_body_bytes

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
        while True:
            message = await receive()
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
