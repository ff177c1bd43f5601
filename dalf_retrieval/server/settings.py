"""What a running service is configured with, and the exposure rule it is checked against:
writes from the network need a token."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from ..config import SHARD_START_SECONDS
from ..errors import RetrievalError

if TYPE_CHECKING:
    from ..distributed import ShardSpec

TOKEN_ENV = "DALF_SERVE_TOKEN"  # where the command line reads the write token from when not given
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address a server binds to) is this machine only."""
    name = host.strip("[]").lower()
    if name == "localhost" or name.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False  # another name: it may resolve to anything


def query_workers(precision: str) -> int:
    """Query threads for an index extracted in ``precision``. Two overlap one query's search
    and re-ranking with another's extraction in PyTorch (25% more throughput on two cores);
    on OpenVINO, whose networks take every core, one answered more (2.26 against 2.05
    queries/s with 8 clients on two cores, docs/service.md)."""
    from dalf_model.precisions import OPENVINO_PRECISIONS

    return 1 if precision in OPENVINO_PRECISIONS else 2


@dataclass(frozen=True)
class ServerSettings:
    """One service's configuration; ``validate`` refuses unsafe or impossible ones."""

    index_dir: Path
    collection: Path | None = None  # uploads go here; server-side paths must be under it
    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None  # required by write endpoints when set
    read_only: bool = False  # no write endpoint at all
    workers: int | None = None  # threads that extract and search queries, each with its own read-only engine (None: ``query_workers``)
    io_workers: int = 4  # threads for thumbnails, listings, summaries and match views
    weights: Path | None = None  # DALF checkpoint (default: the usual resolution)
    max_upload_bytes: int = 32 << 20  # one request's body
    max_pixels: int = 40_000_000  # an uploaded image's width x height, checked from its header
    max_pending: int = 64  # queries queued or running before new ones get 503
    max_queued_bytes: int = 256 << 20  # the uploads of those queries together (each is decoded only when a worker takes it)
    request_seconds: float = 60.0  # for a request to arrive whole, headers and body; a slower connection is closed
    query_cache: int = 64  # recent queries whose features are kept for the match view
    thumbnail_dir: Path | None = None  # default: the user cache's thumbnails folder
    thumbnail_cache_bytes: int = 512 << 20
    allowed_hosts: tuple[str, ...] = field(default=())  # Host headers accepted besides the loopback names
    shards: tuple[ShardSpec, ...] = field(default=())  # a collection of shards served read-only instead of ``index_dir``
    ray_address: str | None = None  # the Ray cluster of the shards' actors (None: a new local instance)
    shard_start_seconds: float = SHARD_START_SECONDS  # how long the start waits for the shards (a later one joins when it answers)

    def validate(self) -> None:
        """Raise ``RetrievalError`` for settings that cannot or must not be served."""
        if not 0 <= self.port <= 65535:
            raise RetrievalError(f"port must be 0..65535, got {self.port}")
        for name in ("workers", "io_workers", "max_upload_bytes", "max_pixels", "max_pending", "max_queued_bytes", "query_cache"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise RetrievalError(f"{name.replace('_', ' ')} must be at least 1, got {getattr(self, name)}")
        if not self.request_seconds > 0:
            raise RetrievalError(f"the request time limit must be above 0 seconds, got {self.request_seconds:g}")
        if not self.shard_start_seconds > 0:
            raise RetrievalError(f"the shards' start time limit must be above 0 seconds, got {self.shard_start_seconds:g}")
        if self.token is not None and not self.token.strip():
            raise RetrievalError("the write token is blank")
        if self.token is not None and self.token != self.token.strip():
            raise RetrievalError("the write token must not begin or end with spaces (a client's header never carries them)")
        if self.token is not None and len(self.token) < 8:
            raise RetrievalError("the write token must be at least 8 characters")
        if self.shards and self.collection is not None:
            raise RetrievalError("a collection of shards is served read-only: it takes no folder for uploads")
        if not is_loopback(self.host) and not self.token and not self.read_only and not self.shards:
            raise RetrievalError(
                f"listening on {self.host} lets any machine that reaches it change the index; "
                "give a write token, or serve read-only"
            )
        if self.collection is not None and not self.collection.is_dir():
            raise RetrievalError(f"{self.collection}: the collection folder is not a directory")

    @property
    def writes(self) -> str:
        """How write endpoints are guarded: "off", "token" or "open" (loopback, no token)."""
        if self.read_only or self.shards:
            return "off"
        return "token" if self.token else "open"

    def with_workers_for(self, precision: str) -> ServerSettings:
        """These settings with ``workers`` chosen for an index of ``precision`` if not given."""
        return self if self.workers is not None else replace(self, workers=query_workers(precision))

    def with_defaults(self) -> ServerSettings:
        """Absolute folders, so that a later change of working directory changes nothing."""
        return replace(
            self,
            index_dir=Path(os.path.abspath(self.index_dir)),
            collection=Path(os.path.abspath(self.collection)) if self.collection else None,
        )
