"""A collection: several index directories (shards) queried together, one Ray actor each.

Each shard is an ordinary index, built where its images are with ``dalf-retrieve index``
and its own writer. ``Collection`` starts (or joins) Ray and one ``ShardActor`` per shard,
placed on the Ray node a shard names (``ShardSpec.node``) or wherever Ray puts it, each
holding its index open read-only for the collection's life. A query is extracted once, here,
with the shards' common feature method (shards whose features would differ are refused);
its features go to every actor, which runs the engine's query path after extraction where
its data lives, and the answers are merged by fused score (``merge``). A query's second
pass is placed as the engine places it (a whole photo's on the merged best hit's verified
matches, a masked query's on its mask), extracted here and sent again. A shard that is down
(its index unopenable or changing under it, its actor dead, no answer in time) is named in
the answer, which the others still give; a query no shard answers is an error, and so is a
shard whose query raised (``ShardError``).
"""

from __future__ import annotations

import contextlib
import os
import shlex
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dalf_model import Features

from ..errors import IncompatibleIndexError, IndexNotFoundError, NoFeaturesError, RetrievalError
from ..index.directory import index_state
from ..methods import FeatureMethod
from ..rerank import region as object_region
from ..config import SHARD_START_SECONDS, QueryConfig
from ..removal import query_itself
from ..results import Hit, ShardStatus
from ..search import QueryResult, query_input
from .merge import better_of_passes, merged
from .session import first_line, import_ray, start_ray
from .shard import FeatureSettings, ShardActor, ShardAnswer, ShardInfo

QUERY_TIMEOUT = 60.0  # seconds for the shards to answer one pass of a query
ACTOR_RESTARTS = 3  # an actor that dies (out of memory, its process killed) is restarted and reopens its index


class ShardsDownError(RetrievalError):
    """No shard of a collection could answer."""


class ShardError(RetrievalError):
    """A shard's query failed with an error (a fault to report, not a shard that is down)."""


@dataclass(frozen=True)
class ShardSpec:
    """A shard: its index directory (absolute, as the node its actor runs on sees it), and
    the address of the Ray node to run that actor on (None: wherever Ray places it)."""

    directory: str
    node: str | None = None


@dataclass
class Shard:
    """One shard as the collection holds it: its actor, and why it is down since start (None: up)."""

    spec: ShardSpec
    actor: object | None = None
    node: str | None = None
    images: int = 0
    settings: FeatureSettings | None = None
    failure: str | None = None
    starting: object | None = None  # the start's reply still awaited from a shard too slow to start: it may join later


def read_collection_file(path: str | os.PathLike) -> list[ShardSpec]:
    """The shards a collection file lists: one per line, its index directory (relative to
    the file's folder, or absolute) and optionally the address of the Ray node that holds
    it, separated by spaces (quote a path with spaces); ``#`` starts a comment."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise RetrievalError(f"{path}: cannot read the collection file ({getattr(err, 'strerror', None) or err})") from None
    specs = []
    for number, line in enumerate(text.splitlines(), 1):
        try:
            words = shlex.split(line, comments=True)
        except ValueError as err:
            raise RetrievalError(f"{path}, line {number}: {err}") from None
        if len(words) > 2:
            raise RetrievalError(f"{path}, line {number}: expected a shard directory and optionally a Ray node address, got {len(words)} words")
        if words:
            specs.append(ShardSpec(os.path.abspath(path.parent / os.path.expanduser(words[0])), words[1] if len(words) == 2 else None))
    if not specs:
        raise RetrievalError(f"{path}: the collection file lists no shard")
    return specs


class Collection:
    """Shards queried as one collection: a context manager; ``close`` stops the actors (and
    Ray, when this object started it).

    ``shards``: index directories or ``ShardSpec``s. ``address``: None uses the Ray instance
    this process has initialised, else starts a local one; "host:port" (or "auto") joins that
    cluster. ``feature_method``: the shards' method, loaded already (else loaded here, a DALF
    one from the checkpoint ``weights``). ``timeout``: seconds a query's pass waits for the
    shards (``start_timeout``: for the actors to start: a shard slower than that is down until
    it has answered, then joins); ``progress`` is told what is starting."""

    def __init__(
        self, shards: Sequence[ShardSpec | str | os.PathLike], address: str | None = None, weights: str | os.PathLike | None = None,
        feature_method: FeatureMethod | None = None, timeout: float = QUERY_TIMEOUT, start_timeout: float = SHARD_START_SECONDS,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        self.ray = import_ray("a collection of shards")
        specs = [s if isinstance(s, ShardSpec) else ShardSpec(os.path.abspath(s)) for s in shards]
        if not specs:
            raise RetrievalError("a collection needs at least one shard")
        listed = [s.directory for s in specs]
        twice = next((d for d in listed if listed.count(d) > 1), None)
        if twice is not None:
            raise RetrievalError(f"shard {twice} is listed twice")
        _refuse_missing(specs, local=address is None and not self.ray.is_initialized())
        self.timeout, self.shards, self._started = timeout, [Shard(spec) for spec in specs], False
        self._extracting = threading.Lock()  # OpenCV's detectors are not shared across threads; DALF is
        tell = progress or (lambda message: None)
        tell("starting a local Ray instance" if address is None and not self.ray.is_initialized() else "connecting to Ray")
        self._started = start_ray(self.ray, address)
        try:
            tell(f"starting {len(specs)} shard actor{'s' if len(specs) > 1 else ''}")
            self._start_actors(start_timeout)
            self.settings = self._common_settings()
            tell(f"loading the {self.settings.method} method")
            self.method = self.settings.load_method(None if weights is None else os.fspath(weights)) if feature_method is None \
                else self.settings.checked(feature_method)
        except BaseException:
            self.close()
            raise

    # starting -----------------------------------------------------------------------------
    def _start_actors(self, timeout: float) -> None:
        """One actor per shard, placed on its node; each describes its index, or why it has none."""
        remote = self.ray.remote(ShardActor)
        nodes = {n["NodeManagerAddress"]: n["NodeID"] for n in self.ray.nodes() if n.get("Alive")}
        for shard in self.shards:
            node = shard.spec.node
            if node is not None and node not in nodes and node not in nodes.values():
                shard.failure = f"no live Ray node at {node}"
                continue
            placement: dict = {"max_restarts": ACTOR_RESTARTS, "max_task_retries": 0}
            if node is not None:
                from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

                placement["scheduling_strategy"] = NodeAffinitySchedulingStrategy(nodes.get(node, node), soft=False)
            shard.actor = remote.options(**placement).remote(shard.spec.directory)
        calls = {s.actor.describe.remote(): s for s in self.shards if s.actor is not None}
        ready, _ = self.ray.wait(list(calls), num_returns=len(calls), timeout=timeout) if calls else ([], [])
        for ref, shard in calls.items():
            info = self._reply(ref, ready, timeout, "to start")
            if isinstance(info, str):
                shard.failure = info
                shard.starting = ref if ref not in ready else None
            elif info.absent:
                raise IndexNotFoundError(f"shard {info.failure}", remedy="index")
            else:
                shard.node, shard.images, shard.failure = info.node, info.images, info.failure
                shard.settings = info.settings

    def _join_late(self) -> None:
        """Shards that missed the start's time limit (a loaded machine) and have answered
        since: up from now on, where their features are the collection's."""
        waiting = {s.starting: s for s in self.shards if s.starting is not None}
        ready, _ = self.ray.wait(list(waiting), num_returns=len(waiting), timeout=0) if waiting else ([], [])
        for ref in ready:
            shard = waiting[ref]
            shard.starting = None
            info = self._reply(ref, ready, 0, "")
            differ = None if isinstance(info, str) or info.absent or info.failure is not None else info.settings.differences(self.settings)
            if differ is None:
                shard.failure = info if isinstance(info, str) else (info.failure or f"{shard.spec.directory}: no index")
            elif differ:
                shard.failure = f"built with other features than the collection ({', '.join(differ)})"
            else:
                shard.node, shard.images, shard.settings, shard.failure = info.node, info.images, info.settings, None

    def _common_settings(self) -> FeatureSettings:
        """The feature settings every shard that opened shares; refused where one differs."""
        up = [s for s in self.shards if s.failure is None]
        if not up:
            raise ShardsDownError("no shard of the collection could be opened: " + "; ".join(
                f"{s.spec.directory}: {s.failure.removeprefix(s.spec.directory + ': ')}" for s in self.shards))
        reference = up[0]
        for shard in up[1:]:
            differ = shard.settings.differences(reference.settings)
            if differ:
                raise IncompatibleIndexError(
                    f"shard {shard.spec.directory}: built with other features than shard {reference.spec.directory} "
                    f"({', '.join(differ)}); a collection's shards need the same feature method and settings"
                )
        return reference.settings

    def _reply(self, ref, ready: list, timeout: float, what: str) -> ShardInfo | ShardAnswer | str:
        """What an actor's call returned, or why it returned nothing (its actor gone, or too
        slow); a call that raised raises ``ShardError``: a fault, not a shard that is down."""
        if ref not in ready:
            return f"no answer within {timeout:g} s" + (f" {what}" if what else "")
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayActorError as err:
            return f"its Ray actor is gone ({first_line(err)[:200]})"
        except self.ray.exceptions.RayTaskError as err:
            raise ShardError(f"its query failed: {first_line(err)[:300]}") from None
        except self.ray.exceptions.RayError as err:
            return f"Ray: {first_line(err)[:200]}"

    # querying -----------------------------------------------------------------------------
    def extract(self, pixels: np.ndarray, mask: object, top_k: int | None = None) -> Features:
        """A query's features of an image, as the shards' engines would extract them."""
        lock = self._extracting if self.settings.method != "dalf" else contextlib.nullcontext()
        with lock:
            return self.settings.extract(self.method, pixels, mask, self.settings.top_k if top_k is None else top_k)

    def query(
        self, image: str | os.PathLike | np.ndarray | Features, config: QueryConfig | None = None, *,
        mask: str | os.PathLike | np.ndarray | None = None, itself: str | os.PathLike | bytes | None = None, **settings: object,
    ) -> QueryResult:
        """``RetrievalEngine.query`` over the collection: the ``k`` best hits of all shards,
        each naming its shard, and each shard's status (``itself``: the query's file or bytes
        when ``image`` is its pixels, for ``exclude_self``). The query is extracted here once;
        a whole photo's second pass is placed on the confident best hit of all shards, a
        masked query's on its mask (features given, extracted already, get none)."""
        config = replace(config or QueryConfig(), **settings).validate()
        if config.trace:
            raise RetrievalError("a collection's answer has no trace: trace the query on each shard's index")
        self._join_late()
        top_k = self.settings.top_k if config.keypoints is None else config.keypoints
        name = f"{image}: " if isinstance(image, (str, os.PathLike)) else ""
        if config.exclude_self:  # its bytes: the shards' nodes may not see the file
            own = query_itself(image, itself)
            itself = own if isinstance(own, bytes) else Path(own).read_bytes()
        else:
            itself = None
        start = time.perf_counter()
        if isinstance(image, Features):
            pixels, features = None, image
        else:
            pixels, mask = query_input(image, mask)
            features = self.extract(pixels, mask, top_k)
        extracted = time.perf_counter()
        if len(features) == 0:
            raise NoFeaturesError(f"{name}no {self.settings.method.upper()} keypoints found (inside the mask); cannot query")
        refining = pixels is not None and config.refine and config.rerank > 0
        asked = replace(config, k=max(config.k, config.rerank) if refining else config.k, refine=False,
                        confident_only=False, keypoints=top_k,  # what the engine merges its two passes from; itself: the bytes
                        regions=config.regions and (pixels is None or mask is None))  # a whole photo's, as the engine's
        answers = self._ask(features, asked, itself, refining and mask is None)  # a whole photo's region comes from its best hit
        if refining:  # the engine's passes (``Search.refined``), each shard merging its own
            best = self._first_hit(answers)
            points = answers[self._position(best[0].shard)].best_points if best and best[0].confident else None
            for inside in object_region.passes(pixels, features.image_size, points, self.settings.max_side,
                                               lambda crop, inside: self.extract(crop, inside, top_k), mask):
                second = self._ask(inside, asked, itself, False)
                answers = [_both(a, b) for a, b in zip(answers, second)]
                top = self._first_hit(answers)
                if top and top[0].confident:
                    break
        statuses = [ShardStatus(s.spec.directory, s.node, isinstance(a, ShardAnswer), None if isinstance(a, ShardAnswer) else a,
                                a.seconds if isinstance(a, ShardAnswer) else None) for s, a in zip(self.shards, answers)]
        if not any(s.answered for s in statuses):
            raise ShardsDownError(f"{name}no shard answered: " + "; ".join(f"{s.directory}: {s.error}" for s in statuses))
        hits = merged([(s.spec.directory, a.hits if isinstance(a, ShardAnswer) else None) for s, a in zip(self.shards, answers)], config.k)
        if config.confident_only:
            hits = [h for h in hits if h.confident]
        return QueryResult(hits, features, extract_seconds=extracted - start, search_seconds=time.perf_counter() - extracted,
                           shards=statuses)

    def _first_hit(self, answers: list[ShardAnswer | str]) -> list[Hit]:
        """The collection's first hit in the shards' answers (none: no hit)."""
        return merged([(s.spec.directory, a.hits if isinstance(a, ShardAnswer) else None) for s, a in zip(self.shards, answers)], 1)

    def _position(self, directory: str) -> int:
        return next(i for i, s in enumerate(self.shards) if s.spec.directory == directory)

    def _ask(self, features: Features, config: QueryConfig, itself: bytes | None, with_best: bool) -> list[ShardAnswer | str]:
        """Each shard's answer to one pass, or why it has none; the features sent once to Ray's object store."""
        sent = self.ray.put(features)
        calls = {s.actor.query.remote(sent, config, itself, with_best): i for i, s in enumerate(self.shards) if s.failure is None}
        ready, _ = self.ray.wait(list(calls), num_returns=len(calls), timeout=self.timeout) if calls else ([], [])
        answers: list[ShardAnswer | str] = [s.failure or "" for s in self.shards]
        for ref, i in calls.items():
            try:
                reply = self._reply(ref, ready, self.timeout, "")
            except ShardError as err:
                raise ShardError(f"shard {self.shards[i].spec.directory}: {err}") from None
            answers[i] = reply.failure if isinstance(reply, ShardAnswer) and reply.failure else reply
        return answers

    # describing and closing ----------------------------------------------------------------
    def describe(self) -> list[dict]:
        """Each shard now: directory, node, images, and why it is down (None: up)."""
        self._join_late()
        return [{"directory": s.spec.directory, "node": s.node, "images": s.images, "error": s.failure} for s in self.shards]

    def close(self) -> None:
        """Stop the actors, and Ray when this collection started it."""
        for shard in self.shards:
            if shard.actor is not None:
                with contextlib.suppress(Exception):
                    self.ray.kill(shard.actor)
                shard.actor = None
        if self._started:
            self._started = False
            self.ray.shutdown()

    def __enter__(self) -> Collection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _refuse_missing(specs: Sequence[ShardSpec], local: bool) -> None:
    """Refuse, before Ray starts, a shard directory without an index that is there to see:
    here, on a shard with no node named that exists here, or anywhere on a new local instance."""
    for spec in specs:
        if spec.node is None and (local or os.path.isdir(spec.directory)):
            state = index_state(Path(spec.directory))
            if state == "absent":
                raise IndexNotFoundError(f"shard {spec.directory}: no index here; build one by indexing a folder", remedy="index")
            if state == "not a directory":
                raise RetrievalError(f"shard {spec.directory}: not a directory")


def _both(first: ShardAnswer | str, second: ShardAnswer | str) -> ShardAnswer | str:
    """A shard's answer to both passes of a whole photo, or why it failed one."""
    if not isinstance(first, ShardAnswer):
        return first
    if not isinstance(second, ShardAnswer):
        return f"second pass: {second}"
    return ShardAnswer(better_of_passes(first.hits, second.hits), first.best_points, first.seconds + second.seconds)
