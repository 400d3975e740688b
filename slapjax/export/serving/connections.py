"""The HTTP connection: uvicorn's httptools protocol with a head timeout, a body backstop
and a cap on the requests one keep-alive connection may carry.

    protocol = connection_class(header_timeout_s=10, body_timeout_s=30, max_requests=1000,
                                on_timeout=metrics.timeouts)
    uvicorn.Config(app, http=protocol, timeout_keep_alive=5, ...)

uvicorn times out only an idle keep-alive connection, and any byte restarts that clock, so a
client that connects and sends nothing, or sends its head a byte at a time, holds its
connection (and a file descriptor) for ever. Here:

* head: from the connection (or the first byte of the next request on it) the request's
  head must be complete within `header_timeout_s`. A connection on which nothing arrived is
  closed silently (as an idle keep-alive one is: a client may have opened it ahead of need);
  one with a partial head gets a 408 `{"error": ...}` and is closed.
* body: the app answers a body that has not arrived within `body_timeout_s` with a 408
  (`inputs.read_body`). A route that does not read its body (a 404, a 405) would leave the
  connection open to the trickle, so `BODY_GRACE_S` after that deadline a body still not
  complete closes the connection, whatever the app did.
* keep-alive: the `max_requests`-th response on a connection says `connection: close`
  (uvicorn's `timeout_keep_alive`, the `--keep-alive-s` flag, bounds the idle time between).

Each timeout is logged in one line and counted (`slap_connection_timeouts_total{phase}`).
A client that hangs up before its answer is marked in its request's scope (`HUNG_UP`), so
the metrics count it as a disconnect even when the app, busy computing, never hears of it;
bytes that are not HTTP get uvicorn's 400, in the service's JSON shape.
"""

from __future__ import annotations

import json
import logging

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from slapjax.export.serving.metrics import HUNG_UP

log = logging.getLogger("slapjax.serve")

BODY_GRACE_S = 1.0  # after body_timeout_s: the app's 408 goes first


def connection_class(
    *, header_timeout_s: float, body_timeout_s: float, max_requests: int, on_timeout=None
) -> type[HttpToolsProtocol]:
    """The protocol class to hand uvicorn (`Config(http=...)`), with these limits.

    `on_timeout`: a prometheus Counter with a `phase` label (or None).
    """
    return type(
        "Connection",
        (Connection,),
        dict(
            header_timeout_s=header_timeout_s,
            body_timeout_s=body_timeout_s,
            max_requests=max_requests,
            on_timeout=on_timeout,
        ),
    )


class Connection(HttpToolsProtocol):
    """One client connection; the class attributes are set by `connection_class`."""

    header_timeout_s = 10.0
    body_timeout_s = 30.0
    max_requests = 1000
    on_timeout = None

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._requests = 0
        self._timer = None
        self._head_begun = False
        self._arm("head", self.header_timeout_s)

    def connection_lost(self, exc) -> None:
        self._disarm()
        if self.cycle is not None and not self.cycle.response_complete:
            # The client hung up before its answer, perhaps while it was being computed (the
            # app reads no more, so it would not hear of it): the metrics count it as such.
            self.cycle.scope[HUNG_UP] = True
        super().connection_lost(exc)

    def send_400_response(self, msg: str) -> None:
        """Not HTTP at all (the parser gave up): a 400 in the service's JSON shape, closed."""
        self._write(400, "Bad Request", f"not a valid HTTP request ({msg})")

    # The parser's callbacks: a request's head begins, ends; its body ends.

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._head_begun = True
        if self._phase != "head":
            self._arm("head", self.header_timeout_s)

    def on_headers_complete(self) -> None:
        previous = self.cycle
        super().on_headers_complete()
        self._head_begun = False
        self._arm("body", self.body_timeout_s + BODY_GRACE_S)
        if self.cycle is not previous:  # a request (not an upgrade) was started
            self._requests += 1
            if self._requests >= self.max_requests:
                self.cycle.keep_alive = False  # this response closes the connection

    def on_message_complete(self) -> None:
        super().on_message_complete()
        self._disarm()

    # The timer.

    @property
    def _phase(self) -> str | None:
        return self._timer[0] if self._timer else None

    def _arm(self, phase: str, seconds: float) -> None:
        self._disarm()
        self._timer = (phase, self.loop.call_later(seconds, self._expired, phase))

    def _disarm(self) -> None:
        if self._timer:
            self._timer[1].cancel()
            self._timer = None

    def _expired(self, phase: str) -> None:
        self._timer = None
        if self.transport.is_closing():
            return
        cycle = self.cycle
        if phase == "head" and cycle is not None and not cycle.response_complete:
            # The previous request is still being answered (the next one is pipelined behind
            # it, and uvicorn will not read on until then): wait for that answer first.
            self._arm("head", self.header_timeout_s)
            return
        if cycle is not None and cycle.response_started and not cycle.response_complete:
            cycle.keep_alive = False  # an answer is on its way: it ends the connection
            return
        host, port = self.client or ("?", "?")
        if phase == "head":
            if not self._head_begun and cycle is None:
                self.transport.close()  # nothing was asked on it: an idle connection
                return
            what = f"request head not complete within {self.header_timeout_s:g} s"
            self._write(408, "Request Timeout", f"{what}; the connection is closed")
        else:
            what = f"request body not complete within {self.body_timeout_s:g} s"
            if cycle is not None and not cycle.response_started:
                cycle.disconnected = True  # the app, if it still waits, sees a disconnect
                cycle.message_event.set()
        log.info("client %s:%s: %s; connection closed", host, port, what)
        if self.on_timeout is not None:
            self.on_timeout.labels(phase).inc()
        self.transport.close()

    def _write(self, status: int, reason: str, error: str) -> None:
        body = json.dumps({"error": error}).encode()
        head = f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
        head += f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
        self.transport.write(head.encode() + body)
        self.transport.close()
