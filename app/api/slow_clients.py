"""Read deadlines against slowloris clients: uvicorn's h11 protocol plus a header and a body-idle deadline.

Why: uvicorn bounds only the idle time between requests, so stalled headers or bodies are held forever.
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
        """A subclass with these deadlines (uvicorn instantiates it per connection)."""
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
        """Arm the deadline of what the client sends now: headers (from their first byte), body (per read)."""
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
