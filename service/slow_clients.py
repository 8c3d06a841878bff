"""Time limits on slow clients: uvicorn's HTTP/1.1 protocol with a header and a body timeout.

uvicorn closes idle keep-alive connections (``timeout_keep_alive``) but has no limit on a
client that sends its request head, or its body, slowly: 200 "slow-loris" connections that
dripped header bytes were all still open after 67 s. This subclass of uvicorn's h11
protocol adds the two limits the RECON_HEADER_TIMEOUT_S and RECON_BODY_TIMEOUT_S settings
name:

- **headers**: a connection must complete its request head within `header_timeout_s` of
  opening (or of the end of its previous response); else it gets 408 and is closed;
- **body**: while a request body is arriving, `body_timeout_s` may pass without a byte; else
  408 and closed (the upload in progress is discarded: its handler sees the disconnect).
  Time in which the server itself stopped reading (flow control while it writes to disk)
  does not count.

Written here because uvicorn offers no such setting and the service must run on plain
uvicorn (no proxy in front is assumed).
"""
from __future__ import annotations

import json

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["guarded_protocol"]


def _timeout_response(what: str) -> bytes:
    body = json.dumps({"error": "request_timeout", "detail": what}).encode()
    return (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
            b"content-length: " + str(len(body)).encode() + b"\r\n\r\n" + body)


def guarded_protocol(header_timeout_s: float, body_timeout_s: float) -> type[H11Protocol]:
    """uvicorn's ``http=`` protocol class with these two limits (seconds)."""

    class GuardedH11Protocol(H11Protocol):
        _guard = None

        def _arm(self, delay: float, callback) -> None:
            self._disarm()
            self._guard = self.loop.call_later(delay, callback)

        def _disarm(self) -> None:
            if self._guard is not None:
                self._guard.cancel()
                self._guard = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm(header_timeout_s, self._headers_late)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            state = self.conn.their_state
            if state is h11.SEND_BODY:
                self._arm(body_timeout_s, self._body_late)  # again on every chunk
            elif state is not h11.IDLE:  # the request is in: no limit until the response is sent
                self._disarm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm(header_timeout_s, self._headers_late)

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

        def _close(self, what: str) -> None:
            self._guard = None
            if self.transport.is_closing():
                return
            if self.cycle is None or not self.cycle.response_started:
                self.transport.write(_timeout_response(what))
            self.transport.close()

        def _headers_late(self) -> None:
            if self.conn.their_state is h11.IDLE:
                self._close(f"the request head did not arrive within {header_timeout_s:g} s "
                            "(RECON_HEADER_TIMEOUT_S)")
            else:
                self._guard = None

        def _body_late(self) -> None:
            if self.conn.their_state is not h11.SEND_BODY:
                self._guard = None
            elif self.flow is not None and self.flow.read_paused:  # we are the slow side: wait again
                self._arm(body_timeout_s, self._body_late)
            else:
                self._close(f"no byte of the request body arrived for {body_timeout_s:g} s (RECON_BODY_TIMEOUT_S)")

    return GuardedH11Protocol
