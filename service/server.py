"""Running the app under uvicorn with the shutdown sequence the service promises:

SIGTERM (or SIGINT) -> readiness false at once (``/readyz`` and ``/v2/health/ready`` answer 503) -> optionally
keep serving for ``drain_delay_s`` so load balancers notice -> uvicorn stops accepting connections and waits
for in-flight requests (up to ``shutdown_timeout_s``) -> lifespan shutdown drains the batch queues -> exit.
A second signal forces the exit."""

from __future__ import annotations

import logging
import signal
import threading

import uvicorn

from .settings import Settings

log = logging.getLogger("closet.service")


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


def build_server(settings: Settings, app=None, **config_kwargs) -> ClosetServer:
    from .app import create_app

    app = app if app is not None else create_app(settings)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                            timeout_graceful_shutdown=int(max(1, settings.shutdown_timeout_s)), lifespan="on",
                            proxy_headers=False, server_header=False, **config_kwargs)
    return ClosetServer(config, app.state.closet, settings.drain_delay_s)


def run(settings: Settings) -> None:
    """Serve until SIGTERM/SIGINT (blocking)."""
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    build_server(settings).run()
