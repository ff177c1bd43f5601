"""The retrieval service on a collection of shards (``distributed.Collection``), free of
HTTP: queries only (a collection is served read-only: each shard is updated by its own
writer, with ``dalf-retrieve index`` where its images are). A query is extracted on one of
``workers`` threads here and searched by every shard's Ray actor; its answer says which
shards answered. The queue is bounded as the single index's service bounds it."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..distributed import Collection, CollectionHit, ShardStatus
from ..methods import FeatureMethod
from .limits import QueryQueue
from .settings import ServerSettings


@dataclass(frozen=True)
class CollectionQueryResult:
    """One answered query on a collection, with each shard's status; no ``query_id``: the
    match view of a single index is not served for collections."""

    hits: list[CollectionHit]
    shards: list[ShardStatus]
    keypoints: int
    image_size: tuple[int, int]  # height, width
    extract_seconds: float
    search_seconds: float
    query_id: str | None = None


class CollectionService:
    """Queries on a collection of shards: the ``collection`` given (closed by its owner), or
    one opened from ``settings.shards`` on Ray at ``settings.ray_address`` (closed here)."""

    def __init__(self, settings: ServerSettings, collection: Collection | None = None, method: FeatureMethod | None = None) -> None:
        settings.validate()
        self.settings = settings = settings.with_defaults()
        self.owned = collection is None
        self.collection = collection or Collection(settings.shards, settings.ray_address, settings.weights, feature_method=method)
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
        self, decode: Callable[[], tuple[np.ndarray, np.ndarray | None]], k: int, rerank: int, expand: bool,
        itself: bytes | None = None, refine: bool = True, held_bytes: int = 0,
    ) -> CollectionQueryResult:
        """As ``RetrievalService.query``, on every shard (``itself``: the uploaded file, whose
        byte-identical copies in any shard are left out)."""
        with self.queue.admitted(held_bytes):
            def job() -> CollectionQueryResult:
                pixels, mask = decode()
                start = time.perf_counter()
                features = self.collection.extract(pixels, mask)
                extracted = time.perf_counter()
                result = self.collection.search_features(
                    features, k, rerank=rerank, expand=expand, refine_from=pixels if mask is None and refine else None, itself=itself,
                )
                return CollectionQueryResult(result.hits, result.shards, len(features), features.image_size,
                                             extracted - start, time.perf_counter() - extracted)

            return await asyncio.wrap_future(self.executor.submit(job))

    def close(self) -> None:
        """Stop the worker threads, and the collection when it was opened here."""
        self.executor.shutdown(wait=False, cancel_futures=True)
        if self.owned:
            self.collection.close()
