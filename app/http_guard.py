"""Slow clients cannot hold the HTTP port: uvicorn's h11 protocol with a deadline for the
request head.

uvicorn has a keep-alive timeout (idle connections between requests) but none for a
request's head: a client that sends its headers a byte at a time holds its connection for
as long as it likes, and with ``limit_concurrency`` those connections count against
everyone (measured: 300 slow sockets made the port answer 503 to every legitimate request
for 30 s). Here

* a connection must deliver its request line and headers within :data:`HEAD_TIMEOUT_S`
  of connecting (or of the previous response), else it is closed;
* ``limit_concurrency`` is not used: the cap on concurrent work is on requests in flight
  (the Guard middleware of :mod:`mpclab.app.security`), so idle or slow sockets never make
  legitimate requests wait or fail.

The request *body* has its own deadline in the Guard middleware (it reads the body before
the route runs).
"""

from __future__ import annotations

import asyncio

from uvicorn.protocols.http.h11_impl import H11Protocol

HEAD_TIMEOUT_S = 10.0  # s a client has to send its request line and headers


class GuardedH11Protocol(H11Protocol):
    """H11Protocol that closes connections whose request head does not arrive in time."""

    head_timeout_s = HEAD_TIMEOUT_S
    closed_slow = 0  # connections closed for a slow head (all instances)

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_timer: asyncio.TimerHandle | None = None
        self._arm_head_timer()

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_timer = self.loop.call_later(self.head_timeout_s, self._head_timed_out)

    def _cancel_head_timer(self) -> None:
        timer = getattr(self, "_head_timer", None)
        if timer is not None:
            timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.cycle is None or self.cycle.response_complete:
            GuardedH11Protocol.closed_slow += 1
            if not self.transport.is_closing():
                self.transport.close()

    def handle_events(self) -> None:
        before = self.cycle
        super().handle_events()
        if self.cycle is not before and self.cycle is not None:
            self._cancel_head_timer()  # a whole request head arrived

    def handle_websocket_upgrade(self, event) -> None:
        self._cancel_head_timer()  # the WebSocket protocol takes the connection over
        super().handle_websocket_upgrade(event)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_head_timer()  # the next request's head has the same deadline

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)
