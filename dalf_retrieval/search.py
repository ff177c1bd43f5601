"""``Search``: the query path after extraction, as one function of the index's parts.

first stage (``FirstStage.search``) -> shortlist re-ranked by verified matches (``rerank``)
-> query expansion (``rerank.expansion``, optional) -> the views linked to confident hits
(``rerank.links``) -> a second pass: a masked query's mask enlarged, a whole photo's region
of the confident best hit or the photo enlarged (``rerank.region``) -> a ``QueryResult``: the hits, and what
matching found for each, which ``explain.explain_hits`` draws without matching again."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np

from dalf_model import Features
from dalf_model.image_io import load_image, load_mask

from .config import TRACE_DEPTH
from .errors import NoFeaturesError, VocabularyError
from .index.directory import writer_active
from .index import regions
from .index.filters import ImageFilter, admitted
from .index.first_stage import FirstStage
from .index.rows import ImageRow
from .index.store import Store
from .rerank import Evidence, Scored, match_evidence
from .rerank import expansion
from .rerank import links as view_links
from .rerank import region as object_region
from .rerank.confidence import crowding
from .rerank import rerank as shortlist_rerank
from .results import Hit, QueryTrace, ShardStatus
from .scan import mask_for, row_file
from .threads import map_candidates

Extract = Callable[[np.ndarray, object, int], Features]  # (pixels, mask, top_k) -> the index's features of an image


@dataclass(frozen=True)
class QueryRequest:
    """A checked ``QueryConfig`` as the search runs it: the ids left out and the keypoints
    resolved against the index."""

    k: int
    rerank: int
    expand: bool
    exclude: frozenset[int]
    top_k: int  # keypoints the query's extractions keep (the second pass's too)
    trace: bool = False  # record each stage's ranking (``QueryTrace``)
    regions: bool = False  # a whole photo: the shortlist also takes the best of its regions' vectors (``index.regions``)
    kept: ImageFilter = ImageFilter()  # the images the query may return (``index.filters``)
    allowed: np.ndarray | None = field(default=None, compare=False)  # their sorted ids, as ``Search.run`` resolves them (None: all)


@dataclass(frozen=True)
class Ranking:
    """A query's ranking: (id, score) best first, what re-ranking found per candidate and
    the query features it was found with (the second pass's differ), and the rows read."""

    found: list[tuple[int, float]]
    evidence: dict[int, Evidence]
    query_side: dict[int, Features]
    rows: dict[int, ImageRow]


@dataclass(frozen=True, eq=False)
class QueryResult(Sequence[Hit]):
    """A query's answer, whichever interface asked: the hits best first (the result is that
    sequence) and, per re-ranked hit, the verified correspondences and the query-side
    features of the pass that found them (the second pass extracts again), so
    that every view of a hit (``--explain``, the page's match view) shows what ranked it. A
    collection's answer has no evidence (its shards keep it) and says how each shard fared."""

    hits: list[Hit]
    features: Features  # the query's first extraction
    evidence: dict[int, Evidence] = field(default_factory=dict)
    query_side: dict[int, Features] = field(default_factory=dict)
    extract_seconds: float = 0.0
    search_seconds: float = 0.0
    shards: list[ShardStatus] | None = None  # a collection's: each shard's status
    trace: QueryTrace | None = None  # each stage's ranking, when the query asked for it

    def __getitem__(self, index):  # type: ignore[override]
        return self.hits[index]

    def __len__(self) -> int:
        return len(self.hits)

    @property
    def confident(self) -> bool:
        """Whether any hit is confident."""
        return any(h.confident for h in self.hits)

    @property
    def missing(self) -> list[ShardStatus]:
        """The shards of a collection that did not answer: their hits are not in ``hits``."""
        return [s for s in self.shards or [] if not s.answered]

    def matches_for(self, image_id: int, stored: Features) -> tuple[np.ndarray, np.ndarray]:
        """K x 2 pixel (x, y) of the verified matches in the query and in the indexed image
        ``image_id`` (whose stored features are ``stored``): those its pass verified, or,
        for an image this query did not re-rank, verified now with the first extraction."""
        seen, side = self.evidence.get(image_id), self.query_side.get(image_id, self.features)
        pairs = (seen if seen is not None else match_evidence(self.features, stored)).pairs
        return side.keypoints[pairs[:, 0]], stored.keypoints[pairs[:, 1]]

    def best_points(self) -> np.ndarray | None:
        """The query points of the first hit's verified matches when it is confident (where a
        collection places a whole photo's second pass), else None."""
        if not self.hits or not self.hits[0].confident:
            return None
        first = self.hits[0].id
        return self.query_side.get(first, self.features).keypoints[self.evidence[first].pairs[:, 0]]


def query_input(
    image: str | os.PathLike | np.ndarray, mask: str | os.PathLike | np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """A query's pixels and mask (H x W bool): the one given, else the ``<stem>.mask.png``
    beside a query file (the second pass enlarges its box)."""
    if mask is None and isinstance(image, (str, os.PathLike)):
        mask = mask_for(Path(image))
    pixels = load_image(image)
    return pixels, None if mask is None else load_mask(mask, pixels.shape[:2])


class Search:
    """Queries over one index's first stage, stored features and links."""

    def __init__(
        self, store: Store, first_stage: FirstStage, load: Callable[[ImageRow], Features], extract: Extract,
        links: bool, max_side: int, method: str,
    ):
        self.store, self.first_stage, self.load, self.extract = store, first_stage, load, extract
        self.links, self.max_side, self.method = links, max_side, method
        self._allowed: tuple[tuple[ImageFilter, int], np.ndarray] | None = None  # the last filter's ids, at a generation

    def check_ready(self, directory: Path, writing: bool) -> None:
        """Other writers' changes picked up; refused before any work when the index cannot
        answer (``writing``: this process holds the writer lock) or its stored features are lost."""
        self.first_stage.features.require()
        self.first_stage.refresh()
        if self.first_stage.quantiser is None and not writing and writer_active(directory):  # another engine is writing
            raise VocabularyError(f"{directory}: the index is being built (its first images are being indexed); try again when that has finished")
        if self.first_stage.quantiser is None:
            raise VocabularyError(f"{directory}: the index has no vocabulary yet; indexing its folder again finishes it", remedy="index")

    def run(self, features: Features, request: QueryRequest, name: str = "", refine_from: np.ndarray | None = None,
            mask: np.ndarray | None = None) -> QueryResult:
        """First stage, re-ranking (and expansion, links), the second pass of a query given
        as ``refine_from`` (its pixels) and ``mask`` (a masked query's, H x W bool); ``name``
        prefixes the no-features error."""
        trace = QueryTrace(TRACE_DEPTH) if request.trace else None
        if request.kept and request.allowed is None:
            request = replace(request, allowed=self.allowed(request.kept))
        ranking = self.ranked(features, request, name, trace)
        if refine_from is not None and request.rerank:
            ranking = self.refined(refine_from, features, ranking, request, trace, mask)
        if trace is not None:
            trace.verified = {i: seen.verified for i, seen in ranking.evidence.items()}
            trace.paths.update({i: row["path"] for i, row in ranking.rows.items()})
        return QueryResult(self.hits(ranking, request.k), features, ranking.evidence, ranking.query_side, trace=trace)

    def allowed(self, kept: ImageFilter) -> np.ndarray:
        """The sorted ids of the images ``kept`` keeps, read once per filter and change."""
        key, cached = (kept, self.store.generation()), self._allowed
        if cached is None or cached[0] != key:
            cached = self._allowed = (key, self.store.ids_matching(kept))
        return cached[1]

    def _candidates(self, vector: np.ndarray, count: int, rows: dict[int, ImageRow], request: QueryRequest) -> list[tuple[int, float]]:
        """The first stage's ``count`` best for ``vector`` among the images ``request`` may return
        (none it excludes, only those its filter keeps); ``rows`` gains their rows."""
        return self.first_stage.search(vector, count, rows, request.exclude, request.allowed)

    def ranked(self, features: Features, request: QueryRequest, name: str = "", trace: QueryTrace | None = None,
               first_pass: bool = True) -> Ranking:
        """One pass: the first stage's candidates, the first ``rerank`` re-scored; ``trace``
        gains the pass's first-stage ranks and, for the ``first_pass``, each stage's ranking."""
        if len(features) == 0:
            raise NoFeaturesError(f"{name}no {self.method.upper()} keypoints found (inside the mask); cannot query")
        vector = self.first_stage.encode_query(features.descriptors)
        rows: dict[int, ImageRow] = {}
        found = self._candidates(vector, max(request.k, request.rerank), rows, request)
        if request.regions and request.rerank:
            found = self._with_regions(features, found, rows, request)
        stage = self._recorder(trace, vector, found, request, first_pass)
        evidence: dict[int, Evidence] = {}
        if request.rerank:
            def load(image_id: int) -> Features:
                return self.load(rows[image_id])

            rest = found[request.rerank :]
            crowded = crowding(len(features), request.top_k)  # the tiled second pass's keypoints are several budgets
            head = shortlist_rerank(features, found[: request.rerank], load, crowded)
            evidence = {s.id: s.evidence for s in head}
            stage("verification", head, rest)
            anchors = expansion.trusted(head) if request.expand else []
            if anchors:
                head = self._expanded(features, vector, anchors, head, evidence, rows, request, load, crowded)
                stage("expansion", head, rest)
            if self.links:
                head = self._linked(features, vector, head, evidence, rows, load, request, crowded)
                stage("links", head, rest)
            found = [(s.id, s.score) for s in head] + [f for f in rest if f[0] not in evidence]
        return Ranking(found, evidence, dict.fromkeys(evidence, features), rows)

    def _with_regions(self, features: Features, found: list[tuple[int, float]], rows: dict[int, ImageRow],
                      request: QueryRequest) -> list[tuple[int, float]]:
        """``found`` with its first ``rerank`` taken in turn from it and from the rankings of
        the photo's regions (``index.regions``); ``rows`` gains theirs."""
        rankings = [found[: request.rerank]] + [
            self._candidates(self.first_stage.encode_query(features.descriptors[inside]), request.rerank, rows, request)
            for inside in regions.region_masks(features.keypoints, features.image_size)
        ]
        shortlist = regions.interleaved(rankings, request.rerank)
        chosen = {image_id for image_id, _ in shortlist}
        return shortlist + [f for f in found if f[0] not in chosen]

    def _recorder(self, trace: QueryTrace | None, vector: np.ndarray, found: list[tuple[int, float]],
                  request: QueryRequest, first_pass: bool) -> Callable[[str, list[Scored], list[tuple[int, float]]], None]:
        """Record a pass's first-stage ranks in ``trace`` (to its depth), and give the function
        that records the ranking after each later stage of the ``first_pass`` (a no-op without
        a trace, or in the second pass, whose merge is recorded as one stage)."""
        if trace is None:
            return lambda name, head, rest: None
        ranked, rows = [i for i, _ in found], {}
        if len(found) < trace.depth:  # deeper, as the photo's vector ranks them
            deep = self._candidates(vector, trace.depth, rows, request)
            trace.paths.update({i: row["path"] for i, row in rows.items()})
            listed = set(ranked)
            ranked += [i for i, _ in deep if i not in listed][: trace.depth - len(ranked)]
        trace.first_stage.append(ranked)
        if not first_pass:
            return lambda name, head, rest: None
        trace.stages.append(("first stage", [i for i, _ in found]))

        def stage(name: str, head: list[Scored], rest: list[tuple[int, float]]) -> None:
            shortlisted = {s.id for s in head}
            trace.stages.append((name, [s.id for s in head] + [i for i, _ in rest if i not in shortlisted]))

        return stage

    def refined(self, pixels: np.ndarray, features: Features, first: Ranking, request: QueryRequest,
                trace: QueryTrace | None = None, mask: np.ndarray | None = None) -> Ranking:
        """The second pass of a query (``rerank.region``), merged with the first: each image
        keeps its better score and the evidence with more verified matches. It extracts a
        masked query's ``mask`` box enlarged; a whole photo's region of the confident best
        hit's matches, or with no confident best hit the whole photo enlarged, in tiles, and
        again more enlarged in more tiles while the merged ranking's first hit is still not
        confident (``WHOLE_PHOTO_PASSES``; nothing when it cannot be enlarged: it is at
        ``max_side`` already)."""
        best = first.evidence.get(first.found[0][0]) if first.found and mask is None else None
        points = features.keypoints[best.pairs[:, 0]] if best is not None and best.confident else None
        ranking = first
        for inside in object_region.passes(
            pixels, features.image_size, points, self.max_side, lambda crop, inside: self.extract(crop, inside, request.top_k), mask,
        ):
            ranking = self._merged(ranking, self.ranked(inside, request, trace=trace, first_pass=False), trace)
            top = ranking.evidence.get(ranking.found[0][0]) if ranking.found else None
            if top is not None and top.confident:
                break
        return ranking

    @staticmethod
    def _merged(first: Ranking, second: Ranking, trace: QueryTrace | None) -> Ranking:
        """Two passes' rankings as one: each image its better score and the evidence with more
        verified matches (and that pass's query side); ``trace`` records the merge as a stage."""
        scores = dict(first.found)
        for image_id, score in second.found:
            scores[image_id] = max(score, scores.get(image_id, score))
        evidence, sides = dict(first.evidence), dict(first.query_side)
        for image_id, seen in second.evidence.items():
            if image_id not in evidence or seen.verified > evidence[image_id].verified:
                evidence[image_id], sides[image_id] = seen, second.query_side[image_id]
        found = sorted(scores.items(), key=lambda f: -f[1])
        if trace is not None:
            trace.stages.append(("second pass", [i for i, _ in found]))
        return Ranking(found, evidence, sides, {**first.rows, **second.rows})

    @staticmethod
    def hits(ranking: Ranking, k: int) -> list[Hit]:
        """The first ``k`` of a ranking as hits."""
        rows, evidence = ranking.rows, ranking.evidence
        hits = []
        for rank, (i, score) in enumerate(ranking.found[:k], 1):
            seen = evidence.get(i)
            hits.append(Hit(
                i, rows[i]["path"], rows[i]["label"], score, rank, None if seen is None else seen.verified, row_file(rows[i]),
                None if seen is None else round(seen.significance, 3), None if seen is None else seen.confident,
            ))
        return hits

    def _expanded(
        self, features: Features, vector: np.ndarray, anchors: list[int], head: list[Scored], evidence: dict[int, Evidence],
        rows: dict[int, ImageRow], request: QueryRequest, load: Callable[[int], Features], crowded: float,
    ) -> list[Scored]:
        """Query expansion (``rerank.expansion``): search again with the trusted ``anchors``
        added to the query ``vector``, shortlist up to ``rerank`` new candidates, and re-score
        them with the first shortlist ``head`` (the query's ``crowding``: ``crowded``).
        ``evidence`` and ``rows`` gain the new ones."""
        expanded = expansion.expanded_vector(vector, self.first_stage.exact_vectors(anchors, rows))
        shortlisted = [s.id for s in head]
        more = self._candidates(expanded, request.rerank + len(shortlisted), rows, request)
        new = [f for f in more if f[0] not in evidence][: request.rerank]
        candidates = dict(zip(shortlisted, (float(s) for s in self.first_stage.exact_vectors(shortlisted, rows) @ expanded[0])))
        candidates.update(new)
        return expansion.rescore(features, list(candidates.items()), evidence, anchors[0], load, crowded)

    def _linked(
        self, features: Features, vector: np.ndarray, head: list[Scored], evidence: dict[int, Evidence],
        rows: dict[int, ImageRow], load: Callable[[int], Features], request: QueryRequest, crowded: float,
    ) -> list[Scored]:
        """``head`` re-scored with the views linked to its confident first hits
        (``rerank.links``): each scores the better of its own verified matches and those it
        shares through an anchor; linked views the shortlist missed are matched with the
        query (of crowding ``crowded``) and join. ``evidence`` and ``rows`` gain them."""
        anchored = view_links.anchors(head)
        if not anchored:
            return head
        through = view_links.through_scores(anchored, self.store.links_of(s.id for s in anchored))
        new = [i for i in through if i not in evidence and i not in request.exclude]
        new = [i for i, kept in zip(new, admitted(request.allowed, new)) if kept]  # a filter's leaves out the others
        rows.update(self.store.images_by_id([i for i in new if i not in rows]))
        new = [i for i in new if i in rows]  # removed meanwhile: left out
        scored = [Scored(s.id, max(s.score, through.get(s.id, 0.0)), s.evidence) for s in head]
        matched = map_candidates(partial(match_evidence, features, crowding=crowded), (load(image_id) for image_id in new))
        for image_id, cosine, found in zip(new, self.first_stage.exact_vectors(new, rows) @ vector[0], matched):
            evidence[image_id] = found
            scored.append(Scored(image_id, max(float(evidence[image_id].verified), through[image_id]) + float(cosine), evidence[image_id]))
        return sorted(scored, key=lambda item: -item.score)
