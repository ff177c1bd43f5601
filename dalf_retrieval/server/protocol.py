"""HTTP/1.1 for the server: uvicorn's h11 protocol with a deadline for each request.

uvicorn times out a connection only while it idles between requests: one that connects and
sends nothing, or its headers or body a byte at a time (slowloris), holds its socket and
memory for good. Here a request must have arrived whole, headers and body, within the
deadline of its first byte (of the connection, for the first); else the connection is closed.
"""

from __future__ import annotations

import asyncio

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

RECEIVED = (h11.DONE, h11.MUST_CLOSE, h11.CLOSED)  # the client's side once its request is in


class DeadlineH11Protocol(H11Protocol):
    """``H11Protocol`` that closes a connection whose request has not arrived within
    ``request_seconds`` (a class attribute: uvicorn makes one protocol per connection)."""

    request_seconds = 60.0

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._deadline: asyncio.TimerHandle | None = None
        self._arm()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.conn.their_state in RECEIVED:
            self._disarm()
        elif self._deadline is None:  # the first bytes of a next request on this connection
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._deadline = self.loop.call_later(self.request_seconds, self._too_slow)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _too_slow(self) -> None:
        self._deadline = None
        if self.conn.their_state not in RECEIVED and not self.transport.is_closing():
            self.transport.close()


def protocol_for(request_seconds: float) -> type[DeadlineH11Protocol]:
    """The protocol class with this deadline."""
    return type("DeadlineH11Protocol", (DeadlineH11Protocol,), {"request_seconds": request_seconds})
