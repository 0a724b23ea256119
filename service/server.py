"""Running the app under uvicorn with the shutdown sequence the service promises:

SIGTERM (or SIGINT) -> readiness false at once (``/readyz`` and ``/v2/health/ready`` answer 503) -> optionally
keep serving for ``drain_delay_s`` so load balancers notice -> uvicorn stops accepting connections and waits
for in-flight requests (up to ``shutdown_timeout_s``) -> lifespan shutdown drains the batch queues -> exit.
A second signal forces the exit."""

from __future__ import annotations

import json
import logging
import signal
import threading

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from . import logredact
from .settings import Settings

log = logging.getLogger("closet.service")

#: what the HTTP parser refuses before the app sees a request (h11's status hint -> our error code)
PROTOCOL_ERRORS = {400: "bad_request", 413: "body_too_large", 414: "uri_too_long", 431: "headers_too_large",
                   505: "http_version_not_supported"}
PROTOCOL_MESSAGE = ("invalid HTTP request: malformed request line or header (e.g. a NUL byte), a bad or negative "
                    "Content-Length, or a request line and headers over {limit} bytes")


class _HintedConnection(h11.Connection):
    """h11's connection, remembering the status its last protocol error suggests (431: headers too large)."""

    error_status = 400

    def next_event(self):
        try:
            return super().next_event()
        except h11.RemoteProtocolError as exc:
            self.error_status = exc.error_status_hint if exc.error_status_hint in PROTOCOL_ERRORS else 400
            raise


class JsonH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with the service's JSON error body for requests the parser refuses (bad or
    negative ``Content-Length``, oversize request line or headers, NUL in a header): uvicorn's own answer
    is ``text/plain``. The connection is closed after it, as uvicorn does."""

    def __init__(self, config, server_state, app_state, _loop=None):
        super().__init__(config, server_state, app_state, _loop)
        limit = config.h11_max_incomplete_event_size
        self._event_limit = limit if limit is not None else h11._connection.DEFAULT_MAX_INCOMPLETE_EVENT_SIZE
        self.conn = _HintedConnection(h11.SERVER, self._event_limit)

    def send_400_response(self, msg: str) -> None:
        status = getattr(self.conn, "error_status", 400)
        code = PROTOCOL_ERRORS.get(status, "bad_request")
        message = PROTOCOL_MESSAGE.format(limit=self._event_limit)
        body = json.dumps({"error": {"code": code, "message": message, "field": None}}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                   (b"connection", b"close")]
        try:
            for event in (h11.Response(status_code=status, headers=headers), h11.Data(data=body), h11.EndOfMessage()):
                self.transport.write(self.conn.send(event))
        except h11.LocalProtocolError:  # pragma: no cover - a response had already started on this connection
            pass
        self.transport.close()


class ClosetServer(uvicorn.Server):
    """uvicorn's server with readiness flipped off in the signal handler, before anything else stops."""

    def __init__(self, config: uvicorn.Config, state, drain_delay_s: float = 0.0):
        super().__init__(config)
        self.closet_state = state
        self.drain_delay_s = drain_delay_s
        self._delay: threading.Timer | None = None

    def handle_exit(self, sig: int, frame) -> None:
        # Not uvicorn's handler: that one re-raises the signal after the graceful shutdown, so the process
        # would end "killed by SIGTERM" (status 143); a completed drain exits 0 here.
        self.closet_state.begin_drain()
        if self.drain_delay_s > 0 and self._delay is None and not self.should_exit:
            log.info("signal %s: not ready; stopping in %.1f s", sig, self.drain_delay_s)
            self._delay = threading.Timer(self.drain_delay_s, self._stop, args=(sig,))
            self._delay.daemon = True
            self._delay.start()
            return
        if self._delay is not None and self._delay.is_alive():  # second signal during the delay: stop now
            self._delay.cancel()
        self._stop(sig)

    def _stop(self, sig: int) -> None:
        if self.should_exit and sig == signal.SIGINT:
            self.force_exit = True  # a second Ctrl-C: stop waiting for connections
        else:
            self.should_exit = True

    async def shutdown(self, sockets=None) -> None:
        """uvicorn's shutdown, with the requests still waiting when ``shutdown_timeout_s`` is nearly over
        answered with the JSON 503 first (``ServiceState.abort_waiting``): uvicorn would cancel them and
        answer its plain-text 500."""
        import asyncio

        loop = asyncio.get_running_loop()
        grace = self.config.timeout_graceful_shutdown
        handle = None
        if grace is not None:
            handle = loop.call_later(max(0.0, grace - ABORT_MARGIN_S), self.closet_state.abort_waiting)
        try:
            await super().shutdown(sockets)
        finally:
            if handle is not None:
                handle.cancel()


#: how long before uvicorn's graceful-shutdown timeout the waiting requests are answered 503
ABORT_MARGIN_S = 0.5


def build_server(settings: Settings, app=None, **config_kwargs) -> ClosetServer:
    from .app import create_app

    app = app if app is not None else create_app(settings)
    config_kwargs.setdefault("http", JsonH11Protocol)
    # no permessage-deflate on WebSockets: a stream frame is float32 arrays (about 240 kB at 10K points) that deflate
    # shrinks by 5%, and compressing each one on the event loop took 12-15 ms of a 40-50 ms frame on two cores
    # (bench/RESULTS.md, "The stream without compression"); clients that offer it see it declined (RFC 7692)
    config_kwargs.setdefault("ws_per_message_deflate", False)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                            timeout_graceful_shutdown=int(max(1, settings.shutdown_timeout_s)), lifespan="on",
                            proxy_headers=False, server_header=False, **config_kwargs)
    logredact.install()  # after uvicorn configured its loggers
    return ClosetServer(config, app.state.closet, settings.drain_delay_s)


def run(settings: Settings) -> None:
    """Serve until SIGTERM/SIGINT (blocking)."""
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    build_server(settings).run()
