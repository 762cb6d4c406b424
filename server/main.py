"""Running the backend: `run` blocks (the `smartedge server` CLI); `LiveServer` runs it on a thread.

    from server.main import run
    run(host="0.0.0.0", port=8000)          # Settings() from SMARTEDGE_* env, host/port override

    with LiveServer(Settings(data_dir=tmp)) as server:   # tests, demo, bench
        server.base_url  # "http://127.0.0.1:<free port>"
        server.ws_url    # "ws://127.0.0.1:<free port>"
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from types import TracebackType

import uvicorn

from server.app import create_app
from server.fusion.types import Pipeline
from server.logs import configure_logging, kv
from server.settings import Settings

log = logging.getLogger(__name__)

# uvicorn closes the socket (1009) above this; the app refuses frames above max_message_bytes with a
# too_large Error and keeps the socket, so uvicorn's bound must sit well above the app's.
WS_HARD_LIMIT_FACTOR = 16


def uvicorn_config(settings: Settings, pipeline: Pipeline | None = None) -> uvicorn.Config:
    return uvicorn.Config(
        create_app(settings, pipeline), host=settings.host, port=settings.port, log_config=None,
        ws_max_size=settings.max_message_bytes * WS_HARD_LIMIT_FACTOR, lifespan="on",
    )


def run(host: str | None = None, port: int | None = None, settings: Settings | None = None,
        pipeline: Pipeline | None = None) -> None:
    """Serve until interrupted. `host`/`port` override the settings' values."""
    configure_logging()
    settings = settings or Settings()
    update = {k: v for k, v in (("host", host), ("port", port)) if v is not None}
    settings = settings.model_copy(update=update)
    log.info(kv("server_starting", host=settings.host, port=settings.port, data_dir=settings.data_dir))
    uvicorn.Server(uvicorn_config(settings, pipeline)).run()


class LiveServer:
    """A real uvicorn server on a free loopback port, on a background thread (context manager)."""

    def __init__(self, settings: Settings, pipeline: Pipeline | None = None, start_timeout_s: float = 10.0):
        self.settings = settings
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))
        self.port: int = self._sock.getsockname()[1]
        config = uvicorn_config(settings.model_copy(update={"port": self.port}), pipeline)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]},
                                        name="uvicorn", daemon=True)
        self._start_timeout_s = start_timeout_s

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self) -> LiveServer:
        self._thread.start()
        deadline = time.monotonic() + self._start_timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(10.0)
        self._sock.close()

    def __enter__(self) -> LiveServer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
