"""Running the service under uvicorn: in the foreground (``dalf-retrieve serve``), or on a
background thread on a free port (the load benchmark, the browser test)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

import uvicorn

from ..errors import RetrievalError
from .app import create_app, service_for
from .collection import CollectionService
from .protocol import protocol_for
from .service import RetrievalService
from .settings import ServerSettings


def _config(settings: ServerSettings, service: RetrievalService | CollectionService, log_level: str) -> uvicorn.Config:
    return uvicorn.Config(
        create_app(settings, service), host=settings.host, port=settings.port, log_level=log_level,
        server_header=False, proxy_headers=False, timeout_keep_alive=5, timeout_graceful_shutdown=5,
        http=protocol_for(settings.request_seconds),
    )


def _bind(host: str, port: int) -> socket.socket:
    """A listening socket on ``host``:``port`` (0: a free port), refused with one line.

    Its protocol is named: asyncio turns Nagle's algorithm off (TCP_NODELAY) only on sockets
    whose ``proto`` says TCP, and the connections accepted here inherit it. Left at 0, every
    response after the first on a keep-alive connection waited some 40 ms for the client's
    delayed acknowledgement of its headers before its body went out."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), port))
    except OSError as err:
        sock.close()
        raise RetrievalError(f"cannot listen on {host}:{port} ({err.strerror})") from None
    sock.listen(128)
    return sock


def _url_host(host: str) -> str:
    return f"[{host.strip('[]')}]" if ":" in host else host


def serve(
    settings: ServerSettings, log_level: str = "info",
    announce: Callable[[str, RetrievalService | CollectionService], None] | None = None,
) -> None:
    """Load the model (on a collection: start its shards' actors), listen, and serve until
    interrupted; ``announce(url, service)`` is called once listening."""
    service = service_for(settings)
    sock = _bind(settings.host, settings.port)
    port = sock.getsockname()[1]
    if announce:
        announce(f"http://{_url_host(settings.host)}:{port}/", service)
    uvicorn.Server(_config(settings, service, log_level)).run(sockets=[sock])


class ServerThread:
    """The real server on a daemon thread, on a free port of ``settings.host``; a context
    manager that waits until it accepts connections and stops it on exit."""

    def __init__(
        self, settings: ServerSettings, service: RetrievalService | CollectionService | None = None, log_level: str = "warning",
    ) -> None:
        self.service = service or service_for(settings)
        self._socket = _bind(settings.host, 0)
        self.port = self._socket.getsockname()[1]
        self.url = f"http://{_url_host(settings.host)}:{self.port}"
        self._server = uvicorn.Server(_config(settings, self.service, log_level))
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._socket]}, daemon=True, name="dalf-server")

    def __enter__(self) -> ServerThread:
        self._thread.start()
        deadline = time.monotonic() + 30
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RetrievalError("the server did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=10)
        self._socket.close()
