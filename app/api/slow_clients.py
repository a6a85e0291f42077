"""Read deadlines for slow or stalled clients (slowloris): uvicorn bounds only the idle time between
requests, so a connection that never completes its headers, or stops sending its body, is held forever.

:class:`DeadlineH11Protocol` is uvicorn's h11 protocol plus two deadlines, after which the connection is
closed: the request line and headers must arrive within ``header_timeout_s`` of the connection (or of
their first byte on a kept-alive connection), and a body may pause at most ``body_idle_timeout_s`` between
two reads. Large uploads stay possible (the body deadline restarts whenever data arrives).
"""

from __future__ import annotations

import asyncio

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol


class DeadlineH11Protocol(H11Protocol):
    header_timeout_s: float = 10.0
    body_idle_timeout_s: float = 30.0

    _deadline: asyncio.TimerHandle | None = None
    _deadline_phase: str | None = None

    @classmethod
    def with_timeouts(cls, header_timeout_s: float, body_idle_timeout_s: float) -> type[DeadlineH11Protocol]:
        """A subclass with these deadlines (uvicorn instantiates the protocol class per connection)."""
        return type(
            "DeadlineH11Protocol",
            (cls,),
            {"header_timeout_s": float(header_timeout_s), "body_idle_timeout_s": float(body_idle_timeout_s)},
        )

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm("headers", self.header_timeout_s)

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._follow_read_state(received=True)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._follow_read_state(received=False)

    def _follow_read_state(self, received: bool) -> None:
        """Arm the deadline of what the client is sending now: headers (partial header bytes buffered: a
        deadline from their first byte, not moved by later bytes), a body (moved by every read), nothing."""
        state = self.conn.their_state
        if state is h11.IDLE and self.conn.trailing_data[0]:
            if self._deadline_phase != "headers":
                self._arm("headers", self.header_timeout_s)
        elif state is h11.SEND_BODY:
            if received or self._deadline_phase != "body":
                self._arm("body", self.body_idle_timeout_s)
        elif not (state is h11.IDLE and self._deadline_phase == "headers" and self.cycle is None):
            self._disarm()

    def _arm(self, phase: str, seconds: float) -> None:
        self._disarm()
        self._deadline_phase = phase
        self._deadline = self.loop.call_later(seconds, self._expired)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
        self._deadline, self._deadline_phase = None, None

    def _expired(self) -> None:
        phase = self._deadline_phase
        self._deadline, self._deadline_phase = None, None
        if phase == "body" and self.flow.read_paused:  # the server stopped reading, not the client sending
            self._arm("body", self.body_idle_timeout_s)
            return
        if not self.transport.is_closing():
            client = f"{self.client[0]}:{self.client[1]}" if self.client else "?"
            self.logger.warning(
                "closing a connection from %s: its request %s did not arrive in time", client, phase
            )
            self.transport.close()
