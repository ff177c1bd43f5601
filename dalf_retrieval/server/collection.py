"""The retrieval service on a collection of shards (``distributed.Collection``), free of
HTTP: queries only (a collection is served read-only: each shard is updated by its own
writer, with ``dalf-retrieve index`` where its images are). A query is extracted on one of
``workers`` threads here and searched by every shard's Ray actor; its answer says which
shards answered. The queue is bounded as the single index's service bounds it."""

from __future__ import annotations

import asyncio
import html
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
import numpy as np

from ..config import QueryConfig
from ..distributed import Collection
from ..methods import FeatureMethod
from ..search import QueryResult
from .limits import QueryQueue
from .settings import ServerSettings


class CollectionService:
    """Queries on a collection of shards: the ``collection`` given (closed by its owner), or
    one opened from ``settings.shards`` on Ray at ``settings.ray_address`` (closed here)."""

    def __init__(self, settings: ServerSettings, collection: Collection | None = None, method: FeatureMethod | None = None) -> None:
        settings.validate()
        self.settings = settings = settings.with_defaults()
        self.owned = collection is None
        self.collection = collection or Collection(settings.shards, settings.ray_address, settings.weights, feature_method=method,
                                                        start_timeout=settings.shard_start_seconds)
        self.settings = settings = settings.with_workers_for(getattr(self.collection.method, "precision", ""))
        self.queue = QueryQueue(settings.max_pending, settings.max_queued_bytes)
        self.executor = ThreadPoolExecutor(settings.workers, thread_name_prefix="dalf-query")

    def index_state(self) -> str:
        """"ready" when every shard opened, else how many did not."""
        down = [s for s in self.collection.describe() if s["error"] is not None]
        return "ready" if not down else f"{len(down)} of {len(self.collection.shards)} shards down"

    def note_damage(self, reason: str) -> None:
        """Nothing: each shard's damage is in its status."""

    async def summary(self) -> dict:
        """The collection's shards as they started: directory, node, images, why one is down."""
        shards = self.collection.describe()
        return {"state": self.index_state(), "shards": shards, "images": sum(s["images"] for s in shards)}

    async def query(
        self, decode: Callable[[], tuple[np.ndarray, np.ndarray | None]], config: QueryConfig, itself: bytes | None = None,
        held_bytes: int = 0,
    ) -> tuple[None, QueryResult]:
        """As ``RetrievalService.query``, on every shard (``itself``: the uploaded file, whose
        byte-identical copies in any shard are left out); no query id: the match view of a
        single index is not served for collections."""
        config.validate()
        with self.queue.admitted(held_bytes):
            def job() -> tuple[None, QueryResult]:
                pixels, mask = decode()
                return None, self.collection.query(pixels, config, mask=mask, itself=itself)

            return await asyncio.wrap_future(self.executor.submit(job))

    def close(self) -> None:
        """Stop the worker threads, and the collection when it was opened here."""
        self.executor.shutdown(wait=False, cancel_futures=True)
        if self.owned:
            self.collection.close()


def about_page(summary: dict, version: str) -> str:
    """The HTML a browser gets at ``/`` of a collection: its shards, and where the API is."""
    rows = "".join(
        f"<tr><td>{html.escape(s['directory'])}</td><td>{s['images']:,}</td>"
        f"<td>{'up' if s['error'] is None else html.escape('down: ' + s['error'])}</td></tr>" for s in summary["shards"])
    return (
        '<!doctype html><html lang="en"><head><meta charset="utf-8"><title>dalf-retrieval: a collection of shards</title>'
        '<link rel="stylesheet" href="/static/style.css"></head><body><main>'
        f"<h1>dalf-retrieval {html.escape(version)}: a collection of {len(summary['shards'])} shards, "
        f"{summary['images']:,} images</h1>"
        "<p>This server answers searches over the collection through its HTTP API; the search page of a single "
        'index is not served here. Search with <code>POST /api/query</code> (a photo as multipart <code>image</code>); '
        'the API is described at <a href="/docs">/docs</a> and <a href="/openapi.json">/openapi.json</a>.</p>'
        f'<table class="summary"><tr><th>shard</th><th>images</th><th>state</th></tr>{rows}</table>'
        "</main></body></html>"
    )
