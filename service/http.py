"""Connection time limits that uvicorn does not have: a deadline for a request's headers.

uvicorn closes an *idle* keep-alive connection (``timeout_keep_alive``), but a connection that
never sends a complete request head — silent from the start, or stopping half-way through its
headers — stays open for ever, one file descriptor and one buffer each.  :func:`protocol_class`
returns uvicorn's h11 protocol with one timer more: from the moment the connection opens (or the
previous response ends) the request head must be complete within ``header_timeout_s``, or the
connection is closed.  The body has its own deadline (:class:`service.limits.BodyLimitMiddleware`).
"""
from __future__ import annotations

import asyncio
from typing import Any


def protocol_class(header_timeout_s: float) -> type[asyncio.Protocol]:
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeaderDeadlineH11Protocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: Any) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.cycle is not None and not self.cycle.response_complete:
                self._disarm()  # the head is complete: a request is being served

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()  # the next request's head has the same deadline

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

        def _arm(self) -> None:
            self._disarm()
            self._header_timer = self.loop.call_later(header_timeout_s, self._expired)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _expired(self) -> None:
            self._header_timer = None
            if (self.cycle is None or self.cycle.response_complete) and not self.transport.is_closing():
                self.transport.close()

    return HeaderDeadlineH11Protocol
