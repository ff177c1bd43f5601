"""One shard of a collection: an index directory that a Ray actor holds open read-only,
where the directory is, answering queries whose features were extracted elsewhere.

``ShardActor`` never extracts (the caller sends the query's features, so the actor loads no
model): it runs the engine's own query, ``RetrievalEngine.query`` on features (first
stage, re-ranking of its shortlist against the features stored beside it, expansion, its
links). ``FeatureSettings`` is what a query's features depend on, as an index records it:
the shards of a collection must agree on all of it, since one extraction serves them all.
"""

from __future__ import annotations

import sqlite3
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from dalf_model import Features
from dalf_model.precisions import WITHOUT_OPENVINO, runnable_precision, same_features

from ..config import IndexConfig, QueryConfig
from ..engine import RetrievalEngine
from ..errors import IncompatibleIndexError, RetrievalError
from ..index.directory import index_state
from ..methods import FeatureMethod, bounded_features, make_method
from ..results import Hit


@dataclass(frozen=True)
class FeatureSettings:
    """What a query's features depend on: the method and its identity (a DALF checkpoint's
    sha256, OpenCV's version), and the settings of ``bounded_features``; and what re-ranking
    reads of each image (``stored_features``), which the verified counts merged depend on."""

    method: str
    identity: str
    top_k: int
    precision: str
    mask_margin: int
    max_side: int
    border_margin: int
    stored_features: str

    @classmethod
    def of(cls, config: IndexConfig, identity: str) -> FeatureSettings:
        """The settings an index built with ``config`` and a method of ``identity`` records."""
        return cls(config.method, identity, config.top_k, config.precision, config.mask_margin, config.max_side, config.border_margin,
                   config.stored_features)

    def differences(self, other: FeatureSettings) -> list[str]:
        """What differs from ``other``, as "name this vs that" (identities shortened)."""
        def shown(name: str, value: object) -> str:
            text = f"{value}"
            return text[:12] + "..." if name == "identity" and len(text) > 12 else text

        return [f"{f.name} {shown(f.name, getattr(self, f.name))} vs {shown(f.name, getattr(other, f.name))}"
                for f in fields(self) if getattr(self, f.name) != getattr(other, f.name)]

    def load_method(self, weights: str | None = None) -> FeatureMethod:
        """The method these settings name, loaded (a DALF one from the checkpoint ``weights``)."""
        return self.checked(make_method(self.method, self.top_k, runnable_precision(self.precision), weights))

    def checked(self, method: FeatureMethod) -> FeatureMethod:
        """``method`` when it makes these settings' features; else the error says what differs."""
        if method.engine_name != self.method:
            raise IncompatibleIndexError(f"the shards were built with {self.method} features, not {method.engine_name}")
        if method.identity != self.identity:
            what = "model weights" if self.method == "dalf" else f"{self.method} from"
            raise IncompatibleIndexError(
                f"the shards were built with {what} {self.identity[:12]}..., not {method.identity[:12]}...; use those"
            )
        if not same_features(method.precision, self.precision) and method.precision != WITHOUT_OPENVINO.get(self.precision):
            raise IncompatibleIndexError(f"the shards were built with {self.method} in {self.precision}, not {method.precision}")
        return method

    def extract(self, method: FeatureMethod, pixels: np.ndarray, mask: object, top_k: int) -> Features:
        """A query's features of an image, as each shard's engine would extract them."""
        return bounded_features(method.with_top_k(top_k), pixels, mask, self.mask_margin, self.max_side, self.border_margin)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ShardInfo:
    """What a shard's actor says once started: its node's address and, when the index opened,
    its feature settings and size, else why not (``absent``: no index in the directory)."""

    node: str
    settings: FeatureSettings | None
    images: int
    failure: str | None = None
    absent: bool = False


@dataclass(frozen=True)
class ShardAnswer:
    """A shard's hits for one query's features, or why it could not answer (``failure``);
    ``best_points``: the query points (K x 2) of the top hit's verified matches, when asked for
    and that hit is confident (a whole photo's second pass is placed on them)."""

    hits: list[Hit]
    best_points: np.ndarray | None
    seconds: float
    failure: str | None = None


OPENING_ERRORS = (RetrievalError, OSError, sqlite3.Error)


class ShardActor:
    """A Ray actor on one shard: its index open read-only for the actor's life, reopened by
    Ray's restart when the actor dies."""

    def __init__(self, directory: str) -> None:
        self.directory = Path(directory)
        self.engine, self.failure, self.absent = None, None, False
        try:
            self.engine = RetrievalEngine.open(self.directory, read_only=True)
        except OPENING_ERRORS as err:
            self.failure = str(err)
            try:
                self.absent = index_state(self.directory) == "absent"
            except OSError:
                pass

    def describe(self) -> ShardInfo:
        """Where this actor runs, and its index's feature settings (or why it has none)."""
        import ray

        node = ray.util.get_node_ip_address()
        if self.engine is None:
            return ShardInfo(node, None, 0, self.failure, self.absent)
        return ShardInfo(node, FeatureSettings.of(self.engine.config, self.engine.built_with()), self.engine.summary()["images"])

    def query(self, features: Features, config: QueryConfig, itself: bytes | None, with_best: bool) -> ShardAnswer:
        """The engine's query of these features on this shard, leaving out the images that
        are ``itself`` (the query's bytes); with ``with_best``, the top hit's verified query
        points when it is confident. An index changing under it (rebuilt, no vocabulary yet)
        is an answer's ``failure``; any other error is raised, for the collection to report."""
        start = time.perf_counter()
        if self.engine is None:
            return ShardAnswer([], None, 0.0, self.failure)
        try:
            result = self.engine.query(features, config, itself=itself)
        except RetrievalError as err:
            return ShardAnswer([], None, time.perf_counter() - start, str(err))
        return ShardAnswer(list(result), result.best_points() if with_best else None, time.perf_counter() - start)
